"""The PSF field: lens PSF kernels sampled at a grid of nodes across the image.

Also the grid-free references of the blur model: :func:`per_pixel_blur` (every source pixel
with its own ``psf_kernel``) and :func:`traced_blur` (every source pixel's rays traced and
splatted where they land).

A :class:`PSFField` turns a :class:`~svblur.optics.Lens` and a sensor description (image size,
pixel pitch, optical axis) into the node kernels that
:class:`~svblur.operator.SpatiallyVaryingBlur` interpolates. It chooses nothing silently: the
grid and the kernel size are either given or suggested by :func:`suggest_field_settings`,
which says why (``field.settings.reason`` and ``field.explain()``).

Geometry (docs/architecture.md)
-------------------------------
Node ``(i, j)`` of a ``(gy, gx)`` grid on an ``(H, W)`` image sits at pixel row
``(i + 0.5)·H/gy − 0.5`` and column ``(j + 0.5)·W/gx − 0.5``. Pixel ``(row, col)`` maps to the
paraxial sensor point ``((col − axis_col)·p, (row − axis_row)·p)`` (mm), the optical axis being
the image centre ``((H − 1)/2, (W − 1)/2)`` unless ``axis=(row, col)`` is given. That point is
fed to ``psf_kernel(..., plane="sensor")``; each kernel is centred on its node's paraxial point,
so a kernel's own offset is the PSF's centroid shift (coma, distortion) relative to that point.

Distortion
----------
The centroid of the model (model.md §4, not in the paper) is
``r·x*·[1 − F R² − E M² |x*|²/Z1²]``. Written with the paraxial sensor point ``s = r·x*`` the
distortion part is ``d(s) = −E M² |s|²/Z2² · s``, a radial remap of the whole image that can
reach many pixels at the field edge. Spreading it through the kernels would need large kernels
for a pure displacement, so by default (``distortion="warp"``) the kernels exclude it and
:meth:`PSFField.warp` applies it as a geometric remap (``grid_sample``): the output pixel
``q`` takes the scene at ``s = D⁻¹(q)`` times the area ratio ``1/det ∂D/∂s`` (flux is kept, as
in the per-pixel model), and the node kernel at ``q`` is the PSF of ``s`` rendered about ``q``.
With ``E = 0`` the warp is the identity and does no work. The bilinear remap adds up to
0.25 px² of variance and, with the zero boundary, does not blur back light that the distortion
moves out of the frame (``docs/field.md``).
``distortion="kernel"`` keeps the shift inside the kernels (exact in the blur model, but the
kernels must be large enough to hold it).

Symmetry
--------
The Seidel model is rotationally symmetric about the axis. When the node layout is symmetric
about the axis (the default axis) and ``K`` is odd, the kernel at ``(−x, y)`` is the kernel at
``(x, y)`` with its columns reversed, the one at ``(x, −y)`` has its rows reversed, and on a
square image with a square grid the one at ``(y, x)`` is the transpose of the one at
``(x, y)``. ``symmetry="auto"`` computes only the kernels of one quadrant (one octant when the
transpose applies, about 1/8 of the nodes) and fills the rest by these exact index maps.
A rotation-based reduction (kernels along one radius, rotated by φ) would save nothing more on
a regular grid: almost every octant node has its own radius, so it would add interpolation
error without removing work; it is therefore not offered.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import (
    check_choice,
    check_pair,
    check_positive_int,
    require_finite_float,
    to_bchw,
)
from ..optics.moments import psf_moments
from ..optics.lens import Lens
from ..psf.kernel import psf_kernel

MODELS = ("gaussian", "skew_normal", "rays")
DISTORTIONS = ("warp", "kernel")
SYMMETRIES = ("auto", "none")
BOUNDARIES = ("zero", "reflect", "replicate", "circular")
_LENS_FIELDS = ("B", "C", "D", "E", "F", "aperture_radius", "pupil_magnification", "z1", "z2")
# psf_kernel arguments the field sets itself
_RESERVED_PSF_KWARGS = ("plane", "center", "dtype", "return_info", "lens", "x", "y", "pixel_pitch", "size", "model")
# barrel distortion folds over (the remap stops being invertible) at |E θ²| = 4/27 ≈ 0.148;
# the third-order model is far outside its validity long before, so cap it below the fold.
MAX_WARP_DISTORTION = 0.1
_WARP_MODE = "bilinear"
_PIXEL_BOX_VARIANCE = 1.0 / 12.0  # px², variance of the pixel box every rendered kernel includes


# ---------------------------------------------------------------------------------------------
# settings
# ---------------------------------------------------------------------------------------------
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
        The suggestion's criterion at the chosen grid (see :func:`suggest_field_settings`).
    kernel_extent_px : float or None
        Largest distance (px) from a kernel centre that the PSF reaches (offset + ``n_sigma``·σ).
    """

    grid: tuple[int, int]
    kernel_size: int
    reason: str
    interpolation_error: float | None = None
    kernel_extent_px: float | None = None


# ---------------------------------------------------------------------------------------------
# small pure functions: geometry
# ---------------------------------------------------------------------------------------------
def node_pixel_coordinates(image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pixel row and column of the grid nodes: ``(i + 0.5)·H/gy − 0.5``, ``(j + 0.5)·W/gx − 0.5``.

    Returns float64 tensors ``rows [gy]`` and ``cols [gx]``.
    """
    (H, W), (gy, gx) = image_size, grid
    rows = (torch.arange(gy, dtype=torch.float64) + 0.5) * (H / gy) - 0.5
    cols = (torch.arange(gx, dtype=torch.float64) + 0.5) * (W / gx) - 0.5
    return rows, cols


def _centred_offsets(n_pixels: int, n_nodes: int) -> Tensor:
    """Node offsets (px) from the image centre, exactly antisymmetric: ``n_pixels·((i+0.5)/n − 0.5)``.

    Equal to ``node_pixel_coordinates − (n_pixels − 1)/2`` up to rounding; the exact mirror
    symmetry makes the symmetric and the direct kernel computations evaluate identical points.
    """
    off = n_pixels * ((torch.arange(n_nodes, dtype=torch.float64) + 0.5) / n_nodes - 0.5)
    half = n_nodes // 2
    if half:
        off[:half] = -off[n_nodes - half :].flip(0)
    if n_nodes % 2:
        off[half] = 0.0
    return off


def _default_axis(image_size: tuple[int, int]) -> tuple[float, float]:
    H, W = image_size
    return ((H - 1) / 2.0, (W - 1) / 2.0)


def distortion_coefficient(lens: Lens, pixel_pitch: float) -> Tensor:
    """``k = E M² p²/Z2²`` (px⁻²): the distortion moves a point ``s`` (px from the axis) by ``−k|s|² s``.

    From the model's centroid (model.md §4, not in the paper):
    ``mean = r x* [1 − F R² − E M² |x*|²/Z1²]``; with the paraxial sensor point ``s = r x*``,
    ``|x*|²/Z1² = |s|²/Z2²``, so the distortion part is ``−E M² |s|²/Z2² · s``, finite at Z1 = ∞.
    Shape ``lens.batch_shape``, float64.
    """
    E = lens.E
    M = lens.pupil_magnification
    z2 = lens.z2
    k = E * M**2 * (pixel_pitch**2) / z2**2
    return torch.broadcast_to(k, lens.batch_shape)


def _distort(k: Tensor, sx: Tensor, sy: Tensor) -> tuple[Tensor, Tensor]:
    """Forward distortion ``D(s) = s (1 − k|s|²)`` (px)."""
    scale = 1.0 - k * (sx * sx + sy * sy)
    return sx * scale, sy * scale


def _undistort(k: Tensor, qx: Tensor, qy: Tensor, n_iter: int = 8) -> tuple[Tensor, Tensor]:
    """Solve ``D(s) = q`` for ``s`` (px): ``s = u q`` with ``u (1 − c u²) = 1``, ``c = k|q|²``.

    Newton's method from ``u = 1``; for ``|c| ≤ MAX_WARP_DISTORTION`` the map is monotone and
    eight steps reach rounding level. Differentiable in ``k`` (autograd through the steps).
    """
    c = k * (qx * qx + qy * qy)
    u = torch.ones_like(c)
    for _ in range(n_iter):
        g = u - c * u**3 - 1.0
        u = u - g / (1.0 - 3.0 * c * u * u)
    return qx * u, qy * u


def _lens_with_trailing_dims(lens: Lens, n: int) -> Lens:
    """The same lens with every field shaped ``batch_shape + (1,)*n`` (to broadcast with points)."""
    if n == 0:
        return lens
    shape = tuple(lens.batch_shape)
    fields = {
        name: torch.broadcast_to(getattr(lens, name), shape).reshape(shape + (1,) * n) for name in _LENS_FIELDS
    }
    return lens.replace(**fields)


# ---------------------------------------------------------------------------------------------
# symmetry plan: which nodes to compute, and how the others follow from them
# ---------------------------------------------------------------------------------------------
@dataclass
class _SymmetryPlan:
    """Points to evaluate and the exact index maps that rebuild the full ``(gy, gx)`` field."""

    px: Tensor  # [m] x offsets (px from the axis) of the computed nodes
    py: Tensor  # [m]
    kind: str  # "none" | "mirror" | "mirror+transpose"
    # rebuilding: computed [.., m, K, K] -> quadrant [.., ny, nx, K, K] -> full [.., gy, gx, K, K]
    quad_index: Tensor | None = None  # [ny*nx] index into the m computed kernels
    quad_transpose: Tensor | None = None  # [ny, nx] bool
    row_index: Tensor | None = None  # [gy] quadrant row of each full row
    row_flip: Tensor | None = None  # [gy] bool
    col_index: Tensor | None = None  # [gx]
    col_flip: Tensor | None = None  # [gx] bool
    quad_shape: tuple[int, int] = (0, 0)


def _symmetry_plan(off_y: Tensor, off_x: Tensor, centred: bool, kernel_size: int, symmetry: str) -> _SymmetryPlan:
    gy, gx = off_y.numel(), off_x.numel()
    full_y, full_x = torch.meshgrid(off_y, off_x, indexing="ij")
    if symmetry == "none" or not centred or kernel_size % 2 == 0 or gy * gx == 1:
        return _SymmetryPlan(px=full_x.reshape(-1), py=full_y.reshape(-1), kind="none")
    hy, hx = gy // 2, gx // 2
    vy, vx = off_y[hy:], off_x[hx:]  # non-negative offsets, ascending
    ny, nx = vy.numel(), vx.numel()
    rows = torch.arange(gy)
    cols = torch.arange(gx)
    row_index = torch.where(rows >= hy, rows, gy - 1 - rows) - hy
    col_index = torch.where(cols >= hx, cols, gx - 1 - cols) - hx
    row_flip, col_flip = rows < hy, cols < hx
    transposable = ny == nx and bool(torch.equal(vy, vx))
    if transposable:
        a, b = torch.triu_indices(ny, nx)  # computed nodes: y = v[a] <= x = v[b]
        lookup = torch.full((ny, nx), -1, dtype=torch.long)
        lookup[a, b] = torch.arange(a.numel())
        aa, bb = torch.meshgrid(torch.arange(ny), torch.arange(nx), indexing="ij")
        quad_index = lookup[torch.minimum(aa, bb), torch.maximum(aa, bb)].reshape(-1)
        return _SymmetryPlan(
            px=vx[b], py=vy[a], kind="mirror+transpose", quad_index=quad_index, quad_transpose=aa > bb,
            row_index=row_index, row_flip=row_flip, col_index=col_index, col_flip=col_flip, quad_shape=(ny, nx),
        )
    qy, qx = torch.meshgrid(vy, vx, indexing="ij")
    return _SymmetryPlan(
        px=qx.reshape(-1), py=qy.reshape(-1), kind="mirror", quad_index=torch.arange(ny * nx),
        quad_transpose=torch.zeros(ny, nx, dtype=torch.bool), row_index=row_index, row_flip=row_flip,
        col_index=col_index, col_flip=col_flip, quad_shape=(ny, nx),
    )


def _rebuild(values: Tensor, plan: _SymmetryPlan, grid: tuple[int, int], *, kernels: bool) -> Tensor:
    """Map computed values ``[..., m, (K, K)]`` to the full field ``[..., gy, gx, (K, K)]``.

    With ``kernels=True`` the trailing two dims are kernels and are flipped/transposed as the
    symmetry requires; with ``kernels=False`` values are per-node scalars (e.g. flags).
    """
    gy, gx = grid
    tail = 2 if kernels else 0
    lead = values.shape[: values.ndim - 1 - tail]
    if plan.kind == "none":
        return values.reshape(lead + (gy, gx) + values.shape[values.ndim - tail :])
    ny, nx = plan.quad_shape
    dev = values.device
    k_dims = values.shape[values.ndim - tail :]
    quad = values.index_select(values.ndim - 1 - tail, plan.quad_index.to(dev))
    quad = quad.reshape(lead + (ny, nx) + k_dims)
    if kernels and plan.kind == "mirror+transpose":
        mask = plan.quad_transpose.to(dev)[:, :, None, None]
        quad = torch.where(mask, quad.transpose(-1, -2), quad)
    row_dim = quad.ndim - 2 - tail
    full = quad.index_select(row_dim, plan.row_index.to(dev)).index_select(row_dim + 1, plan.col_index.to(dev))
    if kernels:
        full = torch.where(plan.col_flip.to(dev)[None, :, None, None], full.flip(-1), full)
        full = torch.where(plan.row_flip.to(dev)[:, None, None, None], full.flip(-2), full)
    return full


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def _check_lens(lens: object) -> Lens:
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    return lens


def _check_axis(axis: object, image_size: tuple[int, int]) -> tuple[tuple[float, float], bool]:
    default = _default_axis(image_size)
    if axis is None:
        return default, True
    if not isinstance(axis, (tuple, list)) or len(axis) != 2:
        raise TypeError(f"axis must be None or a pair (row, col) of pixel coordinates, got {axis!r}")
    row = require_finite_float("axis[0] (row)", axis[0])
    col = require_finite_float("axis[1] (col)", axis[1])
    centred = abs(row - default[0]) < 1e-9 and abs(col - default[1]) < 1e-9
    return (row, col), centred


def _check_grid(grid: object, image_size: tuple[int, int]) -> tuple[int, int]:
    gy, gx = check_pair("grid", grid)
    H, W = image_size
    if gy > H or gx > W:
        raise ValueError(f"grid must not have more nodes than pixels: grid {(gy, gx)} on image_size {(H, W)}")
    return gy, gx


def _check_dtype(dtype: object) -> torch.dtype:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
    return dtype


def _check_psf_kwargs(psf_kwargs: dict[str, Any]) -> dict[str, Any]:
    bad = sorted(set(psf_kwargs) & set(_RESERVED_PSF_KWARGS))
    if bad:
        raise TypeError(
            f"psf_kwargs must not contain {bad}: PSFField sets them itself "
            f"(plane='sensor', center from the node, dtype= its own argument)"
        )
    return dict(psf_kwargs)


# ---------------------------------------------------------------------------------------------
# suggestion
# ---------------------------------------------------------------------------------------------
def _moments_px(lens: Lens, sx: Tensor, sy: Tensor, pixel_pitch: float, k: Tensor, distortion: str):
    """Centroid offset from the kernel centre (px) and covariance (px²) at paraxial points ``s`` (px).

    ``sx``, ``sy`` broadcast with ``lens.batch_shape`` (already shaped with trailing dims).
    """
    p = pixel_pitch
    m = psf_moments(lens, sx * p, sy * p, plane="sensor")
    if distortion == "warp":
        cx, cy = _distort(k, sx, sy)
    else:
        cx, cy = sx, sy
    ox = m.mean_x / p - cx
    oy = m.mean_y / p - cy
    return ox, oy, m.mu20 / p**2, m.mu11 / p**2, m.mu02 / p**2


def _bilinear_matrix(pos: Tensor, nodes: Tensor) -> Tensor:
    """``[P, n]`` weights of the operator's bilinear (hat) interpolation at ``pos``, constant beyond the ends."""
    n = nodes.numel()
    if n == 1:
        return torch.ones(pos.numel(), 1, dtype=pos.dtype)
    step = nodes[1] - nodes[0]
    t = ((pos - nodes[0]) / step).clamp(0, n - 1)
    lo = t.floor().long().clamp(max=n - 2)
    w = t - lo.to(t.dtype)
    m = torch.zeros(pos.numel(), n, dtype=pos.dtype)
    rows = torch.arange(pos.numel())
    m[rows, lo] = 1 - w
    m[rows, lo + 1] += w
    return m


def _interpolation_error(lens_e: Lens, image_size, grid, axis, pixel_pitch, k_e, distortion) -> tuple[float, tuple[float, float]]:
    """Largest moment error of the bilinearly interpolated field, relative to the PSF size.

    Interpolating kernels interpolates their mass-1 moments about the kernel centre, so the
    interpolated PSF at a probe point has offset ``m̄ = Σ w m_k`` and covariance
    ``Σ w (Σ_k + m_k m_kᵀ) − m̄ m̄ᵀ``, exactly. The error is the larger of
    ``|m̄ − m|/σ_ref`` and ``‖Σ̄ − Σ‖_F/σ_ref²`` with ``σ_ref² = tr Σ/2 + 1/12 px²`` (the
    pixel box), over probes at the nodes, the cell midpoints and the image borders.
    Returns the error and the probe pixel ``(row, col)`` where it is largest.
    """
    H, W = image_size
    rows, cols = node_pixel_coordinates(image_size, grid)

    def probes(nodes: Tensor, n_pix: int) -> Tensor:
        mids = (nodes[1:] + nodes[:-1]) / 2
        extra = torch.tensor([0.0, n_pix - 1.0], dtype=torch.float64)
        return torch.unique(torch.cat([nodes, mids, extra]))

    pr, pc = probes(rows, H), probes(cols, W)
    ar, ac = axis
    # node moments [..., gy, gx]
    ny_, nx_ = torch.meshgrid(rows - ar, cols - ac, indexing="ij")
    node = _moments_px(lens_e, *_source_points(k_e, nx_, ny_, distortion), pixel_pitch, k_e, distortion)
    # probe moments [..., Py, Px]
    py_, px_ = torch.meshgrid(pr - ar, pc - ac, indexing="ij")
    true = _moments_px(lens_e, *_source_points(k_e, px_, py_, distortion), pixel_pitch, k_e, distortion)
    wr, wc = _bilinear_matrix(pr, rows), _bilinear_matrix(pc, cols)

    def interp(v: Tensor) -> Tensor:  # separable: [Py, gy] @ v[..., gy, gx] @ [gx, Px]
        return wr @ torch.broadcast_to(v, node[0].shape) @ wc.T

    ox, oy, s20, s11, s02 = node
    mx, my = interp(ox), interp(oy)
    e20 = interp(s20 + ox * ox) - mx * mx
    e11 = interp(s11 + ox * oy) - mx * my
    e02 = interp(s02 + oy * oy) - my * my
    tx, ty, t20, t11, t02 = true
    ref = (t20 + t02) / 2 + _PIXEL_BOX_VARIANCE
    err_mean = torch.sqrt((mx - tx) ** 2 + (my - ty) ** 2) / torch.sqrt(ref)
    err_cov = torch.sqrt((e20 - t20) ** 2 + 2 * (e11 - t11) ** 2 + (e02 - t02) ** 2) / ref
    err = torch.maximum(err_mean, err_cov).detach()
    err = err.reshape(-1, pr.numel(), pc.numel()).amax(0)
    flat = int(torch.argmax(err))
    where = (float(pr[flat // pc.numel()]), float(pc[flat % pc.numel()]))
    return float(err.max()), where


def _source_points(k: Tensor, qx: Tensor, qy: Tensor, distortion: str) -> tuple[Tensor, Tensor]:
    """Paraxial source point (px) whose PSF the field shows at output position ``q``."""
    if distortion == "warp":
        return _undistort(k, qx, qy)
    return qx + 0 * k, qy + 0 * k


def suggest_field_settings(
    lens: Lens,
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
) -> FieldSettings:
    """Suggest the grid and kernel size of a PSF field from the lens, and say why.

    Kernel size: the largest PSF extent over the image, ``|centroid offset| + n_sigma·σ`` per
    axis (σ including the 1/12 px² pixel box), probed on a 33×33 lattice that includes the image
    borders; for ``model="rays"`` also the farthest traced ray. ``K = 2·ceil(extent) + 1``
    (odd, ≥ 3, ≤ ``max_kernel_size``; capping is stated in the reason).

    Grid: the smallest grid (gy from 1 to ``max_grid``, gx the nearest count giving square
    cells; found by a galloping search and bisection, which assumes the error falls with the
    grid, as it does in practice) whose bilinear interpolation of the node PSFs keeps the first and second moments at
    every probe (nodes, cell midpoints, image borders) within ``tolerance`` of the model's:
    centroid error ≤ tolerance·σ and covariance error ≤ tolerance·σ² (see
    ``_interpolation_error``; exact for the interpolated kernels' moments). A field that does
    not vary gets grid (1, 1). Batched lenses take the worst case over the batch.

    Parameters
    ----------
    lens, image_size, pixel_pitch, model, axis, distortion
        As for :class:`PSFField`.
    grid, kernel_size
        Given values are kept (and said to be given); only the missing ones are suggested.
    n_sigma : float
        Half-width of the kernel in standard deviations (default 4: 99.97 % of a Gaussian).
    tolerance : float
        Allowed relative moment error of the interpolated field (default 0.2: the covariance
        within 20 % and the centroid within 0.2σ everywhere, image corners included).
    max_grid, max_kernel_size : int
        Upper limits of the search.

    Returns
    -------
    FieldSettings
        ``grid``, ``kernel_size``, ``reason`` and the criterion values.

    Raises
    ------
    TypeError, ValueError
        For a non-Lens ``lens`` or an out-of-range parameter (named in the message).
    """
    lens = _check_lens(lens)
    image_size = check_pair("image_size", image_size)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    check_choice("model", model, MODELS)
    check_choice("distortion", distortion, DISTORTIONS)
    axis_rc, _ = _check_axis(axis, image_size)
    n_sigma = require_finite_float("n_sigma", n_sigma, positive=True)
    tolerance = require_finite_float("tolerance", tolerance, positive=True)
    max_grid = check_positive_int("max_grid", max_grid)
    max_kernel_size = check_positive_int("max_kernel_size", max_kernel_size, minimum=3)
    given_grid = None if grid is None else _check_grid(grid, image_size)
    given_k = None if kernel_size is None else check_positive_int("kernel_size", kernel_size)
    H, W = image_size
    lens = lens.detach().to("cpu")  # a few thousand probe points: CPU, no graph (settings are ints)
    lens_e = _lens_with_trailing_dims(lens, 2)
    k_e = distortion_coefficient(lens, pixel_pitch).reshape(tuple(lens.batch_shape) + (1, 1))
    _check_warp_range(k_e, image_size, axis_rc, distortion)

    # --- kernel extent, probed on a lattice with the borders -------------------------------
    n_probe = 33
    pr = torch.linspace(0, H - 1, min(n_probe, H), dtype=torch.float64) - axis_rc[0]
    pc = torch.linspace(0, W - 1, min(n_probe, W), dtype=torch.float64) - axis_rc[1]
    qy, qx = torch.meshgrid(pr, pc, indexing="ij")
    sx, sy = _source_points(k_e, qx, qy, distortion)
    ox, oy, s20, _, s02 = (t.detach() for t in _moments_px(lens_e, sx, sy, pixel_pitch, k_e, distortion))
    ext_x = ox.abs() + n_sigma * torch.sqrt(s20.clamp_min(0) + _PIXEL_BOX_VARIANCE)
    ext_y = oy.abs() + n_sigma * torch.sqrt(s02.clamp_min(0) + _PIXEL_BOX_VARIANCE)
    extent_map = torch.maximum(ext_x, ext_y)
    extent = float(extent_map.max())
    flat = int(torch.argmax(extent_map.reshape(-1, qx.numel()).amax(0)))
    at = (float(pr[flat // pc.numel()] + axis_rc[0]), float(pc[flat % pc.numel()] + axis_rc[1]))
    sigma_max = float(torch.sqrt(torch.maximum(s20, s02).clamp_min(0)).max())
    offset_max = float(torch.maximum(ox.abs(), oy.abs()).max())
    ray_note = ""
    if model == "rays":
        from ..optics.trace import trace_spots

        spots = trace_spots(lens_e, sx * pixel_pitch, sy * pixel_pitch, plane="sensor")
        cx, cy = _distort(k_e, sx, sy) if distortion == "warp" else (sx, sy)
        reach = torch.maximum(
            (spots.x / pixel_pitch - cx[..., None]).abs(), (spots.y / pixel_pitch - cy[..., None]).abs()
        )
        ray_extent = float(reach.detach().max()) + 1.0  # + one pixel for the pixel integration
        if ray_extent > extent:
            extent = ray_extent
            ray_note = " (the farthest traced ray, +1 px)"
    if given_k is not None:
        k_size = given_k
        k_reason = f"kernel_size {k_size} given by the caller"
        needed = 2 * math.ceil(extent) + 1
        if needed > k_size:
            k_reason += f" (the largest PSF needs {needed}: it is truncated and renormalised)"
    else:
        needed = max(3, 2 * math.ceil(extent) + 1)
        k_size = min(needed, max_kernel_size if max_kernel_size % 2 else max_kernel_size - 1)
        k_reason = (
            f"kernel_size {k_size}: the largest PSF reaches {extent:.1f} px from its kernel centre"
            f"{ray_note} (|centroid offset| + {n_sigma:g}σ; max σ {sigma_max:.2f} px, max offset "
            f"{offset_max:.2f} px, worst at pixel ({at[0]:.0f}, {at[1]:.0f}))"
        )
        if needed > k_size:
            k_reason += f", capped from {needed} at max_kernel_size"

    # --- grid: smallest whose interpolated moments stay within tolerance ---------------------
    if given_grid is not None:
        g = given_grid
        err, where = _interpolation_error(lens_e, image_size, g, axis_rc, pixel_pitch, k_e, distortion)
        g_reason = f"grid {g[0]}x{g[1]} given by the caller (interpolated-moment error {err:.3g})"
    else:
        cache: dict[int, tuple[float, tuple[float, float]]] = {}

        def grid_of(gy: int) -> tuple[int, int]:
            return gy, min(W, max(1, round(gy * W / H)))

        def error_of(gy: int) -> float:
            if gy not in cache:
                cache[gy] = _interpolation_error(lens_e, image_size, grid_of(gy), axis_rc, pixel_pitch, k_e, distortion)
            return cache[gy][0]

        # Galloping search, then bisection: the border (clamped) zone makes the error about first
        # order in the node spacing, so gy·err/tolerance predicts the next candidate.
        g_max = min(max_grid, H)
        lo, hi = 0, None  # lo: largest gy known to fail (0: none), hi: smallest known to pass
        gy = 1
        while True:
            e = error_of(gy)
            if e <= tolerance:
                hi = gy
                break
            lo = gy
            if gy >= g_max:
                break
            gy = min(g_max, max(gy + 1, math.ceil(gy * e / tolerance)))
        met = hi is not None
        if met:
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if error_of(mid) <= tolerance:
                    hi = mid
                else:
                    lo = mid
            gy = hi
        g = grid_of(gy)
        err, where = cache[gy]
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
    return FieldSettings(grid=g, kernel_size=k_size, reason=f"{k_reason}; {g_reason}.",
                         interpolation_error=err, kernel_extent_px=extent)


def _check_warp_range(k_e: Tensor, image_size: tuple[int, int], axis: tuple[float, float], distortion: str) -> float:
    """Largest relative distortion |k|·ρ² at the image corners; too large for a warp -> ValueError."""
    H, W = image_size
    ar, ac = axis
    rho2 = max((r - ar) ** 2 + (c - ac) ** 2 for r in (0.0, H - 1.0) for c in (0.0, W - 1.0))
    worst = float(k_e.detach().abs().max()) * rho2
    if distortion == "warp" and worst > MAX_WARP_DISTORTION:
        raise ValueError(
            f"lens.E gives a relative distortion |E θ²| = {worst:.3g} at the image corner; distortion='warp' "
            f"allows at most {MAX_WARP_DISTORTION:g} (the remap folds over at 4/27); use distortion='kernel'"
        )
    return worst


# ---------------------------------------------------------------------------------------------
# the field
# ---------------------------------------------------------------------------------------------
class PSFField:
    """Lens PSF kernels at a ``(gy, gx)`` grid of nodes across an ``(H, W)`` image.

    Parameters
    ----------
    lens : Lens
        Any batch shape: ``()`` gives kernels ``[gy, gx, K, K]``, ``(C,)`` per-channel
        ``[C, gy, gx, K, K]``, ``(B, C)`` or ``(B, 1)`` per-sample ``[B, C, gy, gx, K, K]``.
    image_size : (H, W) or int
    pixel_pitch : float
        Pixel pitch (mm), square pixels.
    grid : (gy, gx) or int, optional
        Node grid; suggested by :func:`suggest_field_settings` when not given.
    kernel_size : int, optional
        K; suggested when not given. Odd K keeps the kernel centre on a pixel (and lets the
        field use the exact mirror symmetry).
    model : {"gaussian", "skew_normal", "rays"}
        PSF model passed to :func:`~svblur.psf.psf_kernel`.
    axis : (row, col), optional
        Pixel position of the optical axis; default the image centre ``((H−1)/2, (W−1)/2)``.
    distortion : {"warp", "kernel"}
        Where the distortion (E) shift of the centroid goes (module docstring).
    dtype, device
        Of the kernels (optics runs in float64 inside ``psf_kernel``).
    symmetry : {"auto", "none"}, keyword-only
        ``"auto"`` computes one quadrant/octant of the kernels and fills the rest by exact flips
        and transposes where the layout allows (centred axis, odd K); ``"none"`` computes all.
    **psf_kwargs
        Passed to ``psf_kernel`` (e.g. ``variance_floor``, ``wavelength``).

    Attributes
    ----------
    kernels : Tensor ``lens.batch_shape + (gy, gx, K, K)``, each kernel sums to 1.
    settings : FieldSettings  (what was chosen and why)
    node_rows, node_cols : Tensor ``[gy]``, ``[gx]`` pixel coordinates of the nodes.
    node_x, node_y : Tensor ``[gy, gx]`` paraxial sensor points (mm) of the nodes.
    clipped : Tensor or None  skew-normal clipping flags ``lens.batch_shape + (gy, gx)``.
    symmetry_used : str  ``"none"``, ``"mirror"`` or ``"mirror+transpose"``.
    n_kernels_computed : int  kernels evaluated per lens (the rest follow by symmetry).
    """

    def __init__(
        self,
        lens: Lens,
        image_size: tuple[int, int] | int,
        pixel_pitch: float,
        grid: tuple[int, int] | int | None = None,
        kernel_size: int | None = None,
        model: str = "gaussian",
        *,
        axis: tuple[float, float] | None = None,
        distortion: str = "warp",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        symmetry: str = "auto",
        **psf_kwargs: Any,
    ) -> None:
        t0 = time.perf_counter()
        self.lens = _check_lens(lens)
        self.image_size = check_pair("image_size", image_size)
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        self.model = check_choice("model", model, MODELS)
        self.distortion = check_choice("distortion", distortion, DISTORTIONS)
        self.symmetry = check_choice("symmetry", symmetry, SYMMETRIES)
        self.axis, self._centred = _check_axis(axis, self.image_size)
        self.dtype = _check_dtype(dtype)
        self.device = torch.device(device) if device is not None else None
        self.psf_kwargs = _check_psf_kwargs(psf_kwargs)
        grid = None if grid is None else _check_grid(grid, self.image_size)
        kernel_size = None if kernel_size is None else check_positive_int("kernel_size", kernel_size)
        if self.device is not None:
            self.lens = self.lens.to(self.device)
        dev = self.device if self.device is not None else self.lens.E.device

        k = distortion_coefficient(self.lens, self.pixel_pitch)
        self.distortion_coefficient = k
        self.max_distortion = _check_warp_range(k, self.image_size, self.axis, self.distortion)
        self._warp_is_identity = self.distortion == "kernel" or bool((self.lens.E == 0).all())

        if grid is None or kernel_size is None:
            self.settings = suggest_field_settings(
                self.lens, self.image_size, self.pixel_pitch, model=self.model,
                axis=None if self._centred else self.axis, distortion=self.distortion,
                grid=grid, kernel_size=kernel_size,
            )
            self._settings_suggested = True
        else:
            self.settings = FieldSettings(grid, kernel_size, f"grid {grid[0]}x{grid[1]} and kernel_size "
                                          f"{kernel_size} given by the caller.")
            self._settings_suggested = False
        self.grid = self.settings.grid
        self.kernel_size = self.settings.kernel_size

        H, W = self.image_size
        gy, gx = self.grid
        self.node_rows, self.node_cols = node_pixel_coordinates(self.image_size, self.grid)
        if self._centred:
            off_y, off_x = _centred_offsets(H, gy), _centred_offsets(W, gx)
        else:
            off_y, off_x = self.node_rows - self.axis[0], self.node_cols - self.axis[1]
        ny, nx = torch.meshgrid(off_y, off_x, indexing="ij")
        self.node_x, self.node_y = nx * self.pixel_pitch, ny * self.pixel_pitch

        plan = _symmetry_plan(off_y, off_x, self._centred, self.kernel_size, self.symmetry)
        self.symmetry_used = plan.kind
        self.n_kernels_computed = plan.px.numel()
        kernels, clipped = self._compute(plan.px.to(dev), plan.py.to(dev), k.to(dev))
        self.kernels = _rebuild(kernels, plan, self.grid, kernels=True)
        self.clipped = None if clipped is None else _rebuild(clipped, plan, self.grid, kernels=False)
        self.build_time_s = time.perf_counter() - t0
        self._operators: dict[str, Any] = {}
        self._warp_grid_cache: tuple | None = None

    # -- kernels -------------------------------------------------------------------------------
    def _compute(self, qx: Tensor, qy: Tensor, k: Tensor) -> tuple[Tensor, Tensor | None]:
        """Kernels ``batch + (m, K, K)`` at output offsets ``q`` (px from the axis), one batched call."""
        p = self.pixel_pitch
        lens_e = _lens_with_trailing_dims(self.lens, 1)
        center = None
        if self.distortion == "warp" and not self._warp_is_identity:
            k_e = k.reshape(tuple(self.lens.batch_shape) + (1,))
            sx, sy = _undistort(k_e, qx, qy)
            shape = sx.shape
            center = (torch.broadcast_to(qx * p, shape), torch.broadcast_to(qy * p, shape))
            x, y = sx * p, sy * p
        else:
            x, y = qx * p, qy * p
        out = psf_kernel(
            lens_e, x, y, p, self.kernel_size, model=self.model, center=center, plane="sensor",
            dtype=self.dtype, return_info=True, **self.psf_kwargs,
        )
        kern, info = out
        shape = tuple(self.lens.batch_shape) + (qx.numel(), self.kernel_size, self.kernel_size)
        kern = torch.broadcast_to(kern, shape)
        clipped = getattr(info, "clipped", None)
        if clipped is not None:
            clipped = torch.broadcast_to(clipped, shape[:-2])
        return kern, clipped

    # -- distortion ----------------------------------------------------------------------------
    def _warp_grid(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Sampling grid ``batch + (H, W, 2)`` of ``D⁻¹`` (normalised, align_corners=True) and the
        flux factor ``batch + (H, W)``, ``1/det ∂D/∂s`` at the source points; cached per device/dtype."""
        key = (str(device), dtype)
        if self._warp_grid_cache is not None and self._warp_grid_cache[0] == key:
            return self._warp_grid_cache[1]
        H, W = self.image_size
        rows = torch.arange(H, dtype=torch.float64, device=device) - self.axis[0]
        cols = torch.arange(W, dtype=torch.float64, device=device) - self.axis[1]
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        k = self.distortion_coefficient.to(device).reshape(tuple(self.lens.batch_shape) + (1, 1))
        sx, sy = _undistort(k, qx, qy)
        col = sx + self.axis[1]
        row = sy + self.axis[0]
        gxn = 2 * col / (W - 1) - 1 if W > 1 else torch.zeros_like(col)
        gyn = 2 * row / (H - 1) - 1 if H > 1 else torch.zeros_like(row)
        grid = torch.stack([gxn, gyn], dim=-1).to(dtype)
        # D(s) = s (1 − k|s|²) stretches radially by 1 − 3k|s|² and tangentially by 1 − k|s|²;
        # each source pixel's light is conserved, so the remapped irradiance is divided by the
        # area ratio (the per-pixel scatter model does the same implicitly).
        c = k * (sx * sx + sy * sy)
        flux = (1.0 / ((1.0 - 3.0 * c) * (1.0 - c))).to(dtype)
        if not (grid.requires_grad or flux.requires_grad):
            self._warp_grid_cache = (key, (grid, flux))
        return grid, flux

    def warp(self, x: Tensor, boundary: str = "zero") -> Tensor:
        """Apply the lens distortion as a geometric remap (bilinear ``grid_sample``), conserving flux.

        Output pixel ``q`` takes the input at ``s = D⁻¹(q)``, ``D(s) = s(1 − k|s|²)`` with
        ``k = E M² p²/Z2²`` (see :func:`distortion_coefficient`), times ``1/det ∂D/∂s`` =
        ``1/((1 − 3k|s|²)(1 − k|s|²))``: the light of each scene point is kept, as in the
        per-pixel model where every source pixel's PSF (which carries the distortion shift)
        sums to one. Returns ``x`` itself (no work) when the lens has ``E = 0`` or the field was
        built with ``distortion="kernel"``.
        ``boundary`` says what the scene is outside the image, as for the blur: ``"zero"`` ->
        zeros, ``"reflect"`` -> reflection, ``"replicate"``/``"circular"`` -> border.
        Input HW, CHW or BCHW with spatial size ``image_size``; per-channel / per-sample lenses
        warp each channel / sample with its own distortion.
        """
        check_choice("boundary", boundary, BOUNDARIES)
        xb, restore = to_bchw(x)
        self._check_image(xb)
        if self._warp_is_identity:
            return x
        B, C, H, W = xb.shape
        grid, flux = self._warp_grid(xb.device, xb.dtype)
        pad = {"zero": "zeros", "reflect": "reflection", "replicate": "border", "circular": "border"}[boundary]
        bs = tuple(self.lens.batch_shape)
        if len(bs) == 0:
            out = F_nn.grid_sample(xb, grid.expand(B, H, W, 2), mode=_WARP_MODE, padding_mode=pad, align_corners=True)
            return restore(out * flux)
        grid = grid.reshape((1,) * (2 - len(bs)) + bs + (H, W, 2))
        grid = torch.broadcast_to(grid, (B, C, H, W, 2)).reshape(B * C, H, W, 2)
        flux = flux.reshape((1,) * (2 - len(bs)) + bs + (H, W))
        out = F_nn.grid_sample(xb.reshape(B * C, 1, H, W), grid, mode=_WARP_MODE, padding_mode=pad,
                               align_corners=True)
        return restore(out.reshape(B, C, H, W) * flux)

    def _check_image(self, xb: Tensor) -> None:
        if tuple(xb.shape[-2:]) != self.image_size:
            raise ValueError(
                f"x must have spatial size image_size {self.image_size} of this field, got {tuple(xb.shape[-2:])}"
            )

    # -- operator ------------------------------------------------------------------------------
    def operator(self, boundary: str = "zero", **kw: Any):
        """The blur as a :class:`~svblur.operator.SpatiallyVaryingBlur` over these kernels."""
        from ..operator.blur import SpatiallyVaryingBlur

        return SpatiallyVaryingBlur(self.kernels, boundary=boundary, **kw)

    def apply(self, x: Tensor, boundary: str = "zero", **operator_kwargs: Any) -> Tensor:
        """Warp (distortion) then blur: the image the lens forms of scene ``x``.

        ``boundary`` is used for both; ``operator_kwargs`` (``window=``, ``method=``) go to the
        operator, which is cached per setting.
        """
        xb, _ = to_bchw(x)
        self._check_image(xb)
        key = repr((boundary, sorted(operator_kwargs.items())))
        op = self._operators.get(key)
        if op is None:
            op = self._operators[key] = self.operator(boundary=boundary, **operator_kwargs)
        return op(self.warp(x, boundary=boundary))

    # -- reporting -----------------------------------------------------------------------------
    def explain(self) -> str:
        """What this field is and what it chose, in a few lines."""
        H, W = self.image_size
        gy, gx = self.grid
        K = self.kernel_size
        bs = tuple(self.lens.batch_shape)
        n_lens = math.prod(bs) if bs else 1
        total = gy * gx
        lines = [
            f"PSFField: {self.model} kernels on a {gy}x{gx} grid, K={K}, for a {H}x{W} image "
            f"at pixel pitch {self.pixel_pitch * 1000:.4g} µm",
            f"  optical axis at pixel (row {self.axis[0]:.1f}, col {self.axis[1]:.1f})"
            + (" (image centre)" if self._centred else ""),
            f"  settings ({'suggested' if self._settings_suggested else 'given'}): {self.settings.reason}",
            f"  kernels {tuple(self.kernels.shape)} {str(self.dtype).replace('torch.', '')} on "
            f"{self.kernels.device}; lens batch {bs if bs else 'scalar'}",
            f"  symmetry: {self.symmetry_used}; {self.n_kernels_computed} of {total} node kernels computed per lens"
            f" ({self.n_kernels_computed * n_lens} in all), built in {self.build_time_s * 1000:.1f} ms",
        ]
        if self._warp_is_identity and self.distortion == "warp":
            lines.append("  distortion: E = 0, warp is the identity (no work)")
        elif self.distortion == "warp":
            corner_px = self.max_distortion * math.sqrt(
                max((r - self.axis[0]) ** 2 + (c - self.axis[1]) ** 2 for r in (0, H - 1) for c in (0, W - 1))
            )
            lines.append(
                f"  distortion: applied by warp (grid_sample), {self.max_distortion * 100:.3g} % = "
                f"{corner_px:.2f} px at the farthest corner; kernels exclude it"
            )
        else:
            lines.append(f"  distortion: kept inside the kernels ({self.max_distortion * 100:.3g} % at the corner)")
        if self.clipped is not None and bool(self.clipped.any()):
            n = int(self.clipped.sum())
            lines.append(f"  skew-normal: {n} of {self.clipped.numel()} node fits clipped at the skewness limit")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"PSFField(model={self.model!r}, image_size={self.image_size}, grid={self.grid}, "
            f"kernel_size={self.kernel_size}, kernels={tuple(self.kernels.shape)})"
        )


# ---------------------------------------------------------------------------------------------
# the per-pixel reference
# ---------------------------------------------------------------------------------------------
def per_pixel_blur(
    lens: Lens,
    x: Tensor,
    pixel_pitch: float,
    kernel_size: int,
    model: str = "rays",
    *,
    axis: tuple[float, float] | None = None,
    chunk_elements: int = 1 << 24,
    **psf_kwargs: Any,
) -> Tensor:
    """The blur model computed directly: every source pixel with its own PSF (no grid).

    ``y[t] = Σ_s h_s[t − s] · x[s]`` over the source pixels ``s`` of the image (zero boundary:
    light scattered outside the image is lost, nothing enters from outside), where ``h_s`` is
    ``psf_kernel(lens, s, ..., plane="sensor")`` at the paraxial point of pixel ``s`` itself,
    centred there (so distortion stays inside the kernel, as with ``distortion="kernel"``).
    This is the reference a :class:`PSFField` approximates by interpolating node kernels.

    Source pixels are processed in chunks of rows (kernels of one chunk are scattered with
    ``F.fold``), so memory stays at about ``chunk_elements`` values plus the image; the cost is
    one ``psf_kernel`` evaluation per pixel.

    Parameters
    ----------
    lens : Lens
        Scalar, or batch ``(C,)`` / ``(B, C)`` / ``(B, 1)`` (per channel / per sample).
    x : Tensor
        HW, CHW or BCHW image; the output has its shape and dtype.
    pixel_pitch, kernel_size, model, axis, **psf_kwargs
        As for :class:`PSFField`.
    chunk_elements : int
        Approximate number of kernel values held at once.
    """
    lens = _check_lens(lens)
    xb, restore = to_bchw(x)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    K = check_positive_int("kernel_size", kernel_size)
    check_choice("model", model, MODELS)
    chunk_elements = check_positive_int("chunk_elements", chunk_elements)
    psf_kwargs = _check_psf_kwargs(psf_kwargs)
    B, C, H, W = xb.shape
    (ar, ac), _ = _check_axis(axis, (H, W))
    bs = tuple(lens.batch_shape)
    if len(bs) > 2:
        raise ValueError(f"lens.batch_shape must be (), (C,) or (B, C), got {bs}")
    lens_e = _lens_with_trailing_dims(lens.to(xb.device), 1)
    lead = (1,) * (2 - len(bs)) + bs  # lens batch as (b, c) to broadcast with (B, C)
    pad = K // 2
    out = xb.new_zeros(B, C, H + K - 1, W + K - 1)
    per_row = B * C * W * K * K  # elements of one source row's weighted kernels
    rows_per_chunk = max(1, chunk_elements // per_row)
    cols = (torch.arange(W, dtype=torch.float64, device=xb.device) - ac) * pixel_pitch
    for r0 in range(0, H, rows_per_chunk):
        r1 = min(H, r0 + rows_per_chunk)
        nr = r1 - r0
        rows = (torch.arange(r0, r1, dtype=torch.float64, device=xb.device) - ar) * pixel_pitch
        yy, xx = torch.meshgrid(rows, cols, indexing="ij")
        kern = psf_kernel(lens_e, xx.reshape(-1), yy.reshape(-1), pixel_pitch, K, model=model,
                          plane="sensor", dtype=xb.dtype, **psf_kwargs)  # lens batch + (nr*W, K, K)
        kern = kern.reshape(lead + (nr * W, K * K))
        src = xb[:, :, r0:r1, :].reshape(B, C, nr * W, 1)
        blocks = (src * kern).reshape(B * C, nr * W, K * K).transpose(1, 2)
        folded = F_nn.fold(blocks, output_size=(nr + K - 1, W + K - 1), kernel_size=K)
        out[:, :, r0 : r1 + K - 1, :] += folded.reshape(B, C, nr + K - 1, W + K - 1)
    return restore(out[:, :, pad : pad + H, pad : pad + W].contiguous())


def traced_blur(
    lens: Lens,
    x: Tensor,
    pixel_pitch: float,
    *,
    axis: tuple[float, float] | None = None,
    n_radial: int = 16,
    n_angular: int = 64,
    supersample: int = 4,
    chunk_elements: int = 1 << 23,
) -> Tensor:
    """The ray model imaged directly: every source pixel's traced rays splatted into the output.

    For each source pixel ``s`` the pupil quadrature of :func:`~svblur.trace.trace_spots`
    (``n_radial × n_angular`` rays, weights summing to 1) is traced from its paraxial sensor
    point, and each ray deposits ``weight · x[s]`` where it lands, with the rasteriser's rule
    (:func:`~svblur.psf.rasterize_spots`: bilinear on a ``supersample``-times finer grid, then
    pixel sums, i.e. pixel-integrated). No kernel window, no grid, no truncation: the most
    faithful image of the model svblur has, used as the reference of
    ``scripts/accuracy_vs_time.py``. Zero boundary (rays landing outside the image are lost).
    Distortion stays in the rays (as ``distortion="kernel"``).

    Parameters
    ----------
    lens : Lens
        Scalar, or batch ``(C,)`` / ``(B, C)`` / ``(B, 1)``.
    x : Tensor
        HW, CHW or BCHW image; the output has its shape and dtype.
    pixel_pitch, axis
        As for :class:`PSFField`.
    n_radial, n_angular : int
        Pupil quadrature (Gauss–Legendre rings × equally spaced angles).
    supersample : int
        Sub-pixel factor of the splatting grid.
    chunk_elements : int
        Approximate number of rays alive at once.
    """
    from ..optics.trace import trace_spots

    lens = _check_lens(lens)
    xb, restore = to_bchw(x)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    n_radial = check_positive_int("n_radial", n_radial)
    n_angular = check_positive_int("n_angular", n_angular)
    s = check_positive_int("supersample", supersample)
    chunk_elements = check_positive_int("chunk_elements", chunk_elements)
    B, C, H, W = xb.shape
    (ar, ac), _ = _check_axis(axis, (H, W))
    bs = tuple(lens.batch_shape)
    if len(bs) > 2:
        raise ValueError(f"lens.batch_shape must be (), (C,) or (B, C), got {bs}")
    dev = xb.device
    lens_e = _lens_with_trailing_dims(lens.to(dev), 1)
    lead = (1,) * (2 - len(bs)) + bs
    Hf, Wf = H * s, W * s
    out = torch.zeros(B * C, Hf * Wf, dtype=torch.float64, device=dev)
    n_rays = n_radial * n_angular
    rows_per_chunk = max(1, chunk_elements // (B * C * W * n_rays))
    cols = (torch.arange(W, dtype=torch.float64, device=dev) - ac) * pixel_pitch
    for r0 in range(0, H, rows_per_chunk):
        r1 = min(H, r0 + rows_per_chunk)
        rows = (torch.arange(r0, r1, dtype=torch.float64, device=dev) - ar) * pixel_pitch
        yy, xx = torch.meshgrid(rows, cols, indexing="ij")
        spots = trace_spots(lens_e, xx.reshape(-1), yy.reshape(-1), plane="sensor",
                            n_radial=n_radial, n_angular=n_angular)  # lens batch + (n, N)
        # continuous fine-grid index of each arrival (fine pixel k has its centre at (k+0.5)/s − 0.5 px)
        fx = (spots.x / pixel_pitch + ac + 0.5) * s - 0.5
        fy = (spots.y / pixel_pitch + ar + 0.5) * s - 0.5
        x0, y0 = torch.floor(fx), torch.floor(fy)
        tx, ty = fx - x0, fy - y0
        x0, y0 = x0.to(torch.int64), y0.to(torch.int64)
        val = xb[:, :, r0:r1, :].to(torch.float64).reshape(B, C, -1, 1)
        wv = spots.weight.reshape(lead + spots.weight.shape[-2:]) * val  # (B, C, n, N)
        for ox, oy, wgt in ((0, 0, (1 - tx) * (1 - ty)), (1, 0, tx * (1 - ty)), (0, 1, (1 - tx) * ty), (1, 1, tx * ty)):
            ix, iy = x0 + ox, y0 + oy
            inside = (ix >= 0) & (ix < Wf) & (iy >= 0) & (iy < Hf)
            flat = (iy.clamp(0, Hf - 1) * Wf + ix.clamp(0, Wf - 1)).reshape(lead + ix.shape[-2:])
            contrib = torch.where(inside.reshape(lead + ix.shape[-2:]), wgt.reshape(lead + ix.shape[-2:]) * wv,
                                  torch.zeros((), dtype=torch.float64, device=dev))
            flat = torch.broadcast_to(flat, contrib.shape).reshape(B * C, -1)
            out.scatter_add_(1, flat, contrib.reshape(B * C, -1))
    img = out.reshape(B, C, H, s, W, s).sum(dim=(3, 5))
    return restore(img.to(xb.dtype))
