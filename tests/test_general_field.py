"""The PSF field of a prescription without rotational symmetry (issue 19): 2-D nodes, 2-D warp.

Expected values are the symmetric field's kernels (the same rays by the other tracer), exact
mirror images, or closed forms derived here.
"""
from __future__ import annotations

import torch

from svblur import PSFField, presets
from svblur.lenses.tolerances import Tolerance, Tolerances

F64 = torch.float64


def _mono(p):  # one wavelength: a third of the rays, the same geometry
    return p.replace(wavelengths=(p.wavelengths[0],), wavelength_weights=(1.0,))


def _decentred(p, operand: str, value: float, first: int = 0, last: int = 1):
    return Tolerances([Tolerance(operand, first, last, value, value, "uniform")], refocus=False).apply(p, [value])


def test_a_decentred_copy_gets_a_2d_field_that_renders():
    p = _mono(presets.cooke_triplet())
    q = _decentred(p, "TEDY", 0.05)
    assert p.rotationally_symmetric and not q.rotationally_symmetric
    f = PSFField(q, (24, 32), 0.02, grid=(2, 2), kernel_size=9, n_radial=9, n_angular=16)
    assert f.kernels.shape == (2, 2, 9, 9)
    assert torch.allclose(f.kernels.sum((-1, -2)), torch.ones(2, 2), atol=1e-5)
    y = f.apply(torch.rand(1, 1, 24, 32, generator=torch.Generator().manual_seed(0)))
    assert y.shape == (1, 1, 24, 32) and bool(torch.isfinite(y).all())
    assert "tracer: general" in f.explain() and "mirror-symmetric about the y-z plane" in f.explain()
