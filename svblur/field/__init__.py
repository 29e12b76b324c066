"""The PSF field: kernels at a grid of nodes across the image, how to choose that grid, and
grid-free per-pixel references."""
from __future__ import annotations

from .field import (
    FieldSettings,
    PSFField,
    distortion_coefficient,
    node_pixel_coordinates,
    per_pixel_blur,
    suggest_field_settings,
    traced_blur,
)

__all__ = [
    "PSFField", "FieldSettings", "suggest_field_settings", "node_pixel_coordinates",
    "distortion_coefficient", "per_pixel_blur", "traced_blur",
]
