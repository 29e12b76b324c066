"""Wave-optics kernels of a :class:`~svblur.optics.Lens`: the full pupil integral, the Airy pattern
alone, and the ray spot convolved with it (:mod:`svblur.psf.diffraction` states the physics).
"""
from __future__ import annotations

import math
from typing import Literal, overload

import torch
from torch import Tensor

from .._checks import (
    Number,
    as_float64,
    check_choice,
    check_positive_int,
    check_range,
    finite_float64,
    output_dtype,
)
from .._constants import DEFAULT_WAVELENGTH
from ..optics.lens import Lens
from ..optics.moments import psf_moments
from .hopkins_pupil import (
    _check_lens,
    _coefficients,
    _grid_basis,
    _grid_pupil,
    _ray_reach,
    _slope_and_paraxial,
)
from .pupil_transform import (
    MAX_DIFFRACTION_SUPERSAMPLE,
    MAX_PUPIL_SAMPLES,
    DiffractionInfo,
    DiffractionSampling,
    Pupil,
    _wavelengths,
    pupil_kernel,
)
from .rays import ray_kernels

__all__ = ["airy_kernel", "diffraction_kernel", "diffraction_limited_otf", "rays_airy_kernel"]


# ----------------------------------------------------------------------------- public kernels
_Center = tuple[Number | Tensor, Number | Tensor] | None


def _prepare(
    lens: Lens, x: Number | Tensor, y: Number | Tensor, pixel_pitch: Number | Tensor, center: _Center, plane: str
) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor] | None, torch.Size]:
    dev = lens.device
    c = None
    if center is not None and (not isinstance(center, (tuple, list)) or len(center) != 2):
        raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
    fast = _scalar_inputs(dev, x, y, pixel_pitch, center)
    if fast is not None:
        xt, yt, p, c = fast
    else:
        xt = finite_float64("x", x, device=dev)
        yt = finite_float64("y", y, device=dev)
        p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch, device=dev), low=0.0,
                        low_inclusive=False)
        if center is not None:
            c = (finite_float64("center[0]", center[0], device=dev),
                 finite_float64("center[1]", center[1], device=dev))
    shapes = [lens.batch_shape, xt.shape, yt.shape, p.shape] + ([] if c is None else [c[0].shape, c[1].shape])
    try:
        batch = torch.broadcast_shapes(*shapes)
    except RuntimeError as err:
        raise ValueError(f"lens batch {tuple(lens.batch_shape)}, x, y, pixel_pitch and center must broadcast, "
                         f"got shapes {[tuple(s) for s in shapes]}") from err
    return xt, yt, p, c, batch


def _scalar_inputs(dev: torch.device, x: object, y: object, pixel_pitch: object,
                   center: object) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor] | None] | None:
    """The checks of :func:`_prepare` for one field point given as 0-d float64 tensors on ``dev`` (what
    ``psf_kernel`` passes after its own checks): one ``tolist`` and Python comparisons instead of some
    forty scalar tensor operations (issue 23). None for anything else (the general path checks it)."""
    given = [x, y, pixel_pitch] + ([] if center is None else list(center))  # type: ignore[call-overload]
    ts = [t for t in given if isinstance(t, Tensor) and t.ndim == 0 and t.dtype == torch.float64 and t.device == dev]
    if len(ts) != len(given):
        return None
    vals = [float(t) for t in ts]
    if not all(math.isfinite(v) for v in vals) or not vals[2] > 0.0:
        return None  # the general path raises the message that names the parameter
    return ts[0], ts[1], ts[2], None if center is None else (ts[3], ts[4])


@overload
def diffraction_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: Literal[False] = False,
) -> Tensor: ...


@overload
def diffraction_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: Literal[True],
) -> tuple[Tensor, DiffractionInfo]: ...


def diffraction_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: bool = False,
) -> Tensor | tuple[Tensor, DiffractionInfo]:
    """Wave-optics PSF kernels of a :class:`Lens`, integrated over the pixels of the sensor.

    Parameters
    ----------
    lens : Lens
    x, y : float or Tensor
        Field points (mm), on the focused plane or the sensor (``plane``), as for ``psf_kernel``.
    pixel_pitch : float or Tensor
        p (mm, > 0).
    size : int
        Kernel side K; pixel (i, j) covers ``center + ((j − K//2)p, (i − K//2)p)``.
    wavelength : float or Tensor
        λ (mm, > 0), broadcasting with the batch; with ``wavelength_weights`` its last
        dimension is a spectrum ``[..., L]`` integrated in intensity.
    wavelength_weights : Tensor ``[..., L]``, optional
        Non-negative spectral weights (normalised here).
    center : (cx, cy), optional
        Kernel centre on the sensor (mm); default the paraxial sensor point.
    plane : {"focused", "sensor"}
    pupil_samples, supersample : int, optional
        Force the pupil grid n or the sub-pixel factor s (default: the sampling rules).
    max_pupil_samples, max_supersample : int
        Caps of the automatic choice (beyond them the request warns as aliased).
    dtype : torch.dtype, optional
        Kernel dtype (default: of ``x`` if a floating tensor, else torch's default); float32
        runs the transform in complex64, the wavefront always in float64.
    sampling : DiffractionSampling, optional
        Reuse exactly this plan (``info.sampling`` of an earlier call); the rules are still checked.
    freeze_sampling : bool, optional
        Keep one plan per problem while the lens changes (default: while autograd records a graph),
        so gradients and finite differences see a smooth function (:func:`pupil_kernel`).
    return_info : bool
        Also return the :class:`DiffractionInfo` (its ``explain()`` states the sampling).

    Returns
    -------
    Tensor ``batch + (K, K)`` non-negative, each kernel summing to 1 (``info.energy_outside``
    says how much of the PSF the kernel misses).

    Raises
    ------
    TypeError, ValueError
        Bad lens, coordinates, pitch, size, wavelength, weights, plane or sample counts.

    Warns
    -----
    DiffractionSamplingWarning
        The sampling rules are not met (capped or forced n or s): the PSF may be aliased.
    """
    lens = _check_lens(lens)
    size = check_positive_int("size", size)
    check_choice("plane", plane, ("focused", "sensor"))
    out_dtype = output_dtype(x, dtype)
    check_positive_int("max_pupil_samples", max_pupil_samples, minimum=2)
    check_positive_int("max_supersample", max_supersample)
    xt, yt, p, c, batch = _prepare(lens, x, y, pixel_pitch, center, plane)
    lam, wts = _wavelengths(wavelength, wavelength_weights, lens.device)
    try:
        torch.broadcast_shapes(batch, lam.shape[:-1])
    except RuntimeError as err:
        raise ValueError(
            f"wavelength {tuple(lam.shape[:-1])} must broadcast with the kernel batch {tuple(batch)}"
        ) from err
    batch = torch.broadcast_shapes(batch, lam.shape[:-1])
    xt, yt, p = xt.expand(batch), yt.expand(batch), p.expand(batch)
    cc = None if c is None else (c[0].expand(batch), c[1].expand(batch))

    # the wavefront's coefficients once: the probe (n = 2: scale, reach, and the graph that decides
    # whether the plan is frozen) and the pupil at the plan's n are products on cached grids (issue 23)
    coef, cbatch = _coefficients(lens, xt, yt, *((None, None) if cc is None else cc), plane=plane)  # checked
    scale = (lens.pupil_magnification * lens.aperture_radius / lens.z2).expand(cbatch)
    reach = _ray_reach(coef, scale)
    probe = _grid_pupil(coef, cbatch, scale, reach, 2, lens.device)

    def build(n: int) -> Pupil:
        return _grid_pupil(coef, cbatch, scale, reach, n, lens.device)

    kern, info = pupil_kernel(
        probe, lam.expand(batch + lam.shape[-1:]), wts.expand(batch + lam.shape[-1:]), p, size, dtype=out_dtype,
        pupil_samples=pupil_samples, supersample=supersample, max_pupil_samples=max_pupil_samples,
        max_supersample=max_supersample, resample=build, sampling=sampling, freeze_sampling=freeze_sampling,
    )
    kern = kern.to(out_dtype)
    return (kern, info) if return_info else kern


@overload
def airy_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    dtype: torch.dtype | None = None,
    return_info: Literal[False] = False,
) -> Tensor: ...


@overload
def airy_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    dtype: torch.dtype | None = None,
    return_info: Literal[True],
) -> tuple[Tensor, DiffractionInfo]: ...


def airy_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    dtype: torch.dtype | None = None,
    return_info: bool = False,
) -> Tensor | tuple[Tensor, DiffractionInfo]:
    """The diffraction-limited PSF only: the Airy pattern of the lens's pupil at the geometric centroid.

    The cheapest wave-optics kernel: no aberration and no defocus, the pupil of radius |M|R at
    the sensor distance Z2 (working F/N = Z2/(2|M|R)), so ``I(r) ∝ [2J1(v)/v]²``, v = πr/(λN)
    (Born & Wolf §8.5.2), pixel-integrated by the same transform as :func:`diffraction_kernel`,
    centred on the model's centroid (``psf_moments``: coma and distortion shifts kept). Exact for
    a lens at focus with negligible aberration; its error grows with the geometric spot
    (docs/diffraction.md gives it measured). Same parameters and returns as
    :func:`diffraction_kernel`.
    """
    lens = _check_lens(lens)
    size = check_positive_int("size", size)
    check_choice("plane", plane, ("focused", "sensor"))
    out_dtype = output_dtype(x, dtype)
    xt, yt, p, c, batch = _prepare(lens, x, y, pixel_pitch, center, plane)
    lam, wts = _wavelengths(wavelength, wavelength_weights, lens.device)
    batch = torch.broadcast_shapes(batch, lam.shape[:-1])
    mom = psf_moments(lens, xt, yt, plane=plane)
    _, _, parx, pary = _slope_and_paraxial(lens, xt, yt, plane)
    cx, cy = (parx, pary) if c is None else c
    dx, dy = (cx - mom.mean_x).expand(batch), (cy - mom.mean_y).expand(batch)
    scale = (lens.pupil_magnification * lens.aperture_radius / lens.z2).expand(batch)
    reach = torch.sqrt(dx.detach() ** 2 + dy.detach() ** 2)

    def build(n: int) -> Pupil:
        u, _, disk = _grid_basis(n, lens.device)  # the cached grid and disk (as diffraction_kernel's)
        opd = scale[..., None, None] * (u[None, :] * dx[..., None, None] + u[:, None] * dy[..., None, None])
        cover = disk.expand(batch + (n, n))
        return Pupil(cover, torch.ones_like(cover), opd, u, scale, reach)

    kern, info = pupil_kernel(build(2), lam.expand(batch + lam.shape[-1:]), wts.expand(batch + lam.shape[-1:]),
                              p.expand(batch), size, dtype=out_dtype, resample=build, model="diffraction_limited")
    kern = kern.to(out_dtype)
    return (kern, info) if return_info else kern


def diffraction_limited_otf(nu: Tensor, cutoff: Tensor) -> Tensor:
    """OTF of an aberration-free circular pupil (Goodman Eq. 6-32), ν and cutoff 1/(λN) alike.

    ``H(ν) = (2/π)(arccos t − t√(1 − t²))``, t = |ν|/ν_c, and 0 beyond the cutoff.
    """
    t = (nu.abs() / cutoff).clamp(max=1.0)
    return (2.0 / math.pi) * (torch.acos(t) - t * torch.sqrt((1.0 - t * t).clamp_min(0.0)))


def rays_airy_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
) -> Tensor:
    """The geometric (``rays``) PSF convolved with the diffraction-limited PSF of the same pupil.

    ``k = box ⊛ (spot ⊛ Airy)`` sampled at the pixels: the traced rays are splatted on a fine grid of
    f×f sub-pixels (f odd, ≤ 9, sub-pixel ≤ λN/2: the Nyquist step of the Airy intensity, so the product
    with the diffraction-limited OTF (:func:`diffraction_limited_otf`, cutoff 1/(λN)) on a
    zero-padded grid is the exact convolution of the splatted spot), then summed per pixel (the
    box). Exact in the two limits the cheap models straddle, a large aberration (the ray limit)
    and a negligible one (the Airy pattern); in between it misses the interference of the
    aberrated wave (measured in docs/diffraction.md). ``supersample``, ``n_radial``,
    ``n_angular`` are those of the ``rays`` model on the fine grid. Same parameters and returns
    as :func:`diffraction_kernel` (no info).
    """
    lens = _check_lens(lens)
    size = check_positive_int("size", size)
    check_choice("plane", plane, ("focused", "sensor"))
    out_dtype = output_dtype(x, dtype)
    xt, yt, p, c, batch = _prepare(lens, x, y, pixel_pitch, center, plane)
    lam, wts = _wavelengths(wavelength, wavelength_weights, lens.device)
    batch = torch.broadcast_shapes(batch, lam.shape[:-1])
    _, _, parx, pary = _slope_and_paraxial(lens, xt, yt, plane)
    cx, cy = (parx, pary) if c is None else c
    n_w = (lens.z2 / (2.0 * lens.pupil_magnification.abs() * lens.aperture_radius)).expand(batch)
    lam_n = lam.expand(batch + lam.shape[-1:]) * n_w[..., None]  # [..., L]
    q_min = float((lam_n.detach() / p.expand(batch)[..., None].detach()).min())
    # odd, so fine pixels tile every pixel symmetrically; at most 9: an Airy pattern narrower than a
    # ninth of a pixel changes no pixel sum appreciably (the convolution then acts on the splat tent)
    fine = min(2 * math.ceil(1.0 / q_min) + 1, 9)
    m = size * fine
    mom = psf_moments(lens, xt, yt, plane=plane)
    spread = float(torch.sqrt((mom.mu20 + mom.mu02) / (p * p)).detach().max()) * fine
    geo = ray_kernels(lens, xt, yt, cx, cy, p / fine, batch, m, plane=plane, spread_px=spread,
                      supersample=1 if supersample is None else supersample, n_radial=n_radial, n_angular=n_angular)
    geo = torch.as_tensor(geo).expand(batch + (m, m))
    big = 2 * m
    fy = torch.fft.fftfreq(big, dtype=torch.float64, device=lens.device)
    fx = torch.fft.rfftfreq(big, dtype=torch.float64, device=lens.device)
    nu = torch.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)  # cycles per fine pixel
    cutoff = (p.expand(batch)[..., None] / fine) / lam_n  # 1/(λN) in cycles per fine pixel, [..., L]
    otf = (diffraction_limited_otf(nu, cutoff[..., None, None]) * wts.expand(cutoff.shape)[..., None, None]).sum(-3)
    spec = torch.fft.rfft2(torch.nn.functional.pad(geo, (0, m, 0, m)))
    # The OTF is real and even (a zero-phase filter): the result stays centred, and what the
    # circular product spills past either edge lands in the padding, which is cropped away.
    out = torch.fft.irfft2(spec * otf, s=(big, big))[..., :m, :m].clamp_min(0.0)
    out = out.reshape(batch + (size, fine, size, fine)).sum(dim=(-3, -1))
    out = out / out.sum(dim=(-2, -1), keepdim=True).clamp_min(1e-300)
    return out.to(out_dtype)

