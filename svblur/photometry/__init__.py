"""Photometry: how much of the scene's light reaches each point of the sensor (docs/sensor.md)."""
from __future__ import annotations

from .apply import (
    GREY_LEVEL_SKIP,
    PHOTOMETRIES,
    check_photometry,
    corner_falloff,
    illuminate_image,
    illuminate_kernels,
)
from .relative_illumination import (
    VIGNETTING_EDGE,
    lens_relative_illumination,
    prescription_relative_illumination,
    relative_illumination,
    relative_illumination_map,
    vignetted_fraction,
)

__all__ = ["relative_illumination", "lens_relative_illumination", "prescription_relative_illumination",
           "relative_illumination_map", "PHOTOMETRIES", "GREY_LEVEL_SKIP", "check_photometry", "corner_falloff",
           "illuminate_kernels", "illuminate_image", "vignetted_fraction", "VIGNETTING_EDGE"]
