"""Manufacturing tolerances (issue 19): draws, their distributions, and what each operand does."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import presets
from svblur.lenses.frames import Frame
from svblur.lenses.general_trace import GeneralRays, first_order, general_system, trace_general_rays
from svblur.lenses.prescription import Prescription, Surface
from svblur.lenses.tolerances import FRINGE_WAVELENGTH, Tolerance, Tolerances

F64 = torch.float64


def _axial_ray() -> GeneralRays:
    return GeneralRays(torch.tensor([[0.0, 0.0, -1.0]], dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64),
                       torch.zeros(1, dtype=F64), torch.zeros(1, dtype=torch.int8))


def test_distributions_have_their_limits_and_moments() -> None:
    g = torch.Generator().manual_seed(0)
    n = 40000
    u = Tolerance("TTHI", 0, low=-0.1, high=0.3, distribution="uniform").sample(n, g)
    assert float(u.min()) >= -0.1 and float(u.max()) <= 0.3
    assert float(u.mean()) == pytest.approx(0.1, abs=3 * 0.4 / math.sqrt(12 * n))
    nrm = Tolerance("TTHI", 0, low=-0.2, high=0.2, distribution="normal", n_sigma=2).sample(n, g)
    assert float(nrm.std()) == pytest.approx(0.1, rel=0.02)  # σ = (high − low)/(2 n_sigma)
    tr = Tolerance("TTHI", 0, low=-0.2, high=0.2, distribution="truncated", n_sigma=1).sample(n, g)
    assert float(tr.abs().max()) <= 0.2
    # a standard normal truncated at ±1: variance 1 − 2φ(1)/(2Φ(1) − 1)
    phi = math.exp(-0.5) / math.sqrt(2 * math.pi)
    var = 1 - 2 * phi / math.erf(1 / math.sqrt(2))
    assert float(tr.std()) == pytest.approx(0.2 * math.sqrt(var), rel=0.02)


def test_draws_are_reproducible_and_replayable() -> None:
    p = presets.plano_convex()
    tol = Tolerances.standard(p)
    a = tol.draw(torch.Generator().manual_seed(4))
    b = tol.draw(torch.Generator().manual_seed(4))
    c = tol.draw(torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert tol.apply(p, a[0]) == tol.sample(p, torch.Generator().manual_seed(4))
    assert len(tol.labels) == a.shape[1] and "TEDX 0-1" in tol.labels and "TFRN 0" in tol.labels


def test_surface_operands_closed_forms() -> None:
    p = presets.plano_convex()
    s0 = p.surfaces[0]
    r0, t0 = float(s0.radius), float(s0.thickness)
    q = Tolerances([Tolerance("TTHI", 0, low=0.1, high=0.1), Tolerance("TRAD", 0, low=-2.0, high=-2.0)],
                   refocus=False).sample(p)
    assert float(q.surfaces[0].thickness) == pytest.approx(t0 + 0.1, abs=1e-15)
    assert float(q.surfaces[0].radius) == pytest.approx(r0 - 2.0, abs=1e-13)
    assert float(q.surfaces[-1].thickness) == float(p.surfaces[-1].thickness)  # the nominal sensor
    # N fringes change the sag at the semi-diameter h by N λ/2 (paraxially: Δc h²/2)
    h = 5.0
    flat = Prescription([Surface(thickness=5.0, material="N-BK7", stop=True, semi_diameter=h),
                         Surface(thickness=50.0)], entrance_pupil_diameter=8.0)
    f = Tolerances([Tolerance("TFRN", 0, low=3.0, high=3.0)], refocus=False).sample(flat)
    c = float(f.surfaces[0].curvature)
    assert c * h * h / 2 == pytest.approx(3 * FRINGE_WAVELENGTH / 2, rel=1e-12)
    # index and Abbe errors make the model glass of the catalog's n_d, V_d plus the errors
    from svblur.lenses.glass import find_glass

    g = find_glass("N-BK7")
    m = Tolerances([Tolerance("TIND", 0, low=1e-3, high=1e-3), Tolerance("TABB", 0, low=-0.5, high=-0.5)],
                   refocus=False).sample(flat)
    assert m.surfaces[0].material == pytest.approx((g.nd + 1e-3, g.vd - 0.5))
    with pytest.raises(ValueError, match="flat"):
        Tolerances([Tolerance("TRAD", 0, low=1.0, high=1.0)]).sample(flat)
    with pytest.raises(ValueError, match="outside the prescription"):
        Tolerances([Tolerance("TTHI", 9, low=1.0, high=1.0)]).sample(flat)


def test_refocus_puts_the_sensor_at_focus() -> None:
    p = presets.plano_convex()
    q = Tolerances([Tolerance("TTHI", 0, low=0.3, high=0.3)]).sample(p)
    assert float(q.surfaces[-1].thickness) == pytest.approx(float(q.paraxial().image_distance), abs=1e-12)
    d = Tolerances([Tolerance("TEDY", 0, 1, low=0.05, high=0.05)]).sample(p)
    assert not d.rotationally_symmetric
    assert float(first_order(d).focus_shift.abs().max()) < 1e-9


def test_element_decentre_is_the_decentred_lens() -> None:
    p = presets.plano_convex()
    d = 1e-3
    q = Tolerances([Tolerance("TEDY", 0, 1, low=d, high=d)], refocus=False).sample(p)
    s1, s2 = p.surfaces[0], p.surfaces[1]
    manual = p.replace(surfaces=(s1.replace(frame_before=Frame(decenter_y=d)),
                                 s2.replace(frame_after=Frame(decenter_y=-d)), *p.surfaces[2:]))
    a = trace_general_rays(general_system(q), _axial_ray())
    b = trace_general_rays(general_system(manual), _axial_ray())
    assert float((a.position - b.position).abs().max()) < 1e-12
    assert float((a.direction - b.direction).abs().max()) < 1e-15
    # the beam is deviated by d/f (paraxially)
    assert float(a.direction[0, 1] / a.direction[0, 2]) == pytest.approx(d / float(p.paraxial().efl), rel=1e-6)


def test_element_tilt_of_a_plate_displaces_by_the_textbook_amount() -> None:
    t, n, theta = 4.0, 1.5, 5.0
    plate = Prescription([Surface(thickness=t, material=n, stop=True, semi_diameter=5.0), Surface(thickness=20.0)],
                         entrance_pupil_diameter=2.0)
    q = Tolerances([Tolerance("TETX", 0, 1, low=theta, high=theta)], refocus=False).sample(plate)
    tr = trace_general_rays(general_system(q), _axial_ray())
    s, c = math.sin(math.radians(theta)), math.cos(math.radians(theta))
    assert abs(float(tr.position[0, 1])) == pytest.approx(t * s * (1 - c / math.sqrt(n * n - s * s)), rel=1e-12)


def test_sensor_tilt_and_shift() -> None:
    p = presets.plano_convex()
    q = Tolerances([Tolerance("SETX", low=2.0, high=2.0), Tolerance("SEDX", low=0.1, high=0.1),
                    Tolerance("SETH", low=0.2, high=0.2)], refocus=True).sample(p)
    pl = general_system(q).placement
    z = pl.image_rotation[:, 2]
    assert float(z[2]) == pytest.approx(math.cos(math.radians(2.0)), rel=1e-14)
    assert float(pl.image_origin[0]) == pytest.approx(0.1, abs=1e-15)
    z_focus = float(p.total_track - p.image_distance + p.paraxial().image_distance)
    assert float(pl.image_origin[2]) == pytest.approx(z_focus + 0.2, abs=1e-12)


def test_tolerances_from_a_zemax_file() -> None:
    text = ("UNIT CM\nTOL TOFF 0 0 0 0 0 0 0\nTOL TEDX 1 2 -2.0E-03 2.0E-03 0 0 0\nTOL TETY 3 4 -0.1 0.2 0 0 0\n"
            "TOL TTHI 2 5 -0.01 0.01 0 0 0\nTOL TFRN 1 0 -2 2 0 0 0\nTOL COMP 5 0 -1 1 0 0 0\n")
    tol = Tolerances.from_zemax("<text>", text=text)
    assert tol.labels == ("TEDX 0-1", "TETY 2-3", "TTHI 1", "TFRN 0")
    tedx, tety, tthi, _ = tol.items
    assert (tedx.low, tedx.high) == (-0.02, 0.02)  # cm -> mm; tilts stay in degrees
    assert (tety.low, tety.high) == (-0.1, 0.2) and (tthi.low, tthi.high) == (-0.1, 0.1)


def test_bad_tolerances() -> None:
    with pytest.raises(ValueError, match="operand"):
        Tolerance("TXYZ")
    with pytest.raises(ValueError, match="low <= high"):
        Tolerance("TTHI", 0, low=1.0, high=0.0)
    with pytest.raises(ValueError, match="distribution"):
        Tolerance("TTHI", 0, distribution="cauchy")
    with pytest.raises(ValueError, match="repeated"):
        Tolerances([Tolerance("TTHI", 0), Tolerance("TTHI", 0)])


def test_element_tilt_leaves_the_rest_of_the_system_in_place() -> None:
    p = presets.cooke_triplet()
    q = Tolerances([Tolerance("TETX", 2, 3, low=3.0, high=3.0), Tolerance("TEDY", 2, 3, low=0.1, high=0.1)],
                   refocus=False).sample(p)
    a, b = general_system(q).placement, general_system(p).placement
    assert float((a.image_origin - b.image_origin).abs().max()) < 1e-12  # Zemax's return to the pivot
    assert float((a.image_rotation - b.image_rotation).abs().max()) < 1e-15


def test_focus_sensitivities_are_the_exact_trace_in_the_linear_regime() -> None:
    from svblur.lenses.tolerances import first_order_sensitivities

    p = presets.cooke_triplet().refocus(0.0)
    ops = [Tolerance("TTHI", 1), Tolerance("TTHI", 3), Tolerance("TRAD", 4), Tolerance("TFRN", 2),
           Tolerance("TIND", 0), Tolerance("TABB", 2)]
    sens = first_order_sensitivities(p, Tolerances(ops))
    steps = {"TTHI": 1e-4, "TRAD": 1e-3, "TFRN": 1e-2, "TIND": 1e-5, "TABB": 1e-3}
    for t, closed in zip(ops, sens.focus.tolist(), strict=True):
        one, h = Tolerances([t], refocus=True), steps[t.operand]
        exact = (float(one.apply(p, [h]).image_distance) - float(one.apply(p, [-h]).image_distance)) / (2 * h)
        assert closed == pytest.approx(exact, rel=1e-5), t.label  # central difference: O(h²) left
        # each moves the focus, but V_d: the model glass keeps n_d, and the primary wavelength is the d line
        assert abs(closed) > 1e-6 if t.operand != "TABB" else abs(closed) < 1e-9
    assert torch.equal(sens.image_shift, torch.zeros(len(ops), 2, dtype=F64))
    # thickness: the rear group's longitudinal magnification; the sensor gap has no focus effect
    last = first_order_sensitivities(p, Tolerances([Tolerance("TTHI", 5)])).focus
    assert float(last[0]) == 0.0


def test_decentre_and_tilt_image_shifts_are_the_exact_trace() -> None:
    from svblur.lenses.tolerances import first_order_sensitivities

    p = presets.cooke_triplet().refocus(0.0)
    ops = [Tolerance("TEDX", 2, 3), Tolerance("TEDY", 0, 1), Tolerance("TETX", 4, 5), Tolerance("TETY", 2, 3)]
    sens = first_order_sensitivities(p, Tolerances(ops))
    for t, closed in zip(ops, sens.image_shift, strict=True):
        # the axial ray of the on-axis beam meets the Gaussian image plane at the image point, to first order
        one, h = Tolerances([t], refocus=False), 1e-4
        hit = [trace_general_rays(general_system(one.apply(p, [v])), _axial_ray()).position[0, :2] for v in (h, -h)]
        exact = (hit[0] - hit[1]) / (2 * h)
        assert float((closed - exact).abs().max()) <= 1e-6 * float(exact.abs().max()), t.label
        assert float(sens.focus[ops.index(t)]) == 0.0  # a decentre's focus change is second order
    # a thin lens in air with the object at infinity: the image follows the lens (d·(1 − m), m = 0)
    thin = Prescription([Surface(radius=1e4, thickness=1e-6, material=1.5, stop=True),
                         Surface(radius=-50.0, thickness=100.0)], entrance_pupil_diameter=4.0)
    d = first_order_sensitivities(thin, Tolerances([Tolerance("TEDY", 0, 1)])).image_shift[0]
    assert d.tolist() == pytest.approx([0.0, 1.0], abs=1e-6)
