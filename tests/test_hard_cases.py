"""The hard numerical cases of docs/model.md §6: each stays finite and behaves as documented."""
from __future__ import annotations

import math

import pytest
import torch

from svblur.optics import Lens
from svblur.optics.moments import psf_moments
from svblur.optics.trace import spot_moments, trace_spots
from svblur.psf import fit_skew_normal, psf_kernel

F64 = torch.float64
GEOM = dict(aperture_radius=0.5, pupil_magnification=1.3, z1=4.0)
MODELS = ("gaussian", "skew_normal", "rays")


def _sane(k: torch.Tensor, dtype=F64) -> None:
    assert torch.isfinite(k).all() and bool((k >= 0).all())
    tol = 1e-5 if k.dtype == torch.float32 else 1e-12
    assert torch.allclose(k.sum((-2, -1)), torch.ones(k.shape[:-2], dtype=k.dtype), atol=tol)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("coefs", [{}, {"E": 0.4}])
def test_in_focus_on_axis_is_a_delta(model, coefs):
    lens = Lens(**coefs, **GEOM, z2=4.0)
    m = psf_moments(lens, 0.0, 0.0)
    assert all(float(t) == 0.0 for t in m)
    k = psf_kernel(lens, 0.0, 0.0, 0.01, 7, model=model, variance_floor=0.0, dtype=F64)
    _sane(k)
    assert float(k[3, 3]) > 0.999  # everything in the centre pixel
    # With the default diffraction floor (0.42 λ N)² it is a finite, tiny Gaussian.
    k = psf_kernel(lens, 0.0, 0.0, 1e-4, 7, model="gaussian", dtype=F64)
    _sane(k)
    assert float(k[3, 3]) < 0.9


@pytest.mark.parametrize("model", MODELS)
def test_astigmatic_line_focus(model):
    lens = Lens(C=-0.3, **GEOM, z2=4.0)  # in focus, astigmatism only: a line (rank-1 Σ)
    x, y = torch.tensor([0.6], dtype=F64), torch.tensor([0.0], dtype=F64)
    m = psf_moments(lens, x, y)
    assert float(m.mu02) == pytest.approx(0.0, abs=1e-30) and float(m.mu20) > 0
    k = psf_kernel(lens, x, y, 2e-3, 21, model=model, variance_floor=0.0, dtype=F64)
    _sane(k)
    rows = k[0].sum(-1)
    assert float(rows[10]) > 0.99  # horizontal line: one row
    assert float(k[0].sum(0).max()) < 0.5  # spread over columns


def test_line_focus_float32_closed_form_stays_positive_semidefinite():
    # Rotated line focus along a diagonal: float32 inputs, 200 points on the line.
    lens = Lens(C=-0.3, **GEOM, z2=4.0)
    t = torch.linspace(-0.7, 0.7, 200, dtype=torch.float32)
    m = psf_moments(lens, t, t)  # computed in float64 whatever the input dtype
    assert m.mu20.dtype == F64
    det = m.mu20 * m.mu02 - m.mu11**2
    assert float(det.min()) >= -1e-12 * float((m.mu20 * m.mu02).max())
    for model in ("gaussian", "skew_normal"):
        k = psf_kernel(lens, t, t, 2e-3, 15, model=model)
        assert k.dtype == torch.float32
        _sane(k)


@pytest.mark.parametrize("which", ["sagittal", "tangential"])
def test_focal_surface_crossing_the_sensor(which):
    # Defocus + field curvature: on the ring θ² = −(1 − r) M² / (Z2 k) the spot degenerates,
    # k = D (sagittal: with D alone the spot collapses to a point) or 2C + D (tangential).
    z2 = 3.8
    r = z2 / GEOM["z1"]
    M = GEOM["pupil_magnification"]
    if which == "sagittal":
        lens = Lens(D=-0.3, **GEOM, z2=z2)
        k_curv = -0.3
    else:
        lens = Lens(C=-0.2, D=-0.1, **GEOM, z2=z2)
        k_curv = 2 * -0.2 + -0.1
    theta = math.sqrt(-(1 - r) * M**2 / (z2 * k_curv))
    x_star = theta * GEOM["z1"] / M
    m = psf_moments(lens, torch.tensor(x_star, dtype=F64), torch.tensor(0.0, dtype=F64))
    axis = psf_moments(lens, 0.0, 0.0)
    if which == "sagittal":
        assert float(m.mu20 + m.mu02) < 1e-12 * float(axis.mu20)  # a point
    else:
        assert float(m.mu20) < 1e-12 * float(axis.mu20) < float(m.mu02)  # a line along y
    for model in MODELS:
        _sane(psf_kernel(lens, x_star, 0.0, 2e-3, 15, model=model, dtype=F64))


@pytest.mark.parametrize("model", MODELS)
def test_object_at_front_focus_z1_infinite(model):
    lens = Lens(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02, aperture_radius=0.5, pupil_magnification=1.3,
                z1=math.inf, z2=4.0)
    u = torch.tensor([0.0, 0.3, -0.5], dtype=F64)
    m = psf_moments(lens, u, u, plane="sensor")
    assert all(torch.isfinite(t).all() for t in m)
    _sane(psf_kernel(lens, u, u, 0.01, 41, model=model, plane="sensor"))


def test_pure_coma_exceeds_the_skew_normal_limit_and_is_clipped():
    # In-focus pure coma: maximal whitened directional skewness exactly 1 > 0.9953.
    lens = Lens(F=0.05, **GEOM, z2=4.0)
    x, y = torch.tensor([0.6, 0.3], dtype=F64), torch.tensor([0.0, 0.5], dtype=F64)
    m = psf_moments(lens, x, y)
    ang = torch.linspace(0, math.pi, 2001, dtype=F64)
    L = torch.linalg.cholesky(m.cov)
    W = torch.linalg.inv(L)
    v = torch.stack((torch.cos(ang), torch.sin(ang)), -1)  # whitened directions
    u = torch.einsum("bij,ai->baj", W, v)  # raw direction Wᵀv, per field point
    t = m.third
    s = (t[:, None, 0] * u[..., 0] ** 3 + 3 * t[:, None, 1] * u[..., 0] ** 2 * u[..., 1]
         + 3 * t[:, None, 2] * u[..., 0] * u[..., 1] ** 2 + t[:, None, 3] * u[..., 1] ** 3)
    assert torch.allclose(s.abs().max(-1).values, torch.ones(2, dtype=F64), atol=1e-5)
    assert bool(fit_skew_normal(m.mean, m.cov, m.third).clipped.all())
    k, info = psf_kernel(lens, x, y, 2e-3, 31, model="skew_normal", return_info=True, variance_floor=0.0)
    assert bool(info.clipped.all())
    # The diffraction floor (0.42 λ N)² broadens the core enough here to bring it back inside.
    _, info = psf_kernel(lens, x, y, 2e-3, 31, model="skew_normal", return_info=True)
    assert not bool(info.clipped.any())
    _sane(k)


def test_non_rank_one_third_moments_report_a_residual():
    # Coma on the x axis: T ∝ (1/4, 0, 1/12, 0) up to sign, which no rank-1 tensor matches.
    lens = Lens(F=0.05, **GEOM, z2=4.0)
    m = psf_moments(lens, torch.tensor([0.6], dtype=F64), torch.tensor([0.0], dtype=F64))
    t = m.third[0]
    assert float(t[1]) == 0.0 and float(t[3]) == 0.0
    assert float(t[0] / t[2]) == pytest.approx(3.0, rel=1e-12)
    fit = fit_skew_normal(m.mean, m.cov, m.third)
    assert float(fit.third_residual) > 0.3


def test_huge_defocus_is_finite_and_is_the_scaled_pupil_disk():
    for z2 in (1e-3, 400.0):
        lens = Lens(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02, **GEOM, z2=z2)
        m = psf_moments(lens, 0.2, -0.1)
        ref = spot_moments(trace_spots(lens, 0.2, -0.1))
        assert all(torch.isfinite(t).all() for t in m)
        assert float(m.mu20) == pytest.approx(float(ref.mu20), rel=1e-9)
    lens = Lens(**GEOM, z2=400.0)
    m = psf_moments(lens, 0.0, 0.0)
    t = 1 - 400.0 / 4.0
    assert float(m.mu20) == pytest.approx((t * 1.3 * 0.5) ** 2 / 4, rel=1e-13)


@pytest.mark.parametrize("field,value", [("pupil_magnification", 0.0), ("z1", 0.0)])
def test_degenerate_geometry_is_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        Lens(**{**GEOM, field: value}, z2=4.0)
