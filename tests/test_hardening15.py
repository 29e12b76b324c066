"""Regression tests of the public-API audit harden15 (``scripts/fuzz_public_api.py``): each entry point
the fuzzer found failing now refuses bad input with a ``ValueError``/``TypeError`` whose message names
the parameter, and the hard cases (in focus, no coma, pure coma, object at infinity, huge defocus, a
line focus) stay finite in float32 and float64.

One parametrised test per entry point; each case is ``(bad keyword arguments, error type, regex that
must name the parameter)``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import svblur
from svblur import presets
from svblur.operator.polar import PolarBlur

NAN, INF = float("nan"), float("inf")
PITCH = 4 * presets.SENSORS["single_lens_camera"].pixel_pitch
CAMERA = presets.single_lens_camera(defocus=-0.084)


def _kernels(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    k = torch.rand(2, 2, 5, 5, dtype=dtype, generator=torch.Generator().manual_seed(0)).to(torch.empty(0).device)
    return k / k.sum((-1, -2), keepdim=True)


def _nan_image(shape: tuple[int, ...]) -> torch.Tensor:
    x = torch.rand(shape)
    x.view(-1)[1] = NAN
    return x


def _check(call, kwargs: dict, exc: type[Exception], name: str) -> None:
    """``call(**kwargs)`` raises ``exc`` and the message names the parameter (a regex)."""
    with pytest.raises(exc, match=name):
        call(**kwargs)


META = torch.empty(1, 1, 16, 16, device="meta")
NOT_A_GENERATOR = [42, "seed", np.random.default_rng(0)]


# ----------------------------------------------------------------------------- the operator
@pytest.mark.parametrize("kw, exc, name", [
    ({"op": "op"}, TypeError, r"op must be a linear operator"),
    ({"op": 3}, TypeError, r"op must be a linear operator"),
    ({"shape": (1, 1, -1, 16)}, ValueError, r"shape\[2\] must be an integer >= 1"),
    ({"shape": (1, 1, 0, 16)}, ValueError, r"shape\[2\] must be an integer >= 1"),
    ({"shape": "s"}, TypeError, r"shape must be a tuple of positive ints"),
    ({"dtype": torch.int32}, TypeError, r"dtype must be a floating-point torch.dtype"),
    *[({"generator": g}, TypeError, r"generator must be a torch.Generator") for g in NOT_A_GENERATOR],
])
def test_adjoint_test_refuses_bad_input_by_name(kw, exc, name):
    op = svblur.SpatiallyVaryingBlur(_kernels())
    _check(svblur.adjoint_test, {"op": op, "shape": (1, 1, 16, 16), **kw}, exc, name)


@pytest.mark.parametrize("kw, exc, name", [
    ({"op": "op"}, TypeError, r"op must be a linear operator"),
    ({"shape": (1, 1, 0, 16)}, ValueError, r"shape\[2\]"),
    ({"dtype": torch.int64}, TypeError, r"dtype must be a floating-point"),
    ({"generator": 42}, TypeError, r"generator must be a torch.Generator"),
    ({"device": "bogus"}, ValueError, r"device must be a device such as"),
])
def test_operator_norm_refuses_bad_input_by_name(kw, exc, name):
    op = svblur.SpatiallyVaryingBlur(_kernels())
    _check(svblur.operator_norm, {"op": op, "shape": (1, 1, 16, 16), "n_iter": 2, **kw}, exc, name)


@pytest.mark.parametrize("image_size, exc", [((32,), TypeError), (-1, ValueError), ("32", TypeError),
                                             ((0, 32), ValueError), ((32.5, 32), TypeError)])
def test_spatially_varying_blur_checks_image_size(image_size, exc):
    _check(svblur.SpatiallyVaryingBlur, {"kernels": _kernels(), "image_size": image_size}, exc, r"image_size")


@pytest.mark.parametrize("which", ["forward", "adjoint", "function"])
def test_meta_tensors_are_refused_by_name_at_the_operator(which):
    op = svblur.SpatiallyVaryingBlur(_kernels())
    call = {"forward": op, "adjoint": op.adjoint,
            "function": lambda t: svblur.spatially_varying_blur(t, _kernels())}[which]
    with pytest.raises(ValueError, match=r"(x|y) is on the meta device"):
        call(META)


def _polar_op() -> PolarBlur:
    return svblur.PSFField(CAMERA, image_size=(32, 32), pixel_pitch=PITCH, kernel_size=9, layout="polar").operator()


@pytest.mark.parametrize("kw, exc, name", [
    ({"axis": (NAN, 0.0)}, ValueError, r"axis\[0\] must be a finite number"),
    ({"axis": "a"}, TypeError, r"axis must be a pair of finite numbers"),
    ({"tile": True}, TypeError, r"tile must be an integer"),
    ({"tile": 0}, ValueError, r"tile must be an integer >= 1"),
])
def test_polar_blur_checks_axis_and_tile(kw, exc, name):
    op = _polar_op()
    _check(PolarBlur, {"kernels": op.kernels, "layout": op.layout, "image_size": (32, 32), **kw}, exc, name)


def test_polar_blur_refuses_non_finite_images_unless_asked_and_the_solvers_skip_the_check():
    op = _polar_op()
    x = torch.rand(1, 1, 32, 32)
    for call, name in ((op, "x"), (op.adjoint, "y")):
        with pytest.raises(ValueError, match=rf"{name} must be finite: it has 1 NaN/inf value"):
            call(_nan_image((1, 1, 32, 32)))
        bad = x.clone()
        bad[0, 0, 3, 3] = INF
        assert torch.isnan(call(bad, check_finite=False)).any()  # the opt-out runs the numerics as they are
    assert torch.equal(op(x), op(x, check_finite=False))
    res = svblur.deconvolve(op(x), op, method="cg", n_iter=2)
    assert torch.isfinite(res.image).all()


# ----------------------------------------------------------------------------- kernels and fields
@pytest.mark.parametrize("fn", ["gaussian_kernel", "skew_normal_kernel", "rasterize_spots"])
@pytest.mark.parametrize("size, exc", [(0, ValueError), (2.5, TypeError), ("5", TypeError), (10**6, ValueError)])
def test_kernel_functions_name_kernel_size(fn, size, exc):
    if fn == "gaussian_kernel":
        kw = {"mean": torch.zeros(2), "cov": torch.eye(2)}
    elif fn == "skew_normal_kernel":
        kw = {"fit": svblur.fit_skew_normal(torch.zeros(2), torch.eye(2), torch.tensor([0.3, 0.0, 0.0, 0.1]))}
    else:
        kw = {"x": torch.zeros(10), "y": torch.zeros(10), "weight": torch.ones(10)}
    _check(getattr(svblur, fn), {**kw, "kernel_size": size}, exc, r"kernel_size must be an integer")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rasterize_spots_with_all_zero_weights_is_the_centre_delta(dtype):
    # float32: the centroid was 0/0 -> a NaN index (an IndexError); now a delta at the centre pixel
    k = svblur.rasterize_spots(torch.full((10,), 2.0, dtype=dtype), torch.zeros(10, dtype=dtype),
                               torch.zeros(10, dtype=dtype), kernel_size=9)
    assert k.dtype == dtype and float(k[4, 4]) == 1.0 and float(k.sum()) == 1.0


@pytest.mark.parametrize("kw, exc, name", [
    ({"spot_ratio": NAN}, ValueError, r"spot_ratio must be a finite number >= 0"),
    ({"spot_ratio": -1.0}, ValueError, r"spot_ratio must be a finite number >= 0"),
    ({"spot_ratio": "1"}, TypeError, r"spot_ratio must be a real number"),
    ({"pixel_ratio": INF}, ValueError, r"pixel_ratio must be a finite number >= 0"),
])
def test_diffraction_criterion_checks_its_ratios(kw, exc, name):
    _check(svblur.diffraction_criterion, {"lens": CAMERA, "x": 0.3, "y": 0.2, "pixel_pitch": PITCH, **kw}, exc, name)


@pytest.mark.parametrize("kw, exc, name", [({"lo_nm": NAN}, ValueError, r"lo_nm"), ({"hi_nm": INF}, ValueError,
                                           r"hi_nm"), ({"lo_nm": "400"}, TypeError, r"lo_nm")])
def test_rgb_response_checks_its_band(kw, exc, name):
    _check(svblur.rgb_response, kw, exc, name)


@pytest.mark.parametrize("device, exc, name", [
    ("bogus", ValueError, r"device must be a device such as 'cpu'"),
    (2.5, TypeError, r"device must be a torch.device"),
])
def test_psf_field_checks_its_device(device, exc, name):
    _check(svblur.PSFField, {"lens": CAMERA, "image_size": 32, "pixel_pitch": PITCH, "device": device}, exc, name)


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_a_cuda_device_without_cuda_is_named():
    with pytest.raises(ValueError, match=r"device is 'cuda' but CUDA is not available"):
        svblur.PSFField(CAMERA, image_size=32, pixel_pitch=PITCH, device="cuda")


@pytest.mark.parametrize("fn", ["per_pixel_blur", "traced_blur"])
def test_the_references_refuse_non_finite_images(fn):
    kw = {"kernel_size": 5, "model": "gaussian"} if fn == "per_pixel_blur" else {"n_radial": 2, "n_angular": 4}
    _check(getattr(svblur, fn), {"lens": CAMERA, "x": _nan_image((1, 1, 8, 8)), "pixel_pitch": PITCH, **kw},
           ValueError, r"x must be finite")


# ----------------------------------------------------------------------------- augmentation
@pytest.mark.parametrize("which", ["RandomLensBlur", "blur_sizes_to_lens"])
@pytest.mark.parametrize("camera", ["cam", 3])
def test_camera_must_be_a_virtual_camera(which, camera):
    fn = svblur.RandomLensBlur if which == "RandomLensBlur" else (
        lambda **k: svblur.blur_sizes_to_lens((32, 32), defocus=1.0, **k))
    _check(fn, {"camera": camera}, TypeError, r"camera must be a svblur.VirtualCamera")


@pytest.mark.parametrize("lens", ["lens", 3, None, torch.ones(3)])
def test_lens_blur_sizes_checks_the_lens(lens):
    _check(svblur.lens_blur_sizes, {"lens": lens, "image_size": (32, 32), "pixel_pitch": PITCH}, TypeError,
           r"lens must be a svblur.Lens")


@pytest.mark.parametrize("generator", NOT_A_GENERATOR)
@pytest.mark.parametrize("which", ["LensBlur", "RandomLensBlur", "RandomDepthBlur", "RandomSensor", "trace_spots"])
def test_every_generator_parameter_takes_only_a_torch_generator(which, generator):
    calls = {
        "LensBlur": lambda g: svblur.LensBlur({"defocus": 1.0}, generator=g),
        "RandomLensBlur": lambda g: svblur.RandomLensBlur(generator=g),
        "RandomDepthBlur": lambda g: svblur.RandomDepthBlur(svblur.ThickLens.preset("single_lens_camera"), PITCH,
                                                            generator=g),
        "RandomSensor": lambda g: svblur.RandomSensor("nikon_d850", generator=g),
        "trace_spots": lambda g: svblur.trace_spots(CAMERA, 0.1, 0.1, method="monte_carlo", n_rays=16, generator=g),
    }
    with pytest.raises(TypeError, match=r"generator must be a torch.Generator"):
        calls[which](generator)


@pytest.mark.parametrize("layer", ["RandomLensBlur", "RandomSensor"])
def test_the_augmentation_layers_refuse_meta_tensors(layer):
    aug = svblur.RandomLensBlur(p=1.0) if layer == "RandomLensBlur" else svblur.RandomSensor("nikon_d850")
    with pytest.raises(ValueError, match=r"input is on the meta device"):
        aug(torch.empty(1, 3, 16, 16, device="meta"))


# ----------------------------------------------------------------------------- sensor
@pytest.mark.parametrize("fn, name", [("mosaic", "rgb"), ("demosaic", "raw")])
def test_mosaic_and_demosaic_refuse_non_finite_pixels_unless_asked(fn, name):
    shape = (1, 3, 8, 8) if fn == "mosaic" else (1, 1, 8, 8)
    call = getattr(svblur, fn)
    with pytest.raises(ValueError, match=rf"{name} must be finite: it has 1 NaN/inf value"):
        call(_nan_image(shape))
    x = torch.rand(shape)
    assert torch.equal(call(x), call(x, check_finite=False))


def _sensor() -> svblur.Sensor:
    return svblur.Sensor(gain=1.0, read_noise=2.0, full_well=1e4, black_level=64.0, bit_depth=12, cfa="RGGB")


@pytest.mark.parametrize("kw, exc, name", [
    ({"raw": _nan_image((1, 1, 8, 8))}, ValueError, r"raw must be finite"),
    ({"demosaic_method": "bogus"}, ValueError, r"demosaic_method must be one of"),
    ({"raw": META}, ValueError, r"raw is on the meta device"),
])
def test_sensor_develop_checks_raw_and_method(kw, exc, name):
    _check(_sensor().develop, {"raw": torch.rand(1, 1, 8, 8) * 100, **kw}, exc, name)


@pytest.mark.parametrize("value, exc", [(NAN, ValueError), (-1.0, ValueError), ("m", TypeError)])
def test_sensor_variance_dn_checks_the_mean(value, exc):
    _check(_sensor().variance_dn, {"mean_electrons": value}, exc, r"mean_electrons")


@pytest.mark.parametrize("sensors", [3, 2.5])
def test_random_sensor_needs_a_sequence_of_sensors(sensors):
    _check(svblur.RandomSensor, {"sensors": sensors}, TypeError, r"sensors must be a sequence")


@pytest.mark.parametrize("x, exc", [(INF, ValueError), (NAN, ValueError), ("x", TypeError)])
def test_relative_illumination_of_a_lens_needs_finite_points(x, exc):
    _check(svblur.relative_illumination, {"optics": CAMERA, "x": x, "y": 0.0}, exc, r"x must")


# ----------------------------------------------------------------------------- calibration and depth
def _spots() -> torch.Tensor:
    img = torch.zeros(64, 64)
    img[16, 16] = img[16, 48] = img[48, 16] = img[48, 48] = 1.0
    return img


@pytest.mark.parametrize("kw, exc, name", [
    ({"pixel_pitch": "1.0"}, TypeError, r"pixel_pitch must be a real number"),
    ({"pixel_pitch": -1.0}, ValueError, r"pixel_pitch must be a finite number > 0"),
    ({"aperture_radius": "1.0"}, TypeError, r"aperture_radius must be a real number"),
    ({"aperture_radius": -1.0}, ValueError, r"aperture_radius"),
    ({"z2": 0.0}, ValueError, r"z2"),
    ({"threshold": 0.0}, ValueError, r"threshold must be a finite number > 0"),
    ({"max_iter": 0}, ValueError, r"max_iter must be an integer >= 1"),
    ({"max_iter": 2.5}, TypeError, r"max_iter must be an integer"),
    ({"ray_spacing": 0.0}, ValueError, r"ray_spacing"),
    ({"ray_spacing": INF}, ValueError, r"ray_spacing"),
    ({"n_branches": 0}, ValueError, r"n_branches must be an integer >= 1"),
    ({"gain": NAN}, ValueError, r"gain must be a finite number > 0"),
    ({"saturation": 0.0}, ValueError, r"saturation must be a finite number > 0"),
    ({"axis": (NAN, 0.0)}, ValueError, r"axis\[0\]"),
    ({"axis": (0.0,)}, TypeError, r"axis must be a pair"),
    ({"positions": torch.full((2, 2), NAN)}, ValueError, r"positions must be finite"),
    ({"positions": "p"}, TypeError, r"positions must be \[N, 2\]"),
    ({"initial": {"B": NAN}}, ValueError, r"initial\['B'\]"),
    ({"image": torch.rand(0, 0)}, ValueError, r"image must be a non-empty HW or CHW tensor"),
    ({"image": torch.empty(64, 64, device="meta")}, ValueError, r"image is on the meta device"),
])
def test_fit_lens_checks_its_options_before_any_work(kw, exc, name):
    base = dict(image=_spots(), pixel_pitch=PITCH, aperture_radius=0.47, pupil_magnification=1.0, z1=5.0, z2=4.9,
                max_iter=1)
    _check(svblur.fit_lens, {**base, **kw}, exc, name)


@pytest.mark.parametrize("kw, exc, name", [
    ({"pixel_pitch": NAN}, ValueError, r"pixel_pitch"),
    ({"kernel_size": "5"}, TypeError, r"kernel_size must be an integer"),
    ({"kernel_size": NAN}, TypeError, r"kernel_size must be an integer"),
    ({"max_iter": 0}, ValueError, r"max_iter must be an integer >= 1"),
    ({"sharp": torch.empty(48, 48, device="meta")}, ValueError, r"sharp is on the meta device"),
])
def test_fit_lens_from_pair_checks_its_options(kw, exc, name):
    sharp = torch.rand(48, 48, generator=torch.Generator().manual_seed(0))
    base = dict(blurred=sharp.clone(), sharp=sharp, pixel_pitch=PITCH, aperture_radius=0.47, pupil_magnification=1.0,
                z1=5.0, z2=4.9, max_iter=1)
    _check(svblur.fit_lens_from_pair, {**base, **kw}, exc, name)


@pytest.mark.parametrize("kw, exc, name", [
    ({"dtype": torch.int32}, TypeError, r"dtype must be a floating-point torch.dtype"),
    ({"dtype": "float32"}, TypeError, r"dtype must be a floating-point torch.dtype"),
    ({"device": "bogus"}, ValueError, r"device must be a device such as"),
])
def test_depth_blur_checks_dtype_and_device(kw, exc, name):
    _check(svblur.DepthBlur, {"lens": svblur.ThickLens.preset("single_lens_camera"), "image_size": (16, 16),
                              "pixel_pitch": PITCH, "focus_distance": 300.0, **kw}, exc, name)


@pytest.mark.parametrize("which", ["DepthBlur", "depth_blur"])
def test_depth_blur_names_a_non_finite_image_as_image(which):
    lens = svblur.ThickLens.preset("single_lens_camera")
    image, depth = _nan_image((1, 3, 16, 16)), torch.full((1, 1, 16, 16), 500.0)
    with pytest.raises(ValueError, match=r"image must be finite"):
        if which == "DepthBlur":
            svblur.DepthBlur(lens, (16, 16), PITCH, 300.0)(image, depth)
        else:
            svblur.depth_blur(image, depth, lens, PITCH, 300.0)


# ----------------------------------------------------------------------------- lenses
COOKE = presets.cooke_triplet()


@pytest.mark.cpu_only(reason="the real-ray tracer runs on the CPU")
@pytest.mark.parametrize("kw, exc, name", [
    ({"x": INF}, ValueError, r"x must be finite"),
    ({"y": NAN}, ValueError, r"y must not be NaN"),
    ({"aim_tolerance": 0.0}, ValueError, r"aim_tolerance must be a finite number > 0"),
    ({"aim_tolerance": NAN}, ValueError, r"aim_tolerance"),
    ({"wavelengths": "w"}, TypeError, r"wavelengths must be a number, a sequence"),
])
def test_trace_rays_checks_points_tolerance_and_wavelengths(kw, exc, name):
    _check(svblur.trace_rays, {"lens": COOKE, "x": 0.0, "y": 0.2, **kw}, exc, name)


@pytest.mark.cpu_only(reason="prescriptions are traced on the CPU")
@pytest.mark.parametrize("method, kw, exc, name", [
    ("refocus", {"dz": NAN}, ValueError, r"dz must be a finite number"),
    ("refocus", {"dz": "d"}, TypeError, r"dz must be a real number"),
    ("scaled", {"factor": "f"}, TypeError, r"factor must be a real number"),
    ("scaled", {"factor": -1.0}, ValueError, r"factor must lie in \(0, inf\)"),
    ("scaled", {"focal_length": 0.0}, ValueError, r"focal_length must lie in \(0, inf\)"),
    ("scaled", {"focal_length": INF}, ValueError, r"focal_length must be a finite number"),
    ("to_lens", {"defocus": NAN}, ValueError, r"defocus must be a finite number"),
    ("to_lens", {"defocus": "d"}, TypeError, r"defocus must be a real number"),
    ("paraxial_image_point", {"x": INF, "y": 0.0}, ValueError, r"x must be a finite number"),
    ("tensors", {"wavelengths": "w"}, TypeError, r"wavelengths must be a number"),
    ("tensors", {"dtype": torch.int32}, TypeError, r"dtype must be a floating-point"),
])
def test_prescription_methods_name_their_parameters(method, kw, exc, name):
    _check(getattr(COOKE, method), kw, exc, name)


@pytest.mark.cpu_only(reason="prescriptions are built on the CPU")
@pytest.mark.parametrize("kw, exc, name", [
    ({"surfaces": 3}, TypeError, r"surfaces must be a sequence of svblur.Surface"),
    ({"wavelengths": "w"}, TypeError, r"wavelengths must be a sequence"),
    ({"wavelengths": [5e-4, 6e-4], "wavelength_weights": "w"}, TypeError, r"wavelength_weights must be a sequence"),
])
def test_prescription_checks_its_sequences(kw, exc, name):
    _check(svblur.Prescription, {"surfaces": list(COOKE.surfaces), "f_number": 4.5, "field_angle": 20.0, **kw},
           exc, name)


@pytest.mark.cpu_only(reason="file IO")
@pytest.mark.parametrize("call, exc, name", [
    (lambda tmp: svblur.Prescription.from_dict(3), TypeError, r"d must be a mapping"),
    (lambda tmp: svblur.write_zemax("p", tmp / "a.zmx"), TypeError, r"p must be a svblur.Prescription"),
    (lambda tmp: svblur.write_zemax(CAMERA, tmp / "a.zmx"), TypeError, r"p must be a svblur.Prescription"),
    (lambda tmp: svblur.refractive_index("N-BK7", "0.5e-3"), TypeError, r"wavelength must be a number"),
])
def test_lens_io_and_glass_name_their_parameters(tmp_path, call, exc, name):
    with pytest.raises(exc, match=name):
        call(tmp_path)


@pytest.mark.cpu_only(reason="prescriptions are built on the CPU")
@pytest.mark.parametrize("call, exc, name", [
    (lambda t: svblur.Tolerances(3), TypeError, r"items must be a sequence of svblur.Tolerance"),
    (lambda t: t.sample("lens"), TypeError, r"prescription must be a svblur.Prescription"),
    (lambda t: t.sample(COOKE, generator=42), TypeError, r"generator must be a torch.Generator"),
    (lambda t: t.draw(n=-3), ValueError, r"n must be an integer >= 0"),
    (lambda t: t.apply(COOKE, [NAN]), ValueError, r"values\[0\] must be a finite number"),
    (lambda t: t.apply(COOKE, "v"), TypeError, r"values must be a sequence"),
    (lambda t: t.errors([INF]), ValueError, r"values\[0\]"),
])
def test_tolerances_name_their_parameters(call, exc, name):
    tols = svblur.Tolerances([svblur.Tolerance("TTHI", first=1, low=-0.05, high=0.05)])
    with pytest.raises(exc, match=name):
        call(tols)


# ----------------------------------------------------------------------------- hard cases
HARD_LENSES = {
    "in focus": dict(aperture_radius=0.5, z1=5.0, z2=5.0),
    "no coma": dict(B=-0.04, C=-0.17, D=-0.28, aperture_radius=0.47, z1=5.0, z2=4.9),
    "pure coma": dict(F=0.05, aperture_radius=0.47, z1=5.0, z2=5.0),  # skewness beyond a skew-normal's reach
    "object at infinity": dict(B=-0.04, F=8e-3, aperture_radius=0.47, z1=INF, z2=4.0),
    "huge defocus": dict(B=-0.04, aperture_radius=0.47, z1=5.0, z2=0.05),
    "line focus": dict(C=-0.5, aperture_radius=0.47, z1=5.0, z2=5.0),
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", sorted(HARD_LENSES))
def test_hard_cases_give_finite_unit_kernels_in_every_model_and_dtype(case, dtype):
    lens = svblur.Lens(**HARD_LENSES[case])
    size = 65 if case == "huge defocus" else 33
    # (a huge defocus in wave optics: docs/diffraction.md's hard cases, capped pupil, tested there)
    for model in ("gaussian", "skew_normal", "rays") + (() if case == "huge defocus" else ("diffraction",)):
        extra = {"wavelength": 5.5e-4} if model == "diffraction" else {}
        k = svblur.psf_kernel(lens, 0.2, 0.1, PITCH, kernel_size=size, model=model, dtype=dtype, **extra)
        assert k.dtype == dtype and torch.isfinite(k).all() and bool((k >= 0).all()), (case, model)
        assert math.isclose(float(k.sum()), 1.0, rel_tol=1e-5), (case, model)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", sorted(HARD_LENSES))
def test_hard_cases_give_a_finite_field_and_operator(case, dtype):
    field = svblur.PSFField(svblur.Lens(**HARD_LENSES[case]), image_size=(24, 24), pixel_pitch=PITCH, grid=(2, 2),
                            kernel_size=15, dtype=dtype)
    y = field.operator()(torch.rand(1, 1, 24, 24, dtype=dtype))
    assert y.dtype == dtype and torch.isfinite(field.kernels).all() and torch.isfinite(y).all()
