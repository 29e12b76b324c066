"""Fuzz svblur's public API with bad input and hard cases, and record what happens (issue harden15).

Every public callable (the names of ``svblur/__init__.py`` and the subpackages' front doors, the
``Prescription`` methods, the presets, the CLI) is called with bad values for each parameter (NaN,
inf, negative and zero sizes, wrong types, wrong tensor ranks and dtypes, empty tensors, mismatched
shapes, out-of-range probabilities/apertures/wavelengths, a generator of the wrong kind), and with the
hard cases (in focus, no coma, skewness beyond a skew-normal's reach, object at infinity, huge defocus)
in float32 and float64. Each call is classified:

* ``good``: bad input gave a ``ValueError``/``TypeError`` whose message names the parameter
  (or a hard case returned finite output);
* ``vague``: a ``ValueError``/``TypeError`` that does not name the parameter;
* ``obscure``: any other exception (an ``IndexError``, a ``RuntimeError`` from torch, a
  ``ZeroDivisionError``, an ``AssertionError`` ...);
* ``nonfinite``: NaN or inf in the output;
* ``accepted``: bad input ran through and returned finite output;
* ``hang``: the call ran past the time limit (``--timeout``, default 20 s).

Run: ``PYTHONPATH=. OMP_NUM_THREADS=1 python scripts/fuzz_public_api.py [--only NAME] [--verbose]``;
``--json FILE`` writes every record; ``--parent TREE`` runs the same calls against another source
tree's svblur as well and prints the bad calls per entry point in both. The exit status is 1 when
any call is not ``good``.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import signal
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch

import svblur
from svblur import presets

NAN, INF = float("nan"), float("inf")


@dataclasses.dataclass
class Case:
    """One call: ``entry`` (the public name), ``param`` (what the message must name), ``label``
    (the bad value or the hard case), ``call`` (no arguments), ``expect`` ("error" or "finite")."""

    entry: str
    param: str
    label: str
    call: Callable[[], Any]
    expect: str = "error"
    names: tuple[str, ...] = ()


CASES: list[Case] = []


def bad(entry: str, fn: Callable[..., Any], base: dict[str, Any], param: str, values: Iterable[Any],
        *, names: tuple[str, ...] = (), post: Callable[[Any], Any] | None = None) -> None:
    """Cases calling ``fn(**{**base, param: v})`` for each bad ``v`` (then ``post`` on the result)."""
    for v in values:
        def call(v: Any = v) -> Any:
            out = fn(**{**base, param: v})
            return post(out) if post is not None else out
        CASES.append(Case(entry, param, _label(v), call, "error", names))


def hard(entry: str, label: str, call: Callable[[], Any]) -> None:
    CASES.append(Case(entry, "", label, call, "finite"))


def _label(v: Any) -> str:
    if isinstance(v, torch.Tensor):
        return f"tensor{tuple(v.shape)} {v.dtype}{' ' + v.device.type if v.device.type != 'cpu' else ''}"
    if isinstance(v, np.ndarray):
        return f"ndarray{v.shape}"
    if isinstance(v, np.random.Generator):
        return "numpy Generator"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


# ----------------------------------------------------------------------------- value sets
REAL = [NAN, INF, -INF, "1.0", [1.0, 2.0]]
FINITE_REAL = [NAN, INF, -INF, "1.0"]
POSITIVE = FINITE_REAL + [0.0, -1.0]
NONNEG = FINITE_REAL + [-1.0]
SIZE = [0, -3, 2.5, "5", True, NAN]
PROB = [-0.1, 1.5, NAN, "0.5"]
GEN = ["seed", 42, np.random.default_rng(0)]
CHOICE = ["bogus", 3]
DTYPE = [torch.int32, "float32", np.float32]


def images(shape: tuple[int, ...] = (1, 1, 32, 32), *, fixed_size: bool = False) -> list[Any]:
    """Bad images for an entry point taking ``shape``: rank 1 and 5, an integer and a complex tensor,
    NaN and inf pixels, a meta-device tensor (shape without data), a numpy array; with ``fixed_size``
    (an operator built for one image size) also a wrong size."""
    nan_img = torch.rand(shape)
    nan_img.view(-1)[3] = NAN
    inf_img = torch.rand(shape)
    inf_img.view(-1)[5] = INF
    out: list[Any] = [torch.rand(32), torch.rand((1,) * (5 - len(shape)) + shape), torch.ones(shape, dtype=torch.int64),
                      torch.ones(shape, dtype=torch.complex64), nan_img, inf_img]
    if fixed_size:
        out.append(torch.rand(shape[:-2] + (shape[-2] + 3, shape[-1])))
    return out + [torch.empty(shape, device="meta"), np.ones(shape, dtype=np.float32)]


def lenses_bad() -> list[Any]:
    return ["lens", 3, None, torch.ones(3)]


# ----------------------------------------------------------------------------- fixtures
def camera() -> svblur.Lens:
    return presets.single_lens_camera(defocus=-0.084)


PITCH = 4 * presets.SENSORS["single_lens_camera"].pixel_pitch


def small_field(**kw: Any) -> svblur.PSFField:
    base = dict(lens=camera(), image_size=(32, 32), pixel_pitch=PITCH, grid=(2, 2), kernel_size=9)
    return svblur.PSFField(**{**base, **kw})


def small_op(**kw: Any) -> svblur.SpatiallyVaryingBlur:
    return small_field().operator(**kw)


def kernels(n: int = 2, k: int = 5, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    ker = torch.rand(n, n, k, k, dtype=dtype)
    return ker / ker.sum((-1, -2), keepdim=True)


# ----------------------------------------------------------------------------- the cases
def optics_cases() -> None:
    lens_base = dict(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=8e-3, aperture_radius=0.47, pupil_magnification=1.0,
                     z1=5.0, z2=4.0)
    for p in ("B", "C", "D", "E", "F"):
        bad("Lens", svblur.Lens, lens_base, p, [NAN, INF, "1.0"])
    bad("Lens", svblur.Lens, lens_base, "aperture_radius", POSITIVE)
    bad("Lens", svblur.Lens, lens_base, "pupil_magnification", [NAN, INF, 0.0, "1"])
    bad("Lens", svblur.Lens, lens_base, "z1", [NAN, 0.0, "5"])
    bad("Lens", svblur.Lens, lens_base, "z2", [NAN, INF, 0.0, -1.0, "4"])

    lens = camera()
    base = dict(lens=lens, x=0.3, y=0.2)
    bad("psf_moments", svblur.psf_moments, base, "lens", lenses_bad())
    bad("psf_moments", svblur.psf_moments, base, "x", REAL)
    bad("psf_moments", svblur.psf_moments, base, "y", [NAN, INF])
    bad("psf_moments", svblur.psf_moments, {**base, "plane": "sensor"}, "plane", CHOICE)
    bad("seidel_constants", svblur.seidel_constants, {}, "lens", lenses_bad())
    tbase = dict(lens=lens, x=0.3, y=0.2)
    bad("trace_spots", svblur.trace_spots, tbase, "lens", lenses_bad())
    bad("trace_spots", svblur.trace_spots, tbase, "x", [NAN, INF])
    bad("trace_spots", svblur.trace_spots, tbase, "method", CHOICE)
    bad("trace_spots", svblur.trace_spots, tbase, "n_radial", SIZE)
    bad("trace_spots", svblur.trace_spots, tbase, "n_angular", SIZE)
    bad("trace_spots", svblur.trace_spots, {**tbase, "method": "monte_carlo"}, "n_rays", SIZE)
    bad("trace_spots", svblur.trace_spots, {**tbase, "method": "monte_carlo"}, "generator", GEN)
    bad("spot_moments", svblur.spot_moments, {}, "spots", ["spots", 3, torch.ones(3)])


def psf_cases() -> None:
    lens = camera()
    base = dict(lens=lens, x=0.3, y=0.2, pixel_pitch=PITCH, kernel_size=15)
    fn = svblur.psf_kernel
    bad("psf_kernel", fn, base, "lens", lenses_bad())
    bad("psf_kernel", fn, base, "x", REAL)
    bad("psf_kernel", fn, base, "y", [NAN, INF, "0"])
    bad("psf_kernel", fn, base, "pixel_pitch", POSITIVE)
    bad("psf_kernel", fn, base, "kernel_size", SIZE + [10**6])  # an even K is allowed (any K works)
    bad("psf_kernel", fn, base, "model", CHOICE)
    bad("psf_kernel", fn, base, "plane", CHOICE)
    bad("psf_kernel", fn, base, "variance_floor", NONNEG)
    bad("psf_kernel", fn, {**base, "model": "diffraction"}, "wavelength", POSITIVE)
    bad("psf_kernel", fn, base, "dtype", DTYPE)
    bad("psf_kernel", fn, base, "supersample", SIZE + [10**4])
    bad("psf_kernel", fn, {**base, "model": "skew_normal"}, "q_max", [NAN, 0.0, 1.0, 1.5, -0.5, "0.9"])
    bad("psf_kernel", fn, {**base, "model": "rays"}, "n_radial", SIZE + [10**6])
    bad("psf_kernel", fn, {**base, "model": "rays"}, "n_angular", SIZE + [10**6])
    bad("psf_kernel", fn, base, "photometry", CHOICE)
    bad("psf_kernel", fn, base, "center", [(NAN, 0.0), (0.0,), "c", (INF, 0.0)])
    bad("psf_kernel", fn, {**base, "model": "diffraction"}, "pupil_samples", SIZE + [10**6])
    bad("psf_kernel", fn, {**base, "model": "diffraction", "wavelength": torch.tensor([5e-4, 6e-4])},
        "wavelength_weights", [torch.tensor([1.0, NAN]), torch.tensor([-1.0, 2.0]), torch.tensor([0.0, 0.0]),
                               torch.ones(3), "w"])
    bad("psf_kernel", fn, base, "bogus_option", [1])

    mean, cov = torch.zeros(2), torch.eye(2)
    gk = svblur.gaussian_kernel
    gbase = dict(mean=mean, cov=cov, kernel_size=9)
    bad("gaussian_kernel", gk, gbase, "mean",
        [torch.zeros(3), torch.tensor([NAN, 0.0]), "m", torch.zeros(2, dtype=torch.int64)])
    bad("gaussian_kernel", gk, gbase, "cov", [torch.eye(3), torch.tensor([[NAN, 0.0], [0.0, 1.0]]),
                                               -torch.eye(2), torch.tensor([[1.0, 2.0], [2.0, 1.0]]), "c"])
    bad("gaussian_kernel", gk, gbase, "kernel_size", SIZE + [10**6])
    bad("gaussian_kernel", gk, gbase, "supersample", SIZE + [10**4])

    third = torch.zeros(4)
    fb = dict(mean=torch.zeros(2), cov=torch.eye(2), third=third)
    bad("fit_skew_normal", svblur.fit_skew_normal, fb, "mean", [torch.zeros(3), torch.tensor([NAN, 0.0])])
    bad("fit_skew_normal", svblur.fit_skew_normal, fb, "cov", [torch.eye(3), -torch.eye(2), torch.full((2, 2), NAN)])
    bad("fit_skew_normal", svblur.fit_skew_normal, fb, "third", [torch.zeros(3), torch.full((4,), NAN), "t"])
    bad("fit_skew_normal", svblur.fit_skew_normal, fb, "q_max", [NAN, 0.0, 1.0, 1.5, -1.0])
    fit = svblur.fit_skew_normal(torch.zeros(2), torch.eye(2), torch.tensor([0.3, 0.0, 0.0, 0.1]))
    bad("skew_normal_kernel", svblur.skew_normal_kernel, dict(fit=fit, kernel_size=9), "fit", ["fit", torch.ones(3)])
    bad("skew_normal_kernel", svblur.skew_normal_kernel, dict(fit=fit, kernel_size=9), "kernel_size", SIZE)

    xs, ys, ws = torch.zeros(10), torch.zeros(10), torch.ones(10)
    rb = dict(x=xs, y=ys, weight=ws, kernel_size=9)
    bad("rasterize_spots", svblur.rasterize_spots, rb, "x", [torch.zeros(7), torch.full((10,), NAN), "x"])
    bad("rasterize_spots", svblur.rasterize_spots, rb, "y", [torch.zeros(7), torch.full((10,), INF)])
    bad("rasterize_spots", svblur.rasterize_spots, rb, "weight", [torch.zeros(7), -torch.ones(10),
                                                                    torch.full((10,), NAN)])
    bad("rasterize_spots", svblur.rasterize_spots, rb, "kernel_size", SIZE)

    db = dict(lens=lens, x=0.3, y=0.2, pixel_pitch=PITCH, size=15)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "lens", lenses_bad())
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "x", [NAN, INF])
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "pixel_pitch", POSITIVE)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "size", SIZE)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "wavelength", POSITIVE)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "plane", CHOICE)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "pupil_samples", SIZE)
    bad("diffraction_kernel", svblur.diffraction_kernel, db, "supersample", SIZE)
    dc = dict(lens=lens, x=0.3, y=0.2, pixel_pitch=PITCH)
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "lens", lenses_bad())
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "pixel_pitch", POSITIVE)
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "wavelength", POSITIVE)
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "plane", CHOICE)
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "spot_ratio", NONNEG)  # 0: that test off
    bad("diffraction_criterion", svblur.diffraction_criterion, dc, "pixel_ratio", NONNEG)

    cooke = presets.cooke_triplet()
    rr = dict(lens=cooke, x=0.0, y=5.0, pixel_pitch=0.01, size=15)
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "lens", lenses_bad() + [camera()])
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "y", [NAN, INF])
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "pixel_pitch", POSITIVE)
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "size", SIZE)
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "wavelength", POSITIVE)
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "n_radial", SIZE)
    bad("real_ray_kernel", svblur.real_ray_kernel, rr, "ray_aiming", CHOICE)
    pd = dict(lens=cooke, x=0.0, y=2.0, pixel_pitch=0.004, size=15)
    bad("prescription_diffraction_kernel", svblur.prescription_diffraction_kernel, pd, "lens", lenses_bad())
    bad("prescription_diffraction_kernel", svblur.prescription_diffraction_kernel, pd, "pixel_pitch", POSITIVE)
    bad("prescription_diffraction_kernel", svblur.prescription_diffraction_kernel, pd, "size", SIZE)
    bad("prescription_diffraction_kernel", svblur.prescription_diffraction_kernel, pd, "wavelength", POSITIVE)
    bad("rgb_response", svblur.rgb_response, {}, "n_per_channel", SIZE)
    bad("rgb_response", svblur.rgb_response, {}, "lo_nm", [NAN, -1.0, 800.0])
    bad("rgb_response", svblur.rgb_response, {}, "hi_nm", [NAN, INF, 300.0])
    bad("model_names", svblur.model_names, {}, "optics", CHOICE)
    bad("register_model", svblur.register_model, {}, "model", ["gaussian", 3])


def field_cases() -> None:
    lens = camera()
    base = dict(lens=lens, image_size=(32, 32), pixel_pitch=PITCH, grid=(2, 2), kernel_size=9)
    F = svblur.PSFField
    bad("PSFField", F, base, "lens", lenses_bad())
    bad("PSFField", F, base, "image_size", [0, -5, (0, 32), (32,), "32", (32.5, 32), (NAN, 32)])
    bad("PSFField", F, base, "pixel_pitch", POSITIVE)
    bad("PSFField", F, base, "grid", [0, (0, 2), (2,), "2", 2.5, (-1, 2), 10**4])
    bad("PSFField", F, base, "kernel_size", SIZE + [10**6])  # an even K warns (half-pixel shift)
    bad("PSFField", F, base, "model", CHOICE)
    bad("PSFField", F, base, "axis", [(NAN, 0.0), (0.0,), "a", (INF, 0.0)])
    bad("PSFField", F, base, "distortion", CHOICE)
    bad("PSFField", F, base, "dtype", DTYPE)
    bad("PSFField", F, base, "device", ["bogus", 3])
    bad("PSFField", F, base, "symmetry", CHOICE)
    bad("PSFField", F, base, "channels", CHOICE)
    bad("PSFField", F, base, "photometry", CHOICE)
    bad("PSFField", F, base, "layout", CHOICE)
    bad("PSFField", F, base, "tracer", CHOICE)
    bad("PSFField", F, base, "bogus_option", [1])
    cooke = presets.cooke_triplet()
    bad("PSFField", F, {**base, "lens": cooke, "pixel_pitch": 0.1}, "ray_aiming", CHOICE)
    fo = small_field()
    bad("PSFField.operator", fo.operator, {}, "boundary", CHOICE)
    bad("PSFField.operator", fo.operator, {}, "window", CHOICE)

    sb = dict(lens=lens, image_size=(32, 32), pixel_pitch=PITCH)
    S = svblur.suggest_field_settings
    bad("suggest_field_settings", S, sb, "lens", lenses_bad())
    bad("suggest_field_settings", S, sb, "image_size", [0, (0, 32), "32"])
    bad("suggest_field_settings", S, sb, "pixel_pitch", POSITIVE)
    bad("suggest_field_settings", S, sb, "model", CHOICE)
    bad("suggest_field_settings", S, sb, "n_sigma", POSITIVE)
    bad("suggest_field_settings", S, sb, "tolerance", POSITIVE)
    bad("suggest_field_settings", S, sb, "max_grid", SIZE)
    bad("suggest_field_settings", S, sb, "max_kernel_size", SIZE)
    bad("suggest_field_settings", S, sb, "identity_radius", NONNEG)

    x = torch.rand(1, 1, 16, 16)
    pb = dict(lens=lens, x=x, pixel_pitch=PITCH, kernel_size=5, model="gaussian")
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "lens", lenses_bad())
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "x", images((1, 1, 16, 16)))
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "pixel_pitch", POSITIVE)
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "kernel_size", SIZE)
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "model", CHOICE)
    bad("per_pixel_blur", svblur.per_pixel_blur, pb, "chunk_elements", SIZE)
    tb = dict(lens=lens, x=x, pixel_pitch=PITCH, n_radial=4, n_angular=8)
    bad("traced_blur", svblur.traced_blur, tb, "lens", lenses_bad())
    bad("traced_blur", svblur.traced_blur, tb, "x", images((1, 1, 16, 16)))
    bad("traced_blur", svblur.traced_blur, tb, "pixel_pitch", POSITIVE)
    bad("traced_blur", svblur.traced_blur, tb, "n_radial", SIZE)
    bad("traced_blur", svblur.traced_blur, tb, "n_angular", SIZE)
    bad("traced_blur", svblur.traced_blur, tb, "supersample", SIZE)
    bad("traced_blur", svblur.traced_blur, tb, "chunk_elements", SIZE)


def operator_cases() -> None:
    ker = kernels()
    B = svblur.SpatiallyVaryingBlur
    base = dict(kernels=ker)
    bad("SpatiallyVaryingBlur", B, base, "kernels", [torch.rand(5, 5), torch.rand(2, 2, 0, 0),
                                                      torch.ones(2, 2, 5, 5, dtype=torch.int64),
                                                      torch.full((2, 2, 5, 5), NAN), "k", torch.rand(0, 2, 5, 5)])
    bad("SpatiallyVaryingBlur", B, base, "boundary", CHOICE)
    bad("SpatiallyVaryingBlur", B, base, "window", CHOICE)
    bad("SpatiallyVaryingBlur", B, base, "method", CHOICE)
    bad("SpatiallyVaryingBlur", B, base, "overlap", [NAN, -0.5, 2.0, "0.25"])
    bad("SpatiallyVaryingBlur", B, base, "tiling", CHOICE)
    bad("SpatiallyVaryingBlur", B, base, "image_size", [(0, 32), (32,), "32", -1])
    op = B(ker)
    bad("SpatiallyVaryingBlur.forward", op, {}, "x", images())
    bad("SpatiallyVaryingBlur.adjoint", op.adjoint, {}, "y", images(), names=("y", "x"))
    sv = svblur.spatially_varying_blur
    bad("spatially_varying_blur", sv, dict(x=torch.rand(1, 1, 32, 32), kernels=ker), "x", images())
    bad("spatially_varying_blur", sv, dict(x=torch.rand(1, 1, 32, 32), kernels=ker), "kernels",
        [torch.rand(5, 5), torch.full((2, 2, 5, 5), NAN)])
    sva = svblur.spatially_varying_blur_adjoint
    bad("spatially_varying_blur_adjoint", sva, dict(y=torch.rand(1, 1, 32, 32), kernels=ker), "y", images(),
        names=("y", "x"))
    bad("adjoint_test", svblur.adjoint_test, dict(op=op, shape=(1, 1, 32, 32)), "op", ["op", 3])
    bad("adjoint_test", svblur.adjoint_test, dict(op=op, shape=(1, 1, 32, 32)), "shape",
        [(1, 1, 0, 32), (32,), "s", (1, 1, -1, 32)])
    bad("adjoint_test", svblur.adjoint_test, dict(op=op, shape=(1, 1, 32, 32)), "dtype", DTYPE)
    bad("adjoint_test", svblur.adjoint_test, dict(op=op, shape=(1, 1, 32, 32)), "generator", GEN)
    ob = dict(op=op, shape=(1, 1, 32, 32), n_iter=3)
    bad("operator_norm", svblur.operator_norm, ob, "op", ["op", 3])
    bad("operator_norm", svblur.operator_norm, ob, "shape", [(1, 1, 0, 32), "s"])
    bad("operator_norm", svblur.operator_norm, ob, "n_iter", SIZE)
    bad("operator_norm", svblur.operator_norm, ob, "tol", [NAN, -1.0])
    bad("operator_norm", svblur.operator_norm, ob, "generator", GEN)
    bad("operator_norm", svblur.operator_norm, ob, "dtype", DTYPE)

    from svblur.operator.polar import PolarBlur
    pf = svblur.PSFField(camera(), image_size=(32, 32), pixel_pitch=PITCH, kernel_size=9, layout="polar")
    pop = pf.operator()
    bad("PolarBlur.forward", pop, {}, "x", images(fixed_size=True))
    bad("PolarBlur.adjoint", pop.adjoint, {}, "y", images(fixed_size=True), names=("y", "x"))
    pb = dict(kernels=pop.kernels, layout=pop.layout, image_size=(32, 32))
    bad("PolarBlur", PolarBlur, pb, "kernels", [torch.rand(5, 5), torch.full_like(pop.kernels, NAN), "k"])
    bad("PolarBlur", PolarBlur, pb, "layout", ["layout", 3])
    bad("PolarBlur", PolarBlur, pb, "image_size", [0, (0, 32), "32"])
    bad("PolarBlur", PolarBlur, pb, "boundary", CHOICE)
    bad("PolarBlur", PolarBlur, pb, "tile", SIZE)
    bad("PolarBlur", PolarBlur, pb, "axis", [(NAN, 0.0), "a"])


def deconv_cases() -> None:
    op = small_op()
    y = op(torch.rand(1, 1, 32, 32)).detach()
    for name, fn in [("deconvolve", svblur.deconvolve), ("richardson_lucy", svblur.richardson_lucy),
                     ("conjugate_gradient", svblur.conjugate_gradient), ("total_variation", svblur.total_variation)]:
        base = dict(y=y, op=op, n_iter=2)
        bad(name, fn, base, "y", images())
        bad(name, fn, base, "op", ["op", 3, None])
        bad(name, fn, base, "n_iter", SIZE)
        bad(name, fn, base, "tol", [NAN, -1.0, "t"])
        bad(name, fn, base, "noise_sigma", [NAN, INF, 0.0, -1.0])
        bad(name, fn, base, "x0", [torch.rand(1, 1, 8, 8), torch.full_like(y, NAN), "x0"])
        bad(name, fn, base, "callback", ["cb", 3])
    D = svblur.deconvolve
    base = dict(y=y, op=op, n_iter=2)
    bad("deconvolve", D, base, "method", CHOICE)
    bad("deconvolve", D, base, "noise", CHOICE)
    bad("deconvolve", D, {**base, "noise": presets_sensor()}, "iso", [NAN, 0.0, -100.0, "100"])
    bad("richardson_lucy", svblur.richardson_lucy, base, "tv_weight", NONNEG)
    bad("richardson_lucy", svblur.richardson_lucy, {**base, "tv_weight": 0.01}, "tv_epsilon", POSITIVE)
    bad("conjugate_gradient", svblur.conjugate_gradient, base, "weight", NONNEG)
    bad("conjugate_gradient", svblur.conjugate_gradient, base, "penalty", CHOICE)
    bad("conjugate_gradient", svblur.conjugate_gradient, {**base, "noise_sigma": 0.01}, "discrepancy_tau",
        [NAN, 0.1, -1.0])
    bad("total_variation", svblur.total_variation, base, "weight", NONNEG)
    bad("total_variation", svblur.total_variation, base, "algorithm", CHOICE)
    bad("total_variation", svblur.total_variation, base, "bounds", [(1.0, 0.0), (NAN, None), "b", (0.0,)])
    bad("total_variation", svblur.total_variation, base, "n_inner", SIZE)
    bad("total_variation", svblur.total_variation, base, "op_norm", POSITIVE)
    bad("estimate_noise_sigma", svblur.estimate_noise_sigma, {}, "y", images())


def presets_sensor() -> svblur.Sensor:
    return svblur.camera_sensor("nikon_d850")


def augmentation_cases() -> None:
    x = torch.rand(2, 3, 32, 32)
    R = svblur.RandomLensBlur
    rbase = dict(p=1.0, generator=torch.Generator().manual_seed(0))
    for p in ("defocus", "spherical", "coma", "astigmatism", "field_curvature", "distortion"):
        bad("RandomLensBlur", R, rbase, p, [NAN, INF, "1", (2.0, 1.0), (NAN, 1.0), (0.0, 1.0, 2.0)])
    bad("RandomLensBlur", R, rbase, "f_number", [NAN, 0.0, -2.8, (0.0, 2.0), "2.8"])
    bad("RandomLensBlur", R, rbase, "p", PROB)
    bad("RandomLensBlur", R, rbase, "generator", GEN)
    bad("RandomLensBlur", R, rbase, "pixel_pitch", POSITIVE)
    bad("RandomLensBlur", R, rbase, "reference_f_number", POSITIVE)
    bad("RandomLensBlur", R, rbase, "lenses", ["lens", 3, [], [None]], names=("lens",))
    bad("RandomLensBlur", R, rbase, "options", ["o", 3, {"bogus": 1}])
    bad("RandomLensBlur", R, rbase, "camera", ["cam", 3])
    aug = R(**rbase)
    bad("RandomLensBlur.forward", aug, {}, "input", images((1, 3, 32, 32)), names=("input", "x", "image"))
    L = svblur.LensBlur
    lb = dict(lens={"defocus": 1.0})
    bad("LensBlur", L, lb, "lens", [3, "bogus", {"bogus": 1.0}, {"defocus": NAN}, None],
        names=("blur sizes", "defocus"))  # a dict of blur sizes: its keys are named
    bad("LensBlur", L, {"lens": camera()}, "pixel_pitch", POSITIVE)
    bad("LensBlur", L, lb, "options", ["o", 3])
    bad("LensBlur", L, lb, "generator", GEN)
    layer = L({"defocus": 1.0})
    bad("LensBlur.forward", layer, {}, "input", images((1, 3, 32, 32)), names=("input", "x", "image"))
    lbb = dict(x=x, lens=camera(), pixel_pitch=PITCH)
    bad("lens_blur", svblur.lens_blur, lbb, "x", images((2, 3, 32, 32)))
    bad("lens_blur", svblur.lens_blur, lbb, "lens", lenses_bad())
    bad("lens_blur", svblur.lens_blur, lbb, "pixel_pitch", POSITIVE)
    bad("lens_blur", svblur.lens_blur, lbb, "options", ["o", 3])
    bs = dict(image_size=(32, 32), defocus=1.0)
    bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, "image_size", [0, (0, 32), "32", (32,)])
    for p in ("defocus", "spherical", "coma", "astigmatism", "field_curvature"):
        bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, p, [NAN, INF, "1"])
    bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, "distortion", [NAN, INF, "2"])  # percent
    bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, "f_number", POSITIVE)
    bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, "reference_f_number", POSITIVE)
    bad("blur_sizes_to_lens", svblur.blur_sizes_to_lens, bs, "camera", ["cam", 3])
    ls = dict(lens=camera(), image_size=(32, 32), pixel_pitch=PITCH)
    bad("lens_blur_sizes", svblur.lens_blur_sizes, ls, "lens", lenses_bad())
    bad("lens_blur_sizes", svblur.lens_blur_sizes, ls, "image_size", [0, (0, 32), "32"])
    bad("lens_blur_sizes", svblur.lens_blur_sizes, ls, "pixel_pitch", POSITIVE)
    S = svblur.LensParameterSampler
    for p in ("defocus", "spherical", "coma", "astigmatism", "field_curvature", "distortion"):
        bad("LensParameterSampler", S, {}, p, [NAN, (2.0, 1.0), "x", (0.0, 1.0, 2.0)])
    bad("LensParameterSampler", S, {}, "f_number", [0.0, -1.0, NAN])
    V = svblur.VirtualCamera
    bad("VirtualCamera", V, {}, "pixel_pitch", POSITIVE)
    bad("VirtualCamera", V, {}, "half_field_angle_deg", [NAN, 0.0, -5.0, 90.0, 120.0, "20"])
    bad("VirtualCamera", V, {}, "pupil_magnification", [NAN, 0.0, INF])
    bad("VirtualCamera", V, {}, "wavelength", POSITIVE)
    Opt = svblur.RenderOptions
    bad("RenderOptions", Opt, {}, "model", CHOICE)
    bad("RenderOptions", Opt, {}, "boundary", CHOICE)
    bad("RenderOptions", Opt, {}, "grid", [0, (0, 2), "2", (2,)])
    bad("RenderOptions", Opt, {}, "kernel_size", SIZE + [8])
    bad("RenderOptions", Opt, {}, "tolerance", POSITIVE)
    bad("RenderOptions", Opt, {}, "max_grid", SIZE)
    bad("RenderOptions", Opt, {}, "max_kernel_size", SIZE)
    bad("RenderOptions", Opt, {}, "n_sigma", POSITIVE)
    bad("RenderOptions", Opt, {}, "identity_radius", NONNEG)
    bad("RenderOptions", Opt, {}, "window", CHOICE)
    bad("RenderOptions", Opt, {}, "photometry", CHOICE)
    bad("RenderOptions", Opt, {}, "psf_kwargs", ["p", 3])


def sensor_cases() -> None:
    sb = dict(gain=1.0, read_noise=2.0, full_well=10000.0, black_level=64.0, bit_depth=12)
    S = svblur.Sensor
    bad("Sensor", S, sb, "gain", POSITIVE)
    bad("Sensor", S, sb, "read_noise", NONNEG)
    bad("Sensor", S, sb, "full_well", POSITIVE)
    bad("Sensor", S, sb, "black_level", NONNEG)
    bad("Sensor", S, sb, "bit_depth", SIZE + [64])
    bad("Sensor", S, sb, "base_iso", POSITIVE)
    bad("Sensor", S, sb, "dark_current", NONNEG)
    bad("Sensor", S, sb, "prnu", NONNEG + [2.0])
    bad("Sensor", S, sb, "dsnu", NONNEG)
    bad("Sensor", S, sb, "cfa", CHOICE)
    bad("Sensor", S, sb, "quantum_efficiency", [NAN, -0.1, 1.5, "q"])
    bad("Sensor", S, sb, "adc_noise", NONNEG)
    bad("Sensor", S, sb, "read_noise_law", [(NAN, 1.0), (1.0,), "r"])  # any (slope, bias) is a law
    bad("Sensor", S, sb, "pattern_seed", [2.5, "s", NAN])
    sensor = S(**sb)
    e = torch.rand(1, 1, 16, 16) * 1000
    cb = dict(electrons=e, generator=torch.Generator().manual_seed(0))
    bad("Sensor.capture", sensor.capture, cb, "electrons", images((1, 1, 16, 16)) + [-e])
    bad("Sensor.capture", sensor.capture, cb, "iso", POSITIVE)
    bad("Sensor.capture", sensor.capture, cb, "exposure", NONNEG)  # exposure 0: no light, allowed
    bad("Sensor.capture", sensor.capture, cb, "generator", GEN)
    bad("Sensor.capture", sensor.capture, cb, "shot_noise", CHOICE)
    bad("Sensor.capture", sensor.capture, cb, "normals", CHOICE)
    raw = sensor.capture(e, generator=torch.Generator().manual_seed(0))
    bad("Sensor.develop", sensor.develop, dict(raw=raw), "raw", images((1, 1, 16, 16)))
    bad("Sensor.develop", sensor.develop, dict(raw=raw), "iso", POSITIVE)
    bad("Sensor.develop", sensor.develop, dict(raw=raw), "scale", POSITIVE)
    bad("Sensor.develop", sensor.develop, dict(raw=raw), "demosaic_method", CHOICE)
    bad("Sensor.variance_dn", sensor.variance_dn, dict(mean_electrons=100.0), "mean_electrons", [NAN, -1.0, "m"])
    bad("Sensor.variance_dn", sensor.variance_dn, dict(mean_electrons=100.0), "iso", POSITIVE)
    RS = svblur.RandomSensor
    rb = dict(sensors="nikon_d850", generator=torch.Generator().manual_seed(0))
    bad("RandomSensor", RS, rb, "sensors", ["bogus", 3, [], [3]], names=("camera",))
    bad("RandomSensor", RS, rb, "iso", [NAN, 0.0, -100.0, (6400.0, 100.0), (0.0, 100.0), "iso"])
    bad("RandomSensor", RS, rb, "exposure", [NAN, 0.0, -1.0, (2.0, 1.0), "e"])
    bad("RandomSensor", RS, rb, "demosaic", CHOICE)
    bad("RandomSensor", RS, rb, "normals", CHOICE)
    bad("RandomSensor", RS, rb, "shot_noise", CHOICE)
    bad("RandomSensor", RS, rb, "generator", GEN)
    bad("RandomSensor", RS, rb, "p", PROB)
    rs = RS(**rb)
    bad("RandomSensor.forward", rs, {}, "input", images((1, 3, 16, 16)), names=("input", "x", "image"))
    rgb = torch.rand(1, 3, 16, 16)
    bad("mosaic", svblur.mosaic, dict(rgb=rgb), "rgb", images((1, 3, 16, 16)) + [torch.rand(1, 2, 16, 16)])
    bad("mosaic", svblur.mosaic, dict(rgb=rgb), "cfa", CHOICE)
    mraw = svblur.mosaic(rgb)
    bad("demosaic", svblur.demosaic, dict(raw=mraw), "raw", images((1, 1, 16, 16)) + [torch.rand(1, 3, 16, 16)])
    bad("demosaic", svblur.demosaic, dict(raw=mraw), "cfa", CHOICE)
    bad("demosaic", svblur.demosaic, dict(raw=mraw), "method", CHOICE)
    bad("camera_sensor", svblur.camera_sensor, dict(name="nikon_d850"), "name", CHOICE, names=("camera",))
    bad("camera_sensor", svblur.camera_sensor, dict(name="nikon_d850"), "cfa", CHOICE)
    bad("camera_sensor", svblur.camera_sensor, dict(name="nikon_d850"), "gain", [NAN, -1.0])
    ri = dict(optics=camera(), x=0.3, y=0.2)
    bad("relative_illumination", svblur.relative_illumination, ri, "optics", lenses_bad())
    bad("relative_illumination", svblur.relative_illumination, ri, "x", [NAN, INF, "x"])
    bad("relative_illumination", svblur.relative_illumination, {**ri, "optics": presets.cooke_triplet()},
        "wavelength", POSITIVE)


def calibration_cases() -> None:
    img = torch.zeros(64, 64)
    img[16, 16] = img[16, 48] = img[48, 16] = img[48, 48] = 1.0
    base = dict(image=img, pixel_pitch=PITCH, aperture_radius=0.47, pupil_magnification=1.0, z1=5.0, z2=4.9,
                max_iter=1)
    fl = svblur.fit_lens
    bad("fit_lens", fl, base, "image", images((64, 64)) + [torch.rand(0, 0)])
    bad("fit_lens", fl, base, "pixel_pitch", POSITIVE)
    bad("fit_lens", fl, base, "aperture_radius", POSITIVE)
    bad("fit_lens", fl, base, "pupil_magnification", [NAN, 0.0, INF])
    bad("fit_lens", fl, base, "z1", [NAN, 0.0])
    bad("fit_lens", fl, base, "z2", POSITIVE)
    bad("fit_lens", fl, base, "fit", [("G",), "B", (), 3])
    bad("fit_lens", fl, base, "model", CHOICE)
    bad("fit_lens", fl, base, "threshold", POSITIVE)
    bad("fit_lens", fl, base, "max_iter", [-1, 2.5, "3"])
    bad("fit_lens", fl, base, "ray_spacing", POSITIVE)
    bad("fit_lens", fl, base, "n_branches", SIZE)
    bad("fit_lens", fl, base, "gain", POSITIVE)
    bad("fit_lens", fl, base, "saturation", POSITIVE)
    bad("fit_lens", fl, base, "positions", [torch.full((2, 2), NAN), torch.zeros(3), "p"])
    bad("fit_lens", fl, base, "axis", [(NAN, 0.0), "a", (0.0,)])
    bad("fit_lens", fl, base, "initial", ["i", {"G": 1.0}, {"B": NAN}])
    sharp = torch.rand(48, 48)
    pair = dict(blurred=sharp.clone(), sharp=sharp, pixel_pitch=PITCH, aperture_radius=0.47,
                pupil_magnification=1.0, z1=5.0, z2=4.9, max_iter=1)
    fp = svblur.fit_lens_from_pair
    bad("fit_lens_from_pair", fp, pair, "blurred", images((48, 48)) + [torch.rand(40, 48)])
    bad("fit_lens_from_pair", fp, pair, "sharp", images((48, 48)))
    bad("fit_lens_from_pair", fp, pair, "pixel_pitch", POSITIVE)
    bad("fit_lens_from_pair", fp, pair, "kernel_size", SIZE)
    bad("fit_lens_from_pair", fp, pair, "model", CHOICE)


def depth_cases() -> None:
    lens = svblur.ThickLens.preset("single_lens_camera")
    base = dict(lens=lens, image_size=(32, 32), pixel_pitch=PITCH, focus_distance=300.0)
    D = svblur.DepthBlur
    bad("DepthBlur", D, base, "lens", lenses_bad()[:2])
    bad("DepthBlur", D, base, "image_size", [0, (0, 32), "32"])
    bad("DepthBlur", D, base, "pixel_pitch", POSITIVE)
    bad("DepthBlur", D, base, "focus_distance", [NAN, 0.0, -10.0, "near"])  # inf: focused at infinity
    bad("DepthBlur", D, base, "tolerance", POSITIVE)
    bad("DepthBlur", D, base, "negligible_px", NONNEG)
    bad("DepthBlur", D, base, "hidden", CHOICE)
    bad("DepthBlur", D, base, "model", CHOICE)
    bad("DepthBlur", D, base, "boundary", CHOICE)
    bad("DepthBlur", D, base, "max_layers", SIZE)
    bad("DepthBlur", D, base, "dtype", DTYPE)
    db = D(**base)
    img, depth = torch.rand(1, 3, 32, 32), torch.full((1, 1, 32, 32), 500.0)
    bad("DepthBlur.forward", db, dict(image=img, depth=depth), "image", images((1, 3, 32, 32), fixed_size=True))
    nd = depth.clone()
    nd[0, 0, 3, 3] = NAN
    bad("DepthBlur.forward", db, dict(image=img, depth=depth), "depth",
        [nd, torch.zeros_like(depth), -depth, torch.rand(1, 1, 16, 16),
         torch.ones(1, 1, 32, 32, dtype=torch.int64), "d"])
    dbb = dict(image=img, depth=depth, lens=lens, pixel_pitch=PITCH, focus_distance=300.0)
    bad("depth_blur", svblur.depth_blur, dbb, "image", images((1, 3, 32, 32), fixed_size=True))
    bad("depth_blur", svblur.depth_blur, dbb, "depth", [nd, -depth, torch.rand(1, 1, 16, 16)])
    bad("depth_blur", svblur.depth_blur, dbb, "focus_distance", [NAN, -1.0])
    T = svblur.ThickLens
    tb = dict(lens=camera(), focal_length=4.0, object_distance=500.0)
    bad("ThickLens", T, tb, "lens", lenses_bad())
    bad("ThickLens", T, tb, "focal_length", POSITIVE)
    bad("ThickLens", T, tb, "object_distance", [NAN, 0.0, -1.0, "d"])
    R = svblur.RandomDepthBlur
    rb = dict(optics=lens, pixel_pitch=PITCH, generator=torch.Generator().manual_seed(0))
    bad("RandomDepthBlur", R, rb, "optics", lenses_bad()[:2])
    bad("RandomDepthBlur", R, rb, "pixel_pitch", POSITIVE)
    bad("RandomDepthBlur", R, rb, "p", PROB)
    bad("RandomDepthBlur", R, rb, "focus_range", [(NAN, 100.0), (500.0, 100.0), (-1.0, 100.0), "f", (100.0,)])
    bad("RandomDepthBlur", R, rb, "aperture_scale", [(NAN, 1.0), (2.0, 0.5), (0.0, 1.0), "a"])
    bad("RandomDepthBlur", R, rb, "generator", GEN)


def lens_cases() -> None:
    Sf = svblur.Surface
    bad("Surface", Sf, dict(radius=50.0, thickness=5.0, material="N-BK7"), "radius", [NAN, 0.0, "r"])
    bad("Surface", Sf, dict(radius=50.0, thickness=5.0, material="N-BK7"), "thickness", [NAN, INF, "t"])
    bad("Surface", Sf, dict(radius=50.0, thickness=5.0, material="N-BK7"), "semi_diameter", [NAN, 0.0, -1.0, "s"])
    bad("Surface", Sf, dict(radius=50.0, thickness=5.0, material="N-BK7"), "conic", [NAN, INF, "c"])
    bad("Surface", Sf, dict(radius=50.0, thickness=5.0, material="N-BK7"), "aspheric", [(NAN,), "a", (INF, 0.0)])
    cooke = presets.cooke_triplet()
    surfs = list(cooke.surfaces)
    P = svblur.Prescription
    pb = dict(surfaces=surfs, f_number=4.5, field_angle=20.0)
    bad("Prescription", P, pb, "surfaces", [[], "s", 3, [3]], names=("surface",))
    bad("Prescription", P, pb, "entrance_pupil_diameter", POSITIVE)
    bad("Prescription", P, pb, "f_number", POSITIVE)
    bad("Prescription", P, pb, "object_distance", [NAN, 0.0, "d"])
    bad("Prescription", P, pb, "wavelength", POSITIVE + [0.5])
    bad("Prescription", P, pb, "wavelengths", [[], [NAN], [-5e-4], "w", [5e-4, 0.0]])
    bad("Prescription", P, {**pb, "wavelengths": [5e-4, 6e-4]}, "wavelength_weights",
        [[1.0], [NAN, 1.0], [-1.0, 2.0], [0.0, 0.0], "w"])
    bad("Prescription", P, pb, "field_angle", [NAN, 90.0, 100.0, "f"])  # (-90, 90): a sign is a direction
    bad("Prescription", P, {**pb, "field_angle": None}, "field_height", [NAN, INF, "f"])
    bad("Prescription", P, pb, "ray_aiming", CHOICE)
    bad("Prescription.at_object_distance", cooke.at_object_distance, {}, "distance", [NAN, 0.0, "d"])
    bad("Prescription.focus", cooke.focus, {}, "distance", [NAN, 0.0, -1.0, "d"])
    bad("Prescription.paraxial", cooke.paraxial, {}, "wavelength", POSITIVE[:3] + POSITIVE[4:])
    bad("Prescription.refocus", cooke.refocus, {}, "dz", [NAN, INF, "d"])
    bad("Prescription.replace", cooke.replace, {}, "f_number", [NAN, 0.0, -1.0])
    bad("Prescription.replace", cooke.replace, {}, "bogus", [1])
    bad("Prescription.scaled", cooke.scaled, {}, "factor", [NAN, 0.0, -1.0, INF, "f"])
    bad("Prescription.scaled", cooke.scaled, {}, "focal_length", [NAN, 0.0, INF])
    bad("Prescription.seidel", cooke.seidel, {}, "wavelength", POSITIVE[:3] + POSITIVE[4:])
    bad("Prescription.seidel", cooke.seidel, {}, "field_height", [NAN, INF])
    bad("Prescription.to_lens", cooke.to_lens, {}, "wavelength", POSITIVE[:3] + POSITIVE[4:])
    bad("Prescription.to_lens", cooke.to_lens, {}, "defocus", [NAN, INF, "d"])
    bad("Prescription.with_stop", cooke.with_stop, {}, "surface", [-100, 100, 2.5, "s"])
    bad("Prescription.stack", P.stack, {}, "prescriptions", [[], "p", [3]], names=("prescription",))
    bad("Prescription.tensors", cooke.tensors, {}, "wavelengths", [[NAN], [-1.0], "w"], names=("wavelength",))
    bad("Prescription.tensors", cooke.tensors, {}, "dtype", DTYPE)
    bad("Prescription.paraxial_image_point", cooke.paraxial_image_point, dict(x=0.0, y=0.1), "x", [NAN, INF, "x"])
    bad("Prescription.from_dict", P.from_dict, {}, "d", ["d", 3, {}, {"surfaces": "x"}])
    bad("Prescription.from_file", P.from_file, {}, "path", ["/nonexistent/lens.zmx", 3, _garbage_file()],
        names=("path", "lens.zmx", "garbage", "file"))
    bad("read_zemax", svblur.read_zemax, {}, "path", ["/nonexistent/lens.zmx", 3, _garbage_file()],
        names=("path", "lens.zmx", "garbage", "file"))
    bad("write_zemax", svblur.write_zemax, dict(path=os.path.join(tempfile.gettempdir(), "fuzz_out.zmx")), "p",
        ["p", 3, camera()], names=("p", "prescription"))
    bad("write_zemax", svblur.write_zemax, dict(p=cooke), "path", [3, "/nonexistent/dir/x.zmx"],
        names=("path", "/nonexistent"))
    ri = svblur.refractive_index
    bad("refractive_index", ri, dict(material="N-BK7", wavelength=5.875e-4), "material", ["NOT-A-GLASS", None],
        names=("material", "glass"))  # a number is a constant index
    bad("refractive_index", ri, dict(material="N-BK7", wavelength=5.875e-4), "wavelength", POSITIVE + [[NAN]])
    tr = dict(lens=cooke, x=0.0, y=0.2)
    bad("trace_rays", svblur.trace_rays, tr, "lens", lenses_bad())
    bad("trace_rays", svblur.trace_rays, tr, "x", [NAN, INF, "x"])
    bad("trace_rays", svblur.trace_rays, tr, "ray_aiming", CHOICE)
    bad("trace_rays", svblur.trace_rays, tr, "plane", CHOICE)
    bad("trace_rays", svblur.trace_rays, tr, "n_radial", SIZE)
    bad("trace_rays", svblur.trace_rays, tr, "n_angular", SIZE)
    bad("trace_rays", svblur.trace_rays, tr, "wavelengths", [[NAN], [-1.0], "w", [0.0]], names=("wavelength",))
    bad("trace_rays", svblur.trace_rays, tr, "aim_tolerance", [NAN, -1.0, 0.0])
    bad("trace_rays", svblur.trace_rays, tr, "pupil", [(torch.zeros(3), torch.zeros(4)), "p",
                                                       (torch.full((3,), NAN), torch.zeros(3))])
    bad("spot_diagram", svblur.spot_diagram, dict(lens=cooke), "lens", lenses_bad())
    bad("spot_diagram", svblur.spot_diagram, dict(lens=cooke), "x", [NAN, INF])
    tg = dict(lens=cooke, field=(0.0, 0.0))
    bad("trace_general", svblur.trace_general, tg, "lens", lenses_bad())
    bad("trace_general", svblur.trace_general, tg, "field", [(NAN, 0.0), "f", (0.0,)])
    bad("trace_general", svblur.trace_general, tg, "n_radial", SIZE)
    bad("trace_general", svblur.trace_general, tg, "n_angular", SIZE)
    bad("trace_general", svblur.trace_general, tg, "wavelength", [-1, 5, 2.5, "w"])
    bad("first_order", svblur.first_order, dict(lens=cooke), "lens", lenses_bad())
    bad("first_order", svblur.first_order, dict(lens=cooke), "wavelength", [-1, 5, 2.5])
    Tl = svblur.Tolerance
    tl = dict(operand="TTHI", first=1, low=-0.05, high=0.05)
    bad("Tolerance", Tl, tl, "operand", ["BOGUS", 3])
    bad("Tolerance", Tl, tl, "first", [-1, 2.5, "1"])
    bad("Tolerance", Tl, tl, "low", [NAN, INF, 1.0])
    bad("Tolerance", Tl, tl, "high", [NAN, INF, -1.0])
    bad("Tolerance", Tl, tl, "distribution", CHOICE)
    bad("Tolerance", Tl, tl, "n_sigma", POSITIVE[:3] + POSITIVE[4:])
    bad("Tolerances", svblur.Tolerances, {}, "items", ["i", 3, [3]])
    tols = svblur.Tolerances([Tl(**tl)])
    tsb = dict(prescription=cooke, generator=torch.Generator().manual_seed(0))
    bad("Tolerances.sample", tols.sample, tsb, "prescription", lenses_bad())
    bad("Tolerances.sample", tols.sample, tsb, "generator", GEN)
    bad("Tolerances.draw", tols.draw, {}, "n", [-3, 2.5, "5", NAN])  # n = 0: no draws
    bad("Tolerances.apply", tols.apply, dict(prescription=cooke, values=[0.01]), "values",
        [[NAN], [0.01, 0.02], "v", [INF]])


def _garbage_file() -> str:
    path = os.path.join(tempfile.gettempdir(), "svblur_fuzz_garbage.zmx")
    with open(path, "wb") as f:
        f.write(b"\x00\xff garbage \x01 SURF x\nCURV nan\n")
    return path


def preset_cases() -> None:
    bad("presets.single_lens_camera", presets.single_lens_camera, {}, "defocus", [NAN, INF, "d"])
    bad("presets.single_lens_camera", presets.single_lens_camera, {}, "aperture_reading", CHOICE)
    bad("presets.ir_telescope", presets.ir_telescope, {}, "defocus", [NAN, INF, "d"])
    bad("presets.ir_telescope", presets.ir_telescope, {}, "aperture_reading", CHOICE)
    bad("presets.table2_singlet", presets.table2_singlet, {}, "aperture_reading", CHOICE)
    bad("set_memory_limit", svblur.set_memory_limit, {}, "limit", [-1, 0, "abc", NAN, INF, [1]])


def cli_cases() -> None:
    from svblur.cli.simulate import main
    tmp = tempfile.mkdtemp(prefix="svblur_fuzz_")
    src = os.path.join(tmp, "in")
    os.makedirs(src)
    import imageio.v3 as iio
    iio.imwrite(os.path.join(src, "a.png"), (np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8))
    out = os.path.join(tmp, "out")

    def run(argv: list[str]) -> Any:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(argv)
            except SystemExit as e:
                code = e.code
        text = err.getvalue()
        if code not in (0, None):
            raise _CLIError(f"exit {code}: {text.strip().splitlines()[-1] if text.strip() else ''}")
        return torch.zeros(1)

    common = [src, out, "--preset", "single_lens_camera", "--quiet"]
    for opt, vals in [("--preset-defocus", ["nan", "inf", "x"]), ("--pixel-pitch", ["0", "-1", "nan", "inf"]),
                      ("--workers", ["0", "-2"]), ("--seed", ["-1", "x"]), ("--rank", ["-1", "5"]),
                      ("--world-size", ["0", "-1"]), ("--device", ["bogus"]), ("--iso", ["0", "-5", "nan"]),
                      ("--exposure", ["0", "-1", "nan"]), ("--format", ["bogus"]), ("--sensor", ["bogus"])]:
        for v in vals:
            extra = ["--sensor", "nikon_d850"] if opt in ("--iso", "--exposure") else []
            if opt == "--rank":
                extra = ["--world-size", "2"]
            names = (opt, opt.lstrip("-").replace("-", "_"), opt.lstrip("-").replace("-", "."))
            CASES.append(Case("svblur-simulate", opt, v,
                              lambda opt=opt, v=v, extra=extra: run(common + extra + [opt, v]), "error", names))
    CASES.append(Case("svblur-simulate", "--preset", "bogus",
                      lambda: run([src, out, "--preset", "bogus", "--quiet"]), "error", ("--preset", "preset")))
    CASES.append(Case("svblur-simulate", "--blur", "defocus=nan",
                      lambda: run([src, out, "--blur", "defocus=nan", "--quiet"]), "error", ("defocus", "--blur")))
    CASES.append(Case("svblur-simulate", "--blur", "bogus=1",
                      lambda: run([src, out, "--blur", "bogus=1", "--quiet"]), "error", ("bogus", "--blur")))
    CASES.append(Case("svblur-simulate", "input", "missing folder",
                      lambda: run([os.path.join(tmp, "nope"), out, "--preset", "single_lens_camera", "--quiet"]),
                      "error", ("input", "nope")))


class _CLIError(ValueError):
    """A CLI exit with a non-zero status: counted as a clear error when its last line names the option."""


# ----------------------------------------------------------------------------- hard cases
def hard_cases() -> None:
    for dtype in (torch.float32, torch.float64):
        _hard_cases_in(dtype)
    _hard_real_ray_cases()


def _hard_cases_in(dtype: torch.dtype) -> None:
    """The hard cases of the paper's model, the operator, the solvers and the sensor in ``dtype``."""
    dn = str(dtype).replace("torch.", "")
    in_focus = svblur.Lens(aperture_radius=0.5, z1=5.0, z2=5.0)          # in focus, no aberration: a delta
    no_coma = svblur.Lens(B=-0.04, C=-0.17, D=-0.28, aperture_radius=0.47, z1=5.0, z2=4.9)
    pure_coma = svblur.Lens(F=0.05, aperture_radius=0.47, z1=5.0, z2=5.0)  # skewness beyond a skew-normal
    at_infinity = svblur.Lens(B=-0.04, F=8e-3, aperture_radius=0.47, z1=INF, z2=4.0)
    huge_defocus = svblur.Lens(B=-0.04, aperture_radius=0.47, z1=5.0, z2=0.05)
    astig_line = svblur.Lens(C=-0.5, aperture_radius=0.47, z1=5.0, z2=5.0)
    cases = {"in focus": in_focus, "no coma": no_coma, "pure coma": pure_coma, "object at infinity": at_infinity,
             "huge defocus": huge_defocus, "astigmatic line": astig_line}
    for label, lens in cases.items():
        for model in ("gaussian", "skew_normal", "rays", "diffraction"):
            size = 33 if label != "huge defocus" else 65
            hard("psf_kernel", f"{label}, {model}, {dn}",
                 lambda lens=lens, model=model, size=size: svblur.psf_kernel(
                     lens, 0.2, 0.1, PITCH, kernel_size=size, model=model, dtype=dtype,
                     **({"wavelength": 5.5e-4} if model == "diffraction" else {})))
        hard("psf_kernel", f"{label}, on axis, gaussian, {dn}",
             lambda lens=lens: svblur.psf_kernel(lens, 0.0, 0.0, PITCH, kernel_size=33, dtype=dtype))
        hard("PSFField+operator", f"{label}, {dn}", lambda lens=lens: _field_forward(lens, dtype))
        hard("RandomLensBlur", f"zero blur, {dn}", lambda: svblur.RandomLensBlur(
            defocus=0.0, coma=0.0, astigmatism=0.0, field_curvature=0.0, p=1.0,
            generator=torch.Generator().manual_seed(0))(torch.rand(1, 3, 32, 32, dtype=dtype)))
    hard("deconvolve", f"zero image, {dn}", lambda: svblur.deconvolve(
        torch.zeros(1, 1, 32, 32, dtype=dtype), small_op(), n_iter=3))
    hard("deconvolve", f"tiny image 1e-30, {dn}", lambda: svblur.deconvolve(
        torch.full((1, 1, 32, 32), 1e-30, dtype=dtype), small_op(), n_iter=3, method="richardson_lucy"))
    hard("Sensor.capture", f"zero light, {dn}", lambda: presets_sensor().capture(
        torch.zeros(1, 1, 16, 16, dtype=dtype), generator=torch.Generator().manual_seed(0)))
    hard("Sensor.capture", f"saturating light, {dn}", lambda: presets_sensor().capture(
        torch.full((1, 1, 16, 16), 1e9, dtype=dtype), generator=torch.Generator().manual_seed(0)))
    hard("DepthBlur", f"all at infinity, {dn}", lambda: svblur.DepthBlur(
        svblur.ThickLens.preset("single_lens_camera"), (32, 32), PITCH, 300.0, dtype=dtype)(
            torch.rand(1, 3, 32, 32, dtype=dtype), torch.full((1, 1, 32, 32), INF, dtype=dtype)))
    hard("rasterize_spots", f"all-zero weights, {dn}", lambda: svblur.rasterize_spots(
        torch.ones(10, dtype=dtype), torch.zeros(10, dtype=dtype), torch.zeros(10, dtype=dtype), kernel_size=9))
    hard("relative_illumination", f"object at infinity, {dn}", lambda: svblur.relative_illumination(
        svblur.Lens(aperture_radius=0.47, z1=INF, z2=4.0), torch.tensor(0.3, dtype=dtype), 0.0))


def _hard_real_ray_cases() -> None:
    cooke = presets.cooke_triplet()
    hard("real_ray_kernel", "on axis, object at infinity", lambda: svblur.real_ray_kernel(cooke, 0.0, 0.0, 0.01, 15))
    hard("real_ray_kernel", "edge of field",
         lambda: svblur.real_ray_kernel(cooke, 0.0, float(cooke.max_field), 0.01, 15))
    hard("real_ray_kernel", "near object", lambda: svblur.real_ray_kernel(
        cooke.at_object_distance(500.0), 0.0, 2.0, 0.01, 31))
    hard("real_ray_kernel", "huge defocus", lambda: svblur.real_ray_kernel(cooke.refocus(5.0), 0.0, 2.0, 0.05, 63))


def _field_forward(lens: svblur.Lens, dtype: torch.dtype) -> torch.Tensor:
    field = svblur.PSFField(lens, image_size=(32, 32), pixel_pitch=PITCH, grid=(2, 2), kernel_size=15, dtype=dtype)
    return field.operator()(torch.rand(1, 1, 32, 32, dtype=dtype))


# ----------------------------------------------------------------------------- running
class _Timeout(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise _Timeout()


def _tensors(obj: Any, depth: int = 0) -> Iterable[torch.Tensor]:
    """The floating tensors in an output (tensors, containers, dataclasses, objects' attributes)."""
    if depth > 3:
        return
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() or obj.is_complex():
            yield obj
    elif isinstance(obj, (list, tuple)):
        for o in obj[:64]:
            yield from _tensors(o, depth + 1)
    elif isinstance(obj, dict):
        for o in list(obj.values())[:64]:
            yield from _tensors(o, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _tensors(getattr(obj, f.name, None), depth + 1)
    elif isinstance(obj, torch.nn.Module):
        for t in list(obj.buffers())[:64]:
            yield from _tensors(t, depth + 1)
        k = getattr(obj, "kernels", None)
        if isinstance(k, torch.Tensor):
            yield from _tensors(k, depth + 1)
    elif hasattr(obj, "__dict__") and depth < 2 and not isinstance(obj, (type, svblur.Prescription, svblur.Surface)):
        for o in list(vars(obj).values())[:64]:  # (a lens's flat radii and far objects are infinite by design)
            yield from _tensors(o, depth + 1)


def _finite(out: Any) -> bool:
    for t in _tensors(out):
        if t.device.type == "meta":
            continue
        if t.numel() and not bool(torch.isfinite(t.detach()).all()):
            return False
    return True


def classify(case: Case, timeout: float) -> tuple[str, str]:
    """Run one case: (outcome, detail)."""
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = case.call()
    except _Timeout:
        return "hang", f"over {timeout:g} s"
    except (ValueError, TypeError, OSError) as e:  # OSError: a missing file, named by the error
        msg = f"{type(e).__name__}: {e}".splitlines()[0][:240]
        if case.expect == "finite":
            return "obscure", msg
        names = (case.param,) + case.names
        if any(n.lower() in str(e).lower() for n in names if n):
            return "good", msg
        return "vague", msg
    except Exception as e:  # noqa: BLE001 (the point is to record what escapes)
        return "obscure", f"{type(e).__name__}: {e}".splitlines()[0][:240] if str(e) else type(e).__name__
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    if not _finite(out):
        return "nonfinite", "NaN/inf in the output"
    return ("good", "finite") if case.expect == "finite" else ("accepted", "ran with finite output")


BUILDERS = [optics_cases, psf_cases, field_cases, operator_cases, deconv_cases, augmentation_cases, sensor_cases,
            calibration_cases, depth_cases, lens_cases, preset_cases, cli_cases, hard_cases]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="only entries whose name contains this")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per call before it counts as a hang")
    ap.add_argument("--verbose", action="store_true", help="print every call, not only the bad ones")
    ap.add_argument("--json", default=None, help="write every record to this file")
    ap.add_argument("--parent", default=None, metavar="TREE",
                    help="also run the same calls against the svblur of this source tree (a subprocess with it "
                         "first on PYTHONPATH) and print both summaries, e.g. --parent /work/wt/base61")
    args = ap.parse_args(argv)
    if args.parent:
        return _compare_with_parent(args)
    torch.manual_seed(0)
    for build in BUILDERS:
        try:
            build()
        except Exception as e:  # a fixture that fails is itself a finding
            print(f"builder {build.__name__} failed: {type(e).__name__}: {e}")
            raise
    cases = [c for c in CASES if args.only is None or args.only in c.entry]
    records, counts = [], Counter()
    t0 = time.perf_counter()
    for c in cases:
        outcome, detail = classify(c, args.timeout)
        counts[outcome] += 1
        records.append(dict(entry=c.entry, param=c.param, value=c.label, expect=c.expect, outcome=outcome,
                            detail=detail))
        if args.verbose or outcome != "good":
            print(f"{outcome:9s} {c.entry}({c.param}={c.label}): {detail}")
    n_bad = sum(v for k, v in counts.items() if k != "good")
    print(f"\n{len(cases)} calls over {len({c.entry for c in cases})} entry points in "
          f"{time.perf_counter() - t0:.0f} s: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
          + f"; bad {n_bad}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)
    return 1 if n_bad else 0


def _compare_with_parent(args: argparse.Namespace) -> int:
    """This script on ``args.parent``'s svblur and on this tree's, one subprocess each; both summaries,
    and per entry point the calls that are bad in each."""
    import subprocess

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    summaries: dict[str, list[dict[str, str]]] = {}
    for label, tree in (("parent", os.path.abspath(args.parent)), ("this tree", here)):
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = f.name
        cmd = [sys.executable, os.path.abspath(__file__), "--json", out, "--timeout", str(args.timeout)]
        cmd += ["--only", args.only] if args.only else []
        env = {**os.environ, "PYTHONPATH": tree + os.pathsep + os.environ.get("PYTHONPATH", "")}
        run = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tempfile.gettempdir())
        print(f"{label} ({tree}): {run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr[-500:]}")
        with open(out) as f:
            summaries[label] = json.load(f)
        os.unlink(out)
    by_entry: dict[str, list[int]] = {}
    for i, label in enumerate(summaries):
        for r in summaries[label]:
            by_entry.setdefault(r["entry"], [0, 0])[i] += r["outcome"] != "good"
    print("\nbad calls per entry point (parent -> this tree):")
    for entry, (a, b) in sorted(by_entry.items(), key=lambda e: (-e[1][0], e[0])):
        if a or b:
            print(f"  {entry}: {a} -> {b}")
    return 1 if any(b for _, b in by_entry.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
