"""Follow-up regressions: prescriptions in svblur-simulate's lens files (issue 10), bounds of the
direct API (issue 9), empty tensors in PSFField, and the deepinv physics adapter of deconvolve."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import svblur
from conftest import make_generator
from svblur import presets, simulate
from svblur.lenses import Prescription
from svblur.simulate import LensSpecError, load_lens_spec, main, parse_lens_spec, rebuild_from_sidecar

LENS_FILES = Path(svblur.__file__).parent / "lenses" / "files"
_CLI = pytest.mark.cpu_only(reason="svblur-simulate lens files, image file IO and real-ray optics (CPU by design)")


def _write(path: Path, arr: np.ndarray) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, arr)


def _read(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))


@pytest.fixture()
def one_image(tmp_path: Path) -> Path:
    root = tmp_path / "in"
    _write(root / "a.png", np.random.default_rng(1).integers(0, 256, (20, 28, 3), dtype=np.uint8))
    return root


def _plano_convex_dict() -> dict:
    return presets.plano_convex().to_dict()


# ---------------------------------------------------------------------------------------------
# issue 10: lens files accept a prescription
# ---------------------------------------------------------------------------------------------
@_CLI
def test_prescription_table_renders_through_to_lens_and_rebuilds(one_image: Path, tmp_path: Path):
    lens_file = tmp_path / "lens.json"
    lens_file.write_text(json.dumps({"prescription": {**_plano_convex_dict(), "defocus": 0.2}}))
    out = tmp_path / "out"
    assert main([str(one_image), str(out), "--lens", str(lens_file), "--quiet"]) == 0
    side = json.loads((out / "a.png.json").read_text())
    p = presets.plano_convex()
    # the sidecar records the prescription; it reads back equal and gives the sidecar's Lens
    assert Prescription.from_dict(side["prescription"]) == p
    assert side["prescription_defocus_mm"] == 0.2
    assert side["lens"] == p.to_lens(defocus=0.2).to_dict()
    # the picture's corner pixel centre is the lens's maximum field: h_max / hypot(19/2, 27/2)
    field_height = p.paraxial().field_height
    assert field_height is not None
    h_max = abs(float(field_height))
    assert side["pixel_pitch"] == pytest.approx(h_max / math.hypot(9.5, 13.5), rel=1e-12)
    assert "maximum field" in side["sensor_mapping"]
    blurred = _read(out / "a.png")
    assert np.array_equal(rebuild_from_sidecar(out / "a.png.json", one_image / "a.png"), blurred)
    assert not np.array_equal(blurred, _read(one_image / "a.png"))  # 0.2 mm behind focus at F/5 blurs


@_CLI
def test_zemax_file_relative_to_the_lens_file_and_directly(one_image: Path, tmp_path: Path, monkeypatch):
    lens_dir = tmp_path / "lenses"
    lens_dir.mkdir()
    shutil.copy(LENS_FILES / "plano_convex_LA1131.zmx", lens_dir / "LA1131.zmx")
    (lens_dir / "lens.toml").write_text('prescription = "LA1131.zmx"\n')
    (lens_dir / "table.toml").write_text('[prescription]\nfile = "LA1131.zmx"\ndefocus = 0.0\n')
    monkeypatch.chdir(tmp_path)  # the path is taken from the lens file's folder, not the working folder
    spec = load_lens_spec(lens_dir / "lens.toml")
    assert spec.kind == "prescription" and spec.prescription == _plano_convex_dict()
    assert spec.prescription_source == str(lens_dir / "LA1131.zmx")
    assert load_lens_spec(lens_dir / "table.toml").to_dict() == spec.to_dict()
    outs = {}
    for name, lens_arg in (("toml", lens_dir / "lens.toml"), ("zmx", lens_dir / "LA1131.zmx")):
        assert main([str(one_image), str(tmp_path / name), "--lens", str(lens_arg), "--quiet"]) == 0
        outs[name] = _read(tmp_path / name / "a.png")
    # the same lens gives the same picture from a TOML pointing to the file and from the file itself
    assert np.array_equal(outs["toml"], outs["zmx"])
    assert not np.array_equal(outs["zmx"], _read(one_image / "a.png"))
    side = json.loads((tmp_path / "zmx" / "a.png.json").read_text())
    assert side["prescription_source"].endswith("LA1131.zmx")
    assert Prescription.from_dict(side["prescription"]) == presets.plano_convex()


@_CLI
def test_config_hash_follows_the_prescription_not_the_file_name(tmp_path: Path):
    d = _plano_convex_dict()
    a = parse_lens_spec({"prescription": d})
    thicker = json.loads(json.dumps(d))
    thicker["surfaces"][1]["thickness"] = 46.5
    b = parse_lens_spec({"prescription": thicker})
    assert a.config_hash("auto") != b.config_hash("auto")
    shutil.copy(LENS_FILES / "plano_convex_LA1131.zmx", tmp_path / "other_name.zmx")
    c = load_lens_spec(tmp_path / "other_name.zmx")
    assert c.config_hash("auto") == a.config_hash("auto")  # same lens, other file name: same outputs


@_CLI
def test_real_rays_render_model(one_image: Path, tmp_path: Path):
    lens_file = tmp_path / "lens.json"
    render = {"model": "real_rays", "grid": [2, 3], "kernel_size": 5, "boundary": "replicate"}
    lens_file.write_text(json.dumps({"prescription": {**_plano_convex_dict(), "defocus": 0.1}, "render": render}))
    out = tmp_path / "out"
    assert main([str(one_image), str(out), "--lens", str(lens_file), "--quiet"]) == 0
    side = json.loads((out / "a.png.json").read_text())
    assert side["lens"] is None and side["plan"]["model"] == "real_rays"
    assert side["plan"]["grid"] == [2, 3] and side["plan"]["kernel_size"] == 5
    blurred = _read(out / "a.png")
    assert np.array_equal(rebuild_from_sidecar(out / "a.png.json", one_image / "a.png"), blurred)
    # it is the real-ray field of the prescription with the sensor 0.1 mm farther back
    p = presets.plano_convex()
    moved = simulate.shift_sensor(p, 0.1)
    assert float(moved.image_distance) == pytest.approx(float(p.image_distance) + 0.1, abs=1e-12)
    src = torch.from_numpy(_read(one_image / "a.png").astype(np.float32) / 255).permute(2, 0, 1)[None]
    fld = svblur.PSFField(moved, (20, 28), side["pixel_pitch"], grid=(2, 3), kernel_size=5, model="real_rays")
    expect = np.clip(np.rint(fld.apply(src, boundary="replicate")[0].permute(1, 2, 0).numpy() * 255), 0, 255)
    assert np.array_equal(blurred, expect.astype(np.uint8))


@pytest.mark.parametrize(
    "data, message",
    [
        ({"prescription": {**_plano_convex_dict(), "radiuss": 1.0}}, "radiuss"),
        ({"prescription": {"surfaces": [{"radius": 20.0, "thickness": 3.0, "material": "N-BK8", "stop": True},
                                        {"radius": -60.0, "thickness": 40.0}],
                           "entrance_pupil_diameter": 4.0, "field_angle": 5.0}}, "surface 1"),
        ({"prescription": {"surfaces": [{"radius": 20.0, "thickness": 3.0, "material": "N-BK7"},
                                        {"radius": -60.0, "thickness": 40.0}],
                           "entrance_pupil_diameter": 4.0, "field_angle": 5.0}}, "stop"),
        ({"prescription": {"surfaces": [{"radius": 20.0, "thickness": 3.0, "stop": True},
                                        {"radius": "abc", "thickness": 40.0}],
                           "entrance_pupil_diameter": 4.0, "field_angle": 5.0}}, "surface 2: radius"),
        ({"prescription": {"entrance_pupil_diameter": 4.0}}, "surfaces"),
        ({"prescription": {"file": "missing.zmx"}}, "missing.zmx"),
        ({"prescription": {"file": "LA1131.zmx", "surfaces": []}}, "not both"),
        ({"prescription": {**_plano_convex_dict(), "defocus": "a lot"}}, "prescription.defocus"),
        ({"prescription": {k: v for k, v in _plano_convex_dict().items() if k != "field_angle"}}, "pixel_pitch"),
        ({"blur": {"defocus": 1.0}, "render": {"model": "real_rays"}}, "needs a real lens"),
        ({"prescription": _plano_convex_dict(), "render": {"model": "real_rays", "n_sigma": 2.0}}, "n_sigma"),
        ({"prescription": _plano_convex_dict(), "render": {"model": "rayz"}}, "real_rays"),
    ],
)
@_CLI
def test_bad_prescriptions_exit_2_naming_the_key_or_surface(tmp_path: Path, one_image: Path, capsys, data, message):
    lens_file = tmp_path / "bad.json"
    lens_file.write_text(json.dumps(data))
    with pytest.raises(LensSpecError, match=message):
        load_lens_spec(lens_file)
    assert main([str(one_image), str(tmp_path / "out"), "--lens", str(lens_file), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@_CLI
def test_bad_zemax_file_exits_2_naming_the_surface(tmp_path: Path, one_image: Path, capsys):
    text = (LENS_FILES / "plano_convex_LA1131.zmx").read_text(encoding="utf-8-sig")
    bad = tmp_path / "bad.zmx"
    bad.write_text(text.replace("SURF 2\n", "SURF 2\n  TYPE DGRATING\n", 1).replace(
        "SURF 2\r\n", "SURF 2\r\n  TYPE DGRATING\r\n", 1), encoding="utf-8")
    assert "DGRATING" in bad.read_text()  # toroids and biconics load since issue 19; gratings are refused
    assert main([str(one_image), str(tmp_path / "out"), "--lens", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "surface 2" in err.lower() and "bad.zmx" in err and "Traceback" not in err


@_CLI
def test_a_lens_that_to_lens_refuses_points_to_real_rays():
    d = _plano_convex_dict()
    d["surfaces"][-1]["material"] = 1.33  # image space in water: the paper's model assumes air
    with pytest.raises(LensSpecError, match="real_rays"):
        parse_lens_spec({"prescription": d})
    spec = parse_lens_spec({"prescription": d, "render": {"model": "real_rays"}})
    assert spec.real_rays


# ---------------------------------------------------------------------------------------------
# issue 9: bounds of the direct API, checked before any allocation
# ---------------------------------------------------------------------------------------------
LENS = presets.single_lens_camera(defocus=-0.084)
PITCH = 8 * 1.4e-3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"model": "rays", "n_angular": 10**7}, r"n_angular must be an integer in \[1, 4096\], got 10000000"),
        ({"model": "rays", "n_radial": 5000}, r"n_radial must be an integer in \[1, 4096\]"),
        ({"size": 100001}, r"size must be an integer in \[1, 1025\], got 100001"),
        ({"supersample": 1000}, r"supersample must be an integer in \[1, 32\]"),
        ({"size": 1025, "supersample": 16}, r"supersample must be an integer in \[1, 8\] for kernel size 1025"),
        ({"model": "diffraction", "pupil_samples": 10**5}, r"pupil_samples must be an integer in \[2, 1024\]"),
    ],
)
def test_psf_kernel_bounds_are_checked_up_front(kwargs, message):
    size = kwargs.pop("size", 31)
    with pytest.raises(ValueError, match=message):
        svblur.psf_kernel(LENS, 0.0, 0.0, 0.01, size, **kwargs)
    with pytest.raises(ValueError, match=message):  # the same for a real lens (before the tracer runs)
        svblur.psf_kernel(presets.plano_convex(), 0.0, 0.0, 0.01, size, **{**kwargs, "model": "real_rays"}
                          if "pupil_samples" not in kwargs else kwargs)


def test_psf_kernel_bounds_the_memory_of_all_its_kernels():
    # 10^5 field points x 1025² float32 = 391 GiB: refused before any kernel is rendered
    with pytest.raises(ValueError, match=r"391 GiB \(100000 kernels of 1025²\); at most 2 GiB per call"):
        svblur.psf_kernel(LENS, torch.zeros(10**5), 0.0, 0.01, 1025)


def test_psf_kernel_accepts_the_largest_allowed_values():
    # the bound is on K·s: supersample 8 at K = 1025 (8200 sub-pixels across) is allowed, and a
    # small kernel may take the full 32; the kernels still sum to 1
    k = svblur.psf_kernel(LENS, 0.0, 0.0, 0.01, 9, supersample=32)
    assert k.shape == (9, 9) and float(k.sum()) == pytest.approx(1.0, abs=1e-6)
    k = svblur.psf_kernel(LENS, 0.0, 0.0, 0.01, 9, model="rays", n_radial=64, n_angular=4096)
    assert float(k.sum()) == pytest.approx(1.0, abs=1e-6)


def test_psf_field_bounds_kernel_size_and_memory():
    with pytest.raises(ValueError, match=r"kernel_size must be an integer in \[1, 1025\], got 2001"):
        svblur.PSFField(LENS, (64, 64), PITCH, grid=2, kernel_size=2001)
    # 64 x 64 nodes of 1025² float32 = 16 GiB: refused before any kernel is computed
    with pytest.raises(ValueError, match=r"16 GiB .*at most 2 GiB per call: lower grid / kernel_size"):
        svblur.PSFField(LENS, (4000, 4000), 1e-4, grid=64, kernel_size=1025)
    with pytest.raises(ValueError, match=r"GiB"):
        svblur.PSFField(presets.plano_convex(), (4000, 4000), 1e-3, grid=64, kernel_size=1025, model="real_rays")
    with pytest.raises(ValueError, match=r"n_angular must be an integer in \[1, 4096\]"):
        svblur.PSFField(LENS, (32, 32), PITCH, grid=2, kernel_size=7, model="rays", n_angular=10**7)


@_CLI
def test_the_kernel_renderers_and_the_real_ray_field_are_bounded_too():
    from svblur.psf.gaussian import gaussian_kernel
    from svblur.psf.rays import rasterize_spots

    with pytest.raises(ValueError, match=r"size must be an integer in \[1, 1025\], got 5000"):
        gaussian_kernel(torch.zeros(2), torch.eye(2), 5000)
    with pytest.raises(ValueError, match=r"supersample must be an integer in \[1, 32\] for kernel size 9"):
        gaussian_kernel(torch.zeros(2), torch.eye(2), 9, supersample=10**4)
    with pytest.raises(ValueError, match=r"supersample must be an integer in \[1, 32\] for kernel size 9"):
        rasterize_spots(torch.zeros(3), torch.zeros(3), torch.ones(3), 9, supersample=10**4)
    p = presets.plano_convex()
    with pytest.raises(ValueError, match=r"n_angular must be an integer in \[4, 4096\]"):
        svblur.PSFField(p, (32, 32), 0.1, grid=2, kernel_size=5, model="real_rays", n_angular=10**7)
    with pytest.raises(ValueError, match=r"supersample must be an integer in \[1, 32\] for kernel size 5"):
        svblur.PSFField(p, (32, 32), 0.1, grid=2, kernel_size=5, model="real_rays", supersample=10**4)


def test_traced_blur_bounds():
    x = torch.rand(1, 1, 8, 8)
    with pytest.raises(ValueError, match=r"n_angular must be an integer in \[1, 4096\]"):
        svblur.field.traced_blur(LENS, x, PITCH, n_angular=10**7)
    with pytest.raises(ValueError, match=r"supersample must be an integer in \[1, 32\]"):
        svblur.field.traced_blur(LENS, x, PITCH, supersample=1000)


def test_render_options_share_the_limits_of_the_direct_api():
    from svblur import _checks
    from svblur.augmentation import options

    for name in ("MAX_KERNEL_SIZE", "MAX_GRID", "MAX_SUPERSAMPLE", "MAX_RAYS"):
        assert getattr(options, name) is getattr(_checks, name)
    from svblur.augmentation import _render

    assert _render.MAX_KERNEL_BYTES is _checks.MAX_KERNEL_BYTES


# ---------------------------------------------------------------------------------------------
# issue 9: empty tensors through PSFField.apply and PSFField.warp
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("lens_shape", [(), (3,)])
@pytest.mark.parametrize("shape", [(0, 3, 24, 30), (2, 0, 24, 30), (0, 0, 24, 30), (0, 24, 30)])
def test_empty_batches_and_channels_give_empty_outputs(lens_shape, shape):
    lens = presets.single_lens_camera(defocus=-0.084)  # E = 0.3: the warp does work
    lens = lens.expand(lens_shape) if lens_shape else lens
    fld = svblur.PSFField(lens, (24, 30), PITCH)
    assert float(fld.max_distortion) > 0
    x = torch.rand(shape, dtype=torch.float64)
    for method in (fld.warp, fld.apply):
        y = method(x, boundary="reflect")
        assert y.shape == x.shape and y.dtype == x.dtype and y.numel() == 0
    with pytest.raises(ValueError, match="spatial size"):  # the size is still checked
        fld.apply(torch.rand(0, 3, 25, 30))
    with pytest.raises(ValueError, match="boundary"):
        fld.apply(x, boundary="mirror")


# ---------------------------------------------------------------------------------------------
# issue 9: deconvolve with a deepinv-style LinearPhysics uses A / A_adjoint, never its noisy call
# ---------------------------------------------------------------------------------------------
class _NoisyPhysics:
    """A deepinv-like LinearPhysics: A, A_adjoint, an ``adjoint`` alias, and a __call__ that adds noise."""

    def __init__(self, op):
        self.op = op
        self.noisy_calls = 0

    def A(self, x):  # noqa: N802 - deepinv's name
        return self.op(x)

    def A_adjoint(self, y):  # noqa: N802 - deepinv's name
        return self.op.adjoint(y)

    def adjoint(self, y):
        return self.op.adjoint(y)

    def __call__(self, x):
        self.noisy_calls += 1
        return self.op(x) + 0.5 * torch.randn_like(x)


def test_deconvolve_uses_A_and_A_adjoint_of_a_deepinv_physics():
    import warnings

    fld = svblur.PSFField(LENS, (24, 30), PITCH)
    op = fld.operator(boundary="reflect")
    x = torch.rand(1, 1, 24, 30, dtype=torch.float64, generator=make_generator(0))
    y = op(x)
    physics = _NoisyPhysics(op)
    got = svblur.deconvolve(y, physics, method="conjugate_gradient", n_iter=8, weight=1e-3)
    assert physics.noisy_calls == 0
    ref = svblur.deconvolve(y, (op, op.adjoint), method="conjugate_gradient", n_iter=8, weight=1e-3)
    assert torch.equal(got.image, ref.image)
    # svblur's own operator is still used through op(x) / op.adjoint(y), not its deprecated A aliases
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        own = svblur.deconvolve(y, op, method="conjugate_gradient", n_iter=8, weight=1e-3)
    assert torch.equal(own.image, ref.image)


@_CLI
def test_explain_and_pixel_pitch_with_a_prescription(one_image: Path, tmp_path: Path, capsys):
    zmx = LENS_FILES / "plano_convex_LA1131.zmx"
    assert main([str(one_image), str(tmp_path / "o"), "--lens", str(zmx), "--explain"]) == 0
    assert "maximum field" in capsys.readouterr().out
    real = tmp_path / "real.json"
    real.write_text(json.dumps({"prescription": {"file": str(zmx)}, "render": {"model": "real_rays"}}))
    assert main([str(one_image), str(tmp_path / "o"), "--lens", str(real), "--explain"]) == 0
    assert "real-lens PSF field" in capsys.readouterr().out
    assert not (tmp_path / "o").exists()  # --explain writes nothing
    assert main([str(one_image), str(tmp_path / "p"), "--lens", str(zmx), "--pixel-pitch", "0.05", "--quiet"]) == 0
    side = json.loads((tmp_path / "p" / "a.png.json").read_text())
    assert side["pixel_pitch"] == 0.05 and "sensor_mapping" not in side


@pytest.mark.cpu_only(reason="real-lens family")
def test_prescription_diffraction_field_takes_pupil_samples():
    # PSFField passed only the ray options to a prescription's model: pupil_samples was refused
    from svblur import PSFField, presets

    lens = presets.cooke_triplet()
    a = PSFField(lens, (24, 24), 0.004, grid=1, kernel_size=15, model="diffraction", pupil_samples=80)
    b = PSFField(lens, (24, 24), 0.004, grid=1, kernel_size=15, model="diffraction", pupil_samples=112)
    assert torch.allclose(a.kernels.sum(dim=(-1, -2)), torch.ones(()), atol=1e-4)
    assert not torch.equal(a.kernels, b.kernels)  # the option reached the pupil
    with pytest.raises(TypeError, match="pupil_samples"):
        PSFField(lens, (24, 24), 0.004, grid=1, kernel_size=15, model="real_rays", pupil_samples=80)
