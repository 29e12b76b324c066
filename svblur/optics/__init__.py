"""The paper's optics model: a thick lens with offset pupils and five Seidel coefficients.

``Lens`` holds the model's parameters, ``psf_moments`` the corrected closed-form centroid and
central moments (Eq. 4-20), and ``trace_spots`` the numerical ray map they are held to.
Real lenses (prescriptions, glass, real rays) are the other optics family: ``svblur.lenses``.
"""
from __future__ import annotations

from .lens import LENS_FIELDS, Lens
from .moments import PSFMoments, SeidelConstants, field_slope, psf_moments, seidel_constants
from .trace import RaySpots, pupil_quadrature, ray_map, spot_moments, trace_spots

__all__ = [
    "Lens", "LENS_FIELDS",
    "PSFMoments", "SeidelConstants", "seidel_constants", "psf_moments", "field_slope",
    "RaySpots", "trace_spots", "spot_moments", "pupil_quadrature", "ray_map",
]
