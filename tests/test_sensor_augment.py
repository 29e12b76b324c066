"""RandomSensor (kornia) and the camera profiles."""
from __future__ import annotations

import kornia.augmentation as K
import pytest
import torch

from svblur import RandomLensBlur
from svblur.sensor import (
    CAMERAS,
    RandomSensor,
    Sensor,
    camera_profile,
    camera_response,
    camera_sensor,
    flat_field_pairs,
    mosaic,
    photon_transfer,
)


def test_replay_reproducibility_and_per_sample_draws():
    x = torch.rand(6, 3, 24, 24, generator=torch.Generator().manual_seed(0))
    a = RandomSensor(iso=(100, 6400), exposure=(0.25, 1.0), p=1.0, generator=torch.Generator().manual_seed(3))
    y = a(x)
    p = {k: v.clone() for k, v in a._params.items()}
    assert torch.equal(a(x, params=p), y)  # replay, noise included
    b = RandomSensor(iso=(100, 6400), exposure=(0.25, 1.0), p=1.0, generator=torch.Generator().manual_seed(3))
    assert torch.equal(b(x), y)  # same generator seed, same draws
    assert p["iso"].unique().numel() == 6 and bool(((p["iso"] >= 100) & (p["iso"] <= 6400)).all())
    assert set(p["camera_index"].tolist()) <= set(range(len(CAMERAS)))
    same = RandomSensor(p=1.0, same_on_batch=True, generator=torch.Generator().manual_seed(0))
    same(x)
    assert same._params["iso"].unique().numel() == 1


def test_gate_leaves_samples_untouched_and_noise_grows_with_iso():
    x = torch.full((8, 1, 32, 32), 0.3)
    gated = RandomSensor(Sensor(2.0, 3.0, 30000, 512, 14), p=0.5, generator=torch.Generator().manual_seed(1))
    y = gated(x)
    keep = gated._params["batch_prob"] < 0.5
    assert bool(keep.any()) and bool((~keep).any())
    assert torch.equal(y[keep], x[keep]) and not torch.equal(y[~keep], x[~keep])
    s = Sensor(2.0, 3.0, 30000, 512, 14)
    lo = RandomSensor(s, iso=100, p=1.0, generator=torch.Generator().manual_seed(2))(x).std()
    hi = RandomSensor(s, iso=6400, p=1.0, generator=torch.Generator().manual_seed(2))(x).std()
    # the image scale is the saturation at each ISO: sd = sqrt(0.3 / sat) (shot noise) ~ 8x larger at 64x ISO
    assert float(hi / lo) == pytest.approx(8.0, rel=0.15)


def test_noise_after_blur_in_a_pipeline():
    """RandomLensBlur then RandomSensor: each pixel's variance over many captures of a blurred point
    source is its blurred mean (in electrons), the signature of noise applied after the blur."""
    s = Sensor(gain=1.0, read_noise=0.0, full_well=1e6, black_level=0, bit_depth=20)
    blur = RandomLensBlur(defocus=3.0, coma=0.0, astigmatism=0.0, field_curvature=0.0, p=1.0, boundary="zero")
    sense = RandomSensor(s, iso=100, p=1.0, generator=torch.Generator().manual_seed(5))
    pipe = K.AugmentationSequential(blur, sense)
    x = torch.zeros(300, 1, 17, 17)
    x[:, :, 8, 8] = 0.5
    y = pipe(x)
    mean_img = blur(x[:1])[0, 0]
    per_unit = s.saturation_electrons(100)
    var_e = y[:, 0].var(0) * per_unit**2
    mean_e = mean_img * per_unit
    bright = mean_e > 0.05 * float(mean_e.max())
    assert bright.sum() > 9  # the blur spread the point
    ratio = var_e[bright] / mean_e[bright]
    # 300 draws: each variance to sqrt(2/300) = 8 %; their mean over the bright pixels to ~2 %
    assert abs(float(ratio.mean()) - 1) < 0.06 and float((ratio - 1).abs().max()) < 0.4


@pytest.mark.parametrize("name", CAMERAS)
def test_camera_profiles(name):
    p = camera_profile(name)
    assert p.cfa in ("RGGB", "BGGR", "GRBG", "GBRG") and p.bit_depth == 14
    assert 0 <= p.black_level < p.white_level <= 2**14 - 1
    # the sensor built from the profile has the profile's gain: a photon-transfer fit of its flat fields
    # (mean against variance at base ISO) gives it back (96² pixels per pair, 6 levels: ~1 % error)
    s_pt = camera_sensor(name, cfa=False)
    sat_e = s_pt.saturation_electrons(p.base_iso)
    pairs, _ = flat_field_pairs(s_pt, [sat_e * f for f in (0.02, 0.05, 0.1, 0.2, 0.4, 0.7)], iso=p.base_iso,
                                size=96, generator=torch.Generator().manual_seed(1))
    assert photon_transfer(pairs, p.black_level).gain == pytest.approx(p.gain, rel=0.03)
    # the sensor clips where the raw does: twice the full well reads the white level, 90 % of it below
    s0 = camera_sensor(name, cfa=False)
    flat = torch.full((1, 1, 8, 8), 1.0, dtype=torch.float64)
    sat = s0.capture(2 * p.full_well * flat, iso=p.base_iso, generator=torch.Generator().manual_seed(0))
    assert bool((sat == p.white_level).all())
    below = s0.capture(0.9 * p.full_well * flat, iso=p.base_iso, generator=torch.Generator().manual_seed(0))
    assert float(below.max()) < p.white_level
    assert {"noise", "sensitivities", "levels"} <= set(p.sources)
    s = camera_sensor(name)
    # the ELD law at ISO 100 and the profile's read noise agree; it grows in DN with the ISO
    assert s.read_noise_electrons(100) == pytest.approx(p.read_noise, rel=1e-3)
    assert s.read_noise_dn(6400) > s.read_noise_dn(100)
    r = camera_response(name)
    assert r.names == ("R", "G", "B") and r.wavelengths.shape == (3, 5)
    order = r.wavelengths.mean(1)
    assert bool(order[2] < order[1] < order[0])  # blue < green < red
    with pytest.raises(ValueError, match="camera must be one of"):
        camera_profile("leica_m3")


def test_bad_arguments():
    with pytest.raises(ValueError, match="iso must have low <= high"):
        RandomSensor(iso=(800, 100))
    with pytest.raises(TypeError, match="sensors must hold"):
        RandomSensor([3.0])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="exposure must be a finite number > 0"):
        RandomSensor(exposure=0.0)


def test_fused_capture_equals_the_capture_then_develop():
    """Noise version 2 (the default): the fused pass per chunk (mosaic scaled to DN, capture, develop
    folded into the demosaic weights) gives what its parts give one after another, with the same
    inverse-CDF draws: Sensor.capture(normals="inverse_cdf") of the mosaicked electrons, then
    Sensor.develop. Float rounding may move a pixel across a DN boundary: at most a few, by one DN."""
    x = torch.rand(3, 3, 16, 20, generator=torch.Generator().manual_seed(0))
    aug = RandomSensor("nikon_d850", iso=(100, 6400), exposure=(0.05, 1.0), p=1.0,
                       generator=torch.Generator().manual_seed(1))
    aug(x)
    # stored parameters of version 2 (no shot_noise field) replay with the code that drew them
    p = {k: v for k, v in aug._params.items() if k != "shot_noise"}
    p["noise_version"] = torch.tensor([2])
    y = aug(x, params=p)
    s = aug.sensors[0]
    per_unit = torch.tensor([s.saturation_electrons(float(v)) for v in p["iso"]], dtype=torch.float64) * p["exposure"]
    pu = per_unit.float().reshape(-1, 1, 1, 1)
    gen = torch.Generator().manual_seed(int(p["noise_seed"]))
    raw = s.capture(mosaic(x, s.cfa) * pu, iso=p["iso"], generator=gen, normals="inverse_cdf")
    assert bool((raw - s.black_level < 25 / s.gain_at(6400)).any())  # some pixels took exact Poisson counts
    ref = s.develop(raw, iso=p["iso"], scale=pu.reshape(-1))
    step = (torch.tensor([s.gain_at(float(v)) for v in p["iso"]]) / pu.reshape(-1)).reshape(-1, 1, 1, 1)
    off = ((y - ref).abs() / step).double()
    assert float(off.max()) < 1.01 and float((off > 1e-3).double().mean()) < 0.01
    # the previous stream: parameters without a version replay as version 1 (torch.randn), as normals="randn" draws
    old = {k: v for k, v in p.items() if k != "noise_version"}
    v1 = RandomSensor("nikon_d850", iso=(100, 6400), exposure=(0.05, 1.0), p=1.0, normals="randn",
                      generator=torch.Generator().manual_seed(1))
    y1 = v1(x)
    assert int(v1._params["noise_version"]) == 1 and torch.equal(aug(x, params=old), y1)
    assert not torch.equal(y1, y)
    with pytest.raises(ValueError, match="noise_version"):
        aug(x, params={**p, "noise_version": torch.tensor([7])})
    with pytest.raises(ValueError, match="must be finite"):
        aug(torch.full_like(x, float("nan")))


def test_fused_capture_follows_the_photon_transfer_line():
    """Flat fields through RandomSensor's fused path: the temporal variance per pixel (electrons) is
    the Poisson-Gaussian law ē + σ_r² of the camera at each sample's ISO, within 3 sigma of the estimate."""
    x = torch.full((6, 3, 64, 64), 0.3)
    aug = RandomSensor("canon_5d4", iso=(100, 6400), p=1.0, generator=torch.Generator().manual_seed(4))
    y = aug(x)
    p, s = aug._params, aug.sensors[0]
    for i in range(6):
        iso = float(p["iso"][i])
        sat = s.saturation_electrons(iso)
        e = y[i, 0, ::2, ::2].double() * sat  # red pixels: sampled, not interpolated
        var = e.var() - s.gain_at(iso) ** 2 / 12  # quantisation
        expected = 0.3 * sat + s.read_noise_electrons(iso) ** 2
        assert float(e.mean()) == pytest.approx(0.3 * sat, rel=0.01)
        assert float(var) == pytest.approx(expected, rel=3 * (2 / e.numel()) ** 0.5)
