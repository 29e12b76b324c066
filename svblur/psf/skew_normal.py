"""The bivariate skew-normal PSF (Eq. 22–28, corrected): the moment fit and its pixel-integrated kernel.

``fit_skew_normal`` matches a mean and covariance exactly and the third moments by the
whitened rank-1 fit of ``docs/model.md`` §5; ``skew_normal_kernel`` renders the density with
the shared pixel integration of :mod:`svblur.psf._pixel`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import _show, broadcast_shapes, check_finite, resolve_kernel_size
from ._pixel import check_mean_cov, check_size, cov_parts, render_bucketed, sym_eig

__all__ = ["PHI_SN", "SkewNormalFit", "fit_skew_normal", "skew_normal_kernel"]

#: Third cumulant of |Z|, Z ~ N(0, 1): κ₃ = √(2/π)(4/π − 1) = 0.2180136 (Eq. 28's φ).
PHI_SN = math.sqrt(2.0 / math.pi) * (4.0 / math.pi - 1.0)
_TWO_OVER_PI = 2.0 / math.pi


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
    mean, cov = check_mean_cov(mean, cov)
    if not isinstance(third, Tensor) or not third.is_floating_point():
        raise TypeError(f"third must be a floating-point tensor, got {type(third).__name__}")
    if third.ndim < 1 or third.shape[-1] != 4:
        raise ValueError(f"third must have shape [..., 4] (mu30, mu21, mu12, mu03), got {tuple(third.shape)}")
    check_finite("third", third)
    if isinstance(q_max, bool) or not isinstance(q_max, (int, float)) or not (0.0 < q_max < 1.0):
        raise ValueError(f"q_max must lie in (0, 1), got {q_max!r}")
    batch = broadcast_shapes(mean.shape[:-1], cov.shape[:-2], third.shape[:-1])
    dtype = torch.promote_types(torch.promote_types(mean.dtype, cov.dtype), third.dtype)
    mean = mean.to(dtype).expand(batch + (2,))
    third = third.to(dtype).expand(batch + (4,))
    a, b, c = (t.to(dtype).expand(batch) for t in cov_parts(cov))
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


def skew_normal_kernel(fit: SkewNormalFit, kernel_size: int | None = None, *, supersample: int | None = None,
                       size: int | None = None) -> Tensor:
    """Pixel-integrated skew-normal kernels from a :class:`SkewNormalFit` (px units).

    Density (Eq. 22, corrected: location ξ, γ = (y − ξ)/s)::

        f(y) = 2 φ₂(y − ξ; Ω) Φ(aᵀ(y − ξ)),   a = Ω⁻¹η / √(1 − ηᵀΩ⁻¹η)

    evaluated on an s×s sub-pixel grid with Ω → Ω + h²/12 I (the sub-pixel box, exact for a
    skew normal: η is unchanged) and summed per pixel.

    Returns ``[..., K, K]`` in the fit's dtype, non-negative, each kernel summing to 1.
    """
    if not isinstance(fit, SkewNormalFit):
        raise TypeError(f"fit must be a SkewNormalFit, got {type(fit).__name__}")
    size = check_size(resolve_kernel_size(kernel_size, size), "kernel_size")
    batch = fit.xi.shape[:-1]
    Om = fit.Omega.reshape(-1, 2, 2)
    eta = fit.eta.reshape(-1, 2)
    a, b, c = cov_parts(Om)
    # The sharpest feature is the Gaussian part Ω − ηηᵀ (the skewed side's edge).
    lo, _ = sym_eig(a - eta[:, 0] ** 2, b - eta[:, 0] * eta[:, 1], c - eta[:, 1] ** 2)
    k = render_bucketed(fit.xi.reshape(-1, 2), a, b, c, eta, size, supersample, lo.clamp_min(0.0))
    return k.reshape(batch + (size, size))
