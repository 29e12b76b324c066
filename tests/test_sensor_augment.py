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


# -- noise version 3: the fused capture on the CFA phase planes ---------------------------------------

def _raw_from_developed(y, sensor, iso, per_unit):
    """The raw mosaic (DN) behind a developed capture: every pixel's own colour, times P/g, plus black."""
    from svblur.sensor import cfa_channel_map
    idx = cfa_channel_map(sensor.cfa, y.shape[-2], y.shape[-1])
    own = y.gather(1, idx.expand(y.shape[0], 1, *idx.shape)).double()
    g = torch.tensor([sensor.gain_at(float(v)) for v in iso], dtype=torch.float64).reshape(-1, 1, 1, 1)
    return (own * per_unit.reshape(-1, 1, 1, 1) / g + sensor.black_level).round()


@pytest.mark.parametrize(("cfa", "version", "size"), [("RGGB", 4, (12, 18)), ("GBRG", 4, (11, 17)),
                                                      ("RGGB", 3, (12, 18)), ("GBRG", 3, (12, 18))])
def test_fused_paths_equal_their_model_and_do_not_depend_on_the_chunks(cfa, version, size, monkeypatch):
    """Versions 4 (the default; any size) and 3 (replayed; even sizes), shot_noise="gaussian", are,
    pixel by pixel, the model they state: the mosaic in electrons ē, e = ē + sqrt(ē + σ_r²)·z with the
    inverse-CDF normals drawn in sample order over the mosaic in raster order (version 4) or over the
    four phase planes (version 3), DN = clip(round(e/g + black), 0, top), then Sensor.develop (bilinear
    demosaic). Float rounding may move a pixel across a DN boundary (rarely, by one DN). Chunks of any
    size give the same stream."""
    import svblur.sensor.augment as augment
    from svblur.sensor.normals import standard_normal

    s = Sensor(2.0, 3.0, 30000, 512, 14, cfa=cfa, adc_noise=0.5)
    h, w = size
    x = torch.rand(5, 3, h, w, generator=torch.Generator().manual_seed(0)) * 3  # some pixels clip
    aug = RandomSensor(s, iso=(100, 6400), exposure=(0.2, 1.0), p=1.0, generator=torch.Generator().manual_seed(1))
    y = aug(x)
    p = aug._params
    assert int(p["noise_version"]) == 4 and int(p["shot_noise"]) == 0
    if version == 3:
        p = {**p, "noise_version": torch.tensor([3])}
        y = aug(x, params=p)
    per_unit = torch.tensor([s.saturation_electrons(float(v)) for v in p["iso"]], dtype=torch.float64) * p["exposure"]
    pu = per_unit.float().reshape(-1, 1, 1, 1)
    mean = mosaic(x, cfa) * pu
    gen = torch.Generator().manual_seed(int(p["noise_seed"]))
    if version == 4:
        z = standard_normal((5, 1, h, w), generator=gen)
    else:
        z_planes = standard_normal((5, 4, h // 2, w // 2), generator=gen)
        z = torch.empty_like(mean)
        for k in range(4):
            z[:, 0, k // 2::2, k % 2::2] = z_planes[:, k]
    g = torch.tensor([s.gain_at(float(v)) for v in p["iso"]]).reshape(-1, 1, 1, 1)
    read = torch.tensor([s.read_noise_electrons(float(v)) for v in p["iso"]]).reshape(-1, 1, 1, 1)
    top = torch.clamp((s.full_well / g + s.black_level).round(), max=s.max_code)
    e = mean + (mean + read**2).sqrt() * z
    raw = torch.minimum((e / g + s.black_level).round().clamp_min(0), top)
    assert bool((raw == top).any())  # the clip at the top acted
    ref = s.develop(raw, iso=p["iso"], scale=pu.reshape(-1))
    off = ((y - ref).abs() / (g / pu)).double()  # in DN; float32 rounding of ~1e4 DN is ~1e-3 DN
    assert float(off.max()) < 1.01 and float((off > 0.02).double().mean()) < 0.01
    # one sample per chunk (version 4 on an odd size: 4 samples, whole 64-bit words of normals)
    monkeypatch.setattr(augment, "_PLANAR_BLOCK_PIXELS", h * w)
    monkeypatch.setattr(augment, "_ROWS_BLOCK_PIXELS", h * w)
    assert torch.equal(aug(x, params=p), y)


def test_planes_and_rows_demosaic_equal_the_bilinear_demosaic():
    """Both fused layouts against the reference (_bilinear of mosaic(x)·scale): the mosaic exactly (the
    phase planes' 64-bit-word reads in float32 and strided reads in float64; the image layout's 0/1
    lerp), the demosaic up to float rounding, every Bayer order; the image layout also at odd sizes and
    for a chunk written into the middle of the batch's output."""
    from svblur.sensor.mosaic import (
        _bilinear,
        _bilinear_planes_into,
        _mosaic_planes_into,
        _mosaic_rows_into,
        _RowsDemosaic,
    )

    for dt, tol in ((torch.float32, 1e-6), (torch.float64, 1e-14)):
        for cfa in ("RGGB", "BGGR", "GRBG", "GBRG"):
            tile = ["RGB".index(c) for c in cfa]
            for h, w in ((2, 2), (4, 6), (10, 8), (3, 5), (7, 2), (2, 9)):
                x = torch.rand(3, 3, h, w, dtype=dt, generator=torch.Generator().manual_seed(h * w))[1:]
                scale = torch.tensor([0.5, 2.0], dtype=dt).reshape(2, 1, 1, 1)
                ref = _bilinear(mosaic(x, cfa) * scale, cfa)
                if h % 2 == 0 and w % 2 == 0:
                    planes = torch.empty(2, 4, h // 2, w // 2, dtype=dt)
                    _mosaic_planes_into(x, cfa, scale, planes)
                    for k in range(4):
                        assert torch.equal(planes[:, k], x[:, tile[k], k // 2::2, k % 2::2] * scale[:, 0])
                    out = torch.empty(2, 3, h, w, dtype=dt)
                    _bilinear_planes_into(planes, cfa, torch.empty(2, 6, h // 2, w // 2, dtype=dt), out)
                    assert torch.allclose(out, ref, rtol=0, atol=tol), (cfa, h, w)
                raw = torch.empty(3, h, w, dtype=dt)  # a chunk buffer of 3 samples, 2 of them used
                _mosaic_rows_into(x, cfa, scale, raw[:2])
                assert torch.equal(raw[:2], (mosaic(x, cfa) * scale)[:, 0]), (cfa, h, w)
                out = torch.zeros(4, 3, h, w, dtype=dt)
                _RowsDemosaic(raw, torch.empty_like(raw), torch.empty_like(raw), cfa, out).run(1, 2)
                assert torch.allclose(out[1:3], ref, rtol=0, atol=tol), (cfa, h, w)
                assert not out[0].any() and not out[3].any()


@pytest.mark.parametrize("iso", [100, 800, 6400])
def test_default_path_photon_transfer_recovers_gain_and_read_noise(iso):
    """Flat-field pairs through RandomSensor's default (heteroscedastic Gaussian shot noise): the
    photon-transfer fit gives back the gain at that ISO and the input-referred read noise within 2 %
    (mean and variance are the Poisson-Gaussian's exactly)."""
    s = Sensor(2.0, 3.0, 30000, 512, 14, cfa="RGGB", adc_noise=0.5)
    fractions = torch.tensor([0.0, 0.02, 0.05, 0.1, 0.2, 0.4, 0.7], dtype=torch.float64)
    x = fractions.float().repeat_interleave(2).reshape(-1, 1, 1, 1).expand(-1, 3, 160, 160).contiguous()
    aug = RandomSensor(s, iso=iso, p=1.0, generator=torch.Generator().manual_seed(iso))
    y = aug(x)
    per_unit = torch.full((x.shape[0],), s.saturation_electrons(iso), dtype=torch.float64)
    raw = _raw_from_developed(y, s, aug._params["iso"], per_unit)
    fit = photon_transfer(raw.reshape(len(fractions), 2, 1, 160, 160), s.black_level)
    assert fit.gain == pytest.approx(s.gain_at(iso), rel=0.02)
    assert fit.read_noise == pytest.approx(s.read_noise_electrons(iso), rel=0.02)


def test_auto_shot_noise_draws_exact_counts_in_the_dark():
    """shot_noise="auto": below 25 e- the electrons are Poisson counts (with no read noise, whole
    electrons: at 0.25 e-/DN every fourth code, the discrete comb), P(0) = exp(-ē); "gaussian" fills
    the codes between. Above 25 e- the two modes draw the same normals (their own stream for the
    counts), so a bright flat field is the same image in both."""
    s = Sensor(0.25, 0.0, 100000, 64, 16, cfa="RGGB")
    sat = s.saturation_electrons(100)
    x = torch.full((2, 3, 64, 64), 4.0 / sat)
    kw = dict(iso=100, p=1.0)
    auto = RandomSensor(s, shot_noise="auto", generator=torch.Generator().manual_seed(0), **kw)
    gauss = RandomSensor(s, generator=torch.Generator().manual_seed(0), **kw)
    e_auto = _raw_from_developed(auto(x), s, auto._params["iso"], torch.full((2,), sat)) - s.black_level
    e_gauss = _raw_from_developed(gauss(x), s, gauss._params["iso"], torch.full((2,), sat)) - s.black_level
    assert int(auto._params["shot_noise"]) == 1 and int(gauss._params["shot_noise"]) == 0
    counts, codes = e_auto * 0.25, e_gauss * 0.25  # electrons
    assert torch.equal(counts, counts.round())
    assert float((codes != codes.round()).double().mean()) > 0.5
    n = counts.numel()
    for v in (counts, codes):  # mean 4, variance 4 (plus the quantisation's 1/12 DN² for the Gaussian)
        assert float(v.mean()) == pytest.approx(4.0, abs=3 * (4 / n) ** 0.5)
        assert float(v.var()) == pytest.approx(4.0, rel=3 * (2 / n) ** 0.5 + 0.01)
    p0 = float((counts == 0).double().mean())
    assert p0 == pytest.approx(float(torch.exp(torch.tensor(-4.0))), abs=3 * (0.0183 / n) ** 0.5)
    bright = torch.full((2, 3, 32, 32), 200.0 / sat)
    a2 = RandomSensor(s, shot_noise="auto", generator=torch.Generator().manual_seed(3), **kw)
    g2 = RandomSensor(s, generator=torch.Generator().manual_seed(3), **kw)
    assert torch.equal(a2(bright), g2(bright))


def test_clip_bounds_skip_only_what_cannot_act():
    """The clips skipped by clip_bounds_hold change nothing: the capture with every clip equals the one
    without the clips it proves idle; its lower bound is the brute-force minimum of ē - z_max·sqrt(ē + σ²)
    over ē >= 0 at the table's largest |z|; a sensor whose black level is within the read noise keeps its
    clip at 0."""
    from svblur.sensor.noise import DevelopConstants, _normal_bound, clip_bounds_hold, gaussian_developed_
    from svblur.sensor.normals import normal_quantile_table

    z = _normal_bound()
    assert z >= float(normal_quantile_table().abs().max()) and 4.32 < z < 4.33  # covers the float32 table
    grid = torch.linspace(0, 100, 200001, dtype=torch.float64)
    for rv in (0.25, 4.0, 9.0, 100.0):  # both branches of the closed-form minimum
        brute = float((grid - z * (grid + rv).sqrt()).min())
        low_e = -z * z / 4 - rv if rv <= z * z / 4 else -z * rv**0.5
        assert brute == pytest.approx(low_e, abs=1e-6)
        # the bound decides the flag: a black level just above / below -low_e/g (with the 1 DN margin)
        assert clip_bounds_hold(rv, 1.0, -low_e + 1.01, 1e9, 0.0)[0] and not clip_bounds_hold(rv, 1.0, -low_e + 0.99,
                                                                                                 1e9, 0.0)[0]
    assert clip_bounds_hold(9.0, 2.0, 512, 15000, 1000.0) == (True, True)
    assert clip_bounds_hold(9.0, 2.0, 2, 15000, None) == (False, False)
    top_e = 1000.0 + z * (1000.0 + 9.0) ** 0.5  # the largest electrons of a 1000 e- pixel
    assert clip_bounds_hold(9.0, 2.0, 512, top_e / 2 + 1.01, 1000.0)[1]
    assert not clip_bounds_hold(9.0, 2.0, 512, top_e / 2 + 0.99, 1000.0)[1]
    q0 = torch.linspace(0, 1000, 4096).reshape(1, 1, 64, 64)
    c = DevelopConstants(*(torch.tensor(v).reshape(1, 1, 1, 1) for v in (9.0, 0.5, 512.0, -512.0, 15000.0, 0.01, 3.0)))
    outs = []
    for flags in ((True, True), clip_bounds_hold(9.0, 2.0, 512, 15000, 1000.0)):
        outs.append(gaussian_developed_(q0.clone(), c, normals=torch.empty_like(q0), scratch=torch.empty_like(q0),
                                        generator=torch.Generator().manual_seed(0), clip_low=flags[0],
                                        clip_high=flags[1]))
    assert torch.equal(outs[0], outs[1])
    s = Sensor(1.0, 5.0, 30000, 0, 14, cfa="RGGB")
    y = RandomSensor(s, iso=100, p=1.0, generator=torch.Generator().manual_seed(0))(torch.zeros(1, 3, 32, 32))
    assert float(y.min()) == 0.0 and float((y[:, 0, ::2, ::2] == 0).double().mean()) > 0.4  # clipped at 0 DN


def test_shot_noise_option_and_fallback_paths():
    with pytest.raises(ValueError, match="shot_noise must be one of"):
        RandomSensor(shot_noise="poisson")
    with pytest.raises(ValueError, match='shot_noise must be "auto" with normals="randn"'):
        RandomSensor(normals="randn", shot_noise="gaussian")
    assert RandomSensor(normals="randn").shot_noise == "auto"
    with pytest.raises(ValueError, match="normals must be one of"):
        RandomSensor(normals="inverse_cdf_planes")  # a version's name, not a normal generator
    aug = RandomSensor("nikon_d850", iso=(100, 6400), p=1.0, generator=torch.Generator().manual_seed(0))
    x = torch.rand(2, 3, 9, 11, generator=torch.Generator().manual_seed(0))  # odd sizes: the per-camera path
    y = aug(x)
    assert y.shape == x.shape and torch.equal(aug(x, params=aug._params), y) and not torch.equal(y, x)
    with pytest.raises(ValueError, match="shot_noise"):
        aug(x, params={**aug._params, "shot_noise": torch.tensor([5])})
    colour = torch.tensor([0.2, 0.5, 0.8], dtype=torch.float64)
    x64 = colour.reshape(1, 3, 1, 1).expand(2, 3, 32, 40).contiguous()  # float64: complex128 rows
    y64 = aug(x64)
    assert y64.dtype == torch.float64 and torch.equal(aug(x64, params=aug._params), y64)
    # a flat colour comes back (the demosaic is exact on it) with its shot noise: sd <= sqrt(0.8 / 600 e-) = 0.04
    assert torch.allclose(y64.mean((0, 2, 3)), colour, atol=0.01)
