"""Real-ray PSF kernels of a prescription: exact rays traced, their ray map interpolated, splatted.

``real_ray_kernel`` is what ``psf_kernel(prescription, ..., model="real_rays")`` computes:

1. a coarse polar pupil (:func:`polar_pupil`: ρ uniform in [0, 1], r = sin(πρ/2), axis and rim
   included; size from the spot by :func:`coarse_map_size`) is traced exactly through the lens
   (:func:`svblur.lenses.raytrace.trace_rays`, real or paraxial aiming);
2. the ray map (sensor position against pupil position, a smooth function) is interpolated
   bicubically onto a fine midpoint grid (:func:`fine_map_size`: ~0.5 px between points on the
   spot's 3σ ring; bilinear over arrived neighbours only next to a loss);
3. the fine points, weighted by r·dr/dρ, the aiming Jacobian and their wavelength's weight, are
   splatted bilinearly on an s×s sub-pixel grid and summed per pixel
   (:func:`svblur.psf.rays.rasterize_spots`, the ``model="rays"`` rule).

Rays the lens drops (vignetting, TIR, misses) carry no light; the kernel is renormalised to unit
sum and ``RealRayInfo.lost`` says how much was lost. Polychromatic light: ``Σ_λ w_λ h_λ`` with
the prescription's ``wavelength_weights`` (or a given ``spectrum``), each wavelength carrying the
light that arrived. Noise (relative L1 against 320 000 densely traced rays, :func:`kernel_noise`):
0.2–0.5 % on the Cooke triplet at 2–5 µm pixels (docs/real_rays.md).
"""
from __future__ import annotations

import functools
import math
import warnings
from typing import Any, Literal, NamedTuple, overload

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    as_float64,
    broadcast_shapes,
    check_choice,
    check_range,
    check_ray_count,
    check_supersample,
    finite_float64,
    user_stacklevel,
)
from .._constants import AIM_TOLERANCE
from ..lenses.prescription import Prescription
from ..lenses.raytrace import RaySystem, RayTrace, ray_system, trace_rays
from ..lenses.vignetting import apply_vignetting  # a lens file's vignetting factors (a no-op without)
from ._pixel import check_size
from .rays import _NUMPY_SPLAT_MAX_RAYS, DEFAULT_RAY_SUPERSAMPLE, _rasterize, _splat_fine_numpy
from .registry import is_prescription as _is_prescription

__all__ = [
    "RealRayInfo", "real_ray_kernel", "real_ray_spots", "kernel_noise", "correlation", "prescription_kernel",
    "is_prescription", "polar_pupil", "fine_map_size", "coarse_map_size", "LostLightWarning", "LOST_LIGHT_WARNING",
    "check_lost_light",
]

_RAYS_PER_CHUNK = 1 << 20
#: Real-aiming tolerance of kernel rays (× r_stop): a pupil sample 1e-4 off its place moves its ray by
#: 1e-4 of the spot size, far below the kernel noise; the fitted aiming map (≈1e-5) meets it unrefined.
# AIM_TOLERANCE: svblur/_constants.py (one home, shared with psf/real_pupil.py)

#: Spacing (px) of the interpolated ray map on the spot's 3σ ring.
FINE_SPACING_PX = 0.5


class RealRayInfo(NamedTuple):
    """What :func:`real_ray_kernel` computed besides the kernels (``batch`` shapes, float64).

    model : "real_rays"; mean_px : ``[*batch, 2]`` spot centroid offset from the kernel centre (px);
    cov_px : ``[*batch, 2, 2]`` spot covariance (px², before pixel integration); lost : ``[*batch]``
    fraction of the (spectrally weighted) light dropped; chief_x, chief_y : ``[*batch]`` the real
    chief ray at the primary wavelength (mm); center_x, center_y : the kernel centres (mm);
    n_radial, n_angular : the pupil quadrature; ray_aiming : str.
    """

    model: str
    mean_px: Tensor
    cov_px: Tensor
    lost: Tensor
    chief_x: Tensor
    chief_y: Tensor
    center_x: Tensor
    center_y: Tensor
    n_radial: int
    n_angular: int
    ray_aiming: str


def _spectral_system(lens: object, wavelength: object | None, spectrum: Any) -> RaySystem:
    """The RaySystem at one wavelength, a given (wavelengths, weights) spectrum, or the lens's own."""
    if wavelength is not None and spectrum is not None:
        raise ValueError("give wavelength= or spectrum=, not both")
    if isinstance(lens, RaySystem):
        if wavelength is None and spectrum is None:
            return lens
        raise ValueError("wavelength/spectrum need a Prescription (a RaySystem has fixed indices)")
    if wavelength is not None:
        lam = check_range("wavelength", as_float64("wavelength", wavelength).reshape(-1), low=0.0, low_inclusive=False)
        return ray_system(lens, lam)
    if spectrum is not None:
        wl, ww = spectrum
        lam = check_range("spectrum wavelengths", as_float64("spectrum", wl).reshape(-1), low=0.0, low_inclusive=False)
        w = check_range("spectrum weights", as_float64("spectrum", ww).reshape(-1), low=0.0)
        if w.shape != lam.shape or not float(w.sum()) > 0:
            raise ValueError("spectrum weights must match the wavelengths and have a positive sum")
        return ray_system(lens, lam)._replace(wavelength_weights=w / w.sum())
    return ray_system(lens)


def _spot_moments(tr: RayTrace, cx: Tensor, cy: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Spectrally weighted centroid offset (px) ``[*batch, 2]``, covariance ``[*batch, 2, 2]`` and lost light.

    Two passes (the centroid, then the moments about it) as two matrix products over the rays of all
    wavelengths: a dozen tensor operations, which is what a single kernel pays for (issue 23); on
    numpy arrays (the same products, ~1e-16) for a float64 trace without gradients on the CPU."""
    ww = tr.wavelength_weights
    parts = (tr.x, tr.y, tr.weight, tr.lost, ww, cx, cy, p)
    if (tr.x.device.type == "cpu" and all(t.dtype == torch.float64 and not t.requires_grad for t in parts)):
        return _spot_moments_numpy(*(t.numpy() for t in parts))
    lead = tr.x.shape[:-2]
    w = (tr.weight * ww[:, None]).reshape(lead + (1, -1))  # [*batch, 1, W·R]; each wavelength sums to its weight
    tot = w.sum(-1, keepdim=True)
    w = w / torch.where(tot > 0, tot, 1.0)
    XY = ((torch.stack((tr.x, tr.y), -3) - torch.stack((cx, cy), -1)[..., None, None])
          / p[..., None, None, None]).reshape(lead + (2, -1))  # [*batch, 2, W·R]
    m = XY @ w.transpose(-1, -2)  # [*batch, 2, 1]
    d = XY - m
    cov = (d * w) @ d.transpose(-1, -2)
    lost = 1.0 - ((1.0 - tr.lost) * ww).sum(-1)
    return m[..., 0], cov, lost


def _spot_moments_numpy(x: np.ndarray, y: np.ndarray, weight: np.ndarray, lost: np.ndarray, ww: np.ndarray,
                        cx: np.ndarray, cy: np.ndarray, p: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_spot_moments` on numpy arrays (the trace ``[*batch, W, R]``, the centres and pitch
    ``[*batch]``)."""
    lead = x.shape[:-2]
    w = (weight * ww[:, None]).reshape(lead + (1, -1))
    tot = w.sum(-1, keepdims=True)
    w = w / np.where(tot > 0, tot, 1.0)
    XY = ((np.stack((x, y), -3) - np.stack((cx, cy), -1)[..., None, None])
          / p[..., None, None, None]).reshape(lead + (2, -1))
    m = XY @ np.swapaxes(w, -1, -2)
    d = XY - m
    cov = (d * w) @ np.swapaxes(d, -1, -2)
    lost_w = 1.0 - ((1.0 - lost) * ww).sum(-1)
    return torch.from_numpy(m[..., 0]), torch.from_numpy(cov), torch.from_numpy(lost_w)


def real_ray_spots(
    lens: object, x: object, y: object, *, plane: str = "focused", ray_aiming: str = "real",
    wavelength: object | None = None, spectrum: Any = None, n_radial: int = 12, n_angular: int = 24,
) -> RayTrace:
    """The traced rays behind a real-ray kernel (a thin wrapper of :func:`trace_rays` with the
    spectrum resolved as :func:`real_ray_kernel` does)."""
    sysm = _spectral_system(lens, wavelength, spectrum)
    return trace_rays(sysm, x, y, plane=plane, ray_aiming=ray_aiming, n_radial=n_radial, n_angular=n_angular)


@overload
def real_ray_kernel(
    lens: object,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: object | None = None,
    spectrum: Any = None,
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
    return_info: Literal[False] = False,
) -> Tensor: ...


@overload
def real_ray_kernel(
    lens: object,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: object | None = None,
    spectrum: Any = None,
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
    return_info: Literal[True],
) -> tuple[Tensor, RealRayInfo]: ...


@overload
def real_ray_kernel(
    lens: object,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: object | None = None,
    spectrum: Any = None,
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
    return_info: bool = False,
) -> Tensor | tuple[Tensor, RealRayInfo]: ...


def real_ray_kernel(
    lens: object,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: object | None = None,
    spectrum: Any = None,
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
    return_info: bool = False,
) -> Tensor | tuple[Tensor, RealRayInfo]:
    """Pixel-integrated real-ray PSF kernels of a prescription at field points.

    Parameters
    ----------
    lens : Prescription or RaySystem
    x, y : float or Tensor
        Field points (mm): the ideal image point on the Gaussian image plane (``plane="focused"``)
        or the paraxial chief ray's sensor point (``plane="sensor"``); broadcast with the lens batch.
    pixel_pitch : float or Tensor (mm, > 0)
    size : int
        Kernel side K; pixel (i, j) covers the sensor point ``center + ((j − K//2)p, (i − K//2)p)``.
    center : (cx, cy), optional
        Sensor point (mm) of the centre pixel; default the paraxial chief ray's sensor point, as
        for a :class:`svblur.Lens` (so the kernel's offset shows real distortion and coma).
    ray_aiming : {"real", "paraxial"}
    wavelength : float, optional
        Monochromatic kernel at this wavelength (mm) instead of the prescription's spectrum.
    spectrum : (wavelengths, weights), optional
        A spectrum (mm, non-negative weights), e.g. one channel of
        :func:`svblur.psf.spectrum.rgb_response`.
    dtype : torch.dtype, optional
        Of the kernels (default that of ``x`` if a floating tensor, else the default dtype).
    supersample, n_radial, n_angular : optional
        Sub-pixel factor (default 4) and pupil quadrature (default from the spot size).
    return_info : bool
        Also return a :class:`RealRayInfo`.

    Returns
    -------
    Tensor ``batch + (K, K)`` (non-negative, each summing to 1), and the info with ``return_info``.

    Raises
    ------
    TypeError, ValueError
        Bad lens, pitch, size, centre, ``plane``, ``ray_aiming``, wavelength or spectrum.
    """
    size = check_size(size)
    if supersample is not None:  # bounded with the kernel size (svblur/_checks.py)
        check_supersample("supersample", supersample, size)
    check_choice("ray_aiming", ray_aiming, ("real", "paraxial"))
    check_choice("plane", plane, ("focused", "sensor"))
    if dtype is None:
        dtype = x.dtype if isinstance(x, Tensor) and x.is_floating_point() else torch.get_default_dtype()
    sysm = _spectral_system(lens, wavelength, spectrum)
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch), low=0.0, low_inclusive=False)
    xt, yt = finite_float64("x", x), finite_float64("y", y)
    try:
        field_batch = broadcast_shapes(sysm.batch_shape, xt.shape, yt.shape)
    except RuntimeError as err:
        raise ValueError(f"x {tuple(xt.shape)}, y {tuple(yt.shape)} and the lens batch "
                         f"{tuple(sysm.batch_shape)} must broadcast") from err
    shapes = [field_batch, p.shape]
    if center is not None:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = finite_float64("center[0]", center[0])
        cy = finite_float64("center[1]", center[1])
        shapes += [cx.shape, cy.shape]
    try:
        batch = broadcast_shapes(*shapes)
    except RuntimeError as err:
        raise ValueError(f"pixel_pitch {tuple(p.shape)} and center must broadcast with the field batch "
                         f"{tuple(field_batch)}") from err
    sysm_full, X, Y = _flat_field(sysm, xt, yt, batch)
    # The smallest pupil first: it gives the paraxial centres and the spot size that sets the ray
    # count, and it is the kernel's own trace whenever the spot asks for no more (no separate probe).
    nr, na = coarse_map_size(0.0, n_radial, n_angular)
    tr_all = apply_vignetting(lens, _trace_map(sysm_full, X, Y, plane, ray_aiming, nr, na))
    if center is None:
        cx, cy = tr_all.paraxial_x.reshape(field_batch), tr_all.paraxial_y.reshape(field_batch)
    cxb, cyb, pb = (t if t.shape == batch else t.expand(batch) for t in (cx, cy, p))
    # the kernels' centres and pitch [n] (the paraxial points are flat already)
    flat = ((tr_all.paraxial_x, tr_all.paraxial_y) if center is None and field_batch == batch
            else (cxb.reshape(-1), cyb.reshape(-1))) + (pb.reshape(-1),)
    moments: tuple[Tensor, Tensor, Tensor] | None = _spot_moments(tr_all, *flat)
    cov0 = moments[1].detach().cpu().numpy()  # type: ignore[index]  # (numpy: a single kernel's few values)
    spread = float(np.sqrt(np.maximum(cov0[..., 0, 0] + cov0[..., 1, 1], 0.0)).max()) if cov0.size else 0.0
    if coarse_map_size(spread, n_radial, n_angular) != (nr, na):
        nr, na = coarse_map_size(spread, n_radial, n_angular)
        tr_all = apply_vignetting(lens, _trace_map(sysm_full, X, Y, plane, ray_aiming, nr, na))
        moments = None  # of the finer trace, in _traced_kernels
    kern, info = _traced_kernels(tr_all, sysm.wavelengths.numel(), cxb, cyb, flat, batch, size, ray_aiming, nr, na,
                                 supersample, spread, moments)
    check_lost_light(sysm, xt, yt, info.lost.detach(), plane=plane, ray_aiming=ray_aiming, what="real_rays")
    kern = kern.to(dtype)
    return (kern, info) if return_info else kern


#: Fraction of the light lost at a field point above which a kernel warns (:func:`check_lost_light`).
LOST_LIGHT_WARNING = 0.5


class LostLightWarning(UserWarning):
    """Most of the light of some field point does not reach the sensor (vignetting, TIR, misses)."""


def _clipping_surface(sysm: RaySystem, x: Tensor, y: Tensor, plane: str, ray_aiming: str) -> tuple[int, float]:
    """The surface (0-based) that alone clips most of the beam of one field point, and that fraction:
    each semi-diameter in turn is the only one applied (a coarse 6 × 12 pupil per surface)."""
    n = sysm.n_surfaces
    best, frac = -1, 0.0
    for i in range(n):
        only = torch.full_like(sysm.semi_diameter, math.inf)
        only[..., i] = sysm.semi_diameter[..., i]
        if not bool(torch.isfinite(only[..., i]).any()):
            continue
        tr = trace_rays(sysm._replace(semi_diameter=only), x, y, plane=plane, ray_aiming=ray_aiming,
                        n_radial=6, n_angular=12)
        lost = float((tr.lost * tr.wavelength_weights).sum(-1).max())
        if lost > frac:
            best, frac = i, lost
    return best, frac


def check_lost_light(sysm: RaySystem, x: Tensor, y: Tensor, lost: Tensor, *, plane: str, ray_aiming: str,
                     what: str) -> None:
    """Refuse kernels of field points that lose all their light; warn once when one loses most of it.

    ``lost`` is the spectrally weighted fraction per kernel (``[*batch]``). The message names the
    worst field point, the reasons the rays were dropped and the surface that alone clips most.

    Raises
    ------
    ValueError
        Every ray of some field point is lost (the kernel would be a renormalised nothing).

    Warns
    -----
    LostLightWarning
        More than ``LOST_LIGHT_WARNING`` of the light of some field point is lost.
    """
    if lost.numel() == 0:
        return
    worst = float(lost.max())
    if worst <= LOST_LIGHT_WARNING:
        return
    flat = lost.reshape(-1)
    k = int(flat.argmax())
    fx = x.detach().expand(lost.shape).reshape(-1)[k]
    fy = y.detach().expand(lost.shape).reshape(-1)[k]
    lens1 = _squeeze_system(sysm) if math.prod(sysm.batch_shape) <= 1 else _index_system(
        _expand_system(sysm, lost.shape), k)
    with torch.no_grad():
        reasons = trace_rays(lens1, fx, fy, plane=plane, ray_aiming=ray_aiming, n_radial=6, n_angular=12).lost_counts()
        surf, frac = _clipping_surface(lens1, fx, fy, plane, ray_aiming)
    why = ", ".join(f"{v} {k_}" for k_, v in reasons.items() if v) or "no probe ray dropped"
    where = (f"surface {surf + 1} clips the most (its semi-diameter "
             f"{float(lens1.semi_diameter[..., surf].reshape(-1)[0]):.4g} mm alone drops {100 * frac:.3g} %)"
             if surf >= 0 else "no single semi-diameter explains it")
    n_bad = int((flat > LOST_LIGHT_WARNING).sum())
    msg = (f"{what}: {100 * worst:.4g} % of the light of field point ({float(fx):.4g}, {float(fy):.4g}) mm is lost "
           f"before the sensor ({why} of a 6x12 probe pupil); {where}")
    if worst >= 1.0 - 1e-12:
        raise ValueError(msg + ". No ray arrives, so there is no kernel: check the semi-diameters and the field")
    warnings.warn(f"{msg}; {n_bad} of {flat.numel()} kernels lose more than {LOST_LIGHT_WARNING:.0%} (each is "
                  "renormalised to unit sum; info.lost has the fractions)", LostLightWarning,
                  stacklevel=user_stacklevel())


def _radius_of(rho: Tensor) -> tuple[Tensor, Tensor]:
    """Pupil radius r = sin(πρ/2) of the map coordinate ρ ∈ [0, 1] and dr/dρ: nodes uniform in ρ crowd
    toward the rim, where the aberrations (∝ r³, r⁵) change fastest; r is odd in ρ, so the map stays
    smooth through the axis."""
    return torch.sin(0.5 * math.pi * rho), 0.5 * math.pi * torch.cos(0.5 * math.pi * rho)


def polar_pupil(n_radial: int, n_angular: int) -> tuple[Tensor, Tensor, Tensor]:
    """Coarse polar pupil nodes of the interpolated ray map: ρ_k = k/(n_radial − 1) (axis and rim
    included), r = sin(πρ/2), angles (j + ½)·2π/n_angular; trapezoid weights r·(dr/dρ)·Δρ·Δφ.
    Flattened ``[n_radial·n_angular]`` in (radius, angle) order."""
    rho = torch.linspace(0.0, 1.0, n_radial, dtype=torch.float64)
    r, dr = _radius_of(rho)
    wr = r * dr
    wr[-1] = 0.5 * wr[-1]
    wr[0] = 0.125 * float(dr[0]) ** 2 / (n_radial - 1)  # the centre disc of radius Δr/2
    phi = (torch.arange(n_angular, dtype=torch.float64) + 0.5) * (2 * math.pi / n_angular)
    w = (wr[:, None] / n_angular).expand(n_radial, n_angular)
    px, py = r[:, None] * torch.cos(phi), r[:, None] * torch.sin(phi)
    return px.reshape(-1), py.reshape(-1), (w / w.sum()).reshape(-1)


@functools.lru_cache(maxsize=32)
def _polar_pupil(n_radial: int, n_angular: int) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`polar_pupil`, built once per size for the kernels' own traces (never handed out: the
    tracer keeps its validation and monomials by these tensors' identity)."""
    return polar_pupil(n_radial, n_angular)


@functools.lru_cache(maxsize=32)
def _fine_grid(nr: int, na: int, fr: int, fa: int) -> tuple[Tensor, Tensor, Tensor]:
    """The sampling grid of the fine ray map on the padded coarse map (``grid_sample``'s [-1, 1]
    coordinates, ``[1, fr, fa, 2]``), the fine radii r and r·dr/dρ ``[fr]``."""
    rf = (torch.arange(fr, dtype=torch.float64) + 0.5) / fr
    pf = (torch.arange(fa, dtype=torch.float64) + 0.5) / fa
    gi_r = 2 * (rf * (nr - 1) + 1) / (nr + 1) - 1  # align_corners=True over the nr + 2 padded rows
    idx_p = pf * na - 0.5 + 2
    gi_p = 2 * idx_p / (na + 4 - 1) - 1
    gy, gx = torch.meshgrid(gi_r, gi_p, indexing="ij")
    r_f, dr_f = _radius_of(rf)
    return torch.stack((gx, gy), -1)[None], rf, r_f * dr_f


def _upsample_ray_map(tr: RayTrace, nr: int, na: int, fr: int, fa: int) -> tuple[Tensor, Tensor, Tensor]:
    """Interpolate the traced ray map (sensor x, y over the polar pupil) onto a fr × fa midpoint grid.

    Bicubic where all 16 neighbours arrived, else bilinear over the arrived neighbours only; a fine
    point arrives if its bilinear arrival mask is ≥ ½. Weights r·(aim Jacobian) per fine point,
    rescaled per wavelength so each wavelength carries the light that arrived in the coarse trace.
    Returns x, y, weight ``[n, W, fr·fa]``.
    """
    lead = tr.x.shape[:-1]  # [n, W]
    jac = tr.weight  # ∝ r·Δr·jac on arrived rays
    pw = _polar_pupil(nr, na)[2]
    if tr.x.dtype == torch.float64 and bool(tr.valid.all()):
        return _upsample_arrived(tr, nr, na, fr, fa, jac / pw.clamp_min(1e-300))
    m = tr.valid.to(tr.x.dtype)
    jac_only = torch.where(tr.valid, jac / pw.clamp_min(1e-300), torch.zeros_like(jac))

    def grid_img(t: Tensor, mask: bool = False) -> Tensor:
        # radius: one row before the centre (row 1 half a turn round: the map is smooth through the
        # axis) and one after the rim (linear extrapolation; for masks the smaller of the last two);
        # angle: two columns of circular padding each side.
        g = t.reshape(-1, 1, nr, na)
        before = torch.roll(g[..., 1:2, :], na // 2, dims=-1)
        after = torch.minimum(g[..., -1:, :], g[..., -2:-1, :]) if mask else 2 * g[..., -1:, :] - g[..., -2:-1, :]
        g = torch.cat((before, g, after), -2)
        return torch.cat((g[..., -2:], g, g[..., :2]), -1)

    rf = (torch.arange(fr, dtype=tr.x.dtype) + 0.5) / fr
    pf = (torch.arange(fa, dtype=tr.x.dtype) + 0.5) / fa
    gi_r = 2 * (rf * (nr - 1) + 1) / (nr + 1) - 1  # align_corners=True over the nr + 2 padded rows
    idx_p = pf * na - 0.5 + 2
    gi_p = 2 * idx_p / (na + 4 - 1) - 1
    gy, gx = torch.meshgrid(gi_r, gi_p, indexing="ij")
    grid = torch.stack((gx, gy), -1)[None].expand(m.reshape(-1, nr * na).shape[0], fr, fa, 2)
    mi = grid_img(m, mask=True)
    stack = torch.cat([grid_img(t) for t in (tr.x * m, tr.y * m)] + [mi, grid_img(jac_only * m)], 1)
    lin = torch.nn.functional.grid_sample(stack, grid, mode="bilinear", align_corners=True)
    cub = torch.nn.functional.grid_sample(torch.cat([grid_img(t) for t in (tr.x, tr.y)], 1), grid, mode="bicubic",
                                          align_corners=True, padding_mode="border")
    # bicubic only where the 4x4 neighbourhood arrived: the 4x4 min-pool of the mask (bicubic of the
    # mask, which is 1 exactly there and < 1 elsewhere near a loss)
    cm = torch.nn.functional.grid_sample(mi, grid, mode="bicubic", align_corners=True, padding_mode="border")
    lost_near = -torch.nn.functional.max_pool2d(-mi, 4, stride=1, padding=2)  # 1 - (any lost in 4x4)
    full_f = (torch.nn.functional.grid_sample(lost_near[..., 1:, 1:], grid, mode="nearest", align_corners=True)[:, 0]
              > 0.5) & (cm[:, 0] > 1 - 1e-9)
    mm = lin[:, 2]
    ok = mm >= 0.5
    ms = torch.where(mm > 0, mm, torch.ones_like(mm))
    x = torch.where(full_f, cub[:, 0], lin[:, 0] / ms)
    y = torch.where(full_f, cub[:, 1], lin[:, 1] / ms)
    r_f, dr_f = _radius_of(rf)
    w = torch.where(ok, lin[:, 3] / ms * (r_f * dr_f)[:, None], torch.zeros_like(mm))
    x, y, w = (t.reshape(lead + (fr * fa,)) for t in (torch.where(ok, x, torch.zeros_like(x)),
                                                      torch.where(ok, y, torch.zeros_like(y)), w))
    arrived = (1.0 - tr.lost)[..., None]
    tot = w.sum(-1, keepdim=True)
    return x, y, w / torch.where(tot > 0, tot, torch.ones_like(tot)) * arrived


def _pad_map(t: Tensor, nr: int, na: int) -> Tensor:
    """The coarse map ``[..., nr·na]`` as images ``[-1, 1, nr + 2, na + 4]`` padded as
    :func:`_upsample_ray_map` pads a map of values (a row through the axis, one extrapolated past
    the rim, two columns of circular padding each side)."""
    g = t.reshape(-1, 1, nr, na)
    g = torch.cat((torch.roll(g[..., 1:2, :], na // 2, dims=-1), g, 2 * g[..., -1:, :] - g[..., -2:-1, :]), -2)
    return torch.cat((g[..., -2:], g, g[..., :2]), -1)


def _upsample_arrived(tr: RayTrace, nr: int, na: int, fr: int, fa: int, jac_only: Tensor) -> tuple[Tensor, Tensor,
                                                                                                   Tensor]:
    """:func:`_upsample_ray_map` when every coarse ray arrived: bicubic positions and bilinear
    weights everywhere (what the masked path computes then), in two ``grid_sample`` calls."""
    lead = tr.x.shape[:-1]
    grid, _, rdr = _fine_grid(nr, na, fr, fa)
    n = tr.x.reshape(-1, nr * na).shape[0]
    grid = grid.expand(n, fr, fa, 2)
    stack = _pad_map(torch.stack((tr.x, tr.y, jac_only), -2), nr, na).reshape(n, 3, nr + 2, na + 4)
    cub = torch.nn.functional.grid_sample(stack[:, :2], grid, mode="bicubic", align_corners=True,
                                          padding_mode="border")
    lin = torch.nn.functional.grid_sample(stack[:, 2:], grid, mode="bilinear", align_corners=True)
    x, y = cub[:, 0].reshape(lead + (fr * fa,)), cub[:, 1].reshape(lead + (fr * fa,))
    arrived = (1.0 - tr.lost)[..., None]
    if _no_grad(tr.x, tr.y, jac_only, tr.lost):
        # the same products and quotients written over the interpolated weights: a process's first
        # build faults in every fresh temporary of this size, page by page (issue 21 item 3)
        w = lin.mul_(rdr[:, None]).reshape(lead + (fr * fa,))
        tot = w.sum(-1, keepdim=True)
        return x, y, w.div_(torch.where(tot > 0, tot, torch.ones_like(tot))).mul_(arrived)
    w = (lin[:, 0] * rdr[:, None]).reshape(lead + (fr * fa,))
    tot = w.sum(-1, keepdim=True)
    return x, y, w / torch.where(tot > 0, tot, torch.ones_like(tot)) * arrived


def _no_grad(*ts: Tensor) -> bool:
    """Whether no autograd graph runs through ``ts`` (then fresh results may be overwritten in place)."""
    return not torch.is_grad_enabled() or not any(t.requires_grad for t in ts)


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """``grid_sample``'s bicubic convolution weights (A = −0.75, Keys 1981) of the taps −1, 0, 1, 2
    at fractional offsets ``t`` ∈ [0, 1): ``[len(t), 4]``."""
    a = -0.75

    def near(x: np.ndarray) -> np.ndarray:  # |x| ≤ 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x: np.ndarray) -> np.ndarray:  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return np.stack((far(t + 1), near(t), near(1 - t), far(2 - t)), -1)


def _interp_matrix(coord: np.ndarray, n_src: int, cubic: bool) -> np.ndarray:
    """Dense 1-D interpolation matrix ``[len(coord), n_src]`` at source coordinates ``coord`` (in
    source samples; every tap inside the source)."""
    i0 = np.floor(coord)
    t = coord - i0
    taps = _cubic_weights(t) if cubic else np.stack((1 - t, t), -1)
    first = i0.astype(np.intp) - (1 if cubic else 0)
    out = np.zeros((coord.size, n_src))
    rows = np.arange(coord.size)
    for k in range(taps.shape[1]):
        out[rows, first + k] += taps[:, k]
    return out


@functools.lru_cache(maxsize=32)
def _fine_map_weights(nr: int, na: int, fr: int, fa: int) -> tuple[np.ndarray, ...]:
    """:func:`_upsample_arrived`'s two ``grid_sample`` calls in separable form: on the tensor grid
    of :func:`_fine_grid`, bicubic (and bilinear) interpolation is a row matrix times the map times
    a column matrix. The padding of :func:`_pad_map` is folded in: the two circular columns each
    side into the column matrices ``[na, fa]`` (no tap falls twice on one column), the row
    extrapolated past the rim into the row matrices ``[fr, nr + 1]`` (which act on the map with the
    row through the axis, ``perm`` of its row 1, in front); the bilinear row matrix carries the
    fine weights r·dr/dρ. Returns the cubic and linear row matrices, the cubic and linear column
    matrices (transposed), ``perm`` and 1/(coarse pupil weights)."""
    grid, _, rdr = _fine_grid(nr, na, fr, fa)
    g = grid[0].numpy()
    # grid_sample's source coordinates (align_corners=True) on the padded map [nr + 2, na + 4]
    cols = (g[0, :, 0] + 1) / 2 * (na + 3)
    rows = (g[:, 0, 1] + 1) / 2 * (nr + 1)
    out: list[np.ndarray] = []
    for cubic in (True, False):
        wy = _interp_matrix(rows, nr + 2, cubic)
        wy[:, nr] += 2 * wy[:, nr + 1]  # the row past the rim: 2·(row nr − 1) − (row nr − 2)
        wy[:, nr - 1] -= wy[:, nr + 1]
        out.append(wy[:, :nr + 1] * (1.0 if cubic else rdr.numpy()[:, None]))
    for cubic in (True, False):
        wx = _interp_matrix(cols, na + 4, cubic)  # [fa, na + 4]; padded column j is column (j − 2) mod na
        folded = np.zeros((na, fa))
        np.add.at(folded, (np.arange(-2, na + 2) % na)[:, None], wx.T[:, None, :])
        out.append(folded)
    perm = (np.arange(na) - na // 2) % na  # np.roll(row, na // 2)
    inv_pw = 1.0 / np.maximum(_polar_pupil(nr, na)[2].numpy(), 1e-300)
    return (*out, perm, inv_pw)


def _single_kernel_numpy(tr: RayTrace, nr: int, na: int, fr: int, fa: int, cx: Tensor, cy: Tensor, p: Tensor,
                         size: int, s: int) -> Tensor | None:
    """:func:`_upsample_arrived` and the splat of :func:`_traced_kernels` on numpy arrays, for a few
    kernels (at most ``_NUMPY_SPLAT_MAX_RAYS`` fine rays) of a float64 trace without gradients whose
    coarse rays all arrived: the same arithmetic regrouped (~1e-16), the interpolation as matrix
    products (:func:`_fine_map_weights`) and the map taken to the splat's fine-grid coordinates
    before it is interpolated (the weights of a point sum to 1), a few dozen operations in place of
    the hundreds a single kernel otherwise pays for (issue 23). None where it does not apply (the
    caller takes the tensor path)."""
    n, nw = cx.shape[0], tr.x.shape[-2]
    parts = (tr.x, tr.y, tr.weight, tr.lost, tr.wavelength_weights, cx, cy, p)
    if (n * nw * fr * fa > _NUMPY_SPLAT_MAX_RAYS or tr.x.device.type != "cpu"
            or any(t.dtype != torch.float64 for t in parts)
            or any(t.requires_grad for t in parts) or not tr.valid.numpy().all()):
        return None
    x, y, jac, lost, ww, cxn, cyn, pn = (t.numpy() for t in parts)  # none requires grad (checked)
    wy_c, wy_l, wx_c, wx_l, perm, inv_pw = _fine_map_weights(nr, na, fr, fa)
    # the splat's padded fine-grid coordinates (u + 0.5)·s + 0.5 of the pixel coordinate u, on the coarse map
    maps = np.empty((3,) + x.shape)
    scale = (float(s) / pn)[:, None, None]
    off = (size // 2 + 0.5) * s + 0.5
    for i, (v, c) in enumerate(((x, cxn), (y, cyn))):
        np.subtract(v, c[:, None, None], out=maps[i])
        maps[i] *= scale
        maps[i] += off
    np.multiply(jac, inv_pw, out=maps[2])
    g = maps.reshape(3 * n * nw, nr, na)
    g = np.concatenate((g[:, 1:2, perm], g), 1)  # the row through the axis in front
    k2 = 2 * n * nw
    pos = wy_c @ (g[:k2].reshape(-1, na) @ wx_c).reshape(k2, nr + 1, fa)  # [2·n·W, fr, fa]
    w = wy_l @ (g[k2:].reshape(-1, na) @ wx_l).reshape(n * nw, nr + 1, fa)  # [n·W, fr, fa]
    tot = w.sum((1, 2)).reshape(n, nw)
    w *= ((1.0 - lost) * ww / np.where(tot > 0, tot, 1.0)).reshape(n * nw, 1, 1)
    k = _splat_fine_numpy(pos.reshape(2, n, -1), w.reshape(n, -1), size, s)
    total = k.sum(axis=(1, 2), keepdims=True)
    return torch.from_numpy(k / total) if bool((total > 0).all()) else None


def coarse_map_size(spread_px: float, n_radial: int | None = None, n_angular: int | None = None) -> tuple[int, int]:
    """Traced polar pupil (radii, angles) of the ray map: ``n_angular`` = 16 per px of RMS spot radius,
    a multiple of 4 in [32, 256] (mirror-symmetric node sets), ``n_radial`` = n_angular/2 + 1. Measured
    on the Cooke triplet (docs/real_rays.md): kernel L1 noise ≈ 0.5 % against 320 000 rays."""
    if n_angular is None:
        na = int(min(max(16 * math.ceil(max(spread_px, 0.0)), 32), 256))
        na = 4 * math.ceil(na / 4)
    else:
        na = check_ray_count("n_angular", n_angular, minimum=4)
    nr = na // 2 + 1 if n_radial is None else check_ray_count("n_radial", n_radial, minimum=3)
    return nr, na


def fine_map_size(spread_px: float) -> tuple[int, int]:
    """Fine ray-map grid (radii, angles): about ``FINE_SPACING_PX`` between points on the 3σ ring, angles a multiple
    of 4 in [64, 1024], radii half the angles (at least 32)."""
    fa = int(min(max(math.ceil(2 * math.pi * 3.0 * spread_px / FINE_SPACING_PX), 64), 1024))
    fa = 4 * math.ceil(fa / 4)
    return max(fa // 2, 32), fa


def _flat_field(sysm: RaySystem, xt: Tensor, yt: Tensor, batch: torch.Size) -> tuple[RaySystem, Tensor, Tensor]:
    """The system and the field points flattened to the kernel batch ``[n]`` (a per-node lens expanded)."""
    lens_b = sysm.batch_shape
    X, Y = ((t if t.shape == batch else t.expand(batch)).reshape(-1) for t in (xt, yt))  # [n], n ≥ 1
    per_node_lens = len(lens_b) > 0 and math.prod(lens_b) > 1
    sysm_full = _expand_system(sysm, batch) if per_node_lens else _squeeze_system(sysm)
    return sysm_full, X, Y


def _trace_map(sysm_full: RaySystem, X: Tensor, Y: Tensor, plane: str, ray_aiming: str, nr: int,
               na: int) -> RayTrace:
    """The coarse polar pupil (:func:`polar_pupil`) traced from the flattened field points (spots only:
    a kernel needs no reference sphere)."""
    return trace_rays(sysm_full, X, Y, plane=plane, ray_aiming=ray_aiming, pupil=_polar_pupil(nr, na),
                      aim_tolerance=AIM_TOLERANCE, reference_sphere=False)


def _traced_kernels(
    tr_all: RayTrace, nw: int, cx: Tensor, cy: Tensor, flat: tuple[Tensor, Tensor, Tensor], batch: torch.Size,
    size: int, ray_aiming: str, nr: int, na: int, supersample: int | None, spread: float,
    moments: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Tensor, RealRayInfo]:
    """Interpolate the traced ray map, splat; chunked over kernels. ``cx``, ``cy``: the kernel centres
    ``batch``; ``flat``: the centres and the pitch flattened ``[n]``; ``moments``: the spot moments of
    this very trace when the caller has them."""
    fr, fa = fine_map_size(spread)
    full = batch
    CX, CY, P = flat
    n = CX.shape[0]
    mean, cov, lost = _spot_moments(tr_all, CX, CY, P) if moments is None else moments
    chunk = max(1, _RAYS_PER_CHUNK // (fr * fa * nw))
    # the traced points are finite and the weights non-negative: the splat without rasterize_spots' checks
    s = DEFAULT_RAY_SUPERSAMPLE if supersample is None else check_supersample("supersample", supersample, size)
    ks = []
    one = _single_kernel_numpy(tr_all, nr, na, fr, fa, CX, CY, P, size, s) if chunk >= n else None
    if one is not None:
        ks.append(one)
    for i in range(0, n if one is None else 0, chunk):
        sl = slice(i, i + chunk)
        tr = tr_all if chunk >= n else RayTrace(
            *(t[sl] if isinstance(t, Tensor) and t.dim() > 1 and t.shape[0] == n else t for t in tr_all))
        fx, fy, fw = _upsample_ray_map(tr, nr, na, fr, fa)
        Pc = P[sl][:, None]
        if _no_grad(fx, fy, fw, tr.wavelength_weights, CX, CY, P):
            # the same values written over the interpolation's own output (fx, fy may be views of it,
            # [n, W, F], which the splat takes as they are): no fresh array of the rays' size, which a
            # process's first build would fault in page by page (issue 21 item 3)
            w = fw.mul_(tr.wavelength_weights[:, None])
            Pn = Pc[..., None]
            xs, ys = fx.sub_(CX[sl][:, None, None]).div_(Pn), fy.sub_(CY[sl][:, None, None]).div_(Pn)
        else:
            w = (fw * tr.wavelength_weights[:, None]).reshape(fw.shape[0], -1)
            xs = (fx.reshape(w.shape) - CX[sl][:, None]) / Pc
            ys = (fy.reshape(w.shape) - CY[sl][:, None]) / Pc
        ks.append(_rasterize(xs, ys, w, size, s))
    kern = (ks[0] if len(ks) == 1 else torch.cat(ks, 0)).reshape(full + (size, size))
    info = RealRayInfo(
        "real_rays", mean.reshape(full + (2,)), cov.reshape(full + (2, 2)), lost.reshape(full),
        tr_all.chief_x[..., 0].reshape(full), tr_all.chief_y[..., 0].reshape(full), cx, cy, nr, na, ray_aiming,
    )
    return kern, info


def _squeeze_system(s: RaySystem) -> RaySystem:
    """A scalar-batch system viewed with batch ``()`` so it broadcasts against any field chunk."""
    if len(s.batch_shape) == 0:
        return s
    return _index_system(s, (0,) * len(s.batch_shape))


def _expand_system(s: RaySystem, batch: torch.Size) -> RaySystem:
    """Lens tensors broadcast to the field batch and flattened to ``[n]``."""
    nb = len(s.batch_shape)
    pad = len(batch) - nb

    def ex(t: Tensor, tail: int) -> Tensor:
        t = t.reshape(t.shape[: t.dim() - tail - nb] + (1,) * pad + t.shape[t.dim() - tail - nb:])
        return t.expand(batch + t.shape[t.dim() - tail:]).reshape((-1,) + t.shape[t.dim() - tail:])

    return s._replace(
        curvature=ex(s.curvature, 1), conic=ex(s.conic, 1), aspheric=ex(s.aspheric, 2), thickness=ex(s.thickness, 1),
        semi_diameter=ex(s.semi_diameter, 1), index=ex(s.index, 2), primary_index=ex(s.primary_index, 1),
        object_distance=ex(s.object_distance, 0), entrance_pupil_radius=ex(s.entrance_pupil_radius, 0),
    )


def _index_system(s: RaySystem, idx: Any) -> RaySystem:
    return s._replace(
        curvature=s.curvature[idx], conic=s.conic[idx], aspheric=s.aspheric[idx], thickness=s.thickness[idx],
        semi_diameter=s.semi_diameter[idx], index=s.index[idx], primary_index=s.primary_index[idx],
        object_distance=s.object_distance[idx], entrance_pupil_radius=s.entrance_pupil_radius[idx],
    )


def correlation(a: Tensor, b: Tensor) -> Tensor:
    """The paper's Eq. 29: Σ(A − Ā)(B − B̄) / √(Σ(A − Ā)² Σ(B − B̄)²) over the last two dims."""
    da = a - a.mean((-1, -2), keepdim=True)
    db = b - b.mean((-1, -2), keepdim=True)
    den = torch.sqrt((da * da).sum((-1, -2)) * (db * db).sum((-1, -2)))
    return (da * db).sum((-1, -2)) / torch.where(den > 0, den, torch.ones_like(den))


def kernel_noise(kernel: Tensor, reference: Tensor) -> Tensor:
    """Relative L1 difference ``Σ|k − k_ref| / Σ|k_ref|`` over the last two dims (the noise measure
    of ``docs/real_rays.md``: a kernel against one traced with more rays)."""
    return (kernel - reference).abs().sum((-1, -2)) / reference.abs().sum((-1, -2)).clamp_min(1e-300)


def is_prescription(lens: object) -> bool:
    """A :class:`svblur.Prescription` or a :class:`RaySystem` (what the real-ray models accept): the
    one home is :func:`svblur.psf.registry.is_prescription`."""
    return _is_prescription(lens)


def prescription_kernel(
    lens: Any,
    x: object,
    y: object,
    pixel_pitch: object,
    size: int,
    model: str = "real_rays",
    center: tuple[object, object] | None = None,
    *,
    ray_aiming: str = "real",
    plane: str = "focused",
    wavelength: object | None = None,
    dtype: torch.dtype | None = None,
    return_info: bool = False,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
    **lens_model_kwargs: Any,
) -> Any:
    """``psf_kernel`` on a prescription: ``model="real_rays"`` traces it (:func:`real_ray_kernel`);
    every other model runs on ``lens.to_lens(wavelength)``, the paper's third-order model of it
    (``docs/lenses.md``), with the remaining keywords passed on.

    Raises
    ------
    TypeError, ValueError
        As :func:`real_ray_kernel` or :func:`svblur.psf_kernel`; a RaySystem with a model other than
        ``"real_rays"`` (it has no third-order model).
    """
    if model == "real_rays":
        if lens_model_kwargs:
            raise TypeError(f"psf_kernel(model='real_rays') got unexpected keywords {sorted(lens_model_kwargs)}")
        return real_ray_kernel(
            lens, x, y, pixel_pitch, size, center, plane=plane, ray_aiming=ray_aiming, wavelength=wavelength,
            dtype=dtype, supersample=supersample, n_radial=n_radial, n_angular=n_angular, return_info=return_info,
        )
    if not isinstance(lens, Prescription):
        raise TypeError(f"model {model!r} needs a svblur.Prescription (to_lens()), got {type(lens).__name__}")
    # import cycle: kernel.py imports this module for its Prescription branch
    from .kernel import psf_kernel

    return psf_kernel(
        lens.to_lens(wavelength=None if wavelength is None else float(as_float64("wavelength", wavelength))),
        x, y, pixel_pitch, size, model, center, plane=plane, wavelength=wavelength, dtype=dtype,
        return_info=return_info, supersample=supersample, n_radial=n_radial, n_angular=n_angular,
        **lens_model_kwargs,
    )
