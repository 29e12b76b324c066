"""Wave-optics PSFs (svblur.psf.diffraction) against closed forms, the ray model and their own rules.

Closed forms: the Airy pattern (Born & Wolf §8.5.2: I ∝ [2J1(v)/v]², v = πr/(λN), first zero
v = 3.8317, encircled energy 1 − J0² − J1²), the on-axis intensity through focus of a W020
pupil (Born & Wolf §8.8: sinc²(πW020/λ)), the small-aberration Strehl ratio (Maréchal,
1 − (2πσ/λ)² up to O((2πσ/λ)⁴)). The ray model: the wavefront's gradient is the model's ray map,
and the kernel tends to the ``rays`` kernel as λ → 0.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from conftest import make_generator
from svblur import Lens, PSFField, psf_kernel
from svblur.augmentation import LensBlur, lens_blur, plan_lens_blur
from svblur.operator.blur import SpatiallyVaryingBlur
from svblur.optics.moments import psf_moments
from svblur.optics.trace import ray_map
from svblur.psf.diffraction import (
    DiffractionSamplingWarning,
    Pupil,
    airy_kernel,
    auto_model_choice,
    choose_model,
    diffraction_criterion,
    diffraction_kernel,
    lens_pupil,
    lens_wavefront,
    pupil_intensity,
    pupil_kernel,
    rays_airy_kernel,
)

LAM = 550e-6
#: An aberration-free lens at F/10 (λN = 5.5 µm).
PERFECT = Lens(aperture_radius=1.0, z1=20.0, z2=20.0)
#: A lens with every Seidel term, a negative pupil magnification and defocus.
COMATIC = Lens(B=-0.03, C=-0.1, D=-0.2, E=0.3, F=0.05, aperture_radius=0.5, pupil_magnification=-1.3, z1=4.0, z2=4.1)


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def _airy_pixels(lam_n: float, p: float, size: int, n_gl: int = 24) -> torch.Tensor:
    """Exact pixel integrals of the unit-energy Airy pattern (Gauss–Legendre, n_gl² nodes per pixel).

    The intensity is band-limited to 1/(λN); with p ≤ 2λN, 24 nodes per pixel side integrate it to
    ~1e-12 (the nodes' exactness degree 47 far exceeds the ω = πp/(λN) ≤ 2π of one pixel).
    """
    xg, wg = np.polynomial.legendre.leggauss(n_gl)
    pix = np.arange(size) - size // 2
    sub = torch.as_tensor((pix[:, None] + xg[None, :] / 2).reshape(-1) * p)
    w = torch.as_tensor(np.tile(wg / 2, size))
    r = torch.sqrt(sub[None, :] ** 2 + sub[:, None] ** 2)
    v = (math.pi * r / lam_n).clamp_min(1e-12)
    inten = (2 * torch.special.bessel_j1(v) / v) ** 2 * math.pi / (4 * lam_n**2)
    inten = inten * w[None, :] * w[:, None]
    return inten.reshape(size, n_gl, size, n_gl).sum((1, 3)) * p * p


# ----------------------------------------------------------------------------- the wavefront
@pytest.mark.parametrize("plane", ["focused", "sensor"])
def test_wavefront_gradient_is_the_ray_map(plane: str) -> None:
    """−∇_u W / (MR/Z2) + c equals ray_map at the same pupil point (all five Seidel terms, W020, tilt)."""
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    c = (torch.tensor(0.31, dtype=torch.float64), torch.tensor(-0.19, dtype=torch.float64))
    g = make_generator(3)
    ux = (torch.rand(50, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    uy = (torch.rand(50, generator=g, dtype=torch.float64) - 0.5).requires_grad_()
    w = lens_wavefront(COMATIC, x, y, ux, uy, center=c, plane=plane)
    gx, gy = torch.autograd.grad(w.sum(), (ux, uy))
    s = COMATIC.pupil_magnification * COMATIC.aperture_radius / COMATIC.z2
    R = COMATIC.aperture_radius
    sx, sy = ray_map(COMATIC, x, y, R * ux.detach(), R * uy.detach(), plane=plane)
    torch.testing.assert_close(-gx / s + c[0], sx, rtol=0, atol=1e-13)
    torch.testing.assert_close(-gy / s + c[1], sy, rtol=0, atol=1e-13)


def test_defocus_term_sign_and_size() -> None:
    """Only Z1 ≠ Z2: W(u) = W020 |u|², W020 = (MR)²(1/Z1 − 1/Z2)/2 > 0 for a sensor beyond focus."""
    lens = Lens(aperture_radius=0.5, pupil_magnification=1.2, z1=10.0, z2=10.2)
    u = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    w = lens_wavefront(lens, 0.0, 0.0, u, torch.zeros_like(u))
    w020 = (1.2 * 0.5) ** 2 * (1 / 10.0 - 1 / 10.2) / 2
    torch.testing.assert_close(w, w020 * u**2, rtol=1e-14, atol=0)
    assert w020 > 0
    # the ray it implies lands at (1 - Z2/Z1) M R u: outside the axis on the far side of focus
    sx, _ = ray_map(lens, torch.tensor(0.0), torch.tensor(0.0), 0.5 * u, torch.zeros_like(u))
    torch.testing.assert_close(sx, (1 - 10.2 / 10.0) * 1.2 * 0.5 * u, rtol=1e-14, atol=1e-16)


# ----------------------------------------------------------------------------- Airy
@pytest.mark.parametrize("q", [0.5, 1.0, 2.0])
def test_airy_pattern_pixel_integrated(q: float) -> None:
    """An aberration-free lens gives the pixel-integrated Airy pattern, energies and all.

    Measured error of the default plan ≤ 2e-4 of the peak pixel (Gauss–Legendre sub-samples,
    s = ⌈2/Q⌉ + 2); the tolerance 2e-3 of the peak leaves a decade of margin. The energy outside
    the kernel (Parseval) must equal the closed form's to 1.5e-3 (pupil grid of ≥ 64 cells).
    """
    lam_n = LAM * float(PERFECT.f_number)
    p = lam_n / q
    k, info = diffraction_kernel(PERFECT, 0.0, 0.0, p, 31, wavelength=LAM, return_info=True, dtype=torch.float64)
    ref = _airy_pixels(lam_n, p, 31)
    raw = k * (1 - info.energy_outside)
    if info.window == 31:
        assert abs(float(info.energy_outside) - (1 - float(ref.sum()))) < 1.5e-3
        assert float((raw - ref).abs().max()) < 2e-3 * float(ref.max())
    else:  # the window holds the PSF to 20 λN: compare inside it
        h = info.window // 2
        sl = slice(15 - h, 16 + h)
        assert float((raw[sl, sl] - ref[sl, sl]).abs().max()) < 2e-3 * float(ref.max())
    assert float(k.sum()) == pytest.approx(1.0, abs=1e-12)
    assert not bool(info.aliased.any())


def test_airy_first_zero_and_encircled_energy() -> None:
    """First zero at 1.2197 λN (point values) and 83.8 % of the energy within it (pixel-integrated)."""
    lam_n = LAM * float(PERFECT.f_number)
    pu = lens_pupil(PERFECT, 0.0, 0.0, 256)
    r = torch.linspace(1.1, 1.35, 251, dtype=torch.float64) * lam_n
    inten = pupil_intensity(pu, LAM, r, torch.zeros_like(r))
    r0 = float(r[int(inten.argmin())]) / lam_n
    assert r0 == pytest.approx(3.831706 / math.pi, abs=2e-3)  # grid step 1e-3 λN
    assert float(inten.min()) < 1e-5
    # encircled energy: Q = 8 (8 px per λN), pixels weighted by their area inside r0
    q = 8.0
    p = lam_n / q
    k, info = diffraction_kernel(PERFECT, 0.0, 0.0, p, 31, wavelength=LAM, return_info=True, dtype=torch.float64)
    raw = k * (1 - info.energy_outside)
    sub = (torch.arange(16, dtype=torch.float64) + 0.5) / 16 - 0.5
    c = (torch.arange(31, dtype=torch.float64) - 15)[:, None] + sub[None, :]
    c = c.reshape(-1)
    inside = (c[None, :] ** 2 + c[:, None] ** 2 <= (3.831706 / math.pi * q) ** 2).double()
    frac = inside.reshape(31, 16, 31, 16).mean((1, 3))
    ee = float((raw * frac).sum())
    j0 = float(torch.special.bessel_j0(torch.tensor(3.831706, dtype=torch.float64)))
    assert ee == pytest.approx(1 - j0**2, abs=2e-3)  # 0.8378; coverage by 16² sub-samples, I(r0) = 0


# ----------------------------------------------------------------------------- Strehl and focus
def _rms_cases() -> list[tuple[str, Lens, float, float]]:
    """(name, lens, x, σ_W in mm) with σ from the pupil averages of each Seidel term alone."""
    R, z = 1.0, 20.0
    w = 0.05 * LAM  # coefficient size: (2πσ/λ)² ≈ 0.01-0.03
    out = []
    # W040 u⁴: σ² = W²(1/5 − 1/9) = 4W²/45;  B = −4 W040/R⁴
    out.append(("spherical", Lens(B=-4 * 3 * w / R**4, aperture_radius=R, z1=z, z2=z), 0.0, 3 * w * math.sqrt(4 / 45)))
    # W131 r³cosφ: σ² = W²/8; F = W131/(R³θ), θ = M x/Z1 with M = 1
    x = 2.0
    th = x / z
    out.append(("coma", Lens(F=2 * w / (R**3 * th), aperture_radius=R, z1=z, z2=z), x, 2 * w / math.sqrt(8)))
    # W222 r²cos²φ: σ² = W²(1/8 − 1/16) = W²/16; C = −W222/(R²θ²)
    out.append(("astigmatism", Lens(C=-4 * w / (R**2 * th**2), aperture_radius=R, z1=z, z2=z), x, 4 * w / 4))
    # W020 r²: σ² = W²/12; 1/Z1 − 1/Z2 = 2 W020/(MR)²
    w020 = 3 * w
    z2 = 1 / (1 / z - 2 * w020 / R**2)
    out.append(("defocus", Lens(aperture_radius=R, z1=z, z2=z2), 0.0, w020 / math.sqrt(12)))
    return out


@pytest.mark.parametrize("case", _rms_cases(), ids=lambda c: c[0])
def test_marechal_strehl(case: tuple[str, Lens, float, float]) -> None:
    """Intensity at the reference point of a weakly aberrated pupil = 1 − (2πσ_W/λ)² + O((2πσ/λ)⁴)."""
    _, lens, x, sigma = case
    pu = lens_pupil(lens, x, 0.0, 256)
    # the reference point is the paraxial image point, offset 0 from the kernel centre (on or off axis)
    zero = torch.zeros(1, dtype=torch.float64)
    strehl = float(pupil_intensity(pu, LAM, zero, zero)[0])
    phase_var = (2 * math.pi * sigma / LAM) ** 2
    assert strehl == pytest.approx(1 - phase_var, abs=phase_var**2 + 2e-4)  # 2e-4: grey-edge pupil quadrature


@pytest.mark.parametrize("w020_waves", [0.0, 0.25, 0.5, 0.75, 1.0, 1.5])
def test_on_axis_intensity_through_focus(w020_waves: float) -> None:
    """Born & Wolf §8.8: I(0)/I_focus(0) = [sin(πW020/λ)/(πW020/λ)]² for a defocused clear pupil."""
    R, z = 1.0, 20.0
    w020 = w020_waves * LAM
    z2 = 1 / (1 / z - 2 * w020 / R**2)
    pu = lens_pupil(Lens(aperture_radius=R, z1=z, z2=z2), 0.0, 0.0, 256)
    val = float(pupil_intensity(pu, LAM, torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))[0])
    a = math.pi * w020_waves
    expect = 1.0 if a == 0 else (math.sin(a) / a) ** 2
    assert val == pytest.approx(expect, abs=1e-3)  # grey-edge quadrature of the pupil at 256 cells: ~2e-4


# ----------------------------------------------------------------------------- rays: limit and orientation
def test_tends_to_the_ray_kernel_as_wavelength_shrinks() -> None:
    """L1 distance to a finely traced rays kernel falls with λ (caustics converge as ~λ^(2/3))."""
    lens = COMATIC
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    p = 0.004
    rays = psf_kernel(lens, x, y, p, 21, model="rays", dtype=torch.float64, n_radial=160, n_angular=320)
    errs = []
    for lam in (1e-3, 2.5e-4):
        k = diffraction_kernel(lens, x, y, p, 21, wavelength=lam, dtype=torch.float64)
        errs.append(float((k - rays).abs().sum()))
    assert errs[1] < 0.6 * errs[0]
    assert errs[1] < 0.25
    assert _corr(k, rays) > 0.97


def test_orientation_matches_rays_not_rotated() -> None:
    """The comatic flare lies on the same side as the traced one; the 180°-rotated kernel fits worse."""
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    p = 0.004
    rays = psf_kernel(COMATIC, x, y, p, 21, model="rays", dtype=torch.float64)
    k = diffraction_kernel(COMATIC, x, y, p, 21, wavelength=2.5e-4, dtype=torch.float64)
    assert _corr(k, rays) > _corr(k, rays.flip(-1, -2)) + 0.2
    assert _corr(k, rays) > _corr(k, rays.transpose(-1, -2)) + 0.1


def test_centroid_is_the_geometric_centroid() -> None:
    """The intensity centroid of a uniform pupil's PSF is the mean ray (the phase's mean gradient).

    The kernel holds all but ``energy_outside`` of the PSF; the tolerance 0.05 px covers the
    truncated tails times their lever arm.
    """
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    p = 0.004
    k, info = diffraction_kernel(COMATIC, x, y, p, 31, wavelength=2.5e-4, dtype=torch.float64, return_info=True)
    mom = psf_moments(COMATIC, x, y)
    c = torch.arange(31, dtype=torch.float64) - 15
    mx, my = float((k.sum(0) * c).sum()), float((k.sum(1) * c).sum())
    ex = float(mom.mean_x - COMATIC.ratio * x) / p
    ey = float(mom.mean_y - COMATIC.ratio * y) / p
    assert float(info.energy_outside) < 0.02
    assert mx == pytest.approx(ex, abs=0.05) and my == pytest.approx(ey, abs=0.05)


# ----------------------------------------------------------------------------- energy, batching, dtypes
@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")  # forced n, s
def test_batched_over_nodes_and_wavelengths_equals_single_calls() -> None:
    xs = torch.tensor([0.0, 0.2, -0.3], dtype=torch.float64)
    lam = torch.tensor([[450e-6], [550e-6], [650e-6]], dtype=torch.float64)  # [3, 1] against x [3]
    kb = diffraction_kernel(COMATIC, xs, 0.1, 0.003, 15, wavelength=lam, pupil_samples=96, supersample=4,
                            dtype=torch.float64)
    assert kb.shape == (3, 3, 15, 15)
    for i in range(3):
        for j in range(3):
            kij = diffraction_kernel(COMATIC, xs[j], 0.1, 0.003, 15, wavelength=lam[i, 0], pupil_samples=96,
                                     supersample=4, dtype=torch.float64)
            torch.testing.assert_close(kb[i, j], kij, rtol=0, atol=1e-13)


@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")  # forced n, s
def test_spectrum_is_the_weighted_sum_of_monochromatic_energies() -> None:
    lam = torch.tensor([450e-6, 550e-6, 650e-6], dtype=torch.float64)
    wts = torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64)
    kp, ip = diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 15, wavelength=lam, wavelength_weights=wts,
                                pupil_samples=96, supersample=4, dtype=torch.float64, return_info=True)
    mono = []
    for lv in lam:
        k, i = diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 15, wavelength=lv, pupil_samples=96, supersample=4,
                                  dtype=torch.float64, return_info=True)
        mono.append(k * (1 - i.energy_outside))
    expect = sum(w * m for w, m in zip(wts / wts.sum(), mono, strict=True))
    torch.testing.assert_close(kp * (1 - ip.energy_outside), expect, rtol=0, atol=1e-13)


def test_float32_matches_float64() -> None:
    k64 = diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 21, dtype=torch.float64)
    k32 = diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 21, dtype=torch.float32)
    assert k32.dtype == torch.float32
    assert float((k32.double() - k64).abs().max()) < 1e-5 * float(k64.max()) * 10


@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")  # forced n, s
def test_gradcheck_through_the_wavefront() -> None:
    B = torch.tensor(-0.03, dtype=torch.float64, requires_grad=True)
    F = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    z2 = torch.tensor(4.05, dtype=torch.float64, requires_grad=True)
    x = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)

    def f(B, F, z2, x):
        lens = Lens(B=B, F=F, aperture_radius=0.3, z1=4.0, z2=z2)
        return diffraction_kernel(lens, x, 0.05, 0.004, 5, wavelength=1e-3, pupil_samples=24, supersample=2,
                                  dtype=torch.float64)

    assert torch.autograd.gradcheck(f, (B, F, z2, x), eps=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- hard cases and info
def test_hundreds_of_waves_stays_finite_and_warns() -> None:
    lens = Lens(B=-4 * 300 * LAM / 1.0, aperture_radius=1.0, z1=20.0, z2=20.0)  # W040 = 300 waves
    with pytest.warns(DiffractionSamplingWarning, match="aliased"):
        k, info = diffraction_kernel(lens, 0.0, 0.0, 0.01, 31, max_pupil_samples=256, return_info=True)
    assert bool(torch.isfinite(k).all()) and float(k.sum()) == pytest.approx(1.0, abs=1e-5)
    assert bool(info.aliased.all())
    assert "ALIASED" in info.explain() and "capped" in info.explain()


def test_pixel_larger_than_the_psf() -> None:
    lam_n = LAM * float(PERFECT.f_number)
    with pytest.warns(DiffractionSamplingWarning):
        k, info = diffraction_kernel(PERFECT, 0.0, 0.0, 40 * lam_n, 9, return_info=True, max_supersample=16)
    assert bool(torch.isfinite(k).all())
    # ~99 % of the Airy energy lies within 20 λN; the capped sub-sampling integrates the core coarsely
    assert float(k[4, 4]) > 0.95
    assert info.window < 9  # evaluated on a small window only


def test_sliver_pupil_stays_finite() -> None:
    """A pupil clipped by vignetting to a sliver (2 of 64 rows): finite, unit sum, broad along y."""
    pu = lens_pupil(PERFECT, 0.0, 0.0, 64)
    amp = torch.zeros_like(pu.amplitude)
    amp[31:33, :] = 1.0
    sliver = Pupil(pu.weight, amp, pu.opd, pu.u, pu.scale, pu.reach)
    lam = torch.tensor([LAM], dtype=torch.float64)
    p = torch.tensor(LAM * float(PERFECT.f_number), dtype=torch.float64)
    k, info = pupil_kernel(sliver, lam, torch.ones(1, dtype=torch.float64), p, 15)
    assert bool(torch.isfinite(k).all()) and float(k.sum()) == pytest.approx(1.0, abs=1e-12)
    assert float(k.sum(1).max()) < float(k.sum(0).max())  # spread along y (rows), narrow along x
    assert float(info.energy_outside) > 0.1  # most of a slit's far field leaves a 15 px kernel


def test_explain_reports_the_sampling() -> None:
    _, info = diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 21, return_info=True)
    text = info.explain()
    for word in ("Q = lambda N / p", "samples across", "largest OPD step", "energy outside"):
        assert word in text
    assert float(info.opd_step_waves.max()) < 0.25


def test_bad_input_names_the_parameter() -> None:
    with pytest.raises(ValueError, match="wavelength"):
        diffraction_kernel(PERFECT, 0.0, 0.0, 0.003, 11, wavelength=-1.0)
    with pytest.raises(ValueError, match="wavelength_weights"):
        diffraction_kernel(PERFECT, 0.0, 0.0, 0.003, 11, wavelength=torch.tensor([5e-4, 6e-4]),
                           wavelength_weights=torch.tensor([0.0, 0.0]))
    with pytest.raises(ValueError, match="pixel_pitch"):
        diffraction_kernel(PERFECT, 0.0, 0.0, 0.0, 11)
    with pytest.raises(TypeError, match="lens"):
        diffraction_kernel("lens", 0.0, 0.0, 0.003, 11)  # type: ignore[call-overload]


# ----------------------------------------------------------------------------- the cheap alternatives
def test_airy_kernel_is_the_diffraction_kernel_of_a_perfect_lens() -> None:
    kd = diffraction_kernel(PERFECT, 0.0, 0.0, 0.003, 15, dtype=torch.float64)
    ka = airy_kernel(PERFECT, 0.0, 0.0, 0.003, 15, dtype=torch.float64)
    torch.testing.assert_close(ka, kd, rtol=0, atol=1e-12)


def test_rays_airy_kernel_limits() -> None:
    """Large aberration: rays ⊛ Airy ≈ rays (the Airy is small against the spot); unit sum always."""
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    rays = psf_kernel(COMATIC, x, y, 0.004, 21, model="rays", dtype=torch.float64)
    kra = rays_airy_kernel(COMATIC, x, y, 0.004, 21, wavelength=1e-5, dtype=torch.float64)
    assert float(kra.sum()) == pytest.approx(1.0, abs=1e-12)
    assert float((kra - rays).abs().sum()) < 0.05
    kd = diffraction_kernel(COMATIC, x, y, 0.004, 21, wavelength=5e-4, dtype=torch.float64)
    kra = rays_airy_kernel(COMATIC, x, y, 0.004, 21, wavelength=5e-4, dtype=torch.float64)
    assert _corr(kra, kd) > _corr(rays, kd)  # the Airy blur brings rays closer to the wave PSF


def test_criterion_rule() -> None:
    """A perfect lens on small pixels needs diffraction; a strongly defocused one on big pixels does not."""
    lam_n = LAM * float(PERFECT.f_number)
    c = diffraction_criterion(PERFECT, 0.0, 0.0, lam_n / 2)
    assert bool(c.use_diffraction) and "diffraction" in c.reason()
    blurred = PERFECT.replace(z2=25.0)  # defocus blur radius 5/25 mm: RMS 0.14 mm, 21x the Airy radius
    c2 = diffraction_criterion(blurred, 0.0, 0.0, 0.01)
    assert not bool(c2.use_diffraction) and "geometric" in c2.reason()
    assert float(c2.airy_to_spot) < 0.05
    c3 = diffraction_criterion(PERFECT, 0.0, 0.0, 10 * lam_n)  # a pixel of 10 λN hides the Airy pattern
    assert not bool(c3.use_diffraction) and float(c3.airy_to_pixel) < 0.3


def test_no_warning_for_a_well_sampled_request() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiffractionSamplingWarning)
        diffraction_kernel(COMATIC, 0.2, 0.1, 0.003, 21)


# ----------------------------------------------------------------------------- prescriptions (real rays)
def _triplet():
    from svblur import presets

    return presets.cooke_triplet()


_REAL = pytest.mark.cpu_only(reason="real-lens optics (prescriptions, real rays) run on the CPU by design")


@_REAL
def test_real_opd_gradient_is_the_ray_error() -> None:
    """The sign the real pupil relies on: ε = (1/n′) ∂W/∂(l, m), (l, m) relative to the real chief ray.

    A degree-8 polynomial fit of the traced OPD over the valid rays has residual < 1e-4 waves; its
    gradient must reproduce the traced ray errors to 1e-3 of their largest value.
    """
    from svblur.lenses.polynomials import monomials as _monomials
    from svblur.lenses.raytrace import trace_rays

    tr = trace_rays(_triplet(), 0.0, 8.0, n_radial=16, n_angular=64, ray_aiming="paraxial",
                    wavelengths=torch.tensor([LAM], dtype=torch.float64))
    v = tr.valid.reshape(-1)
    dl = (tr.pupil_l - tr.chief_l[..., None]).reshape(-1)[v]
    dm = (tr.pupil_m - tr.chief_m[..., None]).reshape(-1)[v]
    sc = float(torch.maximum(dl.abs().max(), dm.abs().max()))
    basis, bx, by = _monomials(dl / sc, dm / sc, 8)
    coef = torch.linalg.lstsq(basis, tr.opd.reshape(-1)[v][:, None]).solution
    n1 = float(tr.image_index.reshape(-1)[0])
    ex = (tr.x - tr.chief_x[..., None]).reshape(-1)[v]
    ey = (tr.y - tr.chief_y[..., None]).reshape(-1)[v]
    scale = float(torch.maximum(ex.abs().max(), ey.abs().max()))
    assert float(((bx @ coef)[:, 0] / sc / n1 - ex).abs().max()) < 1e-3 * scale
    assert float(((by @ coef)[:, 0] / sc / n1 - ey).abs().max()) < 1e-3 * scale


@pytest.mark.parametrize("aiming", ["paraxial", "real"])
@_REAL
def test_prescription_orientation_and_centroid(aiming: str) -> None:
    """Off axis (8 mm on a Cooke triplet): the wave PSF has the real-ray PSF's centroid and orientation.

    The centroid of a PSF is the mean ray (up to the energy outside the kernel, 1-2 % here): within
    0.1 px; the 180°-rotated real-ray kernel must correlate worse by 0.2 (measured 0.95 against 0.66).
    """
    from svblur.psf.real_rays import real_ray_kernel

    pr = _triplet()
    k, info = psf_kernel(pr, 0.0, 8.0, 0.003, 31, model="diffraction", wavelength=LAM, ray_aiming=aiming,
                         dtype=torch.float64, return_info=True)
    kr = real_ray_kernel(pr, 0.0, 8.0, 0.003, 31, wavelength=LAM, ray_aiming=aiming, dtype=torch.float64)
    assert float(k.sum()) == pytest.approx(1.0, abs=1e-12)
    assert _corr(k, kr) > _corr(k, kr.flip(-1, -2)) + 0.2
    c = torch.arange(31, dtype=torch.float64) - 15
    for axis in (0, 1):
        assert float((k.sum(axis) * c).sum()) == pytest.approx(float((kr.sum(axis) * c).sum()), abs=0.1)
    assert "prescription" in info.explain()


@_REAL
@pytest.mark.filterwarnings("ignore::svblur.psf.real_rays.LostLightWarning")  # 57 % vignetted on purpose
def test_prescription_vignetting_stays_finite() -> None:
    """A front aperture clipping 57 % of the light at 15 mm: the real pupil's shape and amplitude.

    Clipping moves the real-ray centroid from 2.2 px to 5.2 px; the wave PSF's centroid must follow
    (the centroid is the mean ray), within energy_outside × the kernel half-width (≈ 0.011 × 30 px).
    """
    import dataclasses

    from svblur.psf.real_rays import real_ray_kernel

    pr = _triplet()
    surfaces = list(pr.surfaces)
    surfaces[0] = dataclasses.replace(surfaces[0], semi_diameter=4.0)
    clipped = pr.replace(surfaces=tuple(surfaces))
    k, info = psf_kernel(clipped, 0.0, 15.0, 0.003, 61, model="diffraction", wavelength=LAM, ray_aiming="paraxial",
                         dtype=torch.float64, return_info=True)
    kr = real_ray_kernel(clipped, 0.0, 15.0, 0.003, 61, wavelength=LAM, ray_aiming="paraxial", dtype=torch.float64,
                         n_radial=64, n_angular=256)
    assert bool(torch.isfinite(k).all()) and float(k.sum()) == pytest.approx(1.0, abs=1e-12)
    c = torch.arange(61, dtype=torch.float64) - 30
    bound = float(info.energy_outside.max()) * 30
    assert float((k.sum(1) * c).sum()) == pytest.approx(float((kr.sum(1) * c).sum()), abs=bound)
    assert float((kr.sum(1) * c).sum()) > 4.5  # the clipped beam's centroid, far from the open lens's 2.2 px


def test_rgb_channel_kernels_of_a_perfect_lens() -> None:
    """Per-channel kernels: the Airy core widens with λ (peak R < G < B), each the weighted spectral sum."""
    from svblur.psf.diffraction import channel_diffraction_kernels
    from svblur.psf.spectrum import rgb_response

    resp = rgb_response(3)
    k = channel_diffraction_kernels(PERFECT, 0.0, 0.0, 0.003, 15, resp, dtype=torch.float64, pupil_samples=64,
                                    supersample=6)
    assert k.shape == (3, 15, 15)
    peaks = k.amax((-1, -2))
    assert float(peaks[0]) < float(peaks[1]) < float(peaks[2])
    g = diffraction_kernel(PERFECT, 0.0, 0.0, 0.003, 15, wavelength=resp.wavelengths[1],
                           wavelength_weights=resp.weights[1], dtype=torch.float64, pupil_samples=64, supersample=6)
    torch.testing.assert_close(k[1], g, rtol=0, atol=1e-13)


# ----------------------------------------------------------------------------- oracle (optional)
def test_against_prysm_for_the_third_order_wavefront() -> None:
    """prysm (an independent optics package; optional, never a core dependency) on the same pupil.

    W040 = 0.3, W020 = −0.4, W222 = 0.2 waves (field along x) at F/10: point intensities on a
    λN/4 grid, in Strehl units, agree to 2e-3 of the peak (measured 4e-4 with prysm 0.21.1: both
    sample a 256-cell pupil, prysm with a hard edge), and the astigmatic focal line has the same
    orientation (the transposed prysm PSF differs by 1e-2).
    Run with prysm importable, e.g. ``pip install --target DIR --no-deps prysm==0.21.1
    "setuptools<70"`` and ``PYTHONPATH=DIR``.
    """
    prysm = pytest.importorskip("prysm")
    from prysm import coordinates, geometry, propagation

    del prysm
    lam, R, Z, n = LAM, 1.0, 20.0, 256
    w040, w020, w222 = 0.3, -0.4, 0.2
    x = 2.0
    th = x / Z
    lens = Lens(B=-4 * w040 * lam / R**4, C=-w222 * lam / (R**2 * th**2), aperture_radius=R, z1=Z,
                z2=1 / (1 / Z - 2 * w020 * lam / R**2))
    pu = lens_pupil(lens, x, 0.0, n)
    lam_n = lam * float(lens.f_number)
    m, dxo = 33, lam_n / 4
    o = (torch.arange(m, dtype=torch.float64) - m // 2) * dxo
    ox, oy = torch.meshgrid(o, o, indexing="xy")
    mine = pupil_intensity(pu, lam, ox.reshape(-1), oy.reshape(-1)).reshape(m, m).cpu().numpy()
    xg, yg = coordinates.make_xy_grid(n, diameter=2 * R)
    r, t = coordinates.cart_to_polar(xg, yg)
    amp = geometry.circle(R, r).astype(float)
    rho = r / R
    w_nm = (w040 * rho**4 + w020 * rho**2 + w222 * (rho * np.cos(t)) ** 2) * lam * 1e6

    def psf(w: np.ndarray) -> np.ndarray:
        wf = propagation.Wavefront.from_amp_and_phase(amp, w, lam * 1e3, 2 * R / n)
        return wf.focus_fixed_sampling(float(lens.z2), dxo * 1e3, m).intensity.data

    ref = psf(w_nm) / psf(0 * w_nm).max()
    assert np.abs(mine - ref).max() < 2e-3
    assert np.abs(mine - ref.T).max() > 5 * np.abs(mine - ref).max()


# ----------------------------------------------------------------------------- PSFField
def test_psffield_auto_chooses_per_lens_and_says_why() -> None:
    """A sharp lens on fine pixels gets diffraction, a strongly defocused one rays; a batch of both mixes."""
    from svblur import PSFField

    lam_n = LAM * float(PERFECT.f_number)
    sharp = PSFField(PERFECT, (32, 32), lam_n, grid=(2, 2), kernel_size=21, model="auto", wavelength=LAM)
    assert sharp.model_choice is not None and sharp.model_choice.model == "diffraction"
    assert "model auto -> diffraction" in sharp.explain()
    direct = psf_kernel(PERFECT, sharp.node_x[0, 0], sharp.node_y[0, 0], lam_n, 21, model="diffraction",
                        wavelength=LAM, plane="sensor", dtype=torch.float32)
    torch.testing.assert_close(sharp.kernels[0, 0], direct, rtol=0, atol=1e-6)
    both = Lens.stack([PERFECT, PERFECT.replace(z2=25.0)])
    mixed = PSFField(both, (32, 32), lam_n, grid=(2, 2), kernel_size=21, model="auto", wavelength=LAM)
    assert mixed.model_choice is not None and mixed.model_choice.model == "mixed"
    assert mixed.model_choice.use_diffraction.tolist() == [True, False]
    # one sampling plan serves the whole batch (n from the blurred lens's reach): the sharp lens's kernels
    # then differ by the pupil-sampling error of the Airy test (≤ 2e-3 of the peak), not by the model
    torch.testing.assert_close(mixed.kernels[0], sharp.kernels, rtol=0, atol=2e-3 * float(sharp.kernels.max()))
    rays = PSFField(PERFECT.replace(z2=25.0), (32, 32), lam_n, grid=(2, 2), kernel_size=21, model="rays")
    torch.testing.assert_close(mixed.kernels[1], rays.kernels, rtol=0, atol=1e-6)


def test_psffield_diffraction_raises_the_kernel_size_for_the_airy_rings() -> None:
    from svblur import PSFField

    lam_n = LAM * float(PERFECT.f_number)
    f = PSFField(PERFECT, (32, 32), lam_n / 2, model="diffraction", wavelength=LAM)
    assert f.kernel_size >= 2 * 16 + 1  # 8 λN = 16 px each side beyond the geometric kernel
    assert "Airy rings" in f.explain()


# ----------------------------------------------------------------------------- augmentation layers
#: A nearly perfect MWIR lens: F/10 (λN = 40 µm at 4 µm), 0.05 waves of spherical; 20 µm pixels (Q = 2).
IR_LAM, IR_PITCH = 4e-3, 0.02
IR_SHARP = Lens(B=-2e-5, aperture_radius=2.5, z1=50.0, z2=50.0)
#: An F/2 lens 2 mm out of focus: a 0.5 mm blur radius (RMS spot 354 µm), 35x the Airy radius 9.8 µm.
IR_BLURRED = Lens(aperture_radius=12.5, z1=50.0, z2=52.0)


def _delta(n: int) -> torch.Tensor:
    x = torch.zeros(1, 1, n, n)
    x[..., n // 2, n // 2] = 1.0
    return x


def test_layer_auto_renders_the_diffraction_kernels_of_psffield() -> None:
    """Under model="auto" a diffraction-dominated lens gets PSFField(model="diffraction")'s kernels.

    The layer and the reference share the kernels' code, so the difference is the float32 FFT
    convolution's rounding (≲ 10 eps32 log2(N) of the peak, below 1e-5 of it); the geometric
    rendering of the same lens misses it by more than 2 % of the peak, so the test can fail.
    """
    x = _delta(64)
    plan = plan_lens_blur(x.shape, IR_SHARP, IR_PITCH, model="auto", boundary="zero",
                          psf_kwargs={"wavelength": IR_LAM})
    assert plan.model == "diffraction" and plan.diffraction is not None and plan.diffraction.tolist() == [True]
    assert "diffraction kernels: 1 of 1" in plan.explain() and "model auto -> diffraction" in plan.explain()
    # the kernel holds the Airy rings: the geometric K plus 8 λN/p = 16 px each side
    assert plan.kernel_size >= 33
    y = lens_blur(x, IR_SHARP, IR_PITCH, model="auto", boundary="zero", psf_kwargs={"wavelength": IR_LAM})
    ref = PSFField(IR_SHARP, (64, 64), IR_PITCH, plan.grid, plan.kernel_size, "diffraction", wavelength=IR_LAM)
    y_ref = SpatiallyVaryingBlur(ref.kernels, boundary="zero")(x)
    peak = float(y_ref.max())
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-5 * peak)
    # an invariant field (spherical only): the blurred delta is the kernel itself, centred on it
    h = plan.kernel_size // 2
    k = ref.kernels.reshape(-1, plan.kernel_size, plan.kernel_size)[0]
    torch.testing.assert_close(y[0, 0, 32 - h:32 + h + 1, 32 - h:32 + h + 1], k, rtol=0, atol=1e-5 * peak)
    # the geometric Gaussian with its Airy-core variance floor (0.42 λN)² misses the rings: 4.5 % of the
    # peak (measured), three orders of magnitude above the tolerance of the comparison
    geo = lens_blur(x, IR_SHARP, IR_PITCH, model="geometric", boundary="zero", psf_kwargs={"wavelength": IR_LAM})
    assert float((geo - y).abs().max()) > 0.02 * peak


def test_layer_auto_keeps_a_blur_dominated_lens_geometric_and_says_why() -> None:
    x = _delta(64)
    kw: dict[str, object] = dict(model="auto", boundary="zero", psf_kwargs={"wavelength": IR_LAM})
    plan = plan_lens_blur(x.shape, IR_BLURRED, IR_PITCH, None, **kw)
    crit = choose_model(IR_BLURRED, (64, 64), IR_PITCH, (31.5, 31.5), IR_LAM).criterion
    assert not bool(crit.use_diffraction) and float(crit.airy_to_spot) < 0.05  # the rule's verdict
    assert plan.model == "gaussian" and plan.diffraction is not None and not bool(plan.diffraction.any())
    assert "model auto -> gaussian" in plan.explain() and "geometric:" in plan.explain()
    torch.testing.assert_close(lens_blur(x, IR_BLURRED, IR_PITCH, None, **kw),
                               lens_blur(x, IR_BLURRED, IR_PITCH, None, **{**kw, "model": "geometric"}), rtol=0, atol=0)


def test_layer_auto_mixes_per_sample_and_matches_single_renders() -> None:
    """A per-sample batch of both lenses: one stage each, every sample as rendered alone."""
    x = _delta(64).expand(2, 1, 64, 64).clone()
    layer = LensBlur(Lens.stack([IR_SHARP, IR_BLURRED]), IR_PITCH, model="auto", boundary="zero",
                     psf_kwargs={"wavelength": IR_LAM})
    y = layer(x)
    plan = layer.last_plan
    assert plan is not None and plan.model == "gaussian+diffraction"
    assert plan.diffraction is not None and plan.diffraction.tolist() == [True, False]
    assert "diffraction kernels: 1 of 2" in layer.explain(x.shape)
    for i, lens in enumerate((IR_SHARP, IR_BLURRED)):
        alone = lens_blur(x[i:i + 1], lens, IR_PITCH, model="auto", boundary="zero",
                          psf_kwargs={"wavelength": IR_LAM}, grid=plan.grid)
        torch.testing.assert_close(y[i:i + 1], alone, rtol=0, atol=1e-5 * float(alone.max()))


def test_auto_model_choice_skips_only_where_the_pixel_rule_fails() -> None:
    """The cheap pre-test is the rule's pixel condition: None exactly when no lens can pass it."""
    big_pixels = 1.22 * LAM * float(PERFECT.f_number) / 0.3 * 1.01  # just below the pixel ratio 0.3
    assert auto_model_choice(PERFECT, (32, 32), big_pixels, (15.5, 15.5), LAM) is None
    crit = choose_model(PERFECT, (32, 32), big_pixels, (15.5, 15.5), LAM).criterion
    assert not bool(crit.use_diffraction) and float(crit.airy_to_pixel) < 0.3
    small = auto_model_choice(PERFECT, (32, 32), big_pixels / 1.02, (15.5, 15.5), LAM)
    assert small is not None and bool(small.use_diffraction)


def test_forced_diffraction_blurs_a_lens_the_geometric_model_leaves_alone() -> None:
    """A perfect lens is the identity geometrically; its Airy core (Q = 2) is not, so it is blurred."""
    x = _delta(64)
    assert plan_lens_blur(x.shape, IR_SHARP.replace(B=0.0), IR_PITCH, model="geometric").n_blurred == 0
    plan = plan_lens_blur(x.shape, IR_SHARP.replace(B=0.0), IR_PITCH, model="diffraction",
                          psf_kwargs={"wavelength": IR_LAM})
    assert plan.n_blurred == 1 and plan.model == "diffraction"


# ----------------------------------------------------------------------------- slow checks
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")  # λ/16 hits the caps
def test_ray_limit_converges_monotonically() -> None:
    """λ over a factor 16 on the comatic lens: the L1 distance to the rays kernel keeps falling."""
    x, y = torch.tensor(0.3, dtype=torch.float64), torch.tensor(-0.2, dtype=torch.float64)
    rays = psf_kernel(COMATIC, x, y, 0.004, 21, model="rays", dtype=torch.float64, n_radial=200, n_angular=400)
    errs = [float((diffraction_kernel(COMATIC, x, y, 0.004, 21, wavelength=lam, dtype=torch.float64)
                   - rays).abs().sum()) for lam in (1e-3, 2.5e-4, 6.25e-5)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.12


@pytest.mark.slow
def test_energy_outside_a_large_kernel_is_the_airy_tail() -> None:
    """K = 101 at Q = 2: energy_outside equals 1 − (closed-form Airy energy over the square) to 3e-3.

    The bound: the grey pupil edge damps the far field by up to 9 % at the window's edge (the n rule),
    applied to the ≈ 3 % of the energy that lies beyond 5 λN inside the kernel.
    """
    lam_n = LAM * float(PERFECT.f_number)
    p = lam_n / 2
    _, info = diffraction_kernel(PERFECT, 0.0, 0.0, p, 101, wavelength=LAM, return_info=True, dtype=torch.float64)
    ref = _airy_pixels(lam_n, p, 101, n_gl=8)
    assert abs(float(info.energy_outside) - (1 - float(ref.sum()))) < 3e-3


@pytest.mark.slow
@_REAL
def test_psffield_of_a_prescription_uses_the_real_pupil() -> None:
    """PSFField(prescription, model="diffraction") node kernels are psf_kernel's real-pupil kernels."""
    from svblur import PSFField

    pr = _triplet()
    f = PSFField(pr, (16, 16), 0.003, grid=(1, 1), kernel_size=15, model="diffraction", ray_aiming="paraxial")
    k = psf_kernel(pr, 0.0, 0.0, 0.003, 15, model="diffraction", ray_aiming="paraxial", plane="sensor",
                   center=(0.0, 0.0), dtype=torch.float32)
    torch.testing.assert_close(f.kernels[0, 0], k, rtol=0, atol=1e-6)
    assert "real exit pupil" in f.explain()


@pytest.mark.parametrize("aiming", ["paraxial", "real"])
@_REAL
def test_prescription_batched_pupil_equals_the_cell_by_cell_trace(monkeypatch: pytest.MonkeyPatch,
                                                                  aiming: str) -> None:
    """The batched pupil (one trace of a TRACE_SAMPLES² entrance-pupil grid for every field point and
    wavelength, refined by its cubic spline and read at the direction grid's entrance-pupil points) gives
    the kernels of the pupil traced cell by cell at its own points (``exact=True``), to 1e-3 of the peak.

    Measured 1.7e-4 to 6.3e-4 of the peak with the 48-cell table, both aimings (torch's bicubic on the
    96-cell table before issue 23: 2.3e-4 to 8.1e-4; it is first order, a = −0.75, and gave 3e-3 at 48
    cells). The off-axis point (−7, 8) mm is traced turned onto the y axis with half its pupil
    mirrored. The batched path traces once (the coarse extent's rays and the grid's in one pupil, issue 23)
    however many field points and wavelengths: no ray is lost on this triplet, so the coarse table serves
    (no retrace on the fine one).
    """
    import svblur.lenses.raytrace as rt
    import svblur.psf.real_pupil as rp

    pr = _triplet()
    ys = torch.tensor([0.0, 8.0], dtype=torch.float64)
    xs = torch.tensor([0.0, -7.0], dtype=torch.float64)  # on axis, and off both axes (the turned, mirrored trace)
    calls = {"n": 0}
    real_trace = rt.trace_rays

    def counting(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        return real_trace(*args, **kwargs)  # type: ignore[arg-type]

    def kernels(exact: bool) -> torch.Tensor:
        build, probe, lam, _, _ = rp.prescription_pupils(pr, xs, ys, ray_aiming=aiming, exact=exact)
        lam_e = lam.expand((2, lam.numel()))[..., None]
        k, _ = pupil_kernel(probe, lam_e, torch.ones_like(lam_e), torch.tensor(0.003, dtype=torch.float64), 21,
                            resample=build, pupil_samples=128)
        return k

    monkeypatch.setattr(rp, "trace_rays", counting)
    batched = kernels(False)
    assert calls["n"] == 1  # 2 field points x 3 wavelengths, one batched trace (the coarse rays in it)
    exact = kernels(True)
    assert calls["n"] == 1 + 1 + 2 * 3  # the reference: the coarse trace, then one per field point and wavelength
    assert float((batched - exact).abs().max()) < 1e-3 * float(exact.max())


# ----------------------------------------------------------------------------- sampling under autograd (issue 22)
def _sum_sq(z2: torch.Tensor, **kw: object) -> tuple[torch.Tensor, object]:
    lens = COMATIC.replace(z2=z2)
    k, info = diffraction_kernel(lens, 0.3, -0.2, 0.004, 15, return_info=True, dtype=torch.float64, **kw)
    return (k * k).sum(), info


def _plan_jump() -> float:
    """A z2 where the rules' pupil grid changes (bisection on n to 2e-6 mm, under no_grad)."""
    def n_of(z: float) -> int:
        with torch.no_grad():
            return int(_sum_sq(torch.tensor(z, dtype=torch.float64))[1].pupil_samples)  # type: ignore[attr-defined]

    lo, hi = 4.1, 4.2
    n_lo = n_of(lo)
    assert n_of(hi) != n_lo  # the plan does change over the bracket
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if n_of(mid) == n_lo else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")
def test_gradient_across_a_change_of_sampling_matches_a_finite_difference() -> None:
    """ΣK² differentiated at a z2 where the adaptive plan changes (n jumps): while a graph is recorded
    the plan is frozen, so the central difference at ±1e-5 mm (either side of the jump) agrees with
    autograd to 1e-4 relative; re-planned (no graph) the difference is off by more than 20 % (measured
    −0.102 against −0.0588), which is the jump the freeze removes."""
    import svblur.psf.diffraction as dif

    clear = getattr(dif, "clear_frozen_sampling", None)
    if clear is not None:
        clear()
    z, eps = _plan_jump(), 1e-5
    zt = torch.tensor(z, dtype=torch.float64, requires_grad=True)
    value, info = _sum_sq(zt)
    (grad,) = torch.autograd.grad(value, zt)
    plus = _sum_sq(torch.tensor(z + eps, dtype=torch.float64, requires_grad=True))[0]
    minus = _sum_sq(torch.tensor(z - eps, dtype=torch.float64, requires_grad=True))[0]
    fd = float((plus - minus).detach() / (2 * eps))
    assert fd == pytest.approx(float(grad), rel=1e-4)
    with torch.no_grad():  # re-planned either side: the jump is real, so the test could fail
        jump = float((_sum_sq(torch.tensor(z + eps, dtype=torch.float64))[0]
                      - _sum_sq(torch.tensor(z - eps, dtype=torch.float64))[0]) / (2 * eps))
    assert abs(jump - float(grad)) > 0.2 * abs(float(grad))
    # the plan is reusable by hand: the same grids give the same kernel bit for bit
    with torch.no_grad():
        again, info2 = _sum_sq(torch.tensor(z + eps, dtype=torch.float64), sampling=info.sampling)
    assert info2.sampling == info.sampling and float(again) == pytest.approx(float(plus.detach()), rel=1e-12)


def test_freeze_sampling_false_replans_under_autograd() -> None:
    from svblur.psf.diffraction import clear_frozen_sampling

    clear_frozen_sampling()
    z = torch.tensor(4.1, dtype=torch.float64, requires_grad=True)
    _, first = _sum_sq(z)
    with pytest.warns(DiffractionSamplingWarning, match=r"limited to \d+ \(frozen; .*clear_frozen_sampling"):
        _, frozen = _sum_sq(torch.tensor(4.2, dtype=torch.float64, requires_grad=True))
    _, free = _sum_sq(torch.tensor(4.2, dtype=torch.float64, requires_grad=True), freeze_sampling=False)
    assert frozen.sampling == first.sampling and free.sampling != first.sampling  # type: ignore[attr-defined]
    assert any("frozen" in note for note in frozen.notes)  # type: ignore[attr-defined]
    with pytest.raises(TypeError, match="sampling must be a DiffractionSampling"):
        _sum_sq(z, sampling=(64, 4, 15))


def test_aliasing_warning_leads_with_its_cause_and_the_setting_that_lifts_it() -> None:
    """The sub-sample cap: the message opens with the limit, what Q asks for and the setting to raise."""
    lam_n = LAM * float(PERFECT.f_number)
    with pytest.warns(DiffractionSamplingWarning) as rec:
        diffraction_kernel(PERFECT, 0.0, 0.0, 40 * lam_n, 9, max_supersample=3)
    msg = str(rec[0].message)
    assert msg.startswith("diffraction PSF: sub-samples per pixel limited to 3 (cap; Q asks for ")
    assert "raise max_supersample= to" in msg and msg.index("max_supersample") < msg.index("aliased")
    assert rec[0].filename == __file__  # points at this call, not at the library


def test_ray_table_spline_reproduces_lines_and_converges_at_fourth_order() -> None:
    """The real pupil's ray table is refined by its interpolating cubic spline (psf/real_pupil.py): a linear
    ramp comes back exactly (ends included: the linear end extension), and a smooth function converges
    as h⁴ ten cells from the ends (the error falls ≥ 12x when the table step halves, 16x in theory; nearer
    the ends the end rows' h² error, decaying as 0.27 per cell, takes over)."""
    from svblur.psf.real_pupil import UPSAMPLE, _spline_upsampler

    def err(m: int) -> float:
        up = _spline_upsampler(m, UPSAMPLE, torch.float64)
        c = (torch.arange(m, dtype=torch.float64) + 0.5) / m
        f = (torch.arange(m * UPSAMPLE, dtype=torch.float64) + 0.5) / (m * UPSAMPLE)
        got = up @ torch.sin(3.0 * c)
        inner = slice(10 * UPSAMPLE, -10 * UPSAMPLE)
        return float((got - torch.sin(3.0 * f))[inner].abs().max())

    m = 24
    up = _spline_upsampler(m, UPSAMPLE, torch.float64)
    ramp = torch.arange(m, dtype=torch.float64)
    fine = (torch.arange(m * UPSAMPLE, dtype=torch.float64) + 0.5) / UPSAMPLE - 0.5
    torch.testing.assert_close(up @ ramp, fine, rtol=0, atol=1e-12)
    assert err(32) > 12.0 * err(64)


@pytest.mark.parametrize("n", [2, 37])
def test_lens_pupil_on_the_grid_is_the_wavefront_polynomial(n):
    """Issue 23: the grid pupil's W, of one kernel (two thin products V Cᵀ Vᵀ on the cells' powers) and of
    a batch (the monomial table), is :func:`lens_wavefront` (the nine monomials) at the cell centres, for
    every Seidel term and a centre, to rounding; and the gradient through the field point is kept."""
    x = torch.tensor([0.0, 0.4, -0.7], dtype=torch.float64)
    y = torch.tensor([0.0, -0.3, 0.5], dtype=torch.float64, requires_grad=True)
    u = lens_pupil(COMATIC, 0.0, 0.0, n).u.to(torch.float64)
    w = lens_wavefront(COMATIC, x, y, u[None, :], u[:, None], center=(0.1, -0.2))
    batch = lens_pupil(COMATIC, x, y, n, center=(0.1, -0.2)).opd
    singles = torch.stack([lens_pupil(COMATIC, x[i], y[i], n, center=(0.1, -0.2)).opd for i in range(3)])
    assert batch.shape == singles.shape == w.shape == (3, n, n)
    for got in (batch, singles):
        torch.testing.assert_close(got, w, rtol=0, atol=1e-14 * float(w.detach().abs().max()))
    (g,) = torch.autograd.grad(singles.sum(), y)
    (g_ref,) = torch.autograd.grad(w.sum(), y)
    torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-12 * float(g_ref.abs().max()))


def _torch_spline_upsampler(m: int, factor: int) -> torch.Tensor:
    """The ray table's spline upsampler as torch built it before issue 21 item 3 (float64): the reference of
    :func:`svblur.psf.real_pupil._spline_upsampler`'s numpy construction."""
    f64 = torch.float64
    a = torch.diag(torch.full((m,), 4.0 / 6.0, dtype=f64))
    off = torch.full((m - 1,), 1.0 / 6.0, dtype=f64)
    a += torch.diag(off, 1) + torch.diag(off, -1)
    a[0, :2] = torch.tensor([1.0, 0.0], dtype=f64)
    a[-1, -2:] = torch.tensor([0.0, 1.0], dtype=f64)
    xf = (torch.arange(m * factor, dtype=f64) + 0.5) / factor - 0.5
    i0 = torch.floor(xf)
    t = xf - i0
    w = torch.stack(((1 - t) ** 3 / 6, (3 * t ** 3 - 6 * t ** 2 + 4) / 6, (-3 * t ** 3 + 3 * t ** 2 + 3 * t + 1) / 6,
                     t ** 3 / 6), -1)
    ev = torch.zeros(m * factor, m + 4, dtype=f64)
    ev.scatter_add_(1, i0.to(torch.int64)[:, None] + torch.arange(4)[None, :] + 1, w)
    ext = torch.zeros(m + 4, m, dtype=f64)
    ext[2:-2] = torch.eye(m, dtype=f64)
    for k, row in ((1, 1), (2, 0)):
        ext[row, 0], ext[row, 1] = k + 1.0, -float(k)
        ext[-1 - row, -1], ext[-1 - row, -2] = k + 1.0, -float(k)
    return ev @ ext @ torch.linalg.inv(a)


@pytest.mark.parametrize("m", [24, 32, 48, 64, 104, 150])
def test_ray_table_spline_upsampler_on_numpy_is_torchs_float32_table_bit_for_bit(m: int) -> None:
    """The upsampler built on numpy (issue 21 item 3: no torch first calls, no LAPACK inverse of torch's, in a
    first diffraction field) is the torch construction's table: float32 (what the kernels read) to the bit
    at the table sizes in use (48, the vignetted 104) and others, float64 to 1e-15."""
    from svblur.psf.real_pupil import UPSAMPLE, _spline_upsampler

    ref = _torch_spline_upsampler(m, UPSAMPLE)
    assert torch.equal(_spline_upsampler(m, UPSAMPLE, torch.float32), ref.to(torch.float32))
    torch.testing.assert_close(_spline_upsampler(m, UPSAMPLE, torch.float64), ref, rtol=0, atol=1e-15)
