"""Kernels: pixel integration, moments, skew-normal fit, rays, psf_kernel, gradients."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.special import ndtr

from conftest import example_counts, lens_fields, make_generator
from svblur import presets
from svblur.optics import Lens, psf_moments
from svblur.psf import (
    PHI_SN,
    PIXEL_INTEGRATION_FLOOR,
    PSFInfo,
    SkewNormalFit,
    fit_skew_normal,
    gaussian_kernel,
    psf_kernel,
    rasterize_spots,
    skew_normal_kernel,
)

F64 = torch.float64


def kernel_moments(k: torch.Tensor):
    """Mean (x, y), covariance entries and third central moments of kernels [..., K, K] (px)."""
    K = k.shape[-1]
    c = torch.arange(K, dtype=k.dtype) - K // 2
    X, Y = c[None, :], c[:, None]
    mx = (k * X).sum((-2, -1))
    my = (k * Y).sum((-2, -1))
    dx = X - mx[..., None, None]
    dy = Y - my[..., None, None]
    m = lambda a: (k * a).sum((-2, -1))  # noqa: E731
    return (mx, my), (m(dx * dx), m(dx * dy), m(dy * dy)), (m(dx**3), m(dx * dx * dy), m(dx * dy * dy), m(dy**3))


def exact_separable(mx, my, sx, sy, K):
    """Exact pixel integrals of an axis-aligned Gaussian (CDF differences)."""
    e = torch.arange(K + 1, dtype=F64) - K // 2 - 0.5
    px = ndtr((e - mx) / sx).diff()
    py = ndtr((e - my) / sy).diff()
    k = py[:, None] * px[None, :]
    return k / k.sum()


# --------------------------------------------------------------------------- Gaussian
@pytest.mark.parametrize("sx,sy", [(0.05, 0.3), (0.2, 0.2), (0.4, 0.7), (1.0, 1.5), (3.0, 2.0)])
@pytest.mark.parametrize("mx,my", [(0.0, 0.0), (0.5, 0.25), (0.3, -1.2)])
def test_gaussian_is_pixel_integrated(sx, sy, mx, my):
    k = gaussian_kernel(torch.tensor([mx, my], dtype=F64), torch.diag(torch.tensor([sx**2, sy**2], dtype=F64)), 15)
    ref = exact_separable(mx, my, sx, sy, 15)
    assert float((k - ref).abs().max()) < 1e-3


def test_sub_pixel_psf_lands_in_the_right_pixels():
    # A (nearly) delta PSF on a pixel boundary splits evenly; inside a pixel it stays there.
    cov = torch.eye(2, dtype=F64) * 1e-6
    k = gaussian_kernel(torch.tensor([0.5, 0.0], dtype=F64), cov, 5)
    assert float(k[2, 2]) == pytest.approx(0.5, abs=2e-3) and float(k[2, 3]) == pytest.approx(0.5, abs=2e-3)
    k = gaussian_kernel(torch.tensor([-1.2, 1.3], dtype=F64), cov, 5)
    assert float(k[3, 1]) == pytest.approx(1.0, abs=1e-6)  # row follows y, column follows x


@pytest.mark.parametrize("cov", [[[4.0, 1.5], [1.5, 2.5]], [[1.2, -0.9], [-0.9, 1.0]], [[9.0, 0.0], [0.0, 1.1]]])
def test_gaussian_kernel_moments(cov):
    mean = torch.tensor([0.37, -0.81], dtype=F64)
    cov = torch.tensor(cov, dtype=F64)
    k = gaussian_kernel(mean, cov, 41)
    (mx, my), (c20, c11, c02), _ = kernel_moments(k)
    assert float(mx) == pytest.approx(0.37, abs=1e-4) and float(my) == pytest.approx(-0.81, abs=1e-4)
    # Pixel integration adds the unit box: measured covariance = Σ + I/12.
    assert float(c20) == pytest.approx(float(cov[0, 0]) + 1 / 12, abs=2e-3)
    assert float(c11) == pytest.approx(float(cov[0, 1]), abs=2e-3)
    assert float(c02) == pytest.approx(float(cov[1, 1]) + 1 / 12, abs=2e-3)


def test_gaussian_far_off_support_stays_finite():
    k = gaussian_kernel(torch.tensor([40.0, 0.0], dtype=F64), torch.eye(2, dtype=F64) * 0.1, 9)
    assert torch.isfinite(k).all() and float(k.sum()) == pytest.approx(1.0)
    assert float(k[:, 8].sum()) == pytest.approx(1.0)  # all mass on the near edge column


def test_rounding_level_negative_eigenvalue_is_clamped():
    # A line focus computed in floating point can come out with det Σ slightly below 0.
    cov = torch.tensor([[1.0, 1.0 + 1e-9], [1.0 + 1e-9, 1.0]], dtype=F64)
    k = gaussian_kernel(torch.zeros(2, dtype=F64), cov, 9)
    assert torch.isfinite(k).all() and float(k.sum()) == pytest.approx(1.0)
    assert float(torch.diagonal(k).sum()) > 0.9  # a diagonal line


def test_gaussian_kernel_validation():
    with pytest.raises(ValueError, match="semi-definite"):
        gaussian_kernel(torch.zeros(2), torch.tensor([[1.0, 2.0], [2.0, 1.0]]), 5)
    with pytest.raises(ValueError, match="shape"):
        gaussian_kernel(torch.zeros(3), torch.eye(2), 5)
    with pytest.raises(TypeError):
        gaussian_kernel(torch.zeros(2, dtype=torch.int64), torch.eye(2), 5)
    with pytest.raises(ValueError, match="size"):
        gaussian_kernel(torch.zeros(2), torch.eye(2), 0)
    with pytest.raises(ValueError, match="finite"):
        gaussian_kernel(torch.tensor([math.nan, 0.0]), torch.eye(2), 5)


# --------------------------------------------------------------------------- skew normal
def _sn_moments(xi, Omega, eta):
    mean = xi + math.sqrt(2 / math.pi) * eta
    cov = Omega - (2 / math.pi) * eta[..., :, None] * eta[..., None, :]
    e1, e2 = eta[..., 0], eta[..., 1]
    third = PHI_SN * torch.stack((e1**3, e1 * e1 * e2, e1 * e2 * e2, e2**3), -1)
    return mean, cov, third


def test_fit_round_trip_on_exact_skew_normal_moments():
    g = make_generator(1)
    for _ in range(20):
        A = torch.randn(2, 2, generator=g, dtype=F64)
        Omega = A @ A.T + 0.3 * torch.eye(2, dtype=F64)
        # η admissible: Ω − ηηᵀ ≻ 0 ⇔ ηᵀΩ⁻¹η < 1.
        d = torch.randn(2, generator=g, dtype=F64)
        L = torch.linalg.cholesky(Omega)
        eta = L @ (d / d.norm() * 0.8 * float(torch.rand((), generator=g, dtype=F64)))
        xi = torch.randn(2, generator=g, dtype=F64)
        mean, cov, third = _sn_moments(xi, Omega, eta)
        fit = fit_skew_normal(mean, cov, third)
        assert not bool(fit.clipped)
        assert torch.allclose(fit.eta, eta, atol=1e-12)
        assert torch.allclose(fit.xi, xi, atol=1e-12)
        assert torch.allclose(fit.Omega, Omega, atol=1e-12)
        assert float(fit.third_residual) < 1e-10
        # Eq. 26-27: δ = Ω̄α/√(1 + αᵀΩ̄α) inverts α.
        Ob = torch.tensor([[1.0, float(fit.omega)], [float(fit.omega), 1.0]], dtype=F64)
        a = fit.alpha
        assert torch.allclose(Ob @ a / torch.sqrt(1 + a @ Ob @ a), fit.delta, atol=1e-12)


def test_direction_search_finds_the_cubic_root_maximum():
    """v maximises |T_w(v,v,v)|: compare with the real roots of the stationarity cubic
    −μ12 τ³ + (μ03 − 2μ21) τ² + (2μ12 − μ30) τ + μ21 = 0 (τ = tan t) plus t = π/2."""
    import numpy as np

    from svblur.psf.skew_normal import _best_direction, _trilinear

    g = make_generator(5)
    T = torch.randn(200, 4, generator=g, dtype=F64)
    T[:5, 1:3] = 0.0  # degenerate cases: no mixed terms
    T[5:10, 2] = 0.0  # leading coefficient 0: a root at τ = ∞
    t = _best_direction(T)
    v = torch.stack((torch.cos(t), torch.sin(t)), -1)
    got = _trilinear(T, v, v, v).abs()
    for i in range(T.shape[0]):
        a, b, c, d = T[i].tolist()
        roots = np.roots([-c, d - 2 * b, 2 * c - a, b]) if any([c, d - 2 * b, 2 * c - a, b]) else np.array([])
        angles = [math.atan(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-9] + [math.pi / 2, 0.0]
        best = max(abs(a * math.cos(u) ** 3 + 3 * b * math.cos(u) ** 2 * math.sin(u)
                       + 3 * c * math.cos(u) * math.sin(u) ** 2 + d * math.sin(u) ** 3) for u in angles)
        assert float(got[i]) == pytest.approx(best, rel=1e-12, abs=1e-14)


def test_fit_matches_mean_and_covariance_exactly_even_when_clipped():
    mean = torch.tensor([0.2, -0.1], dtype=F64)
    cov = torch.tensor([[2.0, 0.4], [0.4, 1.0]], dtype=F64)
    # Strong skewness (univariate 1.5 > 0.995 limit) along x.
    third = torch.tensor([1.5 * 2.0**1.5, 0.0, 0.0, 0.0], dtype=F64)
    fit = fit_skew_normal(mean, cov, third)
    assert bool(fit.clipped)
    assert torch.allclose(fit.mean, mean, atol=1e-13) and torch.allclose(fit.cov, cov, atol=1e-13)
    q = (1 - 2 / math.pi) * fit.eta @ torch.linalg.solve(cov, fit.eta)
    assert float(q) == pytest.approx(0.98, rel=1e-12)


def test_zero_third_moments_give_the_gaussian():
    fit = fit_skew_normal(torch.zeros(2, dtype=F64), torch.eye(2, dtype=F64), torch.zeros(4, dtype=F64))
    assert torch.count_nonzero(fit.eta) == 0 and torch.count_nonzero(fit.alpha) == 0 and not bool(fit.clipped)
    ks = skew_normal_kernel(fit, 11)
    kg = gaussian_kernel(torch.zeros(2, dtype=F64), torch.eye(2, dtype=F64), 11)
    assert torch.allclose(ks, kg, atol=1e-14)


def test_skew_normal_kernel_moments():
    mean = torch.tensor([0.3, -0.4], dtype=F64)
    cov = torch.tensor([[5.0, 1.2], [1.2, 3.0]], dtype=F64)
    Omega_eta = torch.tensor([1.2, -0.9], dtype=F64)
    third = _sn_moments(torch.zeros(2, dtype=F64), cov + 0.64 * torch.eye(2, dtype=F64), Omega_eta)[2]
    fit = fit_skew_normal(mean, cov, third)
    k = skew_normal_kernel(fit, 41)
    (mx, my), (c20, c11, c02), t = kernel_moments(k)
    assert float(mx) == pytest.approx(0.3, abs=1e-3) and float(my) == pytest.approx(-0.4, abs=1e-3)
    assert float(c20) == pytest.approx(5.0 + 1 / 12, abs=5e-3)
    assert float(c11) == pytest.approx(1.2, abs=5e-3)
    assert float(c02) == pytest.approx(3.0 + 1 / 12, abs=5e-3)
    fitted = PHI_SN * torch.stack((fit.eta[0] ** 3, fit.eta[0] ** 2 * fit.eta[1], fit.eta[0] * fit.eta[1] ** 2,
                                   fit.eta[1] ** 3))
    for got, want in zip(t, fitted, strict=True):
        assert float(got) == pytest.approx(float(want), abs=0.02 * float(fitted.abs().max()))


def test_fit_is_affine_invariant_and_refine_raw_runs():
    mean = torch.zeros(2, dtype=F64)
    cov = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=F64)
    third = torch.tensor([0.3, 0.05, 0.02, -0.1], dtype=F64)
    fit = fit_skew_normal(mean, cov, third)
    rot = torch.tensor([[math.cos(0.6), -math.sin(0.6)], [math.sin(0.6), math.cos(0.6)]], dtype=F64)
    # Rotate the moments and refit: η must rotate with them.
    T = torch.zeros(2, 2, 2, dtype=F64)
    idx = {(0, 0, 0): 0, (0, 0, 1): 1, (0, 1, 1): 2, (1, 1, 1): 3}
    for i in range(2):
        for j in range(2):
            for m in range(2):
                T[i, j, m] = third[idx[tuple(sorted((i, j, m)))]]
    Tr = torch.einsum("ai,bj,ck,ijk->abc", rot, rot, rot, T)
    third_r = torch.stack((Tr[0, 0, 0], Tr[0, 0, 1], Tr[0, 1, 1], Tr[1, 1, 1]))
    fit_r = fit_skew_normal(rot @ mean, rot @ cov @ rot.T, third_r)
    assert torch.allclose(fit_r.eta, rot @ fit.eta, atol=1e-10)
    # The paper's raw unweighted SSE (refine_raw) is not rotation invariant.
    raw_r = fit_skew_normal(rot @ mean, rot @ cov @ rot.T, third_r, refine_raw=True)
    raw = fit_skew_normal(mean, cov, third, refine_raw=True)
    assert float((raw_r.eta - rot @ raw.eta).norm()) > 1e-3 * float(raw.eta.norm())
    assert torch.allclose(raw.mean, mean, atol=1e-12) and torch.allclose(raw.cov, cov, atol=1e-12)
    e = raw.eta
    sse = lambda e: float(((third - PHI_SN * torch.stack((e[0]**3, e[0]**2*e[1], e[0]*e[1]**2, e[1]**3)))**2).sum())  # noqa: E731
    if not bool(raw.clipped) and not bool(fit.clipped):
        assert sse(e) <= sse(fit.eta) + 1e-15


def test_fit_validation():
    with pytest.raises(ValueError, match="positive definite"):
        fit_skew_normal(torch.zeros(2), torch.zeros(2, 2), torch.zeros(4))
    with pytest.raises(ValueError, match="q_max"):
        fit_skew_normal(torch.zeros(2), torch.eye(2), torch.zeros(4), q_max=1.0)
    with pytest.raises(ValueError, match="third"):
        fit_skew_normal(torch.zeros(2), torch.eye(2), torch.zeros(3))


# --------------------------------------------------------------------------- psf_kernel
CAM = Lens(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02, aperture_radius=0.47, pupil_magnification=1.36,
           z1=4.08, z2=4.0)
PITCH = 2e-3


def test_psf_kernel_gaussian_measured_moments_match_model():
    x = torch.tensor([0.0, 0.25, -0.2], dtype=F64)
    y = torch.tensor([0.0, 0.1, 0.3], dtype=F64)
    k, info = psf_kernel(CAM, x, y, PITCH, 63, return_info=True, variance_floor=0.0)
    m = psf_moments(CAM, x, y)
    (mx, my), (c20, c11, c02), _ = kernel_moments(k)
    r = CAM.ratio
    assert torch.allclose(mx, (m.mean_x - r * x) / PITCH, atol=2e-3)
    assert torch.allclose(my, (m.mean_y - r * y) / PITCH, atol=2e-3)
    p2 = PITCH**2
    extra = 1 / 12 + PIXEL_INTEGRATION_FLOOR
    assert torch.allclose(c20, m.mu20 / p2 + extra, rtol=2e-3)
    assert torch.allclose(c11, m.mu11 / p2, atol=2e-3 * float(c20.max()))
    assert torch.allclose(c02, m.mu02 / p2 + extra, rtol=2e-3)
    assert isinstance(info, PSFInfo) and info.model == "gaussian" and info.clipped is None


def test_psf_kernel_rays_measured_moments_match_model():
    x = torch.tensor([0.0, 0.25, -0.2], dtype=F64)
    y = torch.tensor([0.0, 0.1, 0.3], dtype=F64)
    # The PSF must span a few pixels (σ ≈ 3-5 px here) for Sheppard's box correction to hold
    # for a sharp-edged spot diagram.
    pitch = 0.5e-3
    k = psf_kernel(CAM, x, y, pitch, 81, model="rays", supersample=4)
    m = psf_moments(CAM, x, y)
    (mx, my), (c20, c11, c02), t = kernel_moments(k)
    r = CAM.ratio
    # Pixel integration measures E[pixel index], not E[position]: for a sharp-edged spot of
    # σ ≈ 1 px the two differ by a few 0.01 px (aliasing of its edges), so 0.05 px here.
    assert torch.allclose(mx, (m.mean_x - r * x) / pitch, atol=0.02)
    assert torch.allclose(my, (m.mean_y - r * y) / pitch, atol=0.02)
    p2 = pitch**2
    extra = 1 / 12 + (1 / 4) ** 2 / 6  # pixel box + sub-pixel bilinear tent
    assert torch.allclose(c20, m.mu20 / p2 + extra, rtol=0.01)
    assert torch.allclose(c02, m.mu02 / p2 + extra, rtol=0.01)
    assert torch.allclose(c11, m.mu11 / p2, atol=0.01 * float(c20.max()))
    third = torch.stack(t)
    ref = torch.stack((m.mu30, m.mu21, m.mu12, m.mu03)) / pitch**3
    assert torch.allclose(third, ref, atol=0.03 * float(ref.abs().max()))


def test_psf_kernel_skew_normal_matches_mean_covariance_and_flags():
    x = torch.tensor([0.0, 0.25, -0.2], dtype=F64)
    y = torch.tensor([0.0, 0.1, 0.3], dtype=F64)
    # σ ≈ 2.5-4 px: clipped fits have a sharp edge, which needs a few pixels for Sheppard's rule.
    k, info = psf_kernel(CAM, x, y, 0.7e-3, 101, model="skew_normal", return_info=True)
    (mx, my), (c20, c11, c02), t = kernel_moments(k)
    assert torch.allclose(mx, info.mean_px[..., 0], atol=2e-3) and torch.allclose(my, info.mean_px[..., 1], atol=2e-3)
    assert torch.allclose(c20, info.cov_px[..., 0, 0] + 1 / 12, rtol=3e-3)
    assert torch.allclose(c02, info.cov_px[..., 1, 1] + 1 / 12, rtol=3e-3)
    assert torch.allclose(c11, info.cov_px[..., 0, 1], atol=3e-3 * float(c20.max()))
    assert info.clipped.dtype == torch.bool and info.clipped.shape == (3,)
    assert isinstance(info.fit, SkewNormalFit)
    # Third moments: those of the fitted SN, φ η⊗³ (the pixel box adds no third cumulant).
    e = info.fit.eta
    fitted = PHI_SN * torch.stack((e[..., 0] ** 3, e[..., 0] ** 2 * e[..., 1], e[..., 0] * e[..., 1] ** 2, e[...,
                                                                                                             1] ** 3))
    got = torch.stack(t)
    assert torch.allclose(got, fitted, atol=0.01 * float(fitted.abs().max()))


def test_no_coma_skew_normal_equals_gaussian():
    lens = CAM.replace(F=0.0)
    x = torch.tensor([0.0, 0.2])
    y = torch.tensor([0.1, -0.3])
    kg = psf_kernel(lens, x, y, PITCH, 31)
    ks, info = psf_kernel(lens, x, y, PITCH, 31, model="skew_normal", return_info=True)
    assert torch.equal(kg, ks) and info.fit is None and not bool(info.clipped.any())


def test_kernel_centre_convention_and_default_center():
    # A lens without aberration, defocused: a disk centred on the paraxial point.
    lens = Lens(aperture_radius=0.1, pupil_magnification=1.0, z1=4.0, z2=3.96)
    k = psf_kernel(lens, 0.5, -0.3, 0.005, 15, center=(0.99 * 0.5 + 0.01, 0.99 * -0.3))
    (mx, my), _, _ = kernel_moments(k)
    assert float(mx) == pytest.approx(-2.0, abs=1e-3) and float(my) == pytest.approx(0.0, abs=1e-3)
    k2 = psf_kernel(lens, 0.5 * 0.99, -0.3 * 0.99, 0.005, 15, plane="sensor")
    assert torch.allclose(psf_kernel(lens, 0.5, -0.3, 0.005, 15), k2, atol=1e-6)


def test_dtype_rules():
    x64 = torch.tensor([0.1], dtype=F64)
    assert psf_kernel(CAM, x64, 0.0, PITCH, 9).dtype == F64
    assert psf_kernel(CAM, torch.tensor([0.1]), 0.0, PITCH, 9).dtype == torch.float32
    assert psf_kernel(CAM, 0.1, 0.0, PITCH, 9).dtype == torch.get_default_dtype()
    assert psf_kernel(CAM, 0.1, 0.0, PITCH, 9, dtype=F64).dtype == F64


def test_batched_lens_and_field_grid_shapes():
    lens = presets.ir_telescope(torch.tensor([0.0, 0.2, 0.4]).reshape(3, 1, 1))
    yy, xx = torch.meshgrid(torch.linspace(-3, 3, 4), torch.linspace(-4, 4, 5), indexing="ij")
    k = psf_kernel(lens, xx, yy, 0.015, 21, plane="sensor")
    assert k.shape == (3, 4, 5, 21, 21)
    one = psf_kernel(lens[1], xx, yy, 0.015, 21, plane="sensor")
    assert torch.allclose(k[1], one, atol=1e-6)


@pytest.mark.parametrize("kw,err", [
    (dict(model="airy"), ValueError),
    (dict(plane="pupil"), ValueError),
    (dict(pixel_pitch=0.0), ValueError),
    (dict(size=0), ValueError),
    (dict(size=3.5), TypeError),
    (dict(variance_floor=-1.0), ValueError),
    (dict(wavelength=0.0), ValueError),
    (dict(center=(0.0,)), TypeError),
    (dict(dtype=torch.int32), TypeError),
    (dict(x=math.nan), ValueError),
])
def test_psf_kernel_validation(kw, err):
    args = dict(x=0.1, y=0.0, pixel_pitch=PITCH, size=9)
    args.update(kw)
    x, y, p, s = args.pop("x"), args.pop("y"), args.pop("pixel_pitch"), args.pop("size")
    with pytest.raises(err):
        psf_kernel(CAM, x, y, p, s, **args)
    with pytest.raises(TypeError):
        psf_kernel("lens", 0.0, 0.0, PITCH, 9)


# --------------------------------------------------------------------------- properties
lens_strategy = lens_fields(F=0.05, aperture_radius=(0.05, 1.0), magnification=(0.3, 3.0), z1=(2.0, 20.0),
                            z2=(1.0, 20.0))


@pytest.mark.parametrize("n_examples", example_counts(40))
def test_property_kernels_finite_nonnegative_unit_sum(n_examples):
    @settings(max_examples=n_examples, deadline=None)
    @given(lens_strategy, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
           st.sampled_from(["gaussian", "skew_normal", "rays"]), st.sampled_from([torch.float32, torch.float64]),
           st.floats(5e-4, 0.05))
    def check(fields, u, v, model, dtype, pitch):
        lens = Lens(**fields)
        k = psf_kernel(lens, torch.tensor([u, 0.0], dtype=dtype), torch.tensor([v, 0.0], dtype=dtype), pitch, 15,
                       model=model, plane="sensor")
        assert k.dtype == dtype and k.shape == (2, 15, 15)
        assert torch.isfinite(k).all() and bool((k >= 0).all())
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        assert torch.allclose(k.sum((-2, -1)), torch.ones(2, dtype=dtype), atol=tol)

    check()


# --------------------------------------------------------------------------- rays / rasterize
def test_rasterize_spots_conserves_mass_and_centroid():
    # Broad random spots (σ ≥ 0.7 px, smooth): the pixel-sum centroid equals the rays'.
    g = make_generator(0)
    x = torch.randn(3, 20000, generator=g, dtype=F64) * 1.5
    y = torch.randn(3, 20000, generator=g, dtype=F64) * 0.7 + 0.3
    w = torch.rand(3, 20000, generator=g, dtype=F64)
    k = rasterize_spots(x, y, w, 21)
    (mx, my), _, _ = kernel_moments(k)
    wn = w / w.sum(-1, keepdim=True)
    assert torch.allclose(k.sum((-2, -1)), torch.ones(3, dtype=F64))
    assert torch.allclose(mx, (wn * x).sum(-1), atol=0.01) and torch.allclose(my, (wn * y).sum(-1), atol=0.01)
    far = rasterize_spots(torch.full((1, 4), 50.0, dtype=F64), torch.zeros(1, 4, dtype=F64), torch.ones(1, 4,
                                                                                                        dtype=F64), 5)
    assert float(far[0, 2, 4]) == 1.0
    with pytest.raises(ValueError, match="non-negative"):
        rasterize_spots(x, y, -w, 21)


# --------------------------------------------------------------------------- gradients
def _grad_inputs():
    names = ["B", "C", "D", "E", "F"]
    vals = dict(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02)
    return names, tuple(torch.tensor(vals[n], dtype=F64, requires_grad=True) for n in names)


@pytest.mark.parametrize("model", ["gaussian", pytest.param("skew_normal", marks=pytest.mark.slow)])  # skew: slow
@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_kernels_wrt_lens_coefficients(model, fast_mode):
    names, inputs = _grad_inputs()
    x = torch.tensor([0.25, -0.1], dtype=F64)
    y = torch.tensor([0.1, 0.2], dtype=F64)

    def f(*coefs):
        lens = Lens(**dict(zip(names, coefs, strict=True)), aperture_radius=0.3, pupil_magnification=1.36, z1=4.08,
                    z2=4.0)
        return psf_kernel(lens, x, y, 4e-3, 11, model=model, supersample=2)

    # Full Jacobian on a small kernel (a random projection in the fast tier), then a random-projection
    # check on the batch above.
    def g(*coefs):
        lens = Lens(**dict(zip(names, coefs, strict=True)), aperture_radius=0.3, pupil_magnification=1.36, z1=4.08,
                    z2=4.0)
        return psf_kernel(lens, x[1:], y[1:], 6e-3, 5, model=model)

    assert torch.autograd.gradcheck(g, inputs, eps=1e-7, atol=1e-6, rtol=1e-4, fast_mode=fast_mode)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-7, atol=1e-6, rtol=1e-4, fast_mode=True)

    # A sub-pixel PSF in a larger support: the windowed, supersampled (s = 4-8) path.
    def h(*coefs):
        lens = Lens(**dict(zip(names, coefs, strict=True)), aperture_radius=0.3, pupil_magnification=1.36, z1=4.08,
                    z2=4.07)
        return psf_kernel(lens, x, y, 0.03, 13, model=model, variance_floor=1e-5)

    assert torch.autograd.gradcheck(h, inputs, eps=1e-7, atol=1e-6, rtol=1e-4, fast_mode=True)


@pytest.mark.gpu
@pytest.mark.parametrize("model", ["gaussian", "skew_normal", "rays"])
def test_device_matches_cpu(model, accelerator):
    x = torch.linspace(-0.3, 0.3, 7, dtype=F64)
    y = 0.5 * x
    cpu = psf_kernel(CAM.to("cpu"), x.cpu(), y.cpu(), PITCH, 21, model=model)  # the CPU reference
    dev = psf_kernel(CAM.to(accelerator), x.to(accelerator), y.to(accelerator), PITCH, 21, model=model)
    assert dev.device.type == accelerator.type
    assert torch.allclose(dev.cpu(), cpu, atol=1e-10)


@pytest.mark.parametrize("model", ["gaussian", "skew_normal", "rays"])
def test_kernels_on_the_device_have_the_model_moments(model, device):
    lens = CAM.to(device)
    x = torch.tensor([0.0, 0.2, -0.3], dtype=F64, device=device)
    k, info = psf_kernel(lens, x, 0.5 * x, 2e-3, 41, model=model, return_info=True, dtype=F64)
    assert k.device.type == device.type and torch.isfinite(k).all() and bool((k >= 0).all())
    torch.testing.assert_close(k.sum(dim=(-2, -1)), torch.ones(3, dtype=F64, device=device), rtol=0, atol=1e-12)
    (mx, my), _, _ = kernel_moments(k.cpu())
    # centroid within 0.05 px of the model's (pixel integration keeps the mean; rays: quadrature error)
    assert torch.allclose(torch.stack((mx, my), -1), info.mean_px.cpu(), atol=0.05)
