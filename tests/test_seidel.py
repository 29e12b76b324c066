"""Seidel sums: closed forms, aspheric terms, a real-ray sign check, to_lens and the thick-lens reading."""

from __future__ import annotations

import math

import pytest
import torch

from svblur import Lens, presets
from svblur.lenses import Prescription, Surface
from svblur.lenses.seidel import thick_lens_data


def thin_lens(X, n=1.5, f=100.0, y=10.0, field=5.0):
    K = 1 / f
    d = K / (n - 1)
    c1, c2 = d * (X + 1) / 2, d * (X - 1) / 2
    r = [math.inf if c == 0 else 1 / c for c in (c1, c2)]
    return Prescription(
        [Surface(r[0], 1e-7, n, stop=True), Surface(r[1], None)], entrance_pupil_diameter=2 * y, field_angle=field
    )


@pytest.mark.parametrize("X", [-1.0, 0.0, 0.7, 1.0])
def test_thin_lens_closed_forms(X):
    """Welford §8.4, object at infinity (conjugate factor −1), stop at the lens."""
    n, f, y = 1.5, 100.0, 10.0
    p = thin_lens(X, n, f, y)
    s = p.seidel()
    K, C = 1 / f, -1.0
    H = float(s.lagrange)
    S1 = (
        y**4
        * K**3
        / 4
        * (
            (n / (n - 1)) ** 2
            + (n + 2) / (n * (n - 1) ** 2) * X**2
            + 4 * (n + 1) / (n * (n - 1)) * X * C
            + (3 * n + 2) / n * C**2
        )
    )
    S2 = y**2 * H * K**2 / 2 * ((n + 1) / (n * (n - 1)) * X + (2 * n + 1) / n * C)
    tol = 1e-5  # the 1e-7 mm thickness
    assert s.total.tolist() == pytest.approx([S1, S2, H * H * K, H * H * K / n, 0.0], rel=tol, abs=1e-9)


def test_single_surface_and_aplanatic_conic():
    n, c, y = 1.6, 1 / 30.0, 3.0
    sph = Prescription([Surface(1 / c, 40.0, n, stop=True)], entrance_pupil_diameter=2 * y)
    s1 = float(sph.seidel(field_height=1.0).per_surface[0, 0])
    assert s1 == pytest.approx(y**4 * c**3 * (n - 1) / n**2, rel=1e-12)
    ell = Prescription([Surface(1 / c, 40.0, n, stop=True, conic=-1 / n**2)], entrance_pupil_diameter=2 * y)
    assert abs(float(ell.seidel(field_height=1.0).per_surface[0, 0])) < 1e-15
    # the same quartic departure written as A4 on a sphere
    asp = Prescription(
        [Surface(1 / c, 40.0, n, stop=True, aspheric=(-(c**3) / (8 * n * n),))], entrance_pupil_diameter=2 * y
    )
    assert abs(float(asp.seidel(field_height=1.0).per_surface[0, 0])) < 1e-15


def test_plano_convex_both_ways_round():
    f, n, y = 100.0, 1.5168, 5.0
    r = (n - 1) * f
    fwd = Prescription(
        [Surface(r, 1e-6, n, stop=True), Surface(math.inf, None)], entrance_pupil_diameter=2 * y, field_angle=1
    )
    bwd = Prescription(
        [Surface(math.inf, 1e-6, n, stop=True), Surface(-r, None)], entrance_pupil_diameter=2 * y, field_angle=1
    )
    s_fwd, s_bwd = float(fwd.seidel().total[0]), float(bwd.seidel().total[0])
    # thin-lens closed form with X = +1 (convex side to the object) and X = -1
    for X, s in ((1.0, s_fwd), (-1.0, s_bwd)):
        S1 = (
            y**4
            / f**3
            / 4
            * ((n / (n - 1)) ** 2 + (n + 2) / (n * (n - 1) ** 2) - 4 * (n + 1) / (n * (n - 1)) * X + (3 * n + 2) / n)
        )
        assert s == pytest.approx(S1, rel=1e-5)
    assert s_bwd / s_fwd > 3.5  # the well-known factor ~4 in spherical aberration


def _meridional(p, y0, u0, z0=0.0):
    """Exact 2-D trace of a meridional ray (spherical surfaces), returns height on the sensor."""
    t = p.tensors()
    c, th, n = t.curvature.tolist(), t.thickness.tolist(), t.index[0].tolist()
    z_v, y, z, m = 0.0, y0, z0, math.tan(u0)
    dz, dy = math.cos(u0), math.sin(u0)
    for i in range(len(c)):
        # intersect the ray (z, y) + s (dz, dy) with the sphere/plane at vertex z_v
        if c[i] == 0:
            s = (z_v - z) / dz
        else:
            R = 1 / c[i]
            zc = z_v + R
            bz, by = z - zc, y
            b = bz * dz + by * dy
            disc = b * b - (bz * bz + by * by - R * R)
            s = -b - math.sqrt(disc) if R > 0 else -b + math.sqrt(disc)
        z, y = z + s * dz, y + s * dy
        if c[i] == 0:
            nz, ny = -1.0, 0.0
        else:
            nz, ny = (z - (z_v + 1 / c[i])) * c[i], y * c[i]  # unit normal, pointing back toward the object
        # Snell in vector form with the normal pointing against the ray
        mu = n[i] / n[i + 1]
        cos_i = -(nz * dz + ny * dy)
        cos_t = math.sqrt(1 - mu * mu * (1 - cos_i * cos_i))
        dz, dy = mu * dz + (mu * cos_i - cos_t) * nz, mu * dy + (mu * cos_i - cos_t) * ny
        z_v += th[i]
    s = (z_v - z) / dz
    return y + s * dy, m


def test_signs_against_an_exact_trace():
    """Transverse spherical aberration and tangential coma of the Seidel sums have the sign and
    third-order size of the exactly traced rays (small aperture and field)."""
    p = Prescription(
        [Surface(60.0, 4.0, 1.6, stop=True), Surface(-200.0, None)], entrance_pupil_diameter=4.0, field_angle=1.0
    )
    s = p.seidel()
    R = 2.0
    y_m, _ = _meridional(p, R, 0.0)
    assert y_m == pytest.approx(float(s.transverse["spherical"]), rel=0.02)
    th = math.radians(1.0)
    yc, _ = _meridional(p, 0.0, th)
    yu, _ = _meridional(p, R, th)
    yl, _ = _meridional(p, -R, th)
    coma = (yu + yl) / 2 - yc
    sph_part = 0.0  # symmetric pair: spherical cancels
    assert coma - sph_part == pytest.approx(float(s.transverse["coma_tangential"]), rel=0.05)
    # distortion: chief-ray height minus the ideal height, third order in the field
    assert yc - float(p.paraxial().efl) * math.tan(th) == pytest.approx(float(s.transverse["distortion"]), rel=0.05)


def test_scaling_and_stop_shift():
    p = presets.cooke_triplet()
    s, q = p.seidel(), p.scaled(2.0).seidel()
    assert torch.allclose(q.total, 2.0 * s.total, rtol=1e-10)
    # moving the stop leaves S_I and S_IV unchanged (Welford's stop-shift relations)
    moved = p.with_stop(0).seidel(field_height=float(s.field_height))
    assert float(moved.total[0]) == pytest.approx(float(s.total[0]), rel=1e-10)
    assert float(moved.total[3]) == pytest.approx(float(s.total[3]), rel=1e-10)


def test_achromat_corrects_axial_colour():
    ach = presets.achromat()
    single = Prescription(
        [Surface(103.4, 4.0, "N-BK7", stop=True), Surface(-103.4, None)], entrance_pupil_diameter=12.7, field_angle=3.0
    )
    assert float(single.paraxial().efl) == pytest.approx(float(ach.paraxial().efl), rel=0.02)
    assert abs(float(ach.seidel().chromatic[0])) < 0.1 * abs(float(single.seidel().chromatic[0]))


def test_to_lens_and_thick_lens_agree():
    for p in (presets.table2_singlet(), presets.cooke_triplet(), presets.double_gauss()):
        lens = p.to_lens()
        d = thick_lens_data(p)
        other = Lens.from_thick_lens(**d, B=lens.B, C=lens.C, D=lens.D, E=lens.E, F=lens.F, pupil_reading="flipped")
        for name in ("B", "C", "D", "E", "F", "aperture_radius", "z1", "z2"):
            assert float(getattr(other, name)) == pytest.approx(float(getattr(lens, name)), rel=1e-9)
        assert float(other.pupil_magnification) == pytest.approx(-float(lens.pupil_magnification), rel=1e-9)


def test_table2_singlet_reproduces_the_table():
    d = thick_lens_data(presets.table2_singlet())
    for k, v in dict(t_lens=0.7157, z_enter=1.5079, z_exit=1.0767, z_img=3.0834, z_obj=10.0e3).items():
        assert float(d[k]) == pytest.approx(v, abs=1e-9)
    ref = presets.single_lens_camera()
    lens = presets.table2_singlet().to_lens()
    for name in ("aperture_radius", "z1", "z2"):
        assert float(getattr(lens, name)) == pytest.approx(float(getattr(ref, name)), rel=1e-6)


def test_errors():
    p = Prescription([Surface(50.0, 3.0, 1.5, stop=True), Surface(-50.0, None)], entrance_pupil_diameter=5.0)
    with pytest.raises(ValueError, match="no field"):
        p.seidel()
    with pytest.raises(ValueError, match="air"):
        Prescription([Surface(50.0, 3.0, 1.5, stop=True)], entrance_pupil_diameter=5.0, field_angle=2).to_lens()


def test_gradcheck_seidel():
    def f(r1, t):
        p = Prescription(
            [Surface(r1, t, 1.6, stop=True), Surface(-80.0, None)], entrance_pupil_diameter=4.0, field_angle=2.0
        )
        return p.seidel().total

    r1 = torch.tensor(40.0, dtype=torch.float64, requires_grad=True)
    t = torch.tensor(4.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (r1, t))
