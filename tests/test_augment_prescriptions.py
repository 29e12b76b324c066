"""RandomLensBlur / LensBlur with real-lens prescriptions: draws, replay, to_lens vs real rays, colour."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import Lens, presets
from svblur.augmentation import LensBlur, RandomLensBlur
from svblur.augmentation.prescriptions import shift_and_stop

pytestmark = pytest.mark.cpu_only(reason="real-ray kernels are traced on the CPU by design (docs/real_rays.md)")


@pytest.fixture(scope="module")
def cooke():
    return presets.cooke_triplet()


@pytest.fixture(scope="module")
def singlet():
    return presets.table2_singlet()


def _layer(lenses, seed=0, **kw):
    kw.setdefault("pixel_pitch", 0.01)
    kw.setdefault("p", 1.0)
    return RandomLensBlur(lenses=lenses, generator=torch.Generator().manual_seed(seed), **kw)


def _centroid(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column centroids over the last two axes."""
    h, w = img.shape[-2:]
    r = torch.arange(h, dtype=img.dtype)
    c = torch.arange(w, dtype=img.dtype)
    tot = img.sum((-1, -2))
    return (img.sum(-1) * r).sum(-1) / tot, (img.sum(-2) * c).sum(-1) / tot


def _edge_pitch(prescription, n: int) -> float:
    """Pixel pitch that puts the image corner of an n x n image at the lens's full paraxial field."""
    return float(prescription.paraxial().chief.y_sensor) / math.hypot((n - 1) / 2, (n - 1) / 2)


# -- draws -------------------------------------------------------------------------------------------
def test_same_seed_same_draws_and_images(cooke):
    x = torch.rand(4, 1, 24, 24, generator=torch.Generator().manual_seed(1))
    kw = dict(sensor_shift=(-0.3, 0.3), aperture_scale=(0.5, 1.0))
    a, b = _layer(cooke, seed=3, **kw), _layer(cooke, seed=3, **kw)
    ya, yb = a(x), b(x)
    for k in ("prescription_index", "sensor_shift", "aperture_scale"):
        assert torch.equal(a._params[k], b._params[k])
    assert torch.equal(ya, yb)
    c = _layer(cooke, seed=4, **kw)
    c(x)
    assert not torch.equal(c._params["sensor_shift"], a._params["sensor_shift"])


def test_draws_are_per_sample_within_the_ranges(cooke):
    aug = _layer(cooke, sensor_shift=(0.1, 0.4), aperture_scale={"loguniform": (0.5, 1.0)})
    x = torch.rand(1, 1, 24, 24, generator=torch.Generator().manual_seed(2)).expand(6, 1, 24, 24).contiguous()
    y = aug(x)
    shift, scale = aug._params["sensor_shift"], aug._params["aperture_scale"]
    assert shift.dtype == torch.float64 and shift.unique().numel() == 6 and scale.unique().numel() == 6
    assert bool(((shift >= 0.1) & (shift <= 0.4)).all()) and bool(((scale >= 0.5) & (scale <= 1.0)).all())
    # identical inputs, different lenses: every pair of outputs differs
    diffs = [(y[i] - y[j]).abs().max().item() for i in range(6) for j in range(i)]
    assert min(diffs) > 1e-4


def test_replay_is_bit_identical_to_lens_and_real_rays(cooke):
    x = torch.rand(2, 1, 20, 20, generator=torch.Generator().manual_seed(3))
    for model in (None, "real_rays"):
        extra = {} if model is None else {"model": model, "grid": 2}
        aug = _layer(cooke, sensor_shift=(-0.2, 0.2), aperture_scale=(0.6, 1.0), **extra)
        y = aug(x)
        params = {k: v.clone() for k, v in aug._params.items()}
        aug(torch.rand_like(x))  # a new draw in between
        assert torch.equal(aug(x, params=params), y)


def test_same_on_batch_and_p(cooke):
    x = torch.rand(1, 1, 20, 20, generator=torch.Generator().manual_seed(4)).expand(3, 1, 20, 20).contiguous()
    aug = _layer(cooke, sensor_shift=(-0.3, 0.3), aperture_scale=(0.5, 1.0), same_on_batch=True)
    y = aug(x)
    assert aug._params["sensor_shift"].unique().numel() == 1
    assert torch.equal(y[0], y[1]) and torch.equal(y[0], y[2]) and not torch.equal(y[0], x[0])
    off = _layer(cooke, sensor_shift=(-0.3, 0.3), p=0.0)
    assert torch.equal(off(x), x)
    x3 = x.expand(3, 3, 20, 20).contiguous()
    assert torch.equal(_layer(cooke, sensor_shift=(-0.3, 0.3), channels="rgb", p=0.0)(x3), x3)  # no colour either
    half = _layer(cooke, seed=5, sensor_shift=(0.2, 0.3), p=0.5)
    x8 = torch.rand(8, 1, 16, 16, generator=torch.Generator().manual_seed(6))
    y8 = half(x8)
    gate = half._params["batch_prob"] > 0.5
    assert 0 < int(gate.sum()) < 8
    for i in range(8):
        assert torch.equal(y8[i], x8[i]) != bool(gate[i])


def test_pool_of_prescriptions_draws_each(cooke, singlet):
    pool = [cooke, cooke.scaled(0.5)]
    aug = _layer(pool, sensor_shift=(-0.1, 0.1), seed=7)
    aug(torch.rand(8, 1, 16, 16))
    idx = aug._params["prescription_index"]
    assert set(idx.tolist()) == {0, 1}
    assert aug.prescription_pool.prescription(aug._params, int(torch.nonzero(idx == 1)[0])).surfaces[0].radius == \
        pytest.approx(cooke.surfaces[0].radius * 0.5)


# -- the to_lens path is LensBlur of the to_lens lens -----------------------------------------------------
@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_to_lens_path_equals_lens_blur_of_the_drawn_lens(cooke):
    """Bit-identical to LensBlur of the drawn lenses (the batch shares one grid and K, so the reference is the
    stacked lens; one sample alone may get a smaller K, which cuts tails beyond n_sigma)."""
    aug = _layer(cooke, sensor_shift=(-0.3, 0.3), aperture_scale=(0.5, 1.2))
    x = torch.rand(3, 2, 24, 24, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    y = aug(x)
    lenses = [shift_and_stop(cooke, float(aug._params["sensor_shift"][i]),
                             float(aug._params["aperture_scale"][i])).to_lens() for i in range(3)]
    ref = LensBlur(Lens.stack(lenses), 0.01, options=aug.options)(x)
    assert torch.equal(y, ref) and not torch.equal(y, x)
    fixed = aug.options.replace(kernel_size=aug.last_plan.kernel_size, grid=aug.last_plan.grid)
    for i in range(3):  # alone, with the batch's K and grid: the same image
        torch.testing.assert_close(LensBlur(lenses[i], 0.01, options=fixed)(x[i : i + 1]), y[i : i + 1],
                                   rtol=1e-12, atol=1e-12)


def test_aperture_scale_and_sensor_shift_act_on_the_prescription(cooke):
    p = shift_and_stop(cooke, 0.25, 0.5)
    assert float(p.image_distance) == pytest.approx(float(cooke.image_distance) + 0.25, abs=1e-12)
    radius = float(cooke.paraxial().entrance_pupil.radius)
    assert float(p.paraxial().entrance_pupil.radius) == pytest.approx(0.5 * radius, rel=1e-12)
    # the to_lens lens: Z2 moves with the sensor, R with the aperture (seidel.to_lens)
    base, moved = cooke.to_lens(), p.to_lens()
    assert float(moved.z2 - base.z2) == pytest.approx(0.25, abs=1e-9)
    assert float(moved.aperture_radius / base.aperture_radius) == pytest.approx(0.5, rel=1e-12)


# -- colour ----------------------------------------------------------------------------------------
def test_rgb_channels_separate_at_the_field_edge(singlet):
    """Lateral colour: channel centroids differ at the corner (by the per-channel kernels' centroids), not on axis."""
    n = 33  # a 3x3 grid puts nodes on pixels 5, 16, 27
    pitch = _edge_pitch(singlet, n)
    aug = _layer(singlet, pixel_pitch=pitch, model="real_rays", channels="rgb", grid=3)
    x = torch.zeros(1, 3, n, n, dtype=torch.float64)
    x[..., 27, 27] = 1.0
    x[..., 16, 16] = 1.0
    y = aug(x)
    fld = aug.prescription_pool.last_fields[0]
    assert tuple(fld.kernels.shape[:3]) == (3, 3, 3)
    rc, _ = _centroid(y[0, :, 20:, 20:])
    r0, _ = _centroid(y[0, :, 10:22, 10:22])
    k = fld.kernels[:, 2, 2].to(torch.float64)
    kc, _ = _centroid(k)
    assert float((r0 - r0[1]).abs().max()) < 1e-9  # on axis: no lateral colour
    split = float(rc[0] - rc[2])  # red minus blue, px
    assert abs(split) > 0.03
    # the image's split is the node kernels' split (the warp is common to all channels); 0.005 px covers the
    # kernel interpolation over the ~0.1 px the warp moves the point
    assert split == pytest.approx(float(kc[0] - kc[2]), abs=5e-3)
    # the sign of the paraxial lateral colour: blue images closer to the axis than red for this singlet
    pool = aug.prescription_pool
    lam = pool.channel_wavelengths()
    assert lam is not None
    mag = [float(singlet.paraxial(v).chief.y_sensor) for v in lam]
    assert math.copysign(1.0, split) == math.copysign(1.0, mag[0] - mag[2])

    # the to_lens path: axial colour per channel lens, lateral colour by the paraxial magnification; it agrees
    # with the real rays' split within 25 % (third order vs exact, measured 0.066 vs 0.068 px)
    cheap = _layer(singlet, pixel_pitch=pitch, channels="rgb")
    yc = cheap(x)
    rcc, _ = _centroid(yc[0, :, 20:, 20:])
    assert float(rcc[0] - rcc[2]) == pytest.approx(split, rel=0.25)
    lens, m = cheap.prescription_pool.lenses(cheap._params, 1)
    assert tuple(lens.batch_shape) == (1, 3) and m is not None
    torch.testing.assert_close(m[0], torch.tensor(mag, dtype=torch.float64) / float(singlet.paraxial().chief.y_sensor))


def test_lens_blur_with_prescription_and_rgb(singlet):
    n = 17
    pitch = _edge_pitch(singlet, n)
    x = torch.rand(1, 3, n, n, generator=torch.Generator().manual_seed(9))
    y = LensBlur(singlet, pitch, channels="rgb")(x)
    assert y.shape == x.shape and torch.isfinite(y).all()
    with pytest.raises(ValueError, match="channels"):
        LensBlur(singlet, pitch, channels="rgb")(x[:, :2])


# -- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"aperture_scale": (1.0, 0.5)}, "aperture_scale"),
        ({"aperture_scale": 0.0}, "aperture_scale"),
        ({"aperture_scale": (0.5, 8.0)}, "aperture_scale"),
        ({"aperture_scale": {"uniform": (0.5, 1.0), "p": 0.5}}, "aperture_scale"),
        ({"sensor_shift": (0.3, -0.3)}, "sensor_shift"),
        ({"sensor_shift": (-500.0, 0.0)}, "sensor_shift"),
        ({"sensor_shift": (-50.0, 0.0)}, "sensor_shift"),  # the Cooke sensor is 42.2 mm behind the last vertex
        ({"defocus": (0.0, 1.0)}, "defocus"),
        ({"coma": 0.5}, "coma"),
        ({"pixel_pitch": None}, "pixel_pitch"),
        ({"channels": "cmyk"}, "channels"),
        ({"ray_aiming": "sideways"}, "ray_aiming"),
    ],
)
def test_bad_arguments_name_the_parameter(cooke, kwargs, name):
    kw = {"pixel_pitch": 0.01, **kwargs}
    with pytest.raises(ValueError, match=name):
        RandomLensBlur(lenses=cooke, **kw)


def test_real_lens_arguments_need_prescriptions():
    for kw in ({"sensor_shift": (0.0, 0.1)}, {"aperture_scale": 0.5}, {"channels": "rgb"}, {"model": "real_rays"}):
        with pytest.raises(ValueError, match="Prescription"):
            RandomLensBlur(**kw)


def test_params_of_another_batch_are_refused(cooke):
    aug = _layer(cooke, sensor_shift=(-0.1, 0.1))
    aug(torch.rand(3, 1, 16, 16))
    with pytest.raises(ValueError, match="batch"):
        aug(torch.rand(2, 1, 16, 16), params=aug._params)


# -- svblur-simulate: real rays with colour --------------------------------------------------------------
def test_simulate_real_rays_rgb_records_and_rebuilds(tmp_path, singlet):
    import json

    import imageio.v3 as iio
    import numpy as np

    from svblur import simulate
    from svblur.field import PSFField
    from svblur.simulate import LensSpecError, load_lens_spec, main, rebuild_from_sidecar

    src = tmp_path / "in"
    src.mkdir()
    img = np.random.default_rng(3).integers(0, 256, (17, 23, 3), dtype=np.uint8)
    iio.imwrite(src / "a.png", img)
    iio.imwrite(src / "g.png", img[..., 0])
    render = {"model": "real_rays", "grid": [2, 2], "channels": "rgb"}
    lens_file = tmp_path / "lens.json"
    lens_file.write_text(json.dumps({"prescription": {**singlet.to_dict(), "defocus": 0.02}, "render": render}))
    out = tmp_path / "out"
    assert main([str(src), str(out), "--lens", str(lens_file), "--quiet"]) == 1  # the grey picture fails
    side = json.loads((out / "a.png.json").read_text())
    assert side["render"]["channels"] == "rgb" and side["plan"]["channels"] == ["R", "G", "B"]
    assert not (out / "g.png.json").exists()
    blurred = np.asarray(iio.imread(out / "a.png"))
    assert np.array_equal(rebuild_from_sidecar(out / "a.png.json", src / "a.png"), blurred)
    # it is the per-channel real-ray field of the prescription with the sensor 0.02 mm back
    moved = simulate.shift_sensor(singlet, 0.02)
    x = torch.from_numpy(img.astype(np.float32) / 255).permute(2, 0, 1)[None]
    fld = PSFField(moved, (17, 23), side["pixel_pitch"], grid=(2, 2), kernel_size=side["plan"]["kernel_size"],
                   model="real_rays", channels="rgb")
    expect = np.clip(np.rint(fld.apply(x, boundary=side["render"].get("boundary", "reflect"))[0]
                             .permute(1, 2, 0).numpy() * 255), 0, 255).astype(np.uint8)
    assert np.array_equal(blurred, expect)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"prescription": singlet.to_dict(), "render": {**render, "channels": "cmy"}}))
    with pytest.raises(LensSpecError, match="channels"):
        load_lens_spec(bad)


def test_pickles_for_dataloader_workers(cooke):
    import pickle

    aug = _layer(cooke, sensor_shift=(0.1, 0.3), model="real_rays", grid=2)
    x = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(10))
    y = aug(x)
    copy = pickle.loads(pickle.dumps(aug))
    assert torch.equal(copy(x, params=aug._params), y)


def test_real_rays_targets_follow_the_real_chief_ray():
    """Keypoints move to where the real chief ray lands (trace_rays), not to the third-order distortion's point."""
    import kornia.augmentation as K

    from svblur.lenses.raytrace import trace_rays

    lens = presets.double_gauss()
    n = 48
    pitch = _edge_pitch(lens, n)
    aug = _layer(lens, pixel_pitch=pitch, model="real_rays", grid=2, kernel_size=3)
    pipe = K.AugmentationSequential(aug, data_keys=["input", "keypoints", "mask"])
    c = (n - 1) / 2.0
    pts = torch.tensor([[[c, c], [c + 20.0, c], [c + 16.0, c + 15.0]]])
    mask = torch.zeros(1, 1, n, n)
    mask[..., 5:10, 40:45] = 1.0
    _, kp, moved_mask = pipe(torch.rand(1, 1, n, n), pts, mask)
    s = (pts[0] - c).to(torch.float64) * pitch  # paraxial sensor points (x, y), mm
    rho = torch.sqrt((s * s).sum(-1))
    zero = torch.zeros(1, dtype=torch.float64)
    with torch.no_grad():
        tr = trace_rays(lens, 0.0, rho, plane="sensor", ray_aiming="real", pupil=(zero, zero),
                        wavelengths=torch.tensor([lens.wavelength], dtype=torch.float64))
    scale = torch.where(rho > 0, tr.chief_y[..., 0] / torch.where(rho > 0, rho, torch.ones_like(rho)), 1.0)
    expect = s * scale[:, None] / pitch + c
    torch.testing.assert_close(kp[0].to(torch.float64), expect, atol=2e-3, rtol=0)
    assert float((kp[0, 1, 0] - pts[0, 1, 0]).abs()) > 0.03  # moved (0.056 px barrel here), not the identity
    assert 0 < float(moved_mask.sum()) and torch.equal(moved_mask.unique(), torch.tensor([0.0, 1.0]))


def test_a_lens_to_lens_cannot_model_is_refused_at_construction_pointing_to_real_rays():
    from svblur.lenses import Prescription

    d = presets.plano_convex().to_dict()
    d["surfaces"][-1]["material"] = 1.33  # image space in water: the paper's model assumes air
    wet = Prescription.from_dict(d)
    with pytest.raises(ValueError, match=r"lenses\[0\].*real_rays"):
        RandomLensBlur(lenses=wet, pixel_pitch=0.01)
    RandomLensBlur(lenses=wet, pixel_pitch=0.01, model="real_rays")  # accepted


# -- model= reads the PSF-model catalogue, as PSFField(prescription) does (issue 17) -----------------------
@pytest.mark.filterwarnings("ignore::svblur.psf.diffraction.DiffractionSamplingWarning")  # K = 5: equality only
def test_real_pupil_diffraction_is_psf_field_of_the_draw_and_replays(cooke, monkeypatch):
    """model="diffraction" on prescriptions is each draw's PSFField(prescription, model="diffraction") (the real
    exit pupil), bit for bit; replay is bit-identical; the old meaning (Hopkins on to_lens()) warns once."""
    from svblur import PSFField
    from svblur.augmentation import prescriptions

    monkeypatch.setattr(prescriptions, "_WARNED", set())
    with pytest.warns(DeprecationWarning, match="real exit pupil") as rec:
        aug = _layer(cooke, sensor_shift=(-0.1, 0.1), aperture_scale=0.3, model="diffraction", grid=(1, 1),
                     kernel_size=5)
    assert rec[0].filename == __file__  # stacklevel: the user's call
    assert aug.prescription_pool.model == "diffraction" and aug.prescription_pool.traces
    assert "model='diffraction'" in repr(aug) and "diffraction (each sample's PSFField)" in repr(aug)
    x = torch.rand(1, 1, 8, 10, generator=torch.Generator().manual_seed(11))
    y = aug(x)
    pres = aug.prescription_pool.prescription(aug._params, 0)
    ref = PSFField(pres, (8, 10), 0.01, grid=(1, 1), kernel_size=5, model="diffraction",
                   **dict(aug.options.psf_kwargs)).apply(x, boundary=aug.options.boundary)
    assert torch.equal(y, ref) and not torch.equal(y, x)
    assert aug.prescription_pool.last_fields[0].model == "diffraction"
    assert torch.equal(aug(x, params={k: v.clone() for k, v in aug._params.items()}), y)
    import warnings
    with warnings.catch_warnings():  # once per cause, not per layer
        warnings.simplefilter("error")
        again = _layer(cooke, options=aug.options.replace(model="diffraction"))
    assert again.prescription_pool.model == "diffraction"  # options= names it with the same meaning


def test_third_order_models_run_on_to_lens_and_bad_names_list_the_prescription_models(cooke):
    aug = _layer(cooke, sensor_shift=(-0.3, 0.3), model="gaussian")
    assert aug.prescription_pool.model == "to_lens" and aug.options.model == "gaussian"
    x = torch.rand(2, 1, 16, 16, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    y = aug(x)
    assert aug.last_plan.model == "gaussian"
    lenses = [shift_and_stop(cooke, float(s), 1.0).to_lens() for s in aug._params["sensor_shift"]]
    assert torch.equal(y, LensBlur(Lens.stack(lenses), 0.01, options=aug.options)(x))
    assert _layer(cooke).prescription_pool.model == "to_lens"  # the default stays the batched renderer
    with pytest.raises(ValueError, match=r"model must be one of .*'diffraction'.*'real_rays'.* for prescription "
                                         r"optics.*got 'real_ray'"):
        _layer(cooke, model="real_ray")
    with pytest.raises(ValueError, match="'to_lens', 'diffraction', 'real_rays'"):
        prescriptions_pool(cooke, model="gaussian")


def prescriptions_pool(lenses, **kw):
    from svblur.augmentation.prescriptions import PrescriptionPool
    return PrescriptionPool(lenses, 0.01, **kw)
