"""Lens blur as a data-augmentation layer: random lenses per sample, reproducible and replayable."""
from __future__ import annotations

from .layers import (
    EFFECTS,
    EffectDistribution,
    LensBlur,
    LensBlurPlan,
    LensParameterSampler,
    RandomLensBlur,
    VirtualCamera,
    blur_sizes_to_lens,
    lens_blur,
    lens_blur_sizes,
    plan_lens_blur,
    seed_worker,
)
from .options import DEFAULT_RENDER_OPTIONS, FAST_RENDER_OPTIONS, RenderOptions
from .prescriptions import PrescriptionPool, shift_and_stop

__all__ = [
    "RandomLensBlur", "LensBlur", "LensBlurPlan", "LensParameterSampler", "EffectDistribution",
    "VirtualCamera", "blur_sizes_to_lens", "lens_blur_sizes", "lens_blur", "plan_lens_blur",
    "seed_worker", "EFFECTS", "RenderOptions", "DEFAULT_RENDER_OPTIONS", "FAST_RENDER_OPTIONS",
    "PrescriptionPool", "shift_and_stop",
]
