"""Depth-aware blur: layers, occlusion compositing, adjoint, skip-work rules, bad input."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F_nn

import svblur
from conftest import make_generator
from svblur.depth import DepthBlur, ThickLens, depth_blur
from svblur.depth.composite import CompositeLayer, composite_forward, push_pull, push_pull_adjoint
from svblur.depth.layers import layer_coverage, layer_position
from svblur.optics import Lens, psf_moments

F_MM = 5.0  # focal length of the pure-defocus test lens
PITCH = 0.004


def defocus_lens(aperture_radius: float = 0.5, ref_distance: float = 1000.0) -> ThickLens:
    """An aberration-free thin lens (s' = 0, M = 1): its PSF is pure defocus and field-invariant."""
    z = F_MM * ref_distance / (ref_distance - F_MM)
    return ThickLens(Lens(aperture_radius=aperture_radius, z1=z, z2=z), F_MM, ref_distance)


def defocus_rms_px(optics: ThickLens, focus: float, d: float) -> float:
    """RMS radius of the pure-defocus PSF: |1 − Z2/Z1(d)|·|M|R/√2 (uniform disk of radius |t||M|R), px."""
    z2 = float(optics.z1_at(focus))
    t = 1.0 - z2 / float(optics.z1_at(d))
    return abs(t) * float(optics.lens.aperture_radius) / math.sqrt(2.0) / PITCH


def two_plane_depth(H: int, W: int, d_bg: float, d_fg: float, box: tuple[int, int, int, int]) -> torch.Tensor:
    depth = torch.full((1, 1, H, W), d_bg, dtype=torch.float64)
    r0, r1, c0, c1 = box
    depth[..., r0:r1, c0:c1] = d_fg
    return depth


def on_grid(module: DepthBlur, probe_depth: torch.Tensor, k: int) -> float:
    """The object distance of grid layer ``k`` of the plan the module makes for ``probe_depth``."""
    plan = module.operator(probe_depth).plans[0]
    assert plan.step is not None
    u = plan.focus_disparity + k * plan.step
    assert u > 0
    return 1.0 / u


# ------------------------------------------------------------------------------------ focus
def test_thick_lens_focus_follows_the_lens_law():
    cam = ThickLens.preset("single_lens_camera")
    preset = svblur.presets.single_lens_camera()
    assert float(cam.lens.z1) == pytest.approx(float(preset.z1), rel=1e-12)  # built at the table's 10 m
    # 1/d + 1/Z_foc = 1/f, Z1 = Z_foc − s'
    d = 500.0
    z_foc = 1.0 / (1.0 / cam.focal_length - 1.0 / d)
    assert float(cam.z1_at(d)) == pytest.approx(z_foc - cam.exit_pupil_offset, rel=1e-12)
    focused = cam.focus(d)
    assert float(focused.lens.z2) == pytest.approx(float(cam.z1_at(d)), rel=1e-12)
    lens = focused.lens_at(d)
    assert float(lens.z1) == pytest.approx(float(lens.z2), rel=1e-12)  # in focus: t = 0
    assert float(cam.z1_at(math.inf)) == pytest.approx(cam.focal_length - cam.exit_pupil_offset, rel=1e-12)


def test_prescription_moves_its_object_plane_and_keeps_the_sensor():
    pres = svblur.presets.cooke_triplet()
    H, W, pitch, focus = 24, 32, 0.03, 3000.0
    m = DepthBlur(pres, (H, W), pitch, focus, model="gaussian", dtype=torch.float64)  # third order: lens_at(d)
    depth = torch.full((1, 1, H, W), 800.0, dtype=torch.float64)
    scene = m.operator(depth).parts[0][1]
    focused = pres.replace(object_distance=focus).refocus(0.0)
    assert float(focused.paraxial().image_z) == pytest.approx(float(focused.paraxial().sensor_z), abs=1e-9)
    field = scene.fields[0]
    assert field is not None
    lens = field.lens
    expected = focused.replace(object_distance=800.0).to_lens()
    for name in ("z1", "z2", "B", "F", "aperture_radius"):
        assert float(getattr(lens, name)) == pytest.approx(float(getattr(expected, name)), rel=1e-12), name
    assert float(lens.z2) == pytest.approx(float(focused.to_lens().z2), rel=1e-12)  # the sensor stays
    assert float(lens.z1) > float(lens.z2)  # a nearer object focuses behind the sensor
    with pytest.raises(ValueError, match="focus_distance"):
        DepthBlur(pres, (H, W), pitch, 0.5 * float(pres.paraxial().ffd))
    # a two-plane scene through the real lens: varying fields, exact adjoint; its distortion moves
    # the corners by far less than 0.1 px, so the scene is not remapped (no work)
    depth[..., :, 16:] = 5000.0
    op = m.operator(depth)
    full = svblur.PSFField(focused.to_lens(), (H, W), pitch, grid=(1, 1), kernel_size=3)
    assert full.max_distortion * math.hypot((H - 1) / 2, (W - 1) / 2) < 0.1
    assert op.n_layers >= 2 and op.parts[0][1].warp_field is None
    assert svblur.adjoint_test(op, (1, 1, H, W), generator=make_generator(1)) < 1e-12
    text = op.explain()
    assert "layer(s)" in text and "mm" in text and "grid" in text


# ------------------------------------------------------------------------------------ layers
def test_uniform_depth_equals_the_single_layer_field():
    cam = ThickLens.preset("single_lens_camera")
    d = 350.0
    for (H, W), warped in (((60, 80), True), ((40, 56), False)):
        p = 336 * 1.4e-3 / W
        x = torch.rand(2, 3, H, W, dtype=torch.float64, generator=make_generator(0))
        m = DepthBlur(cam, (H, W), p, 1000.0, dtype=torch.float64)
        op = m.operator(torch.full((1, 1, H, W), d, dtype=torch.float64))
        assert op.n_layers == 1 and op.n_operators == 1 and m.fields_built == 1
        field = svblur.PSFField(cam.focus(1000.0).lens_at(d), (H, W), p, dtype=torch.float64)
        shift = field.max_distortion * math.hypot((H - 1) / 2, (W - 1) / 2)  # px at the corners
        assert (shift >= 0.1) == warped and (op.parts[0][1].warp_field is not None) == warped
        # warp (distortion) then blur; a remap of less than 0.1 px is skipped: the blur alone
        ref = field.apply(x) if warped else field.operator()(x)
        assert torch.allclose(op(x), ref, rtol=0, atol=1e-12)


def test_focal_plane_gets_the_in_focus_psf():
    cam = ThickLens.preset("single_lens_camera")
    H, W, p, focus = 32, 48, 6 * 1.4e-3, 800.0
    m = DepthBlur(cam, (H, W), p, focus, dtype=torch.float64)
    op = m.operator(torch.full((H, W), focus, dtype=torch.float64))
    scene = op.parts[0][1]
    assert scene.plan.disparities == (1.0 / focus,)
    field = scene.fields[0]
    assert field is not None
    lens = field.lens
    assert float(lens.z1) == pytest.approx(float(lens.z2), rel=1e-12)
    in_focus = svblur.PSFField(cam.lens.replace(z1=lens.z2, z2=lens.z2), (H, W), p, dtype=torch.float64)
    assert torch.allclose(field.kernels, in_focus.kernels, rtol=0, atol=1e-12)
    # pure defocus at the focal plane: a point PSF, below a pixel -> no work at all
    dl = defocus_lens()
    m0 = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, dtype=torch.float64)
    x = torch.rand(1, 1, H, W, dtype=torch.float64)
    op0 = m0.operator(torch.full((H, W), focus, dtype=torch.float64))
    assert op0.n_operators == 0 and m0.fields_built == 0
    assert torch.equal(op0(x), x)


def test_layer_count_grows_with_aperture_and_depth_range():
    H, W, focus, tol = 24, 24, 1000.0, 0.25

    def count(radius: float, near: float) -> tuple[int, float]:
        dl = defocus_lens(radius)
        ramp = 1.0 / torch.linspace(1.0 / focus, 1.0 / near, W, dtype=torch.float64).expand(1, 1, H, W)
        m = DepthBlur(dl, (H, W), PITCH, focus, tolerance=tol, variance_floor=0.0)
        plan = m.operator(ramp).plans[0]
        # adjacent occupied layers differ by less than the tolerance (RMS radius, closed form)
        rho = [defocus_rms_px(dl, focus, d) for d in plan.depths()]
        assert all(abs(a - b) < tol for a, b in zip(rho, rho[1:], strict=False))
        assert plan.indices == tuple(range(plan.indices[0], plan.indices[-1] + 1))
        return plan.n_layers, defocus_rms_px(dl, focus, near)

    n1, span1 = count(0.5, 500.0)
    n2, span2 = count(1.0, 500.0)
    n3, span3 = count(0.5, 250.0)
    for n, span in ((n1, span1), (n2, span2), (n3, span3)):
        # the span needs at least span/tol steps, and the step is within 2 % + the slope variation of it
        assert math.ceil(span / tol) + 1 <= n <= math.ceil(1.25 * span / tol) + 2
    assert n2 > n1 and n3 > n1


def test_max_layers_caps_the_grid_and_says_so():
    dl = defocus_lens(1.0)
    H, W, focus = 16, 24, 1000.0
    ramp = 1.0 / torch.linspace(1.0 / focus, 1.0 / 200.0, W, dtype=torch.float64).expand(1, 1, H, W)
    plan = DepthBlur(dl, (H, W), PITCH, focus, max_layers=4, variance_floor=0.0).operator(ramp).plans[0]
    assert plan.n_layers <= 5 and "capped at max_layers=4" in plan.reason


def test_flat_scene_is_one_layer_one_operator():
    dl = defocus_lens()
    H, W = 24, 32
    m = DepthBlur(dl, (H, W), PITCH, 1000.0, variance_floor=0.0, dtype=torch.float64)
    op = m.operator(torch.full((H, W), 600.0, dtype=torch.float64))
    x = torch.rand(1, 1, H, W, dtype=torch.float64)
    op(x)
    assert op.n_layers == 1 and op.n_operators == 1 and op.operator_calls == 1 and m.fields_built == 1


def test_scene_within_depth_of_field_costs_the_in_focus_field():
    dl = defocus_lens()
    H, W, focus = 24, 32, 1000.0
    # depths whose defocus stays below the tolerance around the focal plane
    u = torch.linspace(1 / focus - 2e-6, 1 / focus + 2e-6, W, dtype=torch.float64).expand(1, 1, H, W)
    assert defocus_rms_px(dl, focus, float(1 / u.min())) < 0.1
    m = DepthBlur(dl, (H, W), PITCH, focus, dtype=torch.float64)  # default diffraction floor: a real blur
    op = m.operator(1.0 / u)
    assert op.plans[0].disparities == (1 / focus,) and op.n_operators == 1
    m0 = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, dtype=torch.float64)  # point PSF: no work
    assert m0.operator(1.0 / u).n_operators == 0


def test_unoccupied_layers_cost_nothing():
    dl = defocus_lens()
    H, W, focus = 24, 32, 1000.0
    m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, hidden="none", dtype=torch.float64)
    probe = two_plane_depth(H, W, 2000.0, 400.0, (6, 18, 8, 24))
    d_bg, d_fg = on_grid(m, probe, -1), on_grid(m, probe, 4)
    fresh = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, hidden="none", dtype=torch.float64)
    op = fresh.operator(two_plane_depth(H, W, d_bg, d_fg, (6, 18, 8, 24)))
    assert op.plans[0].indices == (-1, 4)  # layers 0..3 lie between the planes and are never built
    assert fresh.fields_built == 2


def test_soft_coverage_partitions_each_pixel():
    tau = torch.linspace(-2.0, 3.0, 101, dtype=torch.float64)
    shares = torch.stack([layer_coverage(tau, k, torch.float64)[1] for k in range(-3, 5)]).sum(0)
    assert torch.allclose(shares, torch.ones_like(tau), atol=1e-15)
    # with identity blurs the layered model returns the image exactly (no steps, no loss)
    x = torch.rand(1, 2, 1, 101, dtype=torch.float64)
    t4 = tau.view(1, 1, 1, -1)

    def layer(i: int) -> CompositeLayer:
        a, s, h = layer_coverage(t4, i - 2, torch.float64)
        return CompositeLayer(None, a, s, h)

    y = composite_forward(x, 6, layer, [0] * 6, "none")
    assert torch.allclose(y, x, atol=1e-14)


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_more_layers_converge_to_the_per_pixel_depth_reference():
    """On a smooth ramp the layered model converges to the per-pixel scatter: every pixel spreads
    with its own depth's PSF (soft coverage ramps linearly inside a layer, and a symmetric blur
    keeps a linear ramp, so a slanted surface does not occlude itself)."""
    dl = defocus_lens(0.6)
    H, W, focus = 24, 48, 1000.0
    u = torch.linspace(1 / 2000.0, 1 / 300.0, W, dtype=torch.float64).expand(1, 1, H, W).contiguous()
    depth = 1.0 / u
    x = torch.rand(1, 1, H, W, dtype=torch.float64, generator=make_generator(3))
    zf = dl.focus(focus)
    ref = torch.zeros_like(x)
    for c in range(W):  # each column is one depth: its pixels spread with that depth's PSF
        f = svblur.PSFField(zf.lens_at(float(depth[0, 0, 0, c])), (H, W), PITCH, variance_floor=0.0,
                            dtype=torch.float64)
        mask = torch.zeros_like(x)
        mask[..., c] = 1.0
        ref += f.operator()(mask * x)
    errors = []
    for tol in (1.0, 0.5, 0.25):
        m = DepthBlur(dl, (H, W), PITCH, focus, tolerance=tol, variance_floor=0.0, hidden="none",
                      dtype=torch.float64)
        y = m(x, depth)
        errors.append(float((y - ref).pow(2).mean().sqrt() / ref.pow(2).mean().sqrt()))
    assert all(b < 0.6 * a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 0.05, errors


# ------------------------------------------------------------------------------------ occlusion
def _plain_conv(v: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Scatter with one kernel, zero boundary: y[t] = Σ_s k[t − s] v[s] (conv2d is a correlation)."""
    K = kernel.shape[-1]
    return F_nn.conv2d(v, kernel.flip(-1, -2)[None, None], padding=K // 2)


def _two_plane_setup(hidden: str):
    dl = defocus_lens(0.8)
    H, W, focus = 40, 48, 1000.0
    m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, hidden=hidden, dtype=torch.float64)
    box = (10, 30, 12, 36)
    probe = two_plane_depth(H, W, 1500.0, 500.0, box)
    d_bg, d_fg = on_grid(m, probe, -2), on_grid(m, probe, 5)
    depth = two_plane_depth(H, W, d_bg, d_fg, box)
    op = m.operator(depth)
    assert op.plans[0].indices == (-2, 5)
    scene = op.parts[0][1]
    fields = [f for f in scene.fields if f is not None]
    assert len(fields) == 2
    k_bg, k_fg = (f.kernels.reshape(-1, f.kernel_size, f.kernel_size)[0] for f in fields)
    fg = (depth == d_fg).to(torch.float64)
    return m, op, depth, fg, k_bg, k_fg, box


def test_two_planes_equal_the_layered_formula_with_plain_convolutions():
    m, op, depth, fg, k_bg, k_fg, _ = _two_plane_setup("none")
    H, W = depth.shape[-2:]
    x = torch.rand(1, 3, H, W, dtype=torch.float64, generator=make_generator(1))
    a_bg, a_fg = 1.0 - fg, fg
    kb, kf = k_bg.expand(1, 1, -1, -1)[0, 0], k_fg
    ref = torch.cat([_plain_conv(a_bg * x[:, c : c + 1], kb) for c in range(3)], 1) * (1 - _plain_conv(a_fg, kf)) \
        + torch.cat([_plain_conv(a_fg * x[:, c : c + 1], kf) for c in range(3)], 1)
    assert float((op(x) - ref).abs().max()) < 1e-5


def test_no_background_leaks_through_an_opaque_foreground():
    for hidden in ("none", "inpaint"):
        m, op, depth, fg, k_bg, k_fg, (r0, r1, c0, c1) = _two_plane_setup(hidden)
        x = 1.0 - fg  # bright background, black foreground
        y = op(x)
        reach = k_fg.shape[-1] // 2  # the foreground's blurred coverage is 1 this far inside its edge
        interior = y[..., r0 + reach : r1 - reach, c0 + reach : c1 - reach]
        assert interior.numel() > 0
        assert float(interior.abs().max()) < 1e-12, hidden


def test_foreground_blur_spreads_over_the_background_at_its_edge():
    m, op, depth, fg, k_bg, k_fg, (r0, r1, c0, c1) = _two_plane_setup("inpaint")
    y = op(fg)  # bright foreground on a black background
    reach = k_fg.shape[-1] // 2
    outside = y[..., (r0 + r1) // 2, c0 - reach : c0]  # background pixels left of the edge, one row
    assert float(outside.max()) > 0.05
    # exactly the foreground's own blurred light there (the background is black)
    expected = _plain_conv(fg, k_fg)[..., (r0 + r1) // 2, c0 - reach : c0]
    assert torch.allclose(outside, expected, atol=1e-12)


def test_inpainting_removes_the_dark_halo():
    """A sharp uniform background behind a blurred foreground stays uniform at the edge with inpainting."""
    dl = defocus_lens(0.8)
    H, W, focus = 40, 48, 1500.0
    box = (10, 30, 12, 36)
    out = {}
    for hidden in ("none", "inpaint"):
        m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, hidden=hidden, dtype=torch.float64)
        depth = two_plane_depth(H, W, focus, on_grid(m, two_plane_depth(H, W, focus, 500.0, box), 5), box)
        fg = (depth < focus).to(torch.float64)
        x = 0.5 * fg + (1 - fg)  # foreground 0.5, background 1
        out[hidden] = m(x, depth)
    r = (box[0] + box[1]) // 2
    # just inside the foreground's edge the transmission is ~1/2: without hidden content the
    # background behind is black and the edge dips below both plane values
    assert float(out["none"][0, 0, r, box[2] : box[2] + 3].min()) < 0.5 - 0.05
    assert float(out["inpaint"][0, 0, r, box[2] - 2 : box[2] + 3].min()) > 0.5 - 1e-9


def test_inpainting_keeps_a_blurred_background_uniform_next_to_a_sharp_foreground():
    """Pixels just outside a sharp occluder see, across the aperture, background behind it."""
    dl = defocus_lens(0.8)
    H, W, focus = 40, 56, 500.0
    box = (10, 30, 20, 40)
    out = {}
    for hidden in ("none", "inpaint"):
        m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, hidden=hidden, dtype=torch.float64)
        d_bg = on_grid(m, two_plane_depth(H, W, 1500.0, focus, box), -4)
        depth = two_plane_depth(H, W, d_bg, focus, box)
        fg = (depth == focus).to(torch.float64)
        op = m.operator(depth)
        assert op.parts[0][1].blurs[-1] is None  # the in-focus foreground costs nothing
        out[hidden] = op(0.5 * fg + (1 - fg))
    r = (box[0] + box[1]) // 2
    left = slice(box[2] - 4, box[2])  # background pixels next to the foreground's left edge
    assert float(out["none"][0, 0, r, left].min()) < 0.9
    assert torch.allclose(out["inpaint"][0, 0, r, left], torch.ones(4, dtype=torch.float64), atol=1e-9)


# ------------------------------------------------------------------------------------ linear algebra
def test_adjoint_identity_float64():
    # distortion, coma: the warp and varying fields; twice the aperture for several layers
    cam = ThickLens.preset("single_lens_camera").with_aperture(2.0)
    H, W = 28, 36
    p = 640 * 1.4e-3 / W  # the preset's whole sensor: 0.2 px of distortion at the corners
    depth = 1.0 / torch.linspace(1 / 2000.0, 1 / 60.0, W, dtype=torch.float64).expand(1, 1, H, W).clone()
    depth[..., 8:20, 10:22] = 40.0
    m = DepthBlur(cam, (H, W), p, 800.0, dtype=torch.float64)
    op = m.operator(depth)
    assert op.n_layers >= 3
    assert op.parts[0][1].warp_field is not None
    err = svblur.adjoint_test(op, (1, 2, H, W), generator=make_generator(0))
    assert err < 1e-12


def test_push_pull_adjoint_is_its_transpose_and_keeps_known_pixels():
    g = make_generator(2)
    known = (torch.rand(1, 1, 19, 23, generator=g) > 0.6).to(torch.float64)
    for levels in (1, 3, 5):
        a = torch.randn(1, 2, 19, 23, dtype=torch.float64, generator=g) * known
        b = torch.randn(1, 2, 19, 23, dtype=torch.float64, generator=g)
        lhs = (push_pull(a, known, levels) * b).sum()
        rhs = (a * push_pull_adjoint(b, known, levels)).sum()
        assert abs(float(lhs - rhs)) < 1e-12 * float(a.norm() * b.norm())
        # known pixels keep their value; a constant is filled with itself
        assert torch.allclose(push_pull(a, known, levels) * known, a, atol=1e-14)
        assert torch.allclose(push_pull(0.7 * known, known, levels), torch.full_like(known, 0.7), atol=1e-12)


def test_windowed_fill_equals_the_whole_image_formula():
    """The hidden-content terms computed on their window equal e ⊙ P(α ⊙ x), e ⊙ P(α) over the image,
    e the hidden pixels within the radius of the layer's support."""
    from svblur.depth.composite import _content, _coverage, _layer_fill, fill_levels

    H, W = 80, 100
    tau = torch.zeros(1, 1, H, W, dtype=torch.float64)
    tau[..., 30:52, 40:70] = 2.0  # a nearer plate hides layer 0 there
    tau[..., 62:, :] = 0.4  # a soft band
    a, s_, h = layer_coverage(tau, 0, torch.float64)
    layer = CompositeLayer(None, a, s_, h)
    x = torch.rand(2, 3, H, W, dtype=torch.float64, generator=make_generator(4))
    for radius in (2, 3, 6):
        L = fill_levels(radius)
        fill = _layer_fill(layer, radius, "inpaint")
        assert fill is not None and fill.outer != (slice(0, H), slice(0, W))  # a real window
        e = h * F_nn.max_pool2d((s_ > 0).to(torch.float64), 2 * radius + 1, stride=1, padding=radius)
        expected = a * x + e * push_pull(a * x, 1 - h, L)
        assert torch.allclose(_content(x, layer, fill), expected, rtol=0, atol=1e-12)
        assert torch.allclose(_coverage(layer, fill), a + e * push_pull(a, 1 - h, L), rtol=0, atol=1e-12)


def fill_errors(truth: torch.Tensor, known: torch.Tensor, radius: int) -> dict[str, tuple[float, float]]:
    """RMS error against the true hidden background of the pull-push fill and of the former
    Gaussian normalised convolution (σ = r/2), in the hidden bands within r/4 and r of the edge."""
    from svblur.depth.composite import fill_levels

    pp = push_pull(truth * known, known, fill_levels(radius))
    sigma, reach = radius / 2, 3 * radius
    g = torch.exp(-0.5 * (torch.arange(-reach, reach + 1, dtype=truth.dtype) / sigma) ** 2)
    g2 = (g[:, None] * g[None, :] / g.sum() ** 2)[None, None]
    nc = F_nn.conv2d(truth * known, g2, padding=reach) / F_nn.conv2d(known, g2, padding=reach).clamp_min(1e-3)
    out = {}
    for name, depth in (("r/4", radius // 4), ("r", radius)):
        band = (1 - known).bool() & (F_nn.max_pool2d(known, 2 * depth + 1, stride=1, padding=depth) > 0)
        out[name] = (float((pp - truth)[band].pow(2).mean().sqrt()), float((nc - truth)[band].pow(2).mean().sqrt()))
    return out


@pytest.mark.slow  # 0.7 s per background: in the slow tier to keep the fast one under 60 s
@pytest.mark.parametrize("background", ["texture", "photo"])
def test_fill_continues_a_textured_background_better_than_a_normalised_convolution(background):
    """Behind a plate, the pull-push fill is nearer the true hidden background than the former
    normalised convolution, most of all near the edge (where hidden content shows most)."""
    import numpy as np
    from skimage import data

    H, W, r = 96, 96, 12
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    texture = (0.5 + 0.2 * torch.sin(xx / 5) * torch.cos(yy / 7) + 0.15 * torch.sin((xx + 2 * yy) / 11))[None, None]
    photo = torch.from_numpy(data.camera()[::4, ::4][:H, :W].astype(np.float64) / 255)[None, None]
    known = torch.ones(1, 1, H, W, dtype=torch.float64)
    known[..., 30:70, 28:64] = 0.0  # the plate
    truth = texture if background == "texture" else photo
    err = fill_errors(truth, known, r)
    assert err["r/4"][0] < 0.8 * err["r/4"][1], err
    assert err["r"][0] < err["r"][1], err


def test_a_plane_between_two_layers_is_extended_once():
    """A background between two grid layers (split by soft coverage) behind a sharp plate: both
    of its layers are extended, and premultiplied, they compose to the plane again (no glow)."""
    dl = defocus_lens(0.8)
    H, W, focus = 40, 56, 500.0
    box = (10, 30, 20, 40)
    m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, dtype=torch.float64)
    d0, d1 = on_grid(m, two_plane_depth(H, W, 1500.0, focus, box), -4), on_grid(
        m, two_plane_depth(H, W, 1500.0, focus, box), -3)
    d_bg = 2.0 / (1.0 / d0 + 1.0 / d1)  # half-way in disparity
    depth = two_plane_depth(H, W, d_bg, focus, box)
    op = m.operator(depth)
    assert op.plans[0].indices == (-4, -3, 0)
    fg = (depth == focus).to(torch.float64)
    y = op(0.5 * fg + (1 - fg))
    r = (box[0] + box[1]) // 2
    assert torch.allclose(y[0, 0, r, box[2] - 4 : box[2]], torch.ones(4, dtype=torch.float64), atol=1e-9)


def test_cropped_invariant_blur_equals_the_whole_image_blur():
    """An invariant layer blur runs on its content's box: the same result, and the same adjoint."""
    dl = defocus_lens(0.8)
    H, W, focus = 40, 64, 1000.0
    depth = torch.full((1, 1, H, W), 3000.0, dtype=torch.float64)
    depth[..., 8:30, 6:26] = 450.0
    x = torch.rand(1, 2, H, W, dtype=torch.float64, generator=make_generator(7))
    outs = []
    for boundary in ("zero", "replicate"):  # only the zero boundary allows crops
        m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, boundary=boundary, dtype=torch.float64)
        op = m.operator(depth)
        locals_ = [b.local is not None for b in op.parts[0][1].blurs if b is not None]
        assert len(locals_) >= 2 and all(locals_) == (boundary == "zero")
        outs.append(op(x))
        assert svblur.adjoint_test(op, (1, 2, H, W), generator=make_generator(2)) < 1e-12
    # reference: the same layers, blurred over the whole image (no crop)
    m = DepthBlur(dl, (H, W), PITCH, focus, variance_floor=0.0, dtype=torch.float64)
    op = m.operator(depth)
    for b in op.parts[0][1].blurs:
        if b is not None:
            b.local = None
    far = depth == 3000.0
    assert torch.allclose(outs[0], op(x), rtol=0, atol=1e-12)
    inner = ~F_nn.max_pool2d((~far).to(torch.float64), 31, stride=1, padding=15).bool()  # far from the plate
    inner[..., :12, :] = False  # and from the zero/replicate image borders
    inner[..., -12:, :] = False
    inner[..., :, :12] = False
    inner[..., :, -12:] = False
    assert torch.allclose(outs[0][inner.expand_as(outs[0])], outs[1][inner.expand_as(outs[1])], atol=1e-12)


def test_field_varying_blur_over_the_nodes_that_reach_a_box_is_exact():
    """A field-varying layer blur of content vanishing outside a box, computed over the nodes whose
    windows meet the box only: the whole-image forward everywhere, and the adjoint on the box."""
    from svblur.operator.box import box_apply

    g = make_generator(8)
    H, W, box = 48, 64, (10, 30, 20, 41)
    kernels = torch.rand(5, 7, 9, 9, dtype=torch.float64, generator=g)
    kernels /= kernels.sum((-1, -2), keepdim=True)
    inside = torch.zeros(1, 1, H, W, dtype=torch.float64)
    inside[..., box[0] : box[1], box[2] : box[3]] = 1.0
    v = torch.rand(2, 3, H, W, dtype=torch.float64, generator=g) * inside
    for method in ("fft", "direct"):
        for tiling in ("interval", "node"):
            op = svblur.SpatiallyVaryingBlur(kernels, method=method, tiling=tiling)
            fwd, adj = box_apply(op, v, box), box_apply(op, v, box, adjoint=True)
            assert fwd is not None and adj is not None, (method, tiling)
            assert torch.allclose(fwd, op(v), rtol=0, atol=1e-13), (method, tiling)
            assert torch.allclose(adj, op.adjoint(v) * inside, rtol=0, atol=1e-13), (method, tiling)
    # what it does not handle goes to the whole operator
    assert box_apply(svblur.SpatiallyVaryingBlur(kernels, boundary="reflect"), v, box) is None
    # in a depth blur: used for every field-varying layer of a two-plane scene, the same result
    # (a 24x32 readout of the same sensor: kernels of 15-19 px on 7x9-9x12 node grids, a quarter
    # of the pixels of 48x64 and the same structure: three field-varying layers, each boxed)
    H, W, box = 24, 32, (5, 15, 10, 20)
    inside = torch.zeros(1, 1, H, W, dtype=torch.float64)
    inside[..., box[0] : box[1], box[2] : box[3]] = 1.0
    cam = ThickLens.preset("single_lens_camera").with_aperture(2.0)
    depth = torch.full((1, 1, H, W), 2000.0, dtype=torch.float64)
    depth[..., 6:15, 15:25] = 120.0
    op = DepthBlur(cam, (H, W), 640 * 1.4e-3 / W, 2000.0, dtype=torch.float64).operator(depth)
    blurs = [b for b in op.parts[0][1].blurs if b is not None]
    assert len(blurs) >= 2 and all(b.local is None for b in blurs)  # field-varying
    x_box = torch.rand(2, 1, H, W, dtype=torch.float64, generator=g) * inside
    assert box_apply(blurs[-1].op, x_box, box) is not None
    x = torch.rand(1, 2, H, W, dtype=torch.float64, generator=g)
    y, xa = op(x), op.adjoint(x)
    for b in blurs:
        b.boxed = False
    assert torch.allclose(y, op(x), rtol=0, atol=1e-12) and torch.allclose(xa, op.adjoint(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_with_respect_to_the_image(fast_mode):
    dl = defocus_lens(0.5)
    H, W = 6, 8
    m = DepthBlur(dl, (H, W), PITCH, 1000.0, variance_floor=0.0, dtype=torch.float64)
    depth = torch.full((1, 1, H, W), 1000.0, dtype=torch.float64)
    depth[..., :, 4:] = 400.0
    depth[..., 1:4, 1:3] = 700.0
    op = m.operator(depth)
    assert op.n_operators >= 2
    x = torch.rand(1, 1, H, W, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(op, (x,), eps=1e-6, atol=1e-8, fast_mode=fast_mode)


def test_functional_equals_module_and_shapes_come_back_in_kind():
    dl = defocus_lens()
    H, W = 16, 20
    depth = torch.full((H, W), 500.0)
    depth[:, 10:] = 2000.0
    x = torch.rand(3, H, W)
    y = depth_blur(x, depth, dl, PITCH, 1000.0)
    assert y.shape == x.shape and y.dtype == x.dtype
    assert torch.equal(y, DepthBlur(dl, (H, W), PITCH, 1000.0)(x, depth))


def test_auto_focus_uses_the_centre_median():
    dl = defocus_lens()
    H, W = 20, 20
    depth = torch.full((1, 1, H, W), 3000.0, dtype=torch.float64)
    depth[..., 5:15, 5:15] = 700.0
    m = DepthBlur(dl, (H, W), PITCH, "auto", variance_floor=0.0, dtype=torch.float64)
    op = m.operator(depth)
    assert op.parts[0][1].focus_distance == 700.0


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_deconvolve_with_a_known_depth_map():
    dl = defocus_lens(0.8)
    H, W = 24, 24
    depth = torch.full((1, 1, H, W), 1000.0, dtype=torch.float64)
    depth[..., :, 12:] = 400.0
    m = DepthBlur(dl, (H, W), PITCH, 700.0, variance_floor=0.0, dtype=torch.float64)
    op = m.operator(depth)
    x = torch.zeros(1, 1, H, W, dtype=torch.float64)
    x[..., 6:18:4, 4:20:4] = 1.0
    y = op(x)
    res = svblur.deconvolve(y, op, method="cg", n_iter=12)
    assert float((op(res.image) - y).norm()) < 0.05 * float(y.norm())
    assert float((res.image - x).norm()) < float((y - x).norm())


# ------------------------------------------------------------------------------------ augmentation
@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_random_depth_blur_is_reproducible_and_replayable():
    from svblur.depth import RandomDepthBlur

    dl = defocus_lens(0.6)
    H, W = 16, 20
    depth = torch.full((3, 1, H, W), 2000.0)
    depth[:, :, :, 10:] = 400.0
    x = torch.rand(3, 1, H, W, generator=make_generator(0))
    a = RandomDepthBlur(dl, PITCH, generator=make_generator(5), variance_floor=0.0)
    b = RandomDepthBlur(dl, PITCH, generator=make_generator(5), variance_floor=0.0)
    ya, yb = a(x, depth), b(x, depth)
    assert torch.equal(ya, yb)
    assert a.last_params is not None and a.last_params == b.last_params
    for f in a.last_params.focus_distance:  # uniform in disparity inside the scene's own range
        assert 400.0 <= f <= 2000.0
    assert all(0.5 <= s <= 2.0 for s in a.last_params.aperture_scale)
    assert torch.equal(a(x, depth, params=a.last_params), ya)  # replay
    assert not torch.equal(a(x, depth), ya)  # the next draw differs
    off = RandomDepthBlur(dl, PITCH, p=0.0, generator=make_generator(5))
    assert torch.equal(off(x, depth), x)
    # same_on_batch (kornia's convention): one draw for the batch, one blur of the whole batch
    same = RandomDepthBlur(dl, PITCH, same_on_batch=True, generator=make_generator(6),
                           variance_floor=0.0)
    ys = same(x, depth)
    prm = same.last_params
    assert prm is not None and len(set(prm.focus_distance)) == 1 and len(set(prm.aperture_scale)) == 1
    one = DepthBlur(dl.with_aperture(prm.aperture_scale[0]), (H, W), PITCH, prm.focus_distance[0], variance_floor=0.0)
    assert torch.allclose(ys[1:2], one(x[1:2], depth[1:2]), atol=1e-6)
    assert torch.equal(same(x, depth, params=prm), ys)
    with pytest.raises(TypeError, match="same_on_batch"):
        RandomDepthBlur(dl, PITCH, same_on_batch=1)  # type: ignore[arg-type]


def test_aperture_scale_widens_the_blur():
    dl = defocus_lens(0.5)
    wide = dl.with_aperture(2.0)
    assert float(wide.lens.aperture_radius) == pytest.approx(1.0)
    assert defocus_rms_px(wide, 1000.0, 400.0) == pytest.approx(2 * defocus_rms_px(dl, 1000.0, 400.0), rel=1e-12)


# ------------------------------------------------------------------------------------ tools
def test_read_depth_units_and_missing_values(tmp_path):
    import imageio.v3 as iio
    import numpy as np

    from svblur.depth.io import read_depth

    raw = np.array([[1000, 0], [250, 65535]], dtype=np.uint16)
    iio.imwrite(tmp_path / "d.png", raw)
    d = read_depth(tmp_path / "d.png", "mm")
    assert d.shape == (1, 1, 2, 2) and d.dtype == torch.float64
    assert d[0, 0, 0, 0] == 1000.0 and math.isinf(float(d[0, 0, 0, 1])) and d[0, 0, 1, 1] == 65535.0
    np.save(tmp_path / "d.npy", raw.astype(np.float32) / 1000)
    assert float(read_depth(tmp_path / "d.npy", "m")[0, 0, 1, 0]) == pytest.approx(250.0)
    assert float(read_depth(tmp_path / "d.png", 3.90625)[0, 0, 1, 0]) == pytest.approx(250 * 3.90625)
    with pytest.raises(ValueError, match="no valid depth"):
        read_depth(tmp_path / "d.png", missing="error")
    with pytest.raises(ValueError, match="units"):
        read_depth(tmp_path / "d.png", "furlong")


@pytest.mark.parametrize("model", ["gaussian", pytest.param(None, marks=pytest.mark.slow)])  # None: real rays
def test_simulate_depth_folder(tmp_path, model):
    import imageio.v3 as iio
    import numpy as np

    from svblur.simulate import main

    (tmp_path / "in").mkdir()
    (tmp_path / "depth").mkdir()
    img = (np.random.default_rng(0).random((24, 32, 3)) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "in" / "a.png", img)
    depth = np.full((24, 32), 3000, np.uint16)
    depth[:, 16:] = 700
    iio.imwrite(tmp_path / "depth" / "a.png", depth)
    args = [str(tmp_path / "in"), str(tmp_path / "out"), "--depth", str(tmp_path / "depth"), "--preset",
            "cooke_triplet", "--pixel-pitch", "0.05", "--focus-distance", "3000", "--quiet"]
    args[-1:-1] = [] if model is None else ["--model", model]  # the default for a prescription: real rays (slow)
    assert main(args) == 0
    out = iio.imread(tmp_path / "out" / "a.png")
    assert out.shape == img.shape and out.dtype == img.dtype
    import json

    side = json.loads((tmp_path / "out" / "a.png.json").read_text())
    assert side["focus_distance"] == 3000.0 and side["depth_units_mm"] == 1.0 and len(side["layers"]) >= 2
    # the same scene through the library gives the same picture
    from svblur.simulate import from_tensor, to_tensor

    x, dt = to_tensor(img)
    y = DepthBlur(svblur.presets.cooke_triplet(), (24, 32), 0.05, 3000.0, model=model)(
        x, torch.from_numpy(depth.astype(float)))
    assert np.array_equal(from_tensor(y, dt, 3), out)
    assert main(args[:-1] + ["--depth-units", "furlong"]) == 2


# ------------------------------------------------------------------------------------ bad input
def test_bad_input_is_rejected_with_clear_errors():
    dl = defocus_lens()
    H, W = 12, 16
    m = DepthBlur(dl, (H, W), PITCH, 1000.0)
    x = torch.rand(1, 1, H, W)
    with pytest.raises(ValueError, match="shape"):
        m(x, torch.full((1, 1, H, W + 1), 500.0))
    with pytest.raises(ValueError, match="shape"):
        m(x, torch.full((1, 2, H, W), 500.0))
    bad = torch.full((1, 1, H, W), 500.0)
    bad[0, 0, 3, 3] = -1.0
    with pytest.raises(ValueError, match="depth must be >"):
        m(x, bad)
    bad[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m(x, bad)
    with pytest.raises(ValueError, match="focus_distance"):
        DepthBlur(dl, (H, W), PITCH, 0.5 * F_MM)  # inside the focal length: no real image
    with pytest.raises(ValueError, match="focus_distance"):
        DepthBlur(dl, (H, W), PITCH, -10.0)
    with pytest.raises(TypeError, match="ThickLens"):
        DepthBlur(dl.lens, (H, W), PITCH, 1000.0)  # a bare Lens has no focal length
    with pytest.raises(ValueError, match="image_size"):
        m(torch.rand(1, 1, H + 1, W), torch.full((1, 1, H + 1, W), 500.0))
    with pytest.raises(TypeError, match="depth"):
        m(x, [[500.0]])
    nan_image = x.clone()
    nan_image[0, 0, 2, 2] = float("nan")
    with pytest.raises(ValueError, match="finite"):  # checked once per call (the layer blurs skip it)
        m(nan_image, torch.full((1, 1, H, W), 500.0))


def test_layer_position_and_psf_moments_agree_with_the_defocus_closed_form():
    dl = defocus_lens(0.5)
    focus, d = 1000.0, 420.0
    lens = dl.focus(focus).lens_at(d)
    m = psf_moments(lens, 0.0, 0.0, plane="sensor")
    rho = math.sqrt(float(m.mu20 + m.mu02)) / PITCH
    assert rho == pytest.approx(defocus_rms_px(dl, focus, d), rel=1e-12)
    depth = torch.full((8, 8), d, dtype=torch.float64)
    depth[:, 4:] = 2 * d
    plan = DepthBlur(dl, (8, 8), PITCH, focus).operator(depth).plans[0]
    tau = layer_position(torch.tensor([1 / d], dtype=torch.float64), plan)
    assert plan.step is not None and float(tau) == pytest.approx((1 / d - 1 / focus) / plan.step, rel=1e-12)
