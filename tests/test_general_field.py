"""The PSF field of a prescription without rotational symmetry (issue 19): 2-D nodes, 2-D warp.

Expected values are the symmetric field's kernels (the same rays by the other tracer), exact
mirror images, or closed forms derived in the tests.
"""
from __future__ import annotations

import math

import pytest
import torch

from svblur import PSFField, presets
from svblur.lenses.prescription import Prescription, Surface
from svblur.lenses.tolerances import Tolerance, Tolerances
from svblur.operator import adjoint_test

F64 = torch.float64
FEW_RAYS = {"n_radial": 9, "n_angular": 16}  # a small traced pupil: these tests compare like with like


def _mono(p: Prescription) -> Prescription:
    """One wavelength: a third of the rays, the same geometry."""
    return p.replace(wavelengths=(p.wavelengths[0],), wavelength_weights=(1.0,))


def _perturbed(p: Prescription, operand: str, value: float, first: int = 0, last: int | None = 1) -> Prescription:
    return Tolerances([Tolerance(operand, first, last, value, value, "uniform")], refocus=False).apply(p, [value])


def _singlet(defocus: float = 0.0) -> Prescription:
    """A thin-ish biconvex singlet (R = ±100 mm, 2 mm thick, n = 1.5) behind a fixed stop, sensor at
    the paraxial focus + ``defocus``."""
    p = Prescription([Surface(radius=math.inf, thickness=5.0, stop=True), Surface(radius=100.0, thickness=2.0,
                      material=1.5), Surface(radius=-100.0, thickness=90.0)], entrance_pupil_diameter=4.0,
                     field_angle=2.0)
    return p.refocus(defocus)


@pytest.fixture(scope="module")
def cooke() -> Prescription:
    return _mono(presets.cooke_triplet())


def test_a_decentred_copy_gets_a_2d_field_whose_operator_keeps_its_contract(cooke):
    q = _perturbed(cooke, "TEDX", 0.05)
    assert cooke.rotationally_symmetric and not q.rotationally_symmetric
    f = PSFField(q, (24, 32), 0.005, grid=(2, 3), kernel_size=9, **FEW_RAYS)
    assert f.kernels.shape == (2, 3, 9, 9) and f.symmetry_used == "mirror y (about the x-z plane)"
    # an x-decentre: the kernels at ±x are not mirror images (one side is sharper)
    assert float((f.kernels[:, 0] - f.kernels[:, 2].flip(-1)).abs().sum((-1, -2)).max()) > 1e-2
    assert torch.allclose(f.kernels.sum((-1, -2)), torch.ones(2, 3), atol=1e-5)
    assert bool((f.kernels >= 0).all())
    op = f.operator(boundary="zero")
    assert adjoint_test(op, (1, 1, 24, 32), generator=torch.Generator().manual_seed(0)) < 1e-10
    y = f.apply(torch.rand(1, 1, 24, 32, generator=torch.Generator().manual_seed(0)))
    assert y.shape == (1, 1, 24, 32) and bool(torch.isfinite(y).all())
    text = f.explain()
    assert "tracer: general" in text and "mirror-symmetric about the x-z plane" in text and "2-D mapping" in text


def test_the_general_tracer_gives_a_symmetric_lens_the_symmetric_fields_kernels_and_warp(cooke):
    kw = dict(grid=(3, 3), kernel_size=11, **FEW_RAYS)
    sym = PSFField(cooke, (30, 40), 0.25, **kw)
    gen = PSFField(cooke, (30, 40), 0.25, tracer="general", **kw)
    assert sym._general is None and gen._general is not None
    # the same rays up to the aiming tolerance (1e-4 of the stop radius) and the chief-ray map's 1e-9 px
    err = (sym.kernels - gen.kernels).abs().sum((-1, -2))
    assert float(err.max()) < 1e-3
    diff = (sym.source_grid() - gen.source_grid()) * torch.tensor([39 / 2, 29 / 2], dtype=F64)
    assert float(diff.abs().max()) < 1e-3  # px
    assert gen._general.chief.jacobian[0, 1].abs() < 1e-12 and float(gen._general.chief.jacobian[0, 0]) > 0


def test_a_y_decentre_keeps_the_mirror_about_the_yz_plane_and_the_field_uses_it(cooke):
    kw = dict(grid=(2, 2), kernel_size=9, symmetry="none", **FEW_RAYS)
    f_y = PSFField(_perturbed(cooke, "TEDY", 0.1), (20, 40), 0.005, **kw)
    k = f_y.kernels
    assert float((k - k.flip(1).flip(-1)).abs().max()) < 1e-6  # kernel at -x = kernel at x, columns reversed
    assert float((k - k.flip(0).flip(-2)).abs().sum((-1, -2)).max()) > 1e-2  # but not about the x-z plane
    auto = PSFField(_perturbed(cooke, "TEDY", 0.1), (20, 40), 0.005, **{**kw, "symmetry": "auto"})
    assert auto.n_kernels_computed == 2 and "mirror x" in auto.symmetry_used
    assert float((auto.kernels - k).abs().max()) < 1e-6


def test_the_warp_of_a_decentred_singlet_moves_the_image_by_the_paraxial_closed_form():
    # The element (surfaces 1-2) decentred by d behind a fixed stop; a ray parallel to the axis at
    # height -d from the lens axis leaves surface 2 at h2 = -d(1 - t φ1/n) heading for the rear focal
    # point (on the lens axis, bfd behind surface 2), so on a sensor bfd + δ behind surface 2 the
    # field centre's chief ray lands at y = d + d (1 - t φ1/n) δ / bfd.
    d, delta, p_px = 0.05, 0.5, 0.01
    for dz in (0.0, delta):
        lens = _singlet(dz)
        bfd = float(lens.paraxial().bfd)
        phi1, t, n = 0.5 / 100.0, 2.0, 1.5
        expected = d + d * (1 - t * phi1 / n) * dz / (bfd - dz)
        f = PSFField(_perturbed(lens, "TEDY", d, 1, 2), (16, 16), p_px, grid=(1, 1), kernel_size=5, **FEW_RAYS)
        shift = f._general.image_shift_px
        assert shift[0] == pytest.approx(0.0, abs=1e-9)
        assert shift[1] * p_px == pytest.approx(expected, rel=1e-4)
        # the warp: output pixel q takes the scene at D⁻¹(q) ≈ q − shift (a near-uniform 2-D shift)
        src = f.source_points(torch.tensor([0.0]), torch.tensor([0.0]))
        assert float(src[1]) == pytest.approx(-shift[1], abs=1e-3)


def test_a_tilted_sensor_blurs_along_its_tilt_and_not_across_it(cooke):
    # Sensor tilted by α about x: the sensor point (x, y) sits Δ = y·sin α from the untilted plane.
    # Straight rays give the x-variance σx²(Δ) = σx²(0) + 2Δ cov(x, u_x) + Δ² var(u_x); the mean over
    # ±y cancels the linear term, and var(u_x) ≈ (R_ep/f)²/4 for a beam uniform over the pupil. Both
    # sensors sit δ0 behind focus, so the spots span pixels (the kernels' variance is the spot's).
    f4 = cooke.replace(entrance_pupil_diameter=12.5)
    last = f4.surfaces[-1]
    nominal = f4.replace(surfaces=f4.surfaces[:-1] + (last.replace(thickness=float(last.thickness) + 0.25),))
    alpha = 30.0
    tilted = Tolerances([Tolerance("SETX", 0, None, alpha, alpha, "uniform")], refocus=False).apply(nominal, [alpha])
    kw = dict(grid=(3, 3), kernel_size=15, **FEW_RAYS)
    size, pitch = (65, 17), 0.01
    nom = PSFField(nominal, size, pitch, **kw)
    til = PSFField(tilted, size, pitch, **kw)
    assert til.symmetry_used.startswith("mirror x") and nom._general is None

    def var_x(k):
        j = torch.arange(k.shape[-1], dtype=F64) - k.shape[-1] // 2
        col = k.double().sum(-2)
        m = (col * j).sum(-1)
        return (col * j * j).sum(-1) - m * m

    vn, vt = var_x(nom.kernels), var_x(til.kernels)
    y_mm = float(til.node_y[2, 1])  # rows 0 and 2 sit at ∓y
    efl = float(f4.paraxial().efl)
    expected = (y_mm * math.sin(math.radians(alpha))) ** 2 * (12.5 / 2 / efl) ** 2 / 4 / pitch**2
    grown = 0.5 * (vt[0, 1] + vt[2, 1]) - 0.5 * (vn[0, 1] + vn[2, 1])
    assert float(grown) == pytest.approx(expected, rel=0.1)
    assert float(grown) > 0.2
    # along the tilt axis (the middle row) the sensor is where it was
    assert float((vt[1] - vn[1]).abs().max()) < 0.05 * expected
