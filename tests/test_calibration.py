"""Calibration: fit_lens on synthetic star grids rendered with the model itself, fit_lens_from_pair.

Properties: exact recovery from noise-free spots, errors that scale with the noise and agree
with the reported uncertainties, held-out predictions (points between the grid's spots) better
than a spatially invariant PSF, identifiability warnings, and clear errors for bad input.
"""

from __future__ import annotations

import warnings

import pytest
import torch

import svblur
from conftest import make_generator
from svblur.calibration import IdentifiabilityWarning, fit_lens, fit_lens_from_pair
from svblur.calibration.synthetic import add_sensor_noise, render_point_sources

P = 5.6e-3  # 4x the preset's pitch: a 128^2 image spans most of the singlet's field
N = 128


def _truth(defocus: float = -0.06) -> svblur.Lens:
    return svblur.presets.single_lens_camera(defocus=defocus)


def _geometry(lens: svblur.Lens) -> dict:
    return dict(
        pixel_pitch=P,
        aperture_radius=float(lens.aperture_radius),
        pupil_magnification=float(lens.pupil_magnification),
        z1=float(lens.z1),
        z2=float(lens.z2),
    )


def _grid(n: int = 4, lo: float = 16.0, size: int = N) -> torch.Tensor:
    r = torch.linspace(lo, size - 1 - lo, n, dtype=torch.float64)
    R, C = torch.meshgrid(r, r, indexing="ij")
    return torch.stack((R.reshape(-1), C.reshape(-1)), -1)


def _scene(
    lens: svblur.Lens, model: str = "gaussian", positions: torch.Tensor | None = None, quadrature: dict | None = None
) -> torch.Tensor:
    pos = _grid() if positions is None else positions
    img = render_point_sources(lens, (N, N), P, pos, flux=1.0, model=model, kernel_size=31, **(quadrature or {}))
    return img / img.max()


def _rel(fit, lens, names):
    return torch.tensor([fit.values[n] / float(getattr(lens, n)) - 1.0 for n in names])


def test_public_names():
    assert svblur.fit_lens is fit_lens and svblur.fit_lens_from_pair is fit_lens_from_pair


@pytest.mark.slow  # 2.5 s; the fast tier recovers a lens in test_fit_lens_from_pair_recovers_the_lens
def test_exact_recovery_noise_free_gaussian():
    lens = _truth()
    fit = fit_lens(_scene(lens), positions=_grid(), model="gaussian", **_geometry(lens))
    assert fit.fitted == ("B", "C", "D", "E", "F")
    assert float(_rel(fit, lens, fit.fitted).abs().max()) < 1e-6
    assert float(fit.correlations.min()) > 1 - 1e-9
    assert "identifiability" in fit.explain()


@pytest.mark.slow
def test_exact_recovery_noise_free_rays():
    lens = _truth()
    quad = dict(n_radial=48, n_angular=96)
    img = _scene(lens, model="rays", quadrature=quad)
    fit = fit_lens(img, positions=_grid(), model="rays", psf_kwargs=quad, **_geometry(lens))
    assert float(_rel(fit, lens, fit.fitted).abs().max()) < 1e-6


@pytest.mark.slow  # the fast tier: exact noise-free recovery; the docs' blocks fit noisy photographs
def test_error_grows_like_the_noise():
    """Same noise pattern at two amplitudes: in the linear regime the error scales with it."""
    lens = _truth().replace(E=0.0, F=0.0)  # the unfitted fields held at their true values (0)
    clean = _scene(lens)
    pattern = torch.randn(clean.shape, generator=make_generator(3), dtype=torch.float64)
    errs, sds = [], []
    for sigma in (1e-3, 4e-3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentifiabilityWarning)
            fit = fit_lens(
                clean + sigma * pattern,
                positions=_grid(),
                model="gaussian",
                fit=("B", "C", "D"),
                robust=False,
                **_geometry(lens),
            )
        errs.append(torch.tensor([fit.values[n] - float(getattr(lens, n)) for n in fit.fitted]))
        sds.append(torch.tensor([fit.uncertainties[n] for n in fit.fitted]))
    ratio = errs[1].norm() / errs[0].norm()
    assert 3.0 < float(ratio) < 5.3  # 4 in the linear regime
    unc_ratio = sds[1] / sds[0]
    assert bool(((unc_ratio > 3.5) & (unc_ratio < 4.5)).all())  # the standard errors scale too
    assert bool((errs[1].abs() < 5 * sds[1]).all())  # and describe the actual error


@pytest.mark.slow  # the fast tier: exact recovery (the fitted field equals the true one)
def test_held_out_points_beat_a_spatially_invariant_psf():
    lens = _truth()
    img = _scene(lens)
    img = add_sensor_noise(img, photons_per_unit=3000.0, read_noise=2e-3, generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        fit = fit_lens(img, positions=_grid(), model="gaussian", **_geometry(lens))
    held = _grid(3, lo=16 + (N - 33) / 6)  # the cell centres between the 4x4 grid's spots
    kf = fit.predict_kernels(held[:, 0], held[:, 1], 25)
    ux = (held[:, 1] - (N - 1) / 2) * P
    uy = (held[:, 0] - (N - 1) / 2) * P
    kt = svblur.psf_kernel(lens, ux, uy, P, 25, model="gaussian", plane="sensor", dtype=torch.float64)
    err_fit = (kf - kt).norm(dim=(-1, -2)) / kt.norm(dim=(-1, -2))
    centre = svblur.psf_kernel(lens, 0.0, 0.0, P, 25, model="gaussian", plane="sensor", dtype=torch.float64)
    # a shift-invariant model's best case: the true centre PSF moved onto each true centroid
    err_inv = torch.stack(
        [
            (
                torch.roll(
                    centre,
                    (
                        round(float(kt[i].sum(-1) @ torch.arange(25.0).double()) - 12),
                        round(float(kt[i].sum(-2) @ torch.arange(25.0).double()) - 12),
                    ),
                    (0, 1),
                )
                - kt[i]
            ).norm()
            / kt[i].norm()
            for i in range(len(kt))
        ]
    )
    assert float(err_fit.max()) < 0.1 * float(err_inv.median())
    # Gaussian spots carry no third moments: when the fit took the other root of the defocus /
    # spherical quadratic (same PSFs, as the held-out check shows), it must have said so.
    wrong_root = abs(fit.values["B"] / float(lens.B) - 1) > 0.1
    assert not wrong_root or any("two lenses fit equally well" in s for s in fit.identifiability)


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_E_without_positions_is_dropped_with_a_warning():
    lens = _truth().replace(E=0.0)
    with pytest.warns(IdentifiabilityWarning, match="E .*not identifiable without positions"):
        fit = fit_lens(
            _scene(lens), model="gaussian", fit=("B", "C", "D", "E"), initial={"F": 0.008}, **_geometry(lens)
        )
    assert "E" not in fit.fitted
    assert any("positions" in s for s in fit.identifiability)
    assert float(_rel(fit, lens, ("B", "C", "D")).abs().max()) < 1e-6


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_sign_ambiguity_at_focus_is_reported():
    lens = _truth().replace(F=0.0, E=0.0)
    lens = lens.replace(z2=lens.z1)  # t = 0: the PSF is invariant under (B, C, D) -> -(B, C, D)
    with pytest.warns(IdentifiabilityWarning, match="sign of B, C, D is not identified"):
        fit = fit_lens(_scene(lens), positions=_grid(), model="gaussian", fit=("B", "C", "D"), **_geometry(lens))
    mags = torch.tensor([abs(fit.values[n]) / abs(float(getattr(lens, n))) - 1 for n in fit.fitted])
    assert float(mags.abs().max()) < 1e-6  # the magnitudes (and the PSF field) are still recovered


def test_bad_input_errors():
    lens = _truth()
    geo = _geometry(lens)
    noise = 0.01 * torch.randn(N, N, generator=make_generator(0), dtype=torch.float64)
    with pytest.raises(ValueError, match="no spots found"):
        fit_lens(noise, model="gaussian", **geo)
    img = _scene(lens)
    with pytest.raises(ValueError, match="all 16 spots are saturated"):
        fit_lens(img.clamp(max=0.05), model="gaussian", **geo)
    with pytest.raises(TypeError, match="gamma-encoded"):
        fit_lens((img * 255).to(torch.uint8), model="gaussian", **geo)
    with pytest.raises(ValueError, match="not linear"):
        fit_lens(torch.round((img.clamp(0, 1) ** (1 / 2.2)) * 255) / 255, model="gaussian", **geo)
    two = _scene(lens, positions=_grid(2, lo=40))
    with pytest.raises(ValueError, match="fewer spots than parameters"):
        fit_lens(two, model="gaussian", positions=_grid(2, lo=40), **geo)
    with pytest.raises(ValueError, match="fittable"):
        fit_lens(img, model="gaussian", fit=("B", "G"), **geo)
    with pytest.raises(ValueError, match="model must be one of"):
        fit_lens(img, model="airy", **geo)


def test_fit_lens_from_pair_recovers_the_lens():
    lens = _truth()
    g = make_generator(1)
    sharp = (torch.rand(16, 16, generator=g) > 0.5).double().repeat_interleave(8, 0).repeat_interleave(8, 1)
    field = svblur.PSFField(
        lens, (N, N), P, grid=(5, 5), kernel_size=21, model="gaussian", distortion="kernel", dtype=torch.float64
    )
    sigma = 0.01
    y = field.operator(boundary="reflect")(sharp[None, None])[0, 0] + sigma * torch.randn(
        N, N, generator=g, dtype=torch.float64
    )
    # max_iter 15 (of the default 30) per level: LBFGS has converged by then (the same values to
    # 0.01 sigma as with 30), so a fit that needs more evaluations fails here rather than passing slowly.
    fit = fit_lens_from_pair(
        y, sharp, kernel_size=21, fit=("B", "C", "D", "F"), initial={"E": 0.3}, max_iter=15, **_geometry(lens)
    )
    for n in fit.fitted:
        assert abs(fit.values[n] - float(getattr(lens, n))) < 5 * fit.uncertainties[n], n
    assert abs(fit.reduced_chi2 - 1.0) < 0.1
    assert "fit_lens_from_pair" in fit.explain()


@pytest.mark.slow
def test_uncertainties_describe_the_errors():
    """Over noise draws the errors are distributed like the reported standard errors.

    Skew-normal spots and model: the third moments separate the two roots of the defocus /
    spherical quadratic that second moments alone cannot (see the held-out test)."""
    lens = _truth()
    clean = _scene(lens, model="skew_normal")
    z = []
    for seed in range(4):
        img = add_sensor_noise(
            clean + 0.01, photons_per_unit=3000.0, read_noise=2e-3, generator=torch.Generator().manual_seed(seed)
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentifiabilityWarning)
            fit = fit_lens(img, positions=_grid(), model="skew_normal", **_geometry(lens))
        z += [(fit.values[n] - float(getattr(lens, n))) / fit.uncertainties[n] for n in fit.fitted]
    zt = torch.tensor(z)
    assert float(zt.abs().max()) < 4.0
    assert 0.25 < float((zt * zt).mean()) < 3.0  # chi^2 with 20 dof: mean 1, 5-95 % range ~0.5-1.6


@pytest.mark.slow
def test_gamma_encoded_float_image_is_rejected():
    """A float image with a display gamma (not on the 8-bit lattice): the rays spots' profiles betray it."""
    lens = _truth()
    quad = dict(n_radial=48, n_angular=96)
    img = _scene(lens, model="rays", quadrature=quad) + 0.05
    img = add_sensor_noise(img, photons_per_unit=3000.0, read_noise=2e-3, generator=torch.Generator().manual_seed(0))
    geo = _geometry(lens)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        linear = fit_lens(img, positions=_grid(), model="rays", psf_kwargs=quad, **geo)
        assert any("exponent" in s for s in linear.identifiability)
        with pytest.raises(ValueError, match="not linear"):
            fit_lens(img.clamp_min(0) ** (1 / 2.2), positions=_grid(), model="rays", psf_kwargs=quad, **geo)


@pytest.mark.slow
def test_channels_give_a_batched_lens():
    lens = _truth().replace(E=0.0, F=0.0)
    img = _scene(lens)
    fit = fit_lens(torch.stack((img, img)), positions=_grid(), model="gaussian", fit=("B", "C", "D"), **_geometry(lens))
    assert fit.lens.batch_shape == (2,)
    assert torch.allclose(fit.lens.B, lens.B.expand(2), rtol=1e-6)
