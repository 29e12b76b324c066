"""The numpy path of the real-ray tracer (no-grad traces; `lenses/raytrace.py` picks it).

The fused closed-form surface step on numpy arrays (`_closed_step_numpy`), the beam of a field's rays
and its trace (`_NumpyBeam`, `_numpy_beam`, `_numpy_trace`, `_numpy_front_trace`), the numpy real-ray aim
(`_broyden_numpy`, the control-set aim `_control_aim_numpy`, the fitted map `_fitted_aim_numpy`, the warm
start `_warm_start_numpy` blended between kept radii) and the ray weights (`_weights_numpy`). Bit for bit
the tensor path's arithmetic; conventions in `svblur.lenses.raytrace`'s module docstring, which
re-exports every name here.
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ._ray_system import (
    _AIM_MAPS,
    _MAP_DEGREE,
    ParaxialData,
    RaySystem,
    _closed_floats,
    _control_set,
    _numpy_media,
    _Surface,
    _surface_plan,
    _warm_tag,
)
from .polynomials import monomial_exponents

_NP_CODES = tuple(np.int8(i) for i in range(5))


def _closed_step_numpy(
    P: np.ndarray, D: np.ndarray, opl: np.ndarray | None, reason: np.ndarray, alive: np.ndarray, s: _Surface,
    n1: np.ndarray, mu: np.ndarray, mu2: np.ndarray, one_mu2: np.ndarray, clip: bool, z_frame: float = 0.0,
    r2: np.ndarray | None = None, scratch: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_closed_step` on numpy arrays, for an unbatched system (``s``'s values are floats) and
    rays without gradients on the CPU: the same rays to rounding (~1e-15) in half the array
    operations, which is what a single kernel's few thousand rays pay for (issue 23).
    :func:`_trace_state` picks it; tests hold the two equal, reasons included.

    Positions come in the frame whose origin is ``z_frame`` on the axis and leave in the surface's
    own frame (its vertex at 0): the vertex-relative z, the normal m = (−c x, −c y, 1 − (1+k) c z)
    and, on a sphere, m = e_z − c·P without a shift per use; ``r2`` (x² + y² of the rays, as the
    previous step returned it) saves forming it again. ``opl`` None: no optical path is carried
    (the spots-only trace). Fewer operations than the torch step: a ray that misses gets a NaN root
    (no clamping; the caller runs it under ``np.errstate(all="ignore")``) and fails the finiteness
    test; a ray that fails is not frozen: it may carry NaN or moved positions and directions from
    then on (every consumer masks them by ``alive``); the root's second form, the masks and the
    failure codes (1 missed, 2 vignetted, 3 total internal reflection, in that precedence) are
    formed only where a reduction says some ray needs them (a step that every ray passes costs a
    few reductions); on a sphere cos I = −h − c·t (the unit direction's identity
    D·m = N − c(D·P + t)). The outputs have torch's shapes (positions possibly without the
    wavelength axis before the first refraction); the last is x² + y² of the new positions.
    ``scratch``: P and D are the caller's own arrays, which it drops for the outputs: the new
    positions and directions are then written into them where the shapes allow (the same sums and
    products, commuted: the same bits), so that a trace holds one set of rays instead of two."""
    c, k, z0 = s.c, s.k, s.z0
    assert isinstance(c, float) and isinstance(k, float) and isinstance(z0, float)
    x, y, z = P
    L, M, N = D
    zl = z - (z0 - z_frame)
    sphere = k == 0.0
    kz = zl if sphere else zl * (1.0 + k)
    dot = x * L
    dot += y * M
    dot += kz * N
    if r2 is None:
        sq2 = x * x
        sq2 += y * y
        sq2 += kz * zl
    else:
        sq2 = kz * zl
        sq2 += r2
    # temporaries are dropped (del) or overwritten as soon as they are dead: the step's working set
    # is what a process's first trace faults in page by page (issue 21 item 3); the same values
    nh = N - c * dot
    del dot
    sq2 *= c
    q = sq2
    q -= 2.0 * zl
    a: np.ndarray | float = c if sphere else c * (1.0 + k * (N * N))
    disc = nh * nh
    disc -= a * q
    root = np.copysign(np.sqrt(disc), N)  # NaN where the ray misses (disc < 0)
    del disc
    # t = q/(−h + σ√·) where −h and σ√· agree in sign (|den| ≥ |num|), else (−h − σ√·)/a
    t = q / (nh + root)  # inf or NaN where it cannot be met
    del q, sq2
    agree = nh * root
    if agree.size and not agree.min() >= 0.0:
        t = np.where(agree >= 0.0, t, (nh - root) / a)
    del agree, root
    # the intersection, in the surface's frame
    if scratch and P.shape == (3,) + np.broadcast_shapes(t.shape, D.shape[1:]) and P.flags.writeable:
        Pl = P  # x, y, z (views of P) are not read from here on
        for i in range(2):
            Pl[i] += t * D[i]
        np.multiply(t, D[2], out=Pl[2])
    else:
        Pl = t * D  # the rays' shape (t has that of P, D that of P or more)
        Pl[:2] += P[:2]
    Pl[2] += zl
    del zl
    px, py, pz = Pl
    u = px * px
    u += py * py
    # w = 1 − (1+k) c z: on the vertex sheet w = √(1 − (1+k)c²u) ≥ 0; the far sheet has the other sign
    # (a sphere's step needs w only to test that, below)
    kc = c if sphere else c * (1.0 + k)
    w: np.ndarray | None = None
    inv = None
    if sphere:
        cos_i = nh - c * t
        del nh
    else:
        del nh
        w = pz * -kc
        w += 1.0
        cdot = L * px
        cdot += M * py
        cos_i = N * w
        cos_i -= c * cdot
        inv = 1.0 / np.sqrt(np.maximum(w * w + (c * c) * u, 1e-300))
        cos_i *= inv
    kq = mu2 * (cos_i * cos_i)  # the wavelengths' axis from here (mu2 has it, the rays may not yet)
    kq += one_mu2
    g = np.copysign(np.sqrt(kq), cos_i)
    g -= mu * cos_i
    del cos_i
    sd2 = s.sd2 if clip else None
    # every ray met the surface (t finite, so u is: a NaN or inf t leaves u NaN or inf), on its vertex
    # sheet (the largest (1+k)c·z at most 1), refracts and passes the rim: three reductions
    passed = kq.size == 0
    if not passed and kq.min() >= 0.0:
        u_max = u.max()
        if u_max <= sd2 if sd2 is not None else math.isfinite(u_max):
            passed = (w.min() >= -1e-12 if w is not None
                      else kc == 0.0 or kc * (pz.max() if kc > 0.0 else pz.min()) <= 1.0 + 1e-12)
    if passed:
        if reason.shape != kq.shape or not reason.flags.writeable:  # the rays' full shape, as torch's where
            reason = np.broadcast_to(reason, kq.shape).copy()
        if alive.shape != kq.shape:
            alive = np.broadcast_to(alive, kq.shape).copy()
    else:
        if w is None:
            w = pz * -kc
            w += 1.0
        ok = w >= -1e-12
        ok &= np.isfinite(t)
        good = ok & (kq >= 0.0)
        inside = None
        if sd2 is not None:
            inside = u <= sd2
            good &= inside
        fails = alive & ~good
        if fails.any():
            codes = _NP_CODES
            code = np.where(ok, codes[3] if inside is None else np.where(inside, codes[3], codes[2]), codes[1])
            reason = np.where(fails, code, reason)
        elif reason.shape != fails.shape:  # the rays' full shape, as torch's where gives it
            reason = np.broadcast_to(reason, fails.shape).copy()
        alive = alive & good
    del kq
    if opl is not None:
        opl = opl + n1 * t
    del t
    if scratch and D.shape == (3,) + np.broadcast_shapes(np.shape(mu), D.shape[1:]) and D.flags.writeable:
        D *= mu  # D′ = μ D + g m̂
    else:
        D = mu * D
    # the correction (g·c)·P component by component: the same products, a third of the temporary
    if sphere:  # m = e_z − c·P
        gc = g * c
        for i in range(3):
            D[i] -= gc * Pl[i]
        D[2] += g
    else:
        assert w is not None
        g *= inv
        gc = g * c
        for i in range(2):
            D[i] -= gc * Pl[i]
        D[2] += g * w
    return Pl, D, opl, reason, alive, u


def _broyden_numpy(stop_hit: Any, ax: np.ndarray, ay: np.ndarray, tx0: np.ndarray, ty0: np.ndarray, h: float,
                   R: float, rs: float, iters: int, tol: float) -> tuple[np.ndarray, ...]:
    """:func:`_broyden` on numpy arrays with scalar ``h``, ``R`` and ``rs`` (:func:`_control_aim_numpy`):
    the same iterates to the last bit, fewer operations. The three aims of the start's
    forward-difference Jacobian share one partial trace, side by side along the rays, cut by views;
    while every ray arrives with a usable Jacobian (the usual case) the masks of :func:`_broyden` are
    identities (``where(all-true, x, 0) = x``) and are skipped (issue 23: a new field point's aim)."""
    ax, ay = np.broadcast_arrays(ax, ay, tx0, ty0)[:2]
    n = ax.shape[-1]
    sx3, sy3, ok3 = stop_hit(np.concatenate((ax, ax + h, ax), -1), np.concatenate((ay, ay, ay + h), -1))
    sx, sx1, sx2 = sx3[..., :n], sx3[..., n:2 * n], sx3[..., 2 * n:]
    sy, sy1, sy2 = sy3[..., :n], sy3[..., n:2 * n], sy3[..., 2 * n:]
    ok0 = ok3[..., :n]
    j11, j21 = (sx1 - sx) / h, (sy1 - sy) / h
    j12, j22 = (sx2 - sx) / h, (sy2 - sy) / h
    alive = ok0 & ok3[..., n:2 * n] & ok3[..., 2 * n:]
    rx, ry = sx - tx0, sy - ty0
    tiny_step2, thr, still = (1e-9 * R) ** 2, tol * rs, 1e-14 * R
    for _ in range(iters):
        det = j11 * j22 - j12 * j21
        good = alive & ok0 & (np.abs(det) > 1e-12)
        every = bool(good.all())
        if every:
            dax, day = -(j22 * rx - j12 * ry) / det, -(-j21 * rx + j11 * ry) / det
        else:
            det_s = np.where(good, det, 1.0)
            dax = np.where(good, -(j22 * rx - j12 * ry) / det_s, 0.0)
            day = np.where(good, -(-j21 * rx + j11 * ry) / det_s, 0.0)
        ax, ay = ax + dax, ay + day
        sx, sy, ok0 = stop_hit(ax, ay)
        nrx, nry = sx - tx0, sy - ty0
        # J ← J + ((Δr − J Δa) Δaᵀ) / (Δaᵀ Δa)
        den = dax * dax + day * day
        upd = good & (den > tiny_step2)  # tiny steps carry only rounding: keep J
        if every and bool(upd.all()):
            ex = ((nrx - rx) - (j11 * dax + j12 * day)) / den
            ey = ((nry - ry) - (j21 * dax + j22 * day)) / den
        else:
            den_s = np.where(upd, den, 1.0)
            ex = np.where(upd, (nrx - rx) - (j11 * dax + j12 * day), 0.0) / den_s
            ey = np.where(upd, (nry - ry) - (j21 * dax + j22 * day), 0.0) / den_s
        j11, j12, j21, j22 = j11 + ex * dax, j12 + ex * day, j21 + ey * dax, j22 + ey * day
        rx, ry = nrx, nry
        both = ok0 & alive
        if bool((np.maximum(np.abs(dax), np.abs(day)) < still).all()):
            break
        err = np.maximum(np.abs(rx), np.abs(ry))
        if bool((err < thr).all() if both.all() else (err[both] < thr).all()):
            break
    det = j11 * j22 - j12 * j21
    good = alive & ok0 & (np.abs(det) > 1e-12)
    return ax, ay, ok0, good, np.where(good, det, 1.0), np.maximum(np.abs(rx), np.abs(ry))


def _split_hits(stop_hit: Any) -> Any:
    """``stop_hits`` of numpy arrays: several aims in one partial trace, side by side along the rays."""

    def stop_hits(*aims: tuple[np.ndarray, np.ndarray]) -> list[tuple[np.ndarray, ...]]:
        shape = np.broadcast_shapes(*(t.shape for a in aims for t in a))
        n = shape[-1]
        sx, sy, ok = stop_hit(np.concatenate([np.broadcast_to(a[0], shape) for a in aims], -1),
                              np.concatenate([np.broadcast_to(a[1], shape) for a in aims], -1))
        cuts = [n * i for i in range(1, len(aims))]
        return list(zip(np.split(sx, cuts, -1), np.split(sy, cuts, -1), np.split(ok, cuts, -1), strict=True))

    return stop_hits


class _NumpyBeam(NamedTuple):
    """What the numpy path traces with: the surface plan and media (numpy), the entrance-pupil plane
    and the beam's direction cosines ``[n, 1, 1]`` (an object at infinity)."""

    plan: list[_Surface]
    media: tuple[tuple[np.ndarray, ...], ...]
    zep: float
    L: np.ndarray
    M: np.ndarray
    N: np.ndarray


def _numpy_beam(system: RaySystem, par: ParaxialData, index: Tensor, ox: Tensor, oy: Tensor, nd: int,
                last: int) -> _NumpyBeam | None:
    """The numpy path's data for surfaces ``0 .. last-1``, or None where it does not apply. It
    applies to an unbatched system held as floats whose surfaces are spheres or conics, with an
    object at infinity and CPU float64 tensors: a single kernel's traces (tens to a few thousand
    rays) are then dominated by the fixed cost of each torch operation (issue 23). The caller makes
    sure that no gradient is wanted."""
    if (ox.device.type != "cpu" or ox.dtype != torch.float64 or par.infinite.dim() != 0
            or not bool(par.infinite)):
        return None
    plan = _surface_plan(system, nd)
    if not _closed_floats(plan, 0, last):
        return None
    oxn, oyn = ox.detach().numpy(), oy.detach().numpy()
    norm = 1.0 / np.sqrt(1.0 + oxn * oxn + oyn * oyn)
    return _NumpyBeam(plan, _numpy_media(system, index, nd), float(par.entrance_pupil_z), oxn * norm, oyn * norm,
                      norm)


def _numpy_launch(beam: _NumpyBeam, ax: np.ndarray, ay: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_launch` at infinity on numpy arrays: stacked positions and directions ``[3, ...]`` on the
    plane through the axial entrance-pupil point normal to the beam."""
    L, M, N = beam.L, beam.M, beam.N
    sproj = -(ax * L + ay * M)
    shape = np.broadcast_shapes(sproj.shape, ax.shape, ay.shape)
    P, D = np.empty((3,) + shape), np.empty((3,) + shape)  # filled in place (no stack of broadcasts)
    for i, (a, c) in enumerate(((ax, L), (ay, M), (beam.zep, N))):
        np.multiply(sproj, c, out=P[i])
        P[i] += a
        D[i] = c
    return P, D


def _numpy_steps(beam: _NumpyBeam, P: np.ndarray, D: np.ndarray, opl: np.ndarray, reason: np.ndarray,
                 alive: np.ndarray, first: int, last: int, clip: bool) -> tuple[np.ndarray, ...]:
    """Surfaces ``first .. last-1`` by :func:`_closed_step_numpy` (positions in the global frame)."""
    P, D, opl_out, reason, alive, z_frame, _ = _numpy_segment(beam, P, D, opl, reason, alive, first, last, clip)
    if last > first:
        P[2] += z_frame
    return P, D, opl_out, reason, alive


def _numpy_segment(beam: _NumpyBeam, P: np.ndarray, D: np.ndarray, opl: np.ndarray | None, reason: np.ndarray,
                   alive: np.ndarray, first: int, last: int, clip: bool, z_frame: float = 0.0,
                   r2: np.ndarray | None = None, scratch: bool = False) -> tuple[Any, ...]:
    """Surfaces ``first .. last-1`` by :func:`_closed_step_numpy`: ``(P, D, opl, reason, alive, z_frame,
    r2)``, the positions given and returned in the frame of the returned origin (the last surface's
    vertex; ``z_frame`` that of the input), ``r2`` their x² + y² (None: not known). ``scratch``: P and
    D are the caller's to overwrite (:func:`_closed_step_numpy`)."""
    n1s, mus, mu2s, one_mu2s = beam.media
    with np.errstate(all="ignore"):  # dropped rays' placeholders may overflow; they are masked as in torch
        for i in range(first, last):
            P, D, opl, reason, alive, r2 = _closed_step_numpy(P, D, opl, reason, alive, beam.plan[i], n1s[i],
                                                              mus[i], mu2s[i], one_mu2s[i], clip, z_frame, r2,
                                                              scratch)
            z_frame = float(beam.plan[i].z0)  # a float (_numpy_beam)
    return P, D, opl, reason, alive, z_frame, r2


def _numpy_stop_hit(system: RaySystem, par: ParaxialData, index: Tensor, ox: Tensor, oy: Tensor,
                    nd: int) -> Any:
    """The stop crossings of aimed rays ``(ax, ay) -> (sx, sy, ok)`` on numpy arrays (the aim's
    partial traces of tens of rays, issue 23: a kernel at a new field point; :func:`_numpy_front_trace`),
    or None where the numpy path does not apply (:func:`_numpy_beam`)."""
    s = system.stop
    beam = _numpy_beam(system, par, index, ox, oy, nd, s + 1)
    if beam is None:
        return None

    def stop_hit(ax: np.ndarray, ay: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _numpy_front_trace(beam, ax, ay, s)

    return stop_hit


def _numpy_front_trace(beam: _NumpyBeam, ax: np.ndarray, ay: np.ndarray,
                       stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the rays launched at the entrance-pupil crossings (ax, ay) meet the stop surface, unclipped:
    ``(sx, sy, ok)`` (0 where a ray was lost: it missed a surface or its rim, or was totally internally
    reflected, at the stop too). The aim's partial trace, which needs positions alone: the arithmetic of
    :func:`_closed_step_numpy` in its order (each surface's own frame, x² + y² carried, a sphere's
    cos I = −h − c·t; so the arrived rays' crossings are the same to the last bit, tested), without
    what the aim does not read (failure codes, semi-diameters, the stop's own bend, the packing of P
    and D), on unpacked arrays that broadcast the beam's direction until the first refraction. A ray
    that misses a surface or is totally internally reflected turns NaN and stays NaN (one finiteness
    test at the end instead of one per surface); the far-sheet test and the stop's own reflection
    test are made where they happen (issue 23: a new field point's aim)."""
    L, M, N = beam.L, beam.M, beam.N
    sproj = -(ax * L + ay * M)
    x, y, z = ax + sproj * L, ay + sproj * M, beam.zep + sproj * N
    _, mus, mu2s, one_mu2s = beam.media
    rim: Any = True
    z_frame, r2 = 0.0, None
    with np.errstate(all="ignore"):  # a lost ray's NaN fails the finiteness test; it is masked below
        for i in range(stop + 1):
            srf = beam.plan[i]
            c, k, z0 = srf.c, srf.k, srf.z0
            assert isinstance(c, float) and isinstance(k, float) and isinstance(z0, float)
            sphere = k == 0.0
            zl = z - (z0 - z_frame)
            kz = zl if sphere else zl * (1.0 + k)
            nh = N - c * (x * L + y * M + kz * N)
            sq2 = x * x + y * y + kz * zl if r2 is None else kz * zl + r2
            q = sq2 * c - 2.0 * zl
            a: Any = c if sphere else c * (1.0 + k * (N * N))
            root = np.copysign(np.sqrt(nh * nh - a * q), N)  # NaN where the ray misses
            t = q / (nh + root)  # the nearer sheet's root in its cancellation-free form (every ray, usually)
            del q, sq2  # (dead temporaries dropped at once: the aim's working set, faulted in by a first build)
            agree = nh * root
            if agree.size and not agree.min() >= 0.0:
                t = np.where(agree >= 0.0, t, (nh - root) / a)
            del agree, root
            x, y, z = t * L + x, t * M + y, t * N + zl  # in the surface's frame
            del zl, kz
            u = x * x + y * y
            kc = c if sphere else c * (1.0 + k)
            w = z * -kc + 1.0
            rim = rim & (w >= -1e-12)  # the vertex sheet
            inv = None
            if sphere:
                cos_i = nh - c * t
            else:
                cos_i = N * w - c * (L * x + M * y)
                inv = 1.0 / np.sqrt(np.maximum(w * w + (c * c) * u, 1e-300))
                cos_i = cos_i * inv
            del nh, t
            kq = mu2s[i] * (cos_i * cos_i) + one_mu2s[i]
            if i == stop:
                rim = rim & (kq >= 0.0)
                break
            mu = mus[i]
            g = np.copysign(np.sqrt(kq), cos_i) - mu * cos_i  # NaN where totally internally reflected
            del kq, cos_i
            if inv is None:
                gc = g * c
                L, M, N = mu * L - gc * x, mu * M - gc * y, mu * N - gc * z + g
            else:
                g = g * inv
                gc = g * c
                L, M, N = mu * L - gc * x, mu * M - gc * y, mu * N + g * w
            del g, gc, w
            z_frame, r2 = z0, u
        ok = rim & np.isfinite(x) & np.isfinite(y)
    return np.where(ok, x, 0.0), np.where(ok, y, 0.0), ok


def _numpy_trace(beam: _NumpyBeam, system: RaySystem, ax: Tensor, ay: Tensor, aim_ok: Tensor, shape: torch.Size,
                 clip: bool, stop_targets: tuple[Tensor, Tensor, Tensor] | None, aim_tolerance: float,
                 n_img: Tensor | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """:func:`trace_rays`' trace from the launch to the sensor on numpy arrays: the spots-only trace
    (``n_img`` None: positions on the plane ``[2, ...]`` and directions ``[3, ...]``, no optical
    path carried) or the full one (``n_img``, the image-space index ``[W, 1]``: the stacked rays on
    the plane ``[7, ...]`` of :func:`_state_to_plane`, dropped rays parked there, for
    :func:`_assemble`), the reasons, and whether a real-aimed ray was found off its stop target
    (``stop_targets``: r_stop and the pupil points px, py, the targets r_stop·(px, py); those rays
    are dropped, reason 4, as the torch path drops them). Masks are formed only where a reduction
    says some ray needs them (the same values)."""
    P, D = _numpy_launch(beam, ax.detach().numpy(), ay.detach().numpy())
    ok_np = aim_ok.numpy()
    if ok_np.all():  # every ray aimed (the usual case): no mask to broadcast
        reason, alive = np.zeros(shape, dtype=np.int8), np.ones(shape, dtype=bool)
    else:
        reason = np.broadcast_to(np.where(ok_np, _NP_CODES[0], _NP_CODES[4]), shape).copy()
        alive = reason == 0
    s = system.stop
    opl0 = np.zeros(shape) if n_img is not None else None
    # the launch's P and D are this trace's own: each step writes its rays over the last (scratch)
    P, D, opl, reason, alive, z_frame, r2 = _numpy_segment(beam, P, D, opl0, reason, alive, 0, s + 1, clip,
                                                           scratch=True)
    missed = False
    if stop_targets is not None:
        rs, PX, PY = (t.numpy() for t in stop_targets)
        off = np.maximum(np.abs(P[0] - rs * PX), np.abs(P[1] - rs * PY)) > aim_tolerance * rs
        if off.any():
            miss = alive & off
            missed = bool(miss.any())
            reason = np.where(miss, _NP_CODES[4], reason)
            alive = alive & ~miss
    P, D, opl, reason, alive, z_frame, _ = _numpy_segment(beam, P, D, opl, reason, alive, s + 1,
                                                          system.n_surfaces, clip, z_frame, r2, scratch=True)
    # to the sensor plane (:func:`_spots_to_plane`, :func:`_state_to_plane`); P in the last surface's frame
    z_plane = float(system.image_z)
    Nz = D[2]
    with np.errstate(all="ignore"):
        every = alive.size == 0 or (bool(alive.all()) and Nz.min() > 1e-12)  # all arrive, travelling forward
        if every:
            t = ((z_plane - z_frame) - P[2]) / Nz
            XY = P[:2] + t * D[:2]
        else:
            fwd = Nz > 1e-12
            reason = np.where(alive & ~fwd, _NP_CODES[1], reason)
            alive = alive & fwd
            t = np.where(alive, ((z_plane - z_frame) - P[2]) / np.where(fwd, Nz, 1.0), 0.0)
            XY = np.where(alive, P[:2] + t * D[:2], 0.0)
    if n_img is None:
        return XY, D, reason, missed
    assert opl is not None
    Dp = D if every else np.where(alive, D, _NP_PARKED.reshape((3,) + (1,) * (D.ndim - 1)))
    opl = opl + n_img.detach().numpy() * t
    if not every:
        opl = np.where(alive, opl, 0.0)
    S = np.concatenate((XY, np.full((1,) + t.shape, z_plane), Dp, opl[None]))
    return S, D, reason, missed


_NP_PARKED = np.array([0.0, 0.0, 1.0])  # a dropped ray's direction (along +z)


def _warm_start_numpy(system: RaySystem, par: ParaxialData, shape: torch.Size, ox: Tensor,
                      oy: Tensor, tag: tuple | None = None) -> tuple[np.ndarray, np.ndarray, torch.device] | None:
    """:func:`_warm_start` on numpy arrays ``(ax, ay) [n, W, n_control]``, and the kept maps' device.
    The kept aims of up to three field radii around the point's are blended in the radius
    (:func:`_radius_weights`, each turned to the point's azimuth and scaled): a start of second or
    third order in the gaps instead of first (issue 23: a point among kept ones starts 100–1000×
    nearer its aim, so Newton needs an iteration fewer). None where no kept aim fits. ``tag``: this
    aim's :func:`_warm_tag`, where the caller has it already."""
    if tag is None:
        tag = _warm_tag(system, par, ox, oy)
    if tag is None or not _AIM_MAPS or len(shape) != 3:
        return None
    s, n_s, front, r_ep, _, tx, ty, front_bytes, _ = tag
    if tx.size != shape[0] or ty.size != tx.size:
        return None
    pool = _warm_pool(s, n_s, front, front_bytes, shape[1])
    if pool is None:
        return None
    rk, phik, maps, starts, epk, device = pool
    n = tx.size
    r = np.hypot(tx, ty)
    jj, wgt = _radius_weights(r, rk)  # [3n]: three kept rows per point and their weights
    phi = np.arctan2(ty, tx)
    dphi = np.concatenate((phi, phi, phi)) - phik[jj]
    cs, sn = np.cos(dphi)[:, None, None], np.sin(dphi)[:, None, None]
    if len(maps) == 1:
        C = maps[0][jj]
    else:
        which = np.searchsorted(starts, jj, side="right") - 1  # the kept map of each row, and its row there
        C = np.stack([maps[a][b] for a, b in zip(which.tolist(), (jj - starts[which]).tolist(), strict=True)])
    cu, cv, _ = _control_set_numpy()
    # the fits at R⁻¹ c (a rotationally symmetric lens's aim turns with the field)
    V = _monomial_values_numpy(cs[:, 0] * cu + sn[:, 0] * cv, cs[:, 0] * cv - sn[:, 0] * cu)  # [2n, n_c, T]
    vals = C @ np.swapaxes(V, -1, -2)  # [3n, 2W, n_control]
    W = shape[1]
    ax, ay = vals[:, :W], vals[:, W:]
    # R a′, times the blend weights and the ratio of the entrance pupils
    wb = (wgt * (r_ep / epk[jj]))[:, None, None]
    a_x, a_y = (cs * ax - sn * ay) * wb, (sn * ax + cs * ay) * wb
    return a_x[:n] + a_x[n:2 * n] + a_x[2 * n:], a_y[:n] + a_y[n:2 * n] + a_y[2 * n:], device


def _radius_weights(r: np.ndarray, rk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which kept field points ``rk [K]`` a warm start blends for each point radius ``r [n]``, and
    how: rows ``[3n]`` (the point's first, second and third choice, in that order) and weights
    ``[3n]`` summing to 1 per point. The three nearest distinct radii by Lagrange's quadratic where
    the point lies among them (an error of third order in the gaps), else the nearest on each side
    linearly where two bracket it, else a linear extrapolation from the two nearest no farther out
    than their gap, else the nearest alone (issue 23: a start ~1e-6 r_stop from the aim, so Newton
    from a forward-difference Jacobian converges in one step)."""
    n = r.size
    order = np.argsort(np.abs(r[:, None] - rk[None, :]), 1, kind="stable")
    rows = np.empty((3, n), dtype=np.int64)
    wgt = np.zeros((3, n))
    tiny = 1e-12 * max(1.0, float(np.abs(rk).max()))
    rkf, rf = rk.tolist(), r.tolist()  # Python floats: the same differences, without numpy scalars' overhead
    for i in range(n):
        picks: list[int] = []
        for k in order[i].tolist():
            if all(abs(rkf[k] - rkf[m]) > tiny for m in picks):
                picks.append(k)
                if len(picks) == 3:
                    break
        x, nodes = rf[i], [rkf[k] for k in picks]
        w: list[float]
        if len(nodes) == 3 and min(nodes) <= x <= max(nodes):
            w = [math.prod((x - nodes[m]) / (nodes[k] - nodes[m]) for m in range(3) if m != k) for k in range(3)]
        elif len(nodes) >= 2 and (min(nodes[:2]) <= x <= max(nodes[:2])
                                  or abs(x - nodes[0]) <= abs(nodes[1] - nodes[0])):
            t = (x - nodes[0]) / (nodes[1] - nodes[0])
            w, picks = [1.0 - t, t, 0.0], picks[:2] + picks[:1]
        else:
            w, picks = [1.0, 0.0, 0.0], picks[:1] * 3
        rows[:, i], wgt[:, i] = picks, w
    return rows.reshape(-1), wgt.reshape(-1)


def _warm_pool(s: int, n_s: int, front: np.ndarray, front_bytes: bytes,
               n_wl: int) -> tuple[np.ndarray, np.ndarray, list, np.ndarray, np.ndarray, Any] | None:
    """The kept field points that may warm-start an aim of a lens with this front group and ``n_wl``
    wavelengths (the same layout, front group within 5 %, most recent first): their radii and
    azimuths ``[K]``, per kept map its coefficients of x and y stacked ``[n, 2·n_wl, T]``, where each
    map's rows start in ``[K]``, their lenses' entrance-pupil radii ``[K]`` and the maps' device; None
    when there is none. What each map contributes (:func:`_warm_entry`) and whether its front group is
    within 5 % of another are derived once, into its tag's last slot, so a call pays a loop over the
    kept maps and one array test per new lens."""
    layout = (s, n_s, n_wl, front.shape)
    same_layout = []
    unknown = []  # kept maps of other lenses not yet compared with this front group
    for coef_x, coef_y, other in reversed(_AIM_MAPS.values()):
        if other is None:
            continue
        kept = other[8]
        entry = kept.get("warm") or _warm_entry(other, coef_x, coef_y)
        if entry[0] != layout:
            continue
        same_layout.append((other, entry))
        if other[7] != front_bytes and front_bytes not in kept.setdefault("near", {}):
            unknown.append(other)
    if unknown:  # the 5 % test against every new lens at once
        ok = (np.abs(np.stack([o[2] for o in unknown]) - front) <= 0.05 * np.maximum(np.abs(front), 1e-3)).all(1)
        for o, near in zip(unknown, ok.tolist(), strict=True):
            if len(o[8]["near"]) > 64:
                o[8]["near"].clear()
            o[8]["near"][front_bytes] = near
    picked = [e for o, e in same_layout if o[7] == front_bytes or o[8]["near"][front_bytes]]
    if not picked:
        return None
    if len(picked) == 1:
        _, rae, C, device = picked[0]
        return rae[0], rae[1], [C], np.zeros(1, dtype=np.int64), rae[2], device
    rae = np.concatenate([e[1] for e in picked], 1)
    starts = np.cumsum([0] + [e[2].shape[0] for e in picked[:-1]])
    return rae[0], rae[1], [e[2] for e in picked], starts, rae[2], picked[0][3]


def _warm_entry(tag: tuple, coef_x: Tensor, coef_y: Tensor) -> tuple:
    """What a kept map offers a warm start, kept in its tag: its layout (stop, surfaces, wavelengths,
    front-group shape; ``None`` where it cannot serve), its field points' radii, azimuths and lens
    entrance-pupil radius ``[3, n]``, its x and y coefficients ``[n, 2W, T]`` (numpy) and device."""
    n = tag[5].size
    if coef_x.dim() != 3 or coef_x.shape[0] != n or tag[6].size != n:
        out: tuple = (None, None, None, None)
    else:
        cx, cy = coef_x.detach().cpu().numpy(), coef_y.detach().cpu().numpy()  # [n, W, T]
        rae = np.stack((np.hypot(tag[5], tag[6]), np.arctan2(tag[6], tag[5]), np.full(n, tag[3])))
        out = ((tag[0], tag[1], coef_x.shape[1], tag[2].shape), rae, np.concatenate((cx, cy), 1), coef_x.device)
    tag[8]["warm"] = out
    return out


@functools.lru_cache(maxsize=1)
def _monomial_powers() -> tuple[np.ndarray, np.ndarray]:
    """The powers (i, j) of each monomial u^i v^j in :func:`svblur.lenses.polynomials.monomials`' order."""
    i, j = (np.array(e) for e in monomial_exponents(_MAP_DEGREE))
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _monomial_values_numpy(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`svblur.lenses.polynomials.monomial_values` of the aiming map's degree on numpy arrays
    ``[..., T]``: the same power tables by repeated products (a running product, 1·u·u·…), the same
    final products, so equal to the last bit (tested); the tables stacked along a leading axis, so
    each power is one contiguous product (issue 23: a third fewer microseconds than a cumprod)."""
    d = _MAP_DEGREE
    shape = np.broadcast_shapes(u.shape, v.shape)
    pu, pv = np.empty((d + 1,) + shape), np.empty((d + 1,) + shape)
    pu[0] = pv[0] = 1.0
    pu[1], pv[1] = u, v
    for k in range(2, d + 1):
        np.multiply(pu[k - 1], u, out=pu[k])
        np.multiply(pv[k - 1], v, out=pv[k])
    i, j = _monomial_powers()
    return np.moveaxis(pu[i] * pv[j], 0, -1)


def _pupil_monomials_numpy(u: Tensor, v: Tensor) -> Tensor:
    """:func:`svblur.lenses.polynomials.monomials` of the aiming map's degree at pupil points ``u, v [R]``
    (CPU float64, no gradient), stacked ``[3R, T]`` (values, u and v derivatives): the power tables are
    torch's ``pow`` (its rounding), the gathers, products and masks numpy's: the same products in the same
    order, so the same values to the bit (tested); a new pupil's monomials without a dozen torch kernels
    that a process's first real-ray build would run for the first time (issue 21 item 3)."""
    d = _MAP_DEGREE
    pu = torch.stack([u**k for k in range(d + 1)], -1).numpy()  # [R, d + 1]
    pv = torch.stack([v**k for k in range(d + 1)], -1).numpy()
    i, j = _monomial_powers()
    out = np.empty((3,) + pu.shape[:-1] + (i.size,))
    np.multiply(pu[..., i], pv[..., j], out=out[0])
    np.multiply(i.astype(np.float64) * pu[..., np.maximum(i - 1, 0)], pv[..., j], out=out[1])
    np.multiply(j.astype(np.float64) * pu[..., i], pv[..., np.maximum(j - 1, 0)], out=out[2])
    out[1][..., i == 0] = 0.0  # torch.where(i > 0, ·, 0.0)'s values
    out[2][..., j == 0] = 0.0
    return torch.from_numpy(out.reshape((-1, i.size)))


def _fitted_aim_numpy(coef_x: np.ndarray, coef_y: np.ndarray, Vcat: np.ndarray,
                      nr: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_aim_real_mapped`'s fitted map alone (``refine=False``, no gradient: what kernels
    take) on numpy arrays: the same products and Jacobian, a third of the tensor path's cost on a
    single kernel's pupil (issue 23). The Jacobian is formed in place (the same arithmetic: a smaller
    working set for a process's first trace to fault in, issue 21). (One product per block of ``Vcat``
    would give contiguous blocks without copies, but BLAS rounds a product of a third of the width
    differently in places.)"""
    lead, vt = coef_x.shape[:-1], Vcat.T
    # one 2-D product each (numpy's stacked matmul loops over the leading dims)
    out_x = (coef_x.reshape(-1, coef_x.shape[-1]) @ vt).reshape(lead + (-1,))  # [..., 3R]
    out_y = (coef_y.reshape(-1, coef_y.shape[-1]) @ vt).reshape(lead + (-1,))
    ax, axu, axv = out_x[..., :nr], out_x[..., nr:2 * nr], out_x[..., 2 * nr:]
    ay, ayu, ayv = out_y[..., :nr], out_y[..., nr:2 * nr], out_y[..., 2 * nr:]
    jac = axu * ayv
    jac -= axv * ayu
    np.abs(jac, out=jac)
    good = jac > 1e-12
    jac[~good] = 0.0  # np.where(good, |det|, 0)'s values
    return (torch.from_numpy(np.ascontiguousarray(ax)), torch.from_numpy(np.ascontiguousarray(ay)),
            torch.from_numpy(good), torch.from_numpy(jac))


def _control_aim_numpy(system: RaySystem, par: ParaxialData, index: Tensor, ox: Tensor, oy: Tensor, nd: int,
                       shape: torch.Size, warm: bool, tag: tuple | None = None) -> tuple[Tensor, ...] | None:
    """:func:`_aim_real_mapped`'s control-set aim and fit on numpy arrays end to end, where the numpy
    trace applies (:func:`_numpy_beam`; the caller holds no gradient): the fitted map's coefficients
    ``(coef_x, coef_y) [..., T]`` as tensors, ``()`` where a control ray cannot be aimed, None where
    this path does not apply. The iteration of :func:`_aim_real` (``exact_jacobian=False``,
    ``tol=1e-10``: a forward-difference Jacobian at the start, Broyden's updates after it), from the
    kept maps' aim where ``warm`` and one fits (:func:`_warm_start_numpy`), else (or where a warm start's
    rays do not all converge) from the paraxial aim; its partial traces by :func:`_numpy_front_trace`.
    What a kernel at a new field point pays for its aim, without the tensor round trips (issue 23)."""
    fast = _numpy_stop_hit(system, par, index, ox, oy, nd)
    if fast is None:
        return None
    cu, cv, _ = _control_set_numpy()
    R = float(par.entrance_pupil_radius)
    rs = abs(float(par.stop_radius))
    tx, ty = rs * cu, rs * cv
    h = 1e-7 * max(R, 1e-6)
    start = _warm_start_numpy(system, par, shape, ox, oy, tag) if warm else None
    out = None
    if start is not None:
        out = _broyden_numpy(fast, start[0], start[1], tx, ty, h, R, rs, 12, 1e-10)
    if out is None or not _converged(out, rs):
        # the paraxial start, in the shape the tensor path gives it (the iteration of :func:`_aim_real`)
        zero = np.zeros(np.broadcast_shapes(ox.shape[:-1], oy.shape[:-1]) + (1,))
        out = _broyden_numpy(fast, tx * (R / rs) + zero, ty * (R / rs) + zero, tx, ty, h, R, rs, 12, 1e-10)
        if not _converged(out, rs):
            return ()
    ax, ay = np.broadcast_arrays(out[0], out[1])
    # the fit by torch's product, as the tensor path forms it: its sums' rounding, so a cold aim's map is
    # the tensor path's to the bit (the pseudo-inverse's large entries make the order show at 1e-12)
    pinv_t = _control_set()[2]
    return torch.from_numpy(np.ascontiguousarray(ax)) @ pinv_t.T, torch.from_numpy(np.ascontiguousarray(ay)) @ pinv_t.T


def _converged(out: tuple[np.ndarray, ...], rs: float) -> bool:
    """Whether every ray of a numpy :func:`_broyden` result arrived, with a usable Jacobian, within
    1e-8·r_stop of its target (:func:`_aim_real`'s test)."""
    _, _, ok0, good, _, err = out
    return bool((ok0 & good & (err < 1e-8 * max(rs, 1e-6))).all())


@functools.lru_cache(maxsize=1)
def _control_set_numpy() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_control_set` as numpy arrays (read-only copies: internal constants)."""
    out = tuple(t.numpy().copy() for t in _control_set())
    for a in out:
        a.flags.writeable = False
    return out


def _weights_numpy(ray_reason: np.ndarray, pw: Tensor, jac: Tensor,
                   shape: torch.Size) -> tuple[np.ndarray, np.ndarray, np.ndarray, Tensor]:
    """:func:`_weights` on the numpy trace's reasons: validity, reasons and weights as arrays, the lost
    fraction a tensor. The two sums stay torch's (their prefix property, see :func:`_weights`), so the
    values are the same bit for bit; the masks are formed only where some ray was lost."""
    w0_t = (pw * jac[..., 1:] if jac.dim() > 0 else pw).detach().expand(shape[:-1] + (pw.numel(),))
    total0 = w0_t.sum(-1)
    valid_all = ray_reason == 0
    if valid_all.all():  # every ray arrived: w = w0 and its total is total0's
        t0 = total0.numpy()
        weight = w0_t.numpy() / (np.where(t0 > 0, t0, 1.0) if t0.size and t0.min() <= 0 else t0)[..., None]
        lost = torch.zeros_like(total0) if t0.size == 0 or t0.min() > 0 else torch.where(total0 > 0, 0.0, 1.0)
        return valid_all[..., 1:], ray_reason[..., 1:], weight, lost  # t/t = 1 exactly: lost 0 where t > 0
    valid = valid_all[..., 1:] & valid_all[..., :1]
    reason = np.where(valid_all[..., 1:] & ~valid, _NP_CODES[4], ray_reason[..., 1:])
    w = torch.where(torch.from_numpy(valid), w0_t, 0.0)
    total = w.sum(-1, keepdim=True)
    weight_t = w / torch.where(total > 0, total, 1.0)
    lost = 1.0 - total[..., 0] / torch.where(total0 > 0, total0, 1.0)
    return valid, reason, weight_t.numpy(), lost


def _np_addcmul(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``torch.addcmul`` of numpy arrays: a + b·c."""
    return a + b * c
