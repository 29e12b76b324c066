"""Exact sequential real-ray tracing of a rotationally symmetric lens (``svblur.trace_rays``).

The tracer works on plain float64 tensors (a :class:`RaySystem`): surface curvatures, conics,
even-asphere coefficients, vertex spacings, clear semi-diameters and the refractive index of
every medium at every wavelength. :func:`ray_system` builds one from a
:class:`svblur.Prescription` (or takes one as is), :func:`trace_rays` traces a pupil full of
rays from field points and returns spots, the real chief ray, the optical path difference on
the exit-pupil reference sphere, and what was lost.

Conventions
-----------
* Lengths in mm, the first surface's vertex at z = 0, +z toward the image. Surface i's vertex at
  ``z_i = Σ_{j<i} thickness_j``; the image plane (the sensor) at ``Σ_j thickness_j``.
* A field point ``(x, y)`` is named by its *ideal image point* (mm): the paraxial image of the
  object point on the Gaussian image plane at the primary wavelength (``plane="focused"``), or the
  paraxial chief ray's point on the sensor (``plane="sensor"``; the same when the sensor is at
  focus). For an object at infinity the object-space direction has slopes ``(x, y)/g`` with
  ``g = h′/ū`` the paraxial image height per unit chief-ray slope (``g = efl`` in air, so the
  ideal image height is efl·tan θ); for a finite object the object point is ``(x, y)/m``.
* Pupil coordinates ``(px, py)`` are normalised to the unit disc. ``ray_aiming="paraxial"``:
  the object-space ray passes through ``R_ep·(px, py)`` on the paraxial entrance-pupil plane.
  ``ray_aiming="real"``: it is aimed (Newton's method on its entrance-pupil crossing) to meet the
  stop surface at ``r_stop·(px, py)``, with ``r_stop`` the paraxial marginal-ray height at the
  stop; the ray weights then carry the Jacobian of the entrance-pupil area per stop area, so
  each ray still stands for the light of its patch of a uniformly filled entrance pupil. Up to
  ``FAST_AIM_MIN_RAYS`` pupil rays each ray is aimed by its own Newton iteration; for denser
  pupils (PSF kernels) a control set is aimed that way and the rest through the fitted
  stop → entrance-pupil map, refined by Newton steps; every real-aimed ray is checked at the stop
  in the final trace and dropped (reason 4) if it is more than 1e-8·r_stop off its target.
* Rays that miss a surface, meet it beyond a conic's rim, are clipped by a semi-diameter
  (vignetting), are totally internally reflected, or cannot be aimed are dropped: ``valid`` is
  False, their weight is 0, their coordinates are finite placeholders, and ``reason`` says why.

References: Welford, *Aberrations of Optical Systems* (1986) ch. 4 (real-ray tracing, the
exit-pupil reference sphere) and ch. 5; Spencer & Murty, JOSA 52, 672 (1962).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    as_float64,
    broadcast_shapes,
    check_choice,
    check_positive_int,
    finite_float64,
    real_values,
    records_graph,
    require_finite_float,
)
from .._quadrature import gauss_legendre
from ._ray_system import (  # noqa: F401 (re-exported: other modules and tests use raytrace.<name>)
    _AIM_MAPS,  # noqa: F401
    _AIM_MAPS_MAX,  # noqa: F401
    _MAP_DEGREE,  # noqa: F401
    _PLANS,  # noqa: F401
    _PLANS_MAX,  # noqa: F401
    REASONS,  # noqa: F401
    ParaxialData,  # noqa: F401
    RaySystem,  # noqa: F401
    _closed_floats,  # noqa: F401
    _control_set,  # noqa: F401
    _media,  # noqa: F401
    _memo,  # noqa: F401
    _numpy_media,  # noqa: F401
    _Surface,  # noqa: F401
    _surface_floats,  # noqa: F401
    _surface_plan,  # noqa: F401
    _system_paraxial,  # noqa: F401
    _system_paraxial_floats,  # noqa: F401
    _system_tensors,  # noqa: F401
    _warm_tag,  # noqa: F401
    system_paraxial,  # noqa: F401
)
from ._raytrace_numpy import (  # noqa: F401 (re-exported)
    _NP_CODES,  # noqa: F401
    _NP_PARKED,  # noqa: F401
    _broyden_numpy,
    _closed_step_numpy,  # noqa: F401
    _control_aim_numpy,  # noqa: F401
    _control_set_numpy,  # noqa: F401
    _converged,  # noqa: F401
    _fitted_aim_numpy,  # noqa: F401
    _monomial_powers,  # noqa: F401
    _monomial_values_numpy,  # noqa: F401
    _np_addcmul,  # noqa: F401
    _numpy_beam,  # noqa: F401
    _numpy_front_trace,  # noqa: F401
    _numpy_launch,  # noqa: F401
    _numpy_segment,  # noqa: F401
    _numpy_steps,  # noqa: F401
    _numpy_stop_hit,  # noqa: F401
    _numpy_trace,  # noqa: F401
    _NumpyBeam,  # noqa: F401
    _pupil_monomials_numpy,
    _radius_weights,  # noqa: F401
    _split_hits,  # noqa: F401
    _warm_entry,  # noqa: F401
    _warm_pool,  # noqa: F401
    _warm_start_numpy,  # noqa: F401
    _weights_numpy,  # noqa: F401
)
from ._surfaces import ideal_lens, intersect, refract, sag_slope, surface_normal
from .paraxial import ynu_trace as _ynu  # the one y–nu trace (issue 17)
from .polynomials import monomials as _monomials  # one home, shared with psf/real_pupil.py
from .prescription import _needs_grad

__all__ = [
    "RaySystem",
    "ParaxialData",
    "RayTrace",
    "RayFan",
    "REASONS",
    "ray_system",
    "system_paraxial",
    "trace_rays",
    "trace_through",
    "chief_ray",
    "ray_fan",
    "real_distortion",
    "field_from_angle",
    "field_from_object_height",
    "pupil_grid",
    "chief_ray_table",
    "SpotDiagram",
    "spot_diagram",
]

RAY_AIMINGS = ("real", "paraxial")


# ----------------------------------------------------------------------------- the sequential trace
class _Rays(NamedTuple):
    x: Tensor
    y: Tensor
    z: Tensor
    L: Tensor
    M: Tensor
    N: Tensor
    opl: Tensor
    reason: Tensor  # int8


def _s(t: Tensor, i: int, nd: int) -> Tensor:
    """Surface parameter i of ``[*b, N]`` viewed as ``[*b] + (1,)*nd`` to broadcast with rays."""
    v = t[..., i]
    return v.reshape(v.shape + (1,) * nd)


_DIR_PARKED: dict[tuple, Tensor] = {}


def _parked_direction(like: Tensor) -> Tensor:
    """(0, 0, 1) shaped ``[3] + (1,)*(like.dim() − 1)``: a dropped ray's direction (along +z)."""
    key = (like.dim(), like.dtype, like.device)
    t = _DIR_PARKED.get(key)
    if t is None:
        t = torch.tensor([0.0, 0.0, 1.0], dtype=like.dtype, device=like.device).reshape((3,) + (1,) * (like.dim() - 1))
        _DIR_PARKED[key] = t
    return t


_CODES: dict[tuple, tuple[Tensor, ...]] = {}


def _failure_codes(reason: Tensor) -> tuple[Tensor, ...]:
    """The codes 0–4 as 0-d tensors of the reason's dtype and device (so ``where`` keeps int8)."""
    key = (reason.dtype, reason.device)
    hit = _CODES.get(key)
    if hit is None:
        hit = _CODES[key] = tuple(torch.tensor(i, dtype=reason.dtype, device=reason.device) for i in range(5))
    return hit


def _tiny(x: Tensor) -> Tensor:
    """x clamped to ≥ 1e-300: a square root of it has a finite gradient (0 where x < 0 was cut)."""
    return x.clamp_min(1e-300)


def _closed_step(
    P: Tensor, D: Tensor, opl: Tensor, reason: Tensor, alive: Tensor, s: _Surface, n1: Tensor, mu: Tensor,
    mu2: Tensor, one_mu2: Tensor, clip: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One sphere/conic surface on stacked rays P = (x, y, z) and D = (L, M, N) ``[3, ...]``.

    The conic root of Spencer & Murty (1962) in the stable form of :func:`._surfaces._conic_root`
    (a = c(1 + k N²) for a unit direction), the normal m = (−c x, −c y, 1 − (1+k) c z)/|m| (unit on
    a sphere: no normalisation) and the vector Snell law of :func:`._surfaces.refract`, fused: the
    same rays with about a third of the tensor operations. A ray that fails here or before keeps
    its first failure code and is frozen (its step and bend are 0: finite numbers, zero gradients);
    :func:`trace_through` parks the dropped rays once at the end.
    """
    c, k, z0 = s.c, s.k, s.z0
    x, y, z = P.unbind(0)
    L, M, N = D.unbind(0)
    zl = z - z0
    sphere = isinstance(k, float) and k == 0.0
    kz = zl if sphere else zl * (1.0 + k)
    # −h = N − c(xL + yM + (1+k) z N),  q = c(x² + y² + (1+k) z²) − 2z
    dot = torch.addcmul(torch.addcmul(x * L, y, M), kz, N)
    sq2 = torch.addcmul(torch.addcmul(x * x, y, y), kz, zl)
    if isinstance(c, float):
        nh = torch.sub(N, dot, alpha=c)
        q = torch.sub(sq2 * c, zl, alpha=2.0)
    else:
        nh = N - c * dot
        q = c * sq2 - 2.0 * zl
    a: Tensor | float = c if sphere else c * (1.0 + k * (N * N))
    disc = torch.sub(nh * nh, q, alpha=a) if isinstance(a, float) else nh * nh - a * q
    ok = disc >= 0.0
    root = torch.copysign(torch.sqrt(_tiny(disc)), N)
    # t = q/(−h + σ√·) where −h and σ√· agree in sign (|den| ≥ |num2|), else (−h − σ√·)/a
    first = nh * root >= 0.0
    d = torch.where(first, nh + root, a)
    d_ok = d.abs() > 1e-300
    ok = ok & d_ok
    t = torch.where(ok, torch.where(first, q, nh - root) / torch.where(d_ok, d, 1.0), 0.0)
    P2 = torch.addcmul(P, t, D)
    px, py, pzg = P2.unbind(0)
    u = torch.addcmul(px * px, py, py)
    kc = c if sphere else c * (1.0 + k)
    # w = 1 − (1+k)c z: on the vertex sheet w = √(1 − (1+k)c²u) ≥ 0 (so the conic's rim test holds
    # on the intersection); the far sheet has the other sign
    w = (pzg * -kc).add_(1.0 + kc * z0) if isinstance(kc, float) else 1.0 - kc * (pzg - z0)
    ok = ok & (w >= -1e-12) & torch.isfinite(t)
    # the normal m = (−c x, −c y, w), unit on a sphere; cos I = D·m̂
    cdot = torch.addcmul(L * px, M, py)
    cos_i = torch.sub(N * w, cdot, alpha=c) if isinstance(c, float) else N * w - c * cdot
    inv = None
    if not sphere:
        inv = torch.rsqrt(_tiny(w * w + (c * c) * u))
        cos_i = cos_i * inv
    kq = torch.addcmul(one_mu2, mu2, cos_i * cos_i)
    ok_r = kq >= 0.0
    g = torch.addcmul(torch.copysign(torch.sqrt(_tiny(kq)), cos_i), mu, cos_i, value=-1.0)
    # first failure code: 1 missed, 2 vignetted, 3 total internal reflection
    codes = _failure_codes(reason)
    code = torch.where(ok_r, codes[0], codes[3])
    if clip and s.sd2 is not None:
        code = torch.where(u <= s.sd2, code, codes[2])
    code = torch.where(ok, code, codes[1])
    reason = torch.where(alive, code, reason)
    alive = reason == 0
    t = torch.where(alive, t, 0.0)
    g = torch.where(alive, g if inv is None else g * inv, 0.0)
    P = torch.addcmul(P, t, D)
    opl = torch.addcmul(opl, n1, t)
    D = mu * D  # D′ = μ D + g m̂
    if isinstance(c, float):
        D[:2].addcmul_(g, P2[:2], value=-c)
    else:
        D[:2].addcmul_(g * c, P2[:2], value=-1.0)
    D[2].addcmul_(g, w)
    return P, D, opl, reason, alive


def _general_step(
    rays: _Rays, system: RaySystem, i: int, nd: int, n1: Tensor, n2: Tensor, clip: bool, z0: Tensor | float,
) -> _Rays:
    """One surface of any kind (aspheres, odd terms, an ideal lens): the per-surface functions of
    :mod:`._surfaces`. A ray that fails keeps its first failure code and is parked on the axis."""
    x, y, z, L, M, N, opl, reason = rays
    asph = system.aspheric
    c, k = _s(system.curvature, i, nd), _s(system.conic, i, nd)
    a = asph[..., i, :].reshape(asph.shape[:-2] + (1,) * nd + asph.shape[-1:])
    odd = None if system.odd_aspheric is None else system.odd_aspheric[i]
    hit = intersect(x, y, z - z0, L, M, N, c, k, a, odd=odd)
    ok = hit.ok
    u = hit.x * hit.x + hit.y * hit.y
    code = (~ok).to(reason.dtype)  # 0 where it met the surface, else 1 (missed)
    if clip:
        sd = _s(system.semi_diameter, i, nd)
        inside = u <= sd * sd
        code = torch.where(ok & ~inside, 2, code)
        ok = ok & inside
    slope, _ = sag_slope(u, c, k, a, odd)
    nx, ny, nz = surface_normal(hit.x, hit.y, slope)
    if system.ideal_power is not None and float(system.ideal_power[i]) != 0:  # a flat ideal thin lens
        L2, M2, N2, ok_r, d_opl = ideal_lens(hit.x, hit.y, L, M, N, system.ideal_power[i], n1, n2)
        opl = opl + d_opl
    else:
        L2, M2, N2, ok_r = refract(L, M, N, nx, ny, nz, n1, n2)
    code = torch.where(ok & ~ok_r, 3, code)
    ok = ok & ok_r
    reason = torch.where((reason == 0) & ~ok, code, reason)
    alive = reason == 0
    opl = torch.where(alive, opl + n1 * hit.t, 0.0)
    x, y = torch.where(alive, hit.x, 0.0), torch.where(alive, hit.y, 0.0)
    z = torch.where(alive, hit.z + z0, z0)
    L, M, N = torch.where(alive, L2, 0.0), torch.where(alive, M2, 0.0), torch.where(alive, N2, 1.0)
    return _Rays(x, y, z, L, M, N, opl, reason)


def trace_through(
    rays: _Rays, system: RaySystem, index: Tensor, first: int, last: int, *, clip: bool = True, nd: int = 2
) -> _Rays:
    """Trace rays (global frame) through surfaces ``first .. last-1``.

    ``index [*b, W, N+1]`` is viewed to broadcast as ``[*b, W] + (1,)*(nd-1)`` with the ray tensors,
    whose trailing ``nd`` dims are (W, rays...). A ray that fails keeps its first failure code and
    is parked on the axis travelling along +z, so later surfaces see finite numbers. Spheres and
    conics take the fused closed-form step (:func:`_closed_step`), other surfaces the per-surface
    functions of :mod:`._surfaces`.
    """
    if first >= last:
        return rays
    return _unpack(_trace_state(_pack(rays), system, index, first, last, clip, nd), system, nd)


class _State(NamedTuple):
    """Rays while they are traced: stacked positions and directions ``[3, ...]``, the optical path,
    the first failure code, whether each ray still travels, and whether the dropped ones are
    parked (on the axis, along +z) or frozen where they failed (the fused step's way)."""

    P: Tensor
    D: Tensor
    opl: Tensor
    reason: Tensor
    alive: Tensor
    parked: bool
    z_last: Tensor | float  # the vertex of the last surface traced (where a parked ray sits)


def _pack(rays: _Rays) -> _State:
    x, y, z, L, M, N, opl, reason = torch.broadcast_tensors(*rays)
    return _State(torch.stack((x, y, z)), torch.stack((L, M, N)), opl, reason, reason == 0, True, 0.0)


def _trace_state(st: _State, system: RaySystem, index: Tensor, first: int, last: int, clip: bool, nd: int) -> _State:
    """:func:`trace_through` on a :class:`_State` (no packing, no parking)."""
    plan = _surface_plan(system, nd)
    n1s, mus, mu2s, one_mu2s = _media(system, index, nd)
    if first < last and _numpy_ok(st, plan, first, last, n1s[first]):
        return _trace_state_numpy(st, system, index, plan, first, last, clip, nd)
    P, D, opl, reason, alive, parked, z_last = st
    for i in range(first, last):
        s = plan[i]
        if s.closed:
            P, D, opl, reason, alive = _closed_step(P, D, opl, reason, alive, s, n1s[i], mus[i], mu2s[i],
                                                    one_mu2s[i], clip)
            parked = False
        else:
            if not parked:
                P, D, opl = _park(P, D, opl, alive, z_last)
            (x, y, z), (L, M, N) = P.unbind(0), D.unbind(0)
            r = _general_step(_Rays(x, y, z, L, M, N, opl, reason), system, i, nd, n1s[i], n1s[i + 1], clip, s.z0)
            P, D, opl, reason = torch.stack(r[:3]), torch.stack(r[3:6]), r.opl, r.reason
            alive = reason == 0
            parked = True
        z_last = s.z0
    return _State(P, D, opl, reason, alive, parked, z_last)


def _numpy_ok(st: _State, plan: list[_Surface], first: int, last: int, n1: Tensor) -> bool:
    """Whether surfaces ``first .. last-1`` take :func:`_closed_step_numpy`: all spheres or conics of
    an unbatched system held as floats, CPU float64 rays, and no gradient to carry."""
    P = st.P
    if P.device.type != "cpu" or P.dtype != torch.float64 or not _closed_floats(plan, first, last):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in (P, st.D, st.opl, n1)))


def _trace_state_numpy(st: _State, system: RaySystem, index: Tensor, plan: list[_Surface], first: int, last: int,
                       clip: bool, nd: int) -> _State:
    """:func:`_trace_state` through closed surfaces by :func:`_closed_step_numpy` (see :func:`_numpy_ok`);
    the arrays share memory with the tensors both ways, so entering and leaving costs a few µs."""
    n1s, mus, mu2s, one_mu2s = _numpy_media(system, index, nd)
    P, D, opl = (t.detach().numpy() for t in (st.P, st.D, st.opl))
    reason, alive = st.reason.numpy(), st.alive.numpy()
    with np.errstate(all="ignore"):  # dropped rays' placeholders may overflow; they are masked as in torch
        z_frame, r2 = 0.0, None
        opl_out: np.ndarray | None = opl
        for i in range(first, last):
            P, D, opl_out, reason, alive, r2 = _closed_step_numpy(P, D, opl_out, reason, alive, plan[i], n1s[i],
                                                                  mus[i], mu2s[i], one_mu2s[i], clip, z_frame, r2)
            z_frame = float(plan[i].z0)  # a float: _numpy_ok took only closed floats
    assert opl_out is not None
    opl = opl_out
    P[2] += z_frame  # back to the global frame
    if P.shape[1:] != alive.shape:  # a single refraction: the positions get the wavelength axis too
        P = np.ascontiguousarray(np.broadcast_to(P, (3,) + alive.shape))
    z_last = plan[last - 1].z0
    return _State(torch.from_numpy(P), torch.from_numpy(D), torch.from_numpy(opl), torch.from_numpy(reason),
                  torch.from_numpy(alive), False, z_last)


def _park(P: Tensor, D: Tensor, opl: Tensor, alive: Tensor, z: Tensor | float) -> tuple[Tensor, Tensor, Tensor]:
    """Dropped rays on the axis at z, along +z, with no optical path."""
    x, y, zz = P.unbind(0)
    L, M, N = D.unbind(0)
    x, y, L, M, opl = (torch.where(alive, t, 0.0) for t in (x, y, L, M, opl))
    return (torch.stack((x, y, torch.where(alive, zz, z))), torch.stack((L, M, torch.where(alive, N, 1.0))), opl)


def _unpack(st: _State, system: RaySystem, nd: int) -> _Rays:
    P, D, opl = (st.P, st.D, st.opl) if st.parked else _park(st.P, st.D, st.opl, st.alive, st.z_last)
    x, y, z = P.unbind(0)
    L, M, N = D.unbind(0)
    return _Rays(x, y, z, L, M, N, opl, st.reason)


def _to_plane(rays: _Rays, z_plane: Tensor, n: Tensor) -> _Rays:
    """Transfer to the plane z = z_plane in a medium of index n; rays travelling backward fail."""
    x, y, z, L, M, N, opl, reason = rays
    fwd = N > 1e-12
    t = (z_plane - z) / torch.where(fwd, N, torch.ones_like(N))
    reason = torch.where((reason == 0) & ~fwd, torch.ones_like(reason), reason)
    alive = reason == 0
    zero = torch.zeros_like(x)
    return _Rays(
        torch.where(alive, x + t * L, zero), torch.where(alive, y + t * M, zero), z_plane + zero, L, M, N,
        torch.where(alive, opl + n * t, zero), reason,
    )


def _state_to_plane(st: _State, z_plane: Tensor, n: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`_to_plane` of a traced state: the same rays, the dropped ones parked on the plane,
    stacked (x, y, z, L, M, N, opl) ``[7, ...]``, and their reasons."""
    P, D, opl, reason, alive = st.P, st.D, st.opl, st.reason, st.alive
    N = D[2]
    fwd = N > 1e-12
    reason = torch.where(alive & ~fwd, 1, reason).to(reason.dtype)
    alive = alive & fwd
    t = torch.where(alive, (z_plane - P[2]) / torch.where(fwd, N, 1.0), 0.0)
    XY = torch.where(alive, torch.addcmul(P[:2], t, D[:2]), 0.0)
    Dp = torch.where(alive, D, _parked_direction(D))
    opl = torch.where(alive, torch.addcmul(opl, n, t), 0.0)
    S = torch.cat((XY, (z_plane + torch.zeros_like(t))[None], Dp, opl[None]))
    return S, reason


# ----------------------------------------------------------------------------- ray aiming
def _launch(
    ax: Tensor, ay: Tensor, ox: Tensor, oy: Tensor, par: ParaxialData, system: RaySystem, nd: int
) -> _Rays:
    """Object-space rays crossing the entrance-pupil plane at (ax, ay).

    Infinite object: direction ∝ (ox, oy, 1) (ox, oy the chief slopes), starting on the plane through
    the axial entrance-pupil point normal to the beam (a plane wavefront, OPL 0). Finite object:
    from the object point (ox, oy, −d) (OPL 0 there).
    """
    def v(t: Tensor) -> Tensor:
        return t.reshape(t.shape + (1,) * nd)

    zep = v(par.entrance_pupil_z)
    if par.infinite.dim() == 0 and bool(par.infinite):  # one lens at infinity: that branch alone
        norm = torch.rsqrt(torch.addcmul(torch.addcmul(torch.ones_like(ox), ox, ox), oy, oy))
        L, M, N = ox * norm, oy * norm, norm
        s = -torch.addcmul(ax * L, ay, M)
        x, y, z = torch.addcmul(ax, s, L), torch.addcmul(ay, s, M), torch.addcmul(zep, s, N)
        shape = torch.broadcast_shapes(x.shape, y.shape, z.shape, L.shape)
        P = torch.stack(torch.broadcast_tensors(x, y, z, L, M, N))
        zero = torch.zeros(shape, dtype=x.dtype, device=x.device)
        xs, ys, zs, Ls, Ms, Ns = P.expand((6,) + shape).unbind(0)
        return _Rays(xs, ys, zs, Ls, Ms, Ns, zero, torch.zeros(shape, dtype=torch.int8, device=x.device))
    inf = v(par.infinite)
    d = v(torch.where(par.infinite, torch.ones_like(system.object_distance), system.object_distance))
    # infinite: direction from slopes; finite: from the object point to the aim point
    dx = torch.where(inf, ox, ax - ox)
    dy = torch.where(inf, oy, ay - oy)
    dz = torch.where(inf, torch.ones_like(zep), zep + d)
    norm = torch.rsqrt(dx * dx + dy * dy + dz * dz)
    L, M, N = dx * norm, dy * norm, dz * norm
    # infinite: back-project (ax, ay, zep) onto the plane through (0, 0, zep) normal to the beam
    s = -(ax * L + ay * M)
    x = torch.where(inf, ax + s * L, ox)
    y = torch.where(inf, ay + s * M, oy)
    z = torch.where(inf, zep + s * N, -d + torch.zeros_like(ax))
    shape = torch.broadcast_shapes(x.shape, L.shape)
    zero = torch.zeros(shape, dtype=x.dtype, device=x.device)
    return _Rays(x + zero, y + zero, z + zero, L + zero, M + zero, N + zero, zero,
                 torch.zeros(shape, dtype=torch.int8, device=x.device))


def _aim_real(
    tx: Tensor, ty: Tensor, ox: Tensor, oy: Tensor, par: ParaxialData, system: RaySystem, index: Tensor,
    nd: int, iters: int = 12, exact_jacobian: bool = True, tol: float = 1e-13,
    start: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Entrance-pupil crossings (ax, ay) whose rays meet the stop surface at the targets (tx, ty).

    ``start``: the first guess (default the paraxial aim), e.g. a nearby lens's solution.

    ``exact_jacobian=False`` (weights not needed, no autograd) keeps the last forward-difference
    Jacobian instead of re-evaluating it by central differences at the solution.

    Newton's method from the paraxial aim (no autograd), with a forward-difference Jacobian at the
    start and Broyden's rank-1 updates after it; then one Newton step with autograd and the
    (central-difference) Jacobian held fixed, which gives the implicit-function gradient of the
    converged aim. ``tol``: the stop residual (× r_stop) at which the iteration stops. Returns
    (ax, ay, ok, |det ∂a/∂t|).
    """
    s = system.stop
    R = par.entrance_pupil_radius.reshape(par.entrance_pupil_radius.shape + (1,) * nd)
    h = 1e-7 * R.detach().clamp_min(1e-6)

    def stop_hit(ax: Tensor, ay: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r = trace_through(_launch(ax, ay, ox, oy, par, system, nd), system, index, 0, s + 1, clip=False, nd=nd)
        return r.x, r.y, r.reason == 0

    def stop_hits(*aims: tuple[Tensor, Tensor]) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Several aims in one partial trace (side by side along the ray dimension): a trace of
        small tensors costs its operations, not its rays."""
        shape = torch.broadcast_shapes(*(t.shape for a in aims for t in a))
        n = shape[-1]
        sx, sy, ok = stop_hit(torch.cat([a[0].expand(shape) for a in aims], -1),
                              torch.cat([a[1].expand(shape) for a in aims], -1))
        return list(zip(sx.split(n, -1), sy.split(n, -1), ok.split(n, -1), strict=True))

    with torch.no_grad():
        rs = par.stop_radius.reshape(par.stop_radius.shape + (1,) * nd).detach().abs()
        ax = tx.detach() * (R / rs).detach() + 0 * ox.detach()
        ay = ty.detach() * (R / rs).detach() + 0 * oy.detach()
        if start is not None:
            ax, ay = start[0] + 0 * ax, start[1] + 0 * ay
        tx0, ty0 = tx.detach(), ty.detach()
        fast = _numpy_stop_hit(system, par, index, ox, oy, nd)
        if fast is None:
            ax, ay, ok0, good, det_s, err = _broyden(torch, stop_hits, stop_hit, ax, ay, tx0, ty0, h, R, rs, iters, tol)
        else:  # the same iterates on numpy arrays (an unbatched system: h, R and r_stop are one value each)
            axn, ayn, txn, tyn = (t.detach().numpy() for t in (ax, ay, tx0, ty0))
            out = _broyden_numpy(fast, axn, ayn, txn, tyn, float(h), float(R), float(rs), iters, tol)
            ax, ay, ok0, good, det_s, err = (torch.from_numpy(np.ascontiguousarray(t)) for t in out)
    if not exact_jacobian and not torch.is_grad_enabled():
        conv = ok0 & good & (err < 1e-8 * rs.clamp_min(1e-6))
        return ax, ay, conv, torch.where(conv, 1.0 / det_s.abs(), torch.zeros_like(det_s))
    with torch.no_grad():
        # the Jacobian at the solution by central differences (its determinant weights the ray)
        hc = 1e-4 * h / 1e-7
        (xp, yp, okp), (xm, ym, okm), (xq, yq, okq), (xr, yr, okr) = stop_hits(
            (ax + hc, ay), (ax - hc, ay), (ax, ay + hc), (ax, ay - hc))
        j11, j21 = (xp - xm) / (2 * hc), (yp - ym) / (2 * hc)
        j12, j22 = (xq - xr) / (2 * hc), (yq - yr) / (2 * hc)
        det = j11 * j22 - j12 * j21
        conv = ok0 & okp & okm & okq & okr & (det.abs() > 1e-12) & (err < 1e-8 * rs.clamp_min(1e-6))
        det_s = torch.where(conv, det, torch.ones_like(det))
        J = (j11, j12, j21, j22, det_s)
    if torch.is_grad_enabled():
        sx, sy, _ = stop_hit(ax, ay)
        j11, j12, j21, j22, det_s = J
        rx, ry = sx - tx, sy - ty
        ax = ax - torch.where(conv, (j22 * rx - j12 * ry) / det_s, torch.zeros_like(rx))
        ay = ay - torch.where(conv, (-j21 * rx + j11 * ry) / det_s, torch.zeros_like(ry))
    jac = torch.where(conv, 1.0 / det_s.abs(), torch.zeros_like(det_s))
    return ax, ay, conv, jac


def _broyden(xp: Any, stop_hits: Any, stop_hit: Any, ax: Any, ay: Any, tx0: Any, ty0: Any, h: Any, R: Any, rs: Any,
             iters: int, tol: float) -> tuple[Any, ...]:
    """:func:`_aim_real`'s iteration (no autograd) on arrays of the module ``xp`` (torch; numpy with
    :func:`_split_hits` is the tests' reference of :func:`_broyden_numpy`, which the numpy aims run):
    Newton with a forward-difference Jacobian at the start, then
    Broyden's rank-1 updates (one partial trace per iteration instead of three). Returns
    (ax, ay, ok, good, det, err): the aim, its rays' arrival, where the Jacobian is usable, its
    determinant (1 elsewhere) and the stop residual."""
    (sx, sy, ok0), (sx1, sy1, ok1), (sx2, sy2, ok2) = stop_hits((ax, ay), (ax + h, ay), (ax, ay + h))
    j11, j21 = (sx1 - sx) / h, (sy1 - sy) / h
    j12, j22 = (sx2 - sx) / h, (sy2 - sy) / h
    alive = ok0 & ok1 & ok2
    rx, ry = sx - tx0, sy - ty0
    for _ in range(iters):
        det = j11 * j22 - j12 * j21
        good = alive & ok0 & (xp.abs(det) > 1e-12)
        det_s = xp.where(good, det, xp.ones_like(det))
        dax = xp.where(good, -(j22 * rx - j12 * ry) / det_s, xp.zeros_like(rx))
        day = xp.where(good, -(-j21 * rx + j11 * ry) / det_s, xp.zeros_like(ry))
        ax, ay = ax + dax, ay + day
        sx, sy, ok0 = stop_hit(ax, ay)
        nrx, nry = sx - tx0, sy - ty0
        # J ← J + ((Δr − J Δa) Δaᵀ) / (Δaᵀ Δa)
        den = dax * dax + day * day
        upd = good & (den > (1e-9 * R) ** 2)  # tiny steps carry only rounding: keep J
        den_s = xp.where(upd, den, xp.ones_like(den))
        ex = xp.where(upd, (nrx - rx) - (j11 * dax + j12 * day), xp.zeros_like(rx)) / den_s
        ey = xp.where(upd, (nry - ry) - (j21 * dax + j22 * day), xp.zeros_like(ry)) / den_s
        j11, j12, j21, j22 = j11 + ex * dax, j12 + ex * day, j21 + ey * dax, j22 + ey * day
        rx, ry = nrx, nry
        both = ok0 & alive
        if bool((xp.maximum(xp.abs(dax), xp.abs(day)) < 1e-14 * R).all()) or bool(
                (xp.maximum(xp.abs(rx), xp.abs(ry))[both] < (tol * xp.broadcast_to(rs, rx.shape))[both]).all()):
            break
    det = j11 * j22 - j12 * j21
    good = alive & ok0 & (xp.abs(det) > 1e-12)
    det_s = xp.where(good, det, xp.ones_like(det))
    return ax, ay, ok0, good, det_s, xp.maximum(xp.abs(rx), xp.abs(ry))


#: Above this many pupil rays per field point, real aiming Newton-aims a control set and maps the rest.
FAST_AIM_MIN_RAYS = 256


def _aim_key(system: RaySystem, index: Tensor, ox: Tensor, oy: Tensor, nd: int) -> tuple | None:
    """The value key of a control-set aim (None while any input carries a gradient). The front
    group's bytes are kept per system; only the field points are read per call."""
    s = system.stop
    whole = (system.curvature, system.conic, system.aspheric, system.thickness, index, system.object_distance,
             system.entrance_pupil_radius)

    def front() -> tuple:
        # the front group's slices cut on numpy views (the same C-order bytes as the tensors' slices)
        c, k, a, t, n, d, r = (x.detach().cpu().numpy() for x in whole)
        parts = (c[..., : s + 1], k[..., : s + 1], a[..., : s + 1, :], t[..., : s + 1], n[..., : s + 2], d, r)
        return tuple((x.shape, x.tobytes()) for x in parts)

    # a slice carries a gradient where its tensor does: the whole tensors are tested, none is sliced
    if records_graph(ox, oy, *whole):
        return None
    lens_key = (_memo(system, ("aim_key", index is system.index), front) if index is system.index
                or index is system.primary_index else front())
    return (s, nd) + lens_key + tuple((tuple(t.shape), t.detach().cpu().numpy().tobytes()) for t in (ox, oy))


def _warm_start(system: RaySystem, par: ParaxialData, shape: torch.Size, ox: Tensor,
                oy: Tensor, tag: tuple | None = None) -> tuple[Tensor, Tensor] | None:
    """A first guess for a control-set aim ``shape = [n, W, n_control]`` (issue 21: first builds;
    issue 23: a kernel at a new field point): for each field point, the kept aim of the field
    point nearest in field radius, of a lens with the same layout whose front group is within 5 %
    (curvatures and thicknesses), rotated to the point's azimuth (a rotationally symmetric lens's
    aim turns with the field: a(c; R f) = R a(R⁻¹ c; f)) and scaled by the ratio of the entrance
    pupils, so that Newton starts next to the solution instead of at the paraxial aim. Tensors on
    the kept maps' device (:func:`_warm_start_numpy` gives the numpy arrays)."""
    out = _warm_start_numpy(system, par, shape, ox, oy, tag)
    if out is None:
        return None
    return torch.from_numpy(out[0]).to(out[2]), torch.from_numpy(out[1]).to(out[2])


class _PupilEntry(NamedTuple):
    """A validated pupil with the chief ray in front (``PX``, ``PY`` ``[R+1]``) and its weights."""

    px: Tensor
    py: Tensor
    pw: Tensor
    PX: Tensor
    PY: Tensor
    versions: tuple[int, ...]
    monomials: dict  # degree -> (V, V_u, V_v) of PX, PY, filled on first use


_PUPILS: dict[tuple, _PupilEntry] = {}
_PUPILS_MAX = 32


def _pupil_entry(px: Tensor, py: Tensor, pw: Tensor, validate: Any) -> _PupilEntry:
    """The pupil entry of (px, py, pw), kept by the tensors' identity and versions (so a pupil that
    is traced again is validated once and its monomials built once); ``validate()`` checks it."""
    if px.requires_grad or py.requires_grad or pw.requires_grad:
        validate()
        return _new_pupil_entry(px, py, pw)
    key = (id(px), id(py), id(pw))
    ver = (px._version, py._version, pw._version)
    hit = _PUPILS.get(key)
    if hit is not None and hit.px is px and hit.py is py and hit.pw is pw and hit.versions == ver:
        return hit
    validate()
    out = _new_pupil_entry(px, py, pw)
    while len(_PUPILS) >= _PUPILS_MAX:
        _PUPILS.pop(next(iter(_PUPILS)))
    _PUPILS[key] = out
    return out


def _new_pupil_entry(px: Tensor, py: Tensor, pw: Tensor) -> _PupilEntry:
    zero = torch.zeros(1, dtype=torch.float64, device=px.device)
    return _PupilEntry(px, py, pw, torch.cat((zero, px)), torch.cat((zero, py)),
                       (px._version, py._version, pw._version), {})


def _pupil_monomials(entry: _PupilEntry | None, PX: Tensor, PY: Tensor) -> Tensor:
    """The aiming map's monomials and their u, v derivatives at the pupil points, stacked ``[3R, T]``
    (:func:`_pupil_monomials_numpy` for CPU float64 points without a gradient: the same values)."""
    hit = None if entry is None else entry.monomials.get(_MAP_DEGREE)
    if hit is None:
        if (PX.device.type == "cpu" and PX.dtype == PY.dtype == torch.float64 and PX.shape == PY.shape
                and PX.dim() == 1 and not records_graph(PX, PY)):
            hit = _pupil_monomials_numpy(PX, PY)
        else:
            hit = torch.cat(_monomials(PX, PY, _MAP_DEGREE), 0)
        if entry is not None:
            entry.monomials[_MAP_DEGREE] = hit
    return hit


def _numpy_aim_ok(coef: Tensor, Vcat: Tensor) -> bool:
    """Whether the fitted map may be evaluated on numpy arrays (CPU float64; the caller has no gradient)."""
    return coef.device.type == "cpu" and coef.dtype == Vcat.dtype == torch.float64


def _aim_real_mapped(
    PX: Tensor, PY: Tensor, ox: Tensor, oy: Tensor, par: ParaxialData, system: RaySystem, index: Tensor, nd: int,
    refine: bool = True, pupil: _PupilEntry | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """Real aiming for a dense pupil: Newton-aim a control set (chief + 4 rings × 12), fit the map
    stop → entrance pupil by a degree-5 polynomial per field point and wavelength, evaluate it at all
    pupil points and refine with Newton steps that use the fitted map's Jacobian (one partial trace
    each) until the stop residual is below 1e-8·r_stop. Weights |det ∂a/∂t| from the fitted map
    (relative accuracy ~ the fit's, 1e-6 on smooth pupils). Returns None if a control ray fails
    (the caller then aims every ray exactly)."""
    s = system.stop
    rs = par.stop_radius.abs().reshape(par.stop_radius.shape + (1,) * nd)
    cu, cv, pinv = _control_set()
    with torch.no_grad():
        key = _aim_key(system, index, ox, oy, nd)
        hit = _AIM_MAPS.get(key) if key is not None else None
        if hit is None:
            # 1e-10·r_stop: four orders below the degree-5 fit's own error (≈1e-5·r_stop)
            shape = torch.broadcast_shapes(ox.shape[:-1], index.shape[:-1]) + (cu.numel(),)
            tag = _warm_tag(system, par, ox, oy)  # once: the warm start reads it and the kept map holds it
            coefs = _control_aim_numpy(system, par, index, ox, oy, nd, shape, key is not None, tag)
            if coefs is None:
                start = _warm_start(system, par, shape, ox, oy, tag) if key is not None else None
                cax, cay, cok, _ = _aim_real(rs * cu, rs * cv, ox.detach(), oy.detach(), par, system, index, nd,
                                             exact_jacobian=False, tol=1e-10, start=start)
                if start is not None and not bool(cok.all()):  # a poor guess: from the paraxial aim
                    cax, cay, cok, _ = _aim_real(rs * cu, rs * cv, ox.detach(), oy.detach(), par, system, index,
                                                 nd, exact_jacobian=False, tol=1e-10)
                if not bool(cok.all()):
                    return None
                coefs = (cax @ pinv.T, cay @ pinv.T)  # [..., T]
            elif not coefs:  # a control ray cannot be aimed
                return None
            hit = (coefs[0], coefs[1], tag)
            if key is not None:
                while len(_AIM_MAPS) >= _AIM_MAPS_MAX:
                    _AIM_MAPS.pop(next(iter(_AIM_MAPS)))
                _AIM_MAPS[key] = hit
        coef_x, coef_y, _ = hit
        # the map and its two derivatives at every pupil point, one product for x and one for y
        Vcat = _pupil_monomials(pupil, PX, PY)
        nr = PX.numel()
        if not refine and _numpy_aim_ok(coef_x, Vcat):
            return _fitted_aim_numpy(coef_x.numpy(), coef_y.numpy(), Vcat.numpy(), nr)
        out_x, out_y = coef_x @ Vcat.T, coef_y @ Vcat.T  # [..., 3R]
        ax, axu, axv = out_x[..., :nr], out_x[..., nr:2 * nr], out_x[..., 2 * nr:]
        ay, ayu, ayv = out_y[..., :nr], out_y[..., nr:2 * nr], out_y[..., 2 * nr:]
        det = axu * ayv - axv * ayu
        good = det.abs() > 1e-12
        det_s = torch.where(good, det, torch.ones_like(det))
        if not refine:  # the fit alone (≈1e-5·r_stop on the presets); the caller checks it at the stop
            return ax, ay, good, torch.where(good, det_s.abs(), 0.0)
    tx, ty = rs * PX, rs * PY

    def stop_hit(ax: Tensor, ay: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r = trace_through(_launch(ax, ay, ox, oy, par, system, nd), system, index, 0, s + 1, clip=False, nd=nd)
        return r.x, r.y, r.reason == 0

    def step(ax: Tensor, ay: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        sx, sy, ok = stop_hit(ax, ay)
        rx, ry = (sx - tx) / rs, (sy - ty) / rs  # residual in normalised stop units
        dax = torch.where(ok & good, axu * rx + axv * ry, torch.zeros_like(rx))
        day = torch.where(ok & good, ayu * rx + ayv * ry, torch.zeros_like(ry))
        return ax - dax, ay - day, ok, torch.maximum(rx.abs(), ry.abs())

    with torch.no_grad():
        # corrections until the residual is below 1e-8·r_stop or predicted to be, then one last (below);
        # the caller's full trace measures the residual at the stop (trace_rays drops rays left above it)
        last, prev = None, None
        for _ in range(8):
            ax_new, ay_new, ok, err = step(ax, ay)  # err: the residual at (ax, ay), before the step
            e = float(err[ok].max()) if bool(ok.any()) else 0.0
            if e < 1e-8:
                last = (ax_new, ay_new)  # the last correction, already computed
                break
            ax, ay = ax_new, ay_new
            # the contraction seen so far predicts e²/prev after this correction (the fitted Jacobian's
            # error sets it: ~1e-4 on smooth pupils, ~0.15 on the opened double Gauss's rim); the last
            # correction below takes that far under 1e-8
            if prev is not None and e * e / prev < 1e-8:
                break
            prev = e
        conv = ok & good
    # the last correction in both grad modes, so that torch.no_grad() keeps the same rays and kernels
    # (it once skipped it, and a fixed two corrections left 1e-7·r_stop on the opened double Gauss's rim:
    # 10 % of its rim rays dropped as not aimed under no_grad, and some in grad mode too)
    if torch.is_grad_enabled():
        # with autograd (Jacobian from the fit, held fixed): the implicit-function gradient to the
        # fit's accuracy; exact gradients need the per-ray path (fewer rays, or the plain trace)
        ax, ay, _, _ = step(ax.detach(), ay.detach())
    elif last is not None:
        ax, ay = last
    else:
        ax, ay, _, _ = step(ax, ay)
    jac = torch.where(conv, det_s.abs(), torch.zeros_like(det_s))
    return ax, ay, conv, jac


# ----------------------------------------------------------------------------- public trace
class RayTrace(NamedTuple):
    """Result of :func:`trace_rays`; shapes ``[*batch, W, R]`` unless stated (batch = lens ⊗ field).

    x, y : sensor-plane arrival points (mm; 0 for dropped rays).
    valid : bool, the ray arrived.
    weight : pupil weight × aiming Jacobian × validity, normalised to sum 1 over the arrived rays
        of each (batch, wavelength) (all 0 when none arrived).
    L, M, N : image-space direction cosines.
    opd : optical path difference (mm) on the exit-pupil reference sphere,
        W = OPL(chief → sphere) − OPL(ray → sphere): positive where the wavefront is ahead of the
        sphere (Welford's sign), so the transverse aberration is ε = −(R_ref/n′) ∂W/∂ξ.
        The sphere is centred on the real chief ray's sensor point (per wavelength) and passes
        through the real chief ray's crossing of the paraxial exit-pupil plane.
    sphere_x, sphere_y, sphere_z : where each ray meets the reference sphere (mm).
    pupil_l, pupil_m : direction cosines of the unit vector from the sphere point to the sphere's
        centre (the reference direction of each pupil sample; the coordinates a Debye
        diffraction integral uses, relative to the chief ray's: subtract ``chief_l, chief_m``).
    pupil_x, pupil_y : ``[R]`` normalised pupil coordinates of the rays.
    chief_x, chief_y : ``[*batch, W]`` real chief ray on the sensor; chief_valid ``[*batch, W]``;
    chief_l, chief_m : ``[*batch, W]`` its image-space direction cosines.
    reference_radius : ``[*batch, W]`` signed radius (negative: sphere centre after the pupil, the
        usual case).
    paraxial_x, paraxial_y : ``[*batch]`` the paraxial chief ray's point on the sensor.
    lost : ``[*batch, W]`` fraction of the pupil weight dropped.
    reason : int8 ``[*batch, W, R]`` (see :data:`REASONS`).
    image_index : ``[*batch, W]`` index of image space; wavelengths, wavelength_weights ``[W]``.
    """

    x: Tensor
    y: Tensor
    valid: Tensor
    weight: Tensor
    L: Tensor
    M: Tensor
    N: Tensor
    opd: Tensor
    sphere_x: Tensor
    sphere_y: Tensor
    sphere_z: Tensor
    pupil_l: Tensor
    pupil_m: Tensor
    pupil_x: Tensor
    pupil_y: Tensor
    chief_x: Tensor
    chief_y: Tensor
    chief_valid: Tensor
    chief_l: Tensor
    chief_m: Tensor
    reference_radius: Tensor
    paraxial_x: Tensor
    paraxial_y: Tensor
    lost: Tensor
    reason: Tensor
    image_index: Tensor
    wavelengths: Tensor
    wavelength_weights: Tensor

    def lost_counts(self) -> dict[str, int]:
        """How many rays were dropped, by reason (all batch entries together)."""
        return {REASONS[k]: int((self.reason == k).sum()) for k in (1, 2, 3, 4)}


def pupil_grid(n_radial: int, n_angular: int) -> tuple[Tensor, Tensor, Tensor]:
    """Normalised pupil nodes ``(px, py, weight)`` ``[n_radial·n_angular]``: Gauss–Legendre rings in r
    (weight r dr), equally spaced angles offset by half a step, odd rings staggered by half a step
    (the quadrature of :func:`svblur.optics.trace.pupil_quadrature`, mirror- and transpose-symmetric
    when ``n_angular`` is a multiple of 4)."""
    nr = check_positive_int("n_radial", n_radial)
    na = check_positive_int("n_angular", n_angular)
    xi, wi = gauss_legendre(nr)
    r = torch.as_tensor((xi + 1.0) / 2.0, dtype=torch.float64)
    w = torch.as_tensor(wi, dtype=torch.float64) * r
    w = w / w.sum()
    k = torch.arange(na, dtype=torch.float64)[None, :] + 0.5 + 0.5 * (torch.arange(nr)[:, None] % 2).to(torch.float64)
    phi = k * (2.0 * math.pi / na)
    return ((r[:, None] * torch.cos(phi)).reshape(-1), (r[:, None] * torch.sin(phi)).reshape(-1),
            (w[:, None] / na).expand(nr, na).reshape(-1))


def ray_system(lens: object, wavelengths: object | None = None) -> RaySystem:
    """A :class:`RaySystem` from a :class:`svblur.Prescription` (or return a RaySystem as is).

    ``wavelengths`` (mm) overrides the prescription's spectrum (equal weights unless a RaySystem
    is given). The primary wavelength of a prescription is its ``wavelength``.

    Raises
    ------
    TypeError
        ``lens`` is neither.
    """
    if isinstance(lens, RaySystem):
        if wavelengths is None:
            return lens
        raise ValueError("wavelengths= cannot re-evaluate the indices of a RaySystem; build it with them")
    if not hasattr(lens, "tensors") or not hasattr(lens, "paraxial"):
        raise TypeError(f"lens must be a svblur.Prescription or a RaySystem, got {type(lens).__name__}")
    p: Any = lens
    # a Prescription is immutable: its RaySystem (glass indices, pupil) is built once per spectrum
    # and kept in its cache unless a value carries a gradient (a fresh graph per call then)
    cache = p.__dict__.get("_cache")
    key = None
    if isinstance(cache, dict) and not _needs_grad(p):
        wl = wavelengths if wavelengths is None or isinstance(wavelengths, Tensor) else real_values(
            "wavelengths", wavelengths)
        key = ("ray_system", None if wl is None else tuple(as_float64("wavelengths", wl).reshape(-1).tolist()))
        hit = cache.get(key)
        if hit is not None:
            return hit
    out = _build_ray_system(p, wavelengths)
    if key is not None:
        cache[key] = out
    return out


def _build_ray_system(p: Any, wavelengths: object | None) -> RaySystem:
    if wavelengths is None:
        lam = getattr(p, "wavelengths", None)
        ww = getattr(p, "wavelength_weights", None)
        if lam is None:
            lam, ww = (p.wavelength,), None
    else:
        wl = wavelengths if isinstance(wavelengths, Tensor) else torch.as_tensor(wavelengths, dtype=torch.float64)
        lam = as_float64("wavelengths", wl).reshape(-1).tolist()
        ww = None
    lam_t = torch.as_tensor(tuple(float(v) for v in lam), dtype=torch.float64)
    ww_t = (torch.full_like(lam_t, 1.0) if ww is None
            else torch.as_tensor(tuple(float(v) for v in ww), dtype=torch.float64))
    # the prescription's own spectrum: its kept tensors (the glass indices evaluated once, at its build)
    own = wavelengths is None and getattr(p, "wavelengths", None) is not None and tuple(lam) == tuple(p.wavelengths)
    st = p.tensors() if own else p.tensors(lam_t)
    ip = getattr(st, "ideal_power", None)
    ideal = None if ip is None else ip.reshape(-1, ip.shape[-1])[0]  # one value per surface: not batched
    odd = getattr(st, "odd_aspheric", None)
    # the primary wavelength's indices: a row of those already evaluated when it is one of the
    # wavelengths (the usual case: a second evaluation of the glasses is ~140 tensor operations)
    k = next((i for i, v in enumerate(lam_t.tolist()) if v == float(p.wavelength)), None)
    prim_index = (st.index[..., k, :] if k is not None
                  else p.tensors(torch.as_tensor((float(p.wavelength),), dtype=torch.float64)).index[..., 0, :])
    epr = _entrance_pupil_radius(p, st, prim_index)
    return RaySystem(
        st.curvature, st.conic, st.aspheric, st.thickness, st.semi_diameter, st.index, prim_index,
        int(st.stop), torch.as_tensor(st.object_distance, dtype=torch.float64), epr, lam_t, ww_t / ww_t.sum(),
        ideal, odd,
    )


def _entrance_pupil_radius(p: Any, tensors: Any, primary_index: Tensor | None = None) -> Tensor:
    """R_ep of a prescription at its primary wavelength, from its own paraxial data (which reads
    the entrance-pupil diameter, F-number or stop semi-diameter it was given), over the batch of
    its ``tensors``. With the primary wavelength's indices, an unbatched prescription without
    gradients takes it on Python floats (:func:`_entrance_pupil_radius_floats`)."""
    r: Any = None if primary_index is None else _entrance_pupil_radius_floats(p, tensors, primary_index)
    if r is None:
        r = p.paraxial().entrance_pupil.radius
    return torch.as_tensor(r, dtype=torch.float64).expand(tensors.curvature.shape[:-1])


def _plain_float(v: Any) -> float | None:
    """A number or a 0-d CPU tensor without a gradient as a float, else None."""
    if isinstance(v, Tensor):
        return float(v) if v.dim() == 0 and not v.requires_grad and v.device.type == "cpu" else None
    return None if v is None or isinstance(v, bool) else float(v)


def _entrance_pupil_radius_floats(p: Any, tensors: Any, primary_index: Tensor) -> float | None:
    """:func:`svblur.lenses.paraxial.paraxial_data`'s entrance-pupil radius on Python floats, the same
    arithmetic in the same order (:func:`svblur.lenses.paraxial.ynu_trace` on floats), for an
    unbatched, rotationally symmetric prescription on the CPU without gradients (issue 23: a new
    lens's first kernel pays a y–nu trace of a few µs instead of the full paraxial data, ~200 tensor
    operations). None (the caller then takes ``p.paraxial()``, which raises what it raises) where the
    lens is not such a one or is near any case ``paraxial_data`` refuses: afocal, an entrance pupil
    at infinity or in the object plane, an image at infinity, a zero chief-ray image height with a
    ``field_height``, a non-positive F-number radius."""
    if not getattr(p, "rotationally_symmetric", False) or len(getattr(p, "batch_shape", (0,))) != 0:
        return None
    parts = (tensors.curvature, tensors.thickness, primary_index, tensors.object_distance)
    if any(t.requires_grad or t.device.type != "cpu" or t.dtype != torch.float64 for t in parts):
        return None
    ip = getattr(tensors, "ideal_power", None)
    if ip is not None and (ip.requires_grad or ip.dim() != 1):
        return None
    epd, fno = p.entrance_pupil_diameter, p.f_number
    sd = p.surfaces[p.stop_index].semi_diameter
    epd_f, fno_f, sd_f = _plain_float(epd), _plain_float(fno), _plain_float(sd)
    if (epd is not None and epd_f is None) or (fno is not None and fno_f is None) or (sd is not None and sd_f is None):
        return None
    fh = getattr(p, "field_height", None)
    c, t, n = tensors.curvature.tolist(), tensors.thickness.tolist(), primary_index.tolist()
    pw = None if ip is None else ip.tolist()
    head, stop = t[:-1], int(p.stop_index)
    ya_s, _ = _ynu(1.0, 0.0, c, head, n, upto=stop, power=pw)
    yb_s, _ = _ynu(0.0, n[0] * 1.0, c, head, n, upto=stop, power=pw)
    ya_k, nua = _ynu(1.0, 0.0, c, head, n, power=pw)
    yb_k, nub = _ynu(0.0, n[0] * 1.0, c, head, n, power=pw)
    nk = n[-1]
    ua_k, ub_k = nua / nk, nub / nk
    tiny = 1e-12
    if abs(ua_k) < tiny or abs(ya_s) < tiny:  # afocal, or the entrance pupil at infinity
        return None
    if epd_f is not None:
        R = epd_f / 2.0 * 1.0
    elif fno_f is not None:
        efl = 1.0 / (-nk * ua_k)
        R = efl / (2.0 * fno_f)
        if not R > 0:
            return None
    elif sd_f is not None:
        R = sd_f / abs(ya_s)
    else:
        return None
    d = float(tensors.object_distance)
    z_ep = yb_s / ya_s
    at_inf = math.isinf(d)
    if not at_inf and abs(z_ep + d) < tiny * max(1.0, abs(d)):
        return None
    m_u0 = 0.0 if at_inf else R / (z_ep + d)
    m_y1 = R if at_inf else m_u0 * d
    um_k = m_y1 * ua_k + m_u0 * ub_k
    if abs(um_k) < tiny * max(1.0, abs(R)):  # the image at infinity
        return None
    if fh is not None:
        image_distance = -(m_y1 * ya_k + m_u0 * yb_k) / um_k
        h_unit = (-z_ep * ya_k + yb_k) + (-z_ep * ua_k + ub_k) * image_distance
        if not math.isfinite(h_unit) or abs(h_unit) < tiny:
            return None
    return R if math.isfinite(R) else None


def field_from_angle(lens: object, angle_deg: object, azimuth_deg: object = 90.0) -> tuple[Tensor, Tensor]:
    """Ideal image point ``(x, y)`` (mm) of the object point seen at field angle θ (degrees) from the
    entrance pupil, at azimuth φ (default 90°: along +y).

    Object at infinity: ``g·tan θ·(cos φ, sin φ)`` with g the paraxial image height per unit slope
    (efl in air). Finite object: the object point at height −(d + z_ep)·tan θ (its chief ray has
    slope tan θ), times the paraxial magnification. Raises ValueError for |θ| ≥ 90°."""
    sysm = ray_system(lens)
    par = system_paraxial(sysm)
    th = as_float64("angle_deg", angle_deg)
    if bool((th.abs() >= 90).any()):
        raise ValueError(f"angle_deg must lie in (-90, 90), got {th}")
    ph = torch.deg2rad(as_float64("azimuth_deg", azimuth_deg))
    d = torch.where(par.infinite, torch.ones_like(sysm.object_distance), sysm.object_distance)
    # the chief ray's object-space slope is tan θ in both cases: a finite object point sits at height
    # −(d + z_ep)·tan θ, so a positive angle gives a positive ideal image height either way
    lever = torch.where(par.infinite, torch.ones_like(d), -(d + par.entrance_pupil_z))
    h = par.image_height_factor * lever * torch.tan(torch.deg2rad(th))
    return h * torch.cos(ph), h * torch.sin(ph)


def field_from_object_height(lens: object, x_obj: object, y_obj: object) -> tuple[Tensor, Tensor]:
    """Ideal image point ``m·(x_obj, y_obj)`` of an object point at the object distance (m the
    paraxial magnification). Raises ValueError for an object at infinity."""
    par = system_paraxial(ray_system(lens))
    if bool(par.infinite.any()):
        raise ValueError("field_from_object_height needs a finite object distance; use field_from_angle")
    m = par.image_height_factor
    return m * as_float64("x_obj", x_obj), m * as_float64("y_obj", y_obj)


def _field_to_object(
    x: Tensor, y: Tensor, par: ParaxialData, system: RaySystem, plane: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Object coordinates (chief slopes or object point) of ideal image points, and the paraxial sensor point."""
    ratio = (system.image_z - par.exit_pupil_z) / (par.gaussian_image_z - par.exit_pupil_z)
    if plane == "sensor":
        x, y = x / ratio, y / ratio
    g = par.image_height_factor
    return x / g, y / g, ratio * x, ratio * y


def trace_rays(
    lens: object,
    x: object = 0.0,
    y: object = 0.0,
    *,
    ray_aiming: str = "real",
    plane: str = "focused",
    pupil: tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor] | None = None,
    n_radial: int = 12,
    n_angular: int = 24,
    wavelengths: object | None = None,
    clip: bool = True,
    aim_tolerance: float = 1e-8,
    reference_sphere: bool = True,
) -> RayTrace:
    """Trace a pupil full of exact real rays from field points to the sensor.

    Parameters
    ----------
    lens : Prescription or RaySystem
    x, y : float or Tensor
        Field points named by their ideal image point (mm; see the module notes); broadcast with
        the lens batch.
    ray_aiming : {"real", "paraxial"}
        ``"real"`` (default): rays aimed through the real stop (Newton-iterated); ``"paraxial"``:
        through the paraxial entrance pupil (Zemax with ray aiming off).
    plane : {"focused", "sensor"}
        ``(x, y)`` on the Gaussian image plane, or the paraxial chief ray's sensor point.
    pupil : (px, py) or (px, py, weight), optional
        Normalised pupil coordinates ``[R]`` (unit disc); default :func:`pupil_grid`
        (n_radial × n_angular, Gauss–Legendre in r).
    wavelengths : optional
        Wavelengths (mm) overriding the prescription's spectrum.
    clip : bool
        Apply the semi-diameters (vignetting). False traces the unclipped beam.
    aim_tolerance : float
        Real aiming: a ray more than ``aim_tolerance·r_stop`` off its stop target is dropped
        (reason 4). At 1e-6 and above, dense pupils take the fitted aiming map without Newton
        refinement (kernels use 1e-4); if any ray then misses, the trace is redone refined.
    reference_sphere : bool
        False: spots only. The reference sphere and the OPD are not computed (``opd``, ``sphere_*``,
        ``pupil_l``, ``pupil_m``, ``reference_radius`` and the rays' ``L, M, N`` are zeros); the
        spots, weights, chief ray and losses are those of the full trace (what real-ray kernels
        need, at a third fewer tensor operations).

    Returns
    -------
    RayTrace
        Spots, validity, weights, image-space directions, OPD on the exit-pupil reference sphere
        (Welford's sign; see :class:`RayTrace`), the real chief ray, lost fraction and reasons.

    Raises
    ------
    TypeError, ValueError
        Bad lens, a field point that does not broadcast, an unknown ``ray_aiming`` or ``plane``,
        pupil points outside the unit disc.

    Notes
    -----
    OPD: with the image-space ray P + tD, the reference sphere |Q − I| = |E − I| (I the real chief
    ray's sensor point, E its crossing of the paraxial exit-pupil plane) is met at
    t = −b + σ√(b² − q), b = (P − I)·D, q = |P − I|² − R², σ the side of the pupil (Welford §5.3);
    W = OPL_chief(E) − (OPL(P) + n′t).
    """
    check_choice("ray_aiming", ray_aiming, RAY_AIMINGS)
    check_choice("plane", plane, ("focused", "sensor"))
    aim_tolerance = require_finite_float("aim_tolerance", aim_tolerance, positive=True)
    system = ray_system(lens, wavelengths)
    par = system_paraxial(system)
    xt, yt = finite_float64("x", x), finite_float64("y", y)  # a point at infinity has no ray
    try:
        batch = broadcast_shapes(system.batch_shape, xt.shape, yt.shape)
    except RuntimeError as err:
        raise ValueError(f"x {tuple(xt.shape)}, y {tuple(yt.shape)} and the lens batch "
                         f"{tuple(system.batch_shape)} must broadcast") from err
    entry = None
    if pupil is None:
        px, py, pw = pupil_grid(n_radial, n_angular)
    elif len(pupil) == 3 and all(isinstance(t, Tensor) and t.dtype == torch.float64 and t.dim() == 1
                                 for t in pupil):
        px, py, pw = pupil
        entry = _pupil_entry(px, py, pw, lambda: _check_pupil(px, py, pw))
    else:
        px, py = as_float64("pupil[0]", pupil[0]).reshape(-1), as_float64("pupil[1]", pupil[1]).reshape(-1)
        pw = (torch.full_like(px, 1.0 / px.numel()) if len(pupil) == 2
              else as_float64("pupil[2]", pupil[2]).reshape(-1))
        _check_pupil(px, py, pw)
    # chief ray first, then the pupil
    if entry is not None:
        PX, PY = entry.PX, entry.PY
    else:
        PX = torch.cat((torch.zeros(1, dtype=torch.float64), px))
        PY = torch.cat((torch.zeros(1, dtype=torch.float64), py))
    ox, oy, parx, pary = _field_to_object(xt, yt, par, system, plane)

    def v(t: Tensor) -> Tensor:  # [*b or batch] -> [..., 1(W), 1(R)]
        return t.reshape(t.shape + (1, 1))

    index = system.index
    nd = 2
    OX, OY = v(ox), v(oy)
    rs = v(par.stop_radius.abs())
    grad_on = torch.is_grad_enabled()
    wants_grad = grad_on and any(isinstance(t, Tensor) and t.requires_grad for t in (*system, xt, yt))
    refine = aim_tolerance < 1e-6 or wants_grad  # the implicit-function gradient needs the Newton step

    def refined() -> RayTrace:  # a fitted-map ray missed its stop target: the trace again, Newton-refined
        return trace_rays(lens, x, y, ray_aiming=ray_aiming, plane=plane, pupil=pupil, n_radial=n_radial,
                          n_angular=n_angular, wavelengths=wavelengths, clip=clip, aim_tolerance=1e-8,
                          reference_sphere=reference_sphere)

    if ray_aiming == "paraxial":
        ax, ay = v(par.entrance_pupil_radius) * PX, v(par.entrance_pupil_radius) * PY
        aim_ok = torch.ones((), dtype=torch.bool)
        jac = torch.ones((), dtype=torch.float64)
    else:
        mapped = None
        if PX.numel() > FAST_AIM_MIN_RAYS:
            mapped = _aim_real_mapped(PX, PY, OX, OY, par, system, index, nd, refine=refine, pupil=entry)
        if mapped is None:
            # one pupil ray: its weight normalises to 1 whatever the Jacobian (two or more: weighed by
            # the central-difference Jacobian in both grad modes)
            mapped = _aim_real(rs * PX, rs * PY, OX, OY, par, system, index, nd, exact_jacobian=PX.numel() > 1)
        ax, ay, aim_ok, jac = mapped
    shape = batch + (system.wavelengths.numel(), PX.numel())
    n_img = index[..., -1].unsqueeze(-1)  # [*b, W, 1]
    # the numpy path only where no gradient is wanted (the lens, the field points or the pupil)
    no_grad = not (wants_grad or (grad_on and (px.requires_grad or py.requires_grad)))
    beam = _numpy_beam(system, par, index, OX, OY, nd, system.n_surfaces) if no_grad else None
    if beam is not None:  # the same trace on numpy arrays (a few µs per operation less)
        S_np, D_np, reason_np, missed = _numpy_trace(beam, system, ax, ay, aim_ok, shape, clip,
                                                     (rs, PX, PY) if ray_aiming == "real" else None,
                                                     aim_tolerance, n_img if reference_sphere else None)
        if missed and not refine and PX.numel() > FAST_AIM_MIN_RAYS:
            return refined()
        if reference_sphere:
            return _assemble_numpy(S_np, reason_np, par, system, PX, PY, pw, jac, n_img, parx, pary, shape)
        return _assemble_spots_numpy(S_np, D_np, reason_np, system, PX, PY, pw, jac, n_img, parx, pary, shape)
    rays = _launch(ax, ay, OX, OY, par, system, nd)
    # the launched rays broadcast over the wavelengths until the first refraction: no copies of them
    codes = _failure_codes(rays.reason)
    reason = torch.where(aim_ok, codes[0], codes[4]).expand(shape)
    opl0 = torch.zeros(shape, dtype=rays.x.dtype, device=rays.x.device)
    st = _State(torch.stack(rays[:3]), torch.stack(rays[3:6]), opl0, reason, reason == 0, True, 0.0)
    st = _trace_state(st, system, index, 0, system.stop + 1, clip, nd)
    if ray_aiming == "real":  # the aim, checked where it counts: rays off their stop target are dropped
        miss = torch.maximum((st.P[0] - rs * PX).abs(), (st.P[1] - rs * PY).abs()) > aim_tolerance * rs
        miss = st.alive & miss
        if not refine and PX.numel() > FAST_AIM_MIN_RAYS and bool(miss.any()):
            return refined()
        st = st._replace(reason=torch.where(miss, 4, st.reason).to(st.reason.dtype), alive=st.alive & ~miss)
    st = _trace_state(st, system, index, system.stop + 1, system.n_surfaces, clip, nd)
    if not reference_sphere:
        XY, reason = _spots_to_plane(st, v(system.image_z))
        return _assemble_spots(XY, st.D, reason, system, PX, PY, pw, jac, n_img, parx, pary, shape)
    S, reason = _state_to_plane(st, v(system.image_z), n_img)
    return _assemble(S, reason, par, system, PX, PY, pw, jac, n_img, parx, pary, shape)


def _check_pupil(px: Tensor, py: Tensor, pw: Tensor) -> None:
    if torch.isnan(px).any() or torch.isnan(py).any() or torch.isnan(pw).any():
        raise ValueError("pupil coordinates and weights must not be NaN")
    if px.shape != py.shape or pw.shape != px.shape:
        raise ValueError("pupil coordinates and weights must have the same length")
    if bool((px * px + py * py > 1 + 1e-12).any()):
        raise ValueError("pupil coordinates must lie in the unit disc")


def _assemble(
    S: Tensor | np.ndarray, ray_reason: Tensor | np.ndarray, par: ParaxialData, system: RaySystem, PX: Tensor,
    PY: Tensor, pw: Tensor, jac: Tensor, n_img: Tensor, parx: Tensor, pary: Tensor, shape: torch.Size,
) -> RayTrace:
    """Split off the chief ray, build the reference sphere and the OPD (:func:`_reference_sphere`),
    normalise the weights. ``S``: the stacked rays on the plane ``[7, ...]`` (chief ray first), a
    tensor, or a numpy array from :func:`_numpy_trace` (the sphere is then built on numpy arrays)."""
    if isinstance(ray_reason, np.ndarray):
        ray_reason = torch.from_numpy(ray_reason)
    valid, reason, weight, lost = _weights(ray_reason, pw, jac, shape)
    zxp = par.exit_pupil_z.reshape(par.exit_pupil_z.shape + (1, 1))
    if isinstance(S, np.ndarray):
        out = _reference_sphere(np, S, valid.numpy(), zxp.detach().numpy(), n_img.detach().numpy())
        C, tE, D, Q, opd, lm, XY = (torch.from_numpy(t) for t in out)
    else:
        C, tE, D, Q, opd, lm, XY = _reference_sphere(torch, S, valid, zxp, n_img)
    chief_ok = ray_reason[..., :1] == 0
    return RayTrace(
        XY[0], XY[1], valid, weight, D[0], D[1], D[2], opd, Q[0], Q[1], Q[2], lm[0], lm[1],
        PX[1:], PY[1:], C[0, ..., 0], C[1, ..., 0], chief_ok[..., 0], C[3, ..., 0], C[4, ..., 0],
        tE[..., 0], parx.expand(shape[:-2]), pary.expand(shape[:-2]), lost, reason,
        n_img[..., 0].expand(shape[:-1]), system.wavelengths, system.wavelength_weights,
    )


def _reference_sphere(xp: Any, S: Any, valid: Any, zxp: Any, n_img: Any) -> tuple[Any, ...]:
    """The exit-pupil reference sphere and the OPD (:func:`trace_rays`' notes, Welford §5.3) on arrays
    of the module ``xp`` (torch, or numpy for :func:`_numpy_trace`'s rays: the same arithmetic).

    On stacked positions and directions ``[3, ...]`` (a third of the tensor operations of doing each
    coordinate apart; the chief's |D| = 1 gives |E − I|² = t_E²). Returns the chief ray's stacked
    values ``[7, ..., 1]``, t_E, the rays' directions, sphere points, OPD, sphere direction cosines
    and spots (0 for invalid rays)."""
    fma = torch.addcmul if xp is torch else _np_addcmul
    C, R = S[..., :1], S[..., 1:]  # S: x, y, z, L, M, N, opl stacked
    cz, cN = C[2], C[5]
    # chief ray's crossing of the exit-pupil plane (E) and the sphere radius |E − I|
    tE = (zxp - cz) / xp.where(xp.abs(cN) > 1e-12, cN, 1.0)
    opl_E = fma(C[6], n_img, tE)
    P, D = R[:3], R[3:6]
    d = P - C[:3]
    b = (d * D).sum(0)
    disc = b * b - ((d * d).sum(0) - tE * tE)  # R² = t_E²
    if xp is np and (disc.size == 0 or disc.min() >= 0) and valid.all():
        # every ray arrived and meets the sphere (a kernel's usual trace): the same values, no masks
        t = np.copysign(np.sqrt(disc), tE)
        t -= b
        Q = fma(P, t, D)
        return C, tE, D, Q, opl_E - fma(R[6], n_img, t), (Q[:2] - C[:2]) / np.where(tE != 0, tE, 1.0), P[:2]
    ok_s = valid & (disc >= 0)
    # t = −b + σ√disc with σ the side of the pupil, the sign of t_E
    t = xp.where(ok_s, xp.copysign(xp.sqrt(xp.where(ok_s, disc, 1.0)), tE) - b, 0.0)
    Q = fma(P, t, D)  # the sphere points
    opd = xp.where(ok_s, opl_E - fma(R[6], n_img, t), 0.0)
    # unit vector from the sphere point to its centre, oriented by −σ: (I − Q)·(−σ/|t_E|) = (Q − I)/t_E
    lm = xp.where(ok_s, (Q[:2] - C[:2]) / xp.where(tE != 0, tE, 1.0), 0.0)
    XY = xp.where(valid, P[:2], 0.0)
    return C, tE, D, Q, opd, lm, XY


def _assemble_numpy(
    S: np.ndarray, ray_reason: np.ndarray, par: ParaxialData, system: RaySystem, PX: Tensor, PY: Tensor,
    pw: Tensor, jac: Tensor, n_img: Tensor, parx: Tensor, pary: Tensor, shape: torch.Size,
) -> RayTrace:
    """:func:`_assemble` on :func:`_numpy_trace`'s arrays (no gradient, CPU float64): the weights
    (:func:`_weights_numpy`), the reference sphere and the fields split on numpy arrays, tensors made
    once at the end. The same values bit for bit (the sums are torch's); about a tenth of the tensor
    operations of the torch assembly on a single kernel's rays (issue 23)."""
    valid, reason, weight, lost = _weights_numpy(ray_reason, pw, jac, shape)
    zxp = par.exit_pupil_z.detach().numpy()
    zxp = zxp.reshape(zxp.shape + (1, 1))
    C, tE, D, Q, opd, lm, XY = _reference_sphere(np, S, valid, zxp, n_img.detach().numpy())
    chief_ok = ray_reason[..., 0] == 0
    t = torch.from_numpy

    def f(a: np.ndarray) -> Tensor:  # a read-only broadcast gets its own memory (from_numpy needs writable)
        return t(a) if a.flags.writeable else t(a.copy())

    return RayTrace(
        f(XY[0]), f(XY[1]), f(valid), t(weight), f(D[0]), f(D[1]), f(D[2]), t(opd), f(Q[0]), f(Q[1]), f(Q[2]),
        f(lm[0]), f(lm[1]), PX[1:], PY[1:], f(C[0, ..., 0]), f(C[1, ..., 0]), t(chief_ok), f(C[3, ..., 0]),
        f(C[4, ..., 0]), f(tE[..., 0]), parx.expand(shape[:-2]), pary.expand(shape[:-2]), lost, f(reason),
        n_img[..., 0].expand(shape[:-1]), system.wavelengths, system.wavelength_weights,
    )


def _weights(ray_reason: Tensor, pw: Tensor, jac: Tensor, shape: torch.Size) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The pupil rays' validity (arrived, and so did the chief ray), reasons, normalised weights and
    the lost fraction, from the reasons ``[..., 1 + R]`` of the chief ray and the pupil rays.

    On tensors on both paths: torch's sums keep a prefix of the rays' partial sums whatever follows
    (numpy's pairwise sums regroup them by length), which the wave kernels' merged trace relies on
    (its table rays weighted 2⁻⁶⁰⁰ leave the coarse rays' lost fraction bit for bit)."""
    valid_all = ray_reason == 0
    valid = valid_all[..., 1:] & valid_all[..., :1]
    reason = ray_reason[..., 1:]
    reason = torch.where(valid_all[..., 1:] & ~valid, 4, reason).to(reason.dtype)
    w0 = (pw * jac[..., 1:] if jac.dim() > 0 else pw).expand(shape[:-1] + (pw.numel(),))
    w = torch.where(valid, w0, 0.0)
    total0 = w0.sum(-1)
    total = w.sum(-1, keepdim=True)
    weight = w / torch.where(total > 0, total, 1.0)
    lost = 1.0 - total[..., 0] / torch.where(total0 > 0, total0, 1.0)
    return valid, reason, weight, lost


def _spots_to_plane(st: _State, z_plane: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`_state_to_plane`'s positions alone: x, y on the plane ``[2, ...]`` (0 for dropped rays)
    and the reasons (a ray travelling backward is dropped, reason 1)."""
    P, D, reason, alive = st.P, st.D, st.reason, st.alive
    fwd = D[2] > 1e-12
    reason = torch.where(alive & ~fwd, 1, reason).to(reason.dtype)
    alive = alive & fwd
    t = torch.where(alive, (z_plane - P[2]) / torch.where(fwd, D[2], 1.0), 0.0)
    return torch.where(alive, torch.addcmul(P[:2], t, D[:2]), 0.0), reason


def _assemble_spots(
    XY: Tensor, D: Tensor, ray_reason: Tensor | np.ndarray, system: RaySystem, PX: Tensor, PY: Tensor, pw: Tensor,
    jac: Tensor,
    n_img: Tensor, parx: Tensor, pary: Tensor, shape: torch.Size,
) -> RayTrace:
    """:func:`_assemble` without the reference sphere (``trace_rays(reference_sphere=False)``): the
    same spots, weights, chief ray and losses from the positions on the plane ``XY`` and the
    directions ``D`` (chief ray first); the sphere's fields and the rays' directions are zeros."""
    if isinstance(ray_reason, np.ndarray):
        ray_reason = torch.from_numpy(ray_reason)
    valid, reason, weight, lost = _weights(ray_reason, pw, jac, shape)
    chief_ok = ray_reason[..., 0] == 0
    C = torch.where(chief_ok, torch.cat((XY[..., 0], D[:2, ..., 0])), 0.0)  # the chief ray: x, y, L, M
    XY = torch.where(valid, XY[..., 1:], 0.0)
    zero = torch.zeros((), dtype=XY.dtype, device=XY.device)
    rays, chief = zero.expand(valid.shape), zero.expand(shape[:-1])
    return RayTrace(
        XY[0], XY[1], valid, weight, rays, rays, rays, rays, rays, rays, rays, rays, rays,
        PX[1:], PY[1:], C[0], C[1], chief_ok, C[2], C[3],
        chief, parx.expand(shape[:-2]), pary.expand(shape[:-2]), lost, reason,
        n_img[..., 0].expand(shape[:-1]), system.wavelengths, system.wavelength_weights,
    )


def _assemble_spots_numpy(
    XY: np.ndarray, D: np.ndarray, ray_reason: np.ndarray, system: RaySystem, PX: Tensor, PY: Tensor, pw: Tensor,
    jac: Tensor, n_img: Tensor, parx: Tensor, pary: Tensor, shape: torch.Size,
) -> RayTrace:
    """:func:`_assemble_spots` (with :func:`_weights`) on the numpy trace's arrays, for the spots-only
    trace without gradients: the same values (sums regrouped, ~1e-16), a dozen numpy operations in
    place of some sixty tensor operations on a single kernel's rays (issue 23). Only real-ray kernels
    trace spots only; the full trace keeps :func:`_weights` on tensors (its sums' prefix property)."""
    valid_all = ray_reason == 0
    pw_np = pw.detach().numpy()
    w0 = pw_np * jac.detach().numpy()[..., 1:] if jac.dim() > 0 else pw_np
    if w0.shape != tuple(shape[:-1]) + pw_np.shape:
        w0 = np.broadcast_to(w0, tuple(shape[:-1]) + pw_np.shape)
    chief_ok = valid_all[..., 0]
    if valid_all.all():  # every ray arrived (a single kernel's usual trace): the same values, no masking
        valid, reason, w, XYv = valid_all[..., 1:], ray_reason[..., 1:], w0, np.ascontiguousarray(XY[..., 1:])
        C = np.concatenate((XY[..., 0], D[:2, ..., 0]))
    else:
        valid = valid_all[..., 1:] & valid_all[..., :1]
        reason = np.where(valid_all[..., 1:] & ~valid, _NP_CODES[4], ray_reason[..., 1:])
        w = np.where(valid, w0, 0.0)
        C = np.where(chief_ok, np.concatenate((XY[..., 0], D[:2, ..., 0])), 0.0)  # the chief ray: x, y, L, M
        XYv = np.where(valid, XY[..., 1:], 0.0)
    total0 = w0.sum(-1)
    total = total0[..., None] if w is w0 else w.sum(-1, keepdims=True)
    weight = w / np.where(total > 0, total, 1.0)
    lost = 1.0 - total[..., 0] / np.where(total0 > 0, total0, 1.0)
    t = torch.from_numpy
    zero = torch.zeros((), dtype=torch.float64)
    rays, chief = zero.expand(valid.shape), zero.expand(shape[:-1])
    return RayTrace(
        t(XYv[0]), t(XYv[1]), t(valid), t(weight), rays, rays, rays, rays, rays, rays, rays, rays, rays,
        PX[1:], PY[1:], t(C[0]), t(C[1]), t(chief_ok), t(C[2]), t(C[3]),
        chief, parx.expand(shape[:-2]), pary.expand(shape[:-2]), t(lost), t(reason),
        n_img[..., 0].expand(shape[:-1]), system.wavelengths, system.wavelength_weights,
    )


def _trace_backward(rays: _Rays, system: RaySystem, index: Tensor, last: int, nd: int) -> _Rays:
    """Trace rays travelling toward −z (global frame) back through surfaces ``last, last−1, …, 0``,
    refracting from the medium after each surface into the one before it. Spheres and conics take
    the fused step (:func:`_closed_step`, whose root and refraction follow the sign of N); any
    failure is reason 1 here."""
    plan = _surface_plan(system, nd)
    if all(plan[i].closed for i in range(last + 1)):
        nn = index.movedim(-1, 0)
        nn = nn.reshape(nn.shape + (1,) * (nd - 1))
        mu = nn[1:] / nn[:-1]  # from the medium after surface i into the one before it
        mu2 = mu * mu
        x, y, z, L, M, N, opl, reason = torch.broadcast_tensors(*rays)
        P, D, opl0 = torch.stack((x, y, z)), torch.stack((L, M, N)), opl
        alive = reason == 0
        zero = torch.zeros_like(nn[0])
        for i in range(last, -1, -1):
            P, D, opl, reason, alive = _closed_step(P, D, opl, reason, alive, plan[i], zero, mu[i], mu2[i],
                                                    1.0 - mu2[i], clip=False)
        reason = torch.where(reason != 0, torch.ones_like(reason), reason)
        x, y, z = (torch.where(alive, t, 0.0) for t in P.unbind(0))
        z = torch.where(alive, z, plan[0].z0)
        L, M, N = D.unbind(0)
        return _Rays(x, y, z, torch.where(alive, L, 0.0), torch.where(alive, M, 0.0), torch.where(alive, N, -1.0),
                     opl0, reason)
    x, y, z, L, M, N, opl, reason = rays
    vz = system.vertex_z
    asph = system.aspheric
    pad = (1,) * (nd - 1)
    for i in range(last, -1, -1):
        c, k = _s(system.curvature, i, nd), _s(system.conic, i, nd)
        a = asph[..., i, :].reshape(asph.shape[:-2] + (1,) * nd + asph.shape[-1:])
        z0 = _s(vz, i, nd)
        n_after = index[..., i + 1].reshape(index.shape[:-1] + pad)
        n_before = index[..., i].reshape(index.shape[:-1] + pad)
        odd = None if system.odd_aspheric is None else system.odd_aspheric[i]
        hit = intersect(x, y, z - z0, L, M, N, c, k, a, odd=odd)
        slope, _ = sag_slope(hit.x * hit.x + hit.y * hit.y, c, k, a, odd)
        nx, ny, nz = surface_normal(hit.x, hit.y, slope)
        if system.ideal_power is not None and float(system.ideal_power[i]) != 0:
            L2, M2, N2, ok_r, _ = ideal_lens(hit.x, hit.y, L, M, N, system.ideal_power[i], n_after, n_before)
        else:
            L2, M2, N2, ok_r = refract(L, M, N, nx, ny, nz, n_after, n_before)
        ok = hit.ok & ok_r
        reason = torch.where((reason == 0) & ~ok, torch.ones_like(reason), reason)
        alive = reason == 0
        zero, one = torch.zeros_like(x), torch.ones_like(x)
        x, y = torch.where(alive, hit.x, zero), torch.where(alive, hit.y, zero)
        z = torch.where(alive, hit.z + z0, z0 + zero)
        L, M, N = torch.where(alive, L2, zero), torch.where(alive, M2, zero), torch.where(alive, N2, -one)
    return _Rays(x, y, z, L, M, N, opl, reason)


def chief_ray_table(lens: object, max_sensor_height: float, n: int = 129) -> tuple[Tensor, Tensor, Tensor]:
    """Real chief rays through the centre of the stop, without aiming: ``(s, q, ok)`` ``[n]``.

    Rays leave the stop's vertex toward the image at slopes 0 … 1.3× the paraxial slope of the
    chief ray of sensor height ``max_sensor_height`` (primary wavelength, +y); each is traced
    forward to the sensor (its real height q) and backward to object space, where its direction
    (object at infinity) or object-plane height (finite object) names its field point, converted
    to the paraxial sensor point s (mm) as :func:`trace_rays` names fields with
    ``plane="sensor"``. Two passes instead of a Newton iteration per ray: what the real-ray field
    uses for its distortion map. ``ok`` is False for rays lost either way. Scalar lens only.
    """
    sysm = ray_system(lens)
    prim = sysm.primary_index[..., None, :]
    par = system_paraxial(sysm)
    if len(sysm.batch_shape) != 0:
        raise ValueError("chief_ray_table needs an unbatched lens")
    fast = _chief_ray_table_numpy(sysm, par, float(max_sensor_height), n)
    if fast is not None:
        return fast
    st = sysm.stop
    c, t, nn = sysm.curvature, sysm.thickness, sysm.primary_index
    # paraxial chief ray of unit field (slope or height), as in system_paraxial
    d = torch.where(par.infinite, torch.ones_like(sysm.object_distance), sysm.object_distance)
    u_c = torch.where(par.infinite, torch.ones_like(d), -1.0 / (par.entrance_pupil_z + d))
    y0 = -u_c * par.entrance_pupil_z
    pw = None if sysm.ideal_power is None else sysm.ideal_power[: st + 1]
    _, nu_s = _ynu(y0, nn[..., 0] * u_c, c[..., : st + 1], t[..., : st + 1], nn[..., : st + 2], power=pw)
    u_stop = nu_s / nn[..., st + 1]  # slope after the stop surface per unit field
    ratio = (sysm.image_z - par.exit_pupil_z) / (par.gaussian_image_z - par.exit_pupil_z)
    per_height = u_stop / (ratio * par.image_height_factor)  # stop slope per mm of paraxial sensor height
    slopes = torch.linspace(0.0, 1.3, n, dtype=torch.float64) * per_height * float(max_sensor_height)
    norm = torch.rsqrt(1.0 + slopes * slopes)
    zs = sysm.vertex_z[..., st]
    zero = torch.zeros_like(slopes)
    r8 = torch.zeros(n, dtype=torch.int8)
    fwd = _Rays(zero, zero, zs + zero, zero, slopes * norm, norm, zero, r8)
    fwd = trace_through(fwd, sysm, prim, st + 1, sysm.n_surfaces, clip=False, nd=1)
    fwd = _to_plane(fwd, sysm.image_z, nn[..., -1])
    # backward: undo the stop surface's refraction, then the front group
    bwd = _Rays(zero, zero, zs + zero, zero, -slopes * norm, -norm, zero, r8)
    bwd = _trace_backward(bwd, sysm, prim, st, nd=1)
    Mo, No = -bwd.M, -bwd.N  # object-space direction of travel (meridional: L = 0)
    ok = (fwd.reason == 0) & (bwd.reason == 0) & (No > 1e-12)
    Ns = torch.where(ok, No, torch.ones_like(No))
    field = torch.where(par.infinite, Mo / Ns, bwd.y + Mo / Ns * (-d - bwd.z))  # slope, or object height
    s = ratio * par.image_height_factor * field
    return torch.where(ok, s, zero), torch.where(ok, fwd.y, zero), ok


def _chief_ray_table_numpy(sysm: RaySystem, par: ParaxialData, max_sensor_height: float,
                           n: int) -> tuple[Tensor, Tensor, Tensor] | None:
    """:func:`chief_ray_table` of an unbatched CPU float64 system of spheres and conics without
    gradients, on Python floats and numpy arrays (the paraxial slope scale on floats, both traces
    by :func:`_closed_step_numpy`), or None for any other system. The same formulas in the same
    order; the numpy step's rounding differs from torch's fused products at ~1e-16, so ``s`` and
    ``q`` agree with the tensor path to ≤ 1.1e-15 relative over 1.5× a preset's field (2e-14 at 4×,
    where its chief rays graze) and ``ok`` exactly (tested, rays lost included): 0.21 ms instead
    of 0.80 ms warm on the Cooke triplet, 0.7 ms instead of 1.6 ms at a process's first call (the
    first real-ray work of a field build, issue 21)."""
    tensors = _system_tensors(sysm)
    if any(t.requires_grad or t.device.type != "cpu" or t.dtype != torch.float64 for t in tensors):
        return None
    plan = _surface_plan(sysm, 1)
    n_s, st = sysm.n_surfaces, sysm.stop
    if not _closed_floats(plan, 0, n_s):
        return None
    c, t, nn = sysm.curvature.tolist(), sysm.thickness.tolist(), sysm.primary_index.tolist()
    infinite = bool(par.infinite)
    z_ep = float(par.entrance_pupil_z)
    d = 1.0 if infinite else float(sysm.object_distance)
    # the paraxial chief ray of unit field, its slope after the stop, the stop slope per mm of sensor height
    u_c = 1.0 if infinite else -1.0 / (z_ep + d)
    _, nu_s = _ynu(-u_c * z_ep, nn[0] * u_c, c[: st + 1], t[: st + 1], nn[: st + 2])
    u_stop = nu_s / nn[st + 1]
    z_xp = float(par.exit_pupil_z)
    ratio = (float(sysm.image_z) - z_xp) / (float(par.gaussian_image_z) - z_xp)
    scale = ratio * float(par.image_height_factor)
    per_height = u_stop / scale
    slopes = torch.linspace(0.0, 1.3, n, dtype=torch.float64).numpy() * per_height * max_sensor_height
    norm = 1.0 / np.sqrt(1.0 + slopes * slopes)
    zs = float(plan[st].z0)
    zero = np.zeros(n)

    def trace(D: np.ndarray, order: range, mus: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        # from the stop's vertex through ``order`` (unclipped); positions out in the last surface's frame
        P = np.stack((zero, zero, zero + zs))
        reason, alive = np.zeros(n, dtype=np.int8), np.ones(n, dtype=bool)
        z_frame = 0.0
        with np.errstate(all="ignore"):  # lost rays' placeholders may overflow; they are masked below
            for i, mu_f in zip(order, mus, strict=True):
                mu = np.array(mu_f)  # 0-d: the same float64 products as the floats
                P, D, _, reason, alive, _ = _closed_step_numpy(P, D, None, reason, alive, plan[i], zero, mu, mu * mu,
                                                               1.0 - mu * mu, False, z_frame)
                z_frame = float(plan[i].z0)
        return P, D, alive, z_frame

    # forward to the sensor plane (:func:`_to_plane`)
    P, D, alive_f, z_last = trace(np.stack((zero, slopes * norm, norm)), range(st + 1, n_s),
                                  [nn[i] / nn[i + 1] for i in range(st + 1, n_s)])
    with np.errstate(all="ignore"):
        fwd = D[2] > 1e-12
        ok_f = alive_f & fwd
        tq = ((float(sysm.image_z) - z_last) - P[2]) / np.where(fwd, D[2], 1.0)
        q = P[1] + tq * D[1]
    # backward: undo the stop surface's refraction, then the front group (:func:`_trace_backward`)
    P, D, alive_b, z_first = trace(np.stack((zero, -slopes * norm, -norm)), range(st, -1, -1),
                                   [nn[i + 1] / nn[i] for i in range(st, -1, -1)])
    Mo, No = -D[1], -D[2]  # object-space direction of travel (meridional: L = 0)
    with np.errstate(all="ignore"):
        ok = ok_f & alive_b & (No > 1e-12)
        Ns = np.where(ok, No, 1.0)
        field = Mo / Ns if infinite else P[1] + Mo / Ns * (-d - (P[2] + z_first))  # slope, or object height
        s_mm = scale * field
    return (torch.from_numpy(np.where(ok, s_mm, 0.0)), torch.from_numpy(np.where(ok, q, 0.0)),
            torch.from_numpy(ok))


class RayFan(NamedTuple):
    """Transverse ray aberrations along a pupil section: pupil coordinate ``[R]`` and ε (mm) relative
    to the real chief ray ``[*batch, W, R]`` (tangential: ε_y vs py; sagittal: ε_x vs px); valid mask."""

    pupil: Tensor
    ex: Tensor
    ey: Tensor
    valid: Tensor


def ray_fan(lens: object, x: object = 0.0, y: object = 0.0, *, n: int = 21, section: str = "tangential",
            **trace_kwargs: Any) -> RayFan:
    """Ray fan: rays along the tangential (py) or sagittal (px) pupil diameter, ε relative to the chief ray."""
    check_choice("section", section, ("tangential", "sagittal"))
    n = check_positive_int("n", n, minimum=2)
    s = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    zero = torch.zeros_like(s)
    pupil = (zero, s) if section == "tangential" else (s, zero)
    tr = trace_rays(lens, x, y, pupil=pupil, **trace_kwargs)
    ex = torch.where(tr.valid, tr.x - tr.chief_x[..., None], torch.zeros_like(tr.x))
    ey = torch.where(tr.valid, tr.y - tr.chief_y[..., None], torch.zeros_like(tr.y))
    return RayFan(s, ex, ey, tr.valid)


class SpotDiagram(NamedTuple):
    """Spot diagram relative to the real chief ray: dx, dy ``[*batch, W, R]`` (mm), valid, weight, and
    per (batch, wavelength) the weighted centroid offset (cx, cy), RMS radius about the centroid and
    geometric (largest) radius about the chief ray."""

    dx: Tensor
    dy: Tensor
    valid: Tensor
    weight: Tensor
    centroid_x: Tensor
    centroid_y: Tensor
    rms_radius: Tensor
    geometric_radius: Tensor


def spot_diagram(lens: object, x: object = 0.0, y: object = 0.0, **trace_kwargs: Any) -> SpotDiagram:
    """Spot diagram of field points (see :func:`trace_rays` for the arguments): ray landing points
    relative to the real chief ray, with the RMS radius (about the centroid, pupil-weighted) and
    the geometric radius (about the chief ray) per wavelength."""
    tr = trace_rays(lens, x, y, **trace_kwargs)
    dx = torch.where(tr.valid, tr.x - tr.chief_x[..., None], torch.zeros_like(tr.x))
    dy = torch.where(tr.valid, tr.y - tr.chief_y[..., None], torch.zeros_like(tr.y))
    w = tr.weight
    cx, cy = (w * dx).sum(-1), (w * dy).sum(-1)
    rms = torch.sqrt((w * ((dx - cx[..., None]) ** 2 + (dy - cy[..., None]) ** 2)).sum(-1).clamp_min(0))
    geo = torch.sqrt(dx * dx + dy * dy).amax(-1)
    return SpotDiagram(dx, dy, tr.valid, w, cx, cy, rms, geo)


def chief_ray(lens: object, x: object = 0.0, y: object = 0.0, **trace_kwargs: Any) -> tuple[Tensor, Tensor, Tensor]:
    """Real chief ray's sensor point ``(cx, cy)`` ``[*batch, W]`` and its validity."""
    zero = torch.zeros(1, dtype=torch.float64)
    tr = trace_rays(lens, x, y, pupil=(zero, zero), **trace_kwargs)
    return tr.chief_x, tr.chief_y, tr.chief_valid


def real_distortion(lens: object, x: object = 0.0, y: object = 0.0, **trace_kwargs: Any) -> Tensor:
    """Relative real distortion (|real chief point| − |paraxial point|)/|paraxial point| ``[*batch, W]``
    (0 on axis), the paraxial point on the sensor."""
    zero = torch.zeros(1, dtype=torch.float64)
    tr = trace_rays(lens, x, y, pupil=(zero, zero), **trace_kwargs)
    hp = torch.sqrt(tr.paraxial_x**2 + tr.paraxial_y**2)[..., None]
    hr = torch.sqrt(tr.chief_x**2 + tr.chief_y**2 + 1e-300)
    return torch.where(hp > 0, (hr - hp) / torch.where(hp > 0, hp, torch.ones_like(hp)), torch.zeros_like(hr))
