"""Seidel sums: closed forms, aspheric terms, a real-ray sign check, to_lens and the thick-lens reading."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from svblur import Lens, presets
from svblur.lenses import Prescription, Surface
from svblur.lenses.seidel import thick_lens_data

pytestmark = pytest.mark.cpu_only(reason="the real-lens family (prescriptions) runs on the CPU in float64 by design")


def thin_lens(X, n=1.5, f=100.0, y=10.0, field=5.0):
    K = 1 / f
    d = K / (n - 1)
    c1, c2 = d * (X + 1) / 2, d * (X - 1) / 2
    r = [math.inf if c == 0 else 1 / c for c in (c1, c2)]
    return Prescription(
        [Surface(r[0], 1e-7, n, stop=True), Surface(r[1], None)], entrance_pupil_diameter=2 * y, field_angle=field
    )


def _thin_lens_s1_s2(X: float, n: float, K: float, C: float, y: float, H: float) -> tuple[float, float]:
    """Welford §8.4: S_I and S_II of a thin lens in air, stop at the lens (shape factor X,
    conjugate factor C, power K, marginal height y, Lagrange invariant H)."""
    S1 = y**4 * K**3 / 4 * (
        (n / (n - 1)) ** 2
        + (n + 2) / (n * (n - 1) ** 2) * X**2
        + 4 * (n + 1) / (n * (n - 1)) * X * C
        + (3 * n + 2) / n * C**2
    )
    S2 = y**2 * H * K**2 / 2 * ((n + 1) / (n * (n - 1)) * X + (2 * n + 1) / n * C)
    return S1, S2


@pytest.mark.parametrize("X", [-1.0, 0.0, 0.7, 1.0])
def test_thin_lens_closed_forms(X):
    """Welford §8.4, object at infinity (conjugate factor −1), stop at the lens."""
    n, f, y = 1.5, 100.0, 10.0
    p = thin_lens(X, n, f, y)
    s = p.seidel()
    K, C = 1 / f, -1.0
    H = float(s.lagrange)
    S1, S2 = _thin_lens_s1_s2(X, n, K, C, y, H)
    tol = 1e-5  # the 1e-7 mm thickness
    assert s.total.tolist() == pytest.approx([S1, S2, H * H * K, H * H * K / n, 0.0], rel=tol, abs=1e-9)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(st.floats(-3.0, 3.0), st.floats(1.4, 2.0), st.floats(20.0, 500.0))
def test_thin_lens_limit_sweep(X, n, f):
    """Random shape factor, index and focal length: the thin-lens closed forms in the limit t -> 0."""
    p = thin_lens(X, n, f, y=2.0, field=2.0)
    s = p.seidel()
    K, C, y, H = 1 / f, -1.0, 2.0, float(s.lagrange)
    S1, S2 = _thin_lens_s1_s2(X, n, K, C, y, H)
    got = s.total.tolist()
    assert got[0] == pytest.approx(S1, rel=1e-4)
    assert got[1] == pytest.approx(S2, rel=1e-4, abs=1e-6 * abs(S1))
    assert got[2] == pytest.approx(H * H * K, rel=1e-4)
    assert got[3] == pytest.approx(H * H * K / n, rel=1e-9)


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


# --- cross-check against rayoptics 0.9.10 (compute_third_order, first-order data) -----------------
# Two lenses with model glasses (the sums need n at the primary wavelength only). RAYOPTICS holds
# what rayoptics 0.9.10 printed for them (its per-surface table summed over the surfaces), run in a
# separate Python 3.12 environment by _rayoptics_numbers() below; the second test reruns it where
# rayoptics is installed (set refractiveindexinfodb to an empty folder off-line).
def _cross_check_lenses():
    cooke = Prescription(
        [
            Surface(22.01359, 3.25896, (1.62, 60.3)),
            Surface(-435.76044, 6.00755),
            Surface(-22.21328, 0.99997, (1.62, 36.4)),
            Surface(20.29192, 4.75041, stop=True),
            Surface(79.68360, 2.95208, (1.62, 60.3)),
            Surface(-18.39533, 42.20778),
        ],
        entrance_pupil_diameter=10.0,
        field_angle=20.0,
        object_distance=1e10,
    )
    finite = Prescription(
        [Surface(40.0, 5.0, (1.7, 50.0), stop=True), Surface(-80.0, 60.0)],
        entrance_pupil_diameter=8.0,
        field_angle=5.0,
        object_distance=300.0,
    )
    return {"cooke": cooke, "finite": finite}


RAYOPTICS = {
    "cooke": dict(
        total=[
            0.007048306434683786,
            -0.001241811591497017,
            -0.009097778875133584,
            0.025773075297519918,
            -0.0016781423377699861,
        ],
        efl=50.109665585184985,
        bfl=42.527753706312446,
        opt_inv=1.8198511713310117,
    ),
    "finite": dict(
        total=[
            0.006855762573242189,
            -0.001759555582469281,
            0.0028292287169030825,
            0.00189105401360705,
            0.00029632905995850356,
        ],
        efl=38.76024225151408,
        bfl=36.76522978268615,
        opt_inv=0.34995465410369603,
    ),
}


def _check(name, p, ref):
    s, px = p.seidel(), p.paraxial()
    # rel 1e-7: rayoptics starts the chief ray at the object plane 1e10 mm away, y = -tan(20°)(1e10 + z_ep),
    # and loses ~7 digits of its height at the first surface to cancellation (the finite case agrees to 1e-15)
    assert s.total.tolist() == pytest.approx(ref["total"], rel=2e-7, abs=1e-12)
    assert float(px.efl) == pytest.approx(ref["efl"], rel=1e-12)
    assert float(px.bfd) == pytest.approx(ref["bfl"], rel=1e-12)
    assert float(px.lagrange) == pytest.approx(ref["opt_inv"], rel=1e-12)


@pytest.mark.parametrize("name", ["cooke", "finite"])
def test_recorded_rayoptics_numbers(name):
    _check(name, _cross_check_lenses()[name], RAYOPTICS[name])


def _rayoptics_numbers():
    env = pytest.importorskip("rayoptics.environment")
    third = pytest.importorskip("rayoptics.parax.thirdorder")
    out = {}
    rows = {
        "cooke": (
            [
                (22.01359, 3.25896, 1.62, 60.3),
                (-435.76044, 6.00755),
                (-22.21328, 0.99997, 1.62, 36.4),
                (20.29192, 4.75041, "stop"),
                (79.68360, 2.95208, 1.62, 60.3),
                (-18.39533, 42.20778),
            ],
            10.0,
            20.0,
            1e10,
        ),
        "finite": ([(40.0, 5.0, 1.7, 50.0, "stop"), (-80.0, 60.0)], 8.0, 5.0, 300.0),
    }
    for name, (surfs, epd, fld, obj) in rows.items():
        opm = env.OpticalModel()
        sm, osp = opm["seq_model"], opm["optical_spec"]
        osp["pupil"] = env.PupilSpec(osp, key=["object", "epd"], value=epd)
        osp["fov"] = env.FieldSpec(osp, key=["object", "angle"], flds=[0.0, fld])
        osp["wvls"] = env.WvlSpec([(587.5618, 1.0)], ref_wl=0)
        opm.radius_mode = True
        sm.gaps[0].thi = obj
        for s in surfs:
            sm.add_surface([v for v in s if v != "stop"])
            if "stop" in s:
                sm.set_stop()
        opm.update_model()
        table = third.compute_third_order(opm)
        fod = opm["analysis_results"]["parax_data"].fod
        per_surface = table.drop(index=["sum"]) if "sum" in table.index else table  # rows: surfaces
        out[name] = dict(
            total=[float(v) for v in per_surface[["S-I", "S-II", "S-III", "S-IV", "S-V"]].sum(axis=0)],
            efl=fod.efl,
            bfl=fod.bfl,
            opt_inv=fod.opt_inv,
        )
    return out


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_against_rayoptics_when_installed():
    ref = _rayoptics_numbers()
    for name, p in _cross_check_lenses().items():
        _check(name, p, ref[name])


def test_gradcheck_to_lens():
    def f(r1, n):
        p = Prescription(
            [Surface(math.inf, 3.0, stop=True, semi_diameter=2.0), Surface(r1, 4.0, n), Surface(-80.0, None)],
            field_angle=3.0,
        )
        lens = p.to_lens()
        return torch.stack([lens.B, lens.C, lens.D, lens.E, lens.F, lens.z1, lens.aperture_radius])

    args = tuple(torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (35.0, 1.65))
    assert torch.autograd.gradcheck(f, args)
