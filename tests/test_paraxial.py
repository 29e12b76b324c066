"""First-order optics: closed forms, Lagrange invariant, reversal, scaling, thin-lens limit."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from svblur.lenses import Prescription, Surface

pytestmark = pytest.mark.cpu_only(reason="the real-lens family (prescriptions) runs on the CPU in float64 by design")


def thick_lens(r1, r2, t, n, **kw):
    return Prescription([Surface(r1, t, n, stop=True), Surface(r2, None)], entrance_pupil_diameter=2.0, **kw)


def test_thick_lens_closed_form():
    r1, r2, t, n = 40.0, -60.0, 6.0, 1.6
    c1, c2 = 1 / r1, 1 / r2
    power = (n - 1) * (c1 - c2) + (n - 1) ** 2 * t * c1 * c2 / n
    f = 1 / power
    px = thick_lens(r1, r2, t, n).paraxial()
    assert float(px.efl) == pytest.approx(f, rel=1e-13)
    assert float(px.bfd) == pytest.approx(f * (1 - (n - 1) * t * c1 / n), rel=1e-13)
    assert float(px.ffd) == pytest.approx(f * (1 + (n - 1) * t * c2 / n), rel=1e-13)
    assert float(px.rear_principal_z) == pytest.approx(t - f * (n - 1) * t * c1 / n, rel=1e-12)


def test_pupils_of_a_front_stop_singlet():
    # thin lens f at z = d behind the stop: exit pupil = image of the stop, 1/s' = 1/f - 1/d
    f, d = 50.0, 20.0
    n = 1.5
    c = 1 / (2 * (n - 1) * f)
    p = Prescription(
        [Surface(math.inf, d, stop=True, semi_diameter=3.0), Surface(1 / c, 1e-9, n), Surface(-1 / c, None)]
    )
    px = p.paraxial()
    s_img = 1 / (1 / f - 1 / d)  # negative: virtual exit pupil in front of the lens
    assert float(px.exit_pupil.z) == pytest.approx(d + s_img, rel=1e-6)
    assert float(px.pupil_magnification) == pytest.approx(-s_img / d, rel=1e-6)
    assert float(px.entrance_pupil.z) == 0.0 and float(px.entrance_pupil.radius) == 3.0
    assert float(px.exit_pupil.radius) == pytest.approx(3.0 * abs(s_img / d), rel=1e-6)


def test_finite_object_lens_law_and_magnification():
    f = 50.0
    p = Prescription(
        [Surface(2 * 0.5 * f, 1e-9, 1.5, stop=True), Surface(-0.5 * 2 * f, None)],
        entrance_pupil_diameter=5.0,
        object_distance=200.0,
    )
    px = p.paraxial()
    s2 = 1 / (1 / px.efl - 1 / 200.0)
    assert float(px.image_distance) == pytest.approx(float(s2), rel=1e-7)
    assert float(px.magnification) == pytest.approx(-float(s2) / 200.0, rel=1e-7)
    assert float(px.working_f_number) == pytest.approx(float(s2) / 5.0, rel=1e-6)


def test_field_angle_gives_image_height():
    p = thick_lens(40.0, -60.0, 6.0, 1.6, field_angle=10.0)
    px = p.paraxial()
    assert float(px.field_height) == pytest.approx(float(px.efl) * math.tan(math.radians(10.0)), rel=1e-12)
    assert float(px.chief.y_image) == pytest.approx(float(px.field_height), rel=1e-12)


def random_lens(draw, n_el):
    surfs = []
    for k in range(n_el):
        r1 = draw(st.floats(15.0, 200.0)) * draw(st.sampled_from([1, -1]))
        r2 = draw(st.floats(15.0, 200.0)) * draw(st.sampled_from([1, -1]))
        surfs.append(Surface(r1, draw(st.floats(1.0, 6.0)), draw(st.floats(1.45, 1.9)), stop=(k == 0)))
        surfs.append(Surface(r2, draw(st.floats(1.0, 10.0))))
    return surfs


@st.composite
def lenses(draw):
    return random_lens(draw, draw(st.integers(1, 3)))


def _valid(surfs, **kw):
    try:
        p = Prescription(surfs, entrance_pupil_diameter=4.0, field_angle=3.0, **kw)
        return p, p.paraxial()
    except ValueError:
        return None, None


@settings(max_examples=15, deadline=None, derandomize=True)
@given(lenses())
def test_lagrange_invariant_is_conserved(surfs):
    p, px = _valid(surfs)
    if px is None:
        return
    H = px.lagrange
    assert torch.allclose(px.lagrange_per_surface, H.expand_as(px.lagrange_per_surface), rtol=1e-10, atol=1e-13)
    # H = n' u' h' on the image plane for an object at infinity: chief image height times marginal slope
    assert float(-px.marginal.u[-1] * px.chief.y_image) == pytest.approx(float(H), rel=1e-9)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(lenses())
def test_reversal_swaps_focal_distances(surfs):
    p, px = _valid(surfs)
    if px is None:
        return
    try:
        qx = p.reversed().paraxial()
    except ValueError:  # e.g. the reversed marginal ray is totally internally reflected
        return
    assert float(qx.efl) == pytest.approx(float(px.efl), rel=1e-10)
    assert float(qx.bfd) == pytest.approx(float(px.ffd), rel=1e-9, abs=1e-9)
    assert float(qx.ffd) == pytest.approx(float(px.bfd), rel=1e-9, abs=1e-9)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(lenses(), st.floats(0.1, 10.0))
def test_scaling(surfs, k):
    p, px = _valid(surfs)
    if px is None:
        return
    qx = p.scaled(k).paraxial()
    for a, b in [
        (qx.efl, px.efl),
        (qx.bfd, px.bfd),
        (qx.entrance_pupil.z, px.entrance_pupil.z),
        (qx.exit_pupil.z, px.exit_pupil.z),
        (qx.entrance_pupil.radius, px.entrance_pupil.radius),
    ]:
        assert float(a) == pytest.approx(k * float(b), rel=1e-9, abs=1e-9)
    assert float(qx.pupil_magnification) == pytest.approx(float(px.pupil_magnification), rel=1e-9)
    # Seidel sums have the dimension of a length (Welford): they scale by k at a fixed field angle
    assert torch.allclose(p.scaled(k).seidel().total, k * p.seidel().total, rtol=1e-8, atol=1e-15)
    if float(px.efl) > 0:
        f = p.scaled(focal_length=123.0).paraxial().efl
        assert float(f) == pytest.approx(123.0, rel=1e-12)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(st.floats(10.0, 300.0), st.floats(-300.0, -10.0), st.floats(1.4, 2.0))
def test_thin_lens_limit(r1, r2, n):
    t = 1e-7
    px = thick_lens(r1, r2, t, n).paraxial()
    f = 1 / ((n - 1) * (1 / r1 - 1 / r2))
    assert float(px.efl) == pytest.approx(f, rel=1e-6)
    assert float(px.bfd) == pytest.approx(f, rel=1e-6)
