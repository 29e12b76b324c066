"""The field-settings criterion: which grid and kernel size a PSF field needs, per lens and for a batch.

One criterion serves :class:`~svblur.field.PSFField` and the augmentation renderer
(:func:`svblur.augmentation.lens_blur`): :func:`suggest_field_settings` evaluates it for every
lens of a batch at once, returns the settings of the whole batch (the worst case over the
lenses that are blurred) and, in :attr:`FieldSettings.per_lens`, each lens's own values.

Kernel size
    The largest PSF extent over the image, ``|centroid offset| + n_sigma·σ`` per axis (σ
    including the pixel box), probed on a lattice of ``PROBE_LATTICE``² points that includes
    the image borders and centre (the moments are low-order polynomials of the field point, so
    their extremes lie on the border or near the centre); for ``model="rays"`` also the
    farthest traced ray. ``K = 2·ceil(extent) + 1``.
Grid
    The smallest grid (square cells) whose bilinear interpolation of the node PSFs keeps the
    first and second moments at every probe (nodes, cell midpoints, image borders) within
    ``tolerance``: interpolating kernels interpolates their mass-1 moments about the kernel
    centre, so the interpolated PSF has offset ``m̄ = Σ w m_k`` and covariance
    ``Σ w (Σ_k + m_k m_kᵀ) − m̄ m̄ᵀ`` exactly, compared with the model's by
    ``|m̄ − m|/σ_ref`` and ``‖Σ̄ − Σ‖_F/σ_ref²``, ``σ_ref² = tr Σ/2 + 1/12 px²``.
Identity
    A lens whose PSF stays within ``identity_radius`` px of its paraxial point everywhere
    (``|centroid offset| + 2σ_max`` on the lattice) is flagged: the renderer leaves it unblurred,
    and it does not enter the batch's grid and kernel size.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import broadcast_shapes, check_choice, check_pair, check_positive_int, require_finite_float
from ..lenses.raytrace import trace_rays
from ..operator.nodes import bilinear_weights, node_positions
from ..optics.lens import Lens
from ..optics.moments import centroid_and_covariance
from ..optics.trace import trace_spots
from ..photometry.relative_illumination import relative_illumination_map
from ..psf import PIXEL_BOX_VARIANCE
from ..psf.registry import get_model, model_names, optics_kind
from ._geometry import (
    DISTORTIONS,
    _no_distortion,
    check_axis,
    check_grid,
    check_lens,
    check_warp_range,
    distort,
    distortion_coefficient,
    node_pixel_coordinates,
    source_points,
)
from .real_rays import corner_radius_px

__all__ = ["FieldSettings", "LensSettings", "suggest_field_settings", "interpolation_error", "illumination_grid",
           "PROBE_LATTICE",
           "suggest_real_ray_settings"]

#: Points per axis of the lattice on which the kernel extent and the identity reach are probed.
PROBE_LATTICE = 33


@dataclass(frozen=True)
class LensSettings:
    """The criterion's values for each lens of a batch (every tensor shaped ``lens.batch_shape``).

    Attributes
    ----------
    kernel_extent_px : float64, largest distance (px) the PSF reaches from its kernel centre.
    kernel_size : int64, the odd K this lens alone needs (≥ 3, capped at ``max_kernel_size``).
    interpolation_error : float64, the moment error at the batch's grid.
    reach_px : float64, largest ``|centroid offset| + 2σ_max`` (px) over the image.
    identity : bool, ``reach_px < identity_radius`` (always False when the radius is 0).
    """

    kernel_extent_px: Tensor
    kernel_size: Tensor
    interpolation_error: Tensor
    reach_px: Tensor
    identity: Tensor


@dataclass(frozen=True)
class FieldSettings:
    """Grid and kernel size of a PSF field, with the reason they were chosen.

    Attributes
    ----------
    grid : (gy, gx)
    kernel_size : K (odd when suggested)
    reason : str
        One or two sentences saying where each value came from (given, or which criterion).
    interpolation_error : float or None
        The criterion at the chosen grid, worst over the blurred lenses (see module docstring).
    kernel_extent_px : float or None
        Largest distance (px) from a kernel centre that the PSF reaches (offset + ``n_sigma``·σ).
    kernel_size_needed : int or None
        The K the largest PSF needs (``2·ceil(extent) + 1``, ≥ 3); above ``kernel_size`` when
        the suggestion was capped at ``max_kernel_size`` or a smaller K was given.
    per_lens : LensSettings or None
        Each lens's own values (``None`` when the settings were given, not suggested).
    """

    grid: tuple[int, int]
    kernel_size: int
    reason: str
    interpolation_error: float | None = None
    kernel_extent_px: float | None = None
    kernel_size_needed: int | None = None
    per_lens: LensSettings | None = None


# ---------------------------------------------------------------------------------------------
# moments in pixels
# ---------------------------------------------------------------------------------------------
def _moments_px(lens: Lens, sx: Tensor, sy: Tensor, pixel_pitch: float, k: Tensor,
                distortion: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Centroid offset from the kernel centre (px) and covariance (px²) at paraxial points ``s`` (px).

    ``sx``, ``sy`` broadcast with ``lens.batch_shape`` (the lens already shaped with trailing
    dims). The kernel centre is ``D(s)`` with the warp (the output position), ``s`` without.
    The values of :func:`~svblur.optics.psf_moments` bit for bit, without its third moments and
    its check of the points (finite by construction here); not expanded to the broadcast shape.
    """
    p = pixel_pitch
    mean_x, mean_y, mu20, mu11, mu02 = centroid_and_covariance(lens, sx * p, sy * p, "sensor")
    cx, cy = distort(k, sx, sy) if distortion == "warp" and not _no_distortion(k) else (sx, sy)
    return mean_x / p - cx, mean_y / p - cy, mu20 / p**2, mu11 / p**2, mu02 / p**2


def _mirror_half(coords: Tensor) -> int:
    """How many leading probe coordinates the lattice needs along this axis: half (the centre included)
    when the coordinates are mirror-symmetric about the axis, to the bit, else all.

    The centroid offsets and covariances are even or odd in each coordinate *exactly* (they are
    polynomials in x², y², xy times per-lens constants, and a sign flip rounds nothing), so on a lattice
    symmetric about the axis the quarter holds every value the maxima see, and the first worst point in
    row-major order (the kernel-size reason's pixel) lies in it: a quarter of the probes, the same results.
    """
    n = coords.numel()
    return (n + 1) // 2 if torch.equal(coords, -coords.flip(0)) else n


def _per_lens_max(t: Tensor, batch: torch.Size, n_points: int) -> Tensor:
    """``t`` (``batch + point dims``, broadcastable) reduced to its maximum over the points: ``batch``."""
    return torch.broadcast_to(t, batch + t.shape[len(batch):]).reshape(batch + (n_points,)).amax(-1)


def interpolation_error(lens: Lens, image_size: tuple[int, int], grid: tuple[int, int], axis: tuple[float, float],
                        pixel_pitch: float, distortion: str = "warp") -> tuple[Tensor, tuple[float, float]]:
    """Per-lens moment error of the bilinearly interpolated field at ``grid`` (module docstring).

    Returns the errors (float64, ``lens.batch_shape``) and the probe pixel ``(row, col)``
    where the worst of them is largest. Probes: the nodes, the cell midpoints, the borders.
    """
    batch = lens.batch_shape
    lens_e = lens.detach().reshape(tuple(batch) + (1, 1))
    k = distortion_coefficient(lens_e, pixel_pitch)
    return _interpolation_error(lens_e, batch, image_size, grid, axis, pixel_pitch, k, distortion)


def _probe_axis(nodes: Tensor, n_pix: int) -> Tensor:
    mids = (nodes[1:] + nodes[:-1]) / 2
    ends = torch.tensor([0.0, n_pix - 1.0], dtype=torch.float64)
    return torch.unique(torch.cat([nodes, mids, ends]))


def _interpolation_error(lens_e: Lens, batch: torch.Size, image_size: tuple[int, int], grid: tuple[int, int],
                         axis: tuple[float, float], pixel_pitch: float, k_e: Tensor,
                         distortion: str) -> tuple[Tensor, tuple[float, float]]:
    H, W = image_size
    rows, cols = node_pixel_coordinates(image_size, grid)
    pr, pc = _probe_axis(rows, H), _probe_axis(cols, W)
    ar, ac = axis
    dev = lens_e.device
    ny_, nx_ = torch.meshgrid(rows - ar, cols - ac, indexing="ij")
    node = _moments_px(lens_e, *source_points(k_e, nx_.to(dev), ny_.to(dev), distortion), pixel_pitch, k_e,
                       distortion)
    py_, px_ = torch.meshgrid(pr - ar, pc - ac, indexing="ij")
    true = _moments_px(lens_e, *source_points(k_e, px_.to(dev), py_.to(dev), distortion), pixel_pitch, k_e,
                       distortion)
    wr = bilinear_weights(pr, rows).T.to(dev)  # [Py, gy]
    wc = bilinear_weights(pc, cols).to(dev)  # [gx, Px]
    shape = broadcast_shapes(*(t.shape for t in node))

    def interp(v: Tensor) -> Tensor:  # separable: [Py, gy] @ v[..., gy, gx] @ [gx, Px]
        return wr @ torch.broadcast_to(v, shape) @ wc

    ox, oy, s20, s11, s02 = node
    mx, my = interp(ox), interp(oy)
    e20 = interp(s20 + ox * ox) - mx * mx
    e11 = interp(s11 + ox * oy) - mx * my
    e02 = interp(s02 + oy * oy) - my * my
    tx, ty, t20, t11, t02 = true
    ref = (t20 + t02) / 2 + PIXEL_BOX_VARIANCE
    err_mean = torch.sqrt((mx - tx) ** 2 + (my - ty) ** 2) / torch.sqrt(ref)
    err_cov = torch.sqrt((e20 - t20) ** 2 + 2 * (e11 - t11) ** 2 + (e02 - t02) ** 2) / ref
    err = torch.maximum(err_mean, err_cov).detach()
    n_probe = pr.numel() * pc.numel()
    err_map = torch.broadcast_to(err, batch + err.shape[len(batch):]).reshape(batch + (n_probe,))
    worst = err_map.reshape(-1, n_probe).amax(0)
    flat = int(torch.argmax(worst))
    where = (float(pr[flat // pc.numel()]), float(pc[flat % pc.numel()]))
    return err_map.amax(-1).cpu(), where


# ---------------------------------------------------------------------------------------------
# the search
# ---------------------------------------------------------------------------------------------
def _smallest_grid(error_of: _GridErrors, H: int, W: int, max_grid: int, tolerance: float) -> tuple[int, bool]:
    """Smallest gy meeting ``tolerance`` (galloping search, then bisection), and whether one did.

    The border (clamped) zone makes the error about first order in the node spacing, so
    ``gy·err/tolerance`` predicts the next candidate; the search assumes the error falls with
    the grid, as it does in practice.
    """
    g_max = min(max_grid, H)
    lo, hi = 0, None  # lo: largest gy known to fail (0: none), hi: smallest known to pass
    gy = 1
    while True:
        e = error_of.worst(gy)
        if e <= tolerance:
            hi = gy
            break
        lo = gy
        if gy >= g_max:
            break
        gy = min(g_max, max(gy + 1, math.ceil(gy * e / tolerance)))
    if hi is None:
        return gy, False
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if error_of.worst(mid) <= tolerance:
            hi = mid
        else:
            lo = mid
    return hi, True


class _GridErrors:
    """The per-lens interpolation errors of each grid tried, cached; ``worst`` over the active lenses."""

    def __init__(self, lens_e: Lens, batch: torch.Size, image_size: tuple[int, int], axis: tuple[float, float],
                 pixel_pitch: float, k_e: Tensor, distortion: str, active: Tensor) -> None:
        self.args = (lens_e, batch, image_size)
        self.rest = (axis, pixel_pitch, k_e, distortion)
        self.active = active
        self.cache: dict[tuple[int, int], tuple[Tensor, tuple[float, float]]] = {}

    def grid_of(self, gy: int) -> tuple[int, int]:
        """``(gy, gx)`` with gx the count giving the squarest cells."""
        H, W = self.args[2]
        return gy, min(W, max(1, round(gy * W / H)))

    def get(self, grid: tuple[int, int]) -> tuple[Tensor, tuple[float, float]]:
        """Per-lens errors at ``grid`` and the worst probe pixel."""
        if grid not in self.cache:
            lens_e, batch, image_size = self.args
            axis, pitch, k_e, distortion = self.rest
            self.cache[grid] = _interpolation_error(lens_e, batch, image_size, grid, axis, pitch, k_e, distortion)
        return self.cache[grid]

    def worst(self, gy: int) -> float:
        err = self.get(self.grid_of(gy))[0]
        return float(err[self.active].max()) if bool(self.active.any()) else 0.0


def _ray_extent(lens_e: Lens, batch: torch.Size, sx: Tensor, sy: Tensor, pixel_pitch: float, k_e: Tensor,
                distortion: str) -> Tensor:
    """Per-lens distance (px) of the farthest traced ray from its kernel centre, +1 px (pixel integration)."""
    spots = trace_spots(lens_e, sx * pixel_pitch, sy * pixel_pitch, plane="sensor")
    cx, cy = distort(k_e, sx, sy) if distortion == "warp" else (sx, sy)
    reach = torch.maximum((spots.x / pixel_pitch - cx[..., None]).abs(), (spots.y / pixel_pitch - cy[..., None]).abs())
    return _per_lens_max(reach.detach(), batch, reach.shape[-3:].numel()).cpu() + 1.0


def suggest_field_settings(
    lens: Any,
    image_size: tuple[int, int] | int,
    pixel_pitch: float,
    *,
    model: str = "gaussian",
    axis: tuple[float, float] | None = None,
    distortion: str = "warp",
    grid: tuple[int, int] | int | None = None,
    kernel_size: int | None = None,
    n_sigma: float = 4.0,
    tolerance: float = 0.2,
    max_grid: int = 32,
    max_kernel_size: int = 255,
    identity_radius: float = 0.0,
) -> FieldSettings:
    """Suggest the grid and kernel size of a PSF field from the lens, and say why.

    The criterion of the module docstring, evaluated for every lens of the batch at once.
    Kernel size: ``K = 2·ceil(extent) + 1`` (odd, ≥ 3, ≤ ``max_kernel_size``; capping is stated
    in the reason). Grid: the smallest (gy from 1 to ``max_grid``, gx the nearest count giving
    square cells; a galloping search and bisection) keeping the interpolated first and second
    moments at every probe within ``tolerance``: centroid error ≤ tolerance·σ, covariance error
    ≤ tolerance·σ². A field that does not vary gets grid (1, 1). A batch takes the worst case
    over its lenses, leaving out those flagged as identity (``identity_radius``).

    Parameters
    ----------
    lens, image_size, pixel_pitch, model, axis, distortion
        As for :class:`~svblur.field.PSFField`.
    grid, kernel_size
        Given values are kept (and said to be given); only the missing ones are suggested.
    n_sigma : float
        Half-width of the kernel in standard deviations (default 4: 99.97 % of a Gaussian).
    tolerance : float
        Allowed relative moment error of the interpolated field (default 0.2: the covariance
        within 20 % and the centroid within 0.2σ everywhere, image corners included).
    max_grid, max_kernel_size : int
        Upper limits of the search.
    identity_radius : float
        Flag lenses whose PSF stays within this many pixels of the paraxial point everywhere
        (``|centroid offset| + 2σ_max``); 0 (default) flags none.

    Returns
    -------
    FieldSettings
        ``grid``, ``kernel_size``, ``reason``, the criterion values and ``per_lens``.

    Raises
    ------
    TypeError, ValueError
        For a non-Lens ``lens`` or an out-of-range parameter (named in the message).

    Examples
    --------
    >>> from svblur import presets
    >>> s = suggest_field_settings(presets.single_lens_camera(defocus=-0.084), (60, 80), 8 * 1.4e-3)
    >>> s.grid, s.kernel_size
    ((15, 20), 15)
    """
    kind = optics_kind(lens)
    if kind == "prescription":  # a real lens (docs/real_rays.md)
        entry = get_model(model, kind, allowed=model_names(kind, per_lens_choice=False))
        if kind in entry.compute:  # a real-lens model: sized from real spots
            g = None if grid is None else check_grid(grid, check_pair("image_size", image_size))
            return suggest_real_ray_settings(lens, image_size, pixel_pitch, axis=axis, distortion=distortion, grid=g,
                                             kernel_size=kernel_size, max_grid=max_grid,
                                             max_kernel_size=max_kernel_size)
        lens = lens.to_lens()  # the third-order models run on the paper's Lens of it
    lens = check_lens(lens)
    image_size = check_pair("image_size", image_size)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    get_model(model, "lens", allowed=model_names("lens", per_lens_choice=False))
    check_choice("distortion", distortion, DISTORTIONS)
    axis_rc, _ = check_axis(axis, image_size)
    n_sigma = require_finite_float("n_sigma", n_sigma, positive=True)
    tolerance = require_finite_float("tolerance", tolerance, positive=True)
    max_grid = check_positive_int("max_grid", max_grid)
    max_kernel_size = check_positive_int("max_kernel_size", max_kernel_size, minimum=3)
    identity_radius = require_finite_float("identity_radius", identity_radius)
    if identity_radius < 0:
        raise ValueError(f"identity_radius must be >= 0 px, got {identity_radius}")
    given_grid = None if grid is None else check_grid(grid, image_size)
    given_k = None if kernel_size is None else check_positive_int("kernel_size", kernel_size)
    H, W = image_size
    lens = lens.detach().to("cpu")  # a few thousand probe points: CPU, no graph (settings are ints)
    batch = lens.batch_shape
    lens_e = lens.reshape(tuple(batch) + (1, 1))
    k_e = distortion_coefficient(lens_e, pixel_pitch)
    check_warp_range(k_e, image_size, axis_rc, distortion)

    # --- kernel extent and reach, probed on a lattice with the borders -----------------------
    dev = lens.device
    pr = torch.linspace(0, H - 1, min(PROBE_LATTICE, H), dtype=torch.float64) - axis_rc[0]
    pc = torch.linspace(0, W - 1, min(PROBE_LATTICE, W), dtype=torch.float64) - axis_rc[1]
    full_pr, full_pc = pr, pc
    pr, pc = pr[: _mirror_half(pr)], pc[: _mirror_half(pc)]  # the lattice's quarter (all of it off-centre)
    qy, qx = torch.meshgrid(pr.to(dev), pc.to(dev), indexing="ij")
    sx, sy = source_points(k_e, qx, qy, distortion)
    ox, oy, s20, s11, s02 = _moments_px(lens_e, sx, sy, pixel_pitch, k_e, distortion)
    n_pts = qx.numel()
    ext_map = torch.maximum(ox.abs() + n_sigma * torch.sqrt(s20.clamp_min(0) + PIXEL_BOX_VARIANCE),
                            oy.abs() + n_sigma * torch.sqrt(s02.clamp_min(0) + PIXEL_BOX_VARIANCE))
    sig_max = torch.sqrt(((s20 + s02) / 2 + torch.sqrt(((s20 - s02) / 2) ** 2 + s11**2)).clamp_min(0))
    extent = _per_lens_max(ext_map, batch, n_pts).cpu()
    reach = _per_lens_max(torch.hypot(ox, oy) + 2 * sig_max, batch, n_pts).cpu()
    identity = reach < identity_radius if identity_radius > 0 else torch.zeros(batch, dtype=torch.bool)
    active = ~identity if bool((~identity).any()) else torch.ones(batch, dtype=torch.bool)
    ray_note = ""
    if model == "rays":  # the traced rays on the whole lattice (their spots are not mirrored to the bit)
        fy, fx = torch.meshgrid(full_pr.to(dev), full_pc.to(dev), indexing="ij")
        rays = _ray_extent(lens_e, batch, *source_points(k_e, fx, fy, distortion), pixel_pitch, k_e, distortion)
        if bool((rays[active] > extent[active]).any()):
            ray_note = " (the farthest traced ray, +1 px)"
        extent = torch.maximum(extent, rays)
    cap = max_kernel_size if max_kernel_size % 2 else max_kernel_size - 1
    needed_each = (2 * torch.ceil(extent) + 1).clamp_min(3).to(torch.int64)
    k_each = needed_each.clamp(max=cap)
    ext = float(extent[active].max())

    # --- kernel size ------------------------------------------------------------------------
    needed = max(3, 2 * math.ceil(ext) + 1)
    if given_k is not None:
        k_size = given_k
        k_reason = f"kernel_size {k_size} given by the caller"
        if needed > k_size:
            k_reason += f" (the largest PSF needs {needed}: it is truncated and renormalised)"
    else:
        worst_map = torch.broadcast_to(ext_map, tuple(batch) + ext_map.shape[len(batch):]).reshape(-1, n_pts)
        worst_map = worst_map[active.reshape(-1).to(worst_map.device)].amax(0)
        flat = int(torch.argmax(worst_map))
        at = (float(pr[flat // pc.numel()] + axis_rc[0]), float(pc[flat % pc.numel()] + axis_rc[1]))
        sel = active.to(dev)
        sigma_max = float(_per_lens_max(torch.sqrt(torch.maximum(s20, s02).clamp_min(0)), batch, n_pts)[sel].max())
        offset_max = float(_per_lens_max(torch.maximum(ox.abs(), oy.abs()), batch, n_pts)[sel].max())
        k_size = min(needed, cap)
        k_reason = (
            f"kernel_size {k_size}: the largest PSF reaches {ext:.1f} px from its kernel centre"
            f"{ray_note} (|centroid offset| + {n_sigma:g}σ; max σ {sigma_max:.2f} px, max offset "
            f"{offset_max:.2f} px, worst at pixel ({at[0]:.0f}, {at[1]:.0f}))"
        )
        if needed > k_size:
            k_reason += f", capped from {needed} at max_kernel_size"

    # --- grid: smallest whose interpolated moments stay within tolerance ---------------------
    errors = _GridErrors(lens_e, batch, image_size, axis_rc, pixel_pitch, k_e, distortion, active)
    if given_grid is not None:
        g = given_grid
        per_err, where = errors.get(g)
        err = float(per_err[active].max())
        g_reason = f"grid {g[0]}x{g[1]} given by the caller (interpolated-moment error {err:.3g})"
    else:
        gy, met = _smallest_grid(errors, H, W, max_grid, tolerance)
        g = errors.grid_of(gy)
        per_err, where = errors.get(g)
        err = errors.worst(gy)
        if g == (1, 1) and met:
            g_reason = f"grid 1x1: the PSF does not vary across the image (moment error {err:.3g} ≤ {tolerance:g})"
        elif met:
            g_reason = (
                f"grid {g[0]}x{g[1]}: the smallest with square cells whose bilinear interpolation keeps the "
                f"centroid within {tolerance:g}σ and the covariance within {tolerance:g}σ² "
                f"(worst {err:.3g} at pixel ({where[0]:.0f}, {where[1]:.0f}))"
            )
        else:
            g_reason = (
                f"grid {g[0]}x{g[1]} (max_grid): tolerance {tolerance:g} NOT met, interpolated-moment error "
                f"{err:.3g} at pixel ({where[0]:.0f}, {where[1]:.0f}); raise max_grid"
            )
    n_ident = int(identity.sum())
    id_reason = f"; {n_ident} of {identity.numel()} lenses below the identity radius left out" if n_ident else ""
    per_lens = LensSettings(extent, k_each, per_err, reach, identity)
    return FieldSettings(grid=g, kernel_size=k_size, reason=f"{k_reason}; {g_reason}{id_reason}.",
                         interpolation_error=err, kernel_extent_px=ext, kernel_size_needed=needed,
                         per_lens=per_lens)


def suggest_real_ray_settings(
    prescription: Any,
    image_size: tuple[int, int] | int,
    pixel_pitch: float,
    *,
    axis: tuple[float, float] | None = None,
    distortion: str = "warp",
    grid: tuple[int, int] | None = None,
    kernel_size: int | None = None,
    ray_aiming: str = "real",
    n_sigma: float = 3.0,
    tolerance: float = 0.1,
    max_grid: int = 32,
    max_kernel_size: int = 255,
    n_probes: int = 9,
    inverse_distortion: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None,
) -> FieldSettings:
    """Grid and K from real spots probed along the diagonal to the farthest corner.

    K = 2·ceil(max over probes of |centroid offset| + n_sigma·σ_max + ½) + 1 (σ_max² the largest
    eigenvalue of the spot covariance plus the pixel box 1/12), capped at ``max_kernel_size``. Grid:
    node spacing Δ such that the bilinear interpolation error (Δ²/8)|∂²v/∂ρ²| of the spot variance
    v = tr Σ + 1/6 stays below ``tolerance``·v and that of the centroid offset below 0.25 px, with the
    second derivatives from the probes; gy = ceil(H/Δ), gx = ceil(W/Δ), at most ``max_grid``.
    """
    size = check_pair("image_size", image_size)
    ax, _ = check_axis(axis, size)
    rho = corner_radius_px(size, ax)
    p = float(pixel_pitch)
    r = torch.linspace(0.0, rho, n_probes, dtype=torch.float64)
    q = r / math.sqrt(2.0)
    if inverse_distortion is not None:  # the field's s = D⁻¹(q)
        sx, sy = inverse_distortion(q, q)
    else:
        sx, sy = q, q
    with torch.no_grad():
        tr = trace_rays(prescription, sx * p, sy * p, plane="sensor", ray_aiming=ray_aiming, n_radial=8, n_angular=16)
    w = tr.weight * tr.wavelength_weights[:, None]
    cxq = (q * p if distortion == "warp" else sx * p)[:, None, None]
    X, Y = (tr.x - cxq) / p, (tr.y - cxq) / p
    tot = w.sum((-1, -2)).clamp_min(1e-300)
    mx, my = (w * X).sum((-1, -2)) / tot, (w * Y).sum((-1, -2)) / tot
    dx, dy = X - mx[:, None, None], Y - my[:, None, None]
    sxx = (w * dx * dx).sum((-1, -2)) / tot
    syy = (w * dy * dy).sum((-1, -2)) / tot
    sxy = (w * dx * dy).sum((-1, -2)) / tot
    lam_max = 0.5 * (sxx + syy) + torch.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2) + 1.0 / 12
    extent = float((torch.sqrt(mx**2 + my**2) + n_sigma * torch.sqrt(lam_max)).max()) + 0.5
    need = max(3, 2 * math.ceil(extent) + 1)
    reasons = []
    if kernel_size is None:
        K = min(need, max_kernel_size if max_kernel_size % 2 else max_kernel_size - 1)
        reasons.append(f"K={K} holds the largest real spot (offset + {n_sigma:g}σ = {extent:.1f} px)"
                       + (f", capped from {need}" if K < need else ""))
    else:
        K = kernel_size
    if grid is None:
        v = (sxx + syy + 1.0 / 6).numpy()
        off = torch.sqrt(mx**2 + my**2).numpy()
        dr = float(r[1] - r[0]) if n_probes > 1 else 1.0
        d2v = np.abs(np.diff(v, 2)) / dr**2 if n_probes > 2 else np.zeros(1)
        d2o = np.abs(np.diff(off, 2)) / dr**2 if n_probes > 2 else np.zeros(1)
        lim_v = np.sqrt(8 * tolerance * v[1:-1] / np.maximum(d2v, 1e-300)) if n_probes > 2 else np.array([np.inf])
        lim_o = np.sqrt(8 * 0.25 / np.maximum(d2o, 1e-300)) if n_probes > 2 else np.array([np.inf])
        delta = float(min(lim_v.min(), lim_o.min(), max(size)))
        H, W = size
        gy = int(min(max(2, math.ceil(H / max(delta, 1e-9))), max_grid))
        gx = int(min(max(2, math.ceil(W / max(delta, 1e-9))), max_grid))
        reasons.append(f"grid {gy}x{gx}: node spacing ≤ {delta:.0f} px keeps the interpolated spot variance within "
                       f"{100 * tolerance:g} % and the centroid within 0.25 px ({n_probes} real-ray probes)")
        g = (gy, gx)
    else:
        g = grid
    return FieldSettings(g, K, "; ".join(reasons) + "." if reasons else "given by the caller.", None, extent, need)


# -- photometry="relative": the nodes the darkening needs (docs/sensor.md) -----------------------------
def illumination_grid(optics: Any, image_size: tuple[int, int], pixel_pitch: float, grid: tuple[int, int],
                      axis: tuple[float, float] | None = None, *, tolerance: float = 1 / 255,
                      max_grid: int = 32) -> tuple[int, int]:
    """The smallest node grid (at least ``grid``) whose bilinear interpolation of the relative
    illumination between the nodes is within ``tolerance`` of it at every pixel (one 8-bit grey
    level by default): kernels that carry the illumination need the nodes the darkening needs,
    even where the PSF itself does not vary (a 1×1 grid would leave the corners bright)."""
    h, w = image_size
    m = relative_illumination_map(optics, image_size, pixel_pitch, axis=axis, dtype=torch.float64).detach()
    m = m.reshape(-1, h, w)
    gy, gx = grid
    while True:
        ry, rx = node_positions(h, gy), node_positions(w, gx)
        wy = bilinear_weights(torch.arange(h, dtype=torch.float64), ry)  # [gy, H]
        wx = bilinear_weights(torch.arange(w, dtype=torch.float64), rx)  # [gx, W]
        # the illumination at the nodes, by bilinear sampling of the per-pixel map
        sy, sx = _sample_weights(ry, h), _sample_weights(rx, w)
        nodes = sy @ m @ sx.T  # [B, gy, gx]
        approx = wy.T @ nodes @ wx
        err = float((approx - m).abs().max())
        if err <= tolerance or (gy >= min(max_grid, h) and gx >= min(max_grid, w)):
            return gy, gx
        gy, gx = min(gy + max(1, gy // 4), max_grid, h), min(gx + max(1, gx // 4), max_grid, w)


def _sample_weights(pos: Tensor, n: int) -> Tensor:
    """Linear-interpolation weights ``[len(pos), n]`` that sample a pixel row at fractional ``pos``."""
    t = pos.clamp(0, n - 1)
    lo = t.floor().clamp(max=max(n - 2, 0)).long()
    frac = t - lo
    s = torch.zeros(pos.numel(), n, dtype=torch.float64)
    idx = torch.arange(pos.numel())
    s[idx, lo] = 1 - frac
    if n > 1:
        s[idx, lo + 1] += frac
    return s
