"""Pixel integration: the one renderer behind the Gaussian and skew-normal kernels.

Every kernel is *integrated over each pixel*, not point-sampled, so a PSF narrower than a
pixel still lands in the right pixels with the right mass. A density is evaluated on an s×s
sub-pixel grid and summed per pixel, with the sub-pixel box (variance h²/12, h = 1/s) added to
its covariance first. For the skew normal this is exact in distribution: an SN plus an
independent Gaussian is an SN with the same η and Ω + Ψ (``docs/model.md`` §5).
``supersample=None`` picks s per kernel from its narrowest width (s = 1 once σ ≥ 0.75 px, up
to 8), so broad kernels cost one evaluation per pixel, and narrow ones are rendered on a small
window around their centre.

Kernels are ``[..., K, K]``; pixel (i, j) sits at offset ``(j − K//2, i − K//2)`` pixels from
the kernel centre (columns follow x, rows follow y). Each kernel is normalised over its
support, so it sums to 1. Log-densities are shifted by their per-kernel maximum before
exponentiation, so a PSF far off the support never underflows to 0/0.
"""
from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from .._checks import broadcast_shapes, check_finite, check_kernel_size, check_supersample

__all__ = [
    "MAX_SUPERSAMPLE",
    "PIXEL_BOX_VARIANCE",
    "PIXEL_INTEGRATION_FLOOR",
    "render_bucketed",
    "check_size",
    "check_mean_cov",
    "cov_parts",
    "clamp_psd",
    "sym_eig",
]

#: Largest automatic sub-pixel factor.
MAX_SUPERSAMPLE = 8
#: Variance (px²) of the unit pixel box, 1/12: what pixel integration adds to any PSF.
PIXEL_BOX_VARIANCE = 1.0 / 12.0
#: Smallest variance (px²) that s = MAX_SUPERSAMPLE sub-sampling integrates without aliasing:
#: (h/2)² with h = 1/MAX_SUPERSAMPLE. Always added by :func:`~svblur.psf.psf_kernel`.
PIXEL_INTEGRATION_FLOOR = (0.5 / MAX_SUPERSAMPLE) ** 2
_SQRT_HALF = math.sqrt(0.5)
_LOG_FLOOR = -80.0


# ----------------------------------------------------------------------------- 2x2 helpers
def sym_eig(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """Smallest and largest eigenvalue of [[a, b], [b, c]] (safe gradient at a = c, b = 0)."""
    m = 0.5 * (a + c)
    dd = (0.5 * (a - c)) ** 2 + b * b
    pos = dd > 0
    d = torch.where(pos, torch.sqrt(torch.where(pos, dd, torch.ones_like(dd))), torch.zeros_like(dd))
    return m - d, m + d


def clamp_psd(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Raise negative eigenvalues of [[a, b], [b, c]] to 0 (float rounding at a line focus)."""
    lo, hi = sym_eig(a, b, c)
    neg = lo < 0
    if not bool(neg.any()):
        return a, b, c
    # Σ − λ_min v vᵀ with v vᵀ = (λ_max I − Σ)/(λ_max − λ_min); isotropic negative Σ -> 0.
    gap = hi - lo
    ok = gap > 0
    g = torch.where(ok, gap, torch.ones_like(gap))
    lo_c = torch.where(neg, lo, torch.zeros_like(lo))
    a2 = torch.where(ok, a - lo_c * (hi - a) / g, a - lo_c)
    c2 = torch.where(ok, c - lo_c * (hi - c) / g, c - lo_c)
    b2 = torch.where(ok, b + lo_c * b / g, b)
    hi_neg = neg & (hi < 0)
    zero = torch.zeros_like(a)
    return torch.where(hi_neg, zero, a2), torch.where(hi_neg, zero, b2), torch.where(hi_neg, zero, c2)


def _inv2(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    det = a * c - b * b
    return c / det, -b / det, a / det


def cov_parts(cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The three entries (a, b, c) of a symmetric ``[..., 2, 2]`` matrix [[a, b], [b, c]]."""
    return cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]


def _auto_supersample(min_var: Tensor) -> Tensor:
    """Sub-pixel factor per kernel: the smallest power of two with σ_min·s ≥ 3/4, at most 8.

    With the sub-pixel box added, σ_eff ≥ 0.8 h (h = 1/s), where the aliasing of the
    sub-sample sum is below 4e-6 (Poisson summation: exp(−2π²σ_eff²/h²)). Below
    σ = 0.75/8 px the floor PIXEL_INTEGRATION_FLOOR keeps it below 1.5e-3.
    """
    sigma = torch.sqrt(min_var.detach().double().clamp_min(0.0))
    # Powers of two only, so a batch splits into at most four groups.
    e = torch.ceil(torch.log2(0.75 / sigma.clamp_min(0.75 / MAX_SUPERSAMPLE))).clamp_min(0.0)
    return (2 ** e).clamp(1, MAX_SUPERSAMPLE).to(torch.int64)


def check_size(size: object, name: str = "size") -> int:
    """The kernel side K, an int in [1, MAX_KERNEL_SIZE] (``ValueError``/``TypeError`` naming ``name`` otherwise)."""
    return check_kernel_size(name, size)


def _check_tail(name: str, t: object, tail: tuple[int, ...]) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if t.ndim < len(tail) or tuple(t.shape[-len(tail):]) != tail:
        raise ValueError(f"{name} must have shape [..., {', '.join(map(str, tail))}], got {tuple(t.shape)}")
    return check_finite(name, t)


def check_mean_cov(mean: object, cov: object) -> tuple[Tensor, Tensor]:
    """Validate a mean ``[..., 2]`` and covariance ``[..., 2, 2]`` pair (floating, finite, broadcastable)."""
    m = _check_tail("mean", mean, (2,))
    c = _check_tail("cov", cov, (2, 2))
    try:
        broadcast_shapes(m.shape[:-1], c.shape[:-2])
    except RuntimeError as err:
        raise ValueError(f"mean {tuple(m.shape)} and cov {tuple(c.shape)} batch shapes must broadcast") from err
    return m, c


# ----------------------------------------------------------------------------- renderer
def _render(
    mean: Tensor,
    inv_a: Tensor,
    inv_b: Tensor,
    inv_c: Tensor,
    slant: Tensor | None,
    size: int,
    s: int,
) -> Tensor:
    """Pixel sums of exp(log-density) on an s×s sub-grid, normalised per kernel.

    ``mean`` [N, 2] px offset of the density's location; ``inv_*`` [N] the inverse of the
    (box-corrected) covariance-like matrix; ``slant`` [N, 2] or None: the SN term
    log Φ(slantᵀ z). Chunked over kernels so at most ~8M sub-samples are alive at once.
    """
    n = mean.shape[0]
    fine = size * s
    chunk = max(1, (1 << 23) // (fine * fine))
    if n > chunk:
        parts = [
            _render(mean[i:i + chunk], inv_a[i:i + chunk], inv_b[i:i + chunk], inv_c[i:i + chunk],
                    None if slant is None else slant[i:i + chunk], size, s)
            for i in range(0, n, chunk)
        ]
        return torch.cat(parts, 0)
    dtype, device = mean.dtype, mean.device
    half = size // 2
    pix = torch.arange(size, dtype=dtype, device=device) - half
    sub = (torch.arange(s, dtype=dtype, device=device) + 0.5) / s - 0.5
    grid = (pix[:, None] + sub[None, :]).reshape(-1)  # K*s sub-sample coordinates, pixel-major
    dx = grid[None, :] - mean[:, 0:1]  # [N, Ks]
    dy = grid[None, :] - mean[:, 1:2]
    # -1/2 (a dx² + 2b dx dy + c dy²) as a broadcast sum plus a batched outer product.
    base = (-0.5 * inv_a[:, None] * dx * dx)[:, None, :] + (-0.5 * inv_c[:, None] * dy * dy)[:, :, None]
    logd = torch.baddbmm(base, dy[:, :, None], (-inv_b[:, None] * dx)[:, None, :])  # [N, Ks(y), Ks(x)]
    # Shift by the maximum (no underflow to 0/0) and stop at e^-80 of the peak: exp's slow
    # underflow path costs 10x, and what lies below is negligible in a unit-sum kernel.
    logd = (logd - logd.detach().amax(dim=(1, 2), keepdim=True)).clamp_min(_LOG_FLOOR)
    if slant is None:
        vals = torch.exp(logd)
    else:
        arg = (slant[:, 0:1] * dx)[:, None, :] + (slant[:, 1:2] * dy)[:, :, None]
        # Φ(z) = erfc(−z/√2)/2: accurate in the lower tail and ~3x faster than ndtr on CPU.
        vals = torch.exp(logd) * (0.5 * torch.erfc(arg * (-_SQRT_HALF)))
        tot = vals.detach().sum(dim=(1, 2))
        bad = ~(tot > 1e-30)
        if bool(bad.any()):  # the skewed factor underflowed where the Gaussian peaks: log domain
            lg = logd + torch.special.log_ndtr(arg)
            lg = torch.exp(lg - lg.detach().amax(dim=(1, 2), keepdim=True))
            vals = torch.where(bad[:, None, None], lg, vals)
    if s > 1:
        vals = vals.reshape(n, size, s, size, s).sum(dim=(2, 4))
    return vals / vals.sum(dim=(1, 2), keepdim=True)


def _identity(t: Tensor) -> Tensor:
    return t


def _rows(t: Tensor, index: Tensor) -> Tensor:
    return t[index]


_HALF_WIDTH_CLASSES = (1, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64, 91, 128, 181, 256)


def render_bucketed(
    mean: Tensor,
    cov_a: Tensor,
    cov_b: Tensor,
    cov_c: Tensor,
    eta: Tensor | None,
    size: int,
    supersample: int | None,
    sharp_var: Tensor,
) -> Tensor:
    """Render N kernels in groups of equal sub-pixel factor and window (a loop over groups).

    Kernels narrower than the support are rendered on a window around their location
    (half-width 5σ_max + 5|η|, rounded up to one of ``_HALF_WIDTH_CLASSES``; the mass beyond
    is < 1e-6) and placed into the K×K support, which keeps sub-pixel PSFs cheap at s = 8.
    The groups are at most 4 factors × a few width classes, never one per kernel.
    """
    n = mean.shape[0]
    dev = mean.device
    out = torch.zeros(n, size, size, dtype=mean.dtype, device=dev)
    if n == 0:
        return out
    if supersample is None:
        s_all = _auto_supersample(sharp_var)
    else:
        s_all = torch.full((n,), check_supersample("supersample", supersample, size), dtype=torch.int64, device=dev)
    half = size // 2
    box = PIXEL_BOX_VARIANCE / s_all.to(mean.dtype) ** 2  # the sub-pixel box, h²/12
    a, b, c = cov_a + box, cov_b, cov_c + box
    ia, ib, ic = _inv2(a, b, c)
    slant = None
    reach = torch.zeros(n, dtype=torch.float64, device=dev)
    if eta is not None:
        # a = Ω⁻¹η / sqrt(1 − ηᵀΩ⁻¹η): the Azzalini slant in unscaled coordinates.
        wx = ia * eta[:, 0] + ib * eta[:, 1]
        wy = ib * eta[:, 0] + ic * eta[:, 1]
        quad = (eta[:, 0] * wx + eta[:, 1] * wy).clamp(max=1.0 - 1e-12)
        root = torch.sqrt(1.0 - quad)
        slant = torch.stack((wx / root, wy / root), dim=-1)
        reach = 5.0 * eta.detach().double().norm(dim=-1)
    # Window half-width per kernel: pixels within 5σ (+ the SN tail) of the rounded location.
    _, hi = sym_eig(a.detach().double(), b.detach().double(), c.detach().double())
    hw_need = torch.ceil(5.0 * torch.sqrt(hi.clamp_min(0.0)) + reach).clamp_min(1.0)
    classes = torch.tensor(_HALF_WIDTH_CLASSES, dtype=torch.float64, device=dev)
    hw = classes[torch.searchsorted(classes, hw_need.clamp(max=classes[-1]))].to(torch.int64)
    centre = torch.round(mean.detach())
    windowed = (2 * hw + 1 < size) & (centre.abs().amax(-1) <= (half - hw).to(centre.dtype))
    hw = torch.where(windowed, hw, torch.zeros_like(hw))  # 0 marks "whole support"
    key = s_all * 1024 + hw
    keys = key.unique().tolist()
    for kv in keys:
        sv, hv = divmod(int(kv), 1024)
        idx = None if len(keys) == 1 else (key == kv).nonzero(as_tuple=True)[0]
        sel = _identity if idx is None else functools.partial(_rows, index=idx)
        sl = None if slant is None else sel(slant)
        if hv == 0:
            k = _render(sel(mean), sel(ia), sel(ib), sel(ic), sl, size, sv)
        else:
            w = 2 * hv + 1
            ctr = sel(centre)
            local = _render(sel(mean) - ctr, sel(ia), sel(ib), sel(ic), sl, w, sv)
            ci = ctr.to(torch.int64)
            ar = torch.arange(w, device=dev)[None, :]
            rows = ci[:, 1:2] + half - hv + ar
            cols = ci[:, 0:1] + half - hv + ar
            flat = (rows[:, :, None] * size + cols[:, None, :]).reshape(-1, w * w)
            k = torch.zeros(flat.shape[0], size * size, dtype=mean.dtype, device=dev)
            k = k.scatter(1, flat, local.reshape(-1, w * w)).reshape(-1, size, size)
        out = k if idx is None else out.index_put((idx,), k)
    return out
