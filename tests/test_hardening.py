"""Regression tests of issue 9 (hardening) for the layers, the renderer and the operator: bad and
unusual input fails at the boundary with a message naming the parameter, geometric targets follow
the distortion, and the numerics stay float32/float64 under autocast and torch.compile."""
from __future__ import annotations

import dataclasses
import warnings

import kornia.augmentation as KA
import pytest
import torch
from kornia.geometry.boxes import Boxes

from svblur.augmentation import (
    FAST_RENDER_OPTIONS,
    LensBlur,
    RandomLensBlur,
    RenderOptions,
    blur_sizes_to_lens,
    lens_blur,
    plan_lens_blur,
    seed_worker,
)
from svblur.deconvolution import estimate_noise_sigma
from svblur.field import PSFField
from svblur.operator import SpatiallyVaryingBlur

PITCH = 0.005


def _warp_only(distortion: float, **kw) -> RandomLensBlur:
    return RandomLensBlur(defocus=0.0, coma=0.0, astigmatism=0.0, field_curvature=0.0, distortion=distortion,
                          p=1.0, generator=torch.Generator().manual_seed(0), **kw)


# ----------------------------------------------------------------------------- render options
def test_render_options_one_home_validated_once():
    assert RandomLensBlur(p=1.0).options == FAST_RENDER_OPTIONS
    assert LensBlur({"defocus": 1.0}).options == RenderOptions()
    opts = RenderOptions(max_grid=6)
    layer = LensBlur({"defocus": 1.0}, options=opts, boundary="zero")
    assert layer.options == RenderOptions(max_grid=6, boundary="zero")
    assert RandomLensBlur(options=opts, window="cosine").options.window == "cosine"
    with pytest.raises(TypeError, match="unknown render option"):
        LensBlur({"defocus": 1.0}, max_grd=3)
    assert RenderOptions.from_dict(opts.to_dict()) == opts
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.max_grid = 3  # type: ignore[misc]  # frozen


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"kernel_size": 100001}, "kernel_size"),
        ({"kernel_size": 8}, "kernel_size must be odd"),
        ({"max_kernel_size": 10**6}, "max_kernel_size"),
        ({"grid": (1000, 1000)}, "grid"),
        ({"max_grid": 500}, "max_grid"),
        ({"psf_kwargs": {"supersample": 10**6}}, "supersample"),
        ({"psf_kwargs": {"n_angular": 10**7}}, "n_angular"),
        ({"psf_kwargs": {"typo": 1}}, "unknown key"),
        ({"tolerance": -1.0}, "tolerance"),
        ({"boundary": "wrap"}, "boundary"),
    ],
)
def test_bounds_are_checked_up_front(kw, name):
    with pytest.raises(ValueError, match=name):
        RenderOptions(**kw)


def test_kernel_memory_and_image_bounds_are_checked_before_allocating():
    lens = blur_sizes_to_lens((600, 600), defocus=3.0, coma=2.0)
    with pytest.raises(ValueError, match="GiB"):
        plan_lens_blur((1, 3, 600, 600), lens, PITCH, grid=64, kernel_size=1025)
    with pytest.raises(ValueError, match="kernel_size 101 is larger than this 20x20 image"):
        lens_blur(torch.rand(1, 1, 20, 20), blur_sizes_to_lens((20, 20), defocus=1.0), PITCH, kernel_size=101)


# ----------------------------------------------------------------------------- bad pixels, empty tensors
def test_non_finite_pixels_are_refused_at_every_entry():
    x = torch.rand(1, 1, 24, 24)
    x[0, 0, 5, 5] = float("nan")
    lens = blur_sizes_to_lens((24, 24), defocus=2.0)
    for call in (lambda: lens_blur(x, lens, PITCH), lambda: LensBlur({"defocus": 2.0})(x),
                 lambda: RandomLensBlur(p=1.0)(x), lambda: PSFField(lens, (24, 24), PITCH).apply(x),
                 lambda: estimate_noise_sigma(x)):
        with pytest.raises(ValueError, match="finite"):
            call()
    # the check can be skipped: the NaN then spreads over the PSF support
    y = lens_blur(x, lens, PITCH, check_finite=False)
    n_nan = int(torch.isnan(y).sum())
    assert n_nan > 1 and n_nan < y.numel()
    k = torch.full((1, 1, 3, 3), 1 / 9.0)
    assert torch.isnan(SpatiallyVaryingBlur(k, check_finite=False)(x)).any()


@pytest.mark.parametrize("shape", [(0, 3, 16, 16), (2, 0, 16, 16), (2, 3, 0, 16), (2, 3, 16, 0)])
def test_empty_tensors_give_empty_outputs(shape):
    x = torch.rand(shape)
    lens = blur_sizes_to_lens((16, 16), defocus=2.0)
    assert lens_blur(x, lens, PITCH).shape == shape
    assert LensBlur({"defocus": 2.0})(x).shape == shape
    assert RandomLensBlur(p=1.0)(x).shape == shape
    k = torch.rand(2, 2, 5, 5)
    assert SpatiallyVaryingBlur(k)(x).shape == shape


# ----------------------------------------------------------------------------- error wording
def test_error_messages_say_what_is_allowed():
    k = torch.rand(2, 2, 2, 5, 5)  # two channels of kernels
    with pytest.raises(ValueError, match=r"expected kernels with 1 channel$"):
        SpatiallyVaryingBlur(k)(torch.rand(1, 1, 16, 16))
    aug = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))
    aug(torch.rand(2, 3, 16, 16))
    with pytest.raises(ValueError, match="drawn for a batch of 2 .* batch size 3"):
        aug(torch.rand(3, 3, 16, 16), params=aug._params)
    lens = blur_sizes_to_lens((64, 64), defocus=2.0, coma=1.0)
    fld = PSFField(lens, (64, 64), PITCH)
    with pytest.raises(ValueError, match="image_size"):
        fld.operator()(torch.rand(1, 1, 65, 64))
    with pytest.warns(UserWarning, match="even"):
        PSFField(lens, (64, 64), PITCH, grid=2, kernel_size=8)


def test_distortion_beyond_the_warp_names_only_existing_options():
    lens = blur_sizes_to_lens((64, 64), distortion=5.0)
    with pytest.raises(ValueError, match="pixel_pitch") as info:
        lens_blur(torch.rand(1, 1, 64, 64), lens, PITCH * 3)  # the same lens over a 3x wider field
    assert "distortion='kernel'" not in str(info.value)


# ----------------------------------------------------------------------------- targets follow the distortion
def _spot(h: int, w: int, row: float, col: float, sigma: float = 0.7) -> torch.Tensor:
    r = torch.arange(h, dtype=torch.float64)[:, None]
    c = torch.arange(w, dtype=torch.float64)[None, :]
    return torch.exp(-((r - row) ** 2 + (c - col) ** 2) / (2 * sigma**2)).float()


def test_keypoints_boxes_and_masks_move_with_the_distortion():
    h, w = 48, 64
    row, col = 6.0, 8.0  # near the corner, where 5 % barrel moves it by ~0.8 px
    x = _spot(h, w, row, col)[None, None].expand(1, 3, h, w).contiguous()
    mask = torch.zeros(1, 1, h, w)
    mask[..., 3:10, 5:12] = 1.0
    kp = torch.tensor([[[col, row]]])
    boxes = torch.tensor([[[[5.0, 3.0], [11.0, 3.0], [11.0, 9.0], [5.0, 9.0]]]])
    aug = _warp_only(-5.0, boundary="zero")
    pipe = KA.AugmentationSequential(aug, data_keys=["input", "mask", "keypoints", "bbox"])
    y, m, k, b = pipe(x, mask, kp, boxes)
    # the keypoint lands on the centroid of the warped spot (the image's own warp)
    img = y[0, 0].double()
    rr, cc = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    cen = torch.stack([(img * cc).sum() / img.sum(), (img * rr).sum() / img.sum()])
    moved = k[0, 0].double()
    assert float((moved - torch.tensor([col, row], dtype=torch.float64)).norm()) > 0.5  # it did move
    assert float((moved - cen).norm()) < 0.05
    # masks: labels stay labels (nearest), and move like the image
    assert set(torch.unique(m).tolist()) <= {0.0, 1.0}
    assert not torch.equal(m, mask)
    ys, xs = torch.nonzero(m[0, 0] > 0, as_tuple=True)
    # the box encloses the moved mask (its pixel centres), within the nearest-sampling half pixel
    x0, y0 = b[0, 0].amin(0).tolist()
    x1, y1 = b[0, 0].amax(0).tolist()
    assert x0 - 0.5 <= xs.min() and xs.max() <= x1 + 0.5 and y0 - 0.5 <= ys.min() and ys.max() <= y1 + 0.5
    # without distortion every target is untouched (the blur is not geometric)
    blur = RandomLensBlur(defocus=(1.0, 2.0), p=1.0, generator=torch.Generator().manual_seed(0))
    pipe2 = KA.AugmentationSequential(blur, data_keys=["input", "mask", "keypoints", "bbox"])
    _, m2, k2, b2 = pipe2(x, mask, kp, boxes)
    assert torch.equal(m2, mask) and torch.equal(k2, kp) and torch.equal(b2, boxes)


def test_gated_off_samples_keep_their_targets():
    aug = RandomLensBlur(defocus=0.0, coma=0.0, astigmatism=0.0, field_curvature=0.0, distortion=-5.0, p=0.5,
                         generator=torch.Generator().manual_seed(3))
    kp = torch.tensor([[[2.0, 2.0]]]).expand(8, 1, 2).contiguous()
    pipe = KA.AugmentationSequential(aug, data_keys=["input", "keypoints"])
    _, k = pipe(torch.rand(8, 1, 32, 32), kp)
    applied = aug._params["batch_prob"] > 0.5
    assert 0 < int(applied.sum()) < 8
    assert torch.equal(k[~applied], kp[~applied])
    assert bool((k[applied] != kp[applied]).any(-1).all())


def test_box_of_a_distorted_outline_encloses_its_distorted_points():
    aug = _warp_only(6.0)  # pincushion: edges bow outwards
    aug(torch.rand(1, 1, 40, 40))
    box = torch.tensor([[[[1.0, 2.0], [30.0, 2.0], [30.0, 12.0], [1.0, 12.0]]]])
    out = aug.apply_transform_box(Boxes(box), aug._params, aug.flags).data[0, 0]
    t = torch.linspace(0, 1, 101)
    edge = torch.stack([1.0 + 29.0 * t, torch.full_like(t, 2.0)], -1)[None]  # the top edge
    moved = aug._map_points(edge, aug._distortion_k(aug._params, (40, 40), 1), (40, 40))[0]
    assert float(moved[:, 1].min()) >= float(out[:, 1].min()) - 1e-3  # the bowed edge stays inside


# ----------------------------------------------------------------------------- precision, layout, compile
def test_autocast_bf16_computes_in_float32():
    x = torch.rand(2, 3, 32, 32)
    lens = blur_sizes_to_lens((32, 32), defocus=2.0, coma=1.0, astigmatism=1.0)
    ref = lens_blur(x, lens, PITCH)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = lens_blur(x, lens, PITCH)
        op = SpatiallyVaryingBlur(torch.rand(2, 2, 7, 7) / 49)
        got_op = op(x)
    assert got.dtype == torch.float32 and torch.equal(got, ref)
    assert torch.equal(got_op, op(x))


def test_channels_last_and_input_rank_are_kept():
    x = torch.rand(2, 3, 24, 20).contiguous(memory_format=torch.channels_last)
    lens = blur_sizes_to_lens((24, 20), defocus=2.0, coma=1.0)
    for y in (lens_blur(x, lens, PITCH), LensBlur({"defocus": 2.0, "coma": 1.0})(x),
              SpatiallyVaryingBlur(torch.rand(2, 2, 5, 5) / 25)(x)):
        assert y.is_contiguous(memory_format=torch.channels_last)
    chw = torch.rand(3, 24, 20)
    assert lens_blur(chw, lens, PITCH).shape == chw.shape
    assert LensBlur({"defocus": 2.0})(chw).shape == chw.shape
    assert RandomLensBlur(p=1.0, keepdim=True)(chw).shape == chw.shape  # kornia: keepdim=True keeps the rank
    assert RandomLensBlur(p=1.0)(chw).shape == (1,) + chw.shape  # kornia's default: BCHW out


@pytest.mark.slow  # ~1.5 s of dynamo tracing
def test_a_compiled_training_step_still_works():
    torch._dynamo.reset()
    conv = torch.nn.Conv2d(3, 3, 3, padding=1)
    aug = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))
    op = SpatiallyVaryingBlur(torch.rand(2, 2, 5, 5) / 25)

    def step(x):
        return (conv(op(aug(x))) ** 2).mean()

    x = torch.rand(2, 3, 24, 24)
    compiled = torch.compile(step, backend="eager")
    loss = compiled(x)
    loss.backward()
    assert conv.weight.grad is not None and torch.isfinite(loss)
    # the same draw run eagerly gives the same loss (the layer ran eagerly inside the compiled step)
    aug2 = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))
    ref = (conv(op(aug2(x))) ** 2).mean()
    assert torch.allclose(loss, ref)


# ----------------------------------------------------------------------------- workers
class _Info:
    def __init__(self, seed: int, dataset: object) -> None:
        self.seed, self.id, self.num_workers, self.dataset = seed, 0, 2, dataset


def test_a_worker_that_did_not_reseed_the_generator_warns(monkeypatch):
    aug = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))

    class Dataset:
        def __init__(self) -> None:
            self.transform = lambda x: aug(x)  # seed_worker cannot see into a lambda

    info = _Info(123, Dataset())
    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: info)
    seed_worker(0)
    with pytest.warns(RuntimeWarning, match="did not reseed"):
        aug(torch.rand(1, 1, 16, 16))
    aug.reseed(5)  # what the warning says to do
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        aug(torch.rand(1, 1, 16, 16))
    # a layer seed_worker can reach is reseeded and does not warn
    reachable = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))

    class Holder:
        def __init__(self) -> None:
            self.aug = reachable

    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: _Info(7, Holder()))
    seed_worker(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reachable(torch.rand(1, 1, 16, 16))


# ----------------------------------------------------------------------------- memory estimate
_PEAK_SCRIPT = """
import os, sys, torch
torch.set_num_threads(1)
from svblur.operator import SpatiallyVaryingBlur
k = torch.rand(4, 4, 31, 31); k /= k.sum((-1, -2), keepdim=True)
op = SpatiallyVaryingBlur(k, boundary="reflect")
op(torch.rand(1, 3, 64, 64))
x = torch.rand(1, 3, 2000, 2000)
est = op.plan(x.shape).est_peak_bytes
before = int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
y = op(x)
# VmHWM: this process's own high-water mark (ru_maxrss inherits the forking parent's at exec,
# so a large pytest process made it read its own size)
peak = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) * 1024
print(est, peak - before + x.numel() * 4)
"""


@pytest.mark.slow
@pytest.mark.cpu_only(reason="measures the CPU peak memory of a subprocess")
@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_plan_peak_bytes_is_in_bytes_and_close_to_the_measured_peak():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT], capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"}).stdout.split()
    est, measured = int(out[0]), int(out[1])
    assert est > 3 * 2000 * 2000 * 4 * 2  # bytes: more than the input and the output
    assert 0.7 < est / measured < 1.4, (est, measured)
