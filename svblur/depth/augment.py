"""Depth of field as a data augmentation: per-sample random focus distance and aperture.

:class:`DepthBlurSampler` draws, for every sample of a batch, whether to blur it (probability
``p``), a focus distance and an aperture scale; :class:`RandomDepthBlur` applies
:class:`~svblur.depth.DepthBlur` with those draws. Like ``RandomLensBlur``, every draw comes
from a ``torch.Generator``, the drawn parameters are returned (``last_params``) and replaying
them (``params=``) reproduces the output exactly.

The focus distance is drawn uniformly in disparity (1/d, where defocus is linear) between the
sample's own 2nd and 98th disparity percentiles (so the focal plane lands inside the scene),
or within a given ``focus_range``; the aperture scale log-uniformly in ``aperture_scale``
(it multiplies the entrance-pupil radius: depth of field shrinks as the scale grows).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import Tensor, nn

from .._checks import check_generator, require_finite_float, to_bchw
from .focus import as_focusable
from .module import DepthBlur, check_depth

__all__ = ["DepthBlurParams", "DepthBlurSampler", "RandomDepthBlur"]


@dataclass(frozen=True)
class DepthBlurParams:
    """Per-sample draws: ``applied[b]``, ``focus_distance[b]`` (mm), ``aperture_scale[b]``."""

    applied: tuple[bool, ...]
    focus_distance: tuple[float, ...]
    aperture_scale: tuple[float, ...]

    def to_dict(self) -> dict[str, list[Any]]:
        return {"applied": list(self.applied), "focus_distance": list(self.focus_distance),
                "aperture_scale": list(self.aperture_scale)}


def _pair(name: str, value: object, positive: bool = True) -> tuple[float, float]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise TypeError(f"{name} must be a pair (low, high), got {value!r}")
    lo = require_finite_float(f"{name}[0]", value[0], positive=positive)
    hi = value[1]
    hi_f = math.inf if hi == math.inf else require_finite_float(f"{name}[1]", hi, positive=positive)
    if hi_f < lo:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    return lo, hi_f


class DepthBlurSampler:
    """Draws per-sample depth-of-field parameters (three uniform numbers per sample, always).

    Parameters
    ----------
    p : float
        Probability that a sample is blurred, in [0, 1].
    focus_range : (near, far), optional
        Object distances (mm; ``far`` may be ``inf``) the focus is drawn between, uniformly in
        disparity. Default: each sample's own 2nd–98th disparity percentiles.
    aperture_scale : (low, high)
        Range of the entrance-pupil radius factor, drawn log-uniformly (default (0.5, 2)).
    same_on_batch : bool
        One draw for the whole batch (kornia's convention): the same decision, focus distance
        (between the batch's pooled 2nd–98th disparity percentiles by default) and aperture.

    Raises
    ------
    TypeError, ValueError
        Out-of-range or malformed parameters (named in the message).
    """

    def __init__(self, p: float = 1.0, focus_range: tuple[float, float] | None = None,
                 aperture_scale: tuple[float, float] = (0.5, 2.0), same_on_batch: bool = False) -> None:
        if not isinstance(same_on_batch, bool):
            raise TypeError(f"same_on_batch must be a bool, got {type(same_on_batch).__name__}")
        self.same_on_batch = same_on_batch
        self.p = require_finite_float("p", p)
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        self.focus_range = None if focus_range is None else _pair("focus_range", focus_range)
        lo, hi = _pair("aperture_scale", aperture_scale)
        if math.isinf(hi):
            raise ValueError("aperture_scale must be finite")
        self.aperture_scale = (lo, hi)

    def sample(self, depth: Tensor, generator: torch.Generator | None = None) -> DepthBlurParams:
        """Draw for every sample of ``depth`` (B1HW, mm)."""
        B = depth.shape[0]
        n = 1 if self.same_on_batch else B
        # draw where the generator lives (a CPU generator also under another default device)
        dev = generator.device if generator is not None else torch.device("cpu")
        draws = torch.rand(n, 3, generator=generator, dtype=torch.float64, device=dev)
        applied, focus, scale = [], [], []
        a0, a1 = math.log(self.aperture_scale[0]), math.log(self.aperture_scale[1])
        for b in range(n):
            if self.focus_range is not None:
                u_lo, u_hi = 1.0 / self.focus_range[1], 1.0 / self.focus_range[0]
            else:
                u = (1.0 / (depth if self.same_on_batch else depth[b]).to(torch.float64)).reshape(-1)
                q = torch.quantile(u, torch.tensor([0.02, 0.98], dtype=torch.float64))
                u_lo, u_hi = float(q[0]), float(q[1])
            u_f = u_lo + float(draws[b, 1]) * (u_hi - u_lo)
            applied.append(bool(draws[b, 0] < self.p))
            focus.append(math.inf if u_f == 0 else 1.0 / u_f)
            scale.append(math.exp(a0 + float(draws[b, 2]) * (a1 - a0)))
        if self.same_on_batch:
            applied, focus, scale = applied * B, focus * B, scale * B
        return DepthBlurParams(tuple(applied), tuple(focus), tuple(scale))


class RandomDepthBlur(nn.Module):
    """Random depth of field for a batch of images with depth maps: ``aug(images, depth)``.

    Parameters
    ----------
    optics : ThickLens or Prescription
        As for :class:`~svblur.depth.DepthBlur` (it must offer ``with_aperture``).
    pixel_pitch : float
        mm.
    p, focus_range, aperture_scale, same_on_batch
        See :class:`DepthBlurSampler` (kornia's names and meanings).
    generator : torch.Generator, optional
        Source of every draw (default torch's global generator).
    **depth_blur_kwargs
        Passed to each sample's :class:`~svblur.depth.DepthBlur` (``tolerance``, ``hidden``,
        ``model``, ...).

    Notes
    -----
    Each blurred sample builds its own layer fields (its lens differs); the cost per sample is
    that of :class:`~svblur.depth.DepthBlur` for its scene. ``last_params`` holds the draws of
    the last call; ``aug(images, depth, params=p)`` replays them.
    """

    def __init__(self, optics: Any, pixel_pitch: float, *, p: float = 1.0,
                 focus_range: tuple[float, float] | None = None, aperture_scale: tuple[float, float] = (0.5, 2.0),
                 same_on_batch: bool = False, generator: torch.Generator | None = None,
                 **depth_blur_kwargs: Any) -> None:
        super().__init__()
        self.optics = as_focusable(optics)
        if not hasattr(self.optics, "with_aperture"):
            raise TypeError(f"optics {type(self.optics).__name__} cannot scale its aperture (no with_aperture)")
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        self.sampler = DepthBlurSampler(p, focus_range, aperture_scale, same_on_batch)
        self.generator = check_generator("generator", generator)
        self.depth_blur_kwargs = dict(depth_blur_kwargs)
        self.last_params: DepthBlurParams | None = None

    def forward(self, images: Tensor, depth: Tensor, params: DepthBlurParams | None = None) -> Tensor:
        """Blur each sample of ``images`` (BCHW/CHW/HW) given ``depth`` (B1HW or HW, mm)."""
        xb, restore = to_bchw(images, "images")
        B, _, H, W = xb.shape
        d = check_depth(depth, (B, 1, H, W), self.optics.min_object_distance).expand(B, 1, H, W)
        if params is None:
            params = self.sampler.sample(d, self.generator)
        if len(params.applied) != B:
            raise ValueError(f"params hold {len(params.applied)} samples, the batch has {B}")
        self.last_params = params
        if B > 1 and len(set(params.to_dict()["applied"])) == 1 and len(set(params.focus_distance)) == 1 and len(
                set(params.aperture_scale)) == 1:  # one draw for all (same_on_batch): one blur for the batch
            if not params.applied[0]:
                return restore(xb.clone())
            return restore(self._blur(params, 0, H, W, xb)(xb, d))
        outs = []
        for b in range(B):
            if not params.applied[b]:
                outs.append(xb[b : b + 1])
                continue
            outs.append(self._blur(params, b, H, W, xb)(xb[b : b + 1], d[b : b + 1]))
        return restore(torch.cat(outs))

    def _blur(self, params: DepthBlurParams, b: int, H: int, W: int, xb: Tensor) -> DepthBlur:
        """The depth blur of sample ``b``'s draws."""
        optics_b = cast(Any, self.optics).with_aperture(params.aperture_scale[b])
        return DepthBlur(optics_b, (H, W), self.pixel_pitch, params.focus_distance[b], dtype=xb.dtype,
                         device=xb.device, **self.depth_blur_kwargs)
