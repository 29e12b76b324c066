"""Real-ray PSF kernels of any sequential system: decentred, tilted, folded, anamorphic (issue 19).

:func:`general_ray_kernels` is what :class:`svblur.PSFField` computes at its nodes for a
prescription that is not rotationally symmetric (:attr:`svblur.Prescription.rotationally_symmetric`
False). It is the symmetric real-ray kernel (:mod:`svblur.psf.real_rays`, docs/real_rays.md) with
the general tracer (:mod:`svblur.lenses.general_trace`) underneath:

1. the same coarse polar pupil (:func:`~svblur.psf.real_rays.polar_pupil`, size from the spot by
   :func:`~svblur.psf.real_rays.coarse_map_size`) is aimed at the real stop for every node at once,
   per wavelength (:func:`svblur.lenses.general_trace.aim_pupil`: the stop-local target
   ``(r_x px, r_y py)``, the stop semi-axes of :func:`~svblur.lenses.general_trace.first_order`),
   and traced to the image plane, whose own frame gives the ray's sensor point (x, y);
2. each ray weighs its pupil weight times ``1/|det ∂(stop x, y)/∂a|`` (light uniform over the
   launch plane normal to the beam for an object at infinity, uniform in the direction slopes for a
   finite one), normalised over the rays that arrive;
3. the ray map is interpolated and splatted exactly as for a symmetric lens (the same fine map and
   the one splatting rule, :func:`svblur.psf.rays.rasterize_spots`), so a symmetric system gives the
   symmetric field's kernels.

Field points are ``u = (tan θx, tan θy)`` (direction ∝ (u_x, u_y, 1)) for an object at infinity,
the object point (mm) otherwise; kernel centres are sensor points (mm) in the image plane's frame.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import check_supersample
from .._constants import AIM_TOLERANCE
from ..lenses.general_trace import GeneralSystem, aim_pupil, first_order, general_system, launch_rays
from ..lenses.general_trace import trace_general_rays as _trace
from ..lenses.prescription import Prescription
from ._pixel import check_size
from .rays import rasterize_spots
from .real_rays import _upsample_ray_map, coarse_map_size, fine_map_size, polar_pupil

__all__ = ["GeneralRayInfo", "general_ray_kernels", "general_spot_moments", "field_directions"]

#: Fine-map points alive at once when splatting (chunked over kernels beyond this).
_POINTS_PER_CHUNK = 1 << 20


class GeneralRayInfo(NamedTuple):
    """What :func:`general_ray_kernels` computed besides the kernels (float64, ``[n]`` per kernel).

    mean_px : ``[n, 2]`` spot centroid offset from the kernel centre (px); cov_px : ``[n, 2, 2]``
    spot covariance (px², before pixel integration); lost : ``[n]`` (spectrally weighted) fraction
    of the light dropped; n_radial, n_angular : the traced pupil.
    """

    mean_px: Tensor
    cov_px: Tensor
    lost: Tensor
    n_radial: int
    n_angular: int


class _Traced(NamedTuple):
    """The traced ray map in the shapes :func:`svblur.psf.real_rays._upsample_ray_map` reads
    (``[n, W, R]``; ``lost [n, W]``)."""

    x: Tensor
    y: Tensor
    valid: Tensor
    weight: Tensor
    lost: Tensor


def field_directions(system: GeneralSystem, u: Tensor) -> tuple[Tensor, Tensor]:
    """``trace_general``'s field pair from ``u [..., 2]``: angles (degrees) of tan θ = u for an object
    at infinity, the object point (mm) otherwise."""
    if math.isinf(system.object_distance):
        return torch.rad2deg(torch.atan(u[..., 0])), torch.rad2deg(torch.atan(u[..., 1]))
    return u[..., 0], u[..., 1]


def _trace_pupil(system: GeneralSystem, field: tuple[Tensor, Tensor], stop_radius: tuple[float, float],
                 nr: int, na: int) -> _Traced:
    """The polar pupil aimed and traced from ``field`` ``[n]`` at every wavelength of ``system``."""
    px, py, pw = polar_pupil(nr, na)
    rx, ry = stop_radius
    target = torch.stack((rx * px, ry * py), -1)
    target = torch.cat((torch.zeros(1, 2, dtype=torch.float64), target))  # ray 0: the chief ray
    xs, ys, vs, ws, ls = [], [], [], [], []
    n = field[0].shape[0]
    for w in range(system.wavelengths.numel()):
        aim = aim_pupil(system, field, target, wavelength=w, scale=max(rx, ry), tolerance=AIM_TOLERANCE)
        f = (field[0].reshape(n, 1), field[1].reshape(n, 1))
        rays = launch_rays(system, f, aim.a)
        rays = rays._replace(reason=torch.where(aim.ok, rays.reason, torch.full_like(rays.reason, 4)))
        with torch.no_grad():
            tr = _trace(system, rays, wavelength=w)
        valid = tr.valid[:, 1:]
        jac = 1.0 / aim.det[:, 1:].abs().clamp_min(1e-300)
        full = pw * jac
        wt = torch.where(valid, full, torch.zeros_like(full))
        tot = wt.sum(-1, keepdim=True)
        xs.append(tr.x[:, 1:])
        ys.append(tr.y[:, 1:])
        vs.append(valid)
        ws.append(wt / torch.where(tot > 0, tot, torch.ones_like(tot)))
        ls.append(1.0 - tot[:, 0] / full.sum(-1))
    return _Traced(*(torch.stack(t, 1) for t in (xs, ys, vs, ws, ls)))


def _moments(tr: _Traced, ww: Tensor, cx: Tensor, cy: Tensor, p: float) -> tuple[Tensor, Tensor, Tensor]:
    """Spectrally weighted centroid offset (px) ``[n, 2]``, covariance ``[n, 2, 2]`` and lost light ``[n]``."""
    w = tr.weight * ww[:, None]
    tot = w.sum((-1, -2))
    ts = torch.where(tot > 0, tot, torch.ones_like(tot))
    X = (tr.x - cx[:, None, None]) / p
    Y = (tr.y - cy[:, None, None]) / p
    mx, my = (w * X).sum((-1, -2)) / ts, (w * Y).sum((-1, -2)) / ts
    dx, dy = X - mx[:, None, None], Y - my[:, None, None]
    sxx, sxy, syy = ((w * a * b).sum((-1, -2)) / ts for a, b in ((dx, dx), (dx, dy), (dy, dy)))
    cov = torch.stack((torch.stack((sxx, sxy), -1), torch.stack((sxy, syy), -1)), -2)
    lost = 1.0 - ((1.0 - tr.lost) * ww).sum(-1)
    return torch.stack((mx, my), -1), cov, lost


def _system_and_weights(lens: Prescription | GeneralSystem, spectrum: Any) -> tuple[GeneralSystem, Tensor]:
    if spectrum is None:
        system = general_system(lens)
        ww = torch.as_tensor(getattr(lens, "wavelength_weights", None) or [1.0] * system.wavelengths.numel(),
                             dtype=torch.float64)
    else:
        if not isinstance(lens, Prescription):
            raise ValueError("spectrum= needs a Prescription (a GeneralSystem has fixed wavelengths)")
        wl, ww = spectrum
        system = general_system(lens, torch.as_tensor(wl, dtype=torch.float64).reshape(-1))
        ww = torch.as_tensor(ww, dtype=torch.float64).reshape(-1)
        if ww.shape != system.wavelengths.shape or not float(ww.sum()) > 0 or bool((ww < 0).any()):
            raise ValueError("spectrum weights must match the wavelengths, be >= 0 and have a positive sum")
    return system, ww / ww.sum()


def general_spot_moments(
    lens: Prescription | GeneralSystem, u: Tensor, center: Tensor, pixel_pitch: float, *,
    spectrum: tuple[Sequence[float] | Tensor, Sequence[float] | Tensor] | None = None,
    n_radial: int = 6, n_angular: int = 12, stop_radius: tuple[float, float] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Spot centroid offset (px) from ``center``, covariance (px²) and lost light of a small pupil
    at field points ``u [n, 2]`` (what the field's settings probe)."""
    system, ww = _system_and_weights(lens, spectrum)
    rs = _stop_radius(lens, system, stop_radius)
    tr = _trace_pupil(system, field_directions(system, u), rs, n_radial, n_angular)
    return _moments(tr, ww, center[:, 0], center[:, 1], pixel_pitch)


def _stop_radius(lens: Any, system: GeneralSystem, stop_radius: tuple[float, float] | None) -> tuple[float, float]:
    if stop_radius is not None:
        return float(stop_radius[0]), float(stop_radius[1])
    fo = first_order(system, entrance=lens if isinstance(lens, Prescription) else None)
    return float(fo.stop_radius[0]), float(fo.stop_radius[1])


def general_ray_kernels(
    lens: Prescription | GeneralSystem, u: Tensor, center: Tensor, pixel_pitch: float, size: int, *,
    spectrum: tuple[Sequence[float] | Tensor, Sequence[float] | Tensor] | None = None,
    dtype: torch.dtype = torch.float32, supersample: int | None = None, n_radial: int | None = None,
    n_angular: int | None = None, stop_radius: tuple[float, float] | None = None,
) -> tuple[Tensor, GeneralRayInfo]:
    """Pixel-integrated real-ray PSF kernels of any sequential system (module docstring).

    Parameters
    ----------
    lens : Prescription or GeneralSystem
        One lens (no batch); frames, mirrors, biconics, toroids and apertures allowed.
    u : Tensor ``[n, 2]``
        Field points: ``(tan θx, tan θy)`` (object at infinity) or the object point (mm).
    center : Tensor ``[n, 2]``
        Sensor point (mm, image-plane frame) of each kernel's centre pixel.
    pixel_pitch : float
        mm, > 0.
    size : int
        Kernel side K; pixel (i, j) covers ``center + ((j − K//2)p, (i − K//2)p)``.
    spectrum : (wavelengths, weights), optional
        Default: the prescription's wavelengths and ``wavelength_weights``.
    dtype, supersample, n_radial, n_angular
        As :func:`svblur.psf.real_rays.real_ray_kernel`.
    stop_radius : (r_x, r_y), optional
        Stop semi-axes the pupil fills; default :func:`~svblur.lenses.general_trace.first_order`'s.

    Returns
    -------
    kernels ``[n, K, K]`` (each summing to 1) and a :class:`GeneralRayInfo`.

    Raises
    ------
    ValueError
        Bad shapes, a non-positive pitch, a field point whose every ray is lost.
    """
    size = check_size(size)
    if supersample is not None:
        check_supersample("supersample", supersample, size)
    if not (isinstance(pixel_pitch, (int, float)) and math.isfinite(pixel_pitch) and pixel_pitch > 0):
        raise ValueError(f"pixel_pitch must be a finite number > 0 (mm), got {pixel_pitch!r}")
    u = torch.as_tensor(u, dtype=torch.float64)
    center = torch.as_tensor(center, dtype=torch.float64)
    if u.ndim != 2 or u.shape[-1] != 2 or center.shape != u.shape:
        raise ValueError(f"u and center must both have shape [n, 2], got {tuple(u.shape)} and {tuple(center.shape)}")
    system, ww = _system_and_weights(lens, spectrum)
    rs = _stop_radius(lens, system, stop_radius)
    field = field_directions(system, u)
    cx, cy = center[:, 0], center[:, 1]
    nr, na = coarse_map_size(0.0, n_radial, n_angular)
    tr = _trace_pupil(system, field, rs, nr, na)
    _, cov0, _ = _moments(tr, ww, cx, cy, pixel_pitch)
    spread = float(torch.sqrt((cov0[..., 0, 0] + cov0[..., 1, 1]).clamp_min(0)).max()) if cov0.numel() else 0.0
    if coarse_map_size(spread, n_radial, n_angular) != (nr, na):
        nr, na = coarse_map_size(spread, n_radial, n_angular)
        tr = _trace_pupil(system, field, rs, nr, na)
    mean, cov, lost = _moments(tr, ww, cx, cy, pixel_pitch)
    if bool((lost >= 1.0 - 1e-12).any()):
        k = int(lost.argmax())
        raise ValueError(f"no ray of field point u = ({float(u[k, 0]):.4g}, {float(u[k, 1]):.4g}) reaches the "
                         "sensor (vignetted, missed or totally reflected): there is no kernel; check the "
                         "apertures, the frames and the field")
    fr, fa = fine_map_size(spread)
    n, nw = u.shape[0], system.wavelengths.numel()
    chunk = max(1, _POINTS_PER_CHUNK // (fr * fa * nw))
    ks = []
    for i in range(0, n, chunk):
        sl = slice(i, i + chunk)
        part = _Traced(*(t[sl] for t in tr))
        fx, fy, fw = _upsample_ray_map(part, nr, na, fr, fa)  # type: ignore[arg-type]
        w = (fw * ww[:, None]).reshape(fw.shape[0], -1)
        xs = (fx.reshape(w.shape) - cx[sl, None]) / pixel_pitch
        ys = (fy.reshape(w.shape) - cy[sl, None]) / pixel_pitch
        ks.append(rasterize_spots(xs, ys, w, size, supersample=supersample))
    kern = torch.cat(ks, 0).to(dtype)
    return kern, GeneralRayInfo(mean, cov, lost, nr, na)
