"""Synthetic calibration targets: a grid of point sources imaged through a lens, with sensor noise.

Each source at the ideal image point (row, col) contributes ``flux · k`` where k is the
pixel-integrated PSF kernel of the lens there (:func:`svblur.psf_kernel`, ``plane="sensor"``),
placed about the nearest pixel. Noise: Poisson shot noise of ``photons`` per unit signal plus
Gaussian read noise, on top of a constant background (all drawn with a ``torch.Generator``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from ..optics import Lens
from ..psf import psf_kernel
from .params import pixel_to_sensor

__all__ = ["grid_positions", "render_point_sources", "add_sensor_noise"]


def grid_positions(
    image_size: tuple[int, int], n: int | tuple[int, int], *, margin: float = 0.5, offset: float = 0.0
) -> Tensor:
    """``[n_r·n_c, 2]`` (row, col) of an evenly spaced grid: cell centres (margin 0.5 cell).

    ``offset`` shifts the grid by that fraction of a cell (0.5 gives the points between).
    """
    nr, nc = (n, n) if isinstance(n, int) else n
    H, W = image_size
    rows = (torch.arange(nr, dtype=torch.float64) + margin + offset) * (H / nr) - 0.5
    cols = (torch.arange(nc, dtype=torch.float64) + margin + offset) * (W / nc) - 0.5
    R, C = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack((R.reshape(-1), C.reshape(-1)), -1)


def render_point_sources(
    lens: Lens,
    image_size: tuple[int, int],
    pixel_pitch: float,
    positions: Tensor,
    *,
    flux: float | Tensor = 1.0,
    model: str = "rays",
    kernel_size: int = 41,
    axis: tuple[float, float] | None = None,
    background: float = 0.0,
    **psf_kwargs: Any,
) -> Tensor:
    """A noise-free ``[H, W]`` float64 image of point sources at ideal points ``positions`` (row, col).

    Parameters
    ----------
    lens : Lens (scalar)
    image_size : (H, W)
    pixel_pitch : float (mm)
    positions : Tensor [N, 2]
        Ideal (undistorted, paraxial) image points in pixels; distortion and coma move the
        spots away from them as the lens does.
    flux : float or Tensor [N]
        Total signal of each source.
    model : PSF model of :func:`svblur.psf_kernel`.
    kernel_size : int
        Support of each rendered spot (odd; the spot must fit in it).
    axis : (row, col), optional (default the image centre)
    background : float
        Constant added everywhere.

    Raises
    ------
    ValueError
        A spot's support falls outside the image.
    """
    H, W = image_size
    ax = ((H - 1) / 2.0, (W - 1) / 2.0) if axis is None else axis
    pos = torch.as_tensor(positions, dtype=torch.float64)
    K = int(kernel_size)
    half = K // 2
    cr, cc = torch.round(pos[:, 0]).long(), torch.round(pos[:, 1]).long()
    if bool(((cr - half) < 0).any() or ((cc - half) < 0).any() or ((cr + half) >= H).any() or ((cc + half) >= W).any()):
        raise ValueError(f"kernel_size {K} does not fit around every position inside the {H}x{W} image")
    ux, uy = pixel_to_sensor(pos[:, 0], pos[:, 1], ax, pixel_pitch)
    cx, cy = pixel_to_sensor(cr.double(), cc.double(), ax, pixel_pitch)
    k = psf_kernel(
        lens, ux, uy, pixel_pitch, K, model=model, center=(cx, cy), plane="sensor", dtype=torch.float64, **psf_kwargs
    )
    fl = torch.as_tensor(flux, dtype=torch.float64).expand(pos.shape[0])
    img = torch.full((H, W), float(background), dtype=torch.float64)
    for i in range(pos.shape[0]):
        r, c = int(cr[i]), int(cc[i])
        img[r - half : r + half + 1, c - half : c + half + 1] += fl[i] * k[i]
    return img


def add_sensor_noise(
    image: Tensor, *, photons_per_unit: float, read_noise: float, generator: torch.Generator
) -> Tensor:
    """Poisson shot noise (``photons_per_unit`` photons per unit of signal) plus Gaussian read noise.

    Returns ``Poisson(g·I)/g + N(0, read_noise²)`` in the units of ``image`` (I ≥ 0 required).

    Raises
    ------
    ValueError
        Negative image values or non-positive ``photons_per_unit``.
    """
    if not (photons_per_unit > 0 and math.isfinite(photons_per_unit)):
        raise ValueError(f"photons_per_unit must be a finite number > 0, got {photons_per_unit!r}")
    if bool((image < 0).any()):
        raise ValueError("image must be non-negative for shot noise")
    g = float(photons_per_unit)
    # Draw on the generator's device (the image's without one), then move to the image's device.
    draw_device = generator.device if generator is not None else image.device
    shot = torch.poisson((image * g).to(draw_device), generator=generator).to(image.device) / g
    read = torch.randn(image.shape, generator=generator, dtype=image.dtype, device=draw_device).to(image.device)
    return shot + read_noise * read
