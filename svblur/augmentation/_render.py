"""The lens-blur renderer behind :mod:`svblur.augmentation` (and ``svblur-simulate``).

``lens_blur(x, lens, pixel_pitch)`` blurs a batch with per-sample lenses in one batched
operator call, simulating only what the input calls for; ``plan_lens_blur`` says what that call
will compute (:class:`LensBlurPlan`, ``explain()``). The field settings are chosen for the whole
batch at once (``_fast_settings``: the criterion of :func:`svblur.field.suggest_field_settings`,
evaluated batched), the per-sample PSF fields are :class:`svblur.field.PSFField` kernels
``[n, 1, gy, gx, K, K]`` and the blur is one :class:`svblur.operator.SpatiallyVaryingBlur` call.
The layers (:class:`~svblur.augmentation.LensBlur`, :class:`~svblur.augmentation.RandomLensBlur`)
are thin modules around these functions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from .._checks import check_choice, check_positive_int, compute_dtype, require_finite_float, shape4, to_bchw
from .blur_sizes import EFFECTS
from ..optics.lens import LENS_FIELDS, Lens

__all__ = ["LensBlurPlan", "lens_blur", "plan_lens_blur", "active_effects"]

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
    from ..optics.moments import psf_moments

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
        from .._checks import check_pair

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
    from ..field.field import PSFField
    from ..operator.blur import SpatiallyVaryingBlur

    b, c, h, w = x.shape
    image_size = (h, w)
    grad_lens = _requires_grad(lens) and torch.is_grad_enabled()
    key = None
    if cache is not None and not grad_lens and apply is None:
        key = (tuple(x.shape), compute_dtype(x.dtype), str(x.device))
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

    cdtype = compute_dtype(x.dtype)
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
    opts = _RenderOptions.build(**options)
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
