"""The general sequential real-ray tracer: surfaces placed anywhere, mirrors, toroids (issue 19).

:func:`trace_general` traces rays through a :class:`~svblur.Prescription` whose surfaces may be
decentred and tilted (:mod:`svblur.lenses.frames`), reflect (``mirror=True``), be biconic or
toroidal, or have annular, rectangular, decentred apertures and obscurations
(:mod:`svblur.lenses.shapes`). :func:`first_order` gives the first-order data of such a system
along its real optical axis. Rotationally symmetric systems keep the symmetric fast path
(:func:`svblur.lenses.trace_rays`); this tracer gives the same rays for them (to 1e-12 mm,
tested on every preset) at a few times the cost.

Method
------
* Rays live in global coordinates (the first surface's frame). At surface i, with frame
  ``(o_i, R_i)`` (:func:`svblur.lenses.frames.place_surfaces`), a ray (P, D) becomes local
  ``(R_iᵀ (P − o_i), R_iᵀ D)``; it is intersected with the sag in that frame (the symmetric
  tracer's closed-form conic root and Newton asphere for ordinary surfaces,
  :mod:`svblur.lenses._general_surfaces` for biconics and toroids), clipped by the semi-diameter
  and the :class:`Aperture`, refracted by the vector Snell law or reflected
  (D′ = D − 2 (D·N̂) N̂), and taken back to global coordinates. A coordinate break changes
  the frame only. The image plane is the plane through the last frame's origin normal to its z.
* Aiming: a ray is aimed at a point of the stop surface (its local x, y) by Newton's method on
  its two launch parameters (its crossing of the launch plane for an object at infinity, its
  direction slopes for a finite object), with a finite-difference Jacobian.
* First order along the real axis (:func:`first_order`): the optical-axis ray (OAR) from the
  centre of the object through the centre of the stop; the 4 × 4 transfer matrix of parabasal
  rays about it, ``(x′, y′, n′u′_x, n′u′_y) = M (x, y, n u_x, n u_y)``, is the exact Jacobian
  of the real-ray map at the OAR (autograd through the trace), from a plane normal to the OAR
  in object space to the plane normal to it at the image. ``efl = −1/C`` per section (C the
  lower-left block's diagonal), as a y–nu trace gives for a symmetric system.

References: Welford, *Aberrations of Optical Systems* (1986) ch. 4; Spencer & Murty, JOSA 52,
672 (1962); OpticStudio manual, "Coordinate Break", "Toroidal", "Biconic".
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import as_float64, check_positive_int
from ._general_surfaces import biconic_sag, intersect_freeform, reflect, toroid_sag
from ._surfaces import intersect, refract, sag_slope, surface_normal
from .frames import Placement, place_surfaces
from .prescription import Prescription, Surface
from .shapes import Biconic, Toroid

__all__ = [
    "GeneralSystem",
    "GeneralRays",
    "GeneralTrace",
    "FirstOrder",
    "general_system",
    "trace_general",
    "trace_general_rays",
    "aim_at_stop",
    "aim_pupil",
    "launch_rays",
    "PupilAim",
    "first_order",
]

#: Newton aiming: stop-target residual (relative to the stop radius) at which a ray counts as aimed.
AIM_TOLERANCE = 1e-12


class GeneralSystem(NamedTuple):
    """A prescription as the general tracer sees it (one lens, W wavelengths, N surfaces).

    surfaces : the :class:`Surface` objects (shapes, apertures, mirror and break flags)
    curvature, conic, thickness, semi_diameter : ``[N]`` (y section for anamorphic shapes)
    aspheric : ``[N, A]``
    index : ``[W, N+1]`` (after a mirror or a break: the medium before it)
    placement : the global frames (:class:`svblur.lenses.frames.Placement`)
    stop : the stop surface (0-based); object_distance : float (``inf`` allowed)
    wavelengths : ``[W]`` mm, the first the primary one
    """

    surfaces: tuple[Surface, ...]
    curvature: Tensor
    conic: Tensor
    aspheric: Tensor
    thickness: Tensor
    semi_diameter: Tensor
    index: Tensor  # type: ignore[assignment]  # shadows tuple.index, as RaySystem's does
    placement: Placement
    stop: int
    object_distance: float
    wavelengths: Tensor
    odd_aspheric: Tensor | None = None  # [N, P] odd terms B3, B5, ... (Zemax ODDASPHE), or None

    @property
    def n_surfaces(self) -> int:
        return len(self.surfaces)


def general_system(
    lens: Prescription | GeneralSystem, wavelengths: Sequence[float] | Tensor | None = None
) -> GeneralSystem:
    """The :class:`GeneralSystem` of a prescription (or the system itself).

    Raises
    ------
    TypeError
        ``lens`` is not a Prescription.
    ValueError
        A lens batch (the general tracer takes one lens), an ideal thin lens (``focal_length``).
    """
    if isinstance(lens, GeneralSystem):
        return lens
    if not isinstance(lens, Prescription):
        raise TypeError(f"lens must be a svblur.Prescription, got {type(lens).__name__}")
    if lens.batch_shape != torch.Size([]):
        raise ValueError(f"the general tracer takes one lens; got a batch of shape {tuple(lens.batch_shape)} "
                         "(trace its elements p[i] one by one)")
    if any(s.focal_length is not None for s in lens.surfaces):
        raise ValueError("the general tracer does not trace ideal thin lenses (Surface(focal_length=...)) yet")
    t = lens.tensors(wavelengths)
    surfs = lens.surfaces
    placement = place_surfaces(t.thickness.detach() if not t.thickness.requires_grad else t.thickness,
                               [s.frame_before for s in surfs], [s.frame_after for s in surfs])
    return GeneralSystem(surfs, t.curvature, t.conic, t.aspheric, t.thickness, t.semi_diameter, t.index, placement,
                         t.stop, float(t.object_distance), t.wavelengths, getattr(t, "odd_aspheric", None))


class GeneralRays(NamedTuple):
    """Rays in global coordinates: ``position``, unit ``direction`` ``[..., 3]``, optical path
    ``opl [...]`` from the launch, ``reason [...]`` int8 (0 alive; codes of ``raytrace.REASONS``)."""

    position: Tensor
    direction: Tensor
    opl: Tensor
    reason: Tensor


class GeneralTrace(NamedTuple):
    """Rays at the image plane and, when recorded, at every surface.

    position, direction : ``[..., 3]`` global, at the image plane
    x, y : ``[...]`` the image point in the image plane's own frame (mm)
    opl : ``[...]``; valid : ``[...]`` bool; reason : ``[...]`` int8
    surface_positions, surface_directions : per surface, global (after refraction), if recorded
    """

    position: Tensor
    direction: Tensor
    x: Tensor
    y: Tensor
    opl: Tensor
    valid: Tensor
    reason: Tensor
    surface_positions: tuple[Tensor, ...] = ()
    surface_directions: tuple[Tensor, ...] = ()


def _vec(t: Tensor) -> Tensor:
    """``[3]`` viewed to broadcast against ``[..., 3]``."""
    return t


def _surface_hit(
    s: Surface, p: Tensor, d: Tensor, c: Tensor, k: Tensor, a: Tensor, odd: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Intersection (local) of rays with one surface: x, y, z, t, ok, and the unit normal (nx, ny, nz)."""
    x, y, z = p.unbind(-1)
    L, M, N = d.unbind(-1)
    shape = s.shape
    if shape is None:
        hit = intersect(x, y, z, L, M, N, c, k, a, odd=odd)
        u = hit.x * hit.x + hit.y * hit.y
        slope, ok_s = sag_slope(u, c, k, a, odd)
        nx, ny, nz = surface_normal(hit.x, hit.y, slope)
        ok = hit.ok & (ok_s | (u == 0))
        return hit.x, hit.y, hit.z, hit.t, ok, nx, ny, nz
    if isinstance(shape, Biconic):
        cx, kx = shape.curvature_x, shape.conic_x

        def sagf(xx: Tensor, yy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
            return biconic_sag(xx, yy, cx, c, kx, k)
    else:
        assert isinstance(shape, Toroid)
        cr, coef = shape.curvature_x, shape.coefficients

        def sagf(xx: Tensor, yy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
            return toroid_sag(xx, yy, cr, c, k, coef)
    hit, sx, sy = intersect_freeform(x, y, z, L, M, N, sagf, c, k)
    inv = torch.rsqrt(1.0 + sx * sx + sy * sy)
    return hit.x, hit.y, hit.z, hit.t, hit.ok, -sx * inv, -sy * inv, inv


def trace_general_rays(
    system: GeneralSystem, rays: GeneralRays, *, wavelength: int = 0, first: int = 0, last: int | None = None,
    clip: bool = True, to_image: bool = True, record: bool = False,
) -> GeneralTrace:
    """Trace rays (global frame) through surfaces ``first .. last-1`` and, with ``to_image``, to the image plane.

    ``wavelength`` indexes ``system.wavelengths``. A ray that fails keeps its first failure code
    and is parked (finite placeholders) so later surfaces see finite numbers.
    """
    p, d, opl, reason = rays
    n_s = system.n_surfaces
    last = n_s if last is None else last
    index = system.index[wavelength]
    pl = system.placement
    rec_p: list[Tensor] = []
    rec_d: list[Tensor] = []
    for i in range(first, last):
        s = system.surfaces[i]
        if s.coordinate_break:
            if record:
                rec_p.append(p)
                rec_d.append(d)
            continue
        o, R = pl.origins[i], pl.rotations[i]
        pl_loc = (p - o) @ R
        dl = d @ R
        a = system.aspheric[i]
        if not bool((a != 0).any()):
            a = a[:0]
        odd = None if system.odd_aspheric is None else system.odd_aspheric[i]
        x, y, z, t, ok, nx, ny, nz = _surface_hit(s, pl_loc, dl, system.curvature[i], system.conic[i], a, odd)
        code = torch.where(ok, torch.zeros_like(reason), torch.ones_like(reason))
        if clip:
            sd = system.semi_diameter[i]
            inside = x * x + y * y <= sd * sd
            if s.aperture is not None:
                inside = inside & s.aperture.passes(x, y)
            code = torch.where(ok & ~inside, torch.full_like(reason, 2), code)
            ok = ok & inside
        L, M, N = dl.unbind(-1)
        n1 = index[i]
        if s.mirror:
            L2, M2, N2 = reflect(L, M, N, nx, ny, nz)
        else:
            L2, M2, N2, ok_r = refract(L, M, N, nx, ny, nz, n1, index[i + 1])
            code = torch.where(ok & ~ok_r, torch.full_like(reason, 3), code)
            ok = ok & ok_r
        reason = torch.where((reason == 0) & ~ok, code, reason)
        alive = (reason == 0).unsqueeze(-1)
        hit_g = torch.stack((x, y, z), -1) @ R.transpose(0, 1) + o
        dir_g = torch.stack((L2, M2, N2), -1) @ R.transpose(0, 1)
        opl = torch.where(reason == 0, opl + n1 * t, torch.zeros_like(opl))
        p = torch.where(alive, hit_g, o.expand_as(hit_g))
        d = torch.where(alive, dir_g, R[:, 2].expand_as(dir_g))
        if record:
            rec_p.append(p)
            rec_d.append(d)
    x_img = y_img = torch.zeros_like(opl)
    if to_image:
        o, R = pl.image_origin, pl.image_rotation
        ql, dl = (p - o) @ R, d @ R
        N = dl[..., 2]
        fine = N.abs() > 1e-12
        t = -ql[..., 2] / torch.where(fine, N, torch.ones_like(N))
        reason = torch.where((reason == 0) & ~fine, torch.ones_like(reason), reason)
        alive = reason == 0
        x_img = torch.where(alive, ql[..., 0] + t * dl[..., 0], torch.zeros_like(t))
        y_img = torch.where(alive, ql[..., 1] + t * dl[..., 1], torch.zeros_like(t))
        p = torch.where(alive.unsqueeze(-1), p + t.unsqueeze(-1) * d, o.expand_as(p))
        opl = torch.where(alive, opl + index[-1] * t, torch.zeros_like(opl))
    return GeneralTrace(p, d, x_img, y_img, opl, reason == 0, reason, tuple(rec_p), tuple(rec_d))


# ----------------------------------------------------------------------------- launching and aiming
def _object_start(system: GeneralSystem, field: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """Infinite object: the beam direction ``[..., 3]`` of field angles (θx, θy) in degrees
    (direction ∝ (tan θx, tan θy, 1)) and two unit vectors spanning the launch plane normal to it.
    Finite object: the object point ``[..., 3]`` at (x, y, −d), and the unit x, y axes."""
    fx, fy = field
    if math.isinf(system.object_distance):
        tx, ty = torch.tan(torch.deg2rad(fx)), torch.tan(torch.deg2rad(fy))
        dvec = torch.stack((tx, ty, torch.ones_like(tx)), -1)
        dvec = dvec / dvec.norm(dim=-1, keepdim=True)
        # e1 ⟂ D in the x–z plane, e2 = D × e1 (equal to x̂, ŷ on axis)
        e1 = torch.stack((dvec[..., 2], torch.zeros_like(tx), -dvec[..., 0]), -1)
        e1 = e1 / e1.norm(dim=-1, keepdim=True)
        e2 = torch.linalg.cross(dvec, e1)
        return dvec, e1, e2
    pt = torch.stack((fx, fy, torch.full_like(fx, -system.object_distance)), -1)
    ex = torch.zeros_like(pt)
    ex[..., 0] = 1.0
    ey = torch.zeros_like(pt)
    ey[..., 1] = 1.0
    return pt, ex, ey


def _launch(system: GeneralSystem, start: tuple[Tensor, Tensor, Tensor], a: Tensor) -> GeneralRays:
    """Rays of launch parameters ``a [..., 2]``: the launch-plane point (infinite object; the plane
    through the origin normal to the beam) or the direction slopes (finite object)."""
    base, e1, e2 = start
    if math.isinf(system.object_distance):
        pos = a[..., :1] * e1 + a[..., 1:] * e2
        d = base.expand_as(pos)
    else:
        dv = torch.cat((a, torch.ones_like(a[..., :1])), -1)
        d = dv / dv.norm(dim=-1, keepdim=True)
        pos = base.expand_as(d)
    z = torch.zeros(pos.shape[:-1], dtype=pos.dtype, device=pos.device)
    return GeneralRays(pos, d, z, torch.zeros(pos.shape[:-1], dtype=torch.int8, device=pos.device))


def _stop_local(system: GeneralSystem, rays: GeneralRays, wavelength: int) -> tuple[Tensor, Tensor]:
    """Local (x, y) on the stop surface and the reason code there."""
    tr = trace_general_rays(system, rays, wavelength=wavelength, last=system.stop + 1, clip=False, to_image=False)
    s = system.stop
    pl = system.placement
    q = (tr.position - pl.origins[s]) @ pl.rotations[s]
    return q[..., :2], tr.reason


def aim_at_stop(
    system: GeneralSystem, field: tuple[Tensor, Tensor], target: Tensor, *, wavelength: int = 0,
    iters: int = 30, scale: float = 1.0, initial: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Launch parameters ``a [..., 2]`` of rays from ``field`` that meet the stop surface at the
    local points ``target [..., 2]``, and a bool mask of the rays that converged (Newton with a
    central-difference Jacobian, step ``1e-6 · scale``). ``initial``: a starting guess of ``a``
    (e.g. the solution for a nearby field point), broadcasting to the result.
    """
    start = _object_start(system, field)
    shape = torch.broadcast_shapes(start[0].shape[:-1], target.shape[:-1])
    start = tuple(v.expand(shape + (3,)) for v in start)  # type: ignore[assignment]
    target = target.expand(shape + (2,))
    a = torch.zeros(shape + (2,), dtype=torch.float64, device=target.device)
    if not math.isinf(system.object_distance):
        # the initial slopes point at the stop's vertex
        o = system.placement.origins[system.stop]
        dv = o - start[0]
        a = (dv[..., :2] / dv[..., 2:]).clone()
    if initial is not None:
        a = initial.to(a).expand_as(a).clone()
    h = 1e-6 * scale if math.isinf(system.object_distance) else 1e-6
    tol = AIM_TOLERANCE * max(scale, 1e-300)
    ok = torch.zeros(shape, dtype=torch.bool, device=target.device)
    jac: Tensor | None = None
    prev = math.inf
    with torch.no_grad():
        for _ in range(iters):
            q, reason = _stop_local(system, _launch(system, start, a), wavelength)
            res = q - target
            ok = (reason == 0) & (res.abs().amax(-1) <= tol)
            if bool(ok.all()):
                break
            worst = float(torch.where(reason == 0, res.abs().amax(-1), torch.zeros_like(res[..., 0])).max())
            # a fresh Jacobian unless the last step cut the residual a hundredfold (then the old one
            # is as good: the chord method converges as fast, at a fifth of the traces)
            if jac is None or not worst <= 1e-2 * prev:
                jac = _stop_jacobian_fd(system, start, a, wavelength, h)  # [..., 2 (q), 2 (a)]
            prev = worst
            det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
            good = det.abs() > 1e-300
            det = torch.where(good, det, torch.ones_like(det))
            step0 = (jac[..., 1, 1] * res[..., 0] - jac[..., 0, 1] * res[..., 1]) / det
            step1 = (-jac[..., 1, 0] * res[..., 0] + jac[..., 0, 0] * res[..., 1]) / det
            step = torch.stack((step0, step1), -1)
            a = torch.where((good & ~ok).unsqueeze(-1), a - step, a)
    return a, ok


class PupilAim(NamedTuple):
    """Aimed pupil rays (:func:`aim_pupil`): launch parameters ``a [..., R, 2]``, the rays that met
    their stop target ``ok [..., R]``, and ``det [..., R]`` = det ∂(stop x, y)/∂a at the solution
    (the weight of a ray uniform in the launch parameters is ∝ 1/|det|)."""

    a: Tensor
    ok: Tensor
    det: Tensor


def _stop_jacobian_fd(
    system: GeneralSystem, start: tuple[Tensor, Tensor, Tensor], a: Tensor, wavelength: int, h: float
) -> Tensor:
    """∂(stop-local x, y)/∂a ``[..., 2, 2]`` by central differences (step ``h``)."""
    cols = []
    for j in range(2):
        da = torch.zeros_like(a)
        da[..., j] = h
        qp, _ = _stop_local(system, _launch(system, start, a + da), wavelength)
        qm, _ = _stop_local(system, _launch(system, start, a - da), wavelength)
        cols.append((qp - qm) / (2 * h))
    return torch.stack(cols, -1)


def _solve2(jac: Tensor, res: Tensor) -> tuple[Tensor, Tensor]:
    """``jac⁻¹ res`` for 2 × 2 systems, and where the determinant is usable."""
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
    good = det.abs() > 1e-300
    det = torch.where(good, det, torch.ones_like(det))
    s0 = (jac[..., 1, 1] * res[..., 0] - jac[..., 0, 1] * res[..., 1]) / det
    s1 = (-jac[..., 1, 0] * res[..., 0] + jac[..., 0, 0] * res[..., 1]) / det
    return torch.stack((s0, s1), -1), good


def aim_pupil(
    system: GeneralSystem, field: tuple[Tensor, Tensor], target: Tensor, *, wavelength: int = 0,
    scale: float = 1.0, tolerance: float = 1e-4, iters: int = 40, initial: Tensor | None = None,
) -> PupilAim:
    """Aim a whole pupil of rays per field point at the stop, cheaply (the kernels' aiming).

    ``field`` has shape ``[...]`` (as :func:`trace_general`), ``target [R, 2]`` the stop-local
    points, the first of them (0, 0) (the chief ray). The chief rays are aimed by Newton's method
    (:func:`aim_at_stop`, to 1e-12); the other rays start from the chief ray's linear map
    ``a = a_c + J_c⁻¹ t`` and iterate the chord method with that Jacobian (one partial trace per
    step) until they are within ``tolerance · scale`` of their target; their Jacobian is then
    taken by central differences at the solution (for the ray weights).

    ``initial``: a guess of the chief rays' launch parameters ``[..., 2]``.

    Returns
    -------
    PupilAim with shapes ``[..., R]``.
    """
    fx, fy = field
    fshape = torch.broadcast_shapes(fx.shape, fy.shape)
    f = (fx.expand(fshape).reshape(fshape + (1,)), fy.expand(fshape).reshape(fshape + (1,)))
    zero = torch.zeros(1, 2, dtype=torch.float64, device=target.device)
    a_c, ok_c = aim_at_stop(system, f, zero, wavelength=wavelength, scale=scale,
                            initial=None if initial is None else initial.unsqueeze(-2))  # [..., 1, 2]
    start = _object_start(system, f)
    start = tuple(v.expand(fshape + (1, 3)) for v in start)  # type: ignore[assignment]
    h = 1e-6 * scale if math.isinf(system.object_distance) else 1e-6
    shape = fshape + (target.shape[0],)
    tol = tolerance * max(scale, 1e-300)
    with torch.no_grad():
        j_c = _stop_jacobian_fd(system, start, a_c, wavelength, h)  # [..., 1, 2, 2]
        step, good_c = _solve2(j_c, target.expand(shape + (2,)))
        a = a_c + step
        start_r = tuple(v.expand(shape + (3,)) for v in start)
        ok = torch.zeros(shape, dtype=torch.bool, device=target.device)
        for _ in range(iters):
            q, reason = _stop_local(system, _launch(system, start_r, a), wavelength)  # type: ignore[arg-type]
            res = q - target
            ok = (reason == 0) & (res.abs().amax(-1) <= tol)
            live = (reason == 0) & ~ok
            if not bool(live.any()):
                break
            d, _ = _solve2(j_c, res)
            a = torch.where(live.unsqueeze(-1), a - d, a)
        # the Jacobian at the solution by forward differences from the last evaluation (the weights
        # need it to ~1e-4; the step's truncation error is ~1e-6 of it)
        cols = []
        for j in range(2):
            da = torch.zeros_like(a)
            da[..., j] = h
            qp, _ = _stop_local(system, _launch(system, start_r, a + da), wavelength)  # type: ignore[arg-type]
            cols.append((qp - q) / h)
        jac = torch.stack(cols, -1)
    det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
    ok = ok & ok_c & good_c
    return PupilAim(a, ok, det)


def launch_rays(system: GeneralSystem, field: tuple[Tensor, Tensor], a: Tensor) -> GeneralRays:
    """The rays of launch parameters ``a [..., 2]`` (from :func:`aim_pupil` or :func:`aim_at_stop`)
    from field points ``field`` (``[...]`` each, broadcasting against ``a``'s leading dims)."""
    start = _object_start(system, field)
    return _launch(system, tuple(v.expand(a.shape[:-1] + (3,)) for v in start), a)  # type: ignore[arg-type]


def _check_wavelength(system: GeneralSystem, wavelength: int) -> None:
    w = system.wavelengths.numel()
    if isinstance(wavelength, bool) or not isinstance(wavelength, int) or not 0 <= wavelength < w:
        raise ValueError(f"wavelength must be an index into the prescription's {w} wavelengths, in [0, {w - 1}], "
                         f"got {wavelength!r}")


def _as_field(field: Any) -> tuple[Tensor, Tensor]:
    if isinstance(field, Tensor) and field.shape[-1:] == (2,):
        f = as_float64("field", field)
        return f[..., 0], f[..., 1]
    if not isinstance(field, (tuple, list)) or len(field) != 2:
        raise TypeError("field must be a pair (x, y): angles in degrees (object at infinity) or object "
                        "coordinates in mm (finite object)")
    fx, fy = as_float64("field[0]", field[0]), as_float64("field[1]", field[1])
    shape = torch.broadcast_shapes(fx.shape, fy.shape)
    return fx.expand(shape), fy.expand(shape)


def trace_general(
    lens: Prescription | GeneralSystem, field: Any = (0.0, 0.0), *, pupil: tuple[Tensor, Tensor] | None = None,
    n_radial: int = 6, n_angular: int = 12, wavelength: int = 0, clip: bool = True, record: bool = False,
    stop_radius: tuple[float, float] | None = None,
) -> GeneralTrace:
    """Trace a pupil full of real rays from one or more field points through any sequential system.

    Parameters
    ----------
    lens : Prescription or GeneralSystem
    field : (x, y)
        Object at infinity: field angles (degrees) about the global x and y axes, direction
        ∝ (tan θx, tan θy, 1). Finite object: the object point (mm). Tensors broadcast; the
        result has the field shape, then the rays.
    pupil : (px, py), optional
        Normalised stop coordinates ``[R]`` (the ray meets the stop surface at local
        ``(r_x px, r_y py)``); default :func:`svblur.lenses.raytrace.pupil_grid`. The chief
        ray (0, 0) is always ray 0.
    wavelength : int
        Index into the prescription's wavelengths (0: the primary).
    stop_radius : (r_x, r_y), optional
        Stop-surface semi-axes the pupil fills; default from :func:`first_order` (the
        prescription's EPD, F-number or stop size).
    clip, record
        Apply semi-diameters and apertures; keep per-surface intercepts.

    Returns
    -------
    GeneralTrace
        With shape ``[*field, 1 + R]``; rays that could not be aimed are invalid (reason 4).
    """
    from .raytrace import pupil_grid

    system = general_system(lens)
    _check_wavelength(system, wavelength)
    fx, fy = _as_field(field)
    if math.isinf(system.object_distance) and bool((torch.maximum(fx.abs(), fy.abs()) >= 90).any()):
        raise ValueError(f"field angles must lie in (-90, 90) degrees for an object at infinity, got "
                         f"{torch.maximum(fx.abs(), fy.abs()).max().item():g}")
    if pupil is None:
        px, py, _ = pupil_grid(check_positive_int("n_radial", n_radial), check_positive_int("n_angular", n_angular))
    else:
        px, py = as_float64("pupil[0]", pupil[0]).reshape(-1), as_float64("pupil[1]", pupil[1]).reshape(-1)
        if px.shape != py.shape or bool((px * px + py * py > 1 + 1e-12).any()):
            raise ValueError("pupil: px and py must have one shape and lie in the unit disc")
    PX = torch.cat((torch.zeros(1, dtype=torch.float64), px))
    PY = torch.cat((torch.zeros(1, dtype=torch.float64), py))
    if stop_radius is None:
        fo = first_order(system, entrance=lens if isinstance(lens, Prescription) else None)
        rx, ry = float(fo.stop_radius[0]), float(fo.stop_radius[1])
    else:
        rx, ry = float(stop_radius[0]), float(stop_radius[1])
    target = torch.stack((rx * PX, ry * PY), -1)  # [R+1, 2]
    fshape = fx.shape
    f = (fx.reshape(fshape + (1,)), fy.reshape(fshape + (1,)))
    a, ok = aim_at_stop(system, f, target, wavelength=wavelength, scale=max(rx, ry))
    start = _object_start(system, f)
    start = tuple(v.expand(a.shape[:-1] + (3,)) for v in start)  # type: ignore[assignment]
    rays = _launch(system, start, a)
    rays = rays._replace(reason=torch.where(ok, rays.reason, torch.full_like(rays.reason, 4)))
    return trace_general_rays(system, rays, wavelength=wavelength, clip=clip, record=record)


# ----------------------------------------------------------------------------- first order
@dataclass(frozen=True)
class FirstOrder:
    """First-order data along the real optical axis (the OAR) of any sequential system.

    Attributes
    ----------
    matrix : Tensor [4, 4]
        ``(x′, y′, n′u′_x, n′u′_y) = matrix (x, y, n u_x, n u_y)`` from the plane normal to the
        OAR in object space (object at infinity: through the global origin; finite: the object
        plane) to the plane normal to it at its image-plane point. Image-space axes: the image
        frame's x, y made normal to the OAR.
    efl : Tensor [2]
        ``−1/C`` of the x and y sections (``inf`` where a section has no power).
    bfd : Tensor [2]
        Along the OAR, from its last surface intercept to the paraxial focus of each section.
    focus_shift : Tensor [2]
        From the OAR's image-plane point to that focus (how far the sensor is from focus).
    stop_radius : Tensor [2]
        Stop-surface semi-axes (local x, y) of the marginal rays.
    entrance_pupil_radius : float
    oar_position, oar_direction : Tensor [3]
        The OAR at the image plane (global).
    image_point : Tensor [2]
        The OAR's point in the image plane's own frame.
    """

    matrix: Tensor
    efl: Tensor
    bfd: Tensor
    focus_shift: Tensor
    stop_radius: Tensor
    entrance_pupil_radius: float
    oar_position: Tensor
    oar_direction: Tensor
    image_point: Tensor


def _unit_axes(direction: Tensor, rot: Tensor) -> tuple[Tensor, Tensor]:
    """The frame's x and y axes made normal to ``direction`` (Gram–Schmidt). Not ``direction × e1``:
    after a mirror (light toward −z, axes unflipped, as lens files keep them) the pair is
    left-handed about the ray, and slopes measured along it give Zemax's signs (a concave
    mirror has a positive efl)."""
    e1 = rot[:, 0] - (rot[:, 0] @ direction) * direction
    e1 = e1 / e1.norm()
    e2 = rot[:, 1] - (rot[:, 1] @ direction) * direction - (rot[:, 1] @ e1) * e1
    return e1, e2 / e2.norm()


def first_order(
    lens: Prescription | GeneralSystem, *, wavelength: int = 0, entrance: Prescription | None = None
) -> FirstOrder:
    """First-order data of a (possibly folded, tilted, decentred) system along its real axis.

    The OAR is aimed from the centre of the object (on-axis direction for an object at infinity)
    through the centre of the stop; the transfer matrix is the Jacobian of the real-ray map about
    it (module notes). The aperture is the prescription's: EPD, F-number (``efl_y/EPD``) or the
    stop's semi-diameter (its local x and y sections give the stop radii).

    Raises
    ------
    ValueError
        The OAR cannot be aimed through the stop centre, or the system has no aperture.
    """
    p = lens if isinstance(lens, Prescription) else entrance
    system = general_system(lens)
    _check_wavelength(system, wavelength)
    zero = torch.zeros((), dtype=torch.float64)
    field = (zero, zero)
    a, ok = aim_at_stop(system, field, torch.zeros(2, dtype=torch.float64), wavelength=wavelength)
    if not bool(ok):
        raise ValueError("first_order: the optical-axis ray from the object's centre cannot be aimed through "
                         "the centre of the stop")
    start = _object_start(system, field)
    oar = trace_general_rays(system, _launch(system, start, a), wavelength=wavelength, record=True, clip=False)
    if not bool(oar.valid):
        raise ValueError(f"first_order: the optical-axis ray is lost ({int(oar.reason)})")
    d_out = oar.direction
    e1o, e2o = _unit_axes(d_out, system.placement.image_rotation)
    n0, nk = system.index[wavelength, 0], system.index[wavelength, -1]
    infinite = math.isinf(system.object_distance)
    base, b1, b2 = start
    if infinite:
        p0 = a[0] * b1 + a[1] * b2
        d0 = base
    else:
        p0 = base
        dv = torch.cat((a, torch.ones(1, dtype=torch.float64)))
        d0 = dv / dv.norm()
    e1i, e2i = _unit_axes(d0, torch.eye(3, dtype=torch.float64))
    img = oar.position

    def ray_map(v: Tensor) -> Tensor:
        pos = p0 + v[0] * e1i + v[1] * e2i
        dv = d0 + (v[2] * e1i + v[3] * e2i) / n0
        dv = dv / dv.norm()
        rays = GeneralRays(pos, dv, zero.clone(), torch.zeros((), dtype=torch.int8))
        tr = trace_general_rays(system, rays, wavelength=wavelength, clip=False)
        # to the plane normal to the OAR through its image point
        dd = tr.direction
        t = -((tr.position - img) @ d_out) / (dd @ d_out)
        q = tr.position + t * dd - img
        return torch.stack((q @ e1o, q @ e2o, nk * (dd @ e1o) / (dd @ d_out), nk * (dd @ e2o) / (dd @ d_out)))

    m = torch.autograd.functional.jacobian(ray_map, torch.zeros(4, dtype=torch.float64))
    c = torch.stack((m[2, 0], m[3, 1]))
    A = torch.stack((m[0, 0], m[1, 1]))
    big = c.abs() < 1e-300
    c_safe = torch.where(big, torch.ones_like(c), c)
    efl = torch.where(big, torch.full_like(c, math.inf), -1.0 / c_safe)
    focus = torch.where(big, torch.full_like(c, math.inf), -A * nk / c_safe)  # y′ = A + (C/n′) δ = 0
    last = max(i for i, s in enumerate(system.surfaces) if not s.coordinate_break)
    seg = (img - oar.surface_positions[last]) @ d_out
    bfd = seg + focus
    # stop radii from the aperture
    ms = _stop_jacobian(system, p0, d0, e1i, e2i, n0, wavelength)
    sd = system.semi_diameter[system.stop]
    if p is not None and p.entrance_pupil_diameter is not None:
        r_ep = 0.5 * float(torch.as_tensor(p.entrance_pupil_diameter, dtype=torch.float64))
    elif p is not None and p.f_number is not None:
        r_ep = float(efl[1]) / (2.0 * float(torch.as_tensor(p.f_number, dtype=torch.float64)))
    elif bool(torch.isfinite(sd)):
        r_ep = float(sd) / float(ms[1].abs())
    else:
        raise ValueError("first_order: no aperture (entrance_pupil_diameter, f_number or a stop semi_diameter)")
    stop_radius = ms.abs() * r_ep
    return FirstOrder(m, efl, bfd, focus, stop_radius, r_ep, img, d_out, torch.stack((oar.x, oar.y)))


def _stop_jacobian(
    system: GeneralSystem, p0: Tensor, d0: Tensor, e1: Tensor, e2: Tensor, n0: Tensor, wavelength: int
) -> Tensor:
    """∂(stop-local x, y)/∂(launch x, y) of parabasal rays about the OAR (the diagonal, ``[2]``):
    from the launch plane (infinite object) or the object plane (finite)."""
    s = system.stop
    pl = system.placement

    def stop_map(v: Tensor) -> Tensor:
        pos = p0 + v[0] * e1 + v[1] * e2
        rays = GeneralRays(pos, d0, torch.zeros((), dtype=torch.float64), torch.zeros((), dtype=torch.int8))
        tr = trace_general_rays(system, rays, wavelength=wavelength, last=s + 1, clip=False, to_image=False)
        return ((tr.position - pl.origins[s]) @ pl.rotations[s])[:2]

    j = torch.autograd.functional.jacobian(stop_map, torch.zeros(2, dtype=torch.float64))
    if not math.isinf(system.object_distance):
        # finite object: the marginal ray leaves the axial object point; its stop height per unit
        # entrance-pupil radius is A (r_stop = A·R_ep, the EP at distance B/A from the object)
        return torch.stack((j[0, 0], j[1, 1]))
    return torch.stack((j[0, 0], j[1, 1]))
