"""Closed-form PSF moments (corrected Eq. 4-20 + centroid) held to the ray tracer."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from _optics_cases import COEFS, FIELD_X, FIELD_Y, GEOM, relative_errors, sweep_lenses, traced_moments
from conftest import lens_fields
from svblur.optics import Lens
from svblur.optics.moments import PSFMoments, SeidelConstants, _moment_polynomials, psf_moments, seidel_constants
from svblur.optics.trace import spot_moments, trace_spots

TOL = 1e-9

CASES = sweep_lenses()


@pytest.mark.parametrize("name,lens,plane", CASES, ids=[c[0] for c in CASES])
def test_closed_form_matches_tracer(name, lens, plane):
    closed = psf_moments(lens, FIELD_X, FIELD_Y, plane=plane)
    traced = traced_moments(lens, FIELD_X, FIELD_Y, plane=plane)
    errs = relative_errors(closed, traced)
    assert max(errs.values()) <= TOL, errs


def test_sweep_is_not_trivial():
    # The sweep must exercise non-zero third moments, centroid shifts and Z1 = inf.
    lens = Lens(**COEFS, **GEOM, z2=0.93 * GEOM["z1"])
    m = psf_moments(lens, FIELD_X, FIELD_Y)
    assert float(m.third.abs().max()) > 1e-3 * float((m.mu20 + m.mu02).max()) ** 1.5
    assert any("z1inf" in c[0] for c in CASES) and any("z1neg" in c[0] for c in CASES)


def test_sensor_plane_equals_focused_plane_for_finite_z1():
    lens = Lens(**COEFS, **GEOM, z2=1.07 * GEOM["z1"])
    r = lens.ratio
    a = psf_moments(lens, FIELD_X, FIELD_Y, plane="focused")
    b = psf_moments(lens, r * FIELD_X, r * FIELD_Y, plane="sensor")
    for u, v in zip(a, b, strict=True):
        assert torch.allclose(u, v, rtol=1e-12, atol=1e-18)


def test_sensor_plane_is_continuous_at_z1_infinity():
    u = torch.tensor([0.0, 0.3])
    v = torch.tensor([0.2, -0.1])
    inf = psf_moments(Lens(**COEFS, aperture_radius=0.9, pupil_magnification=1.3, z1=math.inf, z2=4.0), u, v,
                      plane="sensor")
    far = psf_moments(Lens(**COEFS, aperture_radius=0.9, pupil_magnification=1.3, z1=1e12, z2=4.0), u, v,
                      plane="sensor")
    for a, b in zip(inf, far, strict=True):
        assert torch.isfinite(a).all()
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-20)


def test_focused_plane_at_z1_infinity_on_axis_is_the_pupil_disk():
    lens = Lens(B=0.0, aperture_radius=0.5, pupil_magnification=2.0, z1=math.inf, z2=3.0)
    m = psf_moments(lens, 0.0, 0.0)
    # r = 0, t = 1: the spot is the exit pupil disk (radius |M|R), variance (MR)^2/4.
    assert float(m.mu20) == pytest.approx((2.0 * 0.5) ** 2 / 4, rel=1e-15)


def test_centroid_formula():
    lens = Lens(**COEFS, **GEOM, z2=0.95 * GEOM["z1"])
    m = psf_moments(lens, FIELD_X, FIELD_Y)
    r = lens.ratio
    theta2 = (lens.pupil_magnification / lens.z1) ** 2 * (FIELD_X**2 + FIELD_Y**2)
    expect = r * FIELD_X * (1 - lens.F * lens.aperture_radius**2 - lens.E * theta2)
    assert torch.allclose(m.mean_x, expect, rtol=1e-14)


def test_no_coma_means_no_third_moments():
    lens = Lens(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.0, **GEOM, z2=3.5)
    m = psf_moments(lens, FIELD_X, FIELD_Y)
    assert torch.count_nonzero(m.third) == 0


def test_sign_of_pupil_magnification_does_not_matter():
    a = psf_moments(Lens(**COEFS, aperture_radius=0.9, pupil_magnification=1.36, z1=4.08, z2=3.9), FIELD_X, FIELD_Y)
    b = psf_moments(Lens(**COEFS, aperture_radius=0.9, pupil_magnification=-1.36, z1=4.08, z2=3.9), FIELD_X, FIELD_Y)
    for u, v in zip(a, b, strict=True):
        assert torch.allclose(u, v, rtol=1e-13, atol=1e-20)


# --------------------------------------------------------------------------- the paper's print
def _printed(lens: Lens, which: str) -> SeidelConstants:
    """The corrected constants with ONE printed (wrong) term of Eq. 16-20 put back."""
    S = seidel_constants(lens)._asdict()
    B, C, D, F = lens.B, lens.C, lens.D, lens.F
    R, M, Z1, Z2 = lens.aperture_radius, lens.pupil_magnification, lens.z1, lens.z2
    if which == "S6_sign":
        S["S6"] = (2 * C + D) ** 2 * F * M**2 * R**4 * Z2**3 / (6 * Z1**5)
    elif which == "S7_factor":
        S["S7"] = -(C + D) * (2 * C + D) * F * M**2 * R**4 * Z2**3 / (6 * Z1**5)
    elif which == "S8_term1":
        S["S8"] = S["S8"] + (2 * C + D) * F * M**2 * R**4 * (Z1 - Z2) * Z2**2 / Z1**4 \
            - (2 * C + D) * F * M**2 * R**4 * (Z1 - Z2) * Z2**3 / (6 * Z1**5)
    elif which == "S9_term1":
        S["S9"] = S["S9"] + (C + D) * F * M**2 * R**4 * (Z1 - Z2) * Z2**2 / (3 * Z1**4) \
            - (C + D) * F * M**2 * R**4 * (Z1 - Z2) * Z2**3 / (3 * Z1**4)
    elif which == "S9_term3":
        S["S9"] = S["S9"] + F**3 * R**6 * Z2**3 / (12 * Z1**3) - F**3 * R**6 * Z2**3 / (12 * Z1**2)
    elif which == "S10_term2":
        S["S10"] = S["S10"] + 7 * B * F * R**6 * (Z1 - Z2) * Z2**2 / (24 * Z1**2) \
            - 7 * B * F * R**6 * (Z1 - Z2) * Z2**2 / (24 * Z1**3)
    return SeidelConstants(**S)


def _printed_basis_mu30(S, x, y):
    """Eq. 7 as printed: S6 (3x^5 - x y^4)."""
    mus = list(_moment_polynomials(S, x, y))
    mus[3] = mus[3] - S.S6 * (3 * x**5 - 3 * x * y**4) + S.S6 * (3 * x**5 - x * y**4)
    return mus


PRINTED = ["S6_sign", "S7_factor", "S8_term1", "S9_term1", "S9_term3", "S10_term2", "basis_mu30"]


@pytest.mark.parametrize("which", PRINTED)
def test_each_printed_misprint_disagrees_with_the_tracer(which):
    # Strong field curvature and coma, far off axis and defocused, so every term is visible.
    lens = Lens(B=-0.3, C=-0.8, D=-0.5, E=0.0, F=0.3, aperture_radius=1.0, pupil_magnification=1.2,
                z1=2.0, z2=2.6)
    x = torch.tensor([1.1, -0.7], dtype=torch.float64)
    y = torch.tensor([0.9, 1.2], dtype=torch.float64)
    traced = spot_moments(trace_spots(lens, x, y))
    S = seidel_constants(lens)
    good = _moment_polynomials(S, x, y)
    bad = _printed_basis_mu30(S, x, y) if which == "basis_mu30" else _moment_polynomials(_printed(lens, which), x, y)
    ref3 = torch.stack(traced[5:]).abs().max()
    err_good = max(float((g - t).abs().max()) for g, t in zip(good[3:], traced[5:], strict=True)) / float(ref3)
    err_bad = max(float((b - t).abs().max()) for b, t in zip(bad[3:], traced[5:], strict=True)) / float(ref3)
    assert err_good <= TOL
    assert err_bad > 1e-3, f"printed {which} is indistinguishable here ({err_bad:.2e})"


# --------------------------------------------------------------------------- properties
lens_strategy = lens_fields()


@settings(max_examples=60, deadline=None)
@given(lens_strategy, st.floats(-1, 1), st.floats(-1, 1))
def test_property_closed_form_matches_tracer(fields, u, v):
    lens = Lens(**fields)
    closed = psf_moments(lens, u, v, plane="sensor")
    traced = traced_moments(lens, u, v, plane="sensor")
    errs = relative_errors(closed, traced)
    assert max(errs.values()) <= TOL, errs


@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_wrt_lens_fields(fast_mode):
    names = ["B", "C", "D", "E", "F", "aperture_radius", "pupil_magnification", "z1", "z2"]
    base = dict(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02, aperture_radius=0.9, pupil_magnification=1.36,
                z1=4.08, z2=3.9)
    x = torch.tensor([0.3, -0.2], dtype=torch.float64)
    y = torch.tensor([0.1, 0.4], dtype=torch.float64)
    for plane in ("focused", "sensor"):
        def f(*vals, plane=plane):
            m = psf_moments(Lens(**dict(zip(names, vals, strict=True))), x, y, plane=plane)
            return torch.stack(tuple(m))
        inputs = tuple(torch.tensor(base[n], dtype=torch.float64, requires_grad=True) for n in names)
        assert torch.autograd.gradcheck(f, inputs, fast_mode=fast_mode)


def test_batched_lens_broadcasts_against_field_points():
    lens = Lens(B=torch.tensor([[-0.04], [0.0], [0.02]]), **GEOM, z2=3.9)
    m = psf_moments(lens, FIELD_X, FIELD_Y)
    assert m.mu20.shape == (3, 5)
    one = psf_moments(lens[1], FIELD_X, FIELD_Y)
    assert torch.equal(m.mu20[1], one.mu20)


def test_moment_fields_and_helpers():
    m = psf_moments(Lens(**COEFS, **GEOM, z2=3.9), FIELD_X, FIELD_Y)
    assert isinstance(m, PSFMoments) and m.mean.shape == (5, 2) and m.cov.shape == (5, 2, 2)
    assert m.third.shape == (5, 4) and all(t.dtype == torch.float64 for t in m)


@pytest.mark.parametrize("bad,err", [
    (dict(lens="lens"), TypeError),
    (dict(x=float("nan")), ValueError),
    (dict(x=torch.tensor([1.0, 2.0]), y=torch.tensor([1.0, 2.0, 3.0])), ValueError),
    (dict(plane="pupil"), ValueError),
    (dict(x="a"), TypeError),
])
def test_bad_input(bad, err):
    kw = dict(lens=Lens(**COEFS, **GEOM, z2=3.9), x=0.1, y=0.2, plane="focused")
    kw.update(bad)
    with pytest.raises(err):
        psf_moments(kw["lens"], kw["x"], kw["y"], plane=kw["plane"])


@pytest.mark.parametrize("plane", ["focused", "sensor"])
@pytest.mark.parametrize("z1", [4.0757, -50.0, math.inf])
def test_one_lens_at_one_point_equals_the_batched_path(plane, z1):
    """A single lens at a single point takes the float arithmetic path (issue 23): the same moments as the
    tensor path of a batch holding that point, to rounding (1e-14 relative)."""
    if plane == "focused" and math.isinf(z1):
        pytest.skip("x* is infinite at Z1 = inf on the focused plane")
    lens = Lens(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.008, aperture_radius=0.47, pupil_magnification=-1.36,
                z1=z1, z2=4.0761)
    one = psf_moments(lens, 0.3, -0.2, plane=plane)
    many = psf_moments(lens, torch.tensor([0.3, 0.1], dtype=torch.float64),
                       torch.tensor([-0.2, 0.4], dtype=torch.float64), plane=plane)
    for a, b in zip(one, many, strict=True):
        assert a.shape == () and a.dtype == torch.float64
        assert float(a) == pytest.approx(float(b[0]), rel=1e-14, abs=1e-300)


def test_one_lens_with_a_gradient_keeps_the_tensor_path():
    """A lens field that requires grad still gets its gradient from a single-point call."""
    b = torch.tensor(-0.04, dtype=torch.float64, requires_grad=True)
    lens = Lens(B=b, C=-0.17, D=-0.28, E=0.3, F=0.008, aperture_radius=0.47, z1=10.0, z2=4.0)
    psf_moments(lens, 0.3, 0.2).mu20.backward()
    assert b.grad is not None and float(b.grad) != 0.0
