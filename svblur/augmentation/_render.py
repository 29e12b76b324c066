"""The lens-blur renderer behind :mod:`svblur.augmentation` (and ``svblur-simulate``).

``lens_blur(x, lens, pixel_pitch)`` blurs a batch with per-sample lenses in one batched
operator call, simulating only what the input calls for; ``plan_lens_blur`` says what that call
will compute (:class:`LensBlurPlan`, ``explain()``). The field settings are chosen for the whole
batch at once (by :func:`svblur.field.suggest_field_settings`, the one settings criterion,
evaluated for all lenses of the batch at once), the per-sample PSF fields are
:class:`svblur.field.PSFField` kernels ``[n, 1, gy, gx, K, K]`` and the blur is one
:class:`svblur.operator.SpatiallyVaryingBlur` call.
The layers (:class:`~svblur.augmentation.LensBlur`, :class:`~svblur.augmentation.RandomLensBlur`)
are thin modules around these functions.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import (
    FINITE_SKIP_HINT,
    MAX_KERNEL_BYTES,  # noqa: F401 (the default limit, re-exported: tests/test_followup.py)
    MAX_KERNEL_SIZE,
    check_finite_pixels,
    compute_dtype,
    memory_limit,
    require_finite_float,
    shape4,
    to_bchw,
)
from ..field import (
    MAX_WARP_DISTORTION,
    PSFField,
    corner_distortion,
    default_axis,
    distortion_coefficient,
    suggest_field_settings,
)
from ..operator.blur import SpatiallyVaryingBlur
from ..optics.lens import Lens
from ..psf.diffraction import ModelChoice, auto_model_choice, diffraction_kernel_size, wave_identity
from ..psf.registry import get_model
from .blur_sizes import EFFECTS
from .options import RENDER_CHOICES, RenderOptions

__all__ = ["LensBlurPlan", "lens_blur", "plan_lens_blur", "active_effects"]

# MAX_KERNEL_BYTES (svblur/_checks.py, shared with PSFField): the node-kernel memory one call may allocate.
#: Seidel field of each effect (for "which effects are active").
_EFFECT_FIELD = {"spherical": "B", "astigmatism": "C", "field_curvature": "D", "distortion": "E", "coma": "F"}


# ----------------------------------------------------------------------------------------
# the plan: what will be computed for an input
# ----------------------------------------------------------------------------------------
@dataclass
class LensBlurPlan:
    """What a lens blur computes for one input, and why (returned by :func:`plan_lens_blur`).

    Attributes
    ----------
    shape : (B, C, H, W) of the input.
    effects : active effects over the batch (``defocus``, ``spherical``, ``coma``,
        ``astigmatism``, ``field_curvature``, ``distortion``).
    model : PSF model used for the kernels (``"gaussian"`` unless coma is present with
        ``model="geometric"``/``"auto"``; ``"diffraction"`` or ``"<geometric>+diffraction"`` when wave
        kernels are used).
    diffraction, model_reason : per-sample bool ``[B]`` of the samples given wave-optics kernels,
        and why ``model="auto"`` chose them (the rule of ``PSFField(model="auto")``).
    blurred : per-sample bool tensor ``[B]``: samples whose PSF reaches beyond the identity
        threshold somewhere (the others are not blurred).
    warped : per-sample bool tensor ``[B]``: samples with E ≠ 0 (warped by the distortion remap).
    grid, kernel_size : of the PSF field (``(0, 0)`` and 0 when nothing is blurred).
    kernel_size_needed : the K the largest PSF needs; above ``kernel_size`` when the kernel was
        capped at ``max_kernel_size`` (``kernel_capped``, ``warning``).
    est_peak_bytes : the operator's estimate of its peak working memory, bytes.
    path : operator path: ``"identity"`` (no blur), ``"invariant"`` (one FFT/direct
        convolution per image), ``"overlap-add"`` (spatially varying).
    method : ``"fft"`` or ``"direct"`` (operator engine), ``"none"`` for the identity.
    est_seconds : the operator's cost-model estimate for the blurred samples (CPU constants).
    n_kernels : node kernels evaluated (after the field's symmetry reduction).
    reason : the field settings' and the operator's explanations.
    """

    shape: tuple[int, int, int, int]
    effects: tuple[str, ...]
    model: str
    blurred: Tensor
    warped: Tensor
    grid: tuple[int, int] = (0, 0)
    kernel_size: int = 0
    path: str = "identity"
    method: str = "none"
    est_seconds: float = 0.0
    n_kernels: int = 0
    reason: str = ""
    settings: Any = dc_field(default=None, repr=False)
    kernel_size_needed: int = 0
    est_peak_bytes: int = 0
    #: per-sample bool ``[B]``: samples rendered with wave-optics (diffraction) kernels
    diffraction: Tensor | None = None
    #: why ``model="auto"`` chose geometric or diffraction kernels (the rule of ``PSFField(model="auto")``)
    model_reason: str = ""

    @property
    def kernel_capped(self) -> bool:
        """True when the largest PSF needs a bigger kernel than the one used (``max_kernel_size``)."""
        return self.kernel_size_needed > self.kernel_size > 0

    @property
    def warning(self) -> str:
        """A one-line warning when the result is not the model's (a capped kernel), else ``""``."""
        if not self.kernel_capped:
            return ""
        return (f"kernel size capped: the largest PSF needs {self.kernel_size_needed}x{self.kernel_size_needed} px, "
                f"{self.kernel_size}x{self.kernel_size} used (max_kernel_size); the PSF tails beyond it are cut")

    @property
    def n_blurred(self) -> int:
        return int(self.blurred.sum())

    @property
    def n_warped(self) -> int:
        return int(self.warped.sum())

    def explain(self) -> str:
        b, c, h, w = self.shape
        lines = [
            f"lens blur of x {tuple(self.shape)}: effects {', '.join(self.effects) if self.effects else 'none'}",
            f"  blurred samples: {self.n_blurred} of {b}"
            + ("" if self.n_blurred == b else " (the rest have a PSF below the identity threshold everywhere)"),
        ]
        if self.n_blurred:
            lines.append(
                f"  PSF field: model {self.model}, grid {self.grid[0]}x{self.grid[1]}, kernel {self.kernel_size}x"
                f"{self.kernel_size}, {self.n_kernels} node kernels evaluated"
            )
            if self.kernel_capped:
                lines.append("  warning: " + self.warning)
            if self.model_reason:
                n_wave = 0 if self.diffraction is None else int(self.diffraction.sum())
                lines.append(f"  diffraction kernels: {n_wave} of {self.n_blurred} blurred samples; "
                             f"{self.model_reason}")
            lines.append(
                f"  operator: path {self.path}, method {self.method}, estimated {self.est_seconds * 1e3:.3g} ms "
                "(operator cost model, CPU constants)"
            )
        else:
            lines.append("  PSF field: none (no kernels, no convolution)")
        lines.append(
            f"  distortion warp: {self.n_warped} of {b} samples" if self.n_warped else "  distortion warp: none (E = 0)"
        )
        if self.reason:
            lines.append("  why: " + self.reason.replace("\n", "\n       "))
        return "\n".join(lines)


def active_effects(lens: Lens) -> tuple[str, ...]:
    """Effects whose coefficient is non-zero somewhere in ``lens`` (defocus: ``z2 != z1``)."""
    out = []
    ratio = lens.ratio.detach()
    if bool((ratio != 1.0).any()):
        out.append("defocus")
    for name in EFFECTS[1:]:
        if bool((getattr(lens, _EFFECT_FIELD[name]).detach() != 0).any()):
            out.append(name)
    return tuple(out)


def _per_sample(lens: Lens, b: int) -> tuple[Lens, bool]:
    """Return the lens shaped for ``PSFField`` and whether it is per sample.

    ``()`` and ``(C,)`` are shared over the batch; ``(B,)`` becomes ``(B, 1)`` (per sample,
    shared over channels); ``(B, 1)``/``(B, C)`` stay.
    """
    bs = tuple(lens.batch_shape)
    if len(bs) == 0:
        return lens, False
    if len(bs) == 1:
        if bs[0] == b and b != 1:
            return lens.reshape(b, 1), True
        return lens, False  # per-channel (C,)
    if len(bs) == 2:
        if bs[0] not in (1, b):
            raise ValueError(f"lens batch shape {bs} does not match the batch size {b}")
        return lens, bs[0] == b and b != 1
    raise ValueError(f"lens batch shape must be (), (C,), (B,), (B, 1) or (B, C), got {bs}")


def _warp_mask(lens_ps: Lens, per_sample: bool, b: int) -> Tensor:
    e = lens_ps.E.detach()
    if per_sample:
        bs = tuple(lens_ps.batch_shape)
        return (torch.broadcast_to(e, bs).reshape(bs[0], -1) != 0).any(-1).cpu()
    return torch.full((b,), bool((e != 0).any()))


def _is_wave(option: str) -> bool:
    """A wave model of the catalogue (every sample gets wave kernels)."""
    return option not in RENDER_CHOICES and get_model(option, "lens").wave


def _choose_model(option: str, lens: Lens) -> str:
    """The geometric model (the field settings' model; the kernels' where diffraction is not used)."""
    if option not in RENDER_CHOICES and not _is_wave(option):
        return option
    return "skew_normal" if bool((lens.F.detach() != 0).any()) else "gaussian"


def _wave_samples(opts: RenderOptions, lens_sel: Lens, per_sample: bool, n_sel: int, image_size: tuple[int, int],
                  pixel_pitch: float, geometric: str) -> tuple[Tensor, ModelChoice | None]:
    """Per selected sample: wave-optics kernels? (``model="diffraction"``, or the rule under ``"auto"``)."""
    if _is_wave(opts.model):
        return torch.ones(n_sel, dtype=torch.bool), None
    if opts.model != "auto":
        return torch.zeros(n_sel, dtype=torch.bool), None
    h, w = image_size
    choice = auto_model_choice(lens_sel, image_size, pixel_pitch, ((h - 1) / 2.0, (w - 1) / 2.0),
                               dict(opts.psf_kwargs).get("wavelength"), geometric_model=geometric)
    if choice is None:
        return torch.zeros(n_sel, dtype=torch.bool), None
    use = torch.broadcast_to(choice.use_diffraction, tuple(lens_sel.batch_shape)).cpu()
    return (use.reshape(n_sel, -1).any(-1) if per_sample else use.any().expand(n_sel)), choice


def _with_wave_identity(identity: Tensor, wave_sel: Tensor, per_sample: bool, reach_px: Tensor, lens_sel: Lens,
                        pixel_pitch: float, lam: float | None, identity_radius: float) -> Tensor:
    """The per-lens identity flags with the wave samples' test widened by the Airy core (``wave_identity``).

    The Airy core widens the PSF: a sample whose geometric PSF is the identity may need a wave kernel.
    """
    if not bool(wave_sel.any()):
        return identity
    wave_lens = wave_sel.reshape((-1,) + (1,) * (identity.ndim - 1)) if per_sample else wave_sel[:1].reshape(())
    return torch.where(wave_lens, wave_identity(reach_px, lens_sel, pixel_pitch, lam, identity_radius), identity)


def _note_wave_choice(plan: LensBlurPlan, wave: Tensor, blurred: Tensor, choice: ModelChoice | None, model: str,
                      option: str) -> None:
    """Record in the plan which samples get wave kernels and why."""
    plan.diffraction = wave
    if choice is not None:
        plan.model_reason = choice.reason().replace(f"({choice.geometric_model} where geometric)",
                                                    f"({model} where geometric)")
    elif option == "auto":
        plan.model_reason = (f"model auto -> {model}: the Airy radius 1.22 lambda N is below the pixel rule "
                             "(diffraction_criterion) for every lens")
    if bool(wave.any()):
        plan.model = "diffraction" if bool((wave == blurred).all()) else f"{model}+diffraction"
        plan.model_reason += ("; a wave sample is the identity only if its geometric reach + 2 x 0.42 lambda N/p "
                              "(the Airy core) stays below identity_radius, so the geometric identity count in "
                              "'why' does not apply to it")


def _wave_group(wave: Tensor, sel: Tensor, lens_ps: Lens, per_sample: bool, pixel_pitch: float, lam: float | None,
                settings: Any, opts: RenderOptions, plan: LensBlurPlan) -> tuple[Tensor, str, int, dict[str, Any]]:
    """The wave-optics stage: its samples, model, K and psf_kwargs (the wavelength).

    K is the geometric K of the wave samples' own lenses (``settings.per_lens``, so a sample renders as it
    would alone) plus the Airy rings (:func:`~svblur.psf.diffraction.diffraction_kernel_size`).
    """
    wave_model = opts.model if _is_wave(opts.model) else "diffraction"  # "auto" chooses the pupil integral
    if not bool(wave.any()) or opts.kernel_size is not None:
        return wave, wave_model, settings.kernel_size, ({} if lam is None else {"wavelength": lam})
    lens_w = lens_ps[torch.nonzero(wave).reshape(-1).to(lens_ps.device)] if per_sample else lens_ps
    k_lens = settings.per_lens.kernel_size
    k_rows = k_lens.reshape(sel.numel(), -1).amax(-1) if per_sample else k_lens.amax().expand(sel.numel())
    geometric_k = int(k_rows[wave[sel]].max())
    k_wave = diffraction_kernel_size(lens_w, pixel_pitch, lam, geometric_k, max_size=opts.max_kernel_size)
    plan.kernel_size_needed = max(plan.kernel_size_needed, diffraction_kernel_size(
        lens_w, pixel_pitch, lam, geometric_k, max_size=MAX_KERNEL_SIZE))
    return wave, wave_model, k_wave, ({} if lam is None else {"wavelength": lam})


def _add_stage_to_plan(plan: LensBlurPlan, oplan: Any, fld: Any, lens_b: Lens, k: int, *, first: bool) -> None:
    """Fold one blur stage's operator plan into the lens-blur plan (sums of costs, joined paths)."""
    plan.kernel_size = k if first else max(plan.kernel_size, k)
    plan.path = oplan.path if first or plan.path == oplan.path else f"{plan.path}+{oplan.path}"
    plan.method = oplan.method if first or plan.method == oplan.method else f"{plan.method}+{oplan.method}"
    plan.est_seconds = (0.0 if first else plan.est_seconds) + oplan.est_seconds
    peak = int(oplan.est_peak_bytes) + fld.kernels.numel() * fld.kernels.element_size()
    plan.est_peak_bytes = peak if first else max(plan.est_peak_bytes, peak)
    n_k = fld.n_kernels_computed * max(1, math.prod(tuple(lens_b.batch_shape)))
    plan.n_kernels = n_k if first else plan.n_kernels + n_k


def _corner_padding(image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[int, int]:
    """Padding (rows, cols) that puts the outermost nodes of ``grid`` on the image border.

    On a padded axis of ``n + 2P`` pixels with ``g`` nodes, node 0 sits at ``(n + 2P)/(2g) − 0.5``;
    it equals ``P`` (the original pixel 0) for ``P = (n − g) / (2(g − 1))`` (rounded up).
    """
    out = []
    for n, g in zip(image_size, grid, strict=True):
        out.append(0 if g < 2 else max(0, min(n - 1, math.ceil((n - g) / (2 * (g - 1))))))
    return out[0], out[1]


class _PaddedField:
    """A PSF field built on the padded image, with the warp done on the original image."""

    def __init__(self, blur_field: Any, warp_field: Any, pad: tuple[int, int]) -> None:
        self.kernels = blur_field.kernels
        self.n_kernels_computed = blur_field.n_kernels_computed
        self._warp = warp_field
        self.pad_rc = pad

    def warp(self, t: Tensor, boundary: str) -> Tensor:
        return t if self._warp is None else self._warp.warp(t, boundary=boundary)

    def pad(self, t: Tensor, boundary: str) -> Tensor:
        py, px = self.pad_rc
        mode = {"zero": "constant", "reflect": "reflect", "replicate": "replicate", "circular": "circular"}[boundary]
        return F.pad(t, (px, px, py, py), mode=mode)

    def crop(self, t: Tensor) -> Tensor:
        py, px = self.pad_rc
        return t[..., py : t.shape[-2] - py, px : t.shape[-1] - px]


def _check_finite_pixels(x: Tensor) -> None:
    """``ValueError`` when ``x`` holds NaN/inf (one NaN pixel would spread over its PSF's support):
    :func:`svblur._checks.check_finite_pixels` with the layers' hint."""
    check_finite_pixels("x", x, " (a NaN pixel spreads over its whole PSF)" + FINITE_SKIP_HINT)


def _check_warp_range(lens: Lens, image_size: tuple[int, int], pixel_pitch: float) -> None:
    """The distortion warp's validity range, with options the lens-blur callers actually have."""
    e = lens.E.detach()
    if not bool((e != 0).any()):
        return
    h, w = image_size
    worst = corner_distortion(distortion_coefficient(lens.detach(), pixel_pitch), image_size, default_axis(image_size))
    if worst > MAX_WARP_DISTORTION:
        raise ValueError(
            f"the lens distortion reaches a relative {worst:.3g} at the corner of this {h}x{w} image (pixel_pitch "
            f"{pixel_pitch:g} mm); the warp allows at most {MAX_WARP_DISTORTION:.3g} (beyond it the remap folds "
            "over): the image covers more of the field than the lens was made for. Use a smaller pixel_pitch (the "
            "image then spans a smaller part of the sensor) or a lens with less distortion"
        )


def _check_kernel_memory(lens_ps: Lens, per_sample: bool, n_blurred: int, grid: tuple[int, int], k: int, c: int,
                         dtype: torch.dtype, image_size: tuple[int, int], opts: RenderOptions) -> None:
    """Refuse, before allocating, node kernels larger than :data:`MAX_KERNEL_BYTES` or than the image needs."""
    h, w = image_size
    if opts.kernel_size is not None and opts.kernel_size > 2 * max(h, w) + 1:
        raise ValueError(f"kernel_size {opts.kernel_size} is larger than this {h}x{w} image can use (at most "
                         f"2·max(H, W) + 1 = {2 * max(h, w) + 1})")
    if opts.grid is not None and (opts.grid[0] > h or opts.grid[1] > w):
        raise ValueError(f"grid {opts.grid} has more nodes than this {h}x{w} image has pixels")
    bs = tuple(lens_ps.batch_shape)
    rows = max(1, n_blurred) if per_sample else 1
    chans = bs[-1] if (len(bs) == 2 or (len(bs) == 1 and not per_sample)) else 1
    nbytes = rows * max(1, chans) * grid[0] * grid[1] * k * k * torch.finfo(dtype).bits // 8
    if nbytes > memory_limit():  # MAX_KERNEL_BYTES unless set (svblur.set_memory_limit, SVBLUR_MEMORY_LIMIT)
        raise ValueError(
            f"the PSF field would take {nbytes / 2**30:.3g} GiB ({rows} lens(es) x {chans} channel(s) x grid "
            f"{grid[0]}x{grid[1]} x kernel_size {k}²); at most {memory_limit() / 2**30:g} GiB per call: lower "
            "kernel_size / max_kernel_size or grid / max_grid, or blur fewer samples per call"
        )


def _warp_stage(warp_only: Tensor, lens_ps: Lens, per_sample: bool, image_size: tuple[int, int],
                pixel_pitch: float, cdtype: torch.dtype, device: torch.device) -> tuple[Tensor | None, Any, None]:
    """The stage that only warps the samples ``warp_only`` (their PSF is below the identity threshold)."""
    b = warp_only.numel()
    widx = torch.nonzero(warp_only).reshape(-1)
    lens_w = lens_ps[widx.to(lens_ps.device)] if per_sample and widx.numel() != b else lens_ps
    wfield = PSFField(lens_w, image_size, pixel_pitch, (1, 1), 1, "gaussian", distortion="warp",
                      dtype=cdtype, device=device)
    return (None if widx.numel() == b else widx, wfield, None)


def _render(
    x: Tensor | _MetaShape,
    lens: Lens,
    pixel_pitch: float,
    opts: RenderOptions,
    *,
    apply: Tensor | None = None,
    plan_only: bool = False,
    cache: dict | None = None,
) -> tuple[Tensor | None, LensBlurPlan]:
    """:func:`_render_impl` with autocast disabled (the numerics stay float32/float64)."""
    if not plan_only and isinstance(x, Tensor):
        if x.numel() == 0:  # an empty batch, channel or axis: an empty output, as kornia does
            b, c, h, w = (int(v) for v in x.shape)
            return x, LensBlurPlan((b, c, h, w), (), "none", torch.zeros(b, dtype=torch.bool),
                                   torch.zeros(b, dtype=torch.bool), reason="empty input: nothing to blur")
        if opts.check_finite:
            _check_finite_pixels(x)
        if opts.photometry == "relative":  # RI ⊙ x, then the blur: kernels that carry the light (photometry/apply.py)
            x = _illuminate(x, lens, pixel_pitch, apply)
    dev = x.device if isinstance(x, Tensor) else torch.device("cpu")
    # autocast off: the numerics run in float32/float64 as documented (under bf16 autocast the
    # kernels' matmuls and the convolutions would otherwise run in bf16)
    with torch.autocast(device_type=dev.type, enabled=False):
        return _render_impl(x, lens, pixel_pitch, opts, apply=apply, plan_only=plan_only, cache=cache)


def _illuminate(x: Tensor, lens: Lens, pixel_pitch: float, apply: Tensor | None) -> Tensor:
    from ..photometry.apply import illuminate_image

    b = int(x.shape[0])
    if tuple(lens.batch_shape) not in ((), (b,)):
        raise ValueError(f"photometry='relative' takes one lens or one per sample ({b}), got lens batch "
                         f"{tuple(lens.batch_shape)}")
    return illuminate_image(x, lens.to(x.device), pixel_pitch, samples=None if apply is None else apply.bool())


def _render_impl(
    x: Tensor | _MetaShape,
    lens: Lens,
    pixel_pitch: float,
    opts: RenderOptions,
    *,
    apply: Tensor | None = None,
    plan_only: bool = False,
    cache: dict | None = None,
) -> tuple[Tensor | None, LensBlurPlan]:
    """Blur the BCHW batch ``x`` with ``lens``; ``apply`` [B] bool restricts to some samples.

    ``cache`` (a dict owned by a fixed-lens caller) keeps the field, operator and plan per
    input shape, dtype and device when the lens does not require grad.

    The single hot path shared by :class:`LensBlur`, :class:`RandomLensBlur` and the simulate
    script. Work is skipped wherever it is provably not needed (module docstring):

    1. samples not selected by ``apply`` are returned as they are;
    2. samples whose PSF stays below ``identity_radius`` everywhere are not blurred (only
       warped when E != 0);
    3. the remaining samples get one :class:`~svblur.field.PSFField` (per-sample kernels
       ``[n, 1, gy, gx, K, K]``, grid and K from :func:`~svblur.field.suggest_field_settings`) and one batched
       :class:`~svblur.operator.SpatiallyVaryingBlur` call, whose own fast paths make a
       non-varying field one convolution;
    4. the distortion warp runs only for samples with E != 0.
    """
    b, c, h, w = x.shape
    image_size = (h, w)
    grad_lens = lens.requires_grad and torch.is_grad_enabled()
    key = None
    if cache is not None and not grad_lens and apply is None:
        key = (tuple(x.shape), compute_dtype(x.dtype), str(x.device))
        hit = cache.get(key)
        if hit is not None:
            plan, cached_run = hit
            return (None if plan_only or not isinstance(x, Tensor) else cached_run(x)), plan
    lens = lens.to(x.device)
    lens_ps, per_sample = _per_sample(lens, b)
    _check_warp_range(lens, image_size, pixel_pitch)
    effects = active_effects(lens)
    model = _choose_model(opts.model, lens)
    apply_mask = torch.ones(b, dtype=torch.bool) if apply is None else apply.detach().cpu().bool().reshape(b)
    warped = apply_mask & _warp_mask(lens_ps, per_sample, b)
    plan = LensBlurPlan((b, c, h, w), effects, model, apply_mask.clone(), warped)
    if not bool(apply_mask.any()):
        plan.blurred = torch.zeros(b, dtype=torch.bool)
        plan.reason = "no sample selected: identity"
        return (None if plan_only or not isinstance(x, Tensor) else x), plan

    # lens rows of the selected samples
    sel = torch.nonzero(apply_mask).reshape(-1)
    lens_sel = lens_ps[sel.to(lens_ps.device)] if per_sample and sel.numel() != b else lens_ps
    # the one settings criterion (svblur.field.settings), batched: per-lens identity flags, and the grid
    # and kernel size of the lenses that are blurred
    settings = suggest_field_settings(
        lens_sel, image_size, pixel_pitch, model=model, grid=opts.grid, kernel_size=opts.kernel_size,
        n_sigma=opts.n_sigma, tolerance=opts.tolerance, max_grid=opts.max_grid,
        max_kernel_size=opts.max_kernel_size, identity_radius=opts.identity_radius)
    assert settings.per_lens is not None
    identity = settings.per_lens.identity
    # wave-optics kernels per sample (model "diffraction", or the diffraction rule under "auto")
    wave_sel, choice = _wave_samples(opts, lens_sel, per_sample, sel.numel(), image_size, pixel_pitch, model)
    lam = dict(opts.psf_kwargs).get("wavelength")
    identity = _with_wave_identity(identity, wave_sel, per_sample, settings.per_lens.reach_px, lens_sel,
                                   pixel_pitch, lam, opts.identity_radius)
    blurred = torch.zeros(b, dtype=torch.bool)
    if grad_lens:
        blurred[sel] = True  # no data-dependent shortcut when differentiating w.r.t. the lens
    else:
        ident = identity.reshape(sel.numel(), -1).all(-1) if per_sample else identity.all().expand(sel.numel())
        blurred[sel] = ~ident
    plan.blurred = blurred
    wave = torch.zeros(b, dtype=torch.bool)
    wave[sel] = wave_sel
    wave &= blurred
    _note_wave_choice(plan, wave, blurred, choice, model, opts.model)
    todo = blurred | warped
    if not bool(todo.any()):
        plan.reason = "every selected PSF is below the identity threshold and E = 0: identity"
        if cache is not None and key is not None:
            cache[key] = (plan, lambda t: t)
        return (None if plan_only or not isinstance(x, Tensor) else x), plan

    cdtype = compute_dtype(x.dtype)
    psf_kwargs = dict(opts.psf_kwargs)
    needed = settings.kernel_size if opts.kernel_size is not None else settings.kernel_size_needed
    plan.kernel_size_needed = int(needed if needed is not None else settings.kernel_size)
    # (samples, model, K, psf_kwargs): the geometric samples, then the wave-optics ones (their K holds
    # the Airy rings, docs/diffraction.md; only the wavelength applies to them)
    groups = [(blurred & ~wave, model, settings.kernel_size, psf_kwargs),
              _wave_group(wave, sel, lens_ps, per_sample, pixel_pitch, lam, settings, opts, plan)]
    groups = [g for g in groups if bool(g[0].any())]
    k_max = max((g[2] for g in groups), default=settings.kernel_size)
    _check_kernel_memory(lens_ps, per_sample, int(blurred.sum()), settings.grid, k_max, c, cdtype, image_size, opts)
    reasons = [settings.reason]
    stages: list[tuple[Tensor | None, Any, Any]] = []  # (sample indices or None for all, field, operator or None)
    for mask, model_g, k_g, kwargs_g in groups:
        bidx = torch.nonzero(mask).reshape(-1)
        n_b = bidx.numel()
        lens_b = lens_ps[bidx.to(lens_ps.device)] if per_sample and n_b != b else lens_ps
        pad = _corner_padding(image_size, settings.grid) if opts.exact_corners else (0, 0)
        size_b = (h + 2 * pad[0], w + 2 * pad[1])
        fld: Any = PSFField(lens_b, size_b, pixel_pitch, settings.grid, k_g, model_g,
                            distortion="warp", dtype=cdtype, device=x.device, **kwargs_g)
        if pad != (0, 0):
            reasons.append(f"exact_corners: padded by {pad[0]}x{pad[1]} px so the outermost nodes sit on the border")
            # the warp runs on the original image: a field of that size carries it (when E != 0)
            warp_fld = (PSFField(lens_b, image_size, pixel_pitch, (1, 1), 1, "gaussian", distortion="warp",
                                 dtype=cdtype, device=x.device) if bool(warped[bidx].any()) else None)
            fld = _PaddedField(fld, warp_fld, pad)
        # the pixels were checked once above (or the caller opted out)
        op = SpatiallyVaryingBlur(fld.kernels, boundary=opts.boundary, window=opts.window, check_finite=False)
        oplan = op.plan((n_b, c) + size_b)
        _add_stage_to_plan(plan, oplan, fld, lens_b, k_g, first=not stages)
        plan.grid, plan.settings = settings.grid, settings
        reasons.append(f"operator{'' if model_g == model else ' (' + model_g + ' kernels, K ' + str(k_g) + ')'}: "
                       f"{oplan.reason}")
        stages.append((None if n_b == b else bidx, fld, op))
    warp_only = warped & ~blurred
    if bool(warp_only.any()):
        reasons.append(f"{int(warp_only.sum())} sample(s) only warped (PSF below the identity threshold)")
        if not plan_only:
            stages.append(_warp_stage(warp_only, lens_ps, per_sample, image_size, pixel_pitch, cdtype, x.device))
    plan.reason = "\n".join(reasons)
    boundary = opts.boundary

    def stage(t: Tensor, fld_: Any, op_: Any) -> Tensor:
        t = fld_.warp(t, boundary=boundary)
        if op_ is None:
            return t
        if isinstance(fld_, _PaddedField):
            return fld_.crop(op_(fld_.pad(t, boundary)))
        return op_(t)

    def run(xin: Tensor) -> Tensor:
        out = xin.to(cdtype)
        for rows, fld_, op_ in stages:
            if rows is None:
                out = stage(out, fld_, op_)
            else:
                dev = rows.to(out.device)
                out = out.index_copy(0, dev, stage(out.index_select(0, dev), fld_, op_))
        out = out.to(xin.dtype)
        if xin.ndim == 4 and not xin.is_contiguous() and xin.is_contiguous(memory_format=torch.channels_last):
            out = out.contiguous(memory_format=torch.channels_last)  # keep the caller's memory format
        return out

    if cache is not None and key is not None and not plan_only:
        cache[key] = (plan, run)
    if plan_only or not isinstance(x, Tensor):
        return None, plan
    return run(x), plan


def plan_lens_blur(
    shape: Sequence[int],
    lens: Lens,
    pixel_pitch: float,
    options: RenderOptions | Mapping[str, Any] | None = None,
    **overrides: Any,
) -> LensBlurPlan:
    """What :func:`lens_blur` will compute for an input of ``shape`` (no image work is done).

    ``options`` and ``overrides`` are those of :func:`lens_blur`. See :class:`LensBlurPlan`.
    """
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    opts = RenderOptions.resolve(options, **overrides)
    dummy = torch.empty(shape4(shape), device="meta")
    _, plan = _render(_MetaShape(dummy), lens, require_finite_float("pixel_pitch", pixel_pitch, positive=True), opts,
                      plan_only=True)
    return plan


class _MetaShape:
    """A stand-in for the input when only planning: has shape, device and dtype."""

    def __init__(self, t: Tensor) -> None:
        self.shape = t.shape
        self.device = torch.device("cpu")
        self.dtype = torch.float32


def lens_blur(
    x: Tensor,
    lens: Lens,
    pixel_pitch: float,
    options: RenderOptions | Mapping[str, Any] | None = None,
    **overrides: Any,
) -> Tensor:
    """Blur ``x`` (HW, CHW or BCHW, returned in kind) as ``lens`` images it: warp, then blur.

    Parameters
    ----------
    x : Tensor
        Float image(s); float16/bfloat16 are computed in float32 and cast back (also under
        ``torch.autocast``), float64 stays float64. Device and memory format (``channels_last``)
        follow ``x``. Empty inputs (a size-0 batch, channel or axis) are returned as they are.
    lens : Lens
        Batch shape ``()`` (one lens), ``(C,)`` (per channel), ``(B,)`` or ``(B, 1)`` (per
        sample), ``(B, C)``. Differentiable w.r.t. fields that require grad.
    pixel_pitch : float
        Pixel pitch in mm; the optical axis is the image centre.
    options : RenderOptions or mapping, optional
        The render options (default :data:`~svblur.augmentation.DEFAULT_RENDER_OPTIONS`).
    **overrides
        Any :class:`~svblur.augmentation.RenderOptions` field, overriding ``options``:
        ``model`` ({"geometric", "auto", "gaussian", "skew_normal", "rays", "diffraction"};
        ``"geometric"``, the default: skew-normal kernels when coma is present, else Gaussian;
        ``"auto"``: that, or wave-optics kernels per sample where the diffraction rule asks for
        them, at ``psf_kwargs["wavelength"]``), ``boundary`` (scene beyond the image, for the blur and the warp),
        ``grid``/``kernel_size`` (fixed; otherwise chosen from the lens, worst case over the
        batch), ``tolerance``, ``max_grid``, ``max_kernel_size``, ``n_sigma``,
        ``identity_radius`` (a sample whose PSF stays within this many px of its paraxial point
        everywhere is returned untouched, only warped if E ≠ 0; 0 disables), ``window``,
        ``psf_kwargs`` (to :func:`~svblur.psf.psf_kernel`), ``check_finite`` and
        ``exact_corners``: the operator's nodes sit at cell centres and its field is constant
        beyond the outermost ones, so a field-dependent blur falls short at the corners with
        few nodes (at 4x4: ~57 % of the corner size); ``True`` pads the image by the boundary
        mode so that the outermost nodes sit on the border, blurs, and crops, for
        ``(1 + 1/(g − 1))²`` times the pixels.

    Returns
    -------
    Tensor
        Same shape, dtype and device as ``x``: ``warp_E`` (the distortion remap, where E ≠ 0)
        followed by the spatially varying blur ``y[t] = Σ_s h_s[t − s] x[s]`` with the model's
        PSF ``h_s`` (Eq. 21 Gaussian, or the corrected Eq. 22–28 skew-normal fit).

    Raises
    ------
    TypeError
        ``x`` is not a floating-point tensor, ``lens`` not a Lens, an unknown option.
    ValueError
        A bad option (named, with its allowed range), non-finite pixels, a lens whose distortion
        exceeds the warp's range on this image, or a PSF field beyond the memory bound.

    Examples
    --------
    >>> from svblur.augmentation import blur_sizes_to_lens
    >>> lens = blur_sizes_to_lens((32, 32), defocus=2.0)
    >>> x = torch.rand(3, 32, 32)
    >>> y = lens_blur(x, lens, pixel_pitch=0.005, boundary="zero")
    >>> y.shape
    torch.Size([3, 32, 32])
    >>> bool(torch.allclose(y.sum(), x.sum(), rtol=0.05))  # the blur spreads light, it does not add any
    True
    """
    xb, restore = to_bchw(x)
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    p = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    opts = RenderOptions.resolve(options, **overrides)
    out, _ = _render(xb, lens, p, opts)
    assert out is not None  # not planning: an image comes back
    return restore(out)
