"""The sensor (svblur/sensor): photon transfer, noise after blur, CFA mosaics, demosaicing, bad input."""
from __future__ import annotations

import importlib

import pytest
import torch

from svblur import SpatiallyVaryingBlur
from svblur.psf import gaussian_kernel
from svblur.sensor import CFA_PATTERNS, Sensor, cfa_channel_map, demosaic, flat_field_pairs, mosaic, photon_transfer


def _sensor(**kw):
    base = dict(gain=2.0, read_noise=3.0, full_well=30000, black_level=512, bit_depth=14)
    base.update(kw)
    return Sensor(**base)


@pytest.mark.parametrize("normals", ["randn", "inverse_cdf"])
@pytest.mark.parametrize("iso", [100, 800, 6400])
def test_photon_transfer_recovers_gain_and_read_noise(iso, normals):
    """Mean against variance of flat-field pairs (EMVA 1288) gives back the sensor's gain at that
    ISO and its input-referred read noise within 2 %, with a fixed pattern and ADC noise present,
    with either normal generator (torch.randn, or the 16-bit inverse-CDF table RandomSensor uses)."""
    s = _sensor(prnu=0.01, dsnu=2.0, adc_noise=0.5, dark_current=1.0)
    sat = s.saturation_electrons(iso)
    levels = [0.0] + [sat * f for f in (0.02, 0.05, 0.1, 0.2, 0.4, 0.7)]
    pairs, _ = flat_field_pairs(s, levels, iso=iso, size=160, generator=torch.Generator().manual_seed(iso),
                                normals=normals)
    # dark current adds dark_current·1 s electrons to every level: shot noise, part of the line's signal
    fit = photon_transfer(pairs, s.black_level)
    assert fit.gain == pytest.approx(s.gain_at(iso), rel=0.02)
    assert fit.read_noise == pytest.approx(s.read_noise_electrons(iso), rel=0.02)
    # the variance law itself, level by level (3 sigma of a variance estimate from 160² pixels)
    model = s.variance_dn(torch.as_tensor(levels) + s.dark_current, iso)
    assert torch.allclose(fit.variance, model.to(fit.variance.dtype), rtol=4 * (2 / 160**2) ** 0.5 * 3, atol=0.05)


def test_noise_follows_the_blurred_profile():
    """A point source blurred, then captured: the per-pixel variance (in e-) equals the blurred
    mean, pixel by pixel (Poisson after blur); noise applied before the blur would give the
    variance h²·N, a profile √2 narrower, and sum(h²)·N = h(0)·N/2 at the centre."""
    k = gaussian_kernel(torch.zeros(2), torch.eye(2) * 2.0**2, 15)
    op = SpatiallyVaryingBlur(k.reshape(1, 1, 15, 15).float(), boundary="zero")
    point = torch.zeros(1, 1, 21, 21)
    point[..., 10, 10] = 2e5
    blurred = op(point).expand(4000, 1, 21, 21).contiguous()
    s = _sensor(read_noise=0.0, full_well=1e6, bit_depth=16, black_level=0, gain=1.0)
    raw = s.capture(blurred, generator=torch.Generator().manual_seed(1), shot_noise="poisson")
    e = s.to_electrons(raw)
    var, mean = e.var(0)[0], blurred[0, 0]
    bright = mean > 50
    rel = (var[bright] - mean[bright]) / mean[bright]
    # each variance from 4000 draws: relative sd sqrt(2/4000) = 2.2 %; quantisation adds 1/12
    assert rel.abs().max() < 0.1 and rel.mean().abs() < 0.01
    assert var[10, 10] > 1.6 * (k.double() ** 2).sum() * 2e5


def test_capture_clipping_black_level_quantisation_and_dark_current():
    s = _sensor(dark_current=50.0)
    g = torch.Generator().manual_seed(0)
    bright = torch.full((2, 1, 32, 32), 1e6)
    # ISO 100: the well fills first (30000 e- = 15000 DN above black); the exact path keeps the read
    # noise on top of the full well, the one-draw Gaussian path clips the sum (documented)
    at_100 = s.capture(bright, iso=100, generator=g, shot_noise="poisson")
    assert float(at_100.mean()) == pytest.approx(512 + 15000, abs=0.5) and float(at_100.std()) > 1.0
    assert torch.all(s.capture(bright, iso=100, generator=g) == 512 + 15000)
    # ISO 400: the ADC's largest code comes first
    assert torch.all(s.capture(bright, iso=400, generator=g) == s.max_code)
    dark = s.capture(torch.zeros(1, 1, 64, 64), exposure=2.0, generator=g)
    assert torch.equal(dark, dark.round())
    assert float(dark.mean()) == pytest.approx(512 + 100 / 2.0, abs=0.5)
    assert float(dark.min()) >= 0


def test_fixed_pattern_is_drawn_once_per_sensor():
    s = _sensor(prnu=0.05, read_noise=0.0)
    flat = torch.full((1, 1, 32, 32), 5000.0)
    a = s.capture(flat, generator=torch.Generator().manual_seed(0))
    b = s.capture(flat, generator=torch.Generator().manual_seed(1))
    pattern = s.fixed_pattern(1, 32, 32)[0]
    # the per-pixel means of two captures share the pattern: their correlation with it is high
    for img in (a, b):
        c = torch.corrcoef(torch.stack((img.flatten(), pattern.flatten())))[0, 1]
        assert c > 0.9
    assert torch.equal(_sensor(prnu=0.05).fixed_pattern(1, 32, 32)[0], pattern)  # same seed, same pattern


@pytest.mark.parametrize("cfa", CFA_PATTERNS)
def test_mosaic_samples_the_named_channel(cfa):
    rgb = torch.rand(2, 3, 6, 8, generator=torch.Generator().manual_seed(0))
    raw = mosaic(rgb, cfa)
    idx = cfa_channel_map(cfa, 6, 8)
    assert torch.equal(raw[:, 0], rgb.gather(1, idx.expand(2, 1, 6, 8))[:, 0])
    assert "RGB"[int(idx[0, 0])] == cfa[0] and "RGB"[int(idx[1, 1])] == cfa[3]


@pytest.mark.parametrize("cfa", CFA_PATTERNS)
@pytest.mark.parametrize("method", ["bilinear", "malvar"])
def test_demosaic_exact_on_flat_colour_and_linear_ramps(cfa, method):
    flat = torch.tensor([0.2, 0.5, 0.9]).reshape(1, 3, 1, 1).expand(1, 3, 12, 14)
    assert torch.allclose(demosaic(mosaic(flat, cfa), cfa, method), flat, atol=1e-6)
    # a linear ramp (same in every channel) is reproduced away from the border by both methods
    yy, xx = torch.meshgrid(torch.arange(12.0), torch.arange(14.0), indexing="ij")
    ramp = (0.1 * xx + 0.05 * yy).expand(1, 3, 12, 14)
    out = demosaic(mosaic(ramp, cfa), cfa, method)
    assert torch.allclose(out[..., 2:-2, 2:-2], ramp[..., 2:-2, 2:-2], atol=1e-5)


def test_malvar_beats_bilinear_on_a_natural_image():
    skimage_data = pytest.importorskip("skimage.data")
    img = torch.from_numpy(skimage_data.astronaut()[100:196, 100:196].copy()).permute(2, 0, 1)[None].float() / 255
    raw = mosaic(img, "RGGB")

    def psnr(a):
        return float(-10 * torch.log10(((a - img)[..., 4:-4, 4:-4] ** 2).mean()))

    assert psnr(demosaic(raw, "RGGB", "malvar")) > psnr(demosaic(raw, "RGGB", "bilinear")) + 1.0


@pytest.mark.slow  # importing colour-science takes seconds
def test_demosaic_matches_colour_demosaicing():
    cd = pytest.importorskip("colour_demosaicing")
    import numpy as np

    rgb = torch.rand(1, 3, 16, 20, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    for cfa in CFA_PATTERNS:
        raw = mosaic(rgb, cfa)
        ours_b = demosaic(raw, cfa, "bilinear")[0].permute(1, 2, 0).numpy()
        ours_m = demosaic(raw, cfa, "malvar")[0].permute(1, 2, 0).numpy()
        ref_b = cd.demosaicing_CFA_Bayer_bilinear(raw[0, 0].numpy(), cfa)
        ref_m = cd.demosaicing_CFA_Bayer_Malvar2004(raw[0, 0].numpy(), cfa)
        assert np.allclose(ours_b[1:-1, 1:-1], ref_b[1:-1, 1:-1], atol=1e-10)  # borders differ by padding rule
        assert np.allclose(ours_m[2:-2, 2:-2], ref_m[2:-2, 2:-2], atol=1e-10)


def test_develop_round_trip_and_dtype():
    s = _sensor(cfa="GBRG", read_noise=0.0)
    x = torch.full((1, 3, 16, 16), 0.25, dtype=torch.float64)
    sat = s.saturation_electrons(200)
    raw = s.capture(x * sat, iso=200, generator=torch.Generator().manual_seed(0))
    assert raw.shape == (1, 1, 16, 16) and raw.dtype == torch.float64
    img = s.develop(raw, iso=200)
    assert img.shape == (1, 3, 16, 16)
    assert float(img.mean()) == pytest.approx(0.25, rel=0.01)
    assert Sensor(**s.to_dict()).to_dict() == s.to_dict()


@pytest.mark.parametrize("kw, match", [
    (dict(gain=0.0), "gain must be a finite number > 0"),
    (dict(read_noise=-1.0), "read_noise must be >= 0"),
    (dict(bit_depth=30), "bit_depth must be an integer in"),
    (dict(black_level=20000), "black_level must lie in"),
    (dict(prnu=0.7), "prnu must lie in"),
    (dict(cfa="RGBG"), "cfa must be one of"),
    (dict(quantum_efficiency=1.5), "quantum_efficiency"),
])
def test_bad_parameters_name_the_parameter(kw, match):
    with pytest.raises(ValueError, match=match):
        _sensor(**kw)


def test_bad_capture_input():
    s = _sensor()
    with pytest.raises(ValueError, match="electrons must be finite and >= 0"):
        s.capture(torch.tensor([[-1.0]]))
    with pytest.raises(ValueError, match="iso must be a finite number > 0"):
        s.capture(torch.ones(4, 4), iso=0)
    with pytest.raises(TypeError, match="generator"):
        s.capture(torch.ones(4, 4), generator=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shot_noise must be one of"):
        s.capture(torch.ones(4, 4), shot_noise="exact")


@pytest.mark.parametrize("mean_e", [15.0, 24.0, 26.0, 40.0])
def test_auto_shot_noise_matches_poisson_gaussian_around_the_threshold(mean_e):
    """``shot_noise="auto"`` draws exact Poisson counts below GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS and one
    Gaussian of the same mean and variance above: on either side of the threshold the DN mean and
    variance are the Poisson-Gaussian's, ``ē/g + black`` and ``ē/g² + σ_r²/g² + 1/12``."""
    from svblur.sensor import GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS
    assert 15.0 < GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS < 40.0  # the cases straddle it
    s = _sensor(gain=1.0, read_noise=1.5)  # 1 e-/DN at ISO 100: quantisation is small against the noise
    n = 200_000
    raw = s.capture(torch.full((1, 1, n // 400, 400), mean_e), generator=torch.Generator().manual_seed(int(mean_e)))
    v = raw.double()
    model_var = float(s.variance_dn(mean_e))
    assert float(v.mean()) - s.black_level == pytest.approx(mean_e, abs=4 * (model_var / n) ** 0.5)
    # the variance of a variance estimate: (μ4 − σ⁴)/n, μ4 ≈ 3σ⁴ (+ the Poisson's excess, small here)
    assert float(v.var()) == pytest.approx(model_var, rel=4 * (2.2 / n) ** 0.5)


@pytest.mark.parametrize("cfa", CFA_PATTERNS)
def test_bilinear_row_phase_path_equals_the_per_pixel_maps(cfa):
    """The per-row-phase bilinear (even heights) drops only terms whose weight is 0, in the same order,
    so it equals the per-pixel weight maps bit for bit; the folded develop equals develop-then-demosaic."""
    mm = importlib.import_module("svblur.sensor.mosaic")  # the package's `mosaic` is the function
    g = torch.Generator().manual_seed(5)
    raw = torch.rand(3, 1, 10, 12, generator=g) * 4000 + 100
    maps = mm._bilinear_weights(cfa, 10, 12, raw.dtype, raw.device)
    ref = raw.new_empty(3, 3, 10, 12)
    mm._bilinear_into(raw, maps, ref)
    assert torch.equal(mm._bilinear(raw.clone(), cfa), ref)
    black = torch.tensor([100.0, 200.0, 64.0]).reshape(3, 1, 1, 1)
    gain = torch.tensor([0.5, 2.0, 1.25]).reshape(3, 1, 1, 1)
    scale = torch.tensor([900.0, 3000.0, 17.0]).reshape(3, 1, 1, 1)
    for h in (10, 9):  # even: the row-phase path; odd: the per-pixel maps
        r = raw[:, :, :h].contiguous()
        want = demosaic((r - black) * gain / scale, cfa)
        assert torch.equal(mm._bilinear(r.clone(), cfa, develop=(black, gain, scale)), want)


def test_inverse_cdf_normals():
    """The 16-bit quantile table is a unit normal to 2^-16 in CDF; draws use every one of its cells
    (all 16 bits of each field random: a stuck bit would halve the values seen), reproducibly."""
    from svblur.sensor.normals import normal_quantile_table, standard_normal

    z = normal_quantile_table(torch.float64)
    assert abs(float(z.mean())) < 1e-12 and abs(float(z.square().mean()) - 1) < 1e-12
    assert bool((z[1:] > z[:-1]).all()) and 4.3 < float(z.max()) < 4.35
    cdf = 0.5 * torch.erfc(-z / 2**0.5)
    cells = (torch.arange(z.numel(), dtype=torch.float64) + 0.5) / z.numel()
    assert float((cdf - cells).abs().max()) < 2**-16
    n = 1 << 19
    a = standard_normal((n,), generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, standard_normal((n,), generator=torch.Generator().manual_seed(0)))
    assert a.unique().numel() > 65000  # 2^19 draws over 2^16 cells: all but ~22 seen
    assert abs(float(a.mean())) < 4 / n**0.5 and abs(float(a.double().var()) - 1) < 4 * (2 / n) ** 0.5
    with pytest.raises(ValueError, match="normals must be one of"):
        standard_normal((4,), method="ziggurat")


@pytest.mark.parametrize("shot_noise", ["poisson", "gaussian"])
def test_dn_distribution_is_the_captures_histogram(shot_noise):
    """dn_distribution is the exact law of Sensor.capture's raw codes: it sums to one, its mean and
    variance are the photon-transfer line's (Sheppard's 1/12 included), and a histogram of 2e5 captured
    pixels is within sampling error of it (total variation ~ sqrt(codes / (2π N)))."""
    from svblur.sensor.noise import dn_distribution

    s = _sensor(gain=0.5, read_noise=1.2, black_level=8)  # a few DN per electron: the comb is there
    lam = 3.0
    codes, p = dn_distribution(s, lam, 100, shot_noise=shot_noise)
    assert float(p.sum()) == pytest.approx(1.0, abs=1e-12) and bool((p >= 0).all())
    mean = float((codes * p).sum())
    var = float((codes**2 * p).sum()) - mean**2
    assert mean - s.black_level == pytest.approx(lam / 0.5, rel=1e-3)
    assert var == pytest.approx(float(s.variance_dn(lam, 100)), rel=0.01)
    raw = s.capture(torch.full((1, 1, 400, 500), lam, dtype=torch.float64), iso=100, shot_noise=shot_noise,
                    generator=torch.Generator().manual_seed(0))
    hist = torch.bincount(raw.reshape(-1).long() - int(codes[0]), minlength=codes.numel()).double() / raw.numel()
    assert hist.numel() == codes.numel()
    tv = 0.5 * float((hist - p).abs().sum())
    assert tv < 3 * (int((p > 1e-4).sum()) / (2 * torch.pi * raw.numel())) ** 0.5


def test_gaussian_shot_noise_distance_falls_with_the_signal():
    """The total-variation distance of the heteroscedastic Gaussian to the exact Poisson-Gaussian law:
    without read noise at 1 e-/DN it falls with the mean (skewness 1/sqrt(ē)); at 25 e- it is a few
    percent; read noise of a few electrons smooths the comb and shrinks it at every mean (most where it
    dominates the variance, at 1 e-)."""
    from svblur.sensor.noise import dn_distribution

    def tv(sensor, lam):
        _, p = dn_distribution(sensor, lam)
        _, q = dn_distribution(sensor, lam, shot_noise="gaussian")
        return 0.5 * float((p - q).abs().sum())

    bare = Sensor(1.0, 0.0, 1e5, 0, 16)
    d = [tv(bare, lam) for lam in (1.0, 5.0, 25.0, 100.0)]
    assert d[0] > d[1] > d[2] > d[3] and 0.01 < d[2] < 0.05
    noisy = Sensor(1.0, 3.0, 1e5, 64, 16)
    smoothed = [tv(noisy, lam) for lam in (1.0, 5.0, 25.0)]
    assert all(a < b for a, b in zip(smoothed, d, strict=False)) and smoothed[0] < d[0] / 10
    with pytest.raises(ValueError, match="shot_noise must be one of"):
        dn_distribution(bare, 1.0, shot_noise="auto")
