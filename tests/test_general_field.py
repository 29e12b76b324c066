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
    # J = g·I: the paraxial chief ray's sensor height per unit tan θ (the image-height factor at the sensor)
    from svblur.lenses.raytrace import ray_system, system_paraxial

    rs = ray_system(cooke)
    par = system_paraxial(rs)
    g = float(par.image_height_factor * (rs.image_z - par.exit_pupil_z) / (par.gaussian_image_z - par.exit_pupil_z))
    j = gen._general.chief.jacobian
    assert float(j[0, 1].abs()) < 1e-12 and float(j[1, 0].abs()) < 1e-12
    assert float(j[0, 0]) == pytest.approx(g, rel=1e-9) and float(j[1, 1]) == pytest.approx(g, rel=1e-9)


@pytest.mark.slow  # the fast tier holds the general tracer to the symmetric kernels (test_the_general_tracer_gives_*)
def test_one_node_at_three_wavelengths_is_the_symmetric_kernel():
    # each wavelength's aim starts from the last one's (launches and chord matrix): a single node
    # (a batch of one) at the Cooke triplet's three wavelengths, against the symmetric tracer
    p = presets.cooke_triplet()
    kw = dict(grid=(1, 1), kernel_size=9, axis=(7.5, -400.0), **FEW_RAYS)  # the node 2 mm off axis
    sym = PSFField(p, (16, 16), 0.005, **kw)
    gen = PSFField(p, (16, 16), 0.005, tracer="general", **kw)
    assert float((sym.kernels - gen.kernels).abs().sum()) < 1e-3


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
        # and the chief ray of that scene point lands on the node (the map and its inverse agree)
        land, ok = f._general.chief.chief(f._general.node_u.reshape(-1, 2))
        assert bool(ok.all()) and float(land.abs().max()) < 1e-7 * p_px
    # distortion="kernel": no warp, the shift is inside the kernel (its centroid, in px)
    k = PSFField(_perturbed(_singlet(delta), "TEDY", d, 1, 2), (16, 16), p_px, grid=(1, 1), kernel_size=15,
                 distortion="kernel", **FEW_RAYS)
    assert k.warp_is_identity
    rows = torch.arange(15, dtype=F64) - 7
    centroid = float((k.kernels[0, 0].double().sum(-1) * rows).sum())
    assert centroid == pytest.approx(shift[1], abs=0.05)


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


@pytest.mark.parametrize("kw, match", [
    ({"tracer": "symmetric"}, "tracer='symmetric' needs a rotationally symmetric"),
    ({"tracer": "fast"}, "tracer"),
    ({"model": "diffraction"}, "real-ray kernels only"),
    ({"model": "gaussian"}, "needs a rotationally symmetric system"),
    ({"ray_aiming": "paraxial"}, "ray_aiming='paraxial' needs a rotationally symmetric"),
    ({"photometry": "relative"}, "photometry='relative'"),
    ({"layout": "polar"}, "layout='polar' needs a rotationally symmetric"),
])
def test_a_non_symmetric_prescription_refuses_what_its_field_cannot_do_in_one_line(cooke, kw, match):
    q = _perturbed(cooke, "TEDY", 0.05)
    with pytest.raises(ValueError, match=match):
        PSFField(q, (16, 16), 0.01, grid=(1, 1), kernel_size=5, **kw)


@pytest.mark.slow  # 0.35 s; suggest_general_settings is also exercised by every general field test
def test_suggested_settings_hold_the_largest_spot_and_follow_it_across_the_2d_field(cooke):
    from svblur.psf.general_rays import general_spot_moments

    q = _perturbed(cooke, "TEDX", 0.1)
    f = PSFField(q, (24, 32), 0.004, symmetry="none", n_radial=9, n_angular=16)
    assert f._settings_suggested and "5x5 real-ray probes" in f.settings.reason
    gy, gx = f.grid
    assert 2 <= gy <= 24 and 2 <= gx <= 32 and f.kernel_size % 2 == 1
    # every node's spot (centroid offset + 3σ of its larger axis) fits in the kernel's half width
    g = f._general
    centre = torch.stack((f.node_x, f.node_y), -1).reshape(-1, 2)
    mean, cov, _ = general_spot_moments(q, g.node_u.reshape(-1, 2), centre, 0.004, stop_radius=g.chief.stop_radius)
    reach = mean.norm(dim=-1) + 3 * torch.linalg.eigvalsh(cov)[:, -1].sqrt()
    assert float(reach.max()) <= f.kernel_size // 2


def test_gradients_flow_through_a_frames_decentre_and_tilt_to_the_rays():
    # an element decentred by dy and tilted by tx (degrees), as tensors: the general system's frames
    # and the traced rays carry their gradient (gradcheck: autograd against central differences)
    from svblur.lenses.frames import Frame
    from svblur.lenses.general_trace import GeneralRays, general_system, trace_general_rays

    base = _mono(_singlet())
    x = torch.tensor([0.0, 1.0, -0.7], dtype=F64)
    y = torch.tensor([0.5, -1.2, 0.3], dtype=F64)
    pos = torch.stack((x, y, torch.full_like(x, -1.0)), -1)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [0.0, -0.02, 1.0]], dtype=F64)
    zero = torch.zeros(3, dtype=F64)
    rays = GeneralRays(pos, d / d.norm(dim=-1, keepdim=True), zero, torch.zeros(3, dtype=torch.int8))

    def image(dy, tx):
        f = Frame(decenter_y=dy, tilt_x=tx)
        s = base.surfaces
        p = base.replace(surfaces=(s[0], Surface(thickness=0.0, coordinate_break=True, frame_before=f), s[1],
                                   s[2].replace(thickness=0.0),
                                   Surface(thickness=s[2].thickness, coordinate_break=True, frame_before=f.inverse())))
        tr = trace_general_rays(general_system(p), rays)
        return torch.stack((tr.x, tr.y, tr.direction[:, 1]))

    dy = torch.tensor(0.05, dtype=F64, requires_grad=True)
    tx = torch.tensor(0.3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(image, (dy, tx), eps=1e-6, atol=1e-7)
    # on the focal plane a ray parallel to the axis meets the rear focal point, which moves with the lens: ∂y/∂dy = 1
    g = torch.autograd.grad(image(dy, tx)[1, 0], dy)[0]
    assert float(g) == pytest.approx(1.0, abs=2e-3)


def test_channels_give_per_channel_kernels_with_lateral_colour():
    from svblur.psf.general_rays import general_ray_kernels
    from svblur.psf.spectrum import SpectralResponse

    q = _perturbed(presets.cooke_triplet(), "TEDY", 0.05)
    lam = torch.tensor([[4.861e-4], [6.563e-4]], dtype=F64)
    resp = SpectralResponse(("F", "C"), lam, torch.ones(2, 1, dtype=F64))
    # a 16 x 16 crop 10 mm right of the axis (the axis pixel far outside it), one node
    f = PSFField(q, (16, 16), 0.005, grid=(1, 1), kernel_size=9, channels=resp, axis=(7.5, 7.5 - 2000.0),
                 **FEW_RAYS)
    assert f.kernels.shape == (2, 1, 1, 9, 9) and f.channels == ("F", "C")
    g = f._general
    centre = torch.stack((f.node_x, f.node_y), -1).reshape(-1, 2)
    for c in range(2):  # each channel is its wavelength's kernel of the same field point
        ref, _ = general_ray_kernels(q, g.node_u.reshape(-1, 2), centre, 0.005, 9, spectrum=(lam[c], [1.0]),
                                     stop_radius=g.chief.stop_radius, **FEW_RAYS)
        assert float((f.kernels[c, 0, 0] - ref[0]).abs().max()) < 1e-6
    cols = torch.arange(9, dtype=F64) - 4
    cx = [(f.kernels[c, 0, 0].double().sum(-2) * cols).sum() for c in range(2)]
    assert abs(float(cx[0] - cx[1])) > 0.1  # lateral colour: the channels' centroids part (px)


def test_an_obscured_pupil_warns_once_and_a_blocked_one_is_refused(cooke):
    from svblur.lenses.general_trace import first_order
    from svblur.lenses.shapes import Aperture
    from svblur.psf.real_rays import LostLightWarning

    stop = next(i for i, s in enumerate(cooke.surfaces) if s.stop)
    r = float(first_order(cooke).stop_radius[1])

    def obscured(frac):
        s = list(cooke.surfaces)
        s[stop] = s[stop].replace(aperture=Aperture(inner_radius=frac * r))
        return cooke.replace(surfaces=tuple(s))

    with pytest.warns(LostLightWarning, match="is lost before the sensor") as rec:
        f = PSFField(obscured(0.8), (16, 16), 0.005, grid=(1, 1), kernel_size=9, **FEW_RAYS)
    assert len(rec) == 1 and 0.55 < f.lost < 0.75  # an annulus 0.8 < r < 1 of a uniform pupil: 64 % lost
    with pytest.raises(ValueError, match="no ray of field point"):
        PSFField(obscured(1.5), (16, 16), 0.005, grid=(1, 1), kernel_size=9, **FEW_RAYS)


@pytest.mark.slow
def test_a_finite_object_gets_the_symmetric_fields_kernels_and_warp_from_the_general_tracer(cooke):
    # object 400 mm away: the field points are object points (mm), J the (negative) magnification
    p = cooke.replace(object_distance=400.0).refocus(0.0)
    kw = dict(grid=(3, 3), kernel_size=11, **FEW_RAYS)
    sym = PSFField(p, (30, 40), 0.01, **kw)
    gen = PSFField(p, (30, 40), 0.01, tracer="general", **kw)
    assert float((sym.kernels - gen.kernels).abs().sum((-1, -2)).max()) < 1e-3
    j = gen._general.chief.jacobian  # at the paraxial focus: the paraxial magnification
    assert float(j[0, 1].abs()) < 1e-12 and float(j[0, 0]) < 0
    assert float(j[0, 0]) == pytest.approx(float(p.paraxial().magnification), rel=1e-6)
    diff = (sym.source_grid() - gen.source_grid()) * torch.tensor([39 / 2, 29 / 2], dtype=F64)
    assert float(diff.abs().max()) < 1e-3
