"""The real-ray fast paths (issue 23): the fused sphere/conic step against the per-surface
functions, the per-system caches against in-place edits and autograd, the padded splat against
its definition."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from svblur import presets
from svblur.lenses import _raytrace_numpy as rtn
from svblur.lenses import raytrace as rt
from svblur.psf.rays import splat_points

F64 = torch.float64


def _copy(system: rt.RaySystem) -> rt.RaySystem:
    return system._replace(**{f: getattr(system, f).clone() for f in system._fields
                              if isinstance(getattr(system, f), torch.Tensor)})


def _conic_system() -> rt.RaySystem:
    """A system with a sphere, a parabola, a hyperbola, a flat and tight semi-diameters (so that
    some rays are vignetted, some miss a rim and some are totally internally reflected)."""
    return rt.RaySystem.from_arrays(
        [12.0, -25.0, math.inf, 18.0], [4.0, 3.0, 2.0, 30.0], [1.0, 1.9, 1.0, 1.6, 1.0],
        conic=[0.0, -1.0, 0.0, -2.5], semi_diameter=[9.0, 8.0, 6.5, 7.0], stop=2, entrance_pupil_radius=5.0,
    )


def _assert_same_trace(fast: rt.RayTrace, slow: rt.RayTrace, rtol: float = 0.0, atol: float = 0.0,
                       atol_opd: float | None = None) -> None:
    """Every field of two traces with the same shape and dtype: codes and masks equal, values to
    ``rtol``/``atol`` (``atol_opd`` for the optical path; 0 and 0: equal to the bit)."""
    for f in fast._fields:
        a, b = getattr(fast, f), getattr(slow, f)
        assert a.shape == b.shape and a.dtype == b.dtype, f
        if a.dtype in (torch.bool, torch.int8) or (rtol == 0.0 and atol == 0.0 and atol_opd is None):
            assert torch.equal(a, b), f
        else:
            tol = atol_opd if f == "opd" and atol_opd is not None else atol
            torch.testing.assert_close(a, b, rtol=rtol, atol=tol, msg=f)


def _random_rays(n: int, spread: float) -> rt._Rays:
    g = torch.Generator().manual_seed(3)
    x, y, L, M = ((torch.rand(1, n, generator=g, dtype=F64) - 0.5) * scale for scale in (20, 20, spread, spread))
    N = torch.sqrt(1 - L * L - M * M)
    z = torch.full_like(x, -1.0)
    return rt._Rays(x, y, z, L, M, N, torch.zeros_like(x), torch.zeros(1, n, dtype=torch.int8))


@pytest.mark.parametrize("clip", [True, False])
def test_fused_step_gives_the_rays_of_the_per_surface_functions(monkeypatch, clip):
    system = _conic_system()
    rays = _random_rays(600, 1.2)
    fused = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=clip, nd=1)
    plan = rt._surface_plan(system, 1)
    monkeypatch.setattr(rt, "_surface_plan", lambda s, nd: [p._replace(closed=False) for p in plan])
    ref = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=clip, nd=1)
    # every failure kind occurs, and each ray fails for the same reason at the same surface
    assert torch.equal(fused.reason, ref.reason)
    kinds = set(ref.reason.unique().tolist())
    assert {0, 1, 3} <= kinds and (2 in kinds) == clip
    for a, b in zip(fused[:7], ref[:7], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-11)


@pytest.mark.parametrize("clip", [True, False])
def test_numpy_step_gives_the_rays_of_the_torch_step(monkeypatch, clip):
    """Issue 23: an unbatched system without gradients takes the numpy twin of the fused step; it
    computes the same rays (each failing for the same reason) to rounding."""
    system = _conic_system()
    rays = _random_rays(600, 1.2)
    assert rt._numpy_ok(rt._pack(rays), rt._surface_plan(system, 1), 0, system.n_surfaces,
                        rt._media(system, system.index, 1)[0][0])
    fast = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=clip, nd=1)
    monkeypatch.setattr(rt, "_numpy_ok", lambda *args: False)
    ref = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=clip, nd=1)
    assert torch.equal(fast.reason, ref.reason)
    assert set(ref.reason.unique().tolist()) >= {0, 1, 3}
    for a, b in zip(fast[:7], ref[:7], strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-13)


def test_an_in_place_edit_is_never_served_from_the_cache():
    system = _copy(rt.ray_system(presets.cooke_triplet()))
    before = rt.trace_rays(system, 0.0, 5.0, n_radial=6, n_angular=12)
    with torch.no_grad():
        system.curvature[1] *= 1.01
        system.thickness[2] += 0.05
    after = rt.trace_rays(system, 0.0, 5.0, n_radial=6, n_angular=12)
    fresh = rt.trace_rays(_copy(system), 0.0, 5.0, n_radial=6, n_angular=12)
    assert (after.x - before.x).abs().max() > 1e-4
    torch.testing.assert_close(after.x, fresh.x, rtol=0, atol=1e-12)
    torch.testing.assert_close(after.opd, fresh.opd, rtol=0, atol=1e-12)


def test_a_pupil_edited_in_place_is_validated_again():
    system = rt.ray_system(presets.cooke_triplet())
    px, py, pw = (t.clone() for t in rt.pupil_grid(4, 8))
    rt.trace_rays(system, 0.0, 3.0, pupil=(px, py, pw))
    px[0] = 1.5
    with pytest.raises(ValueError, match="unit disc"):
        rt.trace_rays(system, 0.0, 3.0, pupil=(px, py, pw))


def test_no_cache_entry_under_autograd_and_gradients_follow_the_values():
    base = rt.ray_system(presets.cooke_triplet())
    c = base.curvature.clone().requires_grad_(True)
    system = base._replace(curvature=c)
    n_cached = len(rt._PLANS)
    tr = rt.trace_rays(system, 0.0, 4.0, n_radial=4, n_angular=8)
    assert len(rt._PLANS) == n_cached  # nothing kept for a system that carries a gradient
    (g,) = torch.autograd.grad(tr.x.sum() + tr.y.sum(), c)
    assert torch.isfinite(g).all() and g.abs().max() > 0
    # a central difference of the same sum along the first curvature
    h = 1e-6
    def total(dc: float) -> float:
        cc = base.curvature.clone()
        cc[0] += dc
        t = rt.trace_rays(base._replace(curvature=cc), 0.0, 4.0, n_radial=4, n_angular=8)
        return float(t.x.sum() + t.y.sum())
    assert float(g[0]) == pytest.approx((total(h) - total(-h)) / (2 * h), rel=1e-5, abs=1e-8)


def test_padded_splat_is_the_bilinear_rule():
    """Each point's weight on its four nearest fine pixels (bilinear), corners off the grid dropped:
    against a direct per-point loop, with points inside, on the edges and far outside."""
    g = torch.Generator().manual_seed(0)
    s, width, height = 3, 4, 5
    col = torch.rand(2, 40, generator=g, dtype=F64) * 7 - 1.5
    row = torch.rand(2, 40, generator=g, dtype=F64) * 8 - 1.5
    w = torch.rand(2, 40, generator=g, dtype=F64)
    fine = splat_points(torch.zeros(2, height * s * width * s, dtype=F64), col, row, w, s, width)
    ref = torch.zeros(2, height * s, width * s, dtype=F64)
    for m in range(2):
        for j in range(40):
            fx, fy = (float(col[m, j]) + 0.5) * s - 0.5, (float(row[m, j]) + 0.5) * s - 0.5
            x0, y0 = math.floor(fx), math.floor(fy)
            tx, ty = fx - x0, fy - y0
            for ix, iy, share in ((x0, y0, (1 - tx) * (1 - ty)), (x0 + 1, y0, tx * (1 - ty)),
                                  (x0, y0 + 1, (1 - tx) * ty), (x0 + 1, y0 + 1, tx * ty)):
                if 0 <= ix < width * s and 0 <= iy < height * s:
                    ref[m, iy, ix] += share * float(w[m, j])
    torch.testing.assert_close(fine.reshape(ref.shape), ref, rtol=0, atol=1e-14)
    assert 0 < float(fine.sum()) < float(w.sum())  # some light fell off the grid


def _count_steps(monkeypatch, traces: list[int]) -> None:
    """Count the fused surface steps (torch's and numpy's, and the aim's front-group traces surface by
    surface) into ``traces``."""
    for name in ("_closed_step", "_closed_step_numpy"):
        inner = getattr(rt, name)

        def counting(*args, _inner=inner, **kwargs):
            traces.append(1)
            return _inner(*args, **kwargs)

        # patched where each is called: raytrace (the tensor trace's steps) and _raytrace_numpy (the beam's)
        for mod in (rt, rtn):
            if hasattr(mod, name):
                monkeypatch.setattr(mod, name, counting)
    front = rt._numpy_front_trace

    def counting_front(beam, ax, ay, stop):
        traces.extend([1] * (stop + 1))
        return front(beam, ax, ay, stop)

    monkeypatch.setattr(rtn, "_numpy_front_trace", counting_front)  # called by rtn._numpy_stop_hit


def test_a_new_lens_aims_from_a_kept_aim_of_a_similar_one_to_the_same_rays(monkeypatch):
    """Issue 21 (first builds): a lens scaled by 0.3 % starts its control-set Newton from the kept
    aim of the first lens (fewer partial traces) and lands on the rays of a cold start."""
    lens = presets.cooke_triplet()
    new = lens.scaled(1.003)
    pupil = rt.pupil_grid(18, 24)  # 432 rays: the fitted aiming map
    x = torch.tensor([0.0, 6.0, 12.0], dtype=F64)
    rt._AIM_MAPS.clear()
    cold = rt.trace_rays(new, 0.3 * x, x, pupil=pupil)
    rt._AIM_MAPS.clear()
    rt.trace_rays(lens, 0.3 * x, x, pupil=pupil)
    traces: list[int] = []
    _count_steps(monkeypatch, traces)
    warm = rt.trace_rays(new, 0.3 * x, x, pupil=pupil)
    rt._AIM_MAPS.clear()
    traces_warm = len(traces)
    traces.clear()
    rt.trace_rays(new, 0.3 * x, x, pupil=pupil)
    assert traces_warm < len(traces)  # fewer surface steps: fewer Newton traces of the front group
    assert torch.equal(warm.valid, cold.valid)
    torch.testing.assert_close(warm.x, cold.x, rtol=0, atol=1e-9)
    torch.testing.assert_close(warm.weight, cold.weight, rtol=1e-7, atol=1e-12)


def test_a_new_field_point_aims_from_the_kept_aim_turned_to_its_azimuth(monkeypatch):
    """The aim of a rotationally symmetric lens turns with the field: a point at the radius of a kept
    one but 70° round starts from that aim rotated, needs fewer front-group traces than from the
    paraxial aim, and lands on the same rays."""
    system = rt.ray_system(presets.cooke_triplet())
    pupil = rt.pupil_grid(18, 24)
    r, phi = 9.0, math.radians(70.0)
    x2, y2 = torch.tensor([r * math.cos(phi)], dtype=F64), torch.tensor([r * math.sin(phi)], dtype=F64)
    rt._AIM_MAPS.clear()
    cold = rt.trace_rays(system, x2, y2, pupil=pupil)
    rt._AIM_MAPS.clear()
    rt.trace_rays(system, torch.tensor([r], dtype=F64), torch.tensor([0.0], dtype=F64), pupil=pupil)
    steps: list[int] = []
    _count_steps(monkeypatch, steps)
    warm = rt.trace_rays(system, x2, y2, pupil=pupil)
    n_warm = len(steps)
    rt._AIM_MAPS.clear()
    steps.clear()
    rt.trace_rays(system, x2, y2, pupil=pupil)
    assert n_warm < len(steps)
    assert torch.equal(warm.valid, cold.valid)
    torch.testing.assert_close(warm.x, cold.x, rtol=0, atol=1e-9)
    torch.testing.assert_close(warm.y, cold.y, rtol=0, atol=1e-9)


@pytest.mark.parametrize("aiming", ["real", "paraxial"])
def test_spots_only_trace_gives_the_spots_of_the_full_trace(aiming):
    """Issue 23: ``trace_rays(reference_sphere=False)`` (what real-ray kernels trace, on numpy arrays
    for this unbatched system) gives the full trace's spots, weights, chief ray, losses and reasons,
    with some rays lost (the conic system's rims, TIR) and a dense pupil (the fitted aim)."""
    system = _conic_system()
    x, y = torch.tensor([0.0, 2.0, 2.5, 4.0], dtype=F64), torch.tensor([0.0, 1.0, 1.5, -2.0], dtype=F64)
    pupil = rt.pupil_grid(18, 24)
    full = rt.trace_rays(system, x, y, pupil=pupil, ray_aiming=aiming, aim_tolerance=1e-4)
    spots = rt.trace_rays(system, x, y, pupil=pupil, ray_aiming=aiming, aim_tolerance=1e-4, reference_sphere=False)
    assert float(full.lost.max()) > 0 and float(full.lost.min()) == 0  # rays dropped (TIR, rims, not aimed)
    for f in ("x", "y", "valid", "weight", "pupil_x", "pupil_y", "chief_x", "chief_y", "chief_valid", "chief_l",
              "chief_m", "paraxial_x", "paraxial_y", "lost", "reason", "image_index"):
        a, b = getattr(spots, f), getattr(full, f)
        assert a.shape == b.shape and a.dtype == b.dtype, f
        if a.dtype in (torch.bool, torch.int8):
            assert torch.equal(a, b), f
        else:  # the numpy path's rounding
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13, msg=f)
    assert float(spots.opd.abs().max()) == 0.0 and spots.opd.shape == full.opd.shape


def test_a_kernel_with_gradients_takes_the_torch_path_to_the_same_kernel():
    """Issue 23: a lens whose tensors carry a gradient is traced by torch (the numpy path never sees
    it) and gives the kernel of the numpy path; its gradient flows."""
    from svblur import psf_kernel

    system = rt.ray_system(presets.cooke_triplet())
    c = system.curvature.clone().requires_grad_(True)
    kw = dict(model="real_rays", plane="sensor", ray_aiming="paraxial", dtype=F64)
    with_grad = psf_kernel(system._replace(curvature=c), 0.0, 8.0, 0.01, 9, **kw)
    plain = psf_kernel(system, 0.0, 8.0, 0.01, 9, **kw)
    torch.testing.assert_close(with_grad.detach(), plain, rtol=0, atol=1e-12)
    (g,) = torch.autograd.grad((with_grad * torch.arange(81, dtype=F64).reshape(9, 9)).sum(), c)
    assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0


def _torch_only(monkeypatch) -> None:
    """Route every trace through torch (no numpy beam, no numpy surface steps)."""
    for mod in (rt, rtn):  # trace_rays calls it from raytrace, the aim's stop hits from _raytrace_numpy
        monkeypatch.setattr(mod, "_numpy_beam", lambda *args: None)
    monkeypatch.setattr(rt, "_numpy_ok", lambda *args: False)


@pytest.mark.parametrize("aiming", ["real", "paraxial"])
@pytest.mark.parametrize("lens", ["cooke", "conic"])
def test_full_trace_on_numpy_gives_the_torch_trace(monkeypatch, aiming, lens):
    """Issue 23: the full trace (reference sphere, OPD, exit-pupil quantities) of an unbatched system
    without gradients runs on numpy arrays (:func:`rt._numpy_trace`) and gives torch's trace: reasons
    and validity equal, the rest to rounding. Cooke at 1e-13 mm (the OPD, a difference of optical path
    lengths of ~1e2 mm, at 5e-13 mm = 1e-9 waves); the conic system, whose rays graze rims and totally
    internally reflect (both paths' rounding amplified there), at 1e-10 mm."""
    if lens == "cooke":
        system = rt.ray_system(presets.cooke_triplet())
        x, y = torch.tensor([0.0], dtype=F64), torch.tensor([9.0], dtype=F64)
        atol, atol_opd = 1e-13, 5e-13
    else:
        system = _conic_system()
        x, y = torch.tensor([0.0, 2.0, 2.5, 4.0], dtype=F64), torch.tensor([0.0, 1.0, 1.5, -2.0], dtype=F64)
        atol = atol_opd = 1e-10
    kw = dict(pupil=rt.pupil_grid(18, 24), ray_aiming=aiming, aim_tolerance=1e-4)
    taken = []
    real_trace = rt._numpy_trace
    monkeypatch.setattr(rt, "_numpy_trace", lambda *a: taken.append(a[-1] is not None) or real_trace(*a))
    fast = rt.trace_rays(system, x, y, **kw)
    assert taken and all(taken)  # the numpy path, with the reference sphere
    with monkeypatch.context() as m:
        _torch_only(m)
        slow = rt.trace_rays(system, x, y, **kw)
    if lens == "conic":
        assert float(slow.lost.max()) > 0  # rays dropped: the reasons are compared where they differ
    _assert_same_trace(fast, slow, rtol=1e-14, atol=atol, atol_opd=atol_opd)
    assert float(fast.opd.abs().max()) > 1e-6  # an OPD to compare (aberrated off axis)


def test_full_trace_with_gradients_takes_torch_to_the_same_opd():
    """Issue 23: a lens whose tensors carry a gradient is traced by torch (the reference sphere and
    OPD included) and gives the numpy path's OPD; its gradient flows."""
    system = rt.ray_system(presets.cooke_triplet())
    c = system.curvature.clone().requires_grad_(True)
    kw = dict(n_radial=4, n_angular=8, plane="sensor")
    with_grad = rt.trace_rays(system._replace(curvature=c), 0.0, 8.0, **kw)
    plain = rt.trace_rays(system, 0.0, 8.0, **kw)
    assert with_grad.opd.requires_grad and not plain.opd.requires_grad
    torch.testing.assert_close(with_grad.opd.detach(), plain.opd, rtol=0, atol=5e-13)
    torch.testing.assert_close(with_grad.sphere_z.detach(), plain.sphere_z, rtol=1e-14, atol=1e-13)
    (g,) = torch.autograd.grad(with_grad.opd.sum(), c)
    assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0


@pytest.mark.parametrize("m, groups", [(1, 1), (3, 1), (7, 3)])
def test_numpy_splat_is_the_torch_splat(monkeypatch, m, groups):
    """Issue 23: a single kernel's rays without gradients splat on numpy arrays (one bincount over the
    four corners) to the torch splat's kernel, rays off the grid dropped alike; many kernels splat in
    groups of at most ``_NUMPY_SPLAT_MAX_RAYS`` rays (here 3 kernels) to the same kernels."""
    from svblur.psf import rays as rays_mod

    g = torch.Generator().manual_seed(5)
    X, Y = ((torch.rand(m, 700, generator=g, dtype=F64) - 0.5) * 16 for _ in range(2))  # some off the 11² grid
    W = torch.rand(m, 700, generator=g, dtype=F64)
    taken = []
    real = rays_mod._splat_numpy
    monkeypatch.setattr(rays_mod, "_splat_numpy", lambda *a: taken.append(1) or real(*a))
    monkeypatch.setattr(rays_mod, "_NUMPY_SPLAT_MAX_RAYS", 3 * 700 if groups > 1 else 8192)
    fast = rays_mod._rasterize(X, Y, W, 11, 3)
    ref = rays_mod._rasterize(X, Y, W.clone().requires_grad_(True), 11, 3)  # the torch path
    assert taken == [1] * groups and ref.requires_grad
    assert fast.shape == ref.shape == (m, 11, 11) and fast.dtype == F64
    torch.testing.assert_close(fast, ref.detach(), rtol=0, atol=1e-15)
    assert float(ref.detach().sum(dim=(1, 2)).min()) == pytest.approx(1.0)


def test_numpy_spot_assembly_moments_and_fitted_aim_are_the_tensor_ones(monkeypatch):
    """Issue 23: a real-ray kernel's spots-only assembly, its fitted aiming map and its spot moments
    run on numpy arrays for an unbatched system without gradients; each gives the tensor path's
    values (reasons and masks equal, the rest to rounding), with rays lost (the conic system)."""
    from svblur.psf import real_rays as rr

    system = _conic_system()
    x, y = torch.tensor([0.0, 2.0, 2.5, 4.0], dtype=F64), torch.tensor([0.0, 1.0, 1.5, -2.0], dtype=F64)
    kw = dict(pupil=rr._polar_pupil(17, 32), aim_tolerance=1e-4, reference_sphere=False)
    fast = rt.trace_rays(system, x, y, **kw)
    with monkeypatch.context() as mp:
        mp.setattr(rt, "_assemble_spots_numpy", lambda XY, D, *a: rt._assemble_spots(
            torch.from_numpy(XY), torch.from_numpy(D), *a))
        mp.setattr(rt, "_numpy_aim_ok", lambda *a: False)
        slow = rt.trace_rays(system, x, y, **kw)
    assert float(slow.lost.max()) > 0
    _assert_same_trace(fast, slow, rtol=1e-13, atol=1e-13)
    cx, cy, p = slow.paraxial_x, slow.paraxial_y, torch.full((4,), 0.01, dtype=F64)
    got = rr._spot_moments(slow, cx, cy, p)  # numpy
    want = rr._spot_moments(slow._replace(x=slow.x.clone().requires_grad_(True)), cx, cy, p)  # torch
    assert want[0].requires_grad and not got[0].requires_grad
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        # rounding of sums of ~1e6 px² terms that cancel (the on-axis point's cross term)
        torch.testing.assert_close(a, b.detach(), rtol=1e-13, atol=1e-14 * float(b.detach().abs().max()) + 1e-13)


def test_a_single_kernel_on_numpy_is_the_tensor_kernel(monkeypatch):
    """Issue 23: one real-ray kernel without gradients is upsampled and splatted on numpy arrays
    (around grid_sample); it is the tensor path's kernel to 1e-12, and its info the same."""
    from svblur import psf_kernel
    from svblur.psf import real_rays as rr

    lens = presets.cooke_triplet()
    kw = dict(model="real_rays", plane="sensor", dtype=F64, return_info=True)
    taken = []
    real = rr._single_kernel_numpy
    monkeypatch.setattr(rr, "_single_kernel_numpy", lambda *a: taken.append(1) or real(*a))
    fast, info = psf_kernel(lens, 3.0, 9.0, 0.006, 31, **kw)
    assert taken == [1]
    monkeypatch.setattr(rr, "_single_kernel_numpy", lambda *a: None)
    slow, info_slow = psf_kernel(lens, 3.0, 9.0, 0.006, 31, **kw)
    assert float(slow.max()) < 0.5  # a spread kernel, not a delta
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-12)
    for a, b in zip(info[1:7], info_slow[1:7], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # the same trace and moments


@pytest.mark.parametrize("sizes", [(17, 32, 32, 64), (9, 16, 64, 128), (33, 64, 40, 96)])
def test_separable_fine_map_is_grid_sample(sizes):
    """Issue 23: a single kernel's fine ray map as row matrix × map × column matrix (the padding
    folded in) is ``grid_sample``'s bicubic (positions) and bilinear (weights) interpolation of the
    padded map, to rounding, on random maps."""
    from svblur.psf import real_rays as rr

    nr, na, fr, fa = sizes
    g = torch.Generator().manual_seed(nr)
    maps = torch.rand(4, nr * na, generator=g, dtype=F64) * 10 - 5  # 4 maps (channels)
    grid, _, rdr = rr._fine_grid(nr, na, fr, fa)
    padded = rr._pad_map(maps, nr, na)  # [4, 1, nr + 2, na + 4]
    grid4 = grid.expand(4, fr, fa, 2)
    cub = torch.nn.functional.grid_sample(padded, grid4, mode="bicubic", align_corners=True, padding_mode="border")
    lin = torch.nn.functional.grid_sample(padded, grid4, mode="bilinear", align_corners=True)
    wy_c, wy_l, wx_c, wx_l, perm, _ = rr._fine_map_weights(nr, na, fr, fa)
    m = maps.numpy().reshape(4, nr, na)
    m = np.concatenate((m[:, 1:2, perm], m), 1)  # the row through the axis in front
    got_c = wy_c @ (m.reshape(-1, na) @ wx_c).reshape(4, nr + 1, fa)
    got_l = wy_l @ (m.reshape(-1, na) @ wx_l).reshape(4, nr + 1, fa)
    np.testing.assert_allclose(got_c, cub[:, 0].numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(got_l, lin[:, 0].numpy() * rdr.numpy()[:, None], rtol=0, atol=1e-13)


@pytest.mark.parametrize("s", [1, 3, 4])
def test_numpy_splat_of_a_small_spot_is_the_torch_splat(s):
    """Issue 23: the numpy splat (straight onto padded pixels, over lane copies of the grid) gives the
    torch splat's kernel for a spot of a few pixels (most points in a few cells), rays off the grid
    (every side) dropped alike, at each sub-pixel factor (s = 1: a point past the right edge two
    fine cells out)."""
    from svblur.psf import rays as rays_mod

    g = torch.Generator().manual_seed(s)
    X = torch.cat((torch.randn(1, 3000, generator=g, dtype=F64) * 0.4,
                   (torch.rand(1, 200, generator=g, dtype=F64) - 0.5) * 14), 1)
    Y = torch.cat((torch.randn(1, 3000, generator=g, dtype=F64) * 0.4 + 0.3,
                   (torch.rand(1, 200, generator=g, dtype=F64) - 0.5) * 14), 1)
    W = torch.rand(1, 3200, generator=g, dtype=F64)
    fast = rays_mod._rasterize(X, Y, W, 9, s)
    ref = rays_mod._rasterize(X, Y, W.clone().requires_grad_(True), 9, s).detach()  # the torch path
    torch.testing.assert_close(fast, ref, rtol=0, atol=1e-15)


@pytest.mark.parametrize("case", ["3 wavelengths, s=4", "one wavelength, wide spot, s=3"])
def test_single_kernels_on_numpy_are_the_tensor_kernels(monkeypatch, case):
    """Issue 23: the numpy single-kernel path (its fine map as matrix products) gives the tensor
    path's kernel to 1e-12 at the smallest fine map and at a larger one (one wavelength, a wide spot:
    another set of interpolation matrices)."""
    from svblur import psf_kernel
    from svblur.psf import real_rays as rr

    lens = presets.cooke_triplet()
    kw = dict(model="real_rays", plane="sensor", dtype=F64)
    if case.startswith("one"):
        kw.update(wavelength=587.6e-6, supersample=3)
        x, y, p = 2.0, 14.0, 0.002
    else:
        x, y, p = -1.0, 6.0, 0.008
    taken = []
    real = rr._single_kernel_numpy
    monkeypatch.setattr(rr, "_single_kernel_numpy", lambda *a: taken.append(a[4]) or real(*a))
    fast = psf_kernel(lens, x, y, p, 31, **kw)
    assert len(taken) == 1 and (taken[0] > 64) == case.startswith("one")  # a larger fine map there
    monkeypatch.setattr(rr, "_single_kernel_numpy", lambda *a: None)
    slow = psf_kernel(lens, x, y, p, 31, **kw)
    assert float(slow.max()) < 0.9  # not a delta
    torch.testing.assert_close(fast, slow, rtol=0, atol=1e-12)


def test_numpy_step_fast_path_when_every_ray_passes(monkeypatch):
    """Issue 23: when every ray meets, refracts at and passes each surface (a thin beam near the
    axis of the conic system: a sphere, a parabola, a flat, a hyperbola), the numpy step skips its
    masks and gives the torch step's rays."""
    system = _conic_system()
    rays = _random_rays(400, 0.05)
    rays = rays._replace(x=rays.x * 0.2, y=rays.y * 0.2)
    fast = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=True, nd=1)
    monkeypatch.setattr(rt, "_numpy_ok", lambda *args: False)
    ref = rt.trace_through(rays, system, system.index, 0, system.n_surfaces, clip=True, nd=1)
    assert int(ref.reason.abs().sum()) == 0  # every ray arrived
    assert torch.equal(fast.reason, ref.reason)
    for a, b in zip(fast[:7], ref[:7], strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=0, atol=1e-13)


def test_plain_broadcast_shapes_is_torchs():
    """Issue 23: svblur's broadcast_shapes (plain Python) answers as ``torch.broadcast_shapes``,
    mismatches included (RuntimeError)."""
    import itertools

    from svblur._checks import broadcast_shapes

    shapes = [(), (1,), (3,), (2, 1), (1, 3), (2, 3), (0,), (1, 0), (4, 1, 3), torch.Size([3, 1])]
    for k in (2, 3):
        for combo in itertools.product(shapes, repeat=k):
            try:
                want = torch.broadcast_shapes(*combo)
            except RuntimeError:
                with pytest.raises(RuntimeError):
                    broadcast_shapes(*combo)
                continue
            got = broadcast_shapes(*combo)
            assert isinstance(got, torch.Size) and got == want, combo


@pytest.mark.parametrize("lens", ["cooke", "conic"])
def test_numpy_assembly_of_the_full_trace_is_the_tensor_assembly(monkeypatch, lens):
    """Issue 23: the full trace's assembly on numpy arrays (:func:`rt._assemble_numpy`: weights, reference
    sphere and fields, tensors made once) gives :func:`rt._assemble`'s trace bit for bit: every field,
    dtype and shape, on a trace where every ray arrives (the shortcut without masks) and on one that loses
    rays to rims, misses and total internal reflection (the masked branch; the sums stay torch's)."""
    if lens == "cooke":
        system, x, y = rt.ray_system(presets.cooke_triplet()), 0.0, 9.0
    else:
        system = _conic_system()
        x, y = torch.tensor([0.0, 2.0, 2.5, 4.0], dtype=F64), torch.tensor([0.0, 1.0, 1.5, -2.0], dtype=F64)
    kw = dict(pupil=rt.pupil_grid(6, 12), aim_tolerance=1e-4)
    fast = rt.trace_rays(system, x, y, **kw)
    with monkeypatch.context() as m:
        m.setattr(rt, "_assemble_numpy", rt._assemble)
        slow = rt.trace_rays(system, x, y, **kw)
    assert (float(fast.lost.max()) > 0) == (lens == "conic")
    _assert_same_trace(fast, slow)  # bit for bit


# ----------------------------------------------------------------------------- first builds (issue 21 item 3)
def _numpy_steps_through(system: rt.RaySystem, rays: rt._Rays, clip: bool, scratch: bool) -> tuple[np.ndarray, ...]:
    """All surfaces of ``system`` by the numpy step, as :func:`rt._trace_state_numpy` chains them, on
    fresh copies of the rays (``scratch``: the step may write its rays over them)."""
    plan = rt._surface_plan(system, 2)
    n1s, mus, mu2s, one_mu2s = rt._numpy_media(system, system.index, 2)  # [W, 1]: rays [1, W, R]
    P = np.stack([t.numpy()[:, None] for t in (rays.x, rays.y, rays.z)])
    D = np.stack([t.numpy()[:, None] for t in (rays.L, rays.M, rays.N)])
    reason = rays.reason.numpy()[:, None].copy()
    opl, alive = np.zeros_like(P[0]), reason == 0
    z_frame, r2 = 0.0, None
    with np.errstate(all="ignore"):
        for i in range(system.n_surfaces):
            P, D, opl, reason, alive, r2 = rtn._closed_step_numpy(P, D, opl, reason, alive, plan[i], n1s[i], mus[i],
                                                                  mu2s[i], one_mu2s[i], clip, z_frame, r2, scratch)
            z_frame = float(plan[i].z0)
    return P, D, opl, reason, alive, r2


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("which", ["conic", "triplet"])
def test_the_numpy_step_writing_over_its_rays_gives_the_same_bits(which, clip):
    """A trace's own rays are overwritten by each step (``scratch``: one set of rays held instead of
    two, the working set a first build faults in): the same rays, reasons and masks to the bit, on the
    conic system (misses, vignetting, total internal reflection) and on the triplet at three
    wavelengths (the wavelength axis appears at the first refraction)."""
    system = _conic_system() if which == "conic" else rt.ray_system(presets.cooke_triplet())
    rays = _random_rays(600, 1.2 if which == "conic" else 0.3)
    if which == "triplet":
        rays = rays._replace(x=rays.x * 0.5, y=rays.y * 0.5)
    fresh = _numpy_steps_through(system, rays, clip, scratch=False)
    over = _numpy_steps_through(system, rays, clip, scratch=True)
    assert fresh[0].shape[1:] == fresh[3].shape == (1, system.index.reshape(-1, system.index.shape[-1]).shape[0], 600)
    if which == "conic":
        assert set(np.unique(fresh[3]).tolist()) >= {0, 1, 3}
    for a, b in zip(fresh, over, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        assert np.array_equal(a, b, equal_nan=True)


def test_the_numpy_trace_takes_its_rays_as_scratch_and_gives_the_same_trace(monkeypatch):
    """The numpy trace of a kernel's pupil lets each step write over its rays; the trace is the one
    of fresh arrays per step, to the bit (spots and the full trace)."""
    lens = presets.cooke_triplet()
    x = torch.tensor([0.0, 5.0, 14.0], dtype=F64)
    pupil = rt.pupil_grid(12, 24)
    over = [rt.trace_rays(lens, 0.4 * x, x, pupil=pupil, reference_sphere=rs) for rs in (False, True)]
    inner = rtn._numpy_segment

    def fresh_arrays(*args, scratch=False, **kwargs):
        return inner(*args, **kwargs)

    monkeypatch.setattr(rtn, "_numpy_segment", fresh_arrays)
    fresh = [rt.trace_rays(lens, 0.4 * x, x, pupil=pupil, reference_sphere=rs) for rs in (False, True)]
    for a, b in zip(over, fresh, strict=True):
        _assert_same_trace(a, b)


def _monomials_term_by_term(u, v, degree):
    """The monomials as written, one term at a time (the reference of :func:`monomials`' vectorised form)."""
    cols, du, dv = [], [], []
    zero = torch.zeros_like(u)
    for d in range(degree + 1):
        for j in range(d + 1):
            i = d - j
            cols.append(u**i * v**j)
            du.append(i * u ** (i - 1) * v**j if i > 0 else zero)
            dv.append(j * u**i * v ** (j - 1) if j > 0 else zero)
    return torch.stack(cols, -1), torch.stack(du, -1), torch.stack(dv, -1)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("shape", [(545,), (3, 49)])
def test_monomials_are_the_term_by_term_products_to_the_bit(shape, dtype):
    """:func:`svblur.lenses.polynomials.monomials` (each power formed once, one product per term; the
    aiming control set's and a pupil's monomials) is the term-by-term formula's values and derivatives
    to the bit, signed zeros included, at the aiming map's degree and others; with gradients its
    gradient is d/du of the sum."""
    from svblur.lenses.polynomials import monomials

    g = torch.Generator().manual_seed(5)
    u, v = ((torch.rand(shape, generator=g, dtype=F64) * 2 - 1).to(dtype) for _ in range(2))
    bits = torch.int64 if dtype == F64 else torch.int32
    for degree in (1, 3, rt._MAP_DEGREE, 8):
        got, ref = monomials(u, v, degree), _monomials_term_by_term(u, v, degree)
        for a, b in zip(got, ref, strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype and torch.equal(a.view(bits), b.view(bits))
    ug = u.clone().requires_grad_(True)
    vals = monomials(ug, v, rt._MAP_DEGREE)
    ref = _monomials_term_by_term(u, v, rt._MAP_DEGREE)
    assert vals[0].requires_grad and torch.equal(vals[0].detach(), ref[0])
    (grad,) = torch.autograd.grad(vals[0].sum(), ug)
    tol = 1e-13 if dtype == F64 else 1e-5
    torch.testing.assert_close(grad, ref[1].sum(-1), rtol=tol, atol=tol)  # d/du of Σ monomials


def test_the_stored_control_set_fit_is_the_pseudo_inverse_of_its_monomials(monkeypatch, tmp_path):
    """The control set's pseudo-inverse is read from its file (a constant of the aim, so that a process's
    first aim pays no LAPACK call): it is ``torch.linalg.pinv`` of :func:`monomials` at the control
    points (to rounding across LAPACK builds; written by that very call, so to the bit where it was
    written), a left inverse of them, and without the file the aim computes it."""
    from svblur.lenses import _ray_system as rs
    from svblur.lenses.polynomials import monomials

    cu, cv, pinv = rt._control_set()
    V = monomials(cu, cv, rt._MAP_DEGREE)[0]
    assert cu.shape == cv.shape == (49,) and pinv.shape == (V.shape[1], 49) and pinv.dtype == F64
    stored = np.fromfile(rs._CONTROL_PINV_FILE, dtype="<f8").reshape(pinv.shape)
    assert np.array_equal(pinv.numpy(), stored)  # the file is what the aim uses
    computed = torch.linalg.pinv(V)
    torch.testing.assert_close(pinv, computed, rtol=0, atol=1e-13 * float(computed.abs().max()))
    torch.testing.assert_close(pinv @ V, torch.eye(V.shape[1], dtype=F64), rtol=0, atol=1e-12)
    monkeypatch.setattr(rs, "_CONTROL_PINV_FILE", tmp_path / "missing.f64")
    rs._control_set.cache_clear()
    try:
        assert torch.equal(rs._control_set()[2], computed)
    finally:
        rs._control_set.cache_clear()


def test_a_field_build_settles_the_heap_before_its_first_trace(monkeypatch):
    """A real-ray field's first work (its distortion table) raises glibc's heap thresholds first, as the
    operator's first call does, so that a process's first build reuses its temporaries from the heap."""
    from svblur.field import PSFField
    from svblur.field import real_rays as field_real_rays

    events: list[str] = []
    monkeypatch.setattr(field_real_rays, "settle_heap", lambda: events.append("settle"))
    inner = field_real_rays.chief_ray_table
    monkeypatch.setattr(field_real_rays, "chief_ray_table", lambda *a, **k: (events.append("trace"), inner(*a, **k))[1])
    PSFField(presets.cooke_triplet(), (64, 64), 0.02, kernel_size=15, grid=2, model="real_rays")
    assert events[:2] == ["settle", "trace"]


def test_a_batch_of_kernels_written_in_place_is_the_kernels_of_fresh_arrays(monkeypatch):
    """A batch of kernels whose fine ray map takes the tensor path (here 6 kernels × 3 wavelengths)
    interpolates and centres the fine rays in place (no fresh array of the rays' size, which a first
    build faults in): the kernels and the info of fresh arrays per operation, to the bit."""
    from svblur.psf import real_rays as rr

    lens = presets.cooke_triplet()
    x = torch.tensor([0.0, 2.0, 5.0, 9.0, 13.0, 16.0], dtype=F64)
    args = (lens, 0.3 * x, x, 0.004, 31)
    got, info = rr.real_ray_kernel(*args, return_info=True)
    assert len(x) * 3 * math.prod(rr.fine_map_size(0.0)) > rr._NUMPY_SPLAT_MAX_RAYS  # not the single-kernel path
    monkeypatch.setattr(rr, "_no_grad", lambda *ts: False)
    ref, ref_info = rr.real_ray_kernel(*args, return_info=True)
    assert torch.equal(got, ref)
    for a, b in zip(info, ref_info, strict=True):
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b


def test_the_splat_of_strided_ray_maps_is_the_splat_of_their_rows():
    """:func:`svblur.psf.rays._rasterize` takes ``[M, W, F]`` rays as they lie (views of the ray map's
    interpolation, any strides): the kernels of the same rays as ``[M, W·F]`` rows, to the bit."""
    from svblur.psf.rays import _rasterize

    g = torch.Generator().manual_seed(7)
    full = torch.rand(4, 2, 3, 500, generator=g, dtype=F64).mul_(6).sub_(3)
    xs, ys = full[:, 0], full[:, 1]  # strided views [4, 3, 500], as the bicubic interpolation's channels
    w = torch.rand(4, 3, 500, generator=g, dtype=F64)
    assert not xs.is_contiguous()
    got = _rasterize(xs, ys, w, 9, 4)
    ref = _rasterize(xs.reshape(4, -1), ys.reshape(4, -1), w.reshape(4, -1), 9, 4)
    assert got.shape == (4, 9, 9) and torch.equal(got, ref)
