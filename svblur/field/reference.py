"""Grid-free references of the blur model: every source pixel with its own PSF, no node grid.

:func:`per_pixel_blur` renders every source pixel's ``psf_kernel`` and scatters it;
:func:`traced_blur` traces every source pixel's rays and splats them where they land (the rule
of :func:`svblur.psf.rasterize_spots`). A :class:`~svblur.field.PSFField` approximates both by
interpolating node kernels; ``scripts/accuracy_vs_time.py`` measures by how much.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import MAX_SUPERSAMPLE, check_choice, check_positive_int, check_ray_count, require_finite_float, to_bchw
from ..optics.lens import Lens
from ..optics.trace import trace_spots
from ..psf.kernel import MODELS, psf_kernel
from ..psf.rays import fine_to_pixels, splat_points
from ._geometry import check_axis, check_lens, check_psf_kwargs

__all__ = ["per_pixel_blur", "traced_blur"]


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
    lens = check_lens(lens)
    xb, restore = to_bchw(x)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    K = check_positive_int("kernel_size", kernel_size)
    check_choice("model", model, MODELS)
    chunk_elements = check_positive_int("chunk_elements", chunk_elements)
    psf_kwargs = check_psf_kwargs(psf_kwargs)
    B, C, H, W = xb.shape
    (ar, ac), _ = check_axis(axis, (H, W))
    bs = tuple(lens.batch_shape)
    if len(bs) > 2:
        raise ValueError(f"lens.batch_shape must be (), (C,) or (B, C), got {bs}")
    lens_e = lens.to(xb.device).reshape(bs + (1,))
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
    lens = check_lens(lens)
    xb, restore = to_bchw(x)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    n_radial = check_ray_count("n_radial", n_radial)
    n_angular = check_ray_count("n_angular", n_angular)
    s = check_positive_int("supersample", supersample)
    if s > MAX_SUPERSAMPLE:
        raise ValueError(f"supersample must be an integer in [1, {MAX_SUPERSAMPLE}], got {s}")
    chunk_elements = check_positive_int("chunk_elements", chunk_elements)
    B, C, H, W = xb.shape
    (ar, ac), _ = check_axis(axis, (H, W))
    bs = tuple(lens.batch_shape)
    if len(bs) > 2:
        raise ValueError(f"lens.batch_shape must be (), (C,) or (B, C), got {bs}")
    dev = xb.device
    lens_e = lens.to(dev).reshape(bs + (1,))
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
        val = xb[:, :, r0:r1, :].to(torch.float64).reshape(B, C, -1, 1)
        wv = spots.weight.reshape(lead + spots.weight.shape[-2:]) * val  # (B, C, n, N)
        col = (spots.x / pixel_pitch + ac).reshape(lead + spots.x.shape[-2:])
        row = (spots.y / pixel_pitch + ar).reshape(lead + spots.y.shape[-2:])
        splat_points(out, col, row, wv, s, W)
    img = fine_to_pixels(out, H, W, s).reshape(B, C, H, W)
    return restore(img.to(xb.dtype))
