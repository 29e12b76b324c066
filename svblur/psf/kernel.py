"""PSF shapes on a pixel grid: Gaussian (Eq. 21), skew-normal (Eq. 22–28, corrected), rays.

Every kernel here is *integrated over each pixel*, not point-sampled, so a PSF narrower than a
pixel still lands in the right pixels with the right mass:

* Gaussian and skew-normal kernels are evaluated on an s×s sub-pixel grid and summed per
  pixel, with the sub-pixel box (variance h²/12, h = 1/s) added to the covariance first. For
  the skew normal this is exact in distribution: an SN plus an independent Gaussian is an SN
  with the same η and Ω + Ψ (``docs/model.md`` §5). ``supersample=None`` picks s per kernel
  from its narrowest width (s = 1 once σ ≥ 0.75 px, up to 8), so broad kernels cost one
  evaluation per pixel, and narrow ones are rendered on a small window around their centre.
* Ray kernels splat each traced ray bilinearly onto an s×s sub-pixel grid and sum per pixel.

Kernels are ``[..., K, K]``; pixel (i, j) sits at offset ``(j − K//2, i − K//2)`` pixels from
the kernel centre (columns follow x, rows follow y). Each kernel is normalised over its
support, so it sums to 1. Log-densities are shifted by their per-kernel maximum before
exponentiation, so a PSF far off the support never underflows to 0/0.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import (
    _show,
    as_float64,
    check_choice,
    check_finite,
    check_positive_int,
    check_range,
)
from ..optics.moments import PSFMoments, psf_moments
from ..optics.lens import Lens
from ..optics.trace import pupil_quadrature, ray_map

__all__ = [
    "gaussian_kernel",
    "fit_skew_normal",
    "SkewNormalFit",
    "skew_normal_kernel",
    "rasterize_spots",
    "psf_kernel",
    "PSFInfo",
    "PHI_SN",
    "DEFAULT_WAVELENGTH",
    "MAX_SUPERSAMPLE",
    "PIXEL_INTEGRATION_FLOOR",
]

#: Third cumulant of |Z|, Z ~ N(0, 1): κ₃ = √(2/π)(4/π − 1) = 0.2180136 (Eq. 28's φ).
PHI_SN = math.sqrt(2.0 / math.pi) * (4.0 / math.pi - 1.0)
#: Wavelength (mm) used for the diffraction floor when none is given: 550 nm.
DEFAULT_WAVELENGTH = 550e-6
#: Largest automatic sub-pixel factor.
MAX_SUPERSAMPLE = 8
#: Smallest variance (px²) that s = MAX_SUPERSAMPLE sub-sampling integrates without aliasing:
#: (h/2)² with h = 1/MAX_SUPERSAMPLE. Always added by :func:`psf_kernel`.
PIXEL_INTEGRATION_FLOOR = (0.5 / MAX_SUPERSAMPLE) ** 2
_TWO_OVER_PI = 2.0 / math.pi
_SQRT_HALF = math.sqrt(0.5)
_LOG_FLOOR = -80.0


# ----------------------------------------------------------------------------- 2x2 helpers
def _sym_eig_min(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """Smallest and largest eigenvalue of [[a, b], [b, c]] (safe gradient at a = c, b = 0)."""
    m = 0.5 * (a + c)
    dd = (0.5 * (a - c)) ** 2 + b * b
    pos = dd > 0
    d = torch.where(pos, torch.sqrt(torch.where(pos, dd, torch.ones_like(dd))), torch.zeros_like(dd))
    return m - d, m + d


def _clamp_psd(a: Tensor, b: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Raise negative eigenvalues of [[a, b], [b, c]] to 0 (float rounding at a line focus)."""
    lo, hi = _sym_eig_min(a, b, c)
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


def _cov_parts(cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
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


def _check_size(size: object) -> int:
    return check_positive_int("size", size)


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


_HALF_WIDTH_CLASSES = (1, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64, 91, 128, 181, 256)


def _render_bucketed(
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
        s_all = torch.full((n,), check_positive_int("supersample", supersample), dtype=torch.int64, device=dev)
    half = size // 2
    box = 1.0 / (12.0 * s_all.to(mean.dtype) ** 2)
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
    _, hi = _sym_eig_min(a.detach().double(), b.detach().double(), c.detach().double())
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
        sel = (lambda t: t) if idx is None else (lambda t: t[idx])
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


# ----------------------------------------------------------------------------- Gaussian
def gaussian_kernel(mean: Tensor, cov: Tensor, size: int, *, supersample: int | None = None) -> Tensor:
    """Pixel-integrated Gaussian kernels (Eq. 21, centred on ``mean``).

    Parameters
    ----------
    mean : Tensor ``[..., 2]``
        (x, y) offset of the Gaussian's centre from the kernel's centre pixel, in pixels.
    cov : Tensor ``[..., 2, 2]``
        Covariance in px², symmetric positive semi-definite (a singular one is a delta or a
        line; the sub-pixel box keeps it finite).
    size : int
        Kernel side K.
    supersample : int, optional
        Sub-pixel factor s; default per kernel from its narrowest σ (1 when σ ≥ 1 px, up to 8).

    Returns
    -------
    Tensor ``[..., K, K]``
        dtype of ``mean``/``cov`` (promoted), non-negative, each kernel summing to 1.

    Raises
    ------
    TypeError
        Non-floating inputs.
    ValueError
        Wrong shapes, non-finite values, or a covariance with a negative eigenvalue.
    """
    size = _check_size(size)
    mean, cov = _check_mean_cov(mean, cov)
    batch = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    dtype = torch.promote_types(mean.dtype, cov.dtype)
    m = mean.to(dtype).expand(batch + (2,)).reshape(-1, 2)
    a, b, c = (t.to(dtype).expand(batch).reshape(-1) for t in _cov_parts(cov))
    lo, _ = _sym_eig_min(a.detach().double(), b.detach().double(), c.detach().double())
    tr = (a + c).detach().double().abs()
    if bool((lo < -1e-6 * tr - 1e-12).any()):
        raise ValueError(f"cov must be positive semi-definite, got smallest eigenvalue {_show(lo.min())}")
    a, b, c = _clamp_psd(a, b, c)
    lo = lo.clamp_min(0.0).to(dtype)
    k = _render_bucketed(m, a, b, c, None, size, supersample, lo)
    return k.reshape(batch + (size, size))


def _check_mean_cov(mean: object, cov: object) -> tuple[Tensor, Tensor]:
    for name, t, tail in (("mean", mean, (2,)), ("cov", cov, (2, 2))):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
        if tuple(t.shape[-len(tail):]) != tail or t.ndim < len(tail):
            raise ValueError(f"{name} must have shape [..., {', '.join(map(str, tail))}], got {tuple(t.shape)}")
        check_finite(name, t)
    try:
        torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])  # type: ignore[union-attr]
    except RuntimeError as err:
        raise ValueError(
            f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)} batch shapes must broadcast"  # type: ignore[union-attr]
        ) from err
    return mean, cov  # type: ignore[return-value]


# ----------------------------------------------------------------------------- skew normal
class SkewNormalFit(NamedTuple):
    """A bivariate skew normal fitted to a mean, covariance and third moments.

    Attributes (``...`` = batch shape)
    ----------------------------------
    xi : ``[..., 2]`` location ξ = mean − √(2/π) η.
    scale : ``[..., 2]`` s = √diag Ω (the inverse of the paper's κ, Eq. 23–24).
    omega : ``[...]`` correlation ω = Ω12/(s1 s2) (Eq. 25).
    alpha : ``[..., 2]`` shape α = Ω̄⁻¹δ/√(1 − δᵀΩ̄⁻¹δ) (Eq. 26–27).
    delta : ``[..., 2]`` δ = η/s.
    eta : ``[..., 2]`` η = S δ, with κ₃ = φ η⊗η⊗η.
    clipped : ``[...]`` bool: the skewness exceeded the admissible q_max and was scaled down.
    third_residual : ``[...]`` ‖T − φη⊗³‖/‖T‖ (whitened, weights 1, 3, 3, 1); 0 when T = 0.
    """

    xi: Tensor
    scale: Tensor
    omega: Tensor
    alpha: Tensor
    delta: Tensor
    eta: Tensor
    clipped: Tensor
    third_residual: Tensor

    @property
    def Omega(self) -> Tensor:
        """``[..., 2, 2]`` Ω = S Ω̄ S = Σ + (2/π) ηηᵀ."""
        s1, s2 = self.scale[..., 0], self.scale[..., 1]
        o12 = self.omega * s1 * s2
        return torch.stack((torch.stack((s1 * s1, o12), -1), torch.stack((o12, s2 * s2), -1)), -2)

    @property
    def mean(self) -> Tensor:
        return self.xi + math.sqrt(_TWO_OVER_PI) * self.eta

    @property
    def cov(self) -> Tensor:
        e = self.eta
        return self.Omega - _TWO_OVER_PI * e[..., :, None] * e[..., None, :]


def _trilinear(t: Tensor, u: Tensor, v: Tensor, w: Tensor) -> Tensor:
    """T(u, v, w) for the symmetric 2×2×2 tensor t = (μ30, μ21, μ12, μ03), vectors [..., 2]."""
    u1, u2 = u[..., 0], u[..., 1]
    v1, v2 = v[..., 0], v[..., 1]
    w1, w2 = w[..., 0], w[..., 1]
    t30, t21, t12, t03 = t[..., 0], t[..., 1], t[..., 2], t[..., 3]
    return (t30 * u1 * v1 * w1
            + t21 * (u1 * v1 * w2 + u1 * v2 * w1 + u2 * v1 * w1)
            + t12 * (u1 * v2 * w2 + u2 * v1 * w2 + u2 * v2 * w1)
            + t03 * u2 * v2 * w2)


def _cbrt(v: Tensor) -> Tensor:
    nz = v != 0
    safe = torch.where(nz, v, torch.ones_like(v))
    return torch.where(nz, torch.sign(safe) * safe.abs() ** (1.0 / 3.0), torch.zeros_like(v))


def _best_direction(tw: Tensor, n_grid: int = 64, n_newton: int = 4) -> Tensor:
    """Angle t maximising |T_w(v, v, v)|, v = (cos t, sin t): dense scan, then Newton on f′ = 0.

    The stationary angles are the real roots of a cubic in tan t (``docs/model.md`` §5); a
    64-angle scan brackets the global maximum to π/128 and Newton converges to rounding in
    3–4 steps. Its final step carries the implicit-function gradient dt/dT = −∂f′/∂T / f″.
    """
    grid = torch.arange(n_grid, dtype=tw.dtype, device=tw.device) * (math.pi / n_grid)
    v = torch.stack((torch.cos(grid), torch.sin(grid)), -1)  # [G, 2]
    vals = _trilinear(tw.detach()[..., None, :], v, v, v)  # [..., G]
    t = grid[vals.abs().argmax(dim=-1)]
    step_max = math.pi / n_grid
    for _ in range(n_newton):
        v = torch.stack((torch.cos(t), torch.sin(t)), -1)
        vp = torch.stack((-torch.sin(t), torch.cos(t)), -1)
        f = _trilinear(tw, v, v, v)
        f1 = 3.0 * _trilinear(tw, v, v, vp)
        f2 = 6.0 * _trilinear(tw, v, vp, vp) - 3.0 * f
        good = (f2 * f < 0) & (f2 != 0)
        step = torch.where(good, f1 / torch.where(good, f2, torch.ones_like(f2)), torch.zeros_like(f1))
        t = t - step.clamp(-step_max, step_max)
    return t


def fit_skew_normal(
    mean: Tensor,
    cov: Tensor,
    third: Tensor,
    *,
    q_max: float = 0.98,
    refine_raw: bool = False,
) -> SkewNormalFit:
    """Fit a bivariate skew normal matching ``mean`` and ``cov`` exactly (Eq. 22–28, corrected).

    The closed-form whitened rank-1 fit of ``docs/model.md`` §5: whiten with Σ = L Lᵀ, take
    the best symmetric rank-1 approximation λ v⊗³ of the whitened third-moment tensor (v
    maximises |T_w(v, v, v)|), set η_w = (λ/φ)^{1/3} v and η = L η_w. If
    q = (1 − 2/π)|η_w|² exceeds ``q_max`` (beyond the skew normal's skewness limit), η is
    scaled to q = q_max and ``clipped`` is set. Then Ω = Σ + (2/π)ηηᵀ, ξ = mean − √(2/π)η:
    the mean and covariance are reproduced exactly for any admissible η.

    Parameters
    ----------
    mean : ``[..., 2]``
    cov : ``[..., 2, 2]``, positive definite (floor it first; see :func:`psf_kernel`).
    third : ``[..., 4]`` (μ30, μ21, μ12, μ03).
    q_max : float in (0, 1)
        Admissibility cap; 0.98 caps the directional skewness at 0.966 (|α| ≲ 12).
    refine_raw : bool
        Refine η by Gauss–Newton on the paper's unweighted SSE of Eq. 28 in raw coordinates
        (not rotation invariant; ``docs/model.md`` §5), then clip again.

    Returns
    -------
    SkewNormalFit

    Raises
    ------
    TypeError, ValueError
        Non-tensor / non-floating inputs, wrong shapes, non-finite values, ``q_max`` outside
        (0, 1), or a covariance that is not positive definite.
    """
    mean, cov = _check_mean_cov(mean, cov)
    if not isinstance(third, Tensor) or not third.is_floating_point():
        raise TypeError(f"third must be a floating-point tensor, got {type(third).__name__}")
    if third.ndim < 1 or third.shape[-1] != 4:
        raise ValueError(f"third must have shape [..., 4] (mu30, mu21, mu12, mu03), got {tuple(third.shape)}")
    check_finite("third", third)
    if isinstance(q_max, bool) or not isinstance(q_max, (int, float)) or not (0.0 < q_max < 1.0):
        raise ValueError(f"q_max must lie in (0, 1), got {q_max!r}")
    batch = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2], third.shape[:-1])
    dtype = torch.promote_types(torch.promote_types(mean.dtype, cov.dtype), third.dtype)
    mean = mean.to(dtype).expand(batch + (2,))
    third = third.to(dtype).expand(batch + (4,))
    a, b, c = (t.to(dtype).expand(batch) for t in _cov_parts(cov))
    det = a * c - b * b
    if bool(((a <= 0) | (det <= 0)).any()):
        raise ValueError(
            "cov must be positive definite (add a variance floor first), got "
            f"min diagonal {_show(torch.minimum(a, c).min())}, min det {_show(det.min())}"
        )
    # Cholesky Σ = L Lᵀ and W = L⁻¹ (closed form for 2×2).
    l11 = torch.sqrt(a)
    l21 = b / l11
    l22 = torch.sqrt(c - l21 * l21)
    w11, w21, w22 = 1.0 / l11, -l21 / (l11 * l22), 1.0 / l22
    zero = torch.zeros_like(w11)
    r1 = torch.stack((w11, zero), -1)  # rows of W: whitened component i = r_i · y
    r2 = torch.stack((w21, w22), -1)
    tw = torch.stack((
        _trilinear(third, r1, r1, r1), _trilinear(third, r1, r1, r2),
        _trilinear(third, r1, r2, r2), _trilinear(third, r2, r2, r2),
    ), -1)
    t_ang = _best_direction(tw)
    v = torch.stack((torch.cos(t_ang), torch.sin(t_ang)), -1)
    lam = _trilinear(tw, v, v, v)
    eta_w = _cbrt(lam / PHI_SN)[..., None] * v

    def unwhiten(ew: Tensor) -> Tensor:  # η = L η_w
        return torch.stack((l11 * ew[..., 0], l21 * ew[..., 0] + l22 * ew[..., 1]), -1)

    def whiten(e: Tensor) -> Tensor:
        return torch.stack((w11 * e[..., 0], w21 * e[..., 0] + w22 * e[..., 1]), -1)

    eta = unwhiten(eta_w)
    if refine_raw:
        eta = _refine_raw(eta, third)
        eta_w = whiten(eta)
    q = (1.0 - _TWO_OVER_PI) * (eta_w * eta_w).sum(-1)
    clipped = q > q_max
    shrink = torch.where(clipped, torch.sqrt(q_max / torch.where(clipped, q, torch.ones_like(q))), torch.ones_like(q))
    eta_w = eta_w * shrink[..., None]
    eta = eta * shrink[..., None]
    # Residual of the rank-1 model in whitened coordinates (weights 1, 3, 3, 1).
    e1, e2 = eta_w[..., 0], eta_w[..., 1]
    model = PHI_SN * torch.stack((e1**3, e1 * e1 * e2, e1 * e2 * e2, e2**3), -1)
    wts = torch.tensor([1.0, 3.0, 3.0, 1.0], dtype=dtype, device=tw.device)
    num = ((tw - model) ** 2 * wts).sum(-1)
    den = (tw * tw * wts).sum(-1)
    pos = den > 0
    resid = torch.where(pos, torch.sqrt(num / torch.where(pos, den, torch.ones_like(den))), torch.zeros_like(den))
    # Ω, scales, correlation, δ, α, ξ.
    o11 = a + _TWO_OVER_PI * eta[..., 0] ** 2
    o12 = b + _TWO_OVER_PI * eta[..., 0] * eta[..., 1]
    o22 = c + _TWO_OVER_PI * eta[..., 1] ** 2
    s1, s2 = torch.sqrt(o11), torch.sqrt(o22)
    omega = o12 / (s1 * s2)
    d1, d2 = eta[..., 0] / s1, eta[..., 1] / s2
    one_m = 1.0 - omega * omega
    # Ω̄⁻¹δ and δᵀΩ̄⁻¹δ (Eq. 26–27).
    g1 = (d1 - omega * d2) / one_m
    g2 = (d2 - omega * d1) / one_m
    quad = d1 * g1 + d2 * g2
    root = torch.sqrt((1.0 - quad).clamp_min(1e-300))
    alpha = torch.stack((g1 / root, g2 / root), -1)
    xi = mean - math.sqrt(_TWO_OVER_PI) * eta
    return SkewNormalFit(
        xi=xi, scale=torch.stack((s1, s2), -1), omega=omega, alpha=alpha,
        delta=torch.stack((d1, d2), -1), eta=eta, clipped=clipped, third_residual=resid,
    )


def _refine_raw(eta: Tensor, third: Tensor, n_iter: int = 20) -> Tensor:
    """Levenberg–Marquardt on Σ_k (T_k − φ(η⊗³)_k)², k = 30, 21, 12, 03, unweighted (Eq. 28)."""
    for _ in range(n_iter):
        e1, e2 = eta[..., 0], eta[..., 1]
        model = PHI_SN * torch.stack((e1**3, e1 * e1 * e2, e1 * e2 * e2, e2**3), -1)
        r = third - model
        z = torch.zeros_like(e1)
        j1 = PHI_SN * torch.stack((3 * e1 * e1, 2 * e1 * e2, e2 * e2, z), -1)
        j2 = PHI_SN * torch.stack((z, e1 * e1, 2 * e1 * e2, 3 * e2 * e2), -1)
        a11 = (j1 * j1).sum(-1)
        a12 = (j1 * j2).sum(-1)
        a22 = (j2 * j2).sum(-1)
        damp = 1e-9 * (a11 + a22) + 1e-300
        a11, a22 = a11 + damp, a22 + damp
        g1, g2 = (j1 * r).sum(-1), (j2 * r).sum(-1)
        det = a11 * a22 - a12 * a12
        ok = det > 0
        det = torch.where(ok, det, torch.ones_like(det))
        s1 = torch.where(ok, (a22 * g1 - a12 * g2) / det, torch.zeros_like(g1))
        s2 = torch.where(ok, (a11 * g2 - a12 * g1) / det, torch.zeros_like(g2))
        eta = eta + torch.stack((s1, s2), -1)
    return eta


def skew_normal_kernel(fit: SkewNormalFit, size: int, *, supersample: int | None = None) -> Tensor:
    """Pixel-integrated skew-normal kernels from a :class:`SkewNormalFit` (px units).

    Density (Eq. 22, corrected: location ξ, γ = (y − ξ)/s)::

        f(y) = 2 φ₂(y − ξ; Ω) Φ(aᵀ(y − ξ)),   a = Ω⁻¹η / √(1 − ηᵀΩ⁻¹η)

    evaluated on an s×s sub-pixel grid with Ω → Ω + h²/12 I (the sub-pixel box, exact for a
    skew normal: η is unchanged) and summed per pixel.

    Returns ``[..., K, K]`` in the fit's dtype, non-negative, each kernel summing to 1.
    """
    if not isinstance(fit, SkewNormalFit):
        raise TypeError(f"fit must be a SkewNormalFit, got {type(fit).__name__}")
    size = _check_size(size)
    batch = fit.xi.shape[:-1]
    Om = fit.Omega.reshape(-1, 2, 2)
    eta = fit.eta.reshape(-1, 2)
    a, b, c = _cov_parts(Om)
    # The sharpest feature is the Gaussian part Ω − ηηᵀ (the skewed side's edge).
    lo, _ = _sym_eig_min(a - eta[:, 0] ** 2, b - eta[:, 0] * eta[:, 1], c - eta[:, 1] ** 2)
    k = _render_bucketed(fit.xi.reshape(-1, 2), a, b, c, eta, size, supersample, lo.clamp_min(0.0))
    return k.reshape(batch + (size, size))


# ----------------------------------------------------------------------------- rays
def rasterize_spots(
    x: Tensor, y: Tensor, weight: Tensor, size: int, *, supersample: int | None = None
) -> Tensor:
    """Splat weighted rays onto a K×K pixel grid (bilinear on an s×s sub-grid, then pixel sums).

    Parameters
    ----------
    x, y : ``[..., N]``
        Ray positions in pixels, as offsets from the kernel's centre pixel.
    weight : ``[..., N]``
        Non-negative ray weights.
    size : int
    supersample : int, optional
        Sub-pixel factor s (default 4). The kernel is the spot density convolved with a
        tent of width h = 1/s and the pixel box: its covariance is Σ + (h²/6 + 1/12) I.

    Returns
    -------
    Tensor ``[..., K, K]`` summing to 1. Rays outside the support are dropped; a kernel whose
    rays all miss becomes a delta at the support pixel nearest the weighted centroid.
    """
    size = _check_size(size)
    s = 4 if supersample is None else check_positive_int("supersample", supersample)
    for name, t in (("x", x), ("y", y), ("weight", weight)):
        if not isinstance(t, Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor")
        check_finite(name, t)
    if bool((weight < 0).any()):
        raise ValueError(f"weight must be non-negative, got {_show(weight.min())}")
    shape = torch.broadcast_shapes(x.shape, y.shape, weight.shape)
    batch, n = shape[:-1], shape[-1]
    dtype = torch.promote_types(torch.promote_types(x.dtype, y.dtype), weight.dtype)
    X = x.to(dtype).expand(shape).reshape(-1, n)
    Y = y.to(dtype).expand(shape).reshape(-1, n)
    Wt = weight.to(dtype).expand(shape).reshape(-1, n)
    nb = X.shape[0]
    fine = size * s
    half = size // 2
    # Fine-pixel centres at ((k + 0.5)/s − half − 0.5) px; continuous fine index of a ray:
    fx = (X + half + 0.5) * s - 0.5
    fy = (Y + half + 0.5) * s - 0.5
    x0, y0 = torch.floor(fx), torch.floor(fy)
    tx, ty = fx - x0, fy - y0
    x0, y0 = x0.to(torch.int64), y0.to(torch.int64)
    out = torch.zeros(nb, fine * fine, dtype=dtype, device=X.device)
    for ox, oy, wgt in ((0, 0, (1 - tx) * (1 - ty)), (1, 0, tx * (1 - ty)), (0, 1, (1 - tx) * ty), (1, 1, tx * ty)):
        ix, iy = x0 + ox, y0 + oy
        inside = (ix >= 0) & (ix < fine) & (iy >= 0) & (iy < fine)
        flat = (iy.clamp(0, fine - 1) * fine + ix.clamp(0, fine - 1))
        out = out.scatter_add(1, flat, torch.where(inside, wgt * Wt, torch.zeros_like(wgt)))
    k = out.reshape(nb, size, s, size, s).sum(dim=(2, 4))
    total = k.sum(dim=(1, 2), keepdim=True)
    empty = total[:, 0, 0] <= 0
    if bool(empty.any()):
        wsum = Wt.sum(-1).clamp_min(1e-300)
        cx = ((Wt * X).sum(-1) / wsum).round().clamp(-half, size - 1 - half).to(torch.int64) + half
        cy = ((Wt * Y).sum(-1) / wsum).round().clamp(-half, size - 1 - half).to(torch.int64) + half
        delta = torch.zeros(nb, size, size, dtype=dtype, device=X.device)
        delta[torch.arange(nb, device=X.device), cy, cx] = 1.0
        k = torch.where(empty[:, None, None], delta, k)
        total = torch.where(empty[:, None, None], torch.ones_like(total), total)
    return (k / total).reshape(batch + (size, size))


# ----------------------------------------------------------------------------- psf_kernel
class PSFInfo(NamedTuple):
    """What :func:`psf_kernel` computed besides the kernels.

    moments : the closed-form PSFMoments (float64, sensor mm) at the field points.
    clipped : bool tensor (``"skew_normal"``: skewness clipped to q_max) or None.
    model : the model name used.
    fit : the SkewNormalFit in pixel units (``"skew_normal"`` with non-zero third moments) or None.
    mean_px, cov_px : the centroid offset from the kernel centre (px) and the floored
        covariance (px²) the kernel was built from.
    """

    moments: PSFMoments
    clipped: Tensor | None
    model: str
    fit: SkewNormalFit | None = None
    mean_px: Tensor | None = None
    cov_px: Tensor | None = None


def _resolve_dtype(x: object, dtype: torch.dtype | None) -> torch.dtype:
    if dtype is not None:
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        return dtype
    if isinstance(x, Tensor) and x.is_floating_point():
        return x.dtype
    return torch.get_default_dtype()


def psf_kernel(
    lens: Lens,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    model: str = "gaussian",
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    variance_floor: object | None = None,
    wavelength: object | None = None,
    dtype: torch.dtype | None = None,
    return_info: bool = False,
    supersample: int | None = None,
    q_max: float = 0.98,
    n_radial: int | None = None,
    n_angular: int | None = None,
) -> Tensor | tuple[Tensor, PSFInfo]:
    """PSF kernels of a lens at field points, integrated over the pixels of the sensor.

    Parameters
    ----------
    lens : Lens
    x, y : float or Tensor
        Field points (mm): x* on the focused plane (``plane="focused"``) or the paraxial
        sensor point (``plane="sensor"``). Broadcast with ``lens.batch_shape``.
    pixel_pitch : float or Tensor
        Pixel pitch p (mm, > 0), broadcastable to the batch.
    size : int
        Kernel side K. Pixel (i, j) covers the sensor point
        ``center + ((j − K//2)·p, (i − K//2)·p)``.
    model : {"gaussian", "skew_normal", "rays"}
        ``"gaussian"``: Eq. 21 centred on the centroid. ``"skew_normal"``: the corrected
        Eq. 22–28 fit (mean and covariance exact, third moments by the whitened rank-1 fit,
        clipped beyond the admissible skewness; ``PSFInfo.clipped``); with F = 0 (no third
        moments) it takes the Gaussian path. ``"rays"``: the traced spot diagram splatted onto
        the grid (full geometric fidelity, no floor, more cost).
    center : (cx, cy), optional
        Sensor point (mm) of the kernel's centre pixel; default the paraxial sensor point
        (Z2/Z1)·(x, y) (= (x, y) for ``plane="sensor"``).
    plane : {"focused", "sensor"}
    variance_floor : float or Tensor, optional
        Variance (mm²) added isotropically to the PSF covariance (Gaussian and skew-normal).
        Default the diffraction core (0.42 λ N)², N = Z2/(2|M|R). The pixel-integration floor
        ``PIXEL_INTEGRATION_FLOOR`` (px²) is always added on top.
    wavelength : float or Tensor, optional
        λ (mm) for the default floor; default 550 nm.
    dtype : torch.dtype, optional
        Kernel dtype; default the dtype of ``x`` if it is a floating tensor, else
        ``torch.get_default_dtype()``. Moments are always computed in float64.
    return_info : bool
        Also return a :class:`PSFInfo`.
    supersample : int, optional
        Sub-pixel factor (default: automatic per kernel; 4 for rays).
    q_max : float
        Skew-normal admissibility cap (see :func:`fit_skew_normal`).
    n_radial, n_angular : int, optional
        Pupil quadrature for ``"rays"``; default from the spot size (≈ 0.5 px between rays,
        ``n_angular`` a multiple of 4 so mirrored field points give mirrored kernels exactly).

    Returns
    -------
    Tensor ``batch + (K, K)``
        ``batch = broadcast(lens.batch_shape, x, y, pixel_pitch)``; non-negative, finite,
        each kernel summing to 1. With ``return_info``: ``(kernels, PSFInfo)``.

    Raises
    ------
    TypeError, ValueError
        Bad lens, coordinates, pitch, size, model, plane, floor or wavelength (the message
        names the parameter, the value and the allowed range).
    """
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    size = _check_size(size)
    check_choice("model", model, ("gaussian", "skew_normal", "rays"))
    check_choice("plane", plane, ("focused", "sensor"))
    out_dtype = _resolve_dtype(x, dtype)
    dev = lens.device
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch, device=dev), low=0.0, low_inclusive=False)
    mom = psf_moments(lens, x, y, plane=plane)
    xt = as_float64("x", x, device=dev)
    yt = as_float64("y", y, device=dev)
    if center is None:
        k = lens.ratio if plane == "focused" else torch.ones((), dtype=torch.float64, device=dev)
        cx, cy = k * xt, k * yt
    else:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = check_finite("center[0]", as_float64("center[0]", center[0], device=dev))
        cy = check_finite("center[1]", as_float64("center[1]", center[1], device=dev))
    try:
        batch = torch.broadcast_shapes(mom.mu20.shape, p.shape, cx.shape, cy.shape)
    except RuntimeError as err:
        raise ValueError(
            f"pixel_pitch {tuple(p.shape)} and center must broadcast with the field batch {tuple(mom.mu20.shape)}"
        ) from err
    mean_px = torch.stack(((mom.mean_x - cx) / p, (mom.mean_y - cy) / p), -1).expand(batch + (2,))

    if model == "rays":
        kern = _rays_kernel(lens, xt, yt, plane, mean_px, mom, cx, cy, p, batch, size, supersample, n_radial, n_angular)
        kern = kern.to(out_dtype)
        if return_info:
            return kern, PSFInfo(mom, None, model, None, mean_px, (mom.cov / (p * p)[..., None, None]).expand(batch + (2, 2)))
        return kern

    # Covariance in px², PSD-clamped (float rounding at a line focus), plus the floors.
    if variance_floor is None:
        lam = DEFAULT_WAVELENGTH if wavelength is None else wavelength
        lam_t = check_range("wavelength", as_float64("wavelength", lam, device=dev), low=0.0, low_inclusive=False)
        floor_mm2 = (0.42 * lam_t * lens.f_number) ** 2
    else:
        floor_mm2 = check_range("variance_floor", as_float64("variance_floor", variance_floor, device=dev), low=0.0)
    p2 = p * p
    a, b, c = _clamp_psd(mom.mu20 / p2, mom.mu11 / p2, mom.mu02 / p2)
    fl = floor_mm2 / p2 + PIXEL_INTEGRATION_FLOOR
    a, b, c = (a + fl).expand(batch), b.expand(batch), (c + fl).expand(batch)
    cov_px = torch.stack((torch.stack((a, b), -1), torch.stack((b, c), -1)), -2)

    clipped = None
    fit = None
    third = mom.third
    if model == "skew_normal" and bool((third != 0).any()):
        p3 = (p2 * p)[..., None]
        fit = fit_skew_normal(mean_px, cov_px, (third / p3).expand(batch + (4,)), q_max=q_max)
        fit_c = SkewNormalFit(*(t.to(out_dtype) if t.dtype != torch.bool else t for t in fit))
        kern = skew_normal_kernel(fit_c, size, supersample=supersample)
        clipped = fit.clipped
    else:
        kern = gaussian_kernel(mean_px.to(out_dtype), cov_px.to(out_dtype), size, supersample=supersample)
        if model == "skew_normal":
            clipped = torch.zeros(batch, dtype=torch.bool, device=dev)
    if return_info:
        return kern, PSFInfo(mom, clipped, model, fit, mean_px, cov_px)
    return kern


def _rays_kernel(
    lens: Lens, xt: Tensor, yt: Tensor, plane: str, mean_px: Tensor, mom: PSFMoments,
    cx: Tensor, cy: Tensor, p: Tensor, batch: torch.Size, size: int,
    supersample: int | None, n_radial: int | None, n_angular: int | None,
) -> Tensor:
    """Trace and splat, chunked over kernels so at most ~4M rays are alive at once."""
    spread = torch.sqrt((mom.mu20 + mom.mu02) / (p * p)).detach().max()
    if n_angular is None:
        na = int(min(max(math.ceil(2 * math.pi * 2.5 * float(spread) / 0.5), 32), 256))
        na = 4 * math.ceil(na / 4)  # a multiple of 4 keeps the pupil nodes mirror/transpose symmetric
    else:
        na = check_positive_int("n_angular", n_angular)
    nr = max(na // 2, 8) if n_radial is None else check_positive_int("n_radial", n_radial)
    full = lambda t: t.expand(batch).reshape(-1)  # noqa: E731
    lf = {n: full(t) for n, t in lens.fields().items()}
    X, Y, CX, CY, P = full(xt), full(yt), full(cx), full(cy), full(p)
    n = X.shape[0]
    chunk = max(1, (4 << 20) // (nr * na))
    out = []
    for i in range(0, n, chunk):
        sl = slice(i, i + chunk)
        sub = Lens(**{k: v[sl] for k, v in lf.items()})
        px, py, w = pupil_quadrature(sub.aperture_radius, nr, na, stagger=True)
        sx, sy = ray_map(sub, X[sl], Y[sl], px, py, plane=plane)
        Pc = P[sl][:, None]
        out.append(rasterize_spots((sx - CX[sl][:, None]) / Pc, (sy - CY[sl][:, None]) / Pc, w, size, supersample=supersample))
    return torch.cat(out, 0).reshape(batch + (size, size))
