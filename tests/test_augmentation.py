"""Tests of svblur.augmentation: conversion formulas vs the model, sampler, kornia integration,
reproducibility and replay, dtype/device, pickling and DataLoader workers, gradients, and the
"simulate only what is needed" rules."""
from __future__ import annotations

import math
import pickle

import kornia.augmentation as KA
import pytest
import torch
from kornia.geometry.boxes import Boxes

from conftest import make_generator
from svblur.augmentation.layers import (
    EffectDistribution,
    LensBlur,
    LensParameterSampler,
    RandomLensBlur,
    VirtualCamera,
    blur_sizes_to_lens,
    lens_blur,
    lens_blur_sizes,
    plan_lens_blur,
    seed_worker,
)
from svblur.field import field as field_mod
from svblur.optics.moments import psf_moments

SIZE = (40, 56)  # H, W (not square: the corner is not on a diagonal of symmetry)
PITCH = VirtualCamera().pixel_pitch


def corner_point(image_size, pitch):
    """Sensor point (mm) of the top-left corner pixel, axis at the image centre."""
    h, w = image_size
    return -(w - 1) / 2 * pitch, -(h - 1) / 2 * pitch


def blur_size_px(lens, image_size, pitch):
    """2 sqrt(lambda_max) of the model's PSF covariance at the corner, in px."""
    x, y = corner_point(image_size, pitch)
    m = psf_moments(lens, x, y, plane="sensor")
    lam = torch.linalg.eigvalsh(m.cov).amax(-1)
    return 2 * torch.sqrt(lam) / pitch, m


# ----------------------------------------------------------------------------- conversion
@pytest.mark.parametrize("effect", ["defocus", "spherical", "coma", "astigmatism", "field_curvature"])
@pytest.mark.parametrize("value", [-2.5, 0.7, 3.0])
def test_blur_size_is_what_the_model_gives(effect, value):
    lens = blur_sizes_to_lens(SIZE, **{effect: value})
    size, _ = blur_size_px(lens, SIZE, PITCH)
    # closed-form identity: exact to rounding
    assert float(size) == pytest.approx(abs(value), rel=1e-9)
    back = lens_blur_sizes(lens, SIZE, PITCH)[effect]
    assert float(back) == pytest.approx(value, rel=1e-12)


def test_blur_size_matches_ray_tracer():
    """The ray tracer (an independent reference) agrees with the requested sizes to 0.5 %."""
    from svblur.optics.trace import spot_moments, trace_spots

    x, y = corner_point(SIZE, PITCH)
    for effect in ("defocus", "spherical", "coma", "astigmatism", "field_curvature"):
        lens = blur_sizes_to_lens(SIZE, **{effect: 2.0})
        m = spot_moments(trace_spots(lens, torch.tensor(x), torch.tensor(y), plane="sensor", n_radial=24, n_angular=48))
        lam = torch.linalg.eigvalsh(m.cov).amax(-1)
        assert float(2 * torch.sqrt(lam) / PITCH) == pytest.approx(2.0, rel=5e-3), effect


def test_distortion_percent_and_signs():
    x, y = corner_point(SIZE, PITCH)
    r = math.hypot(x, y)
    for d in (-3.0, 1.5):
        lens = blur_sizes_to_lens(SIZE, distortion=d)
        m = psf_moments(lens, x, y, plane="sensor")
        radial = (m.mean_x * x + m.mean_y * y) / r
        assert float(100 * (radial - r) / r) == pytest.approx(d, rel=1e-9)
    # positive coma: the comet tail points away from the axis (positive radial skewness)
    lens = blur_sizes_to_lens(SIZE, coma=2.0)
    m = psf_moments(lens, x, y, plane="sensor")
    ux, uy = x / r, y / r
    radial_third = m.mu30 * ux**3 + 3 * m.mu21 * ux**2 * uy + 3 * m.mu12 * ux * uy**2 + m.mu03 * uy**3
    assert float(radial_third) > 0
    # physical signs: positive sizes are the usual positive-lens signs (model.md §7)
    lens = blur_sizes_to_lens(SIZE, spherical=1.0, astigmatism=1.0, field_curvature=1.0, defocus=1.0)
    assert float(lens.B) < 0 and float(lens.C) < 0 and float(lens.D) < 0 and float(lens.z2) > float(lens.z1)


def test_combined_effects_round_trip_and_batch():
    g = make_generator(3)
    vals = {k: (torch.rand(5, generator=g, dtype=torch.float64) - 0.5) * 6 for k in
            ("defocus", "spherical", "coma", "astigmatism", "field_curvature", "distortion")}
    lens = blur_sizes_to_lens(SIZE, f_number=torch.tensor([2.0, 2.8, 4.0, 5.6, 8.0], dtype=torch.float64), **vals)
    assert tuple(lens.batch_shape) == (5,)
    back = lens_blur_sizes(lens, SIZE, PITCH)
    for k, v in vals.items():
        torch.testing.assert_close(back[k], v, rtol=1e-10, atol=1e-12)


def test_reference_f_number_scales_like_a_stopped_down_lens():
    base = dict(defocus=2.0, spherical=2.0, coma=2.0, astigmatism=2.0, field_curvature=2.0)
    lens = blur_sizes_to_lens(SIZE, f_number=5.6, reference_f_number=2.8, **base)
    back = lens_blur_sizes(lens, SIZE, PITCH)
    # R halves: defocus, astigmatism, field curvature as R; coma R^2; spherical R^3
    expected = dict(defocus=1.0, astigmatism=1.0, field_curvature=1.0, coma=0.5, spherical=0.25)
    for k, v in expected.items():
        # lens_blur_sizes reports each term at the lens's own (defocused) z2: defocus changes z2 a little
        assert float(back[k]) == pytest.approx(v, rel=0.02), k
    assert float(back["f_number"]) == pytest.approx(5.6, rel=1e-12)


def test_conversion_errors_name_the_parameter():
    with pytest.raises(ValueError, match="coma"):
        blur_sizes_to_lens(SIZE, coma=1000.0)
    with pytest.raises(ValueError, match="f_number"):
        blur_sizes_to_lens(SIZE, f_number=0.0)
    with pytest.raises(ValueError, match="image_size"):
        blur_sizes_to_lens((0, 5))
    with pytest.raises(ValueError, match="half_field_angle_deg"):
        VirtualCamera(half_field_angle_deg=95.0)


# ----------------------------------------------------------------------------- sampler
def test_sampler_reproducible_and_in_range():
    s = LensParameterSampler(defocus=(-2, 2), coma={"uniform": (0.5, 1.0), "p": 0.5}, distortion={"normal": (0, 1)},
                             astigmatism={"choice": [0.0, 1.0]}, f_number={"loguniform": (2.0, 8.0)})
    a = s(200, generator=torch.Generator().manual_seed(1))
    b = s(200, generator=torch.Generator().manual_seed(1))
    for k in a:
        assert torch.equal(a[k], b[k])
        assert a[k].shape == (200,) and a[k].dtype == torch.float64
    assert bool(((a["defocus"] >= -2) & (a["defocus"] <= 2)).all())
    coma = a["coma"]
    assert bool(((coma == 0) | ((coma >= 0.5) & (coma <= 1.0))).all())
    frac = float((coma == 0).double().mean())
    assert 0.35 < frac < 0.65  # p = 0.5 presence
    assert set(a["astigmatism"].tolist()) <= {0.0, 1.0}
    assert bool(((a["f_number"] >= 2) & (a["f_number"] <= 8)).all())
    assert s.active_effects == ("defocus", "coma", "astigmatism", "distortion")
    # torch.manual_seed reproducibility with generator=None
    torch.manual_seed(5)
    c = s(10)
    torch.manual_seed(5)
    d = s(10)
    assert all(torch.equal(c[k], d[k]) for k in c)
    same = s(6, generator=torch.Generator().manual_seed(0), same_on_batch=True)
    assert all(bool((v == v[0]).all()) for v in same.values())


def test_sampler_signs_callable_and_errors():
    s = LensParameterSampler(defocus={"uniform": (1.0, 2.0), "random_sign": True},
                             coma=lambda n, g: torch.full((n,), 0.25))
    v = s(400, generator=torch.Generator().manual_seed(0))
    assert bool((v["defocus"].abs() >= 1.0).all()) and 0.35 < float((v["defocus"] < 0).double().mean()) < 0.65
    assert bool((v["coma"] == 0.25).all())
    with pytest.raises(ValueError, match="defocus"):
        LensParameterSampler(defocus=(3.0, 1.0))
    with pytest.raises(ValueError, match="distortion"):
        LensParameterSampler(distortion=(0.0, 50.0))
    with pytest.raises(ValueError, match="coma"):
        EffectDistribution.parse("coma", {"gamma": (1, 2)})
    with pytest.raises(TypeError, match="spherical"):
        LensParameterSampler(spherical="big")
    assert EffectDistribution.parse("coma", {"uniform": (0, 1), "p": 0.0}).always_zero


# ----------------------------------------------------------------------------- kornia integration
def _aug(seed=0, **kw):
    kw.setdefault("p", 1.0)
    return RandomLensBlur(generator=torch.Generator().manual_seed(seed), **kw)


def test_inside_augmentation_sequential_masks_and_boxes_untouched():
    x = torch.rand(2, 3, 32, 40)
    mask = (torch.rand(2, 1, 32, 40) > 0.5).float()
    boxes = torch.tensor([[[1.0, 2.0, 10.0, 12.0]], [[3.0, 3.0, 20.0, 25.0]]])
    seq = KA.AugmentationSequential(_aug(defocus=(1.5, 2.5)), data_keys=["input", "mask", "bbox_xyxy"])
    y, m2, b2 = seq(x, mask, boxes)
    assert torch.equal(m2, mask)
    b2 = b2.data if isinstance(b2, Boxes) else b2
    torch.testing.assert_close(b2, boxes)
    assert float((y - x).abs().mean()) > 1e-3
    assert y.shape == x.shape and y.dtype == x.dtype


def test_sequential_replay_and_low_precision():
    aug = _aug(0, p=0.7, distortion=(-2.0, 2.0))
    seq = KA.AugmentationSequential(KA.RandomHorizontalFlip(p=0.5), aug, data_keys=["input"])
    x = torch.rand(5, 3, 32, 32)
    y = seq(x)
    assert torch.equal(seq(x, params=seq._params), y)
    assert KA.AugmentationSequential(aug, data_keys=["input"])(x.half()).dtype == torch.float16


def test_generator_and_manual_seed_reproducibility():
    x = torch.rand(4, 3, 24, 24)
    y1 = _aug(7, p=0.5)(x)
    y2 = _aug(7, p=0.5)(x)
    assert torch.equal(y1, y2)
    torch.manual_seed(11)
    z1 = RandomLensBlur(p=0.5)(x)
    torch.manual_seed(11)
    z2 = RandomLensBlur(p=0.5)(x)
    assert torch.equal(z1, z2)
    y3 = _aug(8, p=1.0)(x)
    assert not torch.equal(y1, y3)


def test_replay_from_params_is_bit_identical():
    aug = _aug(2, p=0.5, distortion=(-2.0, 2.0))
    x = torch.rand(6, 3, 24, 32)
    y = aug(x)
    params = {k: v.clone() for k, v in aug._params.items()}
    assert set(params) >= {"defocus", "coma", "astigmatism", "field_curvature", "distortion", "f_number", "batch_prob"}
    aug(torch.rand(6, 3, 24, 32))  # another draw in between
    assert torch.equal(aug(x, params=params), y)
    # a fresh layer with the same configuration replays too
    assert torch.equal(_aug(99, p=0.5, distortion=(-2.0, 2.0))(x, params=params), y)


def test_p_gate_and_same_on_batch():
    x = torch.rand(8, 2, 24, 24)
    assert torch.equal(_aug(p=0.0)(x), x)
    aug = _aug(3, p=0.5, defocus=(1.5, 2.0))
    y = aug(x)
    gate = aug._params["batch_prob"] > 0.5
    assert 0 < int(gate.sum()) < 8  # this seed mixes applied and skipped samples
    for i in range(8):
        changed = not torch.equal(y[i], x[i])
        assert changed == bool(gate[i])
    same = _aug(4, same_on_batch=True)
    xs = x[:1].expand(4, -1, -1, -1).contiguous()
    ys = same(xs)
    for k, v in same._params.items():
        if k != "forward_input_shape":
            assert bool((v == v[0]).all()), k
    for i in range(1, 4):
        torch.testing.assert_close(ys[i], ys[0], rtol=0, atol=1e-6)


def test_keepdim_and_input_ranks():
    chw = torch.rand(3, 20, 20)
    assert _aug(keepdim=True)(chw).shape == (3, 20, 20)
    assert _aug(keepdim=False)(chw).shape == (1, 3, 20, 20)
    assert _aug(keepdim=True)(torch.rand(20, 20)).shape == (20, 20)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_dtype_preserved(dtype):
    x = torch.rand(2, 3, 24, 24)
    ref = _aug(1)(x)
    y = _aug(1)(x.to(dtype))
    assert y.dtype == dtype
    tol = {torch.float16: 2e-3, torch.bfloat16: 1e-2, torch.float32: 1e-6, torch.float64: 1e-5}[dtype]
    torch.testing.assert_close(y.float(), ref, rtol=0, atol=tol)


class _Images(torch.utils.data.Dataset):
    def __init__(self, aug):
        self.aug = aug
        self.x = torch.rand(4, 1, 16, 16, generator=torch.Generator().manual_seed(0))

    def __len__(self):
        return 4

    def __getitem__(self, i):
        self.aug(self.x[i : i + 1])
        return self.aug._params["defocus"].clone()


@pytest.mark.cpu_only(reason="DataLoader worker processes (and its CPU sampler generator)")
def test_pickle_and_dataloader_workers():
    aug = _aug(5, defocus=(0.5, 2.0))
    clone = pickle.loads(pickle.dumps(aug))
    x = torch.rand(2, 3, 16, 16)
    assert torch.equal(clone(x), aug(x))  # the generator state travels with the pickle

    def run():
        ds = _Images(_aug(5, defocus=(0.5, 2.0)))
        g = torch.Generator().manual_seed(123)
        dl = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2, worker_init_fn=seed_worker, generator=g)
        return torch.cat([b.reshape(-1) for b in dl])

    a, b = run(), run()
    assert torch.equal(a, b)  # reproducible across runs
    # worker 0 serves items 0, 2 and worker 1 items 1, 3: their first draws must differ
    assert a[0] != a[1]


def test_gradcheck_image_and_lens_parameter():
    x = torch.rand(1, 1, 10, 12, dtype=torch.float64, requires_grad=True)
    layer = LensBlur({"defocus": 1.5, "astigmatism": 1.0}, grid=2)
    assert torch.autograd.gradcheck(layer, (x,), fast_mode=True)
    x0 = x.detach()

    def from_sizes(d):
        lens = blur_sizes_to_lens((10, 12), defocus=d, coma=0.8)
        return lens_blur(x0, lens, PITCH, grid=2, kernel_size=7)

    assert torch.autograd.gradcheck(from_sizes, (torch.tensor(1.5, dtype=torch.float64, requires_grad=True),),
                                    fast_mode=True)
    base = blur_sizes_to_lens((10, 12), defocus=1.5, field_curvature=1.0)

    def from_lens_field(dcoef):
        return lens_blur(x0, base.replace(D=dcoef), PITCH, grid=2, kernel_size=7)

    assert torch.autograd.gradcheck(from_lens_field, (base.D.clone().requires_grad_(True),), fast_mode=True)


# ----------------------------------------------------------------------------- only what is needed
def test_disabling_an_effect_removes_its_work(monkeypatch):
    calls = {"grid_sample": 0, "field": 0}
    real_gs = field_mod.F_nn.grid_sample
    real_init = field_mod.PSFField.__init__

    inside: list[int] = []

    def gs(*a, **k):
        # count the calls, not their torch-function re-dispatch (torch.set_default_device, --device)
        calls["grid_sample"] += 0 if inside else 1
        inside.append(1)
        try:
            return real_gs(*a, **k)
        finally:
            inside.pop()

    def init(self, *a, **k):
        calls["field"] += 1
        real_init(self, *a, **k)

    monkeypatch.setattr(field_mod.F_nn, "grid_sample", gs)
    monkeypatch.setattr(field_mod.PSFField, "__init__", init)
    x = torch.rand(3, 3, 32, 32)

    def run(**kw):
        calls.update(grid_sample=0, field=0)
        aug = _aug(0, **kw)
        y = aug(x)
        return aug.last_plan, y, dict(calls)

    base = dict(defocus=(1.0, 2.0), coma=0.0, astigmatism=0.0, field_curvature=0.0)
    # distortion on -> one warp; off -> no warp at all
    plan, _, c = run(**base, distortion=(1.0, 2.0))
    assert plan.n_warped == 3 and c["grid_sample"] == 1
    plan, _, c = run(**base)
    assert plan.n_warped == 0 and c["grid_sample"] == 0
    # defocus only: the field does not vary -> grid 1x1, one (invariant) convolution
    assert plan.grid == (1, 1) and plan.path == "invariant" and plan.model == "gaussian"
    assert plan.effects == ("defocus",)
    # coma on -> skew-normal kernels on a varying grid; off -> Gaussian
    plan, _, _ = run(defocus=(1.0, 2.0), coma=(1.0, 2.0), astigmatism=0.0, field_curvature=0.0)
    assert plan.model == "skew_normal" and plan.path == "overlap-add" and "coma" in plan.effects
    # everything below a pixel -> identity: no field, no convolution, output is the input
    plan, y, c = run(defocus=0.1, coma=0.0, astigmatism=0.1, field_curvature=0.0)
    assert plan.n_blurred == 0 and c["field"] == 0 and torch.equal(y, x)
    # explain says the same before any work
    text = _aug(0, **base).explain(x)
    assert "invariant" in text and "distortion warp: none" in text


def test_per_sample_batch_equals_individual_calls():
    g = make_generator(0)
    x = torch.rand(3, 2, 28, 36, generator=g)
    sizes = dict(defocus=torch.tensor([1.0, -2.0, 1.5], dtype=torch.float64),
                 astigmatism=torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64),
                 coma=torch.tensor([0.0, 0.6, 1.0], dtype=torch.float64))
    lens = blur_sizes_to_lens((28, 36), **sizes)
    y = lens_blur(x, lens, PITCH, grid=3, kernel_size=11)
    for i in range(3):
        yi = lens_blur(x[i : i + 1], lens[i], PITCH, grid=3, kernel_size=11, model="skew_normal")
        torch.testing.assert_close(y[i : i + 1], yi, rtol=0, atol=1e-6)


def _impulse_blur_size(y: torch.Tensor) -> float:
    h, w = y.shape[-2:]
    r, c = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    yy = y.reshape(h, w).double()
    m = yy.sum()
    my, mx = (yy * r).sum() / m, (yy * c).sum() / m
    cov = torch.stack([torch.stack([(yy * (r - my) ** 2).sum(), (yy * (r - my) * (c - mx)).sum()]),
                       torch.stack([(yy * (r - my) * (c - mx)).sum(), (yy * (c - mx) ** 2).sum()])]) / m
    return float(2 * torch.sqrt(torch.linalg.eigvalsh(cov).max()))


def test_exact_corners_brings_the_corner_blur_to_the_model():
    h = w = 64
    lens = blur_sizes_to_lens((h, w), astigmatism=3.0)
    x = torch.zeros(1, 1, h, w, dtype=torch.float64)
    x[0, 0, 3, 3] = 1.0  # a point near the top-left corner
    qx = qy = (3 - (h - 1) / 2) * PITCH
    m = psf_moments(lens, qx, qy, plane="sensor")
    cov = m.cov / PITCH**2 + torch.eye(2, dtype=torch.float64) / 12  # + the pixel box of the rendering
    model = float(2 * torch.sqrt(torch.linalg.eigvalsh(cov).max()))
    clamp = _impulse_blur_size(lens_blur(x, lens, PITCH, grid=4, kernel_size=15, boundary="zero"))
    exact = _impulse_blur_size(lens_blur(x, lens, PITCH, grid=4, kernel_size=15, boundary="zero", exact_corners=True))
    assert clamp < 0.85 * model  # the outermost node's PSF, held constant to the corner
    assert abs(exact - model) < 0.1 * model  # interpolated up to the corner


def test_renderer_settings_are_the_field_suggestion():
    from svblur.augmentation import plan_lens_blur
    from svblur.field import suggest_field_settings

    lens = blur_sizes_to_lens(SIZE, defocus=torch.tensor([1.0, -1.5], dtype=torch.float64),
                              astigmatism=torch.tensor([2.0, 1.0], dtype=torch.float64), coma=0.5)
    plan = plan_lens_blur((2, 1) + SIZE, lens, PITCH, model="gaussian", tolerance=0.2, max_grid=6, n_sigma=4.0)
    ref = suggest_field_settings(lens.reshape(2, 1), SIZE, PITCH, tolerance=0.2, max_grid=6, n_sigma=4.0,
                                 identity_radius=0.5)
    assert (plan.grid, plan.kernel_size) == (ref.grid, ref.kernel_size)  # one criterion: exactly equal


def test_lenses_and_presets_accepted():
    from svblur import presets

    x = torch.rand(2, 1, 32, 40)
    aug = RandomLensBlur(lenses=["single_lens_camera", "ir_telescope"], defocus=(0.0, 1.0), p=1.0,
                         generator=torch.Generator().manual_seed(0))
    y = aug(x)
    assert "lens_index" in aug._params and y.shape == x.shape
    assert torch.equal(aug(x, params=aug._params), y)
    lens = presets.PRESETS["single_lens_camera"]()
    pitch = presets.SENSORS["single_lens_camera"].pixel_pitch
    y1 = LensBlur(lens, pixel_pitch=pitch)(x)
    y2 = LensBlur("single_lens_camera")(x)
    assert torch.equal(y1, y2)
    with pytest.raises(ValueError, match="pixel_pitch"):
        LensBlur(lens)
    with pytest.raises(ValueError, match="coma"):
        RandomLensBlur(lenses=["ir_telescope"], coma=(0.0, 1.0))
    with pytest.raises(ValueError, match="lens"):
        RandomLensBlur(lenses=["no_such_preset"])


def test_explain_and_plan_report_the_work():
    layer = LensBlur({"defocus": 2.0, "coma": 1.0, "distortion": 1.0})
    text = layer.explain((2, 3, 48, 64))
    assert "coma" in text and "skew_normal" in text and "grid" in text and "kernel" in text and "warp: 2 of 2" in text
    plan = plan_lens_blur((2, 3, 48, 64), layer.lens_for((48, 64)), layer.pixel_pitch)
    assert plan.kernel_size >= 3 and plan.grid[0] >= 2 and plan.n_blurred == 2
    assert plan.est_seconds > 0


@pytest.mark.gpu
def test_device_matches_cpu(accelerator):
    x = torch.rand(4, 3, 64, 64, generator=torch.Generator(device="cpu").manual_seed(0), device="cpu")  # CPU ref
    aug = _aug(0, distortion=(-1.0, 1.0))
    y_cpu = aug(x)
    params = aug._params
    y_dev = aug(x.to(accelerator), params=params)
    assert y_dev.device.type == accelerator.type
    torch.testing.assert_close(y_dev.cpu(), y_cpu, rtol=0, atol=1e-4)
    assert _aug(0)(x.to(accelerator).half()).dtype == torch.float16


def test_pixel_check_is_one_sum_and_exact_when_it_fails():
    # the renderer's finite check: a NaN/inf makes the sum non-finite (inf - inf too); a finite batch
    # whose sum overflows goes to the exact pass and is accepted
    from svblur.augmentation._render import _check_finite_pixels

    x = torch.rand(2, 3, 8, 8, generator=make_generator(3))
    for bad in ((float("nan"),), (float("inf"),), (float("inf"), -float("inf"))):
        xb = x.clone()
        xb.view(-1)[: len(bad)] = torch.tensor(bad)
        with pytest.raises(ValueError, match=f"it has {len(bad)} NaN/inf value"):
            _check_finite_pixels(xb)
    huge = torch.full((2, 3, 8, 8), 3e38)
    assert math.isinf(huge.sum().item())
    _check_finite_pixels(huge)


# ----------------------------------------------------------------------------- issue 21: the 256² batch's overheads
def _per_sample_field(b: int, size: int, seed: int = 0):
    """The layer's per-sample kernels ``[b, 1, gy, gx, K, K]`` for a batch of drawn lenses."""
    aug = RandomLensBlur(p=1.0, generator=make_generator(seed))
    x = torch.rand(b, 3, size, size, generator=make_generator(seed + 1))
    params = aug.forward_parameters(tuple(x.shape))
    plan = aug.plan(x.shape, params)
    lens = aug.lens_from_params(params, (size, size)).reshape(b, 1)
    fld = field_mod.PSFField(lens, (size, size), aug.pixel_pitch, plan.grid, plan.kernel_size, plan.model,
                             distortion="warp", **dict(aug.options.psf_kwargs))
    return x, fld.kernels, aug.options.boundary


@pytest.mark.parametrize("samples_per_chunk", [None, 1, 2, 100])
@pytest.mark.parametrize("size", [48, 512])
def test_per_sample_operator_is_each_samples_own_bit_for_bit(monkeypatch, samples_per_chunk, size):
    # the batched forward (its chunks sharing the engine's work buffers) gives each sample what its own
    # single-sample operator gives, bit for bit, whatever the chunks (one sample, several, the last one smaller)
    import svblur.operator.blur as blur_mod
    from svblur.operator import SpatiallyVaryingBlur

    b = 5 if size < 100 else 3
    x, k6, boundary = _per_sample_field(b, size)
    assert k6.shape[0] == b and k6.shape[2:4] != (1, 1)
    op = SpatiallyVaryingBlur(k6, boundary=boundary, method="fft")
    if samples_per_chunk is not None:  # the pair buffers of that many samples per chunk (_apply's budget)
        plan = op.plan(x.shape)
        per_sample = 3 * plan.pairs[0] * plan.pairs[1] * plan.transform[0] * plan.transform[1] * 4
        monkeypatch.setattr(blur_mod, "_CHUNK_BYTES", samples_per_chunk * per_sample)
    with torch.no_grad():
        y = op(x)
    assert op.last_plan is not None and op.last_plan.path == "overlap-add"
    assert any(op.last_plan.edge_transform) == (size > 100)  # 512²: the outermost segments apart
    for i in range(b):
        yi = SpatiallyVaryingBlur(k6[i : i + 1], boundary=boundary, method="fft")(x[i : i + 1])
        assert torch.equal(y[i : i + 1], yi)
    # with autograd on the input (fresh buffers): the same bits, and a gradient
    xg = x.clone().requires_grad_(True)
    yg = op(xg)
    assert torch.equal(yg.detach(), y)
    yg.sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()


def test_operator_analyses_its_kernels_once_and_again_after_an_in_place_change(monkeypatch):
    import svblur.operator.blur as blur_mod
    from svblur.operator import SpatiallyVaryingBlur

    x, k6, boundary = _per_sample_field(2, 32)
    calls = []
    real = blur_mod.analyse_kernels
    monkeypatch.setattr(blur_mod, "analyse_kernels", lambda k: calls.append(1) or real(k))
    op = SpatiallyVaryingBlur(k6.clone(), boundary=boundary)
    op.plan(x.shape)
    y = op(x)
    assert len(calls) == 1  # at construction only (the renderer plans, then blurs)
    with torch.no_grad():
        op.kernels.zero_()
        op.kernels[..., k6.shape[-2] // 2, k6.shape[-1] // 2] = 1.0  # deltas: the identity
    assert torch.equal(op(x), x) and not torch.equal(y, x)
    assert len(calls) == 2


def test_settings_moments_are_psf_moments_bit_for_bit():
    # the settings' second-order path (no third moments, no point check) and its D⁻¹ shortcut at k = 0
    from svblur.field import _geometry as geometry_mod
    from svblur.field import settings as settings_mod
    from svblur.field._geometry import distort, distortion_coefficient, source_points
    from svblur.optics.moments import centroid_and_covariance

    for distortion in (0.0, (-3.0, 3.0)):
        aug = RandomLensBlur(p=1.0, distortion=distortion, generator=make_generator(4))
        params = aug.forward_parameters((6, 3) + SIZE)
        lens_e = aug.lens_from_params(params, SIZE).reshape(6, 1, 1, 1)
        k_e = distortion_coefficient(lens_e, PITCH)
        qy, qx = torch.meshgrid(torch.linspace(-19.5, 19.5, 9, dtype=torch.float64),
                                torch.linspace(-27.5, 27.5, 11, dtype=torch.float64), indexing="ij")
        sx, sy = source_points(k_e, qx, qy, "warp")  # D⁻¹ skipped at k = 0
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(geometry_mod, "_no_distortion", lambda k: False)
            rx, ry = source_points(k_e, qx, qy, "warp")  # Newton's steps
        assert torch.equal(sx, rx) and torch.equal(sy, ry)
        for plane in ("sensor", "focused"):
            ref = psf_moments(lens_e, sx * PITCH, sy * PITCH, plane=plane)
            got = centroid_and_covariance(lens_e, sx * PITCH, sy * PITCH, plane)
            for a, b in zip(got, (ref.mean_x, ref.mean_y, ref.mu20, ref.mu11, ref.mu02), strict=True):
                assert torch.equal(torch.broadcast_to(a, b.shape), b)
        m = psf_moments(lens_e, sx * PITCH, sy * PITCH, plane="sensor")
        cx, cy = distort(k_e, sx, sy)
        want = (m.mean_x / PITCH - cx, m.mean_y / PITCH - cy, m.mu20 / PITCH**2, m.mu11 / PITCH**2, m.mu02 / PITCH**2)
        got = settings_mod._moments_px(lens_e, sx, sy, PITCH, k_e, "warp")
        for a, b in zip(got, want, strict=True):
            assert torch.equal(torch.broadcast_to(a, b.shape), b)


@pytest.mark.parametrize("model", ["skew_normal", "gaussian", "rays"])
@pytest.mark.parametrize("distortion, size, axis", [(0.0, SIZE, None), ((-3.0, 3.0), SIZE, None),
                                                    (0.0, (20, 17), None), ((-3.0, 3.0), (33, 40), (12.0, 20.5))])
def test_settings_shortcuts_change_nothing(monkeypatch, model, distortion, size, axis):
    # D and D⁻¹ skipped when no lens distorts, and the quarter of a lattice symmetric about the axis: the same
    # settings, per-lens values and reasons (its worst pixel included) as the whole lattice, D⁻¹ evaluated
    from svblur.field import _geometry as geometry_mod
    from svblur.field import settings as settings_mod

    aug = RandomLensBlur(p=1.0, distortion=distortion, generator=make_generator(5))
    params = aug.forward_parameters((8, 3) + size)
    lens = aug.lens_from_params(params, size).reshape(8, 1)
    kw = dict(model=model, identity_radius=0.5, tolerance=0.25, max_grid=6, n_sigma=3.0, axis=axis)
    fast = settings_mod.suggest_field_settings(lens, size, PITCH, **kw)
    monkeypatch.setattr(settings_mod, "_no_distortion", lambda k: False)
    monkeypatch.setattr(geometry_mod, "_no_distortion", lambda k: False)
    monkeypatch.setattr(settings_mod, "_mirror_half", lambda coords: coords.numel())
    slow = settings_mod.suggest_field_settings(lens, size, PITCH, **kw)
    assert (fast.grid, fast.kernel_size, fast.reason) == (slow.grid, slow.kernel_size, slow.reason)
    assert (fast.interpolation_error, fast.kernel_extent_px) == (slow.interpolation_error, slow.kernel_extent_px)
    for name in ("kernel_extent_px", "kernel_size", "interpolation_error", "reach_px", "identity"):
        assert torch.equal(getattr(fast.per_lens, name), getattr(slow.per_lens, name))


def test_mirror_half_only_for_a_lattice_symmetric_to_the_bit():
    from svblur.field.settings import _mirror_half

    assert _mirror_half(torch.linspace(0, 255, 33, dtype=torch.float64) - 127.5) == 17
    assert _mirror_half(torch.arange(20, dtype=torch.float64) - 9.5) == 10
    assert _mirror_half(torch.linspace(0, 255, 33, dtype=torch.float64) - 100.0) == 33  # an axis off the centre
    assert _mirror_half(torch.tensor([-1.0, 0.0, 1.0 + 2**-40], dtype=torch.float64)) == 3


def test_forward_work_buffers_kept_between_calls_change_nothing():
    # fft_forward(keep=...): buffers (and their zero padding) reused across calls of different plans and batch
    # sizes give what fresh buffers give, bit for bit
    from svblur.operator import _overlap_add as oa

    g = make_generator(6)
    k = torch.rand(3, 1, 4, 4, 13, 13, generator=g)
    keep: dict = {}
    configs = ((64, 80, "interval", 3), (72, 56, "node", 6), (64, 80, "interval", 6), (64, 80, "node", 3),
               (64, 80, "interval", 3), (72, 56, "node", 6))  # the last two reuse the first two's buffers
    for h, w, tiling, n in configs:
        ay = oa.axis_plan(h, 4, 13, "reflect", "bilinear", 0.25, tiling, True)
        ax = oa.axis_plan(w, 4, 13, "reflect", "bilinear", 0.25, tiling, True)
        p = oa.device_plan(ay, ax, torch.float32, torch.device("cpu"))
        spec = oa.engine_spectra(k[: n // 3], ay.n_out, ax.n_out)
        x = torch.rand(n, h, w, generator=g)
        with torch.no_grad():
            fresh = oa.fft_forward(x, spec, p, n // 3, 3)
            kept = oa.fft_forward(x, spec, p, n // 3, 3, keep=keep)
        assert torch.equal(kept, fresh)
    assert len(keep) == 4  # one store per buffer shape
