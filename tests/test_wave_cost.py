"""What a wave kernel pays per call (issue 23) and in a process's first build (issue 21): the shared
rules and caches are the same numbers as the code they replace, and never stale."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from svblur._quadrature import gauss_legendre


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7, 12, 24, 32, 48, 64])
def test_gauss_legendre_is_numpys_rule_and_exact_to_its_degree(n: int) -> None:
    """The Newton-polished rule (no numpy.polynomial import) gives numpy's leggauss nodes to 1 ulp and
    its weights to 5e-15, and integrates x^k exactly (to 5e-16) for every k ≤ 2n − 1 (measured: ≤ 3.3e-16
    here against up to 7e-15 for leggauss's weights)."""
    x, w = gauss_legendre(n)
    x0, w0 = np.polynomial.legendre.leggauss(n)
    assert np.all(np.diff(x) > 0)
    assert np.abs(x - x0).max() <= 2.3e-16
    assert np.abs(w - w0).max() <= 5e-15
    k = np.arange(2 * n)
    exact = np.where(k % 2 == 0, 2.0 / (k + 1), 0.0)
    moments = (w[None, :] * x[None, :] ** k[:, None]).sum(-1)
    assert np.abs(moments - exact).max() <= 5e-16
    x[0] = 5.0  # fresh copies: writing one leaves the cached rule alone
    assert gauss_legendre(n)[0][0] != 5.0


@pytest.mark.parametrize("plane", ["focused", "sensor"])
def test_lens_reach_from_the_wavefront_gradient_is_the_ray_maps(plane: str) -> None:
    """The sampling plan's reach of a Lens (farthest geometric ray from the kernel centre) is taken from
    the wavefront's gradient on cached monomial gradients instead of a ray map per call: the ray error
    −∇_u W / (MR/Z2) is the model's ray map minus the centre, so both reaches agree to 1e-13 relative
    (all five Seidel terms, defocus, M < 0, an off-centre kernel)."""
    import math

    from svblur import Lens
    from svblur.optics.trace import pupil_quadrature, ray_map
    from svblur.psf.hopkins_pupil import _ray_reach, _slope_and_paraxial, _wavefront_coefficients

    lens = Lens(B=torch.tensor(0.03), C=torch.tensor(0.002), D=torch.tensor(-0.004), E=torch.tensor(0.01),
                F=torch.tensor(0.006), aperture_radius=torch.tensor(2.5), z1=torch.tensor(50.0),
                z2=torch.tensor(50.6), pupil_magnification=torch.tensor(-0.9))
    x = torch.tensor([0.3, -0.7, 0.0, 1.2], dtype=torch.float64)
    y = torch.tensor([0.2, 0.5, 0.0, -0.9], dtype=torch.float64)
    _, _, parx, pary = _slope_and_paraxial(lens, x, y, plane)
    cx, cy = parx + 0.004, pary - 0.002
    R = lens.aperture_radius.expand(x.shape)
    px, py, _ = pupil_quadrature(R, 6, 24)
    phi = torch.arange(48, dtype=torch.float64) * (2 * math.pi / 48)
    px = torch.cat((px, R[..., None] * torch.cos(phi)), -1)
    py = torch.cat((py, R[..., None] * torch.sin(phi)), -1)
    sx, sy = ray_map(lens, x, y, px, py, plane=plane)
    ref = torch.sqrt((sx - cx[..., None]) ** 2 + (sy - cy[..., None]) ** 2).amax(-1)
    coef, _ = _wavefront_coefficients(lens, x, y, (cx, cy), plane)
    scale = lens.pupil_magnification * lens.aperture_radius / lens.z2
    got = _ray_reach(coef, scale.expand(x.shape))
    assert torch.allclose(got, ref, rtol=1e-13, atol=0.0)


@pytest.mark.parametrize("degree", [0, 1, 5, 8])
def test_monomial_values_are_the_monomials(degree: int) -> None:
    """The power-table monomials (the real pupil's fits) equal :func:`monomials`' values term by term to
    2 ulp of 1 on the unit square, in the same order."""
    from svblur.lenses.polynomials import monomial_values, monomials

    g = torch.Generator().manual_seed(3)
    u = torch.rand(2, 3, 40, generator=g, dtype=torch.float64) * 2 - 1
    v = torch.rand(2, 3, 40, generator=g, dtype=torch.float64) * 2 - 1
    ref = monomials(u, v, degree)[0]
    got = monomial_values(u, v, degree)
    assert got.shape == ref.shape == (2, 3, 40, (degree + 1) * (degree + 2) // 2)
    assert float((got - ref).abs().max()) <= 4.5e-16


def test_a_shared_pupil_mask_cached_by_identity_is_never_stale() -> None:
    """A clear pupil's shared cell weights give the transform's magnitude, power and OPD-step masks from
    a cache keyed by their identity (a Lens's disk is one cached grid): editing those weights in place,
    or passing new ones at the same shape, gives the kernels of the edited weights (equal to a fresh
    copy's), and the cached Lens kernels equal an uncached run to the last bit."""
    import svblur.psf.pupil_transform as pt
    from svblur import presets
    from svblur.psf.diffraction import diffraction_kernel, pupil_kernel

    lens = presets.single_lens_camera(defocus=-0.084)
    pt._MASK_TERMS.clear()
    first = diffraction_kernel(lens, 0.3, 0.2, 0.004, 15, dtype=torch.float64)
    assert len(pt._MASK_TERMS) == 1
    again = diffraction_kernel(lens, 0.3, 0.2, 0.004, 15, dtype=torch.float64)
    pt._MASK_TERMS.clear()
    assert torch.equal(first, again)

    n = 64
    u = (torch.arange(n, dtype=torch.float64) + 0.5) * (2.0 / n) - 1.0
    r = torch.sqrt(u[None, :] ** 2 + u[:, None] ** 2)
    weight = ((1.0 - r) / (2.0 / n) + 0.5).clamp(0.0, 1.0)
    opd = 2e-4 * (u[None, :] ** 3 + 0.5 * u[:, None] ** 2).expand(2, n, n)

    def kernels(w: torch.Tensor) -> torch.Tensor:
        one = torch.ones((), dtype=torch.float64).expand(2, n, n)
        pupil = pt.Pupil(w.expand(2, n, n), one, opd, u, torch.full((2,), 0.05, dtype=torch.float64),
                         torch.zeros(2, dtype=torch.float64))
        lam = torch.full((2, 1), 5.5e-4, dtype=torch.float64)
        return pupil_kernel(pupil, lam, torch.ones_like(lam), torch.tensor(0.004, dtype=torch.float64), 15,
                            pupil_samples=n, supersample=4)[0]

    before = kernels(weight)
    weight[:, : n // 2] *= 0.5  # in place: the same memory, a new version
    edited = kernels(weight)
    fresh = kernels(weight.clone())
    assert torch.equal(edited, fresh)
    assert float((edited - before).abs().max()) > 1e-3 * float(before.max())


@pytest.mark.filterwarnings("ignore::svblur.psf.real_rays.LostLightWarning")
@pytest.mark.parametrize("aiming", ["paraxial", "real"])
def test_one_trace_keeps_the_coarse_lost_fraction_bit_for_bit(aiming: str) -> None:
    """The coarse extent's rays ride in the ray table's trace with the table rays weighted 2⁻⁶⁰⁰: on a
    triplet whose front aperture clips a third or more of the light off axis, the light the lens loses
    per wavelength is exactly (bit for bit) that of the coarse pattern traced alone at the turned field
    point, and one trace serves the call when no ray is lost (the open lens), two when some are (the
    fine table traced on its own)."""
    import dataclasses

    import svblur.psf.real_pupil as rp
    from svblur import presets
    from svblur._constants import AIM_TOLERANCE
    from svblur.lenses.raytrace import ray_system, trace_rays

    pr = presets.cooke_triplet()
    surfaces = list(pr.surfaces)
    surfaces[0] = dataclasses.replace(surfaces[0], semi_diameter=4.0)
    clipped = pr.replace(surfaces=tuple(surfaces))
    xs = torch.tensor([-6.0, 3.0], dtype=torch.float64)
    ys = torch.tensor([11.0, 9.0], dtype=torch.float64)
    calls = {"n": 0}
    real_trace = rp.trace_rays

    def counting(*args: object, **kwargs: object) -> object:
        calls["n"] += 1
        return real_trace(*args, **kwargs)  # type: ignore[arg-type]

    system = ray_system(clipped)
    r = torch.sqrt(xs * xs + ys * ys)
    alone = trace_rays(system, torch.zeros_like(r), r, ray_aiming=aiming, pupil=rp._coarse_pattern(),
                       aim_tolerance=AIM_TOLERANCE)
    passed = system.wavelength_weights * (1.0 - alone.lost)
    expected = 1.0 - passed.sum(-1)
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(rp, "trace_rays", counting)
        _, _, _, _, lost = rp.prescription_pupils(clipped, xs, ys, ray_aiming=aiming)
        assert calls["n"] == 2  # the merged trace, then the fine table on its own
        calls["n"] = 0
        _, _, _, _, lost_open = rp.prescription_pupils(pr, xs, ys, ray_aiming=aiming)
        assert calls["n"] == 1
    finally:
        mp.undo()
    assert float(expected.min()) > 0.3
    assert torch.equal(lost, expected)
    assert float(lost_open.abs().max()) == 0.0


def test_single_lens_kernel_float_paths_are_the_tensor_paths_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """One field point of an unbatched Lens takes Python-float paths (coefficients, input checks, the
    sampling plan, 2-D DFT products: issue 23, wave6). They are the same float64 operations, so a
    single kernel equals the same kernel computed through the tensor paths (a batch of one, [1]-shaped
    inputs) bit for bit, in both planes, both dtypes, with a centre; the scalar plan equals the tensor
    plan over g and reach spanning the rules' regimes; bad scalar input still raises, naming it."""
    from svblur import Lens
    from svblur.psf.pupil_transform import _plan
    from svblur.psf.wave_kernels import diffraction_kernel

    lens = Lens(aperture_radius=1.2, z1=30.0, z2=24.0, B=2e-4, C=3e-4, D=-1e-4, E=2e-5, F=1e-4)
    one = torch.ones(1, dtype=torch.float64)
    cases: list[tuple[str, torch.dtype, tuple[float, float] | None]] = [
        ("focused", torch.float64, None), ("sensor", torch.float32, (0.5, -0.25)),
        ("focused", torch.float32, (0.5, 0.1))]
    for plane, dtype, center in cases:
        a = diffraction_kernel(lens, 0.7, -0.4, 0.006, 9, plane=plane, dtype=dtype, center=center)
        cb = None if center is None else (center[0] * one, center[1] * one)
        b = diffraction_kernel(lens, 0.7 * one, -0.4 * one, 0.006 * one, 9, plane=plane, dtype=dtype,
                               center=cb, wavelength=5.5e-4 * one)
        assert torch.equal(a, b[0])
    import svblur.psf.pupil_transform as pt

    def tensor_rules(*args: object) -> object:  # the same plan with the Python-float path switched off
        with monkeypatch.context() as m:
            m.setattr(pt, "_PLAN_FLOATS_MAX", 0)
            return _plan(*args)  # type: ignore[arg-type]

    for g in (0.05, 0.3, 0.61, 1.7):
        for reach in (0.0, 0.8, 3.3, 40.0):
            gt, rt = torch.tensor([[g]], dtype=torch.float64), torch.tensor([[reach]], dtype=torch.float64)
            # one kernel at one λ, and a batch of kernels × three wavelengths (a prescription's), as floats
            for gg, rr in ((gt, rt), (torch.cat((gt, 0.5 * gt, 1.3 * gt), 1).expand(3, 3) * torch.tensor(
                    [[1.0], [0.7], [1.1]], dtype=torch.float64), rt * torch.tensor([[1.0], [2.0], [0.5]]))):
                p1 = _plan(gg, rr, 31, None, None, 512, 9)
                p2 = tensor_rules(gg, rr, 31, None, None, 512, 9)
                assert (p1.n, p1.s, p1.window, p1.n_req, p1.s_req, p1.notes) == (
                    p2.n, p2.s, p2.window, p2.n_req, p2.s_req, p2.notes)  # type: ignore[attr-defined]
                assert torch.equal(p1.aliased, p2.aliased)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="x"):
        diffraction_kernel(lens, torch.tensor(float("nan"), dtype=torch.float64), 0.0, 0.003, 15)
    with pytest.raises(ValueError, match="pixel_pitch"):
        diffraction_kernel(lens, 0.0, 0.0, torch.tensor(-1.0, dtype=torch.float64), 15)
    with pytest.raises(ValueError, match="wavelength"):
        diffraction_kernel(lens, 0.0, 0.0, 0.003, 15, wavelength=-5e-4)


def test_a_single_kernels_cached_dft_matrix_is_the_uncached_one_and_never_stale() -> None:
    """One kernel's DFT matrix is cached by its frequency scale g and the identity and version of u: a hit
    is the uncached matrix exactly, another g or an edited u makes a new one, a graph through g is not
    cached (its matrix keeps the gradient)."""
    from svblur.psf._czt import pixel_dft_matrix, pupil_coordinates, single_pixel_dft_matrix

    u = pupil_coordinates(24)
    g = torch.tensor([[0.37]], dtype=torch.float64)
    a1 = single_pixel_dft_matrix(u, 5, 3, g, torch.complex128)
    assert single_pixel_dft_matrix(u, 5, 3, g.clone(), torch.complex128) is a1
    assert torch.equal(a1, pixel_dft_matrix(u, 5, 3, g, torch.complex128))
    g2 = torch.tensor([[0.41]], dtype=torch.float64)
    assert torch.equal(single_pixel_dft_matrix(u, 5, 3, g2, torch.complex128),
                       pixel_dft_matrix(u, 5, 3, g2, torch.complex128))
    u.mul_(0.5)  # an in-place edit: a new version, so no stale hit
    assert torch.equal(single_pixel_dft_matrix(u, 5, 3, g, torch.complex128),
                       pixel_dft_matrix(u, 5, 3, g, torch.complex128))
    gg = g.clone().requires_grad_(True)
    a3 = single_pixel_dft_matrix(u, 5, 3, gg, torch.complex128)
    assert a3.requires_grad and a3 is not single_pixel_dft_matrix(u, 5, 3, gg, torch.complex128)

    # one prescription kernel's scales (its wavelengths, [W, 1]) are cached as one entry too
    gw = torch.tensor([[0.37], [0.33], [0.29]], dtype=torch.float64)
    aw = single_pixel_dft_matrix(u, 5, 3, gw, torch.complex128)
    assert single_pixel_dft_matrix(u, 5, 3, gw.clone(), torch.complex128) is aw
    assert torch.equal(aw, pixel_dft_matrix(u, 5, 3, gw, torch.complex128))
    gw2 = gw.clone()
    gw2[1] = 0.34  # one scale differs: a new entry
    assert torch.equal(single_pixel_dft_matrix(u, 5, 3, gw2, torch.complex128),
                       pixel_dft_matrix(u, 5, 3, gw2, torch.complex128))


@pytest.mark.parametrize("y", [9.0, 21.0])  # mid-field and near the edge (x = 0: the turn is the identity)
def test_prescription_fit_and_table_on_numpy_are_the_torch_ones(y: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """The no-grad float64 numpy paths of a prescription's wave kernel (issue 23, wave9: the map's fit and the
    ray table's images; wave10: the coarse rays turned back) give the torch paths' values: the coarse rays
    bit for bit, the fit's outputs to 1e-12 relative, the table's images to 1e-12 of their range, each stage
    compared on the same rays, and the polychromatic kernel of the whole call to 1e-12 of its peak, at a
    turned off-axis point as well."""
    from svblur import presets
    from svblur.psf import real_pupil as rp

    pr = presets.cooke_triplet()
    seen: dict[str, tuple] = {}
    fit_np, table_np, coarse_np = rp._fit_numpy, rp._table_images_numpy, rp._coarse_back_numpy

    def spy_fit(*a: object) -> tuple:
        seen["fit"] = a
        return fit_np(*a)  # type: ignore[arg-type]

    def spy_table(*a: object) -> object:
        seen["table"] = a
        return table_np(*a)  # type: ignore[arg-type]

    def spy_coarse(*a: object) -> object:
        seen["coarse"] = a
        return coarse_np(*a)  # type: ignore[arg-type]

    monkeypatch.setattr(rp, "_fit_numpy", spy_fit)
    monkeypatch.setattr(rp, "_table_images_numpy", spy_table)
    monkeypatch.setattr(rp, "_coarse_back_numpy", spy_coarse)
    for x in (0.0, 0.3 * y):
        seen.clear()
        k_np = rp.prescription_diffraction_kernel(pr, x, y, 0.004, 15, plane="sensor", dtype=torch.float64)
        assert set(seen) == {"fit", "table", "coarse"}  # the numpy paths taken
        tr, part, *turn = seen["coarse"]
        coarse_t = rp._coarse_back(rp._rays(tr, part), *turn)
        coarse = seen["fit"][0]
        assert isinstance(coarse.x, np.ndarray)
        for f in coarse_t._fields:
            a, b = getattr(coarse, f), getattr(coarse_t, f)
            assert torch.equal(a if isinstance(a, torch.Tensor) else torch.from_numpy(np.array(a)), b), f
        for a, b in zip(fit_np(*seen["fit"]), rp._fit(coarse_t, *seen["fit"][1:]), strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))
        tr, part, *rest = seen["table"]
        t_np, t_t = table_np(*seen["table"]), rp._table_images(rp._rays(tr, part), *rest)
        scale = t_t.images.abs().amax(dim=(0, 2, 3), keepdim=True)
        assert float(((t_np.images - t_t.images).abs() / scale).max()) < 1e-12
        assert t_np.all_valid == t_t.all_valid and torch.equal(t_np.ix, t_t.ix) and torch.equal(t_np.iy, t_t.iy)
        # the whole call on the torch paths; and the torch fit on the numpy coarse rays (_coarse_tensors: what a
        # gradient through the kernel centre takes)
        with monkeypatch.context() as m:
            m.setattr(rp, "_numpy_fit_ok", lambda *a: False)
            k_f = rp.prescription_diffraction_kernel(pr, x, y, 0.004, 15, plane="sensor", dtype=torch.float64)
            m.setattr(rp, "_numpy_rays", lambda tr: False)
            k_t = rp.prescription_diffraction_kernel(pr, x, y, 0.004, 15, plane="sensor", dtype=torch.float64)
        assert float((k_np - k_t).abs().max()) < 1e-12 * float(k_t.max())
        assert float((k_f - k_t).abs().max()) < 1e-12 * float(k_t.max())


def test_prescription_wave_kernel_keeps_its_gradient_through_the_cached_setup() -> None:
    """What a prescription's wave kernel caches between calls (issue 23, wave8: the traced pupils, the
    probe's values, the map's tables) holds no graph: a kernel's projection differentiated with respect
    to the singlet's curvatures (through the real pupil, the plan given) agrees with a central difference
    (±1e-5: the no-grad kernel interpolates its table in float32, so smaller steps see its 1e-9 noise;
    measured agreement 0.1 % and 0.5 %, asserted 2 %); a second graph through the same caches
    differentiates again to the same gradient (a cached graph would refuse a second backward); and a
    kernel computed after the graphs equals the one computed before them bit for bit."""
    from svblur import presets
    from svblur.lenses.raytrace import field_from_angle, ray_system
    from svblur.psf.real_pupil import prescription_diffraction_kernel

    f64 = torch.float64
    lens = presets.table2_singlet()
    system = ray_system(lens, torch.tensor([5.5e-4], dtype=f64))
    y = 0.5 * float(field_from_angle(lens, float(lens.field_angle))[1])
    before, info = prescription_diffraction_kernel(system, 0.0, y, 0.004, 15, plane="sensor", dtype=f64,
                                                   return_info=True)
    proj = torch.rand(15 * 15, generator=torch.Generator().manual_seed(0), dtype=f64)

    def value(curvature: torch.Tensor) -> torch.Tensor:
        k = prescription_diffraction_kernel(system._replace(curvature=curvature), 0.0, y, 0.004, 15,
                                            plane="sensor", dtype=f64, sampling=info.sampling)
        return k.reshape(-1) @ proj

    c0 = system.curvature
    grads = []
    for _ in range(2):
        c = c0.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(value(c), c)[0])
    assert torch.equal(grads[0], grads[1])
    eps = 1e-5
    with torch.no_grad():
        for i in (1, 2):  # the two glass surfaces (the stop is flat and barely moves the kernel)
            step = torch.zeros_like(c0)
            step[i] = eps
            fd = float((value(c0 + step) - value(c0 - step)) / (2 * eps))
            assert abs(float(grads[0][i])) > 0.1  # not a vanishing gradient
            assert fd == pytest.approx(float(grads[0][i]), rel=2e-2)
    after = prescription_diffraction_kernel(system, 0.0, y, 0.004, 15, plane="sensor", dtype=f64)
    assert torch.equal(before, after)



def test_table_extension_operator_is_the_least_squares_fit_and_extends_polynomials_exactly() -> None:
    """The ray table's cached extension operator (issue 21, wave10: built from the fitted and the unknown
    cells' monomials on numpy, by Cholesky) has the monomials of ``monomial_values`` bit for bit; it extends
    a polynomial of its degree (8) to 1e-4 of its range (the fit's 1e-9 relative ridge biases the
    extrapolation to the table's corners: measured 2e-5; a wrong basis or solve errs by O(1)); and it is the
    general per-mask least-squares fit of ``_extend_smooth`` (the path of pupils with different masks) to
    1e-9 of the values' range on random values."""
    from svblur.lenses.polynomials import monomial_values
    from svblur.psf import real_pupil as rp

    m = rp.TRACE_SAMPLES
    cgx, cgy, disk = rp._table_cells(m, True)[:3]
    gx, gy, known = cgx.reshape(-1), cgy.reshape(-1), disk.reshape(-1)
    idx_sub, idx_unknown, fit_t, basis_t = rp._extension_operator(known, gx, gy, 8)
    assert torch.equal(idx_unknown, torch.nonzero(~known).reshape(-1))
    assert torch.equal(basis_t, monomial_values(gx, gy, 8)[idx_unknown].T)
    poly = 0.3 + gx ** 3 * gy ** 2 - 0.7 * gx ** 8 + 0.2 * gy ** 7 * gx - gy ** 4
    ext = (poly[idx_sub] @ fit_t) @ basis_t
    assert float((ext - poly[idx_unknown]).abs().max()) < 1e-4 * float(poly.abs().max())
    # two masks (the disk, and the disk less one inner cell): _extend_smooth's general fit, per mask
    other = known.clone()
    other[int(idx_sub[torch.nonzero(known[idx_sub]).reshape(-1)[0]])] = False  # a fitted cell inside the disk
    values = torch.randn(2, 3, m * m, dtype=torch.float64, generator=torch.Generator().manual_seed(21))
    general = rp._extend_smooth(values, torch.stack((known, other)), gx, gy)[0]
    cached = values[0].clone()
    cached[:, idx_unknown] = (values[0][:, idx_sub] @ fit_t) @ basis_t
    assert float((general - cached).abs().max()) < 1e-9 * float(values.abs().max())


def _clipped_triplet() -> object:
    """The Cooke triplet with its front aperture at 4 mm: rays lost inside the pupil off axis (the fine ray
    table, a per-field-point mask and a pupil with its own amplitude)."""
    import dataclasses

    from svblur import presets

    pr = presets.cooke_triplet()
    surfaces = list(pr.surfaces)
    surfaces[0] = dataclasses.replace(surfaces[0], semi_diameter=4.0)
    return pr.replace(surfaces=tuple(surfaces))


@pytest.mark.filterwarnings("ignore::svblur.psf.real_rays.LostLightWarning")
@pytest.mark.parametrize("case", ["triplet", "clipped", pytest.param("double_gauss", marks=pytest.mark.slow)])
def test_prescription_kernels_in_chunks_are_the_whole_batch_bit_for_bit(case: str,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A prescription's pupils are built a field point at a time, their refined tables an image at a time
    and their transforms a kernel at a time (issue 21 item 3: a first build's working set): kernels and
    the plan's numbers are those of one chunk for the whole batch to the bit, float32 and float64 (a
    clear pupil; a vignetted one, whose fine table, per-point masks and power sums are its own; the
    double Gauss at 15 mm, where the n = 256 power sum of one chunk would differ in the last bit)."""
    from svblur import presets
    from svblur.psf import pupil_transform as pt
    from svblur.psf import real_pupil as rp

    lens = {"triplet": presets.cooke_triplet, "clipped": _clipped_triplet, "double_gauss": presets.double_gauss}[case]()
    x, y = torch.tensor([0.0, 1.0, 3.0]), torch.tensor([15.0, 2.0, -4.0])
    runs = [(t, d) for t in (1, 2) for d in (torch.float32, torch.float64)]
    if case == "double_gauss":  # (n = 256: the costly case, where two threads showed a chunk's sum)
        x, y, runs = x[:2], y[:2], [(2, torch.float64)]
    threads = torch.get_num_threads()
    try:  # two threads split a large sum by the batch's shape: a chunk's grouping shows there
        for n_threads, dtype in runs:
            torch.set_num_threads(n_threads)
            got = []
            for small in (False, True):
                with monkeypatch.context() as m:
                    m.setattr(rp, "_PUPIL_CHUNK_SAMPLES", 1 if small else 1 << 40)
                    m.setattr(rp, "_FINE_TABLE_BYTES", 1 if small else 1 << 40)
                    m.setattr(pt, "_CHUNK_BYTES", 1 if small else 1 << 40)
                    got.append(rp.prescription_diffraction_kernel(lens, x, y, 0.003, 41, dtype=dtype,
                                                                  return_info=True))
            (k0, i0), (k1, i1) = got
            assert torch.equal(k0, k1), (n_threads, dtype)
            for f in ("energy_outside", "opd_step_waves", "aliased", "period_px"):
                assert torch.equal(getattr(i0, f), getattr(i1, f)), (f, n_threads, dtype)
    finally:
        torch.set_num_threads(threads)


def test_interpolated_pupil_with_a_graph_has_the_in_place_values(monkeypatch: pytest.MonkeyPatch) -> None:
    """The pupil at n formed in place in chunks (no graph recorded) and out of place for the whole batch
    (the map's coefficients carry a gradient): the same cover, amplitude and OPD bit for bit, at turned
    off-axis points (x ≠ 0) and on the +y axis (the identity turn)."""
    from svblur import presets
    from svblur.psf import real_pupil as rp

    seen: list[tuple] = []
    original = rp._interpolated_pupil

    def spy(*a: object) -> object:
        seen.append(a)
        return original(*a)  # type: ignore[arg-type]

    monkeypatch.setattr(rp, "_interpolated_pupil", spy)
    lens = presets.cooke_triplet()
    for x in (torch.tensor([0.0, 0.0]), torch.tensor([0.0, 2.5])):
        seen.clear()
        rp.prescription_diffraction_kernel(lens, x, torch.tensor([3.0, 6.0]), 0.004, 21)
        n, table, coef, *rest = seen[0]
        plain = original(n, table, coef, *rest)
        graph = original(n, table, coef.clone().requires_grad_(True), *rest)
        assert graph.opd.requires_grad and not plain.opd.requires_grad
        for f in ("weight", "amplitude", "opd"):
            assert torch.equal(getattr(plain, f), getattr(graph, f).detach()), f


def test_opd_step_boolean_masks_are_the_float_masks() -> None:
    """The largest OPD step of pupils with their own amplitudes (boolean pair masks) is that of the 0/1
    float masks' products, and one shared mask's (the cached pairs) too."""
    from svblur.psf.pupil_transform import _opd_step, _pair_masks

    g = torch.Generator().manual_seed(3)
    opd = torch.randn(4, 2, 33, 33, generator=g, dtype=torch.float64)
    amp = (torch.rand(4, 2, 33, 33, generator=g) > 0.3).to(torch.float64) * torch.rand(4, 2, 33, 33, generator=g)
    for dtype in (torch.float32, torch.float64):
        assert torch.equal(_opd_step(amp, opd, dtype), _opd_step(amp, opd, dtype, _pair_masks(amp > 0, dtype)))
        shared = amp[:1, :1].expand(4, 2, 33, 33)
        assert torch.equal(_opd_step(shared, opd, dtype), _opd_step(shared, opd, dtype, _pair_masks(shared[0, 0] > 0,
                                                                                                    dtype)))


def test_stored_gauss_legendre_rules_are_the_computed_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """The stored rules (lenses/data/gauss_legendre.f64, issue 21 item 3) are :func:`_legendre_nodes`' to the
    bit for every stored order, a larger order is computed, and an unreadable file falls back to computing."""
    from svblur import _quadrature as q

    raw = q._stored_rules()
    assert raw is not None and np.array_equal(raw, q._stored_rules_computed())
    for n in (1, 2, 6, 8, 33, q.STORED_MAX):
        x, w = q._legendre_nodes(n)
        got = gauss_legendre(n)
        assert np.array_equal(got[0], x) and np.array_equal(got[1], w)
    assert np.array_equal(gauss_legendre(q.STORED_MAX + 1)[0], q._legendre_nodes(q.STORED_MAX + 1)[0])
    monkeypatch.setattr(q, "_STORED_FILE", q._STORED_FILE.with_name("missing.f64"))
    q._stored_rules.cache_clear()
    q._nodes.cache_clear()
    try:
        assert q._stored_rules() is None
        assert np.array_equal(gauss_legendre(7)[1], q._legendre_nodes(7)[1])
    finally:
        q._stored_rules.cache_clear()
        q._nodes.cache_clear()


def test_pupil_aiming_monomials_on_numpy_are_the_torch_ones() -> None:
    """A pupil's aiming monomials stacked [3R, T] (values, u and v derivatives) on numpy (issue 21 item 3: a
    first real-ray build's new pupil) are :func:`svblur.lenses.polynomials.monomials`' to the bit, the
    chief ray's (0, 0) and the rim's points included; a pupil with a gradient keeps the torch path."""
    from svblur.lenses import raytrace as rt

    g = torch.Generator().manual_seed(5)
    for n in (1, 9, 700):
        u = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1
        v = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1
        u[0], v[0] = 0.0, 0.0
        u[-1], v[-1] = 1.0, -1.0 if n > 1 else 0.0
        want = torch.cat(rt._monomials(u, v, rt._MAP_DEGREE), 0)
        assert torch.equal(rt._pupil_monomials_numpy(u, v), want)
        assert torch.equal(rt._pupil_monomials(None, u, v), want)
    ug = u.clone().requires_grad_(True)
    assert rt._pupil_monomials(None, ug, v).requires_grad
