"""Calibration: fit a lens to a photograph of point sources, or to a chart and its sharp content.

``fit_lens`` (point sources: :mod:`.spots` detection and moments, :mod:`.linear` start,
:mod:`.refine` kernel-space fit) and ``fit_lens_from_pair`` (:mod:`.pair`: a photographed chart
and its registered sharp content, with the spatially varying operator in the loop). Both return
a :class:`LensFit` (:mod:`.result`). See ``docs/calibration.md``.
"""

from __future__ import annotations

from .fit import PSF_MODELS, check_linear_image, fit_lens
from .pair import fit_lens_from_pair
from .params import FITTABLE
from .result import IdentifiabilityWarning, LensFit, SpotFit
from .spots import NoiseEstimate, SpotDetections, detect_spots, estimate_background
from .synthetic import add_sensor_noise, grid_positions, render_point_sources

__all__ = [
    "fit_lens",
    "fit_lens_from_pair",
    "LensFit",
    "SpotFit",
    "IdentifiabilityWarning",
    "detect_spots",
    "estimate_background",
    "SpotDetections",
    "NoiseEstimate",
    "FITTABLE",
    "PSF_MODELS",
    "check_linear_image",
    "render_point_sources",
    "add_sensor_noise",
    "grid_positions",
]
