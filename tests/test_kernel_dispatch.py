"""psf_kernel checks its inputs once (issue 23): the scalar checks of svblur/_checks.py read a
one-element tensor once, a Python number is checked in Python, and the errors still name the
parameter and its range on every path (Python number, 0-d tensor, batched tensor)."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import presets
from svblur._checks import as_float64, broadcast_shapes, check_finite, check_range, finite_float64
from svblur.psf import psf_kernel

LENS = presets.single_lens_camera(defocus=-0.084)
F64 = torch.float64


@pytest.mark.parametrize("value", [float("nan"), torch.tensor(float("nan"), dtype=F64),
                                   torch.tensor([0.0, float("nan")], dtype=F64)])
def test_as_float64_refuses_nan_on_every_path(value):
    with pytest.raises(ValueError, match="w must not be NaN"):
        as_float64("w", value)


@pytest.mark.parametrize("make", [lambda v: torch.tensor(v, dtype=F64), lambda v: torch.tensor([1.0, v], dtype=F64)])
def test_check_finite_and_range_scalar_and_batched_agree(make):
    for bad in (math.inf, -math.inf, math.nan):
        with pytest.raises(ValueError, match="p must (be finite|lie in)"):
            check_range("p", make(bad), low=0.0, low_inclusive=False)
        with pytest.raises(ValueError, match="p must be finite"):
            check_finite("p", make(bad))
    with pytest.raises(ValueError, match=r"p must lie in \(0, inf\)"):
        check_range("p", make(0.0), low=0.0, low_inclusive=False)
    with pytest.raises(ValueError, match=r"p must lie in \(-inf, 2\), got"):
        check_range("p", make(2.0), high=2.0, high_inclusive=False)
    assert check_range("p", make(math.inf), low=0.0, allow_inf=True) is not None  # allowed inf passes
    ok = make(0.5)
    assert check_range("p", ok, low=0.0, high=1.0) is ok and check_finite("p", ok) is ok


def test_finite_float64_checks_numbers_in_python_and_tensors_as_before():
    assert finite_float64("x", 3).dtype == F64 and float(finite_float64("x", 0.25)) == 0.25
    for bad, what in ((math.nan, "NaN"), (math.inf, "finite"), (torch.tensor([math.inf]), "finite")):
        with pytest.raises(ValueError, match=f"x must (not be|be) {what}"):
            finite_float64("x", bad)
    with pytest.raises(TypeError, match="x must be a real number"):
        finite_float64("x", True)
    g = torch.tensor(0.3, dtype=torch.float32, requires_grad=True)
    t = finite_float64("x", g)
    assert t.dtype == F64 and t.requires_grad  # autograd kept


def test_broadcast_shapes_matches_torch():
    for shapes in [((), ()), ((3,), (3,), (3,)), ((), (3,)), ((2, 1), (1, 4), ()), (torch.Size([5]), (5,))]:
        assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)
        assert isinstance(broadcast_shapes(*shapes), torch.Size)
    with pytest.raises(RuntimeError):
        broadcast_shapes((2,), (3,))


def test_single_call_checks_scalars_without_elementwise_check_ops(monkeypatch):
    """x, y, pitch and the default floor's wavelength, as Python numbers or 0-d tensors: no
    torch.isnan/torch.isfinite (an elementwise op, a reduction and a read) per check (issue 23).
    (Counted by wrapping the torch functions: a TorchDispatchMode costs a second to start.)"""
    calls: list[str] = []
    for name in ("isnan", "isfinite"):
        real = getattr(torch, name)
        monkeypatch.setattr(torch, name, lambda t, _r=real, _n=name: calls.append(_n) or _r(t))
    k = psf_kernel(LENS, 0.3, 0.2, 4e-3, 15, dtype=F64)
    k0 = psf_kernel(LENS, torch.tensor(0.3, dtype=F64), torch.tensor(0.2, dtype=F64), torch.tensor(4e-3, dtype=F64), 15)
    assert calls == [] and torch.equal(k, k0)  # the same kernel from either kind of scalar
    psf_kernel(LENS, torch.tensor([0.3, 0.1]), 0.2, 4e-3, 15)  # a batch: the elementwise checks (so counted)
    assert "isfinite" in calls


@pytest.mark.parametrize("model", ["gaussian", "diffraction"])
@pytest.mark.parametrize("batched", [False, True])
def test_psf_kernel_errors_name_the_parameter_on_each_path(model, batched):
    def v(a):
        return torch.tensor([0.1, a], dtype=F64) if batched else a

    with pytest.raises(ValueError, match="x must not be NaN"):
        psf_kernel(LENS, v(math.nan), 0.0, 4e-3, 15, model=model)
    with pytest.raises(ValueError, match="y must be finite"):
        psf_kernel(LENS, 0.0, v(math.inf), 4e-3, 15, model=model)
    with pytest.raises(ValueError, match=r"pixel_pitch must lie in \(0, inf\)"):
        psf_kernel(LENS, 0.0, 0.0, v(0.0), 15, model=model)
    with pytest.raises(ValueError, match="center\\[1\\] must be finite"):
        psf_kernel(LENS, 0.0, 0.0, 4e-3, 15, model=model, center=(0.0, v(-math.inf)))
    with pytest.raises(TypeError, match="x must be a real number"):
        psf_kernel(LENS, "0.1", 0.0, 4e-3, 15, model=model)
    with pytest.raises(ValueError, match=r"x \(2,\), y \(3,\) and lens batch_shape \(\) must broadcast"):
        psf_kernel(LENS, torch.zeros(2), torch.zeros(3), 4e-3, 15, model=model)


def test_prescription_real_rays_errors_name_the_parameter():
    cooke = presets.cooke_triplet()
    with pytest.raises(ValueError, match="x must"):
        psf_kernel(cooke, math.nan, 0.0, 4e-3, 15, model="real_rays")
    with pytest.raises(ValueError, match="pixel_pitch"):
        psf_kernel(cooke, 0.5, 0.0, -4e-3, 15, model="real_rays")
