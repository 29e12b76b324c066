"""The distortion table's chief rays on numpy (issue 21): :func:`chief_ray_table`'s numpy path for
unbatched no-grad systems of spheres and conics, held to the tensor path it stands in for."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import presets
from svblur.lenses import raytrace as rt

pytestmark = pytest.mark.cpu_only(reason="the real-lens family runs on the CPU in float64 by design")

F64 = torch.float64


def _conic_system(object_distance: float = math.inf, aspheric: torch.Tensor | None = None) -> rt.RaySystem:
    """A parabola, a sphere, a flat stop, a hyperbola and a sphere: steep chief rays miss or are
    totally internally reflected, shallow ones arrive."""
    return rt.RaySystem.from_arrays(
        [30.0, -60.0, math.inf, 25.0, -40.0], [5.0, 4.0, 3.0, 6.0, 40.0], [1.0, 1.7, 1.0, 1.0, 1.6, 1.0],
        conic=[-1.0, 0.0, 0.0, -2.5, 0.0], aspheric=aspheric, stop=2, object_distance=object_distance,
        entrance_pupil_radius=3.0,
    )


def _tensor_path(lens: object, height: float, n: int, monkeypatch: pytest.MonkeyPatch) -> tuple[torch.Tensor, ...]:
    with monkeypatch.context() as m:
        m.setattr(rt, "_chief_ray_table_numpy", lambda *args: None)
        return rt.chief_ray_table(lens, height, n)


def _max_relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs().clamp_min(1e-300)).max())


_CASES = [(lens, scale) for lens in ("cooke_triplet", "double_gauss", "conic", "conic, finite object")
          for scale in (1.0, 1.5)] + [("conic", 10.0), ("conic, finite object", 10.0)]


@pytest.mark.parametrize(("lens", "field_scale"), _CASES)
def test_numpy_chief_ray_table_is_the_tensor_one_to_1e_14(lens, field_scale, monkeypatch):
    """s and q agree with the tensor path to ≤ 1e-14 relative, ray by ray (measured ≤ 1.1e-15),
    and the lost rays are the same rays: on the presets over their field and 1.5× it (the table
    spans 1.3× the field's corner), on a system of conics with the object at infinity and near,
    also 10× beyond its field, where it loses rays (missed surfaces, total internal reflection).
    (Far beyond a preset's field its chief rays graze and s is ill-conditioned: 2e-14 at 4×.)"""
    if lens in presets.PRESCRIPTIONS:
        pr = presets.PRESCRIPTIONS[lens]()
        height = float(rt.field_from_angle(pr, float(pr.field_angle))[1]) * field_scale
    else:
        pr = _conic_system(200.0 if "finite" in lens else math.inf)
        height = 8.0 * field_scale
    system = rt.ray_system(pr)
    assert rt._chief_ray_table_numpy(system, rt.system_paraxial(system), height, 257) is not None  # the numpy path
    s, q, ok = rt.chief_ray_table(pr, height, 257)
    s_t, q_t, ok_t = _tensor_path(pr, height, 257, monkeypatch)
    assert s.shape == s_t.shape == q.shape == ok.shape == (257,) and s.dtype == F64 and ok.dtype == torch.bool
    assert torch.equal(ok, ok_t)
    assert bool(ok_t[:40].all())
    if field_scale > 2:
        assert not bool(ok_t.all())  # rays lost: the masks compared above are not trivially all-true
    assert torch.equal(s[~ok], torch.zeros_like(s[~ok])) and torch.equal(q[~ok], torch.zeros_like(q[~ok]))
    assert _max_relative(s[ok][1:], s_t[ok][1:]) <= 1e-14 and _max_relative(q[ok][1:], q_t[ok][1:]) <= 1e-14
    assert float(s[0]) == float(s_t[0]) == 0.0 and abs(float(q[0])) <= 1e-14 * float(q_t.abs().max())


def test_aspheric_or_gradient_systems_keep_the_tensor_path(monkeypatch):
    """An aspheric surface, or a system with a tensor that requires grad, is not taken on numpy:
    the table is then the tensor path's to the bit (and carries the gradient)."""
    asph = torch.zeros(5, 2, dtype=F64)
    asph[3, 0] = 1e-5
    system = _conic_system(aspheric=asph)
    assert rt._chief_ray_table_numpy(system, rt.system_paraxial(system), 8.0, 65) is None
    out, ref = rt.chief_ray_table(system, 8.0, 65), _tensor_path(system, 8.0, 65, monkeypatch)
    assert all(torch.equal(a, b) for a, b in zip(out, ref, strict=True))
    base = _conic_system()
    curv = base.curvature.clone().requires_grad_(True)
    graded = base._replace(curvature=curv)
    assert rt._chief_ray_table_numpy(graded, rt.system_paraxial(graded), 8.0, 65) is None
    s, _, _ = rt.chief_ray_table(graded, 8.0, 65)
    assert s.requires_grad


@pytest.mark.parametrize("lens", ["cooke_triplet", "double_gauss"])
def test_a_fields_distortion_table_is_the_tensor_paths_to_1e_14(lens, monkeypatch):
    """What the real-ray field reads (:func:`real_distortion_table`, ρ_q interpolated on the ρ_s
    samples of a 1024² sensor) is the tensor path's to ≤ 1e-14 relative (measured ≤ 1.0e-15)."""
    from svblur.field.real_rays import real_distortion_table

    pr = presets.PRESCRIPTIONS[lens]()
    radius = math.sqrt(2.0) * 1023 / 2
    pitch = float(rt.field_from_angle(pr, float(pr.field_angle))[1]) / radius
    rho, rq = real_distortion_table(pr, radius, pitch)
    with monkeypatch.context() as m:
        m.setattr(rt, "_chief_ray_table_numpy", lambda *args: None)
        rho_t, rq_t = real_distortion_table(pr, radius, pitch)
    assert (rho == rho_t).all() and rq[0] == rq_t[0] == 0.0
    assert float((abs(rq[1:] - rq_t[1:]) / abs(rq_t[1:])).max()) <= 1e-14


@pytest.mark.parametrize("stop", [0, 4])
@pytest.mark.parametrize("object_distance", [math.inf, 150.0])
def test_a_stop_at_the_first_or_last_surface(stop, object_distance, monkeypatch):
    """With the stop at the first surface (no front group behind the backward pass's stop bend) or
    the last (no forward surfaces: the rays go from the stop straight to the sensor), the numpy
    table is the tensor path's to ≤ 1e-14 relative (measured ≤ 6e-16)."""
    system = rt.RaySystem.from_arrays(
        [30.0, -60.0, math.inf, 25.0, -40.0], [5.0, 4.0, 3.0, 6.0, 40.0], [1.0, 1.7, 1.0, 1.0, 1.6, 1.0],
        conic=[-1.0, 0.0, 0.0, -2.5, 0.0], stop=stop, object_distance=object_distance, entrance_pupil_radius=3.0,
    )
    assert rt._chief_ray_table_numpy(system, rt.system_paraxial(system), 8.0, 65) is not None
    s, q, ok = rt.chief_ray_table(system, 8.0, 65)
    s_t, q_t, ok_t = _tensor_path(system, 8.0, 65, monkeypatch)
    assert torch.equal(ok, ok_t) and bool(ok.all())
    assert _max_relative(s[1:], s_t[1:]) <= 1e-14 and _max_relative(q[1:], q_t[1:]) <= 1e-14
