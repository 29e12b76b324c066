"""Grid-free references of the blur model: every source pixel with its own PSF, no node grid.

:func:`per_pixel_blur` renders every source pixel's ``psf_kernel`` and scatters it;
:func:`traced_blur` traces every source pixel's rays and splats them where they land (the rule
of :func:`svblur.psf.rasterize_spots`); :func:`per_pixel_real_ray_blur` does the same for a
lens prescription: every source pixel's real rays traced through a dense Gauss–Legendre pupil and
splatted as traced into its own kernel. A :class:`~svblur.field.PSFField` (Cartesian or polar)
approximates them by interpolating node kernels; ``scripts/accuracy_vs_time.py`` measures by how
much. None of them uses a node grid, a ray map or a rotation.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import (
    MAX_SUPERSAMPLE,
    check_choice,
    check_finite,
    check_pair,
    check_positive_int,
    check_ray_count,
    require_finite_float,
    to_bchw,
)
from ..optics.lens import Lens
from ..optics.trace import trace_spots
from ..psf.kernel import MODELS, psf_kernel
from ..psf.rays import fine_to_pixels, rasterize_spots, splat_points
from ._geometry import check_axis, check_lens, check_psf_kwargs

__all__ = ["per_pixel_blur", "traced_blur", "per_pixel_real_ray_blur", "per_pixel_real_ray_kernels",
           "per_pixel_reference_points", "REFERENCE_PUPIL", "REFERENCE_SYMMETRIES"]

#: Pupil (Gauss–Legendre radii, equally spaced angles) of :func:`per_pixel_real_ray_blur`: its kernels are
#: within 5.5e-4 relative L2 of 240 × 480 rays on the double Gauss opened 2× (spots of 1–3 px RMS) and 9e-5
#: on the opened Cooke triplet (docs/field.md); its blurred images' own error, measured against coarser
#: pupils (``scripts/accuracy_vs_time.py``), 6.4e-5 on the triplet at 128² and 1.9e-4 on the double Gauss at
#: 96² (the benchmark traces that one at 193 × 384). The angle count is a multiple of 4, so the octant
#: symmetry of a centred field maps the quadrature onto itself.
REFERENCE_PUPIL = (97, 192)
#: ``"octant"``: one trace per pixel of the octant ``0 ≤ y ≤ x`` of a centred square image, mirrored and
#: transposed to the others (exact for a rotationally symmetric lens); ``"none"``: one trace per pixel.
REFERENCE_SYMMETRIES = ("octant", "none")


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
    check_finite("x", xb)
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
    check_finite("x", xb)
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


def per_pixel_reference_points(image_size: int | tuple[int, int], axis: tuple[float, float] | None = None,
                               symmetry: str = "octant") -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Which pixels :func:`per_pixel_real_ray_kernels` traces, and how every pixel takes its kernel.

    Returns the traced offsets ``u, v`` ``[n]`` (px from the axis along columns and rows; for ``"octant"``
    the pixels with ``0 ≤ v ≤ u``), and per image pixel ``index`` ``[H, W]`` (its traced point),
    ``transpose`` ``[H, W]`` and ``flip`` ``[2, H, W]`` (in x, in y), applied in that order. Tracing the
    points yourself (e.g. split over processes, each point as a one-pixel image with ``axis=(−v, −u)``)
    and stacking the kernels in this order gives :func:`per_pixel_real_ray_kernels`'s result.
    """
    H, W = check_pair("image_size", image_size)
    check_choice("symmetry", symmetry, REFERENCE_SYMMETRIES)
    axis, centred = check_axis(axis, (H, W))
    if symmetry == "octant" and (H != W or not centred):
        raise ValueError("symmetry='octant' needs a square image with the axis at its centre, got "
                         f"image_size {(H, W)}, axis {axis}; use symmetry='none'")
    rows = torch.arange(H, dtype=torch.float64) - axis[0]
    cols = torch.arange(W, dtype=torch.float64) - axis[1]
    yy, xx = torch.meshgrid(rows, cols, indexing="ij")
    if symmetry == "none":
        index = torch.arange(H * W).reshape(H, W)
        no = torch.zeros(H, W, dtype=torch.bool)
        return xx.reshape(-1), yy.reshape(-1), index, no, torch.stack((no, no))
    a, b = xx.abs(), yy.abs()
    u, v = torch.maximum(a, b), torch.minimum(a, b)
    # a centred axis puts every offset on the half-integer lattice: (2u, 2v) are exact integers
    key = torch.round(u * 2).long() * (4 * max(H, W) + 4) + torch.round(v * 2).long()
    uniq, index = torch.unique(key, return_inverse=True)
    uu = (uniq // (4 * max(H, W) + 4)).to(torch.float64) / 2
    vv = (uniq % (4 * max(H, W) + 4)).to(torch.float64) / 2
    return uu, vv, index.reshape(H, W), b > a, torch.stack((xx < 0, yy < 0))


def per_pixel_real_ray_kernels(
    lens: object,
    image_size: int | tuple[int, int],
    pixel_pitch: float,
    kernel_size: int,
    *,
    axis: tuple[float, float] | None = None,
    n_radial: int = REFERENCE_PUPIL[0],
    n_angular: int = REFERENCE_PUPIL[1],
    symmetry: str = "octant",
    points_per_trace: int = 8,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every pixel's own real-ray kernel, traced through a dense pupil and splatted as traced.

    For a source pixel at offset ``(u, v)`` px from the axis the exact real rays (real aiming, the
    prescription's spectrum and vignetting factors) of the ``n_radial × n_angular`` Gauss–Legendre pupil of
    :func:`svblur.lenses.raytrace.pupil_grid` are traced from its paraxial sensor point ``(u, v)·pitch`` and
    splatted by :func:`svblur.psf.rasterize_spots` (the one splatting rule) around that point: distortion
    stays inside the kernel (``distortion="kernel"``). No ray map, no node grid, no rotation: the reference
    a field's kernels are judged against. Float64.

    Parameters
    ----------
    lens : Prescription
        One rotationally symmetric prescription for ``symmetry="octant"``, any prescription for ``"none"``.
    image_size : int or (H, W)
        Pixels; ``"octant"`` needs a square image.
    pixel_pitch : float
        Sensor pixel pitch (mm).
    kernel_size : int
        Odd kernel side K.
    axis : (row, col), optional
        The optical axis in pixels (default the image centre; ``"octant"`` needs it there).
    n_radial, n_angular : int
        The traced pupil; ``"octant"`` needs ``n_angular`` a multiple of 4 (a symmetric quadrature).
    symmetry : {"octant", "none"}
        ``"octant"``: trace the pixels of ``0 ≤ v ≤ u`` only (about 1/8 of them) and mirror / transpose their
        kernels to the rest, exact for a centred rotationally symmetric lens (the same rays up to rounding).
    points_per_trace : int
        Field points traced per call (memory: ``points · wavelengths · n_radial · n_angular`` rays).

    Returns
    -------
    kernels : Tensor ``[n, K, K]``
        The traced kernels (``n`` = traced points), each summing to 1.
    index : Tensor ``[H, W]`` long
        Which traced kernel each pixel takes.
    transpose : Tensor ``[H, W]`` bool
        Whether it is transposed (first), ...
    flip : Tensor ``[2, H, W]`` bool
        ... then flipped in x (columns) and in y (rows).
    """
    from ..lenses.raytrace import trace_rays
    from ..lenses.vignetting import apply_vignetting
    from ..psf.real_rays import is_prescription

    if not is_prescription(lens):
        raise TypeError(f"lens must be a Prescription (real rays need a lens prescription), got "
                        f"{type(lens).__name__}")
    H, W = check_pair("image_size", image_size)
    p = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    K = check_positive_int("kernel_size", kernel_size)
    if K % 2 == 0:
        raise ValueError(f"kernel_size must be odd, got {K}")
    nr = check_ray_count("n_radial", n_radial)
    na = check_ray_count("n_angular", n_angular)
    check_choice("symmetry", symmetry, REFERENCE_SYMMETRIES)
    chunk = check_positive_int("points_per_trace", points_per_trace)
    axis_rc, centred = check_axis(axis, (H, W))
    if symmetry == "octant":
        if H != W or not centred:
            raise ValueError("symmetry='octant' needs a square image with the axis at its centre, got "
                             f"image_size {(H, W)}, axis {axis_rc}; use symmetry='none'")
        if na % 4:
            raise ValueError(f"symmetry='octant' needs n_angular a multiple of 4 (a mirror- and transpose-"
                             f"symmetric pupil), got {na}")
        if not getattr(lens, "rotationally_symmetric", True) or tuple(getattr(lens, "batch_shape", ())) != ():
            raise ValueError("symmetry='octant' needs one rotationally symmetric prescription; use symmetry='none'")
    uu, vv, index, transpose, flip = per_pixel_reference_points((H, W), axis_rc, symmetry)
    kern = []
    for i0 in range(0, uu.numel(), chunk):
        qx, qy = uu[i0:i0 + chunk] * p, vv[i0:i0 + chunk] * p
        tr = apply_vignetting(lens, trace_rays(lens, qx, qy, plane="sensor", n_radial=nr, n_angular=na))
        w = tr.weight * tr.wavelength_weights[..., None]  # [n, L, R]: each wavelength's light, weighted
        dx = (tr.x - tr.paraxial_x[..., None, None]) / p
        dy = (tr.y - tr.paraxial_y[..., None, None]) / p
        kern.append(rasterize_spots(dx.flatten(-2), dy.flatten(-2), w.flatten(-2), K))
    return torch.cat(kern), index, transpose, flip


def per_pixel_real_ray_blur(
    lens: object,
    x: Tensor,
    pixel_pitch: float,
    kernel_size: int,
    *,
    axis: tuple[float, float] | None = None,
    n_radial: int = REFERENCE_PUPIL[0],
    n_angular: int = REFERENCE_PUPIL[1],
    symmetry: str = "octant",
    kernels: tuple[Tensor, Tensor, Tensor, Tensor] | None = None,
) -> Tensor:
    """Every source pixel blurred by its own densely traced real-ray kernel (the reference of the real-ray fields).

    ``y[t] = Σ_s h_s[t − s] · x[s]`` (zero boundary), ``h_s`` from :func:`per_pixel_real_ray_kernels` (rays
    traced from pixel ``s`` itself and splatted as traced). The cost is one trace of ``n_radial · n_angular``
    rays per traced pixel: about 0.15 s (Cooke triplet) to 0.4 s (double Gauss) of one CPU thread at the
    default pupil, so 5–10 min for the 1200–2100 octant pixels of a 96²–128² image.

    Parameters
    ----------
    lens, pixel_pitch, kernel_size, axis, n_radial, n_angular, symmetry
        As for :func:`per_pixel_real_ray_kernels`.
    x : Tensor
        HW, CHW or BCHW image; the output has its shape and dtype (computed in float64).
    kernels : optional
        The return of :func:`per_pixel_real_ray_kernels` for this image size (then nothing is traced).
    """
    xb, restore = to_bchw(x)
    B, C, H, W = xb.shape
    K = check_positive_int("kernel_size", kernel_size)
    if kernels is None:
        kernels = per_pixel_real_ray_kernels(lens, (H, W), pixel_pitch, K, axis=axis, n_radial=n_radial,
                                             n_angular=n_angular, symmetry=symmetry)
    kern, index, transpose, flip = kernels
    if kern.shape[-1] != K or index.shape != (H, W):
        raise ValueError(f"kernels are for image {tuple(index.shape)} and K {kern.shape[-1]}, not {(H, W)} and {K}")
    kern = kern.to(device=xb.device, dtype=torch.float64)
    out = torch.zeros(B * C, H + K - 1, W + K - 1, dtype=torch.float64, device=xb.device)
    src = xb.to(torch.float64).reshape(B * C, H, W)
    for r in range(H):  # one source row at a time: memory W·K² per image
        k = kern[index[r]]
        k = torch.where(transpose[r][:, None, None], k.transpose(-1, -2), k)
        k = torch.where(flip[0, r][:, None, None], k.flip(-1), k)
        k = torch.where(flip[1, r][:, None, None], k.flip(-2), k)  # [W, K, K]
        blocks = (src[:, r, :, None] * k.reshape(W, K * K)).transpose(1, 2)  # [BC, K², W]
        out[:, r:r + K, :] += F_nn.fold(blocks, output_size=(K, W + K - 1), kernel_size=K)[:, 0]
    pad = K // 2
    return restore(out[:, pad:pad + H, pad:pad + W].reshape(B, C, H, W).to(xb.dtype).contiguous())
