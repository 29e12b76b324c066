"""The polar field (issue 21): PolarBlur against a literal per-pixel scatter, its adjoint and gradients,
the rotation of kernels (sum, moments as a tensor, against kernels evaluated at the rotated point)."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import SpatiallyVaryingBlur, presets
from svblur.field.polar import PolarPSFField, ring_sectors, rotate_kernels, rotated_spot_kernels
from svblur.operator.linear import adjoint_test
from svblur.operator.polar import PolarBlur, polar_layout, polar_pixel_terms
from svblur.psf import gaussian_kernel, psf_kernel

D = torch.float64


def _layout(radial="linear"):
    return polar_layout([0.0, 5.0, 11.0, 18.0], [1, 4, 6, 8], radial)


def _brute(x: torch.Tensor, k: torch.Tensor, layout, K: int) -> torch.Tensor:
    """y[t] = Σ_s h_s[t − s] x[s], h_s = Σ_k w_k(s) h_k, zero boundary, written out pixel by pixel."""
    H, W = x.shape
    rr, cc = torch.meshgrid(torch.arange(H, dtype=D), torch.arange(W, dtype=D), indexing="ij")
    ids, w = polar_pixel_terms(rr, cc, ((H - 1) / 2, (W - 1) / 2), layout)
    y = torch.zeros(H + K - 1, W + K - 1, dtype=D)
    for r in range(H):
        for c in range(W):
            y[r : r + K, c : c + K] += (w[r, c, :, None, None] * k[ids[r, c]]).sum(0) * x[r, c]
    return y[K // 2 : K // 2 + H, K // 2 : K // 2 + W]


def test_weights_partition_of_unity_and_at_most_four_terms():
    lay = _layout()
    rr, cc = torch.meshgrid(torch.arange(19, dtype=D), torch.arange(26, dtype=D), indexing="ij")
    ids, w = polar_pixel_terms(rr, cc, (9.0, 12.5), lay)
    assert ids.shape[-1] == 4 and bool((w >= 0).all())
    assert float((w.sum(-1) - 1).abs().max()) < 1e-14
    assert int(ids.max()) < lay.n_terms


def test_cubic_weights_sum_to_one_and_reproduce_quadratics_over_the_ring_index():
    """Keys' cubic convolution (a = −½) reproduces quadratics: with term values q(i) = quadratic in the ring index
    (the same on every sector), Σ w q = q(u) at every pixel between rings 1 and n − 2, u = i + t its ring index."""
    radii = [0.0, 4.0, 8.0, 12.0, 16.0, 20.0]
    lay = polar_layout(radii, [1, 4, 8, 8, 12, 12], "cubic")
    rr, cc = torch.meshgrid(torch.arange(41, dtype=D), torch.arange(41, dtype=D), indexing="ij")
    ids, w = polar_pixel_terms(rr, cc, (20.0, 20.0), lay)
    assert ids.shape[-1] == 8 and float((w.sum(-1) - 1).abs().max()) < 1e-13
    assert float(w.min()) < -0.01  # the outer weights are negative (as documented)
    ring = lay.ring_of_term().to(D)
    q = 0.7 - 0.3 * ring + 0.45 * ring**2
    rho = torch.sqrt((rr - 20) ** 2 + (cc - 20) ** 2)
    u = rho / 4.0
    inside = (u >= 1) & (u <= 3)  # the clamped end intervals are not quadratic-exact
    got = (w * q[ids]).sum(-1)
    assert float((got - (0.7 - 0.3 * u + 0.45 * u**2))[inside].abs().max()) < 1e-12
    lin = polar_pixel_terms(rr, cc, (20.0, 20.0), polar_layout(radii, lay.sectors))[1]
    assert bool((lin >= 0).all())
    with pytest.raises(ValueError, match="radial"):
        polar_layout(radii, 4, "quintic")


@pytest.mark.parametrize("tile,radial", [(None, "linear"), (5, "linear"), (16, "linear"), (7, "cubic")])
def test_forward_equals_per_pixel_scatter(tile, radial):
    g = torch.Generator().manual_seed(0)
    lay, K, H, W = _layout(radial), 5, 17, 22
    k = torch.rand(lay.n_terms, K, K, dtype=D, generator=g)
    x = torch.rand(H, W, dtype=D, generator=g)
    op = PolarBlur(k, lay, (H, W), tile=tile)
    assert float((op(x) - _brute(x, k, lay, K)).abs().max()) < 1e-12


@pytest.mark.parametrize("boundary,radial", [("zero", "cubic"), ("reflect", "linear"), ("replicate", "linear"),
                                             ("circular", "cubic")])
def test_adjoint_exact_and_equal_kernels_match_invariant_blur(boundary, radial):
    g = torch.Generator().manual_seed(1)
    lay, K, H, W = _layout(radial), 7, 15, 20
    k = torch.rand(lay.n_terms, K, K, dtype=D, generator=g)
    op = PolarBlur(k, lay, (H, W), boundary=boundary, tile=8)
    assert adjoint_test(op, (2, 1, H, W), generator=g) < 1e-6 * 1e-6  # ~1e-17 in float64
    # all terms one kernel: the weights sum to one, so it is the invariant blur with the boundary mode
    k1 = torch.rand(K, K, dtype=D, generator=g)
    same = PolarBlur(k1.expand(lay.n_terms, K, K).contiguous(), lay, (H, W), boundary=boundary, tile=8)
    ref = SpatiallyVaryingBlur(k1[None, None], boundary=boundary)
    x = torch.rand(1, 2, H, W, dtype=D, generator=g)
    assert float((same(x) - ref(x)).abs().max()) < 1e-12


def test_chunked_pairs_give_the_same_operator(monkeypatch):
    """The forward/adjoint run over runs of (tile, term) pairs (``CHUNK_BYTES``): any chunking is the same
    scatter (per-pixel brute force), the same exact adjoint and the same gradients."""
    import svblur.operator.polar as polar_mod

    g = torch.Generator().manual_seed(5)
    lay, K, H, W = _layout("cubic"), 5, 17, 22
    k = torch.rand(lay.n_terms, K, K, dtype=D, generator=g)
    x = torch.rand(H, W, dtype=D, generator=g)
    op = PolarBlur(k, lay, (H, W), tile=6)
    per_pair = op._plan.fft * (op._plan.fft // 2 + 1) * 16  # complex128, one image
    monkeypatch.setattr(polar_mod, "CHUNK_BYTES", 3 * per_pair)  # 3 pairs per chunk
    assert len(op._chunks(1, torch.complex128)) >= -(-op._plan.n_pairs // 3) > 3  # (chunks stop at bands)
    assert float((op(x) - _brute(x, k, lay, K)).abs().max()) < 1e-12
    assert adjoint_test(op, (2, 1, H, W), generator=g) < 1e-12
    # the gradients over several chunks: test_gradcheck_image_and_kernels (chunked=True)


@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_image_and_kernels(fast_mode, monkeypatch):
    """Gradients to the image and the kernels, in one chunk of (tile, term) pairs per band and over
    several (``CHUNK_BYTES`` at 3 pairs), and through the ring kernels' rotation."""
    import svblur.operator.polar as polar_mod

    g = torch.Generator().manual_seed(2)
    lay = polar_layout([0.0, 4.0], [1, 4])
    k = torch.rand(lay.n_terms, 3, 3, dtype=D, generator=g, requires_grad=True)
    x = torch.rand(1, 1, 6, 7, dtype=D, generator=g, requires_grad=True)
    one = PolarBlur(k, lay, (6, 7), tile=4)
    assert len(one._chunks(1, torch.complex128)) == one._plan.n_ty  # one chunk per band (tile row)
    assert torch.autograd.gradcheck(lambda x, k: PolarBlur(k, lay, (6, 7), tile=4)(x), (x, k), fast_mode=fast_mode)
    op = PolarBlur(k, lay, (6, 7), tile=4)
    monkeypatch.setattr(polar_mod, "CHUNK_BYTES", 3 * op._plan.fft * (op._plan.fft // 2 + 1) * 16)
    assert len(PolarBlur(k, lay, (6, 7), tile=4)._chunks(1, torch.complex128)) > one._plan.n_ty
    assert torch.autograd.gradcheck(lambda x, k: PolarBlur(k, lay, (6, 7), tile=4)(x), (x, k), fast_mode=fast_mode)
    ring = torch.rand(6, 6, dtype=D, generator=g, requires_grad=True)  # rotation: autograd to the ring kernels
    assert torch.autograd.gradcheck(lambda r: rotate_kernels(r, 0.4, supersample=2), (ring,), fast_mode=fast_mode)


def test_batched_kernels_broadcast_per_channel():
    g = torch.Generator().manual_seed(3)
    lay, K = _layout(), 3
    k = torch.rand(2, lay.n_terms, K, K, dtype=D, generator=g)
    x = torch.rand(3, 2, 12, 13, dtype=D, generator=g)
    y = PolarBlur(k, lay, (12, 13))(x)
    for c in range(2):
        assert torch.allclose(y[:, c], PolarBlur(k[c], lay, (12, 13))(x[:, c]), atol=1e-13)


def _tiled_reference(op: PolarBlur, x: torch.Tensor) -> torch.Tensor:
    """The forward as the code before issue 21's rewrite computed it (per (tile, term) pair a zero-padded
    ``rfft2`` of the windowed patch times the term's spectrum, summed per tile, ``irfft2`` per tile,
    ``F.fold``), written out for one image; the rewrite must agree with it to float rounding."""
    p, k = op._plan, op.kernels
    T, Fs = p.tile, p.fft
    H, W = x.shape
    xd = x if p.rows_index is None else x[p.rows_index][:, p.cols_index]
    xt = torch.nn.functional.pad(xd, (0, p.n_tx * T - xd.shape[1], 0, p.n_ty * T - xd.shape[0]))
    tiles = xt.reshape(p.n_ty, T, p.n_tx, T).permute(0, 2, 1, 3).reshape(-1, T, T)
    spec = torch.fft.rfft2(k, s=(Fs, Fs))
    summed = torch.zeros(p.n_ty * p.n_tx, Fs, Fs // 2 + 1, dtype=spec.dtype)
    for q in range(p.n_pairs):
        t, term = int(p.pair_tile[q]), int(p.pair_term[q])
        summed[t] += torch.fft.rfft2(tiles[t] * p.pair_weight[q], s=(Fs, Fs)) * spec[term]
    blocks = torch.fft.irfft2(summed, s=(Fs, Fs))
    Hc, Wc = (p.n_ty - 1) * T + Fs, (p.n_tx - 1) * T + Fs
    canvas = torch.nn.functional.fold(blocks.reshape(1, -1, Fs * Fs).transpose(1, 2), (Hc, Wc), Fs, stride=T)[0, 0]
    o, oc = p.before + k.shape[-2] // 2, p.before + k.shape[-1] // 2
    return canvas[o : o + H, oc : oc + W]


@pytest.mark.parametrize("boundary,radial,tile", [("zero", "cubic", None), ("reflect", "linear", 16),
                                                  ("replicate", "cubic", 24)])
def test_split_transforms_equal_the_zero_padded_rfft2_per_pair(boundary, radial, tile, monkeypatch):
    """The forward's transforms split by axes over only the window rows with data, in the transposed
    layout, term-major and chunked (3 pairs and the default), equal the zero-padded ``rfft2`` per pair
    to float64 rounding (measured: ≤ 1e-15 relative), and the adjoint stays the exact transpose."""
    import svblur.operator.polar as polar_mod

    g = torch.Generator().manual_seed(11)
    lay = polar_layout([0.0, 9.0, 20.0, 33.0, 47.0], [1, 4, 8, 12, 16], radial)
    K, H, W = 9, 70, 83
    k = torch.rand(lay.n_terms, K, K, dtype=D, generator=g)
    x = torch.rand(H, W, dtype=D, generator=g)
    op = PolarBlur(k, lay, (H, W), boundary=boundary, tile=tile)
    ref = _tiled_reference(op, x)
    assert float((op(x) - ref).abs().max() / ref.abs().max()) < 1e-13
    monkeypatch.setattr(polar_mod, "CHUNK_BYTES", 3 * op._plan.fft * (op._plan.fft // 2 + 1) * 16)
    assert len(op._chunks(1, torch.complex128)) > 3
    assert float((op(x) - ref).abs().max() / ref.abs().max()) < 1e-13
    assert adjoint_test(op, (2, 1, H, W), generator=g) < 1e-12


def test_row_jobs_hold_every_nonzero_window_row_once():
    """The row transforms (``_RowJobs``) are exactly the rows of the pair windows that hold a nonzero
    weight, pair-major, with their weights: scattered back they give the plan's windows."""
    lay = polar_layout([0.0, 6.0, 14.0, 23.0], [1, 4, 8, 8], "cubic")
    op = PolarBlur(torch.rand(lay.n_terms, 5, 5, dtype=D), lay, (37, 41), tile=8)
    p, jobs = op._plan, op._row_jobs(D, torch.device("cpu"))
    T = p.tile
    back = torch.zeros_like(p.pair_weight)
    back[jobs.pair, jobs.row] = jobs.weight
    assert torch.equal(back, p.pair_weight)
    assert int(jobs.start[-1]) == int(p.pair_weight.ne(0).any(-1).sum()) < p.n_pairs * T  # rows skipped
    assert torch.equal(jobs.src, p.pair_tile[jobs.pair] * T + jobs.row)
    band_term = (p.pair_tile // p.n_tx) * lay.n_terms + p.pair_term  # pairs by band (tile row), then term
    assert bool((jobs.pair.diff() >= 0).all()) and bool((band_term.diff() >= 0).all())


def test_bad_input_names_the_parameter():
    lay = _layout()
    with pytest.raises(ValueError, match="terms"):
        PolarBlur(torch.rand(3, 3, 3), lay, (8, 8))
    with pytest.raises(ValueError, match="radii"):
        polar_layout([0.0, 3.0, 2.0], 4)
    with pytest.raises(ValueError, match="sectors"):
        polar_layout([0.0, 3.0], [1])
    with pytest.raises(ValueError, match="image_size"):
        PolarBlur(torch.rand(lay.n_terms, 3, 3), lay, (8, 8))(torch.rand(1, 1, 9, 8))
    with pytest.raises(ValueError, match="n_radii"):
        PolarPSFField(presets.single_lens_camera(defocus=-0.084), 16, 0.02, n_radii=1, sectors=4)


# ---------------------------------------------------------------------------------------------
# rotation
# ---------------------------------------------------------------------------------------------
def _moments(k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    K = k.shape[-1]
    d = torch.arange(K, dtype=D) - K // 2
    y, x = torch.meshgrid(d, d, indexing="ij")
    s = k.sum((-1, -2))
    m = torch.stack([(k * x).sum((-1, -2)), (k * y).sum((-1, -2))], -1) / s[..., None]
    xx = (k * x * x).sum((-1, -2)) / s - m[..., 0] ** 2
    yy = (k * y * y).sum((-1, -2)) / s - m[..., 1] ** 2
    xy = (k * x * y).sum((-1, -2)) / s - m[..., 0] * m[..., 1]
    cov = torch.stack([torch.stack([xx, xy], -1), torch.stack([xy, yy], -1)], -2)
    return s, m, cov


def test_rotation_conserves_sum_and_rotates_moments_as_a_tensor():
    mean = torch.tensor([1.3, -0.4], dtype=D)
    cov = torch.tensor([[4.0, 1.2], [1.2, 2.0]], dtype=D)
    k = gaussian_kernel(mean, cov, 21)
    angles = torch.tensor([0.3, 1.0, math.pi / 2, 2.5, -2.0], dtype=D)
    s0, m0, c0 = _moments(k)
    s, m, c = _moments(rotate_kernels(k, angles))
    for i, a in enumerate(angles.tolist()):
        R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=D)
        assert abs(float(s[i] - s0)) < 1e-12
        assert float((m[i] - R @ m0).abs().max()) < 1e-10
        assert float((c[i] - R @ c0 @ R.T).abs().max()) < 1e-9
    # a quarter turn is a permutation: (x, y) -> (−y, x)
    assert float((rotate_kernels(k, math.pi / 2) - k.transpose(-1, -2).flip(-1)).abs().max()) < 1e-9


@pytest.mark.parametrize("model", ["gaussian", "rays"])
def test_rotated_ring_kernel_matches_kernel_at_the_rotated_point(model):
    """A symmetric lens: the kernel at (r, 0) rotated by φ against psf_kernel at (r cos φ, r sin φ)."""
    lens = presets.single_lens_camera(defocus=-0.084)
    p, K, s = 2.8e-3 * 8, 15, 4
    worst = 0.0
    for r in (12.0, 32.0, 44.0):
        fine = psf_kernel(lens, r * p, 0.0, p / s, s * K, model=model, plane="sensor", dtype=D,
                          center=(r * p + p / (2 * s), p / (2 * s)))
        for phi in (0.7, 2.2):
            rot = rotate_kernels(fine, phi, supersample=s)
            direct = psf_kernel(lens, r * p * math.cos(phi), r * p * math.sin(phi), p, K, model=model,
                                plane="sensor", dtype=D)
            assert abs(float(rot.sum()) - 1.0) < 1e-9
            worst = max(worst, float((rot - direct).norm() / direct.norm()))
    # pixel-integrated kernels of σ 0.3-1.6 px resampled once: a few per cent (coarse-grid rotation: 10-50 %)
    assert worst < 0.05, worst


def test_rotated_spot_kernels_equal_the_splat_of_the_rotated_rays():
    """The quarter-turn and mirror shortcuts are exact: every angle against the rays rotated and splatted."""
    from svblur.psf.rays import rasterize_spots

    g = torch.Generator().manual_seed(6)
    dx = torch.randn(150, generator=g, dtype=D) * 1.4 + 0.9
    dy = torch.randn(150, generator=g, dtype=D) * 0.7
    w = torch.rand(150, generator=g, dtype=D)
    a = torch.cat([torch.arange(24, dtype=D) * (2 * math.pi / 24), torch.tensor([-0.4, 7.0], dtype=D)])
    c, s = torch.cos(a)[:, None], torch.sin(a)[:, None]
    for K, (x, y, wt), mirror in ((9, (dx, dy, w), False), (8, (dx, dy, w), False),
                                  (9, (torch.cat([dx, dx]), torch.cat([dy, -dy]), torch.cat([w, w])), True)):
        got = rotated_spot_kernels(x, y, wt, a, K, mirror_symmetric=mirror)
        direct = rasterize_spots(c * x - s * y, s * x + c * y, wt.expand(a.numel(), -1), K)
        assert got.shape == (a.numel(), K, K)
        assert float((got - direct).abs().max()) < 1e-9, (K, mirror)


def test_real_ray_sector_kernels_match_the_kernel_at_the_rotated_point():
    """The Cooke triplet opened 2x (spots 0.6-1.7 px, coma and astigmatism toward 20°), the axis off the image so
    that it spans the outer field: a polar field's sector kernels (one trace per ring, rays rotated before
    splatting) against real_ray_kernel at each sector's point (its own interpolated ray map: a different
    quadrature, so agreement to the kernels' ray noise, measured ≤ 0.5 % L1 at mid-field and ≤ 5 % at the
    corner; the opposite sense of rotation is 17-31 % off)."""
    from svblur.augmentation.prescriptions import shift_and_stop
    from svblur.lenses.raytrace import field_from_angle
    from svblur.psf.real_rays import real_ray_kernel

    base = presets.cooke_triplet()
    lens = shift_and_stop(base, 0.0, 2.0)
    N, K = 20, 11
    p = float(field_from_angle(base, 20.0)[1]) / (2**0.5 * 127 / 2)  # the 20° corner 90 px from the axis
    f = PolarPSFField(lens, N, p, n_radii=3, sectors=8, kernel_size=K, distortion="kernel", dtype=D,
                      axis=(-45.0, -45.0))
    # three ring kernels in one trace (the axis among them); the base field traces nothing
    assert f.rotation == "spots" and f.n_kernels_computed == 3 and f.rotation_clipped == 0.0
    lay = f.layout
    pick = torch.tensor([1, 2, 3, 9, 10, 11])  # sectors at 0°, 45°, 90° of the two outer rings
    a, r = lay.angles()[pick], torch.tensor(lay.radii, dtype=D)[lay.ring_of_term()[pick]]
    direct = real_ray_kernel(lens, r * torch.cos(a) * p, r * torch.sin(a) * p, p, K, plane="sensor", dtype=D)
    l1 = (f.kernels[pick] - direct).abs().sum((-1, -2))
    assert float(l1[:3].max()) < 0.01 and float(l1.max()) < 0.07, l1
    # rotated copies of one ring are exact: a quarter turn is a permutation of the kernel at angle 0
    ring2 = f.kernels[lay.offsets[2]:lay.offsets[2] + lay.sectors[2]]
    quarter = lay.sectors[2] // 4
    assert float((ring2[quarter] - ring2[0].transpose(-1, -2).flip(-1)).abs().max()) < 1e-12
    assert float((f.kernels.sum((-1, -2)) - 1).abs().max()) < 1e-12


def test_gaussian_sector_kernels_are_the_kernels_at_the_rotated_points():
    """Gaussian kernels rotate exactly through their moments (R m, R Σ Rᵀ): the polar field's sector kernels equal
    psf_kernel evaluated at each sector's point, to rounding (no resampling)."""
    lens = presets.single_lens_camera(defocus=-0.084)
    N, p, K = 40, 2.8e-3 * 12, 11
    f = PolarPSFField(lens, N, p, n_radii=4, sectors=8, kernel_size=K, distortion="kernel", dtype=D)
    assert f.rotation == "moments" and f.n_kernels_computed == 4
    lay = f.layout
    a, r = lay.angles(), torch.tensor(lay.radii, dtype=D)[lay.ring_of_term()]
    direct = psf_kernel(lens, r * torch.cos(a) * p, r * torch.sin(a) * p, p, K, model="gaussian", plane="sensor",
                        dtype=D)
    assert float((f.kernels - direct).abs().max()) < 1e-12


def test_ring_sectors_rule():
    r = torch.linspace(0, 40, 5, dtype=D)
    n = ring_sectors(r, 32)
    assert n[0] == 1 and all(v % 4 == 0 and 4 <= v <= 32 for v in n[1:])
    assert list(n[1:]) == sorted(n[1:])


# ---------------------------------------------------------------------------------------------
# the field
# ---------------------------------------------------------------------------------------------
def test_polar_field_beats_cartesian_grid_at_equal_kernel_count():
    """The Table 2 camera at paraxial focus (σ 0.1-1.1 px, coma shifts to 0.8 px), Gaussian kernels: against the
    per-pixel Gaussian model, the polar field with 6 kernel evaluations is far closer than the Cartesian
    grid that also evaluates 6 (grid 6x6, an octant of it). Measured: 1.3e-2 against 4.5e-2."""
    from svblur import PSFField
    from svblur.field import per_pixel_blur

    lens = presets.single_lens_camera(defocus=-0.084)
    N, p, K = 40, 2.8e-3 * 12, 11
    g = torch.Generator().manual_seed(4)
    x = torch.rand(1, 1, N, N, dtype=D, generator=g)
    ref = per_pixel_blur(lens, x, p, K, model="gaussian")
    pol = PolarPSFField(lens, N, p, n_radii=6, sectors=16, kernel_size=K, distortion="kernel", dtype=D)
    cart = PSFField(lens, N, p, grid=6, kernel_size=K, distortion="kernel", dtype=D)
    assert pol.n_kernels_computed == cart.n_kernels_computed == 6
    err_p = float((pol.apply(x) - ref).norm() / ref.norm())
    err_c = float((cart.apply(x) - ref).norm() / ref.norm())
    assert err_p < 2e-2 and err_p < err_c / 2.5, (err_p, err_c)
    assert pol.kernels.shape == (pol.layout.n_terms, K, K)
    assert float((pol.kernels.sum((-1, -2)) - 1).abs().max()) < 1e-9
    assert "6 kernel evaluations" in pol.explain()
    assert adjoint_test(pol.operator(), (1, 1, N, N)) < 1e-12


def test_polar_field_refuses_non_lens():
    with pytest.raises(ValueError, match="rotationally symmetric"):
        PolarPSFField(object(), 16, 0.01, n_radii=3, sectors=4)


def test_psf_field_layout_keyword_and_explain():
    from svblur import PSFField

    lens = presets.single_lens_camera(defocus=-0.084)
    pol = PSFField(lens, 40, 2.8e-3 * 12, kernel_size=11, layout="polar", n_radii=4, sectors=8)
    # one class, two layouts: the polar field is a PSFField that delegates to its ring field
    assert isinstance(pol, PSFField) and pol.layout == "polar" and pol.n_kernels_computed == 4
    assert isinstance(pol._polar, PolarPSFField) and isinstance(pol.operator(), type(pol._polar.operator()))
    assert pol.kernels.dtype == pol.ring_kernels.dtype == torch.float32  # the field's dtype (default)
    assert "layout: given by the caller" in pol.explain()
    auto = PSFField(lens, 40, 2.8e-3 * 12, kernel_size=11, layout="auto")
    cart = PSFField(lens, 40, 2.8e-3 * 12, kernel_size=11)
    # the suggested Cartesian grid of this strongly varying field is large: auto takes the polar field
    assert auto.layout == "polar" and "polar:" in auto.explain()
    assert auto.n_kernels_computed * 2 <= cart.n_kernels_computed
    assert "layout: cartesian" in cart.explain()
    small = PSFField(lens, 40, 2.8e-3 * 12, grid=2, kernel_size=11, layout="auto")
    assert small.layout == "cartesian" and "a grid was given" in small.explain()
    with pytest.raises(ValueError, match="layout"):
        PSFField(lens, 40, 2.8e-3 * 12, layout="hexagonal")


def test_per_channel_lens_polar_field_adjoint_is_the_autograd_transpose():
    lens = presets.single_lens_camera(defocus=torch.tensor([-0.084, -0.05, 0.0]))
    f = PolarPSFField(lens, 24, 2.8e-3 * 16, n_radii=3, sectors=8, kernel_size=7, dtype=D)
    assert f.kernels.shape == (3, f.layout.n_terms, 7, 7) and f.ring_kernels.shape == (3, 3, 7, 7)
    op = f.operator()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 3, 24, 24, dtype=D, generator=g, requires_grad=True)
    y = torch.randn(2, 3, 24, 24, dtype=D, generator=g)
    (vjp,) = torch.autograd.grad((op(x) * y).sum(), x)
    assert float((op.adjoint(y) - vjp).abs().max() / vjp.abs().max()) < 1e-12


def test_a_non_symmetric_prescription_is_not_polar():
    """The polar premise needs rotational symmetry: a decentred copy is refused by the layout check."""
    from svblur import presets
    from svblur.field.polar import is_rotationally_symmetric
    from svblur.lenses.frames import Frame

    lens = presets.cooke_triplet()
    assert is_rotationally_symmetric(lens)[0]
    s = lens.surfaces[2]
    moved = lens.replace(surfaces=lens.surfaces[:2] + (s.replace(frame_before=Frame(decenter_x=0.05)),)
                         + lens.surfaces[3:])
    ok, why = is_rotationally_symmetric(moved)
    assert not moved.rotationally_symmetric and not ok and "non-symmetric" in why


# ---------------------------------------------------------------------------------------------
# the rings' traced pupil (the double Gauss floor, docs/field.md)
# ---------------------------------------------------------------------------------------------
def test_ring_pupil_size_rule():
    from svblur.field.polar import RING_ANGLES_MAX, RING_ANGLES_MIN, RING_ANGLES_PER_PX, ring_pupil_size

    assert ring_pupil_size(0.0) == (RING_ANGLES_MIN // 2 + 1, RING_ANGLES_MIN)
    nr, na = ring_pupil_size(3.2)  # 64 angles per px of RMS radius, a multiple of 4
    assert na % 4 == 0 and RING_ANGLES_PER_PX * 3.2 <= na < RING_ANGLES_PER_PX * 3.2 + 4 and nr == na // 2 + 1
    assert ring_pupil_size(50.0) == (RING_ANGLES_MAX // 2 + 1, RING_ANGLES_MAX)
    assert ring_pupil_size(3.2, n_angular=48) == (25, 48)  # the field's PSF keywords win
    assert ring_pupil_size(3.2, n_radial=9, n_angular=48) == (9, 48)


def test_half_pupil_mirrored_is_the_full_trace():
    """The ring spot at (r, 0) is mirror-symmetric about the x axis: tracing the half pupil py >= 0 and mirroring
    it gives the kernel of the full Gauss-Legendre pupil (the same rays and weights) to rounding."""
    from svblur.field.polar import _mirrored_ring_trace
    from svblur.lenses.raytrace import ray_system
    from svblur.psf.rays import rasterize_spots
    from svblur.psf.real_rays import real_ray_spots

    lens = presets.cooke_triplet()
    x = torch.tensor([0.0, 11.0], dtype=D)
    tr, rx, ry, rw = _mirrored_ring_trace(lens, ray_system(lens), x, 0 * x, "real", (5, 8))
    assert tr.x.shape[-1] < rx.shape[-1] == 5 * 8  # about half traced
    full = real_ray_spots(lens, x, 0 * x, plane="sensor", n_radial=5, n_angular=8)
    p = 0.005

    def kern(xs, ys, ws, ww):
        w = ws * ww[..., None]
        return rasterize_spots(((xs - x[:, None, None]) / p).flatten(-2), (ys / p).flatten(-2), w.flatten(-2), 9)

    got = kern(rx, ry, rw, tr.wavelength_weights)
    want = kern(full.x, full.y, full.weight, full.wavelength_weights)
    assert float((got - want).abs().max()) < 1e-12


def test_ring_kernels_do_not_depend_on_grad_mode():
    """Built under torch.no_grad() (inference code) the ring kernels are those of a grad-enabled build: the ring
    trace runs in grad mode, where the tracer's real aiming converges on every rim ray of the aberrated pupil of
    the double Gauss opened 2x (under no_grad it dropped ~10 % of them: 2 % kernel change at the corner)."""
    from svblur.augmentation.prescriptions import shift_and_stop

    lens = shift_and_stop(presets.double_gauss(), 0.0, 2.0)
    kw = dict(n_radii=2, sectors=4, kernel_size=15, dtype=D, n_radial=17, n_angular=32)
    a = PolarPSFField(lens, 96, 0.369, **kw).ring_kernels
    with torch.no_grad():
        b = PolarPSFField(lens, 96, 0.369, **kw).ring_kernels
    assert float((a - b).abs().max()) < 1e-12


def test_keys_cubic_bound_is_the_cubic_rules_error_on_a_cubic():
    """suggest_polar_settings states the count the cubic rule's own moment bound would allow, Δ³|f‴|/62.35: Keys'
    cubic over the ring index misses f(u) = u³ by exactly t(2t − 1)(t − 1) between rings, at most 6/62.35."""
    from svblur.field.polar import _KEYS_CUBIC_BOUND

    radii = [0.0, 4.0, 8.0, 12.0, 16.0, 20.0]
    lay = polar_layout(radii, [1] * 6, "cubic")
    cols = torch.linspace(4.0, 12.0, 801, dtype=D)  # rings 1..3 (the interior intervals), along the +x axis
    ids, w = polar_pixel_terms(torch.zeros_like(cols), cols, (0.0, 0.0), lay)
    u = cols / 4.0
    err = (w * lay.ring_of_term().to(D)[ids] ** 3).sum(-1) - u**3
    t = u - u.floor()
    assert float((err - t * (2 * t - 1) * (t - 1)).abs().max()) < 1e-12
    assert abs(float(err.abs().max()) - 6 / _KEYS_CUBIC_BOUND) < 1e-4


def test_rotated_spot_kernels_gradient_is_the_direct_splat_gradient():
    """The sector kernels are gathered from the base angles' (one index per pixel): the gradient with respect to
    the rays is the rotated-and-splatted one's (float64, one quadrant's turns and the mirror fold)."""
    from svblur.psf.rays import rasterize_spots

    g = torch.Generator().manual_seed(7)
    dx0 = torch.randn(40, generator=g, dtype=D) * 1.2 + 0.5
    dy0 = torch.randn(40, generator=g, dtype=D) * 0.6
    w = torch.rand(40, generator=g, dtype=D)
    a = torch.arange(8, dtype=D) * (2 * math.pi / 8)
    probe = torch.rand(a.numel(), 7, 7, generator=g, dtype=D)
    grads = []
    for rotated in (True, False):
        dx, dy = dx0.clone().requires_grad_(True), dy0.clone().requires_grad_(True)
        x, y, wt = torch.cat([dx, dx]), torch.cat([dy, -dy]), torch.cat([w, w])
        if rotated:
            k = rotated_spot_kernels(x, y, wt, a, 7, mirror_symmetric=True)
        else:
            c, s = torch.cos(a)[:, None], torch.sin(a)[:, None]
            k = rasterize_spots(c * x - s * y, s * x + c * y, wt.expand(a.numel(), -1), 7)
        (k * probe).sum().backward()
        grads.append(torch.cat([dx.grad, dy.grad]))
    assert float(grads[0].abs().max()) > 0
    assert float((grads[0] - grads[1]).abs().max()) < 1e-9
