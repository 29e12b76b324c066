"""Exact real-ray geometry of one rotationally symmetric surface: sag, normal, intersection, refraction.

All functions work on broadcastable float64 tensors and never produce NaN: where a quantity does
not exist (a ray that misses the surface, a point beyond a conic's rim, total internal
reflection) they return a finite placeholder together with a boolean ``ok`` mask that the caller
uses to drop the ray. Square roots are taken of ``where(ok, arg, 1)`` so gradients stay finite
too.

The surface, in its local frame (vertex at the origin, axis +z toward the image)::

    z = s(u) = c u / (1 + √(1 − (1+k) c² u)) + Σ_j A_{2j+4} u^{j+2},        u = x² + y²

(the even asphere of Zemax ``EVENASPH`` and of Welford, *Aberrations of Optical Systems*, §2.3),
plus, optionally, odd terms Σ_j B_{2j+3} r^{2j+3} (r³, r⁵, ...: Zemax ``ODDASPHE``), given as
``odd [..., P]``.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "sag",
    "sag_slope",
    "surface_normal",
    "intersect",
    "refract",
    "Intersection",
    "NEWTON_TOL",
    "NEWTON_ITERS",
    "ideal_lens",
    "qcon_polynomial",
    "qcon_to_even_asphere",
    "qbfs_polynomial",
    "qbfs_sag",
    "qbfs_sag_slope",
    "qbfs_intersect",
    "newton_root",
]

#: Residual |z − s(u)| (mm) below which an aspheric intersection counts as converged.
NEWTON_TOL = 1e-11
#: Newton iterations allowed for an aspheric intersection (quadratic convergence from the
#: base-conic root needs 3–6 in practice).
NEWTON_ITERS = 30


def _safe_sqrt(arg: Tensor, ok: Tensor) -> Tensor:
    return torch.sqrt(torch.where(ok, arg, 1.0))


def _poly(u: Tensor, aspheric: Tensor) -> tuple[Tensor, Tensor]:
    """Σ A_{2j+4} u^{j+2} and its derivative d/du, by Horner; ``aspheric [..., A]``."""
    n = aspheric.shape[-1]
    if n == 0:
        z = torch.zeros_like(u)
        return z, z
    val = torch.zeros_like(u)
    der = torch.zeros_like(u)
    for j in range(n - 1, -1, -1):  # Σ a_j u^j with a_j = A_{2j+4}, then times u²
        a = aspheric[..., j]
        der = der * u + val
        val = val * u + a
    # p(u) = u² q(u):  p' = 2u q + u² q'
    return u * u * val, 2.0 * u * val + u * u * der


def _odd_poly(u: Tensor, odd: Tensor | None) -> tuple[Tensor, Tensor]:
    """Σ B_{2j+3} r^{2j+3} (r = √u) and its derivative d/du = Σ (2j+3)/2 B r^{2j+1}; ``odd [..., P]``.

    √u is taken where u > 0 only, so the value and its gradient are 0 (not NaN) on the axis."""
    if odd is None or odd.shape[-1] == 0:
        z = torch.zeros_like(u)
        return z, z
    pos = u > 0
    r = torch.sqrt(torch.where(pos, u, torch.ones_like(u))) * pos
    val = torch.zeros_like(u)
    der = torch.zeros_like(u)
    for j in range(odd.shape[-1] - 1, -1, -1):  # Horner in u on r³ Σ B u^j and r Σ (2j+3)/2 B u^j
        val = val * u + odd[..., j]
        der = der * u + 0.5 * (2 * j + 3) * odd[..., j]
    return r * u * val, r * der


def sag(
    u: Tensor, curvature: Tensor, conic: Tensor, aspheric: Tensor, odd: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Sag z = s(u) at u = x² + y² and the mask where the conic part exists.

    Returns
    -------
    (z, ok)
        ``ok`` is False beyond the conic's rim (1 − (1+k)c²u < 0); z is 0 there.
    """
    arg = 1.0 - (1.0 + conic) * curvature * curvature * u
    ok = arg >= 0.0
    root = _safe_sqrt(arg, ok)
    z = curvature * u / (1.0 + root)
    p, _ = _poly(u, aspheric)
    q, _ = _odd_poly(u, odd)
    return torch.where(ok, z + p + q, torch.zeros_like(z)), ok


def sag_slope(
    u: Tensor, curvature: Tensor, conic: Tensor, aspheric: Tensor, odd: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """ds/du (so that ∂z/∂x = 2x·ds/du): c / (2√(1 − (1+k)c²u)) + Σ (j+2) A_{2j+4} u^{j+1}
    (+ Σ (2j+3)/2 B_{2j+3} r^{2j+1} for odd terms)."""
    arg = 1.0 - (1.0 + conic) * curvature * curvature * u
    ok = arg > 0.0
    root = _safe_sqrt(arg, ok)
    slope = curvature / (2.0 * root)
    if aspheric.shape[-1] or (odd is not None and odd.shape[-1]):  # (a conic alone: no zero terms to add)
        slope = slope + _poly(u, aspheric)[1] + _odd_poly(u, odd)[1]
    return torch.where(ok, slope, 0.0), ok


def surface_normal(x: Tensor, y: Tensor, slope: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unit normal ∇(z − s)/|∇(z − s)| = (−2x s', −2y s', 1)/norm, pointing along +z."""
    nx, ny = -2.0 * x * slope, -2.0 * y * slope
    inv = torch.rsqrt(1.0 + nx * nx + ny * ny)
    return nx * inv, ny * inv, inv


class Intersection(NamedTuple):
    """Where a ray meets a surface (local frame) and whether it does."""

    x: Tensor
    y: Tensor
    z: Tensor
    t: Tensor  # geometric path length from the start point (direction is unit)
    ok: Tensor


def _conic_root(
    x: Tensor, y: Tensor, z: Tensor, L: Tensor, M: Tensor, N: Tensor, c: Tensor, k: Tensor
) -> tuple[Tensor, Tensor]:
    """Root t of the conic c(x²+y²+(1+k)z²) − 2z = 0 along the ray, on the vertex sheet.

    With a t² + 2h t + q = 0, a = c(L²+M²+(1+k)N²), h = c(xL+yM+(1+k)zN) − N,
    q = c(x²+y²+(1+k)z²) − 2z, the root continuous with the plane (c → 0) is
    t = q / (−h + σ√(h² − a q)) = (−h − σ√(h² − a q)) / a, σ = sgn(N), evaluated in whichever
    form has the larger denominator (no cancellation; Spencer & Murty 1962).
    """
    kk = 1.0 + k
    a = c * (L * L + M * M + kk * N * N)
    h = c * (x * L + y * M + kk * z * N) - N
    q = c * (x * x + y * y + kk * z * z) - 2.0 * z
    disc = h * h - a * q
    ok = disc >= 0.0
    sq = _safe_sqrt(disc, ok)
    root = torch.where(N >= 0.0, sq, -sq)  # σ√(h² − a q), σ = sgn(N)
    nh = -h
    den = nh + root  # t = q/den ...
    num2 = nh - root  # ... = num2/a: use whichever denominator is larger (no 0/0 when q → 0)
    first = den.abs() >= num2.abs()
    d = torch.where(first, den, a)
    ok = ok & (d.abs() > 1e-300)
    d = torch.where(ok, d, 1.0)
    t = torch.where(first, q, num2) / d
    return torch.where(ok, t, 0.0), ok


def intersect(
    x: Tensor, y: Tensor, z: Tensor, L: Tensor, M: Tensor, N: Tensor,
    curvature: Tensor, conic: Tensor, aspheric: Tensor, *,
    newton_iters: int = NEWTON_ITERS, tol: float = NEWTON_TOL, odd: Tensor | None = None,
) -> Intersection:
    """Intersect rays (point (x, y, z) in the surface's local frame, unit direction (L, M, N)).

    Spheres and conics: the closed-form root of :func:`_conic_root`. Even aspheres: Newton's
    method on f(t) = z(t) − s(u(t)) from the base-conic root, f'(t) = N − 2 s'(u)(xL + yM),
    run without autograd until |f| < ``tol``; one last Newton step is taken with autograd so
    the gradient is that of the implicit root, dt/dθ = −(∂f/∂θ)/(∂f/∂t) (the implicit
    function theorem). A ray that does not converge, meets the surface beyond its conic rim,
    or misses it, comes back with ``ok = False``.

    ``aspheric`` is ``[..., A]`` broadcasting with the ray tensors plus a last dim (A may be 0);
    ``odd`` (odd terms B3, B5, ..., ``[..., P]``) likewise, and takes the Newton path too.
    """
    t, ok = _conic_root(x, y, z, L, M, N, curvature, conic)
    has_odd = odd is not None and odd.shape[-1] > 0 and bool((odd != 0).any())
    has_asph = has_odd or aspheric.shape[-1] > 0 and bool((aspheric != 0).any())

    def residual(tt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        px, py, pz = x + tt * L, y + tt * M, z + tt * N
        u = px * px + py * py
        s, ok_s = sag(u, curvature, conic, aspheric, odd)
        ds, _ = sag_slope(u, curvature, conic, aspheric, odd)
        f = pz - s
        fp = N - 2.0 * ds * (px * L + py * M)
        return f, fp, ok_s

    if has_asph:
        tt, conv = newton_root(residual, t, newton_iters, tol)
        tt = torch.where(conv, tt, torch.zeros_like(tt))
        f, fp, _ = residual(tt)  # with autograd: one implicit-function step
        fp_safe = torch.where(conv, fp, torch.ones_like(fp)).detach()
        t = tt - torch.where(conv, f, torch.zeros_like(f)) / fp_safe
        ok = conv  # Newton may rescue a ray whose base-conic root does not exist
    px, py, pz = x + t * L, y + t * M, z + t * N
    if has_asph:
        _, ok_rim = sag(px * px + py * py, curvature, conic, aspheric, odd)
    else:  # sag()'s mask alone (the conic exists: 1 − (1+k)c²u ≥ 0), without the sag it would compute
        ok_rim = 1.0 - (1.0 + conic) * curvature * curvature * (px * px + py * py) >= 0.0
    ok = ok & ok_rim & torch.isfinite(t)
    if not has_asph:
        # On the vertex sheet 1 − (1+k)c z = √(1 − (1+k)c²u) ≥ 0; the far sheet has the opposite sign.
        ok = ok & (1.0 - (1.0 + conic) * curvature * pz >= -1e-12)
    return Intersection(
        torch.where(ok, px, 0.0), torch.where(ok, py, 0.0), torch.where(ok, pz, 0.0), torch.where(ok, t, 0.0), ok
    )


def refract(
    L: Tensor, M: Tensor, N: Tensor, nx: Tensor, ny: Tensor, nz: Tensor, n1: Tensor, n2: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Vector Snell's law (Born & Wolf §3.2; Welford eq. 4.34): n₂ D′ = n₁ D + (n₂ cos I′ − n₁ cos I) N̂.

    With μ = n₁/n₂ and cos I = D·N̂ (N̂ oriented along D): D′ = μ D + (sgn(cos I)√(1 − μ²(1 − cos² I))
    − μ cos I) N̂. Returns (L′, M′, N′, ok); ``ok`` is False on total internal reflection, where the
    direction is returned unchanged.
    """
    mu = n1 / n2
    cos_i = L * nx + M * ny + N * nz
    k = 1.0 - mu * mu * (1.0 - cos_i * cos_i)
    ok = k >= 0.0
    sq = _safe_sqrt(k, ok)
    g = torch.where(cos_i >= 0.0, sq, -sq) - mu * cos_i
    L2, M2, N2 = mu * L + g * nx, mu * M + g * ny, mu * N + g * nz
    return torch.where(ok, L2, L), torch.where(ok, M2, M), torch.where(ok, N2, N), ok


# ----------------------------------------------------------------------------- Forbes Q-con
def qcon_polynomial(m: int) -> tuple[Fraction, ...]:
    """Coefficients (in x = u², ascending) of Forbes' Q-con polynomial Q_m^con(x) = P_m^(0,4)(2x − 1).

    The Jacobi polynomials P_n^(α,β) by their three-term recurrence (Abramowitz & Stegun 22.7.1)
    in exact rational arithmetic; Forbes, "Characterizing the shape of freeform optics",
    Opt. Express 20, 2483 (2012) and "Robust, efficient computational methods for axially
    symmetric optical aspheres", Opt. Express 18, 19700 (2010), Eq. (2.3)–(2.5):
    Q_0 = 1, Q_1 = −(5 − 6x), Q_2 = 15 − 14x(3 − 2x).
    """
    if m < 0:
        raise ValueError(f"m must be >= 0, got {m}")
    alpha, beta = 0, 4
    t = (Fraction(-1), Fraction(2))  # t = 2x − 1
    prev: list[Fraction] = [Fraction(1)]
    if m == 0:
        return tuple(prev)
    # P_1 = (α + 1) + (α + β + 2)(t − 1)/2
    cur = [Fraction(alpha + 1) + Fraction(alpha + beta + 2, 2) * (t[0] - 1), Fraction(alpha + beta + 2, 2) * t[1]]
    for n in range(2, m + 1):
        s = 2 * n + alpha + beta
        a1 = 2 * n * (n + alpha + beta) * (s - 2)
        a2 = (s - 1) * (alpha * alpha - beta * beta)
        a3 = (s - 1) * s * (s - 2)
        a4 = 2 * (n + alpha - 1) * (n + beta - 1) * s
        tp = [Fraction(0)] * (len(cur) + 1)  # (a2 + a3 t) P_{n−1}
        for k, c in enumerate(cur):
            tp[k] += c * (a2 + a3 * t[0])
            tp[k + 1] += c * a3 * t[1]
        nxt = [(tp[k] - a4 * (prev[k] if k < len(prev) else 0)) / a1 for k in range(len(tp))]
        prev, cur = cur, nxt
    return tuple(cur)


def qcon_to_even_asphere(coefficients: Sequence[float], norm_radius: float) -> tuple[float, ...]:
    """The even-asphere coefficients (A4, A6, ...) of a Q-con departure u⁴ Σ a_m Q_m^con(u²), u = r/r_n.

    The departure is a polynomial in r² that starts at r⁴, so the conversion is exact (up to
    rounding): A_{4+2k} = Σ_m a_m q_mk / r_n^{4+2k}, q_mk the coefficients of :func:`qcon_polynomial`.
    """
    if not (math.isfinite(norm_radius) and norm_radius > 0):
        raise ValueError(f"norm_radius must be finite and > 0 (mm), got {norm_radius!r}")
    out = [Fraction(0)] * len(coefficients)
    for m, a in enumerate(coefficients):
        for k, q in enumerate(qcon_polynomial(m)):
            out[k] += Fraction(a) * q
    return tuple(float(c) / norm_radius ** (4 + 2 * k) for k, c in enumerate(out))


# ----------------------------------------------------------------------------- Forbes Q-bfs
def _qbfs_inner(p: Sequence[Fraction], q: Sequence[Fraction]) -> Fraction:
    """Forbes' slope inner product of two Q-bfs polynomials p(x), q(x) (x = u², ascending coefficients).

    ⟨p, q⟩ = (2/π) ∫₀¹ f_p'(u) f_q'(u) (1 − u²)^(−1/2) du with f_p = x(1 − x) p(x), so that the
    departures' slopes are orthonormal (Forbes 2007). f_p'(u) = 2u g_p(x), g_p = (1 − 2x) p + x(1 − x) p',
    and (2/π) ∫₀¹ x^n (1 − u²)^(−1/2) du = C(2n, n)/4ⁿ: the product is rational.
    """

    def g(c: Sequence[Fraction]) -> list[Fraction]:
        out = [Fraction(0)] * (len(c) + 1)
        for k, a in enumerate(c):  # (1 − 2x) a x^k + x(1 − x) k a x^(k−1) = (1 + k) a x^k − (2 + k) a x^(k+1)
            out[k] += (1 + k) * a
            out[k + 1] -= (2 + k) * a
        return out

    gp, gq = g(p), g(q)
    total = Fraction(0)
    for i, a in enumerate(gp):
        for j, b in enumerate(gq):
            n = i + j + 1  # the x of 4 x g_p g_q
            total += 4 * a * b * Fraction(math.comb(2 * n, n), 4**n)
    return total


@functools.lru_cache(maxsize=64)
def qbfs_polynomial(m: int) -> tuple[float, ...]:
    """Coefficients (in x = u², ascending) of Forbes' Q-bfs polynomial Q_m^bfs(x).

    G. W. Forbes, "Shape specification for axially symmetric optical surfaces", Opt. Express 15,
    5218 (2007): the polynomials whose departures u²(1 − u²) Q_m(u²) have orthonormal
    slopes under :func:`_qbfs_inner`; built here by Gram–Schmidt from 1, x, x², ... in exact
    rational arithmetic and normalised at the end (one rounding per coefficient), with the sign
    Q_m(0) > 0 of Forbes' Q_0 = 1, Q_1 = (13 − 16x)/√19, Q_2 = 2(29 − 4x(25 − 19x))/√190.
    """
    if m < 0:
        raise ValueError(f"m must be >= 0, got {m}")
    basis: list[tuple[list[Fraction], Fraction]] = []  # orthogonal polynomials and their squared norms
    for n in range(m + 1):
        v = [Fraction(0)] * n + [Fraction(1)]
        for b, nb in basis:
            proj = _qbfs_inner(v, b) / nb
            v = [a - proj * (b[k] if k < len(b) else 0) for k, a in enumerate(v)]
        basis.append((v, _qbfs_inner(v, v)))
    v, nv = basis[-1]
    sign = 1.0 if v[0] > 0 else -1.0
    scale = sign / math.sqrt(nv)
    return tuple(float(a) * scale for a in v)


def _qbfs_poly(x: Tensor, coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """Σ a_m Q_m^bfs(x) and its derivative d/dx; ``coefficients [..., M]``."""
    val = torch.zeros_like(x)
    der = torch.zeros_like(x)
    for m in range(coefficients.shape[-1]):
        a = coefficients[..., m]
        q = qbfs_polynomial(m)
        pv = torch.zeros_like(x)
        pd = torch.zeros_like(x)
        for k in range(len(q) - 1, -1, -1):  # Horner for the value and the derivative
            pd = pd * x + pv
            pv = pv * x + q[k]
        val = val + a * pv
        der = der + a * pd
    return val, der


def qbfs_sag(
    u: Tensor, curvature: Tensor, norm_radius: Tensor, coefficients: Tensor
) -> tuple[Tensor, Tensor]:
    """Sag of a Forbes Q-bfs surface at u = x² + y² (the base sphere and its departure) and where it exists.

    z = c u/(1 + √(1 − c²u)) + x(1 − x) Σ a_m Q_m^bfs(x) / √(1 − c²u),   x = u/r_n²
    (Forbes 2007: the departure is then, to first order, measured along the sphere's normal,
    hence the 1/√(1 − c²u), the cosine of the sphere's slope angle). ``c`` is the best-fit
    sphere's curvature, ``r_n`` the normalisation radius; ``coefficients [..., M]``.

    Returns
    -------
    (z, ok)
        ``ok`` is False beyond the sphere's rim (c²u ≥ 1); z is 0 there.
    """
    arg = 1.0 - curvature * curvature * u
    ok = arg > 0.0
    root = _safe_sqrt(arg, ok)
    x = u / (norm_radius * norm_radius)
    poly, _ = _qbfs_poly(x, coefficients)
    z = curvature * u / (1.0 + root) + x * (1.0 - x) * poly / root
    return torch.where(ok, z, torch.zeros_like(z)), ok


def qbfs_sag_slope(
    u: Tensor, curvature: Tensor, norm_radius: Tensor, coefficients: Tensor
) -> tuple[Tensor, Tensor]:
    """ds/du of :func:`qbfs_sag` (so that ∂z/∂x = 2x·ds/du), with S = √(1 − c²u):

    c/(2S) + [(1 − 2x) P + x(1 − x) P'] / (r_n² S) + x(1 − x) P c² / (2 S³),  P = Σ a_m Q_m^bfs(x).
    """
    arg = 1.0 - curvature * curvature * u
    ok = arg > 0.0
    root = _safe_sqrt(arg, ok)
    r2 = norm_radius * norm_radius
    x = u / r2
    poly, dpoly = _qbfs_poly(x, coefficients)
    c2 = curvature * curvature
    d = curvature / (2.0 * root) + ((1.0 - 2.0 * x) * poly + x * (1.0 - x) * dpoly) / (r2 * root)
    d = d + x * (1.0 - x) * poly * c2 / (2.0 * root * arg)
    return torch.where(ok, d, torch.zeros_like(d)), ok


def qbfs_conic_sag(
    x: Tensor, y: Tensor, curvature: Tensor | float, conic: Tensor | float, norm_radius: float, coefficients: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Sag and gradient (z, ∂z/∂x, ∂z/∂y, ok) of a Forbes Q-bfs departure on a conic base.

    z = c u/(1 + √B) + φ(u) t(1 − t) Σ a_m Q_m^bfs(t),  u = x² + y², t = u/r_n²,
    B = 1 − (1+k) c² u,  φ = √((1 − k c² u)/B) = √(1 + z_conic′²):

    the departure is measured along the base conic's normal (Forbes, Opt. Express 19, 9923 (2011),
    generalising Forbes 2007's sphere, where φ = 1/√(1 − c²u): :func:`qbfs_sag`; the form optiland
    implements, ``ForbesQNormalSlopeGeometry``, and the one that focuses Thorlabs' ASL5040-UV file
    where its image surface lies, tests/test_general_lensfiles.py). With
    dφ/du = c²/(2 φ B²): ds/du = c/(2√B) + φ′ D + φ D′, ∂z/∂x = 2x ds/du. ``ok`` is False where
    B ≤ 0 (beyond the conic's rim).
    """
    c = torch.as_tensor(curvature, dtype=x.dtype, device=x.device)
    k = torch.as_tensor(conic, dtype=x.dtype, device=x.device)
    u = x * x + y * y
    c2 = c * c
    b = 1.0 - (1.0 + k) * c2 * u
    a = 1.0 - k * c2 * u
    ok = (b > 0.0) & (a > 0.0)
    rb = _safe_sqrt(b, ok)
    phi = _safe_sqrt(a, ok) / rb
    r2 = norm_radius * norm_radius
    t = u / r2
    poly, dpoly = _qbfs_poly(t, coefficients)
    dep = t * (1.0 - t) * poly
    ddep = ((1.0 - 2.0 * t) * poly + t * (1.0 - t) * dpoly) / r2
    z = c * u / (1.0 + rb) + phi * dep
    ds = c / (2.0 * rb) + c2 / (2.0 * phi * b * b) * dep + phi * ddep
    zero = torch.zeros_like(z)
    return (torch.where(ok, z, zero), torch.where(ok, 2.0 * x * ds, zero), torch.where(ok, 2.0 * y * ds, zero), ok)


def qbfs_intersect(
    x: Tensor, y: Tensor, z: Tensor, L: Tensor, M: Tensor, N: Tensor,
    curvature: Tensor, norm_radius: Tensor, coefficients: Tensor, *,
    newton_iters: int = NEWTON_ITERS, tol: float = NEWTON_TOL,
) -> Intersection:
    """Intersect rays with a Q-bfs surface: Newton's method from the base sphere's root, as
    :func:`intersect` does for aspheres (same convergence test, same implicit-function step for
    the gradient); ``ok = False`` for a ray that misses, does not converge or lands past the rim."""
    t, ok = _conic_root(x, y, z, L, M, N, curvature, torch.zeros_like(curvature))

    def residual(tt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        px, py, pz = x + tt * L, y + tt * M, z + tt * N
        u = px * px + py * py
        s, ok_s = qbfs_sag(u, curvature, norm_radius, coefficients)
        ds, _ = qbfs_sag_slope(u, curvature, norm_radius, coefficients)
        return pz - s, N - 2.0 * ds * (px * L + py * M), ok_s

    tt, conv = newton_root(residual, t, newton_iters, tol)
    tt = torch.where(conv, tt, torch.zeros_like(tt))
    f, fp, _ = residual(tt)  # with autograd: one implicit-function step
    fp_safe = torch.where(conv, fp, torch.ones_like(fp)).detach()
    t = tt - torch.where(conv, f, torch.zeros_like(f)) / fp_safe
    ok = conv & torch.isfinite(t)
    px, py, pz = x + t * L, y + t * M, z + t * N
    zero = torch.zeros_like(t)
    return Intersection(
        torch.where(ok, px, zero), torch.where(ok, py, zero), torch.where(ok, pz, zero), torch.where(ok, t, zero), ok
    )


# ----------------------------------------------------------------------------- ideal thin lens
def ideal_lens(
    x: Tensor, y: Tensor, L: Tensor, M: Tensor, N: Tensor, power: Tensor | float, n1: Tensor, n2: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """A ray through an ideal thin lens of power φ = 1/f at the point (x, y) of its plane.

    The direction tangents obey the paraxial law exactly, n₂ t′ = n₁ t − φ (x, y) with t = (L, M)/N
    (so every ray from one object point meets every other at its Gaussian image: perfect imaging
    at all conjugates); the same relation read backward holds for a ray travelling toward −z, whose
    sign of N is kept. The optical path gains −sgn(f) n₂ (√(r² + (n₂f)²) − n₂|f|), the phase that
    brings a collimated beam to its focus in phase (−r²/(2f) to second order). Returns
    (L′, M′, N′, ok, Δopl); ``ok`` is False for a ray parallel to the lens plane.
    """
    ok = N.abs() > 1e-12
    safe_n = torch.where(ok, N, torch.ones_like(N))
    forward = N > 0
    p = torch.as_tensor(power, dtype=x.dtype, device=x.device)
    sign = torch.where(forward, torch.ones_like(N), -torch.ones_like(N))
    tx = (n1 * L / safe_n - sign * p * x) / n2
    ty = (n1 * M / safe_n - sign * p * y) / n2
    norm = torch.rsqrt(1.0 + tx * tx + ty * ty)
    f = 1.0 / torch.where(p != 0, p, torch.ones_like(p))
    nf = n2 * f.abs()
    dopl = torch.where(p != 0, -torch.sign(f) * n2 * (torch.sqrt(x * x + y * y + nf * nf) - nf), torch.zeros_like(x))
    return sign * tx * norm, sign * ty * norm, sign * norm, ok, dopl


def newton_root(residual: Callable[[Tensor], tuple[Tensor, Tensor, Tensor]], t0: Tensor, newton_iters: int,
                tol: float) -> tuple[Tensor, Tensor]:
    """Newton's method on ``f(t) = 0`` without autograd: ``residual(t) -> (f, f', ok)``.

    Returns the root (zero where it did not converge) and the mask of converged rays: ``|f| < 10 tol``,
    a usable slope, ``ok`` and a finite t. The caller adds one implicit-function step with autograd.
    """
    with torch.no_grad():
        tt = t0.detach().clone()
        for _ in range(newton_iters):
            f, fp, _ = residual(tt)
            safe = fp.abs() > 1e-12
            step = torch.where(safe, f / torch.where(safe, fp, torch.ones_like(fp)), torch.zeros_like(f))
            tt = tt - step
            if bool((step.abs() < tol).all()):
                break
        f, fp, ok_s = residual(tt)
        conv = (f.abs() < 10 * tol) & (fp.abs() > 1e-12) & ok_s & torch.isfinite(tt)
    return tt, conv
