"""A kernel at a new field point or of a new lens (issue 23): the aim's lean front-group trace, the
blended warm start and the ray system built on Python floats, each held to the path it replaces."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from svblur import presets
from svblur.lenses import Prescription, Surface
from svblur.lenses import raytrace as rt
from svblur.lenses.paraxial import ynu_trace
from svblur.lenses.polynomials import monomial_values

pytestmark = pytest.mark.cpu_only(reason="the real-lens family runs on the CPU in float64 by design")

F64 = torch.float64


def _conic_system() -> rt.RaySystem:
    """A sphere, a parabola, a hyperbola and a flat before the stop: some rays miss a rim, some are
    totally internally reflected, some arrive."""
    return rt.RaySystem.from_arrays(
        [12.0, -25.0, math.inf, 18.0, -30.0], [4.0, 3.0, 2.0, 5.0, 30.0], [1.0, 1.9, 1.0, 1.6, 1.0, 1.0],
        conic=[0.0, -1.0, 0.0, -2.5, 0.0], stop=3, entrance_pupil_radius=5.0,
    )


def test_front_trace_gives_the_stop_crossings_of_the_full_step_bit_for_bit():
    """The aim's lean partial trace lands the arrived rays on the stop exactly where the full numpy
    step (and to rounding, torch's trace) puts them, and loses the same rays (missed, rim, TIR)."""
    system = _conic_system()
    par = rt.system_paraxial(system)
    g = torch.Generator().manual_seed(5)
    ox = torch.tensor([[[0.02]], [[-0.35]]], dtype=F64)  # [2, 1, 1]: an oblique beam loses rays
    oy = torch.tensor([[[0.0]], [[0.25]]], dtype=F64)
    ax = (torch.rand(2, 1, 400, generator=g, dtype=F64) - 0.5) * 16
    ay = (torch.rand(2, 1, 400, generator=g, dtype=F64) - 0.5) * 16
    beam = rt._numpy_beam(system, par, system.index, ox, oy, 2, system.stop + 1)
    assert beam is not None
    sx, sy, ok = rt._numpy_front_trace(beam, ax.numpy(), ay.numpy(), system.stop)
    P, D = rt._numpy_launch(beam, ax.numpy(), ay.numpy())
    shape = P.shape[1:]
    P, _, _, _, alive = rt._numpy_steps(beam, P, D, np.zeros(shape), np.zeros(shape, dtype=np.int8),
                                        np.ones(shape, dtype=bool), 0, system.stop + 1, False)
    assert np.array_equal(ok, alive)
    assert 0.1 < ok.mean() < 0.95  # both kinds of ray are there
    assert np.array_equal(sx[ok], P[0][ok]) and np.array_equal(sy[ok], P[1][ok])
    assert not sx[~ok].any() and not sy[~ok].any()
    ref = rt.trace_through(rt._launch(ax, ay, ox, oy, par, system, 2), system, system.index, 0,
                           system.stop + 1, clip=False, nd=2)
    assert np.array_equal(ok, (ref.reason == 0).numpy())
    np.testing.assert_allclose(sx, ref.x.numpy(), rtol=0, atol=1e-12)


def test_numpy_monomials_are_the_tensor_ones():
    g = torch.Generator().manual_seed(1)
    u, v = torch.rand(2, 3, 49, generator=g, dtype=F64).unbind(0)
    ref = monomial_values(u, v, rt._MAP_DEGREE).numpy()
    assert np.array_equal(rt._monomial_values_numpy(u.numpy(), v.numpy()), ref)


def _kept_aims_at(system: rt.RaySystem, radii: list[float], pupil) -> None:
    rt._AIM_MAPS.clear()
    for r in radii:
        rt.trace_rays(system, torch.tensor([r], dtype=F64), torch.tensor([0.0], dtype=F64), pupil=pupil)


def test_a_point_between_kept_radii_starts_nearer_than_from_the_nearest_alone_and_lands_on_the_same_rays():
    """The warm start blends the kept aims on both sides of the point's radius (turned to its
    azimuth): a start of second order in the gap, nearer than the nearest kept aim alone, and the
    aim from it lands on the rays of a cold start."""
    system = rt.ray_system(presets.cooke_triplet())
    par = rt.system_paraxial(system)
    pupil = rt.pupil_grid(12, 24)  # 288 rays: the fitted aiming map
    r, phi = 9.0, math.radians(40.0)
    x, y = torch.tensor([r * math.cos(phi)], dtype=F64), torch.tensor([r * math.sin(phi)], dtype=F64)
    ox, oy, _, _ = rt._field_to_object(x, y, par, system, "focused")
    OX, OY = ox.reshape(1, 1, 1), oy.reshape(1, 1, 1)
    shape = torch.Size([1, system.index.shape[0], 49])
    rs = float(par.stop_radius.abs())
    cu, cv, _ = rt._control_set_numpy()
    hit = rt._numpy_stop_hit(system, par, system.index, OX, OY, 2)

    def start_error(radii: list[float]) -> float:
        _kept_aims_at(system, radii, pupil)
        ax, ay, _ = rt._warm_start_numpy(system, par, shape, OX, OY)
        sx, sy, ok = hit(ax, ay)
        assert ok.all()
        return float(np.maximum(np.abs(sx - rs * cu), np.abs(sy - rs * cv)).max()) / rs

    alone, blended = start_error([8.0]), start_error([8.0, 10.0])
    assert blended < 0.2 * alone
    warm = rt.trace_rays(system, x, y, pupil=pupil)
    rt._AIM_MAPS.clear()
    cold = rt.trace_rays(system, x, y, pupil=pupil)
    assert torch.equal(warm.valid, cold.valid)
    torch.testing.assert_close(warm.x, cold.x, rtol=0, atol=1e-9)
    torch.testing.assert_close(warm.weight, cold.weight, rtol=1e-7, atol=1e-12)


def test_the_numpy_control_aim_from_the_paraxial_start_is_the_tensor_one():
    """Cold (no kept aim), the numpy control-set aim runs the tensor path's iteration from the same
    start: the same map coefficients to rounding."""
    system = rt.ray_system(presets.cooke_triplet())
    par = rt.system_paraxial(system)
    ox = torch.tensor([0.02, 0.1], dtype=F64).reshape(2, 1, 1)
    oy = torch.tensor([0.05, -0.03], dtype=F64).reshape(2, 1, 1)
    shape = torch.Size([2, system.index.shape[0], 49])
    fast = rt._control_aim_numpy(system, par, system.index, ox, oy, 2, shape, warm=False)
    assert fast is not None and len(fast) == 2
    cu, cv, pinv = rt._control_set()
    rs = par.stop_radius.abs().reshape(1, 1)
    with torch.no_grad():  # as _aim_real_mapped calls it
        ax, ay, ok, _ = rt._aim_real(rs * cu, rs * cv, ox, oy, par, system, system.index, 2, exact_jacobian=False,
                                     tol=1e-10)
    assert bool(ok.all())
    assert torch.equal(fast[0], ax @ pinv.T) and torch.equal(fast[1], ay @ pinv.T)  # to the bit


# ----------------------------------------------------------------------------- the build on floats
def _lenses() -> list[Prescription]:
    stop_sized = Prescription([Surface(40.0, 5.0, "N-BK7"), Surface(-60.0, 3.0, semi_diameter=4.0, stop=True),
                               Surface(math.inf, None)])
    return [presets.cooke_triplet(), presets.double_gauss(), presets.achromat(), presets.table2_singlet(),
            presets.cooke_triplet().at_object_distance(400.0),
            presets.double_gauss().replace(entrance_pupil_diameter=None, f_number=4.0), stop_sized]


@pytest.mark.parametrize("k", range(7))
def test_a_new_lens_ray_system_on_floats_is_the_tensor_one(k):
    """The y–nu trace on floats, the tracer's paraxial data on floats and the entrance pupil on floats
    give the tensor results exactly; the ray system takes the prescription's own glass indices."""
    p = _lenses()[k]
    system = rt.ray_system(p)
    grad = system._replace(curvature=system.curvature.clone().requires_grad_())  # the tensor path
    for a, b in zip(rt._system_paraxial_floats(system), rt._system_paraxial(grad), strict=True):
        assert torch.equal(a.detach(), b.detach())
    assert float(system.entrance_pupil_radius) == float(p.paraxial().entrance_pupil.radius)
    st = p.tensors(torch.tensor(p.wavelengths, dtype=F64))
    assert torch.equal(system.index, st.index)
    c, t, n = st.curvature, st.thickness, st.index[0]
    for upto in (None, p.stop_index):
        yt, nut = ynu_trace(torch.tensor(1.0, dtype=F64), torch.tensor(0.3, dtype=F64), c, t, n, upto=upto)
        yf, nuf = ynu_trace(1.0, 0.3, c.tolist(), t.tolist(), n.tolist(), upto=upto)
        assert (float(yt), float(nut)) == (yf, nuf)


def test_an_afocal_lens_still_raises_at_the_ray_system():
    """The float path steps aside near the cases the paraxial data refuse, which then raise as before."""
    # surfaces between air and air: no power at all (the paraxial data call it afocal)
    afocal = Prescription([Surface(50.0, 1.0, stop=True), Surface(-50.0, 10.0), Surface(math.inf, 5.0)],
                          entrance_pupil_diameter=4.0)
    assert rt._entrance_pupil_radius_floats(afocal, afocal.tensors(), afocal.tensors().index[0]) is None
    with pytest.raises(ValueError, match="afocal"):
        rt.ray_system(afocal)


def test_radius_weights_reproduce_polynomials_of_the_radius():
    """The warm start's blend in the field radius: Lagrange's quadratic among three kept radii (a
    quadratic reproduced exactly), linear between two or just beyond them, the nearest alone far out;
    weights sum to 1."""
    rk = np.array([2.0, 5.0, 5.0, 9.0, 14.0])  # a repeated radius counts once
    r = np.array([6.0, 3.0, 2.5, 30.0, 9.0])
    rows, w = rt._radius_weights(r, rk)
    rows, w = rows.reshape(3, -1), w.reshape(3, -1)
    np.testing.assert_allclose(w.sum(0), 1.0, rtol=0, atol=1e-15)

    def blend(f):
        return (w * f(rk[rows])).sum(0)

    quad = lambda x: 0.3 * x * x - 2.0 * x + 1.0  # noqa: E731
    np.testing.assert_allclose(blend(quad)[:3], quad(r[:3]), rtol=1e-13)  # among three kept radii
    assert rows[0, 3] == 4 and w[0, 3] == 1.0  # far out: the nearest alone
    assert rows[0, 4] == 3 and w[0, 4] == 1.0  # on a kept radius: that one


# ----------------------------------------------------------------------------- issue 23: aim11's leaner steps
def _broyden_both(stop_hit, ax, ay, tx, ty, h, R, rs):
    lean = rt._broyden_numpy(stop_hit, ax, ay, tx, ty, h, R, rs, 12, 1e-10)
    masked = rt._broyden(np, rt._split_hits(stop_hit), stop_hit, ax, ay, tx, ty, h, R, rs, 12, 1e-10)
    return lean, masked


def test_the_lean_numpy_broyden_takes_the_masked_iterates_to_the_bit():
    """Without masks while every ray is good, and with them where rays are lost, the numpy iteration
    returns :func:`_broyden`'s aim, arrival flags, determinant and residual exactly: from a warm start
    among kept aims (the Cooke triplet) and from the paraxial start of a lens that loses rays."""
    system = rt.ray_system(presets.cooke_triplet())
    par = rt.system_paraxial(system)
    _kept_aims_at(system, [0.0, 6.0, 12.0], rt.pupil_grid(12, 24))
    ox = torch.tensor([[[0.1]]], dtype=F64)
    oy = torch.tensor([[[0.07]]], dtype=F64)
    shape = torch.Size([1, system.index.shape[0], 49])
    start = rt._warm_start_numpy(system, par, shape, ox, oy)
    assert start is not None
    cu, cv, _ = rt._control_set_numpy()
    R, rs = float(par.entrance_pupil_radius), abs(float(par.stop_radius))
    hit = rt._numpy_stop_hit(system, par, system.index, ox, oy, 2)
    lean, masked = _broyden_both(hit, start[0], start[1], rs * cu, rs * cv, 1e-7 * R, R, rs)
    assert bool(lean[2].all() and lean[3].all()) and float(lean[5].max()) < 1e-10 * rs  # converged, all good
    for a, b in zip(lean, masked, strict=True):
        assert np.array_equal(a, b)
    # lost rays (missed rims, TIR): the masked branches, the same bits
    system = _conic_system()
    par = rt.system_paraxial(system)
    ox = torch.tensor([[[0.02]], [[-0.35]]], dtype=F64)
    oy = torch.tensor([[[0.0]], [[0.25]]], dtype=F64)
    R, rs = float(par.entrance_pupil_radius), abs(float(par.stop_radius))
    tx, ty = 1.6 * rs * cu, 1.6 * rs * cv  # beyond the rim for some: those rays are lost
    hit = rt._numpy_stop_hit(system, par, system.index, ox, oy, 2)
    zero = np.zeros((2, 1, 1))
    lean, masked = _broyden_both(hit, tx * (R / rs) + zero, ty * (R / rs) + zero, tx, ty, 1e-7 * R, R, rs)
    assert 0 < lean[3].sum() < lean[3].size  # some good, some not
    for a, b in zip(lean, masked, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("k", range(7))
def test_a_new_lens_surface_plan_and_media_on_floats_are_the_tensor_ones(k):
    """The plan read by ``tolist`` (vertices by a running sum) is the one built from the tensors
    (:attr:`RaySystem.vertex_z`'s cumsum), and the numpy media are :func:`_media`'s, to the bit."""
    system = rt.ray_system(_lenses()[k])
    plan = rt._surface_floats(system)
    assert plan is not None
    zf, sd = system.vertex_z.tolist(), system.semi_diameter.tolist()
    asph = (system.aspheric != 0).any(-1).tolist() if system.aspheric.shape[-1] else [False] * len(zf)
    for i, srf in enumerate(plan):
        assert (srf.c, srf.k, srf.z0) == (system.curvature.tolist()[i], system.conic.tolist()[i], zf[i])
        assert srf.sd2 == (None if math.isinf(sd[i]) else sd[i] * sd[i]) and srf.closed == (not asph[i])
    for nd in (1, 2):
        for a, b in zip(rt._numpy_media(system, system.index, nd), rt._media(system, system.index, nd), strict=True):
            for x, y in zip(a, b, strict=True):
                assert x.shape == tuple(y.shape) and np.array_equal(x, y.numpy())
    assert rt._surface_floats(system._replace(curvature=system.curvature.clone().requires_grad_())) is None


def test_an_aspheric_or_ideal_surface_is_not_closed_on_floats():
    base = _conic_system()
    asph = torch.zeros(base.n_surfaces, 2, dtype=F64)
    asph[1, 0] = 1e-5
    plan = rt._surface_floats(base._replace(aspheric=asph))
    assert plan is not None and [s.closed for s in plan] == [True, False, True, True, True]
    ideal = torch.zeros(base.n_surfaces, dtype=F64)
    ideal[4] = 0.02
    plan = rt._surface_floats(base._replace(ideal_power=ideal))
    assert plan is not None and [s.closed for s in plan] == [True, True, True, True, False]
