"""PSFField: node geometry, kernels, symmetry, the settings suggestion, the distortion warp."""
from __future__ import annotations

import math

import pytest
import torch

from conftest import make_generator
from svblur import presets
from svblur.field import (
    FieldSettings,
    PSFField,
    distortion_coefficient,
    interpolation_error,
    node_pixel_coordinates,
    per_pixel_blur,
    suggest_field_settings,
)
from svblur.optics import Lens, psf_moments
from svblur.psf import psf_kernel

# A small aberrated lens whose PSF spans a few pixels on a 1.4 µm sensor region: the camera
# preset's geometry with its coefficients (so PSFs vary visibly across a small image).
CAMERA = presets.single_lens_camera(defocus=-0.084)
PITCH = 8e-3  # mm: a 40-px image then spans most of the camera's field


def aberrated(E: float = 0.0) -> Lens:
    return CAMERA.replace(E=E)


def defocus_only() -> Lens:
    """No aberrations: the PSF is the same defocus disk everywhere (and the centroid paraxial)."""
    return CAMERA.replace(B=0.0, C=0.0, D=0.0, E=0.0, F=0.0)


# --------------------------------------------------------------------------- node geometry
@pytest.mark.parametrize("size,grid", [((40, 52), (4, 5)), ((33, 31), (3, 7)), ((10, 10), (1, 1))])
def test_node_positions_follow_the_contract(size, grid):
    H, W = size
    gy, gx = grid
    rows, cols = node_pixel_coordinates(size, grid)
    for i in range(gy):
        assert rows[i].item() == pytest.approx((i + 0.5) * H / gy - 0.5, abs=1e-12)
    for j in range(gx):
        assert cols[j].item() == pytest.approx((j + 0.5) * W / gx - 0.5, abs=1e-12)
    field = PSFField(aberrated(), size, PITCH, grid=grid, kernel_size=5, dtype=torch.float64)
    assert torch.allclose(field.node_rows, rows) and torch.allclose(field.node_cols, cols)
    # default axis at the image centre; sensor point = (col - axis_col, row - axis_row) * p
    assert field.axis == ((H - 1) / 2, (W - 1) / 2)
    expect_x = (cols[None, :] - (W - 1) / 2) * PITCH
    expect_y = (rows[:, None] - (H - 1) / 2) * PITCH
    assert torch.allclose(field.node_x, expect_x.expand(gy, gx), atol=1e-15)
    assert torch.allclose(field.node_y, expect_y.expand(gy, gx), atol=1e-15)


def test_custom_axis_moves_the_sensor_points():
    field = PSFField(aberrated(), (20, 30), PITCH, grid=(2, 3), kernel_size=5, axis=(0.0, 4.5))
    rows, cols = node_pixel_coordinates((20, 30), (2, 3))
    assert torch.allclose(field.node_x, ((cols - 4.5) * PITCH)[None, :].expand(2, 3))
    assert torch.allclose(field.node_y, (rows * PITCH)[:, None].expand(2, 3))
    assert field.symmetry_used == "none"  # the layout is not symmetric about this axis


# --------------------------------------------------------------------------- kernels
@pytest.mark.parametrize(
    "batch", [(), (3,), (2, 3), (2, 1)], ids=["scalar", "per-channel", "per-sample", "per-sample-1"]
)
def test_kernel_shapes_for_every_lens_batch(batch):
    n = math.prod(batch) if batch else 1
    R = torch.linspace(0.3, 0.5, n, dtype=torch.float64).reshape(batch) if batch else 0.4
    lens = CAMERA.replace(aperture_radius=R)
    field = PSFField(lens, (24, 30), PITCH, grid=(3, 4), kernel_size=9)
    assert field.kernels.shape == torch.Size(batch + (3, 4, 9, 9))
    assert field.kernels.dtype == torch.float32
    sums = field.kernels.sum((-1, -2))
    assert torch.allclose(sums, torch.ones_like(sums), atol=1e-5)
    # batched = each lens on its own (vectorised over the batch, not a loop)
    if batch:
        first, last = (0,) * len(batch), tuple(b - 1 for b in batch)
        for idx in (first, last):
            one = PSFField(lens.broadcast()[idx], (24, 30), PITCH, grid=(3, 4), kernel_size=9)
            assert torch.allclose(field.kernels[idx], one.kernels, atol=1e-6)


@pytest.mark.parametrize("model", ["gaussian", "skew_normal", "rays"])
@pytest.mark.parametrize("symmetry", ["auto", "none"])
def test_kernels_equal_direct_psf_kernel_at_the_nodes(model, symmetry):
    lens = aberrated(E=0.0)
    field = PSFField(lens, (30, 30), PITCH, grid=(3, 4), kernel_size=11, model=model,
                     dtype=torch.float64, symmetry=symmetry)
    direct = psf_kernel(lens, field.node_x, field.node_y, PITCH, 11, model=model, plane="sensor",
                        dtype=torch.float64)
    assert field.kernels.shape == direct.shape
    if model == "rays" and field.symmetry_used != "none":
        # mirrored traced kernels agree to the quadrature error (see test_symmetry_changes_nothing)
        assert torch.allclose(field.kernels, direct, rtol=0, atol=5e-3 * float(direct.max()))
    else:
        assert torch.allclose(field.kernels, direct, rtol=0, atol=1e-12)


def test_distortion_kernel_mode_keeps_the_shift_in_the_kernels():
    lens = aberrated(E=0.3)
    field = PSFField(lens, (30, 30), PITCH, grid=(3, 3), kernel_size=11, distortion="kernel",
                     dtype=torch.float64)
    direct = psf_kernel(lens, field.node_x, field.node_y, PITCH, 11, plane="sensor", dtype=torch.float64)
    assert torch.allclose(field.kernels, direct, atol=1e-12)
    assert field.warp(torch.ones(30, 30)) is not None


def test_distortion_warp_mode_renders_the_source_psf_about_the_node():
    """With warp, node q shows the PSF of the source s = D⁻¹(q), centred on q."""
    lens = aberrated(E=0.3)
    field = PSFField(lens, (30, 30), PITCH, grid=(3, 3), kernel_size=11, dtype=torch.float64)
    k = distortion_coefficient(lens, PITCH)
    qx, qy = field.node_x / PITCH, field.node_y / PITCH
    # D(s) = s (1 - k|s|^2): solve by bisection on the radius (independent of the Newton solver)
    rho = torch.sqrt(qx**2 + qy**2)
    lo, hi = rho.clone(), rho * 1.5 + 1.0
    for _ in range(200):
        mid = (lo + hi) / 2
        f = mid * (1 - k * mid**2) - rho
        lo, hi = torch.where(f < 0, mid, lo), torch.where(f < 0, hi, mid)
    scale = torch.where(rho > 0, lo / rho.clamp_min(1e-300), torch.ones_like(rho))
    sx, sy = qx * scale * PITCH, qy * scale * PITCH
    direct = psf_kernel(lens, sx, sy, PITCH, 11, center=(field.node_x, field.node_y), plane="sensor",
                        dtype=torch.float64)
    assert torch.allclose(field.kernels, direct, atol=1e-10)


def test_distortion_coefficient_is_the_models_centroid_shift():
    lens = aberrated(E=0.3)
    x = torch.tensor([0.0, 0.1, -0.2, 0.3], dtype=torch.float64)
    y = torch.tensor([0.0, 0.05, 0.2, -0.1], dtype=torch.float64)
    m1 = psf_moments(lens, x, y, plane="sensor")
    m0 = psf_moments(lens.replace(E=0.0), x, y, plane="sensor")
    k = distortion_coefficient(lens, PITCH)  # px^-2
    sx, sy = x / PITCH, y / PITCH
    r2 = sx**2 + sy**2
    assert torch.allclose((m1.mean_x - m0.mean_x) / PITCH, -k * r2 * sx, rtol=1e-12, atol=1e-14)
    assert torch.allclose((m1.mean_y - m0.mean_y) / PITCH, -k * r2 * sy, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------- symmetry
@pytest.mark.parametrize("model", ["gaussian", "skew_normal", "rays"])
@pytest.mark.parametrize("size,grid,kind", [
    ((32, 32), (4, 4), "mirror+transpose"),
    ((32, 32), (5, 5), "mirror+transpose"),
    ((30, 40), (3, 4), "mirror"),
    ((32, 32), (4, 5), "mirror"),
])
def test_symmetry_changes_nothing(model, size, grid, kind):
    lens = aberrated(E=0.3)
    kw = dict(grid=grid, kernel_size=13, model=model, dtype=torch.float64)
    sym = PSFField(lens, size, PITCH, symmetry="auto", **kw)
    full = PSFField(lens, size, PITCH, symmetry="none", **kw)
    assert sym.symmetry_used == kind and full.symmetry_used == "none"
    gy, gx = grid
    qy, qx = gy - gy // 2, gx - gx // 2
    expect = qy * (qy + 1) // 2 if kind == "mirror+transpose" else qy * qx
    assert sym.n_kernels_computed == expect and full.n_kernels_computed == gy * gx
    # exact up to float64 rounding of the kernels' own arithmetic, for every model: the ray
    # quadrature's node set is itself mirror (and, with n_angular a multiple of 4, transpose)
    # symmetric, so traced kernels at mirrored field points are exact mirror images too
    assert torch.allclose(sym.kernels, full.kernels, rtol=0, atol=1e-13)


def test_symmetry_off_for_even_kernels_and_off_axis():
    lens = aberrated()
    with pytest.warns(UserWarning, match="even"):
        assert PSFField(lens, (32, 32), PITCH, grid=4, kernel_size=12).symmetry_used == "none"
    assert PSFField(lens, (32, 32), PITCH, grid=4, kernel_size=11, axis=(10.0, 15.5)).symmetry_used == "none"
    assert PSFField(lens, (32, 32), PITCH, grid=4, kernel_size=11, axis=(15.5, 15.5)).symmetry_used != "none"


def test_symmetry_with_batched_lenses():
    R = torch.tensor([[0.3, 0.4, 0.5]], dtype=torch.float64).expand(2, 3).clone()
    R[1] *= 0.8
    lens = CAMERA.replace(aperture_radius=R)
    kw = dict(grid=(4, 4), kernel_size=9, dtype=torch.float64)
    a = PSFField(lens, (24, 24), PITCH, symmetry="auto", **kw)
    b = PSFField(lens, (24, 24), PITCH, symmetry="none", **kw)
    assert a.kernels.shape == (2, 3, 4, 4, 9, 9)
    assert torch.allclose(a.kernels, b.kernels, atol=1e-13)


# --------------------------------------------------------------------------- suggestion
def test_suggestion_for_a_field_that_does_not_vary():
    lens = defocus_only()
    s = suggest_field_settings(lens, (40, 50), PITCH)
    assert s.grid == (1, 1)
    # the defocus disk has radius a = |1 - Z2/Z1| |M| R; its variance per axis is a²/4
    a = float(((1 - lens.ratio) * lens.pupil_magnification * lens.aperture_radius).abs())
    sigma_px = math.sqrt((a / PITCH) ** 2 / 4 + 1 / 12)
    assert s.kernel_size == 2 * math.ceil(4 * sigma_px) + 1
    assert "1x1" in s.reason and "does not vary" in s.reason and str(s.kernel_size) in s.reason


def test_suggestion_grid_is_the_smallest_meeting_the_tolerance():
    lens = aberrated(E=0.3)
    size = (48, 64)
    for tol in (0.3, 0.1):
        s = suggest_field_settings(lens, size, PITCH, tolerance=tol)
        assert isinstance(s, FieldSettings)
        gy, gx = s.grid
        assert gx == max(1, round(gy * 64 / 48))
        assert s.interpolation_error <= tol
        axis = ((48 - 1) / 2, (64 - 1) / 2)
        err, _ = interpolation_error(lens, size, (gy, gx), axis, PITCH, "warp")
        assert float(err) == pytest.approx(s.interpolation_error)
        if gy > 1:  # one node fewer misses the tolerance
            g1 = (gy - 1, max(1, round((gy - 1) * 64 / 48)))
            err1, _ = interpolation_error(lens, size, g1, axis, PITCH, "warp")
            assert float(err1) > tol
    assert suggest_field_settings(lens, size, PITCH, tolerance=0.05).grid[0] >= \
        suggest_field_settings(lens, size, PITCH, tolerance=0.3).grid[0]


def test_suggested_kernel_holds_the_psf():
    lens = aberrated(E=0.3)
    s = suggest_field_settings(lens, (40, 40), PITCH, n_sigma=4.0)
    assert s.kernel_size % 2 == 1 and s.kernel_size >= 3
    assert s.kernel_extent_px <= s.kernel_size // 2 + 1e-9
    # a kernel twice as large around the worst (corner) pixel holds < 0.1 % outside the suggested box
    K, K2 = s.kernel_size, 2 * s.kernel_size + 1
    corner = torch.tensor(-19.5 * PITCH, dtype=torch.float64)
    big = psf_kernel(lens, corner, corner, PITCH, K2, plane="sensor", dtype=torch.float64)
    c, h = K2 // 2, K // 2
    inside = big[c - h : c + h + 1, c - h : c + h + 1].sum()
    assert float(inside) > 1 - 1e-3


def test_suggestion_says_what_is_given():
    s = suggest_field_settings(aberrated(), (40, 40), PITCH, grid=(2, 2), kernel_size=3)
    assert s.grid == (2, 2) and s.kernel_size == 3
    assert "given by the caller" in s.reason and "truncated" in s.reason


def test_rays_suggestion_covers_the_traced_spot():
    lens = aberrated()
    s = suggest_field_settings(lens, (30, 30), PITCH, model="rays")
    g = suggest_field_settings(lens, (30, 30), PITCH, model="gaussian")
    assert s.kernel_size >= g.kernel_size


def test_field_states_its_settings():
    field = PSFField(aberrated(E=0.3), (40, 48), PITCH)
    assert field.settings.grid == field.grid and field.settings.kernel_size == field.kernel_size
    text = field.explain()
    for word in (f"{field.grid[0]}x{field.grid[1]}", f"K={field.kernel_size}", "suggested", "gaussian",
                 "symmetry", "warp"):
        assert word in text
    given = PSFField(aberrated(), (40, 48), PITCH, grid=(2, 3), kernel_size=7)
    assert "given" in given.explain() and "identity" in given.explain()


# --------------------------------------------------------------------------- warp
def test_warp_is_the_identity_without_distortion():
    field = PSFField(aberrated(E=0.0), (20, 24), PITCH, grid=2, kernel_size=5)
    x = torch.rand(2, 3, 20, 24)
    assert field.warp(x) is x


def _blob(H, W, row, col, s=1.2):
    r = torch.arange(H, dtype=torch.float64)[:, None]
    c = torch.arange(W, dtype=torch.float64)[None, :]
    return torch.exp(-((r - row) ** 2 + (c - col) ** 2) / (2 * s * s))


def _centroid(img):
    r = torch.arange(img.shape[-2], dtype=img.dtype)[:, None]
    c = torch.arange(img.shape[-1], dtype=img.dtype)[None, :]
    m = img.sum()
    return float((img * r).sum() / m), float((img * c).sum() / m)


@pytest.mark.parametrize("E", [3.0, -3.0])
def test_warp_moves_a_point_by_the_models_distortion(E):
    H, W = 61, 81
    lens = aberrated(E=E)
    field = PSFField(lens, (H, W), PITCH, grid=2, kernel_size=5, dtype=torch.float64)
    axis_r, axis_c = (H - 1) / 2, (W - 1) / 2
    src = (axis_r + 22.0, axis_c - 31.0)
    y = field.warp(_blob(H, W, *src))
    # where the model puts the point: its centroid shift from psf_moments, E part only
    sx, sy = (src[1] - axis_c) * PITCH, (src[0] - axis_r) * PITCH
    m1 = psf_moments(lens, torch.tensor(sx), torch.tensor(sy), plane="sensor")
    m0 = psf_moments(lens.replace(E=0.0), torch.tensor(sx), torch.tensor(sy), plane="sensor")
    expect = (src[0] + float(m1.mean_y - m0.mean_y) / PITCH, src[1] + float(m1.mean_x - m0.mean_x) / PITCH)
    moved = math.hypot(expect[0] - src[0], expect[1] - src[1])
    assert moved > 1.0  # the test would see a missing warp
    got = _centroid(y)
    assert got[0] == pytest.approx(expect[0], abs=0.05) and got[1] == pytest.approx(expect[1], abs=0.05)
    # the remap keeps the point's light (the per-pixel model's kernels each sum to one), where
    # the area ratio alone would change it by 14 %; 1 % is the bilinear resampling of a 2-px blob
    wide = _blob(H, W, *src, s=2.0)
    assert float(field.warp(wide).sum()) == pytest.approx(float(wide.sum()), rel=1e-2)
    det = float(field._warp_grid(wide.device, wide.dtype)[1][int(src[0]), int(src[1])])
    assert abs(det - 1) > 0.1


def test_warp_then_blur_matches_the_per_pixel_model_with_distortion():
    """With strong distortion, warp + a fine field reproduces the per-pixel model in the interior."""
    H = W = 48
    lens = aberrated(E=3.0)
    # a smooth scene (the bilinear remap attenuates detail finer than a pixel, see docs/field.md)
    noise = torch.rand(1, 1, H + 12, W + 12, dtype=torch.float64, generator=make_generator(2))
    g = torch.exp(-torch.arange(-6, 7, dtype=torch.float64) ** 2 / 8)
    x = torch.nn.functional.conv2d(noise, (g[:, None] * g[None, :] / g.sum() ** 2)[None, None])
    ref = per_pixel_blur(lens, x, PITCH, 15, model="gaussian")
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))
    warped = PSFField(lens, (H, W), PITCH, grid=8, kernel_size=15, dtype=torch.float64).apply(x)
    err_warp = float((warped - ref)[inner].norm() / ref[inner].norm())
    no_flux = PSFField(lens, (H, W), PITCH, grid=8, kernel_size=15, dtype=torch.float64)
    no_flux._warp_grid(x.device, x.dtype)
    grid, flux = no_flux._warp_grid_cache[1]
    no_flux._warp_grid_cache = (no_flux._warp_grid_cache[0], (grid, torch.ones_like(flux)))
    err_no_flux = float((no_flux.apply(x) - ref)[inner].norm() / ref[inner].norm())
    assert err_warp < 5e-3 and err_warp < 0.5 * err_no_flux


def test_warp_per_channel_lenses():
    H, W = 61, 61
    lens = aberrated().replace(E=torch.tensor([0.0, 6.0, -6.0], dtype=torch.float64))
    field = PSFField(lens, (H, W), PITCH, grid=2, kernel_size=5, dtype=torch.float64)
    x = _blob(H, W, 52.0, 52.0).expand(2, 3, H, W)
    y = field.warp(x)
    assert y.shape == x.shape
    assert torch.allclose(y[:, 0], x[:, 0], atol=1e-12)  # E = 0 channel untouched
    c1, c2 = _centroid(y[0, 1]), _centroid(y[0, 2])
    assert c1[0] < 52.0 - 0.6 and c2[0] > 52.0 + 0.6  # barrel pulls in, pincushion pushes out


def test_apply_is_warp_then_blur():
    lens = aberrated(E=0.3)
    field = PSFField(lens, (24, 28), PITCH, grid=(2, 3), kernel_size=9, dtype=torch.float64)
    x = torch.rand(1, 2, 24, 28, dtype=torch.float64)
    op = field.operator(boundary="reflect")
    assert torch.allclose(field.apply(x, boundary="reflect"), op(field.warp(x, boundary="reflect")))


# --------------------------------------------------------------------------- reference
def test_per_pixel_blur_is_the_scatter_formula():
    lens = aberrated(E=0.3)
    H, W, K = 7, 9, 5
    x = torch.rand(2, 1, H, W, dtype=torch.float64)
    y = per_pixel_blur(lens, x, PITCH, K, model="gaussian", chunk_elements=100)
    expect = torch.zeros_like(x)
    for r in range(H):
        for c in range(W):
            px = torch.tensor((c - (W - 1) / 2) * PITCH, dtype=torch.float64)
            py = torch.tensor((r - (H - 1) / 2) * PITCH, dtype=torch.float64)
            h = psf_kernel(lens, px, py, PITCH, K, plane="sensor", dtype=torch.float64)
            for i in range(K):
                for j in range(K):
                    t = (r + i - K // 2, c + j - K // 2)
                    if 0 <= t[0] < H and 0 <= t[1] < W:
                        expect[:, :, t[0], t[1]] += h[i, j] * x[:, :, r, c]
    assert torch.allclose(y, expect, rtol=1e-12, atol=1e-14)


def test_constant_field_equals_the_per_pixel_reference():
    lens = defocus_only()
    x = torch.rand(1, 1, 20, 26, dtype=torch.float64)
    field = PSFField(lens, (20, 26), PITCH, grid=(1, 1), kernel_size=9, dtype=torch.float64)
    ref = per_pixel_blur(lens, x, PITCH, 9, model="gaussian")
    assert torch.allclose(field.apply(x), ref, rtol=0, atol=1e-12)


def test_finer_grids_approach_the_per_pixel_reference():
    lens = aberrated()
    H = W = 40
    x = torch.rand(1, 1, H, W, dtype=torch.float64, generator=make_generator(0))
    ref = per_pixel_blur(lens, x, PITCH, 15, model="gaussian")
    errs = []
    for g in (1, 3, 9):
        y = PSFField(lens, (H, W), PITCH, grid=g, kernel_size=15, dtype=torch.float64).apply(x)
        errs.append(float((y - ref).norm() / ref.norm()))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.2 * errs[0]


# --------------------------------------------------------------------------- gradients
def test_gradients_reach_the_lens_through_the_kernels():
    B = torch.tensor(-0.0397, dtype=torch.float64, requires_grad=True)
    lens = CAMERA.replace(B=B)
    field = PSFField(lens, (16, 16), PITCH, grid=2, kernel_size=7, dtype=torch.float64)
    w = torch.rand(field.kernels.shape, dtype=torch.float64, generator=make_generator(1))
    (field.kernels * w).sum().backward()
    assert B.grad is not None and torch.isfinite(B.grad) and B.grad != 0


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs,err,needle", [
    (dict(lens="lens"), TypeError, "lens"),
    (dict(image_size=(0, 10)), ValueError, "image_size"),
    (dict(image_size="big"), TypeError, "image_size"),
    (dict(pixel_pitch=0.0), ValueError, "pixel_pitch"),
    (dict(pixel_pitch=float("nan")), ValueError, "pixel_pitch"),
    (dict(grid=(40, 2)), ValueError, "grid"),
    (dict(grid=0), ValueError, "grid"),
    (dict(kernel_size=0), ValueError, "kernel_size"),
    (dict(kernel_size=3.5), TypeError, "kernel_size"),
    (dict(model="airy"), ValueError, "model"),
    (dict(distortion="none"), ValueError, "distortion"),
    (dict(symmetry="rotation"), ValueError, "symmetry"),
    (dict(axis=(1.0,)), TypeError, "axis"),
    (dict(axis=(1.0, float("inf"))), ValueError, "axis"),
    (dict(dtype=torch.int32), TypeError, "dtype"),
    (dict(center=(0.0, 0.0)), TypeError, "psf_kwargs"),
    (dict(plane="focused"), TypeError, "psf_kwargs"),
])
def test_validation_errors_name_the_parameter(kwargs, err, needle):
    args = dict(lens=aberrated(), image_size=(20, 20), pixel_pitch=PITCH, grid=2, kernel_size=5)
    args.update(kwargs)
    with pytest.raises(err, match=needle):
        PSFField(**args)


def test_too_much_distortion_for_a_warp():
    lens = aberrated(E=30.0)
    with pytest.raises(ValueError, match="distortion"):
        PSFField(lens, (40, 40), PITCH, grid=2, kernel_size=5)
    PSFField(lens, (40, 40), PITCH, grid=2, kernel_size=5, distortion="kernel")  # allowed there


def test_apply_checks_the_image_size():
    field = PSFField(aberrated(), (20, 20), PITCH, grid=2, kernel_size=5)
    with pytest.raises(ValueError, match="image_size"):
        field.apply(torch.rand(1, 1, 20, 21))
    with pytest.raises(TypeError, match="x"):
        field.apply(torch.ones(20, 20, dtype=torch.int64))


# --------------------------------------------------------------------------- device
@pytest.mark.gpu
def test_field_on_device_matches_cpu(accelerator):
    lens = aberrated(E=3.0).to("cpu")  # the CPU reference, whatever the default device
    kw = dict(grid=(3, 4), kernel_size=9, dtype=torch.float64)
    cpu = PSFField(lens, (24, 32), PITCH, device="cpu", **kw)
    dev = PSFField(lens, (24, 32), PITCH, device=accelerator, **kw)
    assert dev.kernels.device.type == accelerator.type
    assert torch.allclose(dev.kernels.cpu(), cpu.kernels, atol=1e-12)
    x = torch.rand(2, 3, 24, 32, dtype=torch.float64, generator=torch.Generator(device="cpu").manual_seed(0),
                   device="cpu")
    assert torch.allclose(dev.apply(x.to(accelerator)).cpu(), cpu.apply(x), atol=1e-10)


# --------------------------------------------------------------------------- one criterion, batched
def test_batched_settings_are_the_worst_case_of_the_single_lenses():
    lenses = [aberrated(E=0.0), defocus_only(), aberrated(E=0.3).replace(z2=CAMERA.z2 * 1.01)]
    batch = Lens.stack([lens.broadcast() for lens in lenses])
    size = (36, 48)
    single = [suggest_field_settings(lens, size, PITCH) for lens in lenses]
    both = suggest_field_settings(batch, size, PITCH)
    assert both.grid[0] == max(s.grid[0] for s in single)
    assert both.kernel_size == max(s.kernel_size for s in single)
    per = both.per_lens
    assert per is not None and per.kernel_size.tolist() == [s.kernel_size for s in single]
    for i, s in enumerate(single):
        err, _ = interpolation_error(lenses[i], size, both.grid, ((size[0] - 1) / 2, (size[1] - 1) / 2), PITCH)
        assert float(per.interpolation_error[i]) == pytest.approx(float(err), rel=1e-12)
        assert float(per.kernel_extent_px[i]) == pytest.approx(s.kernel_extent_px, rel=1e-12)


def test_identity_lenses_leave_the_batch_settings():
    sharp = defocus_only().replace(z2=CAMERA.z1)  # in focus, no aberration: a point (reach 0 px)
    blurred = aberrated()
    batch = Lens.stack([sharp.broadcast(), blurred.broadcast()])
    s = suggest_field_settings(batch, (36, 48), PITCH, identity_radius=1.0)
    assert s.per_lens is not None and s.per_lens.identity.tolist() == [True, False]
    alone = suggest_field_settings(blurred, (36, 48), PITCH)
    assert (s.grid, s.kernel_size) == (alone.grid, alone.kernel_size)
    assert "identity radius" in s.reason
