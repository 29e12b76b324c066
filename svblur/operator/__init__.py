"""The spatially varying blur operator (overlap-add forward, exact adjoint) and operator tools."""
from __future__ import annotations

from .blur import (
    BlurPlan,
    SpatiallyVaryingBlur,
    adjoint_test,
    operator_norm,
    spatially_varying_blur,
    spatially_varying_blur_adjoint,
)

__all__ = [
    "SpatiallyVaryingBlur", "BlurPlan", "spatially_varying_blur", "spatially_varying_blur_adjoint",
    "adjoint_test", "operator_norm",
]
