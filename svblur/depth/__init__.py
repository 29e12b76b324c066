"""Depth-aware scenes: defocus from a depth map, with occlusion, only where the scene calls for it.

``focus`` (how an object distance moves the focused image: :class:`ThickLens` for the paper's
model, prescriptions through ``prescription``), ``layers`` (disparity-uniform layers from a PSF
tolerance, soft coverage), ``composite`` (the layered occlusion model and its exact adjoint),
``warp`` (distortion applied once to the scene), ``module`` (:class:`DepthBlur`,
:func:`depth_blur`), ``augment`` (:class:`RandomDepthBlur`: random focus and aperture per
sample), ``io`` (reading depth maps). See ``docs/depth.md``.
"""
from __future__ import annotations

from .augment import DepthBlurParams, DepthBlurSampler, RandomDepthBlur
from .composite import composite_adjoint, composite_forward
from .focus import FocusableOptics, ThickLens, as_focusable
from .layers import LayerPlan, plan_layers
from .module import DepthBlur, DepthOperator, auto_focus_distance, check_depth, depth_blur

__all__ = [
    "DepthBlur", "depth_blur", "DepthOperator", "ThickLens", "FocusableOptics", "as_focusable", "LayerPlan",
    "plan_layers", "composite_forward", "composite_adjoint", "check_depth", "auto_focus_distance",
    "RandomDepthBlur", "DepthBlurSampler", "DepthBlurParams",
]
