"""Ray kernels: traced rays splatted onto the pixel grid (full geometric fidelity of the model).

``splat_points`` is the one splatting rule of svblur: each point deposits its weight
bilinearly on an s-times finer grid (a tent of width h = 1/s), and the fine grid is summed per
pixel (the pixel box). :func:`rasterize_spots` (one kernel per spot diagram) and
:func:`svblur.field.traced_blur` (rays of every source pixel landing in the image) both use it.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    _show,
    broadcast_shapes,
    check_finite,
    check_ray_count,
    check_supersample,
    records_graph,
    resolve_kernel_size,
)
from ..optics.lens import Lens
from ..optics.trace import pupil_quadrature, ray_map
from ._pixel import check_size

__all__ = ["rasterize_spots", "ray_kernels", "splat_points", "fine_to_pixels"]

#: Sub-pixel factor of the splatting grid when none is given.
DEFAULT_RAY_SUPERSAMPLE = 4
#: Rays alive at once when tracing kernels (chunked over kernels beyond this).
_RAYS_PER_CHUNK = 4 << 20
#: Sub-pixel cells of the splatting grids alive at once (chunked over kernels beyond this).
_FINE_CELLS_PER_CHUNK = 32 << 20
#: Kernels of at most this many rays take the numpy splat (:func:`_rasterize`, in groups of at most this
#: many rays): below, torch's per-operation overhead dominates; a kernel with more splats faster with torch.
_NUMPY_SPLAT_MAX_RAYS = 8192


def splat_points(fine: Tensor, col: Tensor, row: Tensor, weight: Tensor, supersample: int, width: int) -> Tensor:
    """Add weighted points bilinearly to ``fine`` ``[M, (height·s)·(width·s)]`` (flat, in place).

    ``col``, ``row`` are pixel coordinates (pixel k has its centre at k), broadcast with
    ``weight`` to ``[M, ...]``. On the fine grid, fine pixel k has its centre at
    ``(k + 0.5)/s − 0.5`` px, so a point at pixel coordinate u has the continuous fine index
    ``(u + 0.5)·s − 0.5``; its weight goes to the four nearest fine pixels (bilinear), and
    corners outside the grid are dropped. Returns ``fine``.
    """
    s = supersample
    m = fine.shape[0]
    wf = width * s
    hf = fine.shape[1] // wf
    shape = broadcast_shapes(col.shape, row.shape, weight.shape)
    # On a grid padded by one fine pixel on the left/top and two on the right/bottom, a point
    # clamped to [−1, w] keeps its in-grid corners and sends the rest to the padding (dropped with
    # it): no per-corner tests, and the indices are formed in floating point (exact below 2⁵³),
    # converted once per corner.
    fx = ((col + 0.5) * s - 0.5).expand(shape).reshape(m, -1).clamp(-1.0, float(wf))
    fy = ((row + 0.5) * s - 0.5).expand(shape).reshape(m, -1).clamp(-1.0, float(hf))
    wt = weight.expand(shape).reshape(m, -1)
    x0, y0 = torch.floor(fx), torch.floor(fy)
    tx, ty = fx - x0, fy - y0
    wp = wf + 3
    base = torch.addcmul(x0 + (wp + 1), y0, torch.tensor(float(wp), dtype=fx.dtype, device=fx.device))
    padded = torch.zeros(m, (hf + 3) * wp, dtype=fine.dtype, device=fine.device)
    w_top, w_bottom = wt * (1 - ty), wt * ty
    for off, share in ((0, (1 - tx) * w_top), (1, tx * w_top), (wp, (1 - tx) * w_bottom), (wp + 1, tx * w_bottom)):
        padded.scatter_add_(1, (base + off).to(torch.int64), share.to(fine.dtype))
    fine += padded.reshape(m, hf + 3, wp)[:, 1:hf + 1, 1:wf + 1].reshape(m, -1)
    return fine


def fine_to_pixels(fine: Tensor, height: int, width: int, supersample: int) -> Tensor:
    """Sum the flat fine grid ``[M, (height·s)·(width·s)]`` per pixel: ``[M, height, width]``."""
    s = supersample
    return fine.reshape(fine.shape[0], height, s, width, s).sum(dim=(2, 4))


def rasterize_spots(
    x: Tensor, y: Tensor, weight: Tensor, kernel_size: int | None = None, *, supersample: int | None = None,
    size: int | None = None,
) -> Tensor:
    """Splat weighted rays onto a K×K pixel grid (bilinear on an s×s sub-grid, then pixel sums).

    Parameters
    ----------
    x, y : ``[..., N]``
        Ray positions in pixels, as offsets from the kernel's centre pixel.
    weight : ``[..., N]``
        Non-negative ray weights.
    kernel_size : int
        Kernel side K (``size=`` is its deprecated name).
    supersample : int, optional
        Sub-pixel factor s (default 4). The kernel is the spot density convolved with a
        tent of width h = 1/s and the pixel box: its covariance is Σ + (h²/6 + 1/12) I.

    Returns
    -------
    Tensor ``[..., K, K]`` summing to 1. Rays outside the support are dropped; a kernel whose
    rays all miss becomes a delta at the support pixel nearest the weighted centroid (at the
    centre pixel when all its weights are zero).

    Raises
    ------
    TypeError
        Non-floating ``x``, ``y`` or ``weight``, or a non-integer ``size``/``supersample``.
    ValueError
        Non-finite values, negative weights, or shapes that do not broadcast.
    """
    size = check_size(resolve_kernel_size(kernel_size, size), "kernel_size")
    s = DEFAULT_RAY_SUPERSAMPLE if supersample is None else check_supersample("supersample", supersample, size)
    for name, t in (("x", x), ("y", y), ("weight", weight)):
        if not isinstance(t, Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor")
        check_finite(name, t)
    if bool((weight < 0).any()):
        raise ValueError(f"weight must be non-negative, got {_show(weight.min())}")
    try:
        shape = torch.broadcast_shapes(x.shape, y.shape, weight.shape)
    except RuntimeError as err:
        raise ValueError(
            f"x {tuple(x.shape)}, y {tuple(y.shape)} and weight {tuple(weight.shape)} must broadcast") from err
    batch, n = shape[:-1], shape[-1]
    dtype = torch.promote_types(torch.promote_types(x.dtype, y.dtype), weight.dtype)
    X = x.to(dtype).expand(shape).reshape(-1, n)
    Y = y.to(dtype).expand(shape).reshape(-1, n)
    Wt = weight.to(dtype).expand(shape).reshape(-1, n)
    return _rasterize(X, Y, Wt, size, s).reshape(batch + (size, size))


def _splat_numpy(X: np.ndarray, Y: np.ndarray, Wt: np.ndarray, size: int, s: int) -> np.ndarray:
    """:func:`splat_points` and :func:`fine_to_pixels` of ``[M, N]`` rays centred on a K×K kernel, on
    numpy arrays (:func:`_splat_fine_numpy` of their padded fine-grid coordinates). Returns the
    unnormalised pixel sums ``[M, K, K]``. For rays without gradients: a single kernel's few thousand
    rays then cost a fraction of the torch path's fixed cost per operation (issue 23)."""
    G = np.stack((X, Y))
    G *= float(s)
    G += (size // 2 + 0.5) * s + 0.5
    return _splat_fine_numpy(G, Wt, size, s)


@functools.lru_cache(maxsize=16)
def _fine_to_pixel(size: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Padded pixel index of padded fine cell i (fine cell i − 1 of the K·s grid; cell −1 and cells
    past the grid go to the one-pixel border that is dropped), for the column and the next column,
    and the same times the padded row length (rows): ``[K·s + 2]`` each."""
    wf = size * s
    f = np.arange(-1, wf + 2)
    pix = np.where(f < 0, 0, np.where(f >= wf, size + 1, f // s + 1)).astype(np.intp)
    col, col_next = pix[:-1].copy(), pix[1:].copy()
    return col, col_next, col * (size + 2), col_next * (size + 2)


def _splat_fine_numpy(G: np.ndarray, Wt: np.ndarray, size: int, s: int) -> np.ndarray:
    """The splat of :func:`splat_points` summed per pixel (:func:`fine_to_pixels`) in one step, on
    numpy arrays: ``G`` ``[2, M, N]`` holds the points' padded fine-grid columns and rows (the fine
    index + 1, i.e. ``(u + 0.5)·s + 0.5`` for pixel coordinate u), ``Wt`` ``[M, N]`` their weights.
    Each point's four bilinear shares go straight to the pixels of their fine cells (a fine cell lies
    in one pixel, so this is the fine grid summed per pixel, the sums regrouped), corners off the
    grid to a dropped border, in one ``np.bincount`` over the corners in the order of
    :func:`splat_points`' four passes. Returns ``[M, K, K]``."""
    _, m, n = G.shape
    wf, kp = size * s, size + 2
    frac, whole = np.modf(np.clip(G, 0.0, float(wf + 1)))  # the cell and the offset in it (exact, g ≥ 0)
    ix, iy = whole.astype(np.intp)
    tx, ty = frac
    col, col_next, row, row_next = _fine_to_pixel(size, s)
    a0, a1, b0, b1 = col[ix], col_next[ix], row[iy], row_next[iy]
    step = _splat_lanes(m, n, kp * kp)
    b0 += step
    b1 += step
    idx = np.empty((4, m, n), dtype=np.intp)
    np.add(b0, a0, out=idx[0])
    np.add(b0, a1, out=idx[1])
    np.add(b1, a0, out=idx[2])
    np.add(b1, a1, out=idx[3])
    w_top, w_bottom = Wt * (1 - ty), Wt * ty
    ux = 1 - tx
    share = np.empty((4, m, n), dtype=np.result_type(Wt, G))
    np.multiply(ux, w_top, out=share[0])
    np.multiply(tx, w_top, out=share[1])
    np.multiply(ux, w_bottom, out=share[2])
    np.multiply(tx, w_bottom, out=share[3])
    padded = np.bincount(idx.reshape(-1), share.reshape(-1), minlength=_LANES * m * kp * kp)
    return padded.reshape(_LANES, m, kp, kp).sum(0)[:, 1:-1, 1:-1]


#: Copies of the padded grids that consecutive points of :func:`_splat_fine_numpy` add to in turn:
#: ``np.bincount``'s loop then does not wait on its own last store when a small spot's points fall
#: in a few pixels (a third faster there); the copies are summed after.
_LANES = 4


@functools.lru_cache(maxsize=16)
def _splat_lanes(m: int, n: int, cells: int) -> np.ndarray:
    """The flat-index offset ``[m, n]`` of point j of kernel i in :func:`_splat_fine_numpy`: kernel i's
    own grids (``cells`` each), point j in copy j mod ``_LANES`` of them."""
    kernel = np.arange(m, dtype=np.intp)[:, None] * cells
    lane = (np.arange(n, dtype=np.intp) % _LANES) * (m * cells)
    out = kernel + lane[None, :]
    out.flags.writeable = False
    return out


def _rasterize(X: Tensor, Y: Tensor, Wt: Tensor, size: int, s: int) -> Tensor:
    """:func:`rasterize_spots` on checked ``[M, N]`` rays of one dtype: ``[M, K, K]``. Rays without
    gradients on the CPU in float64 take :func:`_splat_numpy` (equal to ~1e-16), in groups of kernels of
    at most ``_NUMPY_SPLAT_MAX_RAYS`` rays (a kernel with more takes ``scatter_add_``, faster there).
    ``[M, ...]`` rays (one shape, any strides) are those of ``[M, N]`` in C order: the numpy path
    flattens them group by group (a field build's rays are views of the ray map's interpolation, never
    copied whole: a first build faults in every fresh array of that size, issue 21 item 3)."""
    nb, n = X.shape[0], math.prod(X.shape[1:])
    if (X.device.type == "cpu" and X.dtype == torch.float64 and 0 < n <= _NUMPY_SPLAT_MAX_RAYS
            and not records_graph(X, Y, Wt)):
        # in groups of kernels of at most _NUMPY_SPLAT_MAX_RAYS rays: small temporaries, reused by the
        # heap from group to group instead of one large block faulted in afresh (a field build's splat)
        xs, ys, ws = X.detach().numpy(), Y.detach().numpy(), Wt.detach().numpy()
        step = max(1, _NUMPY_SPLAT_MAX_RAYS // n)

        def group(i: int) -> np.ndarray:
            gx, gy, gw = (a[i:i + step].reshape(-1, n) for a in (xs, ys, ws))
            return _splat_numpy(gx, gy, gw, size, s)

        k_np = np.concatenate([group(i) for i in range(0, nb, step)]) if nb > step else group(0)
        total_np = k_np.sum(axis=(1, 2), keepdims=True)
        if bool((total_np > 0).all()):
            return torch.from_numpy(k_np / total_np)
    X, Y, Wt = (t.reshape(nb, n) for t in (X, Y, Wt))
    half = size // 2
    fine = torch.zeros(nb, size * s * size * s, dtype=X.dtype, device=X.device)
    k = fine_to_pixels(splat_points(fine, X + half, Y + half, Wt, s, size), size, size, s)
    total = k.sum(dim=(1, 2), keepdim=True)
    empty = total[:, 0, 0] <= 0
    if bool(empty.any()):
        wsum = Wt.sum(-1)
        has_weight = wsum > 0  # all-zero weights have no centroid: the centre pixel (not 0/0, a NaN index)
        wsum = wsum.clamp_min(1e-300)
        cx = torch.where(has_weight, (Wt * X).sum(-1) / wsum, 0.0)
        cy = torch.where(has_weight, (Wt * Y).sum(-1) / wsum, 0.0)
        cx = cx.round().clamp(-half, size - 1 - half).to(torch.int64) + half
        cy = cy.round().clamp(-half, size - 1 - half).to(torch.int64) + half
        delta = torch.zeros(nb, size, size, dtype=X.dtype, device=X.device)
        delta[torch.arange(nb, device=X.device), cy, cx] = 1.0
        k = torch.where(empty[:, None, None], delta, k)
        total = torch.where(empty[:, None, None], torch.ones_like(total), total)
    return k / total


def ray_quadrature_size(spread_px: float, n_radial: int | None, n_angular: int | None) -> tuple[int, int]:
    """Pupil quadrature ``(n_radial, n_angular)`` for a spot of RMS radius ``spread_px`` (px).

    Default: about 0.5 px between rays on the 2.5σ ring, ``n_angular`` in [32, 256] and a
    multiple of 4 (so mirrored field points give mirrored kernels exactly), ``n_radial`` =
    max(n_angular/2, 8). Given values are validated and kept.
    """
    if n_angular is None:
        na = int(min(max(math.ceil(2 * math.pi * 2.5 * spread_px / 0.5), 32), 256))
        na = 4 * math.ceil(na / 4)
    else:
        na = check_ray_count("n_angular", n_angular)
    nr = max(na // 2, 8) if n_radial is None else check_ray_count("n_radial", n_radial)
    return nr, na


def ray_kernels(
    lens: Lens,
    x: Tensor,
    y: Tensor,
    center_x: Tensor,
    center_y: Tensor,
    pixel_pitch: Tensor,
    batch: torch.Size,
    size: int,
    *,
    plane: str,
    spread_px: float,
    supersample: int | None,
    n_radial: int | None,
    n_angular: int | None,
) -> Tensor:
    """Traced kernels ``batch + (K, K)``: the pupil quadrature traced through the ray map and splatted.

    ``x``, ``y`` (mm, on ``plane``), the kernel centres and the pitch broadcast with
    ``lens.batch_shape`` to ``batch``. Chunked over kernels so at most ~4M rays and ~32M
    sub-pixel cells are alive.
    """
    nr, na = ray_quadrature_size(spread_px, n_radial, n_angular)
    flat_lens = lens.expand(batch).reshape(-1)
    X, Y, CX, CY, P = (t.expand(batch).reshape(-1) for t in (x, y, center_x, center_y, pixel_pitch))
    s = DEFAULT_RAY_SUPERSAMPLE if supersample is None else check_supersample("supersample", supersample, size)
    # at most ~4M rays and ~32M sub-pixel cells ((K·s)² per kernel) alive at once
    chunk = max(1, min(_RAYS_PER_CHUNK // (nr * na), _FINE_CELLS_PER_CHUNK // (size * s) ** 2))
    out = []
    for i in range(0, X.shape[0], chunk):
        sl = slice(i, i + chunk)
        sub = flat_lens[sl]
        px, py, w = pupil_quadrature(sub.aperture_radius, nr, na, stagger=True)
        sx, sy = ray_map(sub, X[sl], Y[sl], px, py, plane=plane)
        pc = P[sl][:, None]
        out.append(rasterize_spots((sx - CX[sl][:, None]) / pc, (sy - CY[sl][:, None]) / pc, w, size,
                                   supersample=supersample))
    return torch.cat(out, 0).reshape(batch + (size, size))
