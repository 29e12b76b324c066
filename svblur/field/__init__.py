"""The PSF field: kernels at a grid of nodes across the image, how to choose that grid, and
grid-free per-pixel references.

``field`` (:class:`PSFField`), ``settings`` (the one settings criterion:
:func:`suggest_field_settings`), ``reference`` (:func:`per_pixel_blur`, :func:`traced_blur`)
and ``_geometry`` (node layout, axis, distortion map).
"""
from __future__ import annotations

from ._geometry import (
    MAX_WARP_DISTORTION,
    corner_distortion,
    default_axis,
    distort,
    distortion_coefficient,
    node_pixel_coordinates,
    undistort,
)
from .field import PSFField, RealRayField, render_prescription  # noqa: F401  (RealRayField: deprecated alias)
from .real_rays import WARN_CORRELATION, real_distortion_table, resolve_channels
from .reference import (
    REFERENCE_PUPIL,
    per_pixel_blur,
    per_pixel_real_ray_blur,
    per_pixel_real_ray_kernels,
    traced_blur,
)
from .settings import (
    FieldSettings,
    LensSettings,
    interpolation_error,
    suggest_field_settings,
    suggest_real_ray_settings,
)

__all__ = [
    "PSFField", "FieldSettings", "LensSettings", "suggest_field_settings", "interpolation_error",
    "node_pixel_coordinates", "distortion_coefficient", "distort", "undistort", "MAX_WARP_DISTORTION",
    "per_pixel_blur", "traced_blur", "render_prescription", "real_distortion_table", "resolve_channels",
    "suggest_real_ray_settings", "WARN_CORRELATION", "corner_distortion", "default_axis",
]
__all__ += ["per_pixel_real_ray_blur", "per_pixel_real_ray_kernels", "REFERENCE_PUPIL"]
