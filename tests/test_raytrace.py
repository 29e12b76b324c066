"""Exact real-ray tracer: closed forms, paraxial limit, third order, reversibility, losses, gradients."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import example_counts
from svblur.lenses._surfaces import intersect, refract, sag, sag_slope, surface_normal
from svblur.lenses.raytrace import (
    RaySystem,
    _ynu,
    field_from_angle,
    ray_fan,
    real_distortion,
    system_paraxial,
    trace_rays,
)

pytestmark = pytest.mark.cpu_only(reason="the real-ray tracer runs on the CPU in float64 by design (docs/real_rays.md)")
F64 = torch.float64



def _cross_z(tr, z_img: float):
    return z_img - tr.y * tr.N / tr.M


def _meridional(values):
    v = torch.as_tensor(values, dtype=F64)
    return torch.zeros_like(v), v


# ----------------------------------------------------------------------------- closed forms
def test_flat_plate_shift_is_exact_for_every_ray_angle():
    """A point at distance d before a plate (thickness t, index n) has its image shifted by
    Δ(θ) = t(1 − cos θ/√(n² − sin² θ)) for a ray at angle θ: t(1 − 1/n) paraxially."""
    d, t, n = 40.0, 8.0, 1.62
    sysm = RaySystem.from_arrays([math.inf, math.inf], [t, 30.0], [1.0, n, 1.0], stop=0,
                                 object_distance=d, entrance_pupil_radius=20.0)
    par = system_paraxial(sysm)
    assert abs(float(par.gaussian_image_z) - (-d + t * (1 - 1 / n))) < 1e-12
    px, py = _meridional([1e-7, 0.1, 0.4, 0.7, 1.0])
    tr = trace_rays(sysm, 0.0, 0.0, pupil=(px, py), ray_aiming="paraxial")
    theta = torch.atan(py * 20.0 / d)
    expect = -d + t * (1 - torch.cos(theta) / torch.sqrt(n * n - torch.sin(theta) ** 2))
    assert torch.allclose(_cross_z(tr, t + 30.0)[0], expect, atol=1e-9, rtol=0)


def test_ellipsoid_images_infinity_perfectly_into_glass():
    """k = −1/n² with focus f′ = nR/(n − 1) inside the glass: zero spot and zero OPD at F/1."""
    n, R = 1.7, 10.0
    f = n * R / (n - 1)
    sysm = RaySystem.from_arrays([R], [f], [1.0, n], conic=[-1 / n**2], entrance_pupil_radius=7.0)
    tr = trace_rays(sysm, 0.0, 0.0, n_radial=8, n_angular=16)
    assert bool(tr.valid.all())
    assert float(torch.sqrt(tr.x**2 + tr.y**2).max()) < 1e-11
    assert float(tr.opd.abs().max()) < 1e-11
    # a sphere of the same radius is not perfect: its marginal spot is macroscopic
    sph = RaySystem.from_arrays([R], [f], [1.0, n], entrance_pupil_radius=7.0)
    assert float(torch.sqrt(trace_rays(sph, 0.0, 0.0, n_radial=8, n_angular=16).y ** 2).max()) > 0.1


def test_ball_lens_longitudinal_spherical_aberration():
    """Ball of radius r: a ray at height h leaves at distance h from the centre, deviated by
    δ = 2(asin(h/r) − asin(h/(n r))), so it crosses the axis h/sin δ after the centre."""
    r, n = 5.0, 1.5168
    sysm = RaySystem.from_arrays([r, -r], [2 * r, 20.0], [1.0, n, 1.0], stop=0, entrance_pupil_radius=4.0)
    px, py = _meridional([0.01, 0.25, 0.5, 0.75, 1.0])
    tr = trace_rays(sysm, 0.0, 0.0, pupil=(px, py), ray_aiming="paraxial")
    h = 4.0 * py
    delta = 2 * (torch.asin(h / r) - torch.asin(h / (n * r)))
    expect = r + h / torch.sin(delta)  # measured from the first vertex
    assert torch.allclose(_cross_z(tr, 2 * r + 20.0)[0], expect, atol=1e-10, rtol=0)
    # and the paraxial focus is the ball lens's n r / (2(n − 1)) from the centre
    assert abs(float(system_paraxial(sysm).gaussian_image_z) - (r + n * r / (2 * (n - 1)))) < 1e-12


def _triplet_like() -> RaySystem:
    # A Cooke-triplet-like system (radii/thicknesses of Kidger's example, indices rounded)
    rad = [21.48, -124.1, -19.1, 22.0, 328.9, -16.7]
    th = [2.0, 5.26, 1.25, 4.69, 2.25, 43.0]
    idx = [1.0, 1.6229, 1.0, 1.5794, 1.0, 1.6229, 1.0]
    return RaySystem.from_arrays(rad, th, idx, stop=3, entrance_pupil_radius=5.0)


def test_paraxial_limit_matches_the_ynu_trace():
    """Real rays of tiny aperture and field are the y–nu rays: heights agree to 1e-12 relative."""
    sysm = _triplet_like()
    par = system_paraxial(sysm)
    eps = 1e-6
    # marginal: height eps·R at the entrance pupil, object at infinity -> y–nu from (y0, 0)
    z_ep = float(par.entrance_pupil_z)
    tr = trace_rays(sysm, 0.0, 0.0, pupil=_meridional([eps]), ray_aiming="paraxial", clip=False)
    y_img, _ = _ynu(torch.tensor(eps * 5.0, dtype=F64), torch.tensor(0.0, dtype=F64), sysm.curvature,
                    sysm.thickness, sysm.primary_index)
    # y–nu gives the height at the last vertex; transfer to the image plane with the paraxial slope
    _, nu = _ynu(torch.tensor(eps * 5.0, dtype=F64), torch.tensor(0.0, dtype=F64), sysm.curvature,
                 sysm.thickness, sysm.primary_index)
    y_par = y_img + float(sysm.thickness[-1]) * nu
    assert abs(float(tr.y[0]) - float(y_par)) < 1e-12 * 5.0
    # chief ray of a tiny field: image height g·slope at the Gaussian plane, 1e-12 relative
    yfield = 1e-6
    tr = trace_rays(sysm, 0.0, yfield, pupil=_meridional([0.0]), ray_aiming="paraxial", clip=False)
    ratio = (float(sysm.image_z) - float(par.exit_pupil_z)) / (float(par.gaussian_image_z) - float(par.exit_pupil_z))
    assert abs(float(tr.chief_y[0]) - ratio * yfield) < 1e-12 * yfield * 1e3
    assert z_ep == pytest.approx(float(par.entrance_pupil_z))


def test_single_surface_spherical_aberration_has_the_seidel_limit():
    """Single surface, stop at it, object at infinity (Welford §7.2): S_I = −A²hΔ(u/n) =
    c³h⁴(n′ − 1)/n′²; the marginal transverse aberration at the paraxial focus tends to
    S_I/(2 n′u′) (u′ < 0 here, so the undercorrected marginal ray lands below the axis) with a
    relative residual ∝ h² (fifth order)."""
    c, n2 = 1 / 20.0, 1.6
    f = n2 / (c * (n2 - 1))
    res = []
    for h in (0.25, 0.5, 1.0):
        sysm = RaySystem.from_arrays([1 / c], [f], [1.0, n2], entrance_pupil_radius=h)
        tr = trace_rays(sysm, 0.0, 0.0, pupil=_meridional([1.0]), ray_aiming="paraxial")
        eps = float(tr.y[0])
        s1 = c**3 * h**4 * (n2 - 1) / n2**2
        u2 = -h * c * (n2 - 1) / n2  # paraxial image-space slope of the marginal ray
        pred = s1 / (2 * n2 * u2)  # W040 = S_I/8, ε = −(l′/n′)∂W/∂h, u′ = −h/l′
        res.append(eps / pred - 1)
    assert all(abs(r) < 0.05 for r in res)
    # fifth-order residual: quarter of the residual when h halves (ratio 4 within 10 %)
    assert res[2] / res[1] == pytest.approx(4.0, rel=0.1)
    assert res[1] / res[0] == pytest.approx(4.0, rel=0.1)


def test_reversibility_of_intersect_and_refract():
    """Tracing back along the reversed refracted ray returns to the start point and direction."""
    g = torch.Generator().manual_seed(3)
    sysm = _triplet_like()
    n = 64
    x = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 4
    y = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 4
    z = torch.full((n,), -5.0, dtype=F64)
    L = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 0.2
    M = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 0.2
    N = torch.sqrt(1 - L * L - M * M)
    start = (x.clone(), y.clone(), z.clone(), L.clone(), M.clone(), N.clone())
    vz = sysm.vertex_z
    asph = torch.zeros(0, dtype=F64)
    idx = sysm.primary_index
    path = []
    for i in range(sysm.n_surfaces):
        c, k = sysm.curvature[i], sysm.conic[i]
        hit = intersect(x, y, z - vz[i], L, M, N, c, k, asph)
        slope, _ = sag_slope(hit.x**2 + hit.y**2, c, k, asph)
        nx, ny, nz = surface_normal(hit.x, hit.y, slope)
        L, M, N, ok = refract(L, M, N, nx, ny, nz, idx[i], idx[i + 1])
        assert bool(hit.ok.all() & ok.all())
        x, y, z = hit.x, hit.y, hit.z + vz[i]
        path.append((x, y, z))
    L, M, N = -L, -M, -N
    for i in range(sysm.n_surfaces - 1, -1, -1):
        c, k = sysm.curvature[i], sysm.conic[i]
        # step off the surface so the intersection is a genuine line–surface solve
        x, y, z = x + 1.0 * L, y + 1.0 * M, z + 1.0 * N
        hit = intersect(x, y, z - vz[i], L, M, N, c, k, asph)
        assert torch.allclose(hit.z + vz[i], path[i][2], atol=1e-12)
        slope, _ = sag_slope(hit.x**2 + hit.y**2, c, k, asph)
        nx, ny, nz = surface_normal(hit.x, hit.y, slope)
        L, M, N, _ = refract(L, M, N, nx, ny, nz, idx[i + 1], idx[i])
        x, y, z = hit.x, hit.y, hit.z + vz[i]
    t = (start[2] - z) / N
    back = (x + t * L, y + t * M, -L, -M, -N)
    for a, b in zip(back, (start[0], start[1], start[3], start[4], start[5]), strict=True):
        assert torch.allclose(a, b, atol=1e-12)


def test_asphere_newton_matches_the_sag():
    """Intersections with an even asphere lie on the sag to 1e-11 mm and agree with a dense bisection."""
    c, k = torch.tensor(1 / 15.0, dtype=F64), torch.tensor(-0.6, dtype=F64)
    a = torch.tensor([2e-5, -3e-7, 1e-9], dtype=F64)
    y0 = torch.linspace(-6, 6, 13, dtype=F64)
    x0 = torch.zeros_like(y0)
    z0 = torch.full_like(y0, -3.0)
    M = torch.full_like(y0, 0.1)
    L = torch.zeros_like(y0)
    N = torch.sqrt(1 - M * M)
    hit = intersect(x0, y0, z0, L, M, N, c, k, a)
    s, _ = sag(hit.x**2 + hit.y**2, c, k, a)
    assert bool(hit.ok.all())
    assert float((hit.z - s).abs().max()) < 1e-11
    # bisection on f(t) = z(t) − s(t) in [0, 10]
    lo, hi = torch.zeros_like(y0), torch.full_like(y0, 10.0)
    for _ in range(100):
        mid = (lo + hi) / 2
        px, py, pz = x0 + mid * L, y0 + mid * M, z0 + mid * N
        f = pz - sag(px**2 + py**2, c, k, a)[0]
        lo, hi = torch.where(f < 0, mid, lo), torch.where(f < 0, hi, mid)
    assert torch.allclose(hit.t, lo, atol=1e-10)


# ----------------------------------------------------------------------------- aiming, OPD
def test_real_aiming_fills_the_real_stop_and_differs_from_paraxial_off_axis():
    sysm = _triplet_like()
    par = system_paraxial(sysm)
    yfield = float(field_from_angle(sysm, 20.0)[1])
    px, py = _meridional([-1.0, 0.0, 1.0])
    for aim in ("real", "paraxial"):
        tr = trace_rays(sysm, 0.0, yfield, pupil=(px, py), ray_aiming=aim, clip=False)
        assert bool(tr.valid.all())
    # the real-aimed rays meet the stop at r_stop·p: trace to the stop to check it
    from svblur.lenses.raytrace import _aim_real, _field_to_object, _launch, trace_through

    ox, oy, _, _ = _field_to_object(torch.tensor(0.0, dtype=F64), torch.tensor(yfield, dtype=F64), par, sysm, "focused")
    rs = par.stop_radius.abs()
    tx, ty = (rs * px).reshape(1, 3), (rs * py).reshape(1, 3)
    ax, ay, ok, _ = _aim_real(tx, ty, ox.reshape(1, 1), oy.reshape(1, 1), par, sysm, sysm.index, 2)
    r = trace_through(_launch(ax, ay, ox.reshape(1, 1), oy.reshape(1, 1), par, sysm, 2), sysm, sysm.index, 0,
                      sysm.stop + 1, clip=False)
    assert bool(ok.all())
    assert torch.allclose(r.y, ty, atol=1e-9) and torch.allclose(r.x, tx, atol=1e-9)
    # with paraxial aiming the same pupil points miss those stop points at 20°
    rp = trace_through(_launch(par.entrance_pupil_radius * tx / rs, par.entrance_pupil_radius * ty / rs,
                               ox.reshape(1, 1), oy.reshape(1, 1), par, sysm, 2), sysm, sysm.index, 0, sysm.stop + 1,
                       clip=False)
    assert float((rp.y - ty).abs().max()) > 1e-3


def test_opd_gradient_is_the_ray_direction_on_the_sphere():
    """Hamilton: the OPL's gradient is n′D, so along the reference sphere dW/ds = −n′ D·τ (τ the
    sphere's meridional tangent); checked by central differences of W over the sphere coordinate.
    In the small-aberration limit this is Welford's ε = −(R/n′) ∂W/∂ξ."""
    sysm = _triplet_like()
    yfield = float(field_from_angle(sysm, 10.0)[1])
    s = torch.linspace(-0.9, 0.9, 361, dtype=F64)
    tr = trace_rays(sysm, 0.0, yfield, pupil=(torch.zeros_like(s), s), clip=False)
    W, ys, zs = tr.opd[0], tr.sphere_y[0], tr.sphere_z[0]
    iy, iz = tr.chief_y[0], float(sysm.image_z)
    dW = (W[2:] - W[:-2]) / (ys[2:] - ys[:-2])
    ty, tz = -(zs - iz), ys - iy  # tangent, any length
    pred = -(tr.M[0] * ty + tr.N[0] * tz) / ty
    assert torch.allclose(dW, pred[1:-1], atol=1e-5 * float(pred.abs().max()))
    # the chief ray has zero OPD and the sphere passes through the pupil at |R|
    assert float(tr.opd[0].abs().min()) < 1e-3
    r = torch.sqrt((tr.sphere_x[0]) ** 2 + (ys - iy) ** 2 + (zs - iz) ** 2)
    assert torch.allclose(r, tr.reference_radius[0].abs().expand_as(r), atol=1e-9)


# ----------------------------------------------------------------------------- losses
def test_vignetting_is_counted_exactly():
    """A plate with semi-diameter a in the collimated beam of radius R clips the nodes with ρR > a."""
    sysm = RaySystem.from_arrays([math.inf, math.inf], [2.0, 10.0], [1.0, 1.5, 1.0], stop=0,
                                 semi_diameter=[math.inf, 3.0], entrance_pupil_radius=5.0)
    tr = trace_rays(sysm, 0.0, 0.0, n_radial=10, n_angular=16)
    from svblur.lenses.raytrace import pupil_grid

    px, py, w = pupil_grid(10, 16)
    out = (px**2 + py**2).sqrt() * 5.0 > 3.0
    assert torch.equal(tr.reason[0] == 2, out)
    assert float(tr.lost[0]) == pytest.approx(float(w[out].sum()), abs=1e-10)
    assert tr.lost_counts()["vignetted"] == int(out.sum())
    assert bool(torch.isfinite(tr.x).all())


def test_total_internal_reflection_is_counted():
    """A point source in glass (n 1.5) at d before a flat exit face: rays beyond the critical angle
    (tan θ > tan asin(1/n)) are reflected and dropped."""
    n, d, R = 1.5, 10.0, 20.0
    sysm = RaySystem.from_arrays([math.inf], [5.0], [n, 1.0], object_distance=d, entrance_pupil_radius=R)
    px, py = _meridional(torch.linspace(0, 1, 41).tolist())
    tr = trace_rays(sysm, 0.0, 0.0, pupil=(px, py), ray_aiming="paraxial")
    tir = torch.atan(py * R / d) > math.asin(1 / n)
    assert torch.equal(tr.reason[0] == 3, tir)
    assert bool(torch.isfinite(tr.opd).all() & torch.isfinite(tr.x).all())


def test_rays_that_miss_a_small_sphere_are_counted():
    sysm = RaySystem.from_arrays([4.0, math.inf], [2.0, 10.0], [1.0, 1.5, 1.0], stop=1, entrance_pupil_radius=6.0)
    px, py = _meridional(torch.linspace(0, 1, 31).tolist())
    tr = trace_rays(sysm, 0.0, 0.0, pupil=(px, py), ray_aiming="paraxial", clip=False)
    # stop on the flat rear face; the entrance pupil is its image through the sphere, rays
    # whose height at the sphere exceeds its radius 4 miss it
    assert bool((tr.reason[0] == 1).any()) and bool((tr.reason[0] == 0).any())
    assert tr.lost_counts()["missed a surface"] == int((tr.reason == 1).sum())
    assert bool(torch.isfinite(tr.x).all() & torch.isfinite(tr.opd).all())


# ----------------------------------------------------------------------------- sweeps, gradients
_SINGLETS = dict(
    c1=st.floats(-0.08, 0.08), c2=st.floats(-0.08, 0.08), t1=st.floats(0.5, 8.0), t2=st.floats(5.0, 80.0),
    n=st.floats(1.4, 1.9), field=st.floats(0.0, 30.0), epr=st.floats(0.5, 12.0),
    aim=st.sampled_from(["real", "paraxial"]), k=st.floats(-2.0, 1.0), a4=st.floats(-1e-4, 1e-4),
)


@pytest.mark.parametrize("n_examples", example_counts(25))
def test_random_singlets_stay_finite(n_examples):
    settings(max_examples=n_examples, deadline=None, derandomize=True)(given(**_SINGLETS)(_singlet_stays_finite))()


def _singlet_stays_finite(c1, c2, t1, t2, n, field, epr, aim, k, a4):
    """Random singlets (conic and A4 on the front), any field and aperture: whatever is lost is
    counted, nothing is NaN, weights sum to 1 (or 0 when all is lost)."""
    rad = [1 / c1 if c1 != 0 else math.inf, 1 / c2 if c2 != 0 else math.inf]
    asph = torch.tensor([[a4], [0.0]], dtype=F64)
    sysm = RaySystem.from_arrays(rad, [t1, t2], [1.0, n, 1.0], stop=0, entrance_pupil_radius=epr,
                                 semi_diameter=[15.0, 15.0], conic=[k, 0.0], aspheric=asph)
    par = system_paraxial(sysm)
    if not bool(torch.isfinite(par.image_height_factor)) or abs(float(par.image_height_factor)) < 1e-6:
        return
    yfield = float(par.image_height_factor) * math.tan(math.radians(field))
    tr = trace_rays(sysm, 0.0, yfield, ray_aiming=aim, n_radial=4, n_angular=8)
    for t in (tr.x, tr.y, tr.opd, tr.weight, tr.L, tr.M, tr.N, tr.lost, tr.chief_x, tr.chief_y):
        assert bool(torch.isfinite(t).all())
    assert bool(((tr.lost >= -1e-12) & (tr.lost <= 1 + 1e-12)).all())
    s = tr.weight.sum(-1)
    assert bool(((s - 1).abs() < 1e-9).logical_or(s == 0).all())


@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_through_the_trace_asphere_and_real_aiming(fast_mode):
    """Through the closed-form and Newton (asphere) intersections, refraction, the real aim
    (implicit-function step) and the OPD: curvatures on both sides of the stop, thicknesses
    before and after it, and an A4 term."""
    base = _triplet_like()

    def f(c_mid, t_mid, a4):
        curv = torch.cat((base.curvature[:2], c_mid, base.curvature[5:]))
        thick = torch.cat((base.thickness[:2], t_mid, base.thickness[4:]))
        asph = torch.nn.functional.pad(a4.reshape(1, 1), (0, 0, 5, 0))
        sysm = base._replace(curvature=curv, thickness=thick, aspheric=asph)
        tr = trace_rays(sysm, 0.0, 2.0, pupil=(torch.tensor([0.0, 0.3]), torch.tensor([0.5, -0.4])), clip=False)
        return torch.cat((tr.x.reshape(-1), tr.y.reshape(-1), tr.opd.reshape(-1)))

    c_mid = base.curvature[2:5].clone().requires_grad_(True)
    t_mid = base.thickness[2:4].clone().requires_grad_(True)
    a4 = torch.tensor(1e-5, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (c_mid, t_mid, a4), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=fast_mode)


def test_ray_fan_and_distortion_shapes_and_axis():
    sysm = _triplet_like()
    fan = ray_fan(sysm, 0.0, 0.0, n=11)
    assert fan.ey.shape == (1, 11)
    # on axis the tangential fan is odd in the pupil coordinate
    assert torch.allclose(fan.ey[0], -fan.ey[0].flip(0), atol=1e-12)
    assert float(real_distortion(sysm, 0.0, 0.0).abs().max()) == 0.0
    d = real_distortion(sysm, 0.0, float(field_from_angle(sysm, 15.0)[1]))
    assert bool(torch.isfinite(d).all()) and abs(float(d)) < 0.05


def _at_gaussian_plane(tr, y, m, n, l_, zs, zg):
    return y + m / n * (zg - zs)


def test_real_aberrations_reduce_to_the_seidel_sums():
    """Cooke triplet (LENSES' Welford sums): the marginal ray's transverse aberration at the paraxial
    focus tends to S_I/(2n′u′) with a relative residual ∝ (aperture)², and the chief ray's distortion
    to S_V/(2n′u′) with a residual ∝ (field)² (fifth order)."""
    from svblur import presets

    base = presets.cooke_triplet()
    res_sa, res_d = [], []
    for epd, h in ((1.0, 0.2), (0.5, 0.1)):
        P = base.replace(entrance_pupil_diameter=epd, f_number=None)
        par, s = P.paraxial(), P.seidel(field_height=h)
        u = float(par.marginal.u[..., -1])
        zs, zg = float(P.total_track), float(par.image_z)
        one, zero = torch.ones(1, dtype=F64), torch.zeros(1, dtype=F64)
        tr = trace_rays(P, 0.0, 0.0, pupil=(zero, one), ray_aiming="paraxial", wavelengths=[P.wavelength])
        y_g = _at_gaussian_plane(tr, tr.y[0, 0], tr.M[0, 0], tr.N[0, 0], tr.L[0, 0], zs, zg)
        res_sa.append(float(y_g) / (float(s.total[0]) / (2 * u)) - 1)
        tc = trace_rays(P, 0.0, h, pupil=(zero, zero), ray_aiming="paraxial", wavelengths=[P.wavelength])
        nz = torch.sqrt(1 - tc.chief_l[0] ** 2 - tc.chief_m[0] ** 2)
        yc = _at_gaussian_plane(tc, tc.chief_y[0], tc.chief_m[0], nz, tc.chief_l[0], zs, zg)
        res_d.append(float(yc - h) / (float(s.total[4]) / (2 * u)) - 1)
    assert all(abs(r) < 0.01 for r in res_sa + res_d)
    assert res_sa[0] / res_sa[1] == pytest.approx(4.0, rel=0.1)
    assert res_d[0] / res_d[1] == pytest.approx(4.0, rel=0.15)


def test_chief_ray_table_equals_the_aimed_chief_rays():
    """Chief rays started at the stop centre and traced both ways land where Newton-aimed chief rays
    of the same field points land (to rounding), for objects at infinity and at a finite distance."""
    from svblur import presets
    from svblur.lenses.raytrace import chief_ray_table

    zero = torch.zeros(1, dtype=F64)
    for lens in (presets.cooke_triplet(), presets.table2_singlet()):
        hmax = float(field_from_angle(lens, float(lens.field_angle or 0.0))[1])
        s, q, ok = chief_ray_table(lens, hmax, n=17)
        assert bool(ok.all()) and float(s.max()) > hmax
        tr = trace_rays(lens, 0.0, s, plane="sensor", pupil=(zero, zero), wavelengths=[lens.wavelength])
        assert torch.allclose(tr.chief_y[:, 0], q, atol=1e-12 * max(hmax, 1.0))


def test_dense_real_aiming_matches_per_ray_newton():
    """The fitted stop → entrance-pupil map (dense pupils) gives the per-ray Newton positions, refined
    (default tolerance) to rounding and unrefined (aim_tolerance 1e-4) to the fit's accuracy."""
    import svblur.lenses.raytrace as rt

    sysm = _triplet_like()
    y = torch.tensor([0.0, float(field_from_angle(sysm, 20.0)[1])], dtype=F64)
    old = rt.FAST_AIM_MIN_RAYS
    try:
        rt.FAST_AIM_MIN_RAYS = 10**9
        exact = trace_rays(sysm, 0.0, y, n_radial=12, n_angular=24)
        rt.FAST_AIM_MIN_RAYS = 100
        refined = trace_rays(sysm, 0.0, y, n_radial=12, n_angular=24)
        fitted = trace_rays(sysm, 0.0, y, n_radial=12, n_angular=24, aim_tolerance=1e-4)
    finally:
        rt.FAST_AIM_MIN_RAYS = old
    assert torch.allclose(refined.y, exact.y, atol=1e-12) and torch.allclose(refined.x, exact.x, atol=1e-12)
    spot = float((exact.y - exact.chief_y[..., None]).abs().max())
    assert float((fitted.y - exact.y).abs().max()) < 1e-3 * spot
    assert bool(fitted.valid.all())


def test_spot_diagram_of_the_perfect_ellipsoid_and_a_sphere():
    from svblur.lenses.raytrace import spot_diagram

    n, R = 1.7, 10.0
    f = n * R / (n - 1)
    perfect = RaySystem.from_arrays([R], [f], [1.0, n], conic=[-1 / n**2], entrance_pupil_radius=4.0)
    sd = spot_diagram(perfect, 0.0, 0.0, n_radial=6, n_angular=12)
    assert float(sd.rms_radius.max()) < 1e-11 and float(sd.geometric_radius.max()) < 1e-11
    sphere = RaySystem.from_arrays([R], [f], [1.0, n], entrance_pupil_radius=4.0)
    sd = spot_diagram(sphere, 0.0, 0.0, n_radial=6, n_angular=12)
    # on axis: centred (odd symmetry), RMS radius below the geometric one
    assert abs(float(sd.centroid_y[0])) < 1e-12
    assert 0 < float(sd.rms_radius[0]) < float(sd.geometric_radius[0])


def test_real_aiming_keeps_the_same_rim_rays_under_no_grad():
    """Real aiming of a dense pupil gives the same rays with and without grad mode (inference runs
    under torch.no_grad()), and keeps the rim rays of a strongly aberrated pupil that per-ray Newton
    aims: the opened double Gauss at its 14° field, where the fitted map's Jacobian converges slowly
    on the rim (no_grad once skipped the last correction and dropped ~10 % of them as not aimed)."""
    import svblur.lenses.raytrace as rt
    from svblur import presets
    from svblur.augmentation.prescriptions import shift_and_stop

    lens = shift_and_stop(presets.double_gauss(), 0.0, 2.0)
    y = torch.tensor([float(field_from_angle(presets.double_gauss(), 14.0)[1])], dtype=F64)
    kw = dict(plane="sensor", n_radial=12, n_angular=24, wavelengths=[lens.wavelength])
    assert 12 * 24 > rt.FAST_AIM_MIN_RAYS  # the fitted-map path
    with torch.enable_grad():
        grad = trace_rays(lens, 0.0, y, **kw)
    with torch.no_grad():
        nograd = trace_rays(lens, 0.0, y, **kw)
    assert torch.equal(nograd.valid, grad.valid)
    for a, b in ((nograd.x, grad.x), (nograd.y, grad.y), (nograd.weight, grad.weight)):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12 * float(b.abs().max()))
    old = rt.FAST_AIM_MIN_RAYS
    try:
        rt.FAST_AIM_MIN_RAYS = 10**9
        with torch.no_grad():
            exact = trace_rays(lens, 0.0, y, **kw)
    finally:
        rt.FAST_AIM_MIN_RAYS = old
    assert torch.equal(nograd.valid, exact.valid) and int(nograd.lost_counts()["not aimed"]) == 0
    spot = float((exact.y - exact.chief_y[..., None]).abs().max())
    assert float((nograd.y - exact.y).abs().max()) < 1e-7 * spot  # aims within 1e-8·r_stop of their targets
