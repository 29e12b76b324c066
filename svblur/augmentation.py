"""Lens-aberration blur for training pipelines: ``RandomLensBlur`` and ``LensBlur``.

* :class:`RandomLensBlur` is a kornia intensity augmentation (it works inside
  :class:`kornia.augmentation.AugmentationSequential`; masks, boxes and keypoints pass
  untouched). Each sample gets its own lens, drawn from person-friendly parameters (blur sizes
  in pixels at the image corner, distortion in percent, the f-number), converted to Seidel
  coefficients by :func:`blur_sizes_to_lens` (formulas in its docstring and in
  ``docs/augmentation.md``). Raw :class:`~svblur.optics.Lens` objects and preset names are
  accepted too.
* :class:`LensBlur` applies one known lens (or one set of blur sizes) to every input.

Both simulate only what the input calls for (see :func:`plan_lens_blur`): a zero coefficient
costs nothing; the skew-normal model is used only where coma (F) makes the PSF skewed
(``model="auto"``; every third moment carries a factor F, model.md §0); a PSF below a pixel
everywhere is the identity (the sample is not touched); a field that does not vary across the
image is one FFT convolution; distortion is a geometric warp (bilinear ``grid_sample``, what
kornia's ``remap`` wraps) applied only where E ≠ 0. ``explain()`` says what will be computed.

The whole batch is blurred by one batched operator call with per-sample PSF fields
(:class:`~svblur.field.PSFField` kernels ``[n, 1, gy, gx, K, K]`` and
:class:`~svblur.operator.SpatiallyVaryingBlur`): no Python loop over samples.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor, nn

from kornia.augmentation import IntensityAugmentationBase2D

from ._checks import check_choice, check_positive_int, require_finite_float, to_bchw
from ._lens_params import (  # noqa: F401 - lens_blur_sizes is re-exported
    EFFECTS,
    EffectDistribution,
    LensParameterSampler,
    VirtualCamera,
    blur_sizes_to_lens,
    lens_blur_sizes,
)
from .optics import LENS_FIELDS, Lens

__all__ = [
    "RandomLensBlur",
    "LensBlur",
    "LensBlurPlan",
    "LensParameterSampler",
    "EffectDistribution",
    "VirtualCamera",
    "blur_sizes_to_lens",
    "lens_blur_sizes",
    "lens_blur",
    "plan_lens_blur",
    "seed_worker",
    "EFFECTS",
]

MODELS = ("auto", "gaussian", "skew_normal", "rays")
BOUNDARIES = ("zero", "reflect", "replicate", "circular")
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
        ``model="auto"``).
    blurred : per-sample bool tensor ``[B]``: samples whose PSF reaches beyond the identity
        threshold somewhere (the others are not blurred).
    warped : per-sample bool tensor ``[B]``: samples with E ≠ 0 (warped by the distortion remap).
    grid, kernel_size : of the PSF field (``(0, 0)`` and 0 when nothing is blurred).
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


def _requires_grad(lens: Lens) -> bool:
    return any(getattr(lens, n).requires_grad for n in LENS_FIELDS)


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
            fields = {n: torch.broadcast_to(getattr(lens, n), bs).reshape(b, 1) for n in LENS_FIELDS}
            return Lens(**fields), True
        return lens, False  # per-channel (C,)
    if len(bs) == 2:
        if bs[0] not in (1, b):
            raise ValueError(f"lens batch shape {bs} does not match the batch size {b}")
        return lens, bs[0] == b and b != 1
    raise ValueError(f"lens batch shape must be (), (C,), (B,), (B, 1) or (B, C), got {bs}")


def _lens_rows(lens: Lens, index: Tensor) -> Lens:
    """Rows ``index`` of a per-sample lens (batch dim 0)."""
    bs = tuple(lens.batch_shape)
    return Lens(**{n: torch.broadcast_to(getattr(lens, n), bs)[index] for n in LENS_FIELDS})


def _lens_points(lens_ps: Lens) -> Lens:
    """The lens with a trailing point dimension (fields ``batch + (1,)``), distortion removed.

    Distortion (E) is a warp applied separately; it changes no second or third moment
    (S1-S10 contain no E, model.md §4), only the centroid, so the kernels are those of E = 0.
    """
    bs = tuple(lens_ps.batch_shape)
    lens_d = lens_ps.detach()
    fields = {n: torch.broadcast_to(getattr(lens_d, n), bs).reshape(bs + (1,)) for n in LENS_FIELDS}
    fields["E"] = torch.zeros_like(fields["E"])
    return Lens(**fields)


def _moments_px(lens_pts: Lens, qy: Tensor, qx: Tensor, pixel_pitch: float) -> tuple[Tensor, ...]:
    """Centroid offset (px) from the paraxial point and covariance (px²) at pixel offsets q."""
    from .moments import psf_moments

    dev = lens_pts.device
    qx, qy = qx.reshape(-1).to(dev), qy.reshape(-1).to(dev)
    m = psf_moments(lens_pts, qx * pixel_pitch, qy * pixel_pitch, plane="sensor")
    p2 = pixel_pitch * pixel_pitch
    return m.mean_x / pixel_pitch - qx, m.mean_y / pixel_pitch - qy, m.mu20 / p2, m.mu11 / p2, m.mu02 / p2


_PIXEL_BOX_VAR = 1.0 / 12.0


@dataclass
class _Settings:
    grid: tuple[int, int]
    kernel_size: int
    identity: Tensor  # [n] per lens row (or [1] shared)
    reason: str
    interpolation_error: float = 0.0


def _bilinear(v: Tensor, pos_r: Tensor, pos_c: Tensor, nodes_r: Tensor, nodes_c: Tensor) -> Tensor:
    """Bilinear interpolation of node values ``v [..., gy, gx]`` at probe rows x cols (clamped)."""

    def weights(pos: Tensor, nodes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        n = nodes.numel()
        if n == 1:
            z = torch.zeros_like(pos, dtype=torch.long)
            return z, z, torch.zeros_like(pos)
        t = ((pos - nodes[0]) / (nodes[1] - nodes[0])).clamp(0, n - 1)
        lo = t.floor().long().clamp(max=n - 2)
        return lo, lo + 1, t - lo.to(t.dtype)

    r0, r1, wr = weights(pos_r, nodes_r)
    c0, c1, wc = weights(pos_c, nodes_c)
    wr = wr.to(v.device)[:, None]
    wc = wc.to(v.device)
    r0, r1, c0, c1 = (i.to(v.device) for i in (r0, r1, c0, c1))
    top = v[..., r0, :][..., c0] * (1 - wc) + v[..., r0, :][..., c1] * wc
    bot = v[..., r1, :][..., c0] * (1 - wc) + v[..., r1, :][..., c1] * wc
    return top * (1 - wr) + bot * wr


def _fast_settings(lens_ps: Lens, per_sample: bool, image_size: tuple[int, int], pixel_pitch: float,
                   opts: "_RenderOptions", model: str) -> _Settings:
    """Grid, kernel size and identity flags from a few closed-form moment evaluations.

    The criterion is that of :func:`svblur.field.suggest_field_settings` (interpolated
    first and second moments within ``tolerance``·σ and ``tolerance``·σ² at the nodes, the
    cell midpoints and the image borders, σ including the 1/12 px² pixel box), evaluated for
    all lenses of the batch at once and for grids ``1..max_grid`` (square cells) until one
    meets it; the kernel extent is ``|offset| + n_sigma·σ`` per axis over a 9x9 lattice with
    the borders plus the probes (the moments are low-order polynomials of the field point, so
    their extremes lie on the border or near the centre). A lens row is the identity when
    ``|offset| + 2σ_max < identity_radius`` on all those points.
    """
    H, W = image_size
    lens_pts = _lens_points(lens_ps)
    bs = tuple(lens_ps.batch_shape)
    n_rows = bs[0] if per_sample else 1
    ar, ac = (H - 1) / 2.0, (W - 1) / 2.0

    def lattice(n: int, size: int) -> Tensor:
        return torch.linspace(0, size - 1, min(n, size), dtype=torch.float64)

    def eval_at(rows: Tensor, cols: Tensor) -> tuple[Tensor, ...]:
        qy, qx = torch.meshgrid(rows - ar, cols - ac, indexing="ij")
        out = _moments_px(lens_pts, qy, qx, pixel_pitch)
        shape = tuple(torch.broadcast_shapes(out[0].shape, out[2].shape))
        return tuple(torch.broadcast_to(t, shape).reshape(shape[:-1] + (rows.numel(), cols.numel())) for t in out)

    def reach_and_extent(mom: tuple[Tensor, ...]) -> tuple[Tensor, Tensor]:
        ox, oy, s20, s11, s02 = mom
        half_tr = (s20 + s02) / 2
        disc = torch.sqrt(((s20 - s02) / 2) ** 2 + s11**2)
        sig_max = torch.sqrt((half_tr + disc).clamp_min(0))
        reach = torch.hypot(ox, oy) + 2 * sig_max
        ext = torch.maximum(ox.abs() + opts.n_sigma * torch.sqrt(s20.clamp_min(0) + _PIXEL_BOX_VAR),
                            oy.abs() + opts.n_sigma * torch.sqrt(s02.clamp_min(0) + _PIXEL_BOX_VAR))
        return reach, ext

    def per_row(t: Tensor) -> Tensor:
        return t.reshape(n_rows, -1).amax(-1) if per_sample else t.reshape(1, -1).amax(-1)

    # every grid candidate's nodes, cell midpoints and the borders, plus a 9x9 lattice: one
    # closed-form evaluation of the moments on the union, then index per candidate
    cands = []
    for gy in range(1, min(opts.max_grid, H) + 1) if opts.grid is None else []:
        gx = min(W, max(1, round(gy * W / H)))
        nr = (torch.arange(gy, dtype=torch.float64) + 0.5) * (H / gy) - 0.5
        nc = (torch.arange(gx, dtype=torch.float64) + 0.5) * (W / gx) - 0.5
        pr = torch.unique(torch.cat([nr, (nr[1:] + nr[:-1]) / 2, torch.tensor([0.0, H - 1.0])]))
        pc = torch.unique(torch.cat([nc, (nc[1:] + nc[:-1]) / 2, torch.tensor([0.0, W - 1.0])]))
        cands.append(((gy, gx), nr, nc, pr, pc))
    all_r = torch.unique(torch.cat([lattice(9, H)] + [t for c in cands for t in (c[1], c[3])]))
    all_c = torch.unique(torch.cat([lattice(9, W)] + [t for c in cands for t in (c[2], c[4])]))
    mom = eval_at(all_r, all_c)
    reach, ext = reach_and_extent(mom)
    reach_row, ext_all = per_row(reach), float(ext.max())
    identity = (reach_row < opts.identity_radius) if opts.identity_radius > 0 else torch.zeros_like(reach_row, dtype=torch.bool)

    def pick(rows: Tensor, cols: Tensor) -> tuple[Tensor, ...]:
        ir = torch.searchsorted(all_r, rows).to(mom[0].device)
        ic = torch.searchsorted(all_c, cols).to(mom[0].device)
        return tuple(t.index_select(-2, ir).index_select(-1, ic) for t in mom)

    reasons = []
    err = 0.0
    if opts.grid is not None:
        grid = opts.grid
        reasons.append(f"grid {grid[0]}x{grid[1]} given")
    else:
        grid, met = (1, 1), False
        # rows that are blurred decide the grid; identity rows are not blurred at all
        keep = ~identity
        for grid, nr, nc, pr, pc in cands:
            node = pick(nr, nc)
            true = pick(pr, pc)
            ox, oy, s20, s11, s02 = node
            mx, my = _bilinear(ox, pr, pc, nr, nc), _bilinear(oy, pr, pc, nr, nc)
            e20 = _bilinear(s20 + ox * ox, pr, pc, nr, nc) - mx * mx
            e11 = _bilinear(s11 + ox * oy, pr, pc, nr, nc) - mx * my
            e02 = _bilinear(s02 + oy * oy, pr, pc, nr, nc) - my * my
            tx, ty, t20, t11, t02 = true
            ref = (t20 + t02) / 2 + _PIXEL_BOX_VAR
            e_mean = torch.sqrt((mx - tx) ** 2 + (my - ty) ** 2) / torch.sqrt(ref)
            e_cov = torch.sqrt((e20 - t20) ** 2 + 2 * (e11 - t11) ** 2 + (e02 - t02) ** 2) / ref
            e_all = per_row(torch.maximum(e_mean, e_cov))
            err = float(e_all[keep.to(e_all.device)].max()) if bool(keep.any()) else 0.0
            if err <= opts.tolerance:
                met = True
                break
        if grid == (1, 1) and met:
            reasons.append(f"grid 1x1: the PSF does not vary across the image (moment error {err:.2g})")
        elif met:
            reasons.append(f"grid {grid[0]}x{grid[1]}: the smallest whose bilinear interpolation keeps the moments "
                           f"within tolerance {opts.tolerance:g} (worst {err:.2g})")
        else:
            reasons.append(f"grid {grid[0]}x{grid[1]} (max_grid {opts.max_grid}): interpolated-moment error {err:.2g} "
                           f"> tolerance {opts.tolerance:g}")
    if opts.kernel_size is not None:
        k = opts.kernel_size
        reasons.append(f"kernel_size {k} given")
    else:
        needed = max(3, 2 * math.ceil(ext_all) + 1)
        cap = opts.max_kernel_size if opts.max_kernel_size % 2 else opts.max_kernel_size - 1
        k = min(needed, cap)
        reasons.append(f"kernel_size {k}: the largest PSF reaches {ext_all:.1f} px (|offset| + {opts.n_sigma:g}σ)"
                       + (f", capped from {needed}" if needed > k else ""))
    return _Settings(grid, k, identity.cpu(), "; ".join(reasons), err)


def _warp_mask(lens_ps: Lens, per_sample: bool, b: int) -> Tensor:
    e = lens_ps.E.detach()
    if per_sample:
        bs = tuple(lens_ps.batch_shape)
        return (torch.broadcast_to(e, bs).reshape(bs[0], -1) != 0).any(-1).cpu()
    return torch.full((b,), bool((e != 0).any()))


@dataclass(frozen=True)
class _RenderOptions:
    model: str = "auto"
    boundary: str = "reflect"
    grid: tuple[int, int] | None = None
    kernel_size: int | None = None
    tolerance: float = 0.1
    max_grid: int = 16
    max_kernel_size: int = 129
    n_sigma: float = 3.0
    identity_radius: float = 0.5
    window: str = "bilinear"
    psf_kwargs: tuple = ()
    exact_corners: bool = False

    @staticmethod
    def build(
        model: str = "auto",
        boundary: str = "reflect",
        grid: Any = None,
        kernel_size: int | None = None,
        tolerance: float = 0.1,
        max_grid: int = 16,
        max_kernel_size: int = 129,
        n_sigma: float = 3.0,
        identity_radius: float = 0.5,
        window: str = "bilinear",
        psf_kwargs: Mapping[str, Any] | None = None,
        exact_corners: bool = False,
    ) -> "_RenderOptions":
        from ._checks import check_pair

        check_choice("model", model, MODELS)
        check_choice("boundary", boundary, BOUNDARIES)
        check_choice("window", window, ("bilinear", "cosine", "none"))
        g = None if grid is None else check_pair("grid", grid)
        k = None if kernel_size is None else check_positive_int("kernel_size", kernel_size)
        tol = require_finite_float("tolerance", tolerance, positive=True)
        mg = check_positive_int("max_grid", max_grid)
        mk = check_positive_int("max_kernel_size", max_kernel_size, minimum=3)
        ns = require_finite_float("n_sigma", n_sigma, positive=True)
        ir = require_finite_float("identity_radius", identity_radius)
        if ir < 0:
            raise ValueError(f"identity_radius must be >= 0 px, got {ir}")
        kw = tuple(sorted((psf_kwargs or {}).items()))
        if not isinstance(exact_corners, bool):
            raise TypeError(f"exact_corners must be a bool, got {type(exact_corners).__name__}")
        return _RenderOptions(model, boundary, g, k, tol, mg, mk, ns, ir, window, kw, exact_corners)


def _choose_model(option: str, lens: Lens) -> str:
    if option != "auto":
        return option
    return "skew_normal" if bool((lens.F.detach() != 0).any()) else "gaussian"


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _corner_padding(image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[int, int]:
    """Padding (rows, cols) that puts the outermost nodes of ``grid`` on the image border.

    On a padded axis of ``n + 2P`` pixels with ``g`` nodes, node 0 sits at ``(n + 2P)/(2g) − 0.5``;
    it equals ``P`` (the original pixel 0) for ``P = (n − g) / (2(g − 1))`` (rounded up).
    """
    out = []
    for n, g in zip(image_size, grid):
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
        import torch.nn.functional as F

        py, px = self.pad_rc
        mode = {"zero": "constant", "reflect": "reflect", "replicate": "replicate", "circular": "circular"}[boundary]
        return F.pad(t, (px, px, py, py), mode=mode)

    def crop(self, t: Tensor) -> Tensor:
        py, px = self.pad_rc
        return t[..., py : t.shape[-2] - py, px : t.shape[-1] - px]


def _render(
    x: Tensor,
    lens: Lens,
    pixel_pitch: float,
    opts: _RenderOptions,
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
       ``[n, 1, gy, gx, K, K]``, grid and K from :func:`_fast_settings`) and one batched
       :class:`~svblur.operator.SpatiallyVaryingBlur` call, whose own fast paths make a
       non-varying field one convolution;
    4. the distortion warp runs only for samples with E != 0.
    """
    from .field import PSFField
    from .operator import SpatiallyVaryingBlur

    b, c, h, w = x.shape
    image_size = (h, w)
    grad_lens = _requires_grad(lens) and torch.is_grad_enabled()
    key = None
    if cache is not None and not grad_lens and apply is None:
        key = (tuple(x.shape), _compute_dtype(x.dtype), str(x.device))
        hit = cache.get(key)
        if hit is not None:
            plan, run = hit
            return (None if plan_only else run(x)), plan
    lens = lens.to(x.device)
    lens_ps, per_sample = _per_sample(lens, b)
    effects = active_effects(lens)
    model = _choose_model(opts.model, lens)
    apply_mask = torch.ones(b, dtype=torch.bool) if apply is None else apply.detach().cpu().bool().reshape(b)
    warped = apply_mask & _warp_mask(lens_ps, per_sample, b)
    plan = LensBlurPlan((b, c, h, w), effects, model, apply_mask.clone(), warped)
    if not bool(apply_mask.any()):
        plan.blurred = torch.zeros(b, dtype=torch.bool)
        plan.reason = "no sample selected: identity"
        return (None if plan_only else x), plan

    # lens rows of the selected samples
    sel = torch.nonzero(apply_mask).reshape(-1)
    lens_sel = _lens_rows(lens_ps, sel.to(lens_ps.device)) if per_sample and sel.numel() != b else lens_ps
    settings = _fast_settings(lens_sel, per_sample, image_size, pixel_pitch, opts, model)
    blurred = torch.zeros(b, dtype=torch.bool)
    if grad_lens:
        blurred[sel] = True  # no data-dependent shortcut when differentiating w.r.t. the lens
    else:
        ident = settings.identity if per_sample else settings.identity.expand(sel.numel())
        blurred[sel] = ~ident
    plan.blurred = blurred
    todo = blurred | warped
    if not bool(todo.any()):
        plan.reason = "every selected PSF is below the identity threshold and E = 0: identity"
        if key is not None:
            cache[key] = (plan, lambda t: t)
        return (None if plan_only else x), plan

    cdtype = _compute_dtype(x.dtype)
    psf_kwargs = dict(opts.psf_kwargs)
    reasons = [settings.reason]
    stages = []  # (sample indices or None for all, field or None, operator or None)
    if bool(blurred.any()):
        bidx = torch.nonzero(blurred).reshape(-1)
        n_b = bidx.numel()
        lens_b = _lens_rows(lens_ps, bidx.to(lens_ps.device)) if per_sample and n_b != b else lens_ps
        pad = _corner_padding(image_size, settings.grid) if opts.exact_corners else (0, 0)
        size_b = (h + 2 * pad[0], w + 2 * pad[1])
        fld = PSFField(lens_b, size_b, pixel_pitch, settings.grid, settings.kernel_size, model,
                       distortion="warp", dtype=cdtype, device=x.device, **psf_kwargs)
        if pad != (0, 0):
            reasons.append(f"exact_corners: padded by {pad[0]}x{pad[1]} px so the outermost nodes sit on the border")
            if bool(warped[bidx].any()):
                fld = _PaddedField(fld, PSFField(lens_b, image_size, pixel_pitch, (1, 1), 1, "gaussian",
                                                 distortion="warp", dtype=cdtype, device=x.device), pad)
            else:
                fld = _PaddedField(fld, None, pad)
        op = SpatiallyVaryingBlur(fld.kernels, boundary=opts.boundary, window=opts.window)
        oplan = op.plan((n_b, c) + size_b)
        plan.grid, plan.kernel_size = settings.grid, settings.kernel_size
        plan.path, plan.method, plan.est_seconds = oplan.path, oplan.method, oplan.est_seconds
        plan.n_kernels = fld.n_kernels_computed * max(1, math.prod(tuple(lens_b.batch_shape)))
        plan.settings = settings
        reasons.append(f"operator: {oplan.reason}")
        stages.append((None if n_b == b else bidx, fld, op))
    warp_only = warped & ~blurred
    if bool(warp_only.any()):
        reasons.append(f"{int(warp_only.sum())} sample(s) only warped (PSF below the identity threshold)")
        if not plan_only:
            widx = torch.nonzero(warp_only).reshape(-1)
            lens_w = _lens_rows(lens_ps, widx.to(lens_ps.device)) if per_sample and widx.numel() != b else lens_ps
            wfield = PSFField(lens_w, image_size, pixel_pitch, (1, 1), 1, "gaussian", distortion="warp",
                              dtype=cdtype, device=x.device)
            stages.append((None if widx.numel() == b else widx, wfield, None))
    plan.reason = "\n".join(reasons)
    boundary = opts.boundary

    def run(xin: Tensor) -> Tensor:
        out = xin.to(cdtype)
        for rows, fld_, op_ in stages:
            def stage(t: Tensor) -> Tensor:
                t = fld_.warp(t, boundary=boundary)
                if op_ is None:
                    return t
                if isinstance(fld_, _PaddedField):
                    return fld_.crop(op_(fld_.pad(t, boundary)))
                return op_(t)

            if rows is None:
                out = stage(out)
            else:
                dev = rows.to(out.device)
                out = out.index_copy(0, dev, stage(out.index_select(0, dev)))
        return out.to(xin.dtype)

    if key is not None and not plan_only:
        cache[key] = (plan, run)
    if plan_only:
        return None, plan
    return run(x), plan


def plan_lens_blur(
    shape: Sequence[int],
    lens: Lens,
    pixel_pitch: float,
    **options: Any,
) -> LensBlurPlan:
    """What :func:`lens_blur` will compute for an input of ``shape`` (no image work is done).

    ``options`` are those of :func:`lens_blur`. See :class:`LensBlurPlan`.
    """
    shape4 = _shape4(shape)
    opts = _RenderOptions.build(**options)
    dummy = torch.empty((shape4[0], shape4[1], shape4[2], shape4[3]), device="meta")
    _, plan = _render(_MetaShape(dummy), lens, require_finite_float("pixel_pitch", pixel_pitch, positive=True), opts,
                      plan_only=True)
    return plan


class _MetaShape:
    """A stand-in for the input when only planning: has shape, device and dtype."""

    def __init__(self, t: Tensor) -> None:
        self.shape = t.shape
        self.device = torch.device("cpu")
        self.dtype = torch.float32


def _shape4(shape: Sequence[int]) -> tuple[int, int, int, int]:
    s = tuple(int(v) for v in shape)
    if len(s) == 2:
        return (1, 1) + s  # type: ignore[return-value]
    if len(s) == 3:
        return (1,) + s  # type: ignore[return-value]
    if len(s) == 4:
        return s  # type: ignore[return-value]
    raise ValueError(f"shape must be (H, W), (C, H, W) or (B, C, H, W), got {shape!r}")


def lens_blur(
    x: Tensor,
    lens: Lens,
    pixel_pitch: float,
    *,
    model: str = "auto",
    boundary: str = "reflect",
    grid: Any = None,
    kernel_size: int | None = None,
    tolerance: float = 0.1,
    max_grid: int = 16,
    max_kernel_size: int = 129,
    identity_radius: float = 0.5,
    window: str = "bilinear",
    psf_kwargs: Mapping[str, Any] | None = None,
    exact_corners: bool = False,
) -> Tensor:
    """Blur ``x`` (HW, CHW or BCHW, returned in kind) as ``lens`` images it: warp, then blur.

    Parameters
    ----------
    x : Tensor
        Float image(s); float16/bfloat16 are computed in float32 and cast back, float64 stays
        float64. Device follows ``x``.
    lens : Lens
        Batch shape ``()`` (one lens), ``(C,)`` (per channel), ``(B,)`` or ``(B, 1)`` (per
        sample), ``(B, C)``. Differentiable w.r.t. fields that require grad.
    pixel_pitch : float
        Pixel pitch in mm; the optical axis is the image centre.
    model : {"auto", "gaussian", "skew_normal", "rays"}
        ``"auto"``: skew-normal kernels when coma (F ≠ 0) is present, Gaussian otherwise.
    boundary : {"zero", "reflect", "replicate", "circular"}
        Scene beyond the image (for the blur and the warp).
    grid, kernel_size : optional
        Fix the PSF-field grid and kernel size (otherwise
        :func:`~svblur.field.suggest_field_settings` chooses them from the lens, worst case
        over the batch).
    tolerance, max_grid, max_kernel_size
        Passed to ``suggest_field_settings``.
    identity_radius : float
        A sample whose PSF stays within this many pixels of its paraxial point everywhere
        (``|centroid offset| + 2σ``) is returned untouched (only warped if E ≠ 0). 0 disables.
    window : {"bilinear", "cosine", "none"}
        Operator window (``"bilinear"`` is the exact model; the others are cheaper
        approximations, see :func:`~svblur.operator.spatially_varying_blur`).
    psf_kwargs : mapping, optional
        Passed to :func:`~svblur.psf.psf_kernel` (e.g. ``wavelength``, ``variance_floor``).
    exact_corners : bool
        The operator's nodes sit at cell centres and its field is constant beyond the outermost
        ones, so a field-dependent blur falls short at the corners with few nodes (at 4x4: ~57 %
        of the corner size). ``True`` pads the image by the boundary mode so that the outermost
        nodes sit on the border, blurs, and crops: the field is interpolated up to the corners,
        for ``(1 + 1/(g − 1))²`` times the pixels.
    """
    xb, restore = to_bchw(x)
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    p = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    opts = _RenderOptions.build(model, boundary, grid, kernel_size, tolerance, max_grid, max_kernel_size,
                                3.0, identity_radius, window, psf_kwargs, exact_corners)
    out, _ = _render(xb, lens, p, opts)
    return restore(out)


# ----------------------------------------------------------------------------------------
# lens sources: Lens objects, presets, blur sizes
# ----------------------------------------------------------------------------------------
def _preset_lens(name: str) -> tuple[Lens, float]:
    from . import presets

    check_choice("lens", name, sorted(presets.PRESETS))
    lens = presets.PRESETS[name]()
    return lens, float(presets.SENSORS[name].pixel_pitch)


def _rescale_lens(lens: Lens, k: float) -> Lens:
    """The same optical system with every length multiplied by ``k``.

    Pixel blur is unchanged when the pixel pitch is scaled by ``k`` too: B (mm⁻³) scales as
    k⁻³, F as k⁻², C and D as k⁻¹, E is dimensionless (model.md §2.2 units). Used to put lenses
    specified for different pixel pitches on one common pitch.
    """
    if k == 1.0:
        return lens
    return lens.replace(
        B=lens.B / k**3, F=lens.F / k**2, C=lens.C / k, D=lens.D / k,
        aperture_radius=lens.aperture_radius * k, z1=lens.z1 * k, z2=lens.z2 * k,
    )


def _resolve_lens_pool(lenses: Any, pixel_pitch: float | None) -> tuple[Lens, float]:
    """A pool of lenses (Lens, preset name, or a sequence of them) as a Lens [N] on one pitch."""
    items = list(lenses) if isinstance(lenses, (list, tuple)) else [lenses]
    if not items:
        raise ValueError("lenses must not be empty")
    resolved: list[tuple[Lens, float | None]] = []
    for i, item in enumerate(items):
        if isinstance(item, str):
            lens, pitch = _preset_lens(item)
            resolved.append((lens, pitch if pixel_pitch is None else None))
        elif isinstance(item, Lens):
            if item.ndim > 1:
                raise ValueError(f"lenses[{i}] must have batch shape () or (N,), got {tuple(item.batch_shape)}")
            resolved.append((item, None))
        else:
            raise TypeError(f"lenses[{i}] must be a svblur.Lens or a preset name, got {type(item).__name__}")
    if pixel_pitch is None:
        pitches = [p for _, p in resolved if p is not None]
        if len(pitches) != len(resolved):
            raise ValueError("pixel_pitch (mm) is required for raw Lens objects (presets carry their own)")
        common = pitches[0]
    else:
        common = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    flat = []
    for lens, pitch in resolved:
        lens = lens.detach()
        if pitch is not None:
            lens = _rescale_lens(lens, common / pitch)
        if lens.ndim == 0:
            flat.append(lens.broadcast())
        else:
            flat.extend(lens[j] for j in range(lens.batch_shape[0]))
    return Lens.stack([l.broadcast() for l in flat]), common


def _apply_defocus_px(lens: Lens, defocus_px: Tensor, pixel_pitch: float) -> Lens:
    """Move the sensor of ``lens`` so that the defocus disk radius changes by ``defocus_px``.

    The defocus disk radius is ``(r − 1) M R / p`` (signed, :func:`lens_blur_sizes`), so the new
    sensor distance is ``z2' = z2 + defocus_px · p · z1 / (M R)`` (finite z1 only).
    """
    if not bool((defocus_px != 0).any()):
        return lens
    if not bool(torch.isfinite(lens.z1).all()):
        raise ValueError("a defocus offset needs a lens with finite z1 (the lens is focused at the front focal point)")
    m = lens.pupil_magnification.abs()
    z2 = lens.z2 + defocus_px.to(lens.z2.device) * pixel_pitch * lens.z1 / (m * lens.aperture_radius)
    if bool((z2 <= 0).any()):
        raise ValueError(f"defocus offset {defocus_px.min().item():.3g} px puts the sensor behind the exit pupil")
    return lens.replace(z2=z2)


# ----------------------------------------------------------------------------------------
# LensBlur: one fixed lens
# ----------------------------------------------------------------------------------------
class LensBlur(nn.Module):
    """Blur every input with one known lens (a fixed-lens ``nn.Module``).

    Parameters
    ----------
    lens : Lens, str or mapping
        * a :class:`~svblur.optics.Lens` (batch shape ``()``, ``(C,)`` per channel, or per
          sample ``(B,)``/``(B, 1)``/``(B, C)``); needs ``pixel_pitch``;
        * a preset name (``svblur.presets.PRESETS``), using its sensor's pixel pitch unless
          ``pixel_pitch`` is given;
        * a mapping of blur sizes (keys of :func:`blur_sizes_to_lens`: ``defocus``,
          ``spherical``, ``coma``, ``astigmatism``, ``field_curvature`` in px at the corner,
          ``distortion`` in %, ``f_number``, ``reference_f_number``): the lens is built for each
          input size so that the corner of *that* image sees these sizes.
    pixel_pitch : float, optional
        mm. For blur sizes it defaults to ``camera.pixel_pitch``.
    camera : VirtualCamera, optional
        Geometry for blur sizes.
    model, boundary, grid, kernel_size, tolerance, max_grid, max_kernel_size, identity_radius,
    window, psf_kwargs
        As for :func:`lens_blur`.

    Notes
    -----
    The PSF field and operator are cached per input size, dtype and device when the lens does
    not require grad. Lens tensors that require grad are differentiated through
    (``torch.autograd.gradcheck`` holds in float64).
    """

    def __init__(
        self,
        lens: Lens | str | Mapping[str, Any],
        pixel_pitch: float | None = None,
        *,
        camera: VirtualCamera | None = None,
        model: str = "auto",
        boundary: str = "reflect",
        grid: Any = None,
        kernel_size: int | None = None,
        tolerance: float = 0.1,
        max_grid: int = 16,
        max_kernel_size: int = 129,
        identity_radius: float = 0.5,
        window: str = "bilinear",
        psf_kwargs: Mapping[str, Any] | None = None,
        exact_corners: bool = False,
    ) -> None:
        super().__init__()
        self.options = _RenderOptions.build(model, boundary, grid, kernel_size, tolerance, max_grid,
                                            max_kernel_size, 3.0, identity_radius, window, psf_kwargs,
                                            exact_corners)
        self.camera = camera if camera is not None else VirtualCamera()
        self._cache: dict = {}
        self.blur_sizes: dict[str, Any] | None = None
        self.lens: Lens | None = None
        if isinstance(lens, str):
            lens_, pitch = _preset_lens(lens)
            self.lens = lens_
            self.pixel_pitch = pitch if pixel_pitch is None else require_finite_float("pixel_pitch", pixel_pitch,
                                                                                       positive=True)
        elif isinstance(lens, Lens):
            if pixel_pitch is None:
                raise ValueError("pixel_pitch (mm) is required with a Lens")
            self.lens = lens
            self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        elif isinstance(lens, Mapping):
            allowed = set(EFFECTS) | {"f_number", "reference_f_number"}
            unknown = set(lens) - allowed
            if unknown:
                raise ValueError(f"blur sizes: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
            self.blur_sizes = dict(lens)
            blur_sizes_to_lens((8, 8), camera=self.camera, **self.blur_sizes)  # validate now
            if pixel_pitch is not None:
                self.camera = VirtualCamera(require_finite_float("pixel_pitch", pixel_pitch, positive=True),
                                            self.camera.half_field_angle_deg, self.camera.pupil_magnification,
                                            self.camera.wavelength)
            self.pixel_pitch = self.camera.pixel_pitch
        else:
            raise TypeError(f"lens must be a Lens, a preset name or a mapping of blur sizes, got {type(lens).__name__}")
        if self.camera.wavelength is not None and "wavelength" not in dict(self.options.psf_kwargs):
            kw = dict(self.options.psf_kwargs)
            kw["wavelength"] = self.camera.wavelength
            self.options = _RenderOptions(**{**self.options.__dict__, "psf_kwargs": tuple(sorted(kw.items()))})

    def lens_for(self, image_size: tuple[int, int]) -> Lens:
        """The lens used for an input of spatial size ``image_size``."""
        if self.blur_sizes is not None:
            return blur_sizes_to_lens(tuple(image_size), camera=self.camera, **self.blur_sizes)
        assert self.lens is not None
        return self.lens

    def forward(self, x: Tensor) -> Tensor:
        xb, restore = to_bchw(x)
        out, _ = _render(xb, self.lens_for(tuple(xb.shape[-2:])), self.pixel_pitch, self.options, cache=self._cache)
        return restore(out)

    def __getstate__(self) -> dict:
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_cache"] = {}  # closures over fields do not pickle; rebuilt on first use
        return state

    def plan(self, x_or_shape: Tensor | Sequence[int]) -> LensBlurPlan:
        shape = _shape4(x_or_shape.shape if isinstance(x_or_shape, Tensor) else x_or_shape)
        dummy = _MetaShape(torch.empty(shape, device="meta"))
        return _render(dummy, self.lens_for(shape[2:]), self.pixel_pitch, self.options, plan_only=True)[1]

    def explain(self, x_or_shape: Tensor | Sequence[int]) -> str:
        """What this layer computes for an input (tensor or shape): effects, grid, kernel, cost."""
        return self.plan(x_or_shape).explain()

    def extra_repr(self) -> str:
        src = f"blur_sizes={self.blur_sizes}" if self.blur_sizes is not None else f"lens={self.lens!r}"
        return f"{src}, pixel_pitch={self.pixel_pitch:g}, model={self.options.model!r}, boundary={self.options.boundary!r}"


# ----------------------------------------------------------------------------------------
# RandomLensBlur: the kornia augmentation
# ----------------------------------------------------------------------------------------
_DEFAULT = object()


class RandomLensBlur(IntensityAugmentationBase2D):
    r"""Random, per-sample lens-aberration blur (a kornia intensity augmentation).

    Each sample draws its own lens from person-friendly parameters, converted to Seidel
    coefficients by :func:`blur_sizes_to_lens`; the whole batch is blurred by one batched
    operator call. Masks, boxes and keypoints pass untouched (intensity augmentation).

    Parameters
    ----------
    defocus : spec, default ``(-2.0, 2.0)``
        Defocus blur radius in px (signed: + sensor behind the focus).
    spherical : spec, default ``0.0``
        Spherical-aberration blur size in px.
    coma : spec, default ``(0.0, 1.0)``
        Coma blur size at the corner in px (+ tail away from the axis).
    astigmatism : spec, default ``(0.0, 1.5)``
        Astigmatic blur size at the corner in px.
    field_curvature : spec, default ``(0.0, 1.5)``
        Field-curvature blur radius at the corner in px.
    distortion : spec, default ``0.0``
        Distortion at the corner in % (+ pincushion, − barrel).
    f_number : spec, default ``2.8``
        Working f-number (affects the blur only with ``reference_f_number``, or through the
        diffraction floor when ``camera.wavelength`` is set).
    reference_f_number : float, optional
        The f-number at which the sizes above are given; each sample's ``f_number`` then
        rescales them as a lens stopped up or down does (:func:`blur_sizes_to_lens`).
    lenses : Lens, str or sequence, optional
        Instead of drawn sizes: a pool of lenses (Lens objects, preset names, or a Lens with
        batch shape ``(N,)``) from which each sample picks one uniformly; ``defocus`` then
        adds a defocus offset in px to the picked lens (the other sizes must be 0).
        Lenses with different pixel pitches are rescaled to ``pixel_pitch``
        (default: the first preset's).
    pixel_pitch : float, optional
        mm; with ``lenses``, the common pitch; with sizes, overrides ``camera.pixel_pitch``.
    camera : VirtualCamera, optional
        Geometry for the sizes (pixel pitch, field angle, wavelength).
    model, boundary, grid, kernel_size, tolerance, max_grid, max_kernel_size, identity_radius, window, psf_kwargs
        As for :func:`lens_blur`, except the defaults ``tolerance=0.25``, ``max_grid=4`` and
        ``psf_kwargs={"supersample": 4}`` (this layer runs every training step: speed first;
        see ``docs/augmentation.md`` for what ``max_grid`` does at the corners).
    generator : torch.Generator, optional
        Source of every random draw (the ``p`` gate and the parameters). ``None``: torch's
        default CPU generator (reproducible under ``torch.manual_seed``).
    p : float
        Probability of blurring each sample (default 0.5, like kornia's blurs).
    same_on_batch : bool
        One draw (gate and lens) shared by the whole batch.
    keepdim : bool
        Return the input's rank (kornia semantics).

    Spec for each parameter: a number (fixed), a pair ``(low, high)`` (uniform), a mapping
    (``{"uniform": (lo, hi)}``, ``{"loguniform": ...}``, ``{"normal": (mean, std)}``,
    ``{"choice": [...]}`` with optional ``"p"`` (probability the effect is present) and
    ``"random_sign"``), or a callable ``f(n, generator) -> Tensor[n]``. See
    :class:`EffectDistribution`.

    Notes
    -----
    The drawn parameters are in ``self._params`` (kornia convention) as float64 tensors
    ``[B]`` named after the arguments (``lens_index`` and ``defocus`` with ``lenses``), plus
    ``batch_prob``; ``aug(x, params=aug._params)`` replays a call bit-identically.

    DataLoader workers: with ``generator=None`` each worker's torch RNG is seeded differently by
    the DataLoader, so draws differ between workers. With a ``generator``, every worker starts
    from a copy of the same generator state; reseed it per worker, e.g.
    ``DataLoader(..., worker_init_fn=svblur.augmentation.seed_worker)`` (which reseeds every
    RandomLensBlur reachable from the worker's dataset with the worker's seed) or
    ``aug.reseed(torch.utils.data.get_worker_info().seed)``.

    Examples
    --------
    >>> aug = RandomLensBlur(defocus=(0.0, 2.0), p=1.0, generator=torch.Generator().manual_seed(0))
    >>> x = torch.rand(4, 3, 64, 64)
    >>> y = aug(x)
    >>> torch.equal(aug(x, params=aug._params), y)
    True
    """

    def __init__(
        self,
        defocus: Any = (-2.0, 2.0),
        spherical: Any = 0.0,
        coma: Any = _DEFAULT,
        astigmatism: Any = _DEFAULT,
        field_curvature: Any = _DEFAULT,
        distortion: Any = 0.0,
        f_number: Any = 2.8,
        *,
        reference_f_number: float | None = None,
        lenses: Any = None,
        pixel_pitch: float | None = None,
        camera: VirtualCamera | None = None,
        model: str = "auto",
        boundary: str = "reflect",
        grid: Any = None,
        kernel_size: int | None = None,
        tolerance: float = 0.25,
        max_grid: int = 4,
        max_kernel_size: int = 129,
        identity_radius: float = 0.5,
        window: str = "bilinear",
        psf_kwargs: Mapping[str, Any] | None = None,
        exact_corners: bool = False,
        generator: torch.Generator | None = None,
        p: float = 0.5,
        same_on_batch: bool = False,
        keepdim: bool = False,
    ) -> None:
        if psf_kwargs is None:
            # a fixed 4x4 sub-pixel integration: within 0.3 % of the 8x8 rendering at the peak for
            # the default ranges, and cheaper than the per-kernel automatic choice (up to 8x8)
            psf_kwargs = {"supersample": 4}
        p = require_finite_float("p", p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        super().__init__(p=p, same_on_batch=same_on_batch, keepdim=keepdim)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator
        self.options = _RenderOptions.build(model, boundary, grid, kernel_size, tolerance, max_grid,
                                            max_kernel_size, 3.0, identity_radius, window, psf_kwargs,
                                            exact_corners)
        self.camera = camera if camera is not None else VirtualCamera()
        if lenses is not None:
            for name, v in (("coma", coma), ("astigmatism", astigmatism), ("field_curvature", field_curvature)):
                if v is not _DEFAULT and not EffectDistribution.parse(name, v).always_zero:
                    raise ValueError(f"with lenses=, {name} must be 0 (only a defocus offset can be drawn)")
            for name, v in (("spherical", spherical), ("distortion", distortion)):
                if not EffectDistribution.parse(name, v).always_zero:
                    raise ValueError(f"with lenses=, {name} must be 0 (only a defocus offset can be drawn)")
            self.lens_pool, self.pixel_pitch = _resolve_lens_pool(lenses, pixel_pitch)
            self.sampler = LensParameterSampler(defocus=defocus)
        else:
            self.lens_pool = None
            self.sampler = LensParameterSampler(
                defocus=defocus,
                spherical=spherical,
                coma=(0.0, 1.0) if coma is _DEFAULT else coma,
                astigmatism=(0.0, 1.5) if astigmatism is _DEFAULT else astigmatism,
                field_curvature=(0.0, 1.5) if field_curvature is _DEFAULT else field_curvature,
                distortion=distortion,
                f_number=f_number,
            )
            if pixel_pitch is not None:
                self.camera = VirtualCamera(require_finite_float("pixel_pitch", pixel_pitch, positive=True),
                                            self.camera.half_field_angle_deg, self.camera.pupil_magnification,
                                            self.camera.wavelength)
            self.pixel_pitch = self.camera.pixel_pitch
        self.reference_f_number = (
            None if reference_f_number is None else require_finite_float("reference_f_number", reference_f_number,
                                                                         positive=True)
        )
        if self.camera.wavelength is not None and "wavelength" not in dict(self.options.psf_kwargs):
            kw = dict(self.options.psf_kwargs)
            kw["wavelength"] = self.camera.wavelength
            self.options = _RenderOptions(**{**self.options.__dict__, "psf_kwargs": tuple(sorted(kw.items()))})
        self.last_plan: LensBlurPlan | None = None

    # -- randomness --------------------------------------------------------------------------
    def reseed(self, seed: int) -> None:
        """Reseed this layer's generator (or torch's default one when ``generator=None``)."""
        if self.generator is not None:
            self.generator.manual_seed(int(seed))
        else:
            torch.manual_seed(int(seed))

    def _draw_gate(self, b: int) -> Tensor:
        g = self.generator
        if self.p_batch == 1:
            batch = torch.ones(1)
        elif self.p_batch == 0:
            batch = torch.zeros(1)
        else:
            batch = (torch.rand(1, generator=g, device=g.device if g else "cpu").cpu() < self.p_batch).float()
        if self.p == 1:
            elem = torch.ones(b)
        elif self.p == 0:
            elem = torch.zeros(b)
        elif self.same_on_batch:
            elem = (torch.rand(1, generator=g, device=g.device if g else "cpu").cpu() < self.p).float().expand(b)
        else:
            elem = (torch.rand(b, generator=g, device=g.device if g else "cpu").cpu() < self.p).float()
        return (batch * elem).to(self.dtype if self.dtype.is_floating_point else torch.float32)

    def generate_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        b = int(batch_shape[0])
        params = self.sampler(b, generator=self.generator, same_on_batch=self.same_on_batch)
        if self.lens_pool is not None:
            n = self.lens_pool.batch_shape[0]
            g = self.generator
            m = 1 if self.same_on_batch and b > 0 else b
            idx = torch.randint(n, (m,), generator=g, device=g.device if g else "cpu").cpu()
            params = {"lens_index": idx.expand(b).clone() if m != b else idx, "defocus": params["defocus"]}
        return params

    def forward_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        gate = self._draw_gate(int(batch_shape[0]))
        params = self.generate_parameters(batch_shape)
        params["batch_prob"] = gate
        params["forward_input_shape"] = torch.tensor(tuple(batch_shape), dtype=torch.long)
        return params

    # -- lens from parameters ----------------------------------------------------------------
    def lens_from_params(self, params: Mapping[str, Tensor], image_size: tuple[int, int]) -> Lens:
        """The per-sample lens ``[B]`` these parameters describe for an image of ``image_size``."""
        if self.lens_pool is not None:
            if "lens_index" not in params:
                raise ValueError("params must contain 'lens_index' (this layer draws from a lens pool)")
            idx = params["lens_index"].detach().cpu().long()
            lens = self.lens_pool[idx]
            return _apply_defocus_px(lens, params.get("defocus", torch.zeros(idx.numel())).detach().cpu().double(),
                                     self.pixel_pitch)
        missing = [k for k in LensParameterSampler.names if k not in params]
        if missing:
            raise ValueError(f"params is missing {missing}; expected keys {list(LensParameterSampler.names)}")
        kw = {k: params[k].to(torch.float64) for k in EFFECTS}
        return blur_sizes_to_lens(
            tuple(image_size), f_number=params["f_number"].to(torch.float64),
            reference_f_number=self.reference_f_number, camera=self.camera, **kw,
        )

    def apply_transform(
        self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any], transform: Tensor | None = None
    ) -> Tensor:
        b = input.shape[0]
        image_size = (int(input.shape[-2]), int(input.shape[-1]))
        lens = self.lens_from_params(params, image_size)
        gate = params.get("batch_prob")
        apply = None if gate is None or (self.p == 1.0 and self.p_batch == 1.0) else (gate.detach().cpu() > 0.5)
        if self.same_on_batch and b > 1:
            lens = lens[0]  # one shared field, broadcast by the operator
        out, plan = _render(input, lens, self.pixel_pitch, self.options, apply=apply)
        self.last_plan = plan
        return out

    # -- reporting ---------------------------------------------------------------------------
    def plan(self, x_or_shape: Tensor | Sequence[int], params: Mapping[str, Tensor] | None = None) -> LensBlurPlan:
        """What a call on this input computes: for ``params`` if given, else the worst case.

        The worst case puts every effect at the largest magnitude its spec allows, on every
        sample (so it bounds the grid and kernel size of any draw).
        """
        shape = _shape4(x_or_shape.shape if isinstance(x_or_shape, Tensor) else x_or_shape)
        b = shape[0]
        if params is None:
            if self.lens_pool is not None:
                worst = self.sampler.worst_case()["defocus"]
                n = self.lens_pool.batch_shape[0]
                idx = torch.arange(b) % n
                params = {"lens_index": idx, "defocus": torch.full((b,), worst, dtype=torch.float64)}
            else:
                worst = self.sampler.worst_case()
                params = {k: torch.full((b,), float(v), dtype=torch.float64) for k, v in worst.items()}
        lens = self.lens_from_params(params, shape[2:])
        gate = params.get("batch_prob")
        apply = None if gate is None else (gate.detach().cpu() > 0.5)
        if self.same_on_batch and b > 1:
            lens = lens[0]
        dummy = _MetaShape(torch.empty(shape, device="meta"))
        return _render(dummy, lens, self.pixel_pitch, self.options, apply=apply, plan_only=True)[1]

    def explain(self, x_or_shape: Tensor | Sequence[int], params: Mapping[str, Tensor] | None = None) -> str:
        """Say what a call computes for this input (worst case over the ranges, or ``params``)."""
        head = [f"RandomLensBlur(p={self.p}, same_on_batch={self.same_on_batch}): draws "
                + (f"a lens from a pool of {self.lens_pool.batch_shape[0]}, defocus offset "
                   f"{self.sampler.distributions['defocus'].describe()}" if self.lens_pool is not None else
                   ", ".join(f"{k} {v}" for k, v in self.sampler.describe().items()))]
        head.append("worst case over the ranges:" if params is None else "for the given parameters:")
        return "\n".join(head) + "\n" + self.plan(x_or_shape, params).explain()

    def __repr__(self) -> str:
        src = (f"lenses={self.lens_pool.batch_shape[0]}" if self.lens_pool is not None else
               ", ".join(f"{k}={v}" for k, v in self.sampler.describe().items()))
        return (f"RandomLensBlur({src}, model={self.options.model!r}, boundary={self.options.boundary!r}, "
                f"p={self.p}, same_on_batch={self.same_on_batch}, keepdim={self.keepdim})")


def seed_worker(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=seed_worker)``: give every worker its own lens draws.

    Reseeds the generator of every :class:`RandomLensBlur` reachable from the worker's dataset
    (its attributes, and modules inside them) with the worker's seed (``base_seed +
    worker_id``, different per worker and per epoch), offset by the layer's index.
    """
    info = torch.utils.data.get_worker_info()
    if info is None:
        return
    found = []
    seen: set[int] = set()

    def visit(obj: Any, depth: int) -> None:
        if id(obj) in seen or depth > 3:
            return
        seen.add(id(obj))
        if isinstance(obj, RandomLensBlur):
            found.append(obj)
        if isinstance(obj, nn.Module):
            for m in obj.modules():
                if isinstance(m, RandomLensBlur) and id(m) not in seen:
                    seen.add(id(m))
                    found.append(m)
            return
        if isinstance(obj, (list, tuple)):
            for v in obj:
                visit(v, depth + 1)
        elif isinstance(obj, dict):
            for v in obj.values():
                visit(v, depth + 1)
        elif hasattr(obj, "__dict__"):
            for v in vars(obj).values():
                visit(v, depth + 1)

    visit(info.dataset, 0)
    for i, aug in enumerate(found):
        if aug.generator is not None:
            aug.generator.manual_seed((info.seed + 7919 * i) % 2**63)
