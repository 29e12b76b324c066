"""Geometry shared by the PSF field, its settings criterion and the grid-free references.

Where the nodes sit (the operator's rule, :func:`svblur.operator.node_positions`), where the
optical axis is, the distortion map ``D(s) = s(1 − k|s|²)`` and its inverse, and the argument
checks of the field's public functions.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .._checks import check_pair, require_finite_float
from ..operator.nodes import node_positions
from ..optics.lens import Lens

__all__ = [
    "DISTORTIONS", "MAX_WARP_DISTORTION", "corner_distortion", "node_pixel_coordinates", "centred_offsets",
    "default_axis",
    "distortion_coefficient", "distort", "undistort", "source_points", "check_warp_range", "check_lens",
    "check_axis", "check_grid", "check_psf_kwargs",
]

DISTORTIONS = ("warp", "kernel")
# barrel distortion folds over (the remap stops being invertible) at |E θ²| = 4/27 ≈ 0.148;
# the third-order model is far outside its validity long before, so cap it below the fold.
MAX_WARP_DISTORTION = 0.1
# psf_kernel arguments the field sets itself
_RESERVED_PSF_KWARGS = ("plane", "center", "dtype", "return_info", "lens", "x", "y", "pixel_pitch", "size", "model")


def node_pixel_coordinates(image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pixel row and column of the grid nodes: ``(i + 0.5)·H/gy − 0.5``, ``(j + 0.5)·W/gx − 0.5``.

    Returns float64 tensors ``rows [gy]`` and ``cols [gx]`` (:func:`svblur.operator.node_positions`
    per axis: the operator's own node layout).
    """
    (H, W), (gy, gx) = image_size, grid
    return node_positions(H, gy), node_positions(W, gx)


def centred_offsets(n_pixels: int, n_nodes: int) -> Tensor:
    """Node offsets (px) from the image centre, exactly antisymmetric: ``n_pixels·((i+0.5)/n − 0.5)``.

    Equal to ``node_positions − (n_pixels − 1)/2`` up to rounding; the exact mirror symmetry
    makes the symmetric and the direct kernel computations evaluate identical points.
    """
    off = n_pixels * ((torch.arange(n_nodes, dtype=torch.float64) + 0.5) / n_nodes - 0.5)
    half = n_nodes // 2
    if half:
        off[:half] = -off[n_nodes - half :].flip(0)
    if n_nodes % 2:
        off[half] = 0.0
    return off


def default_axis(image_size: tuple[int, int]) -> tuple[float, float]:
    """The image centre ``((H − 1)/2, (W − 1)/2)`` (pixel row, column): the default optical axis."""
    H, W = image_size
    return ((H - 1) / 2.0, (W - 1) / 2.0)


def distortion_coefficient(lens: Lens, pixel_pitch: float) -> Tensor:
    """``k = E M² p²/Z2²`` (px⁻²): the distortion moves a point ``s`` (px from the axis) by ``−k|s|² s``.

    From the model's centroid (model.md §4, not in the paper):
    ``mean = r x* [1 − F R² − E M² |x*|²/Z1²]``; with the paraxial sensor point ``s = r x*``,
    ``|x*|²/Z1² = |s|²/Z2²``, so the distortion part is ``−E M² |s|²/Z2² · s``, finite at Z1 = ∞.
    Shape ``lens.batch_shape``, float64.
    """
    k = lens.E * lens.pupil_magnification**2 * (pixel_pitch**2) / lens.z2**2
    return torch.broadcast_to(k, lens.batch_shape)


def distort(k: Tensor, sx: Tensor, sy: Tensor) -> tuple[Tensor, Tensor]:
    """Forward distortion ``D(s) = s (1 − k|s|²)`` (px)."""
    scale = 1.0 - k * (sx * sx + sy * sy)
    return sx * scale, sy * scale


def _no_distortion(k: Tensor) -> bool:
    """Every lens of ``k`` (a CPU tensor without gradient) has ``k = 0``: ``D`` and ``D⁻¹`` are the
    identity, bit for bit (``1 − 0·|s|² = 1``; Newton's steps from ``u = 1`` stay at 1). Off the CPU
    it says False (no device sync per call) and the maps are evaluated."""
    return k.device.type == "cpu" and not k.requires_grad and bool((k == 0).all())


def undistort(k: Tensor, qx: Tensor, qy: Tensor, n_iter: int = 8) -> tuple[Tensor, Tensor]:
    """Solve ``D(s) = q`` for ``s`` (px): ``s = u q`` with ``u (1 − c u²) = 1``, ``c = k|q|²``.

    Newton's method from ``u = 1``; for ``|c| ≤ MAX_WARP_DISTORTION`` the map is monotone and
    eight steps reach rounding level. Differentiable in ``k`` (autograd through the steps). Where no
    lens distorts (:func:`_no_distortion`) the steps are skipped: ``u = 1``, the same values.
    """
    c = k * (qx * qx + qy * qy)
    u = torch.ones_like(c)
    if _no_distortion(k):
        return qx * u, qy * u
    for _ in range(n_iter):
        g = u - c * u**3 - 1.0
        u = u - g / (1.0 - 3.0 * c * u * u)
    return qx * u, qy * u


def source_points(k: Tensor, qx: Tensor, qy: Tensor, distortion: str) -> tuple[Tensor, Tensor]:
    """Paraxial source point (px) whose PSF the field shows at output position ``q``.

    ``distortion="warp"``: ``D⁻¹(q)`` (the warp moves it to ``q``); ``"kernel"``: ``q`` itself.
    Broadcast with ``k``.
    """
    if distortion == "warp":
        return undistort(k, qx, qy)
    return qx + 0 * k, qy + 0 * k


def corner_distortion(k: Tensor, image_size: tuple[int, int], axis: tuple[float, float]) -> float:
    """Largest relative distortion |k|·ρ² of the map ``D(s) = s(1 − k|s|²)`` at the image corners
    (ρ in pixels from the axis), over every lens of the batch."""
    H, W = image_size
    ar, ac = axis
    rho2 = max((r - ar) ** 2 + (c - ac) ** 2 for r in (0.0, H - 1.0) for c in (0.0, W - 1.0))
    return float(k.detach().abs().max()) * rho2


def check_warp_range(k: Tensor, image_size: tuple[int, int], axis: tuple[float, float], distortion: str) -> float:
    """:func:`corner_distortion`; too large for a warp -> ValueError."""
    worst = corner_distortion(k, image_size, axis)
    if distortion == "warp" and worst > MAX_WARP_DISTORTION:
        raise ValueError(
            f"lens.E gives a relative distortion |E θ²| = {worst:.3g} at the image corner; distortion='warp' "
            f"allows at most {MAX_WARP_DISTORTION:g} (the remap folds over at 4/27); use distortion='kernel'"
        )
    return worst


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------
def check_lens(lens: object) -> Lens:
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    return lens


def check_axis(axis: object, image_size: tuple[int, int]) -> tuple[tuple[float, float], bool]:
    """The optical axis (row, col) in pixels and whether it is the image centre."""
    default = default_axis(image_size)
    if axis is None:
        return default, True
    if not isinstance(axis, (tuple, list)) or len(axis) != 2:
        raise TypeError(f"axis must be None or a pair (row, col) of pixel coordinates, got {axis!r}")
    row = require_finite_float("axis[0] (row)", axis[0])
    col = require_finite_float("axis[1] (col)", axis[1])
    centred = abs(row - default[0]) < 1e-9 and abs(col - default[1]) < 1e-9
    return (row, col), centred


def check_grid(grid: object, image_size: tuple[int, int]) -> tuple[int, int]:
    gy, gx = check_pair("grid", grid)
    H, W = image_size
    if gy > H or gx > W:
        raise ValueError(f"grid must not have more nodes than pixels: grid {(gy, gx)} on image_size {(H, W)}")
    return gy, gx


def check_psf_kwargs(psf_kwargs: dict[str, Any]) -> dict[str, Any]:
    bad = sorted(set(psf_kwargs) & set(_RESERVED_PSF_KWARGS))
    if bad:
        raise TypeError(
            f"psf_kwargs must not contain {bad}: PSFField sets them itself "
            f"(plane='sensor', center from the node, dtype= its own argument)"
        )
    return dict(psf_kwargs)
