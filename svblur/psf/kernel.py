"""``psf_kernel``: the one entry point to the PSF models, and what it reports (:class:`PSFInfo`).

``psf_kernel`` computes the closed-form moments of the lens at the field points, expresses
them in pixels about the kernel centre, and hands them to one model:

* ``"gaussian"``: :func:`~svblur.psf.gaussian.gaussian_kernel` (Eq. 21);
* ``"skew_normal"``: :func:`~svblur.psf.skew_normal.fit_skew_normal` and
  :func:`~svblur.psf.skew_normal.skew_normal_kernel` (Eq. 22–28, corrected);
* ``"rays"``: :func:`~svblur.psf.rays.ray_kernels` (the traced spot diagram, splatted).

Each model is one small branch function below (``_gaussian_branch`` ...), taking the shared
:class:`_FieldPoints`; a new model is a new branch and one more entry in ``MODELS``.
"""
from __future__ import annotations

from typing import Any, Literal, NamedTuple, overload

import torch
from torch import Tensor

from .._checks import (
    as_float64,
    broadcast_shapes,
    check_choice,
    check_kernel_bytes,
    check_kernel_size,
    check_positive_int,
    check_range,
    check_ray_count,
    check_supersample,
    finite_float64,
    output_dtype,
    pupil_work_bytes,
    resolve_kernel_size,
)
from .._constants import AIRY_SIGMA_PER_LAMBDA_N, DEFAULT_WAVELENGTH
from ..optics.lens import Lens
from ..optics.moments import PSFMoments, checked_psf_moments, field_coordinates
from ._pixel import PIXEL_BOX_VARIANCE, PIXEL_INTEGRATION_FLOOR, check_size, clamp_psd
from .diffraction import MAX_PUPIL_SAMPLES, DiffractionInfo, diffraction_kernel_size, wave_kernel
from .gaussian import _psd_gaussian_kernel
from .rays import DEFAULT_RAY_SUPERSAMPLE, ray_kernels
from .real_pupil import prescription_diffraction_kernel
from .real_rays import real_ray_kernel
from .registry import KernelFunction, KernelRequest, PSFModel, get_model, model_names, optics_kind, register_model
from .skew_normal import SkewNormalFit, fit_skew_normal, skew_normal_kernel

__all__ = ["psf_kernel", "PSFInfo", "MODELS", "DEFAULT_WAVELENGTH", "added_variance_px2"]



class PSFInfo(NamedTuple):
    """What :func:`psf_kernel` computed besides the kernels.

    moments : the closed-form PSFMoments (float64, sensor mm) at the field points.
    clipped : bool tensor (``"skew_normal"``: skewness clipped to q_max) or None.
    model : the model name used.
    fit : the SkewNormalFit in pixel units (``"skew_normal"`` with non-zero third moments) or None.
    mean_px, cov_px : the centroid offset from the kernel centre (px) and the floored
        covariance (px²) the kernel was built from.
    diffraction : the sampling and energy report of the wave models (``"diffraction"``, ``"diffraction_limited"``;
        see :class:`~svblur.psf.diffraction.DiffractionInfo` and its ``explain()``) or None.
    """

    moments: PSFMoments
    clipped: Tensor | None
    model: str
    fit: SkewNormalFit | None = None
    mean_px: Tensor | None = None
    cov_px: Tensor | None = None
    diffraction: DiffractionInfo | None = None


class _FieldPoints(NamedTuple):
    """What every model needs: the moments at the field points and the kernel frame (mm, px)."""

    moments: PSFMoments
    x: Tensor  # field points (mm, on ``plane``), float64
    y: Tensor
    center_x: Tensor  # sensor point of the kernel centre pixel (mm)
    center_y: Tensor
    pitch: Tensor  # pixel pitch (mm)
    batch: torch.Size  # broadcast batch shape of the kernels
    mean_px: Tensor  # centroid offset from the kernel centre (px), ``batch + (2,)``


def _check_request(size: object, supersample: object, n_radial: object, n_angular: object,
                   pupil_samples: object) -> None:
    """The sizes that set the memory of a call, bounded up front (limits in svblur/_checks.py, issue 9)."""
    k = check_kernel_size("kernel_size", size)
    if supersample is not None:
        check_supersample("supersample", supersample, k)
    for name, n in (("n_radial", n_radial), ("n_angular", n_angular)):
        if n is not None:
            check_ray_count(name, n)
    if pupil_samples is not None and check_positive_int("pupil_samples", pupil_samples) > MAX_PUPIL_SAMPLES:
        raise ValueError(f"pupil_samples must be an integer in [2, {MAX_PUPIL_SAMPLES}], got {pupil_samples}")


def _field_points(lens: Lens, x: object, y: object, pixel_pitch: object, center: object, plane: str) -> _FieldPoints:
    dev = lens.device
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch, device=dev), low=0.0, low_inclusive=False)
    xt, yt = field_coordinates(lens, x, y)  # checked and converted once (issue 23)
    mom = checked_psf_moments(lens, xt, yt, plane)  # plane: checked by _lens_frame
    if center is None:
        k = lens.ratio if plane == "focused" else torch.ones((), dtype=torch.float64, device=dev)
        cx, cy = k * xt, k * yt
    else:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = finite_float64("center[0]", center[0], device=dev)
        cy = finite_float64("center[1]", center[1], device=dev)
    try:
        batch = broadcast_shapes(mom.mu20.shape, p.shape, cx.shape, cy.shape)
    except RuntimeError as err:
        raise ValueError(
            f"pixel_pitch {tuple(p.shape)} and center must broadcast with the field batch {tuple(mom.mu20.shape)}"
        ) from err
    mean_px = torch.stack(((mom.mean_x - cx) / p, (mom.mean_y - cy) / p), -1).expand(batch + (2,))
    return _FieldPoints(mom, xt, yt, cx, cy, p, batch, mean_px)


def _floored_covariance(lens: Lens, pts: _FieldPoints, variance_floor: object, wavelength: object) -> Tensor:
    """Covariance in px², PSD-clamped (float rounding at a line focus), plus the floors: ``batch + (2, 2)``.

    The floor is ``variance_floor`` (mm²; default the diffraction core (0.42 λ N)²) plus the
    pixel-integration floor ``PIXEL_INTEGRATION_FLOOR`` (px²).
    """
    dev = lens.device
    if variance_floor is None:
        lam = DEFAULT_WAVELENGTH if wavelength is None else wavelength
        lam_t = check_range("wavelength", as_float64("wavelength", lam, device=dev), low=0.0, low_inclusive=False)
        floor_mm2 = (AIRY_SIGMA_PER_LAMBDA_N * lam_t * lens.f_number) ** 2
    else:
        floor_mm2 = check_range("variance_floor", as_float64("variance_floor", variance_floor, device=dev), low=0.0)
    mom, p2, batch = pts.moments, pts.pitch * pts.pitch, pts.batch
    a, b, c = clamp_psd(mom.mu20 / p2, mom.mu11 / p2, mom.mu02 / p2)
    fl = floor_mm2 / p2 + PIXEL_INTEGRATION_FLOOR
    a, b, c = (a + fl).expand(batch), b.expand(batch), (c + fl).expand(batch)
    return torch.stack((torch.stack((a, b), -1), torch.stack((b, c), -1)), -2)


# ----------------------------------------------------------------------------- the models
def _gaussian_branch(pts: _FieldPoints, cov_px: Tensor, size: int, out_dtype: torch.dtype,
                     supersample: int | None) -> Tensor:
    # the covariance is PSD-clamped with its floors (_floored_covariance): gaussian_kernel's checks are done
    return _psd_gaussian_kernel(pts.mean_px.to(out_dtype), cov_px.to(out_dtype), size, supersample)


def _skew_normal_branch(
    pts: _FieldPoints, cov_px: Tensor, size: int, out_dtype: torch.dtype, supersample: int | None, q_max: float,
) -> tuple[Tensor, Tensor, SkewNormalFit | None]:
    """Kernels, clipping flags and the fit (None when the third moments vanish: the Gaussian path)."""
    third = pts.moments.third
    if not bool((third != 0).any()):
        clipped = torch.zeros(pts.batch, dtype=torch.bool, device=pts.mean_px.device)
        return _gaussian_branch(pts, cov_px, size, out_dtype, supersample), clipped, None
    p3 = (pts.pitch ** 3)[..., None]
    fit = fit_skew_normal(pts.mean_px, cov_px, (third / p3).expand(pts.batch + (4,)), q_max=q_max)
    fit_c = SkewNormalFit(*(t.to(out_dtype) if t.dtype != torch.bool else t for t in fit))
    return skew_normal_kernel(fit_c, size, supersample=supersample), fit.clipped, fit


def _rays_branch(lens: Lens, pts: _FieldPoints, size: int, plane: str, supersample: int | None,
                 n_radial: int | None, n_angular: int | None) -> Tensor:
    mom = pts.moments
    spread = float(torch.sqrt((mom.mu20 + mom.mu02) / (pts.pitch * pts.pitch)).detach().max())
    return ray_kernels(lens, pts.x, pts.y, pts.center_x, pts.center_y, pts.pitch, pts.batch, size, plane=plane,
                       spread_px=spread, supersample=supersample, n_radial=n_radial, n_angular=n_angular)


@overload
def psf_kernel(lens: Any, x: object, y: object, pixel_pitch: object, kernel_size: int | None = None,
               model: str = "gaussian", center: tuple[object, object] | None = None, *,
               return_info: Literal[False] = ..., **options: Any) -> Tensor: ...


@overload
def psf_kernel(lens: Any, x: object, y: object, pixel_pitch: object, kernel_size: int | None = None,
               model: str = "gaussian", center: tuple[object, object] | None = None, *,
               return_info: Literal[True], **options: Any) -> tuple[Tensor, PSFInfo]: ...


@overload
def psf_kernel(lens: Any, x: object, y: object, pixel_pitch: object, kernel_size: int | None = None,
               model: str = "gaussian", center: tuple[object, object] | None = None, *,
               return_info: bool, **options: Any) -> Tensor | tuple[Tensor, PSFInfo]: ...


def psf_kernel(
    lens: Any,
    x: object,
    y: object,
    pixel_pitch: object,
    kernel_size: int | None = None,
    model: str = "gaussian",
    center: tuple[object, object] | None = None,
    *,
    plane: str = "focused",
    variance_floor: object | None = None,
    wavelength: object | None = None,
    dtype: torch.dtype | None = None,
    return_info: bool = False,
    supersample: int | None = None,
    q_max: float = 0.98,
    n_radial: int | None = None,
    n_angular: int | None = None,
    wavelength_weights: object | None = None,
    pupil_samples: int | None = None,
    ray_aiming: str = "real",
    size: int | None = None,
    photometry: str = "unit",
    **unexpected: Any,  # the overloads above type only return_info=; a misspelt option is refused here
) -> Any:
    """PSF kernels of a lens at field points, integrated over the pixels of the sensor.

    Parameters
    ----------
    lens : Lens or Prescription
        A :class:`svblur.Prescription` takes ``model="real_rays"`` (exact real rays,
        :func:`svblur.psf.real_rays.real_ray_kernel`, docs/real_rays.md); any other model runs on
        ``lens.to_lens()``.
    x, y : float or Tensor
        Field points (mm): x* on the focused plane (``plane="focused"``) or the paraxial
        sensor point (``plane="sensor"``). Broadcast with ``lens.batch_shape``.
    pixel_pitch : float or Tensor
        Pixel pitch p (mm, > 0), broadcastable to the batch.
    kernel_size : int
        Kernel side K (``size=`` is its deprecated name). Pixel (i, j) covers the sensor point
        ``center + ((j − K//2)·p, (i − K//2)·p)``.
    model : {"gaussian", "skew_normal", "rays", "diffraction", "diffraction_limited", "rays_airy"}
        ``"gaussian"``: Eq. 21 centred on the centroid. ``"skew_normal"``: the corrected
        Eq. 22–28 fit (mean and covariance exact, third moments by the whitened rank-1 fit,
        clipped beyond the admissible skewness; ``PSFInfo.clipped``); with F = 0 (no third
        moments) it takes the Gaussian path. ``"rays"``: the traced spot diagram splatted onto
        the grid (full geometric fidelity, no floor, more cost). Wave optics
        (:mod:`svblur.psf.diffraction`, docs/diffraction.md): ``"diffraction"`` the pupil
        integral of the Hopkins wavefront at ``wavelength`` (``PSFInfo.diffraction`` reports its
        sampling); ``"diffraction_limited"`` the Airy pattern at the centroid; ``"rays_airy"`` the
        rays kernel convolved with it.
    center : (cx, cy), optional
        Sensor point (mm) of the kernel's centre pixel; default the paraxial sensor point
        (Z2/Z1)·(x, y) (= (x, y) for ``plane="sensor"``).
    plane : {"focused", "sensor"}
    variance_floor : float or Tensor, optional
        Variance (mm²) added isotropically to the PSF covariance (Gaussian and skew-normal).
        Default the diffraction core (0.42 λ N)², N = Z2/(2|M|R). The pixel-integration floor
        ``PIXEL_INTEGRATION_FLOOR`` (px²) is always added on top.
    wavelength : float or Tensor, optional
        λ (mm) for the default floor and the wave models; default 550 nm. For the wave models
        a tensor broadcasts with the batch, or with ``wavelength_weights`` its last dimension is
        a spectrum integrated in intensity.
    dtype : torch.dtype, optional
        Kernel dtype; default the dtype of ``x`` if it is a floating tensor, else
        ``torch.get_default_dtype()``. Moments are always computed in float64.
    return_info : bool
        Also return a :class:`PSFInfo`.
    supersample : int, optional
        Sub-pixel factor (default: automatic per kernel; 4 for rays).
    q_max : float
        Skew-normal admissibility cap (see :func:`fit_skew_normal`).
    n_radial, n_angular : int, optional
        Pupil quadrature for ``"rays"``; default from the spot size (≈ 0.5 px between rays,
        ``n_angular`` a multiple of 4 so mirrored field points give mirrored kernels exactly).
    wavelength_weights : Tensor ``[..., L]``, optional
        Spectral weights of ``wavelength`` for the wave models.
    pupil_samples : int, optional
        Pupil grid of ``"diffraction"`` (default: from its sampling rules).
    ray_aiming : {"real", "paraxial"}
        Ray aiming of ``model="real_rays"`` on a prescription (see :func:`svblur.trace_rays`).
    photometry : {"unit", "relative"}
        ``"unit"`` (default): each kernel sums to 1. ``"relative"``: each kernel sums to the relative
        illumination at its point (:func:`svblur.relative_illumination`): the light that reaches
        the sensor (``docs/sensor.md``).

    Returns
    -------
    Tensor ``batch + (K, K)``
        ``batch = broadcast(lens.batch_shape, x, y, pixel_pitch)``; non-negative, finite,
        each kernel summing to 1. With ``return_info``: ``(kernels, PSFInfo)``.

    Raises
    ------
    TypeError, ValueError
        Bad lens, coordinates, pitch, size, model, plane, floor or wavelength (the message
        names the parameter, the value and the allowed range). Checked before any work:
        ``size`` ≤ 1025, ``supersample`` ≤ min(32, 8200 // size), ``n_radial``/``n_angular``
        ≤ 4096, ``pupil_samples`` ≤ 1024 (the limits of ``svblur/_checks.py``).

    Examples
    --------
    >>> import torch
    >>> from svblur import presets
    >>> lens = presets.single_lens_camera(defocus=-0.084)
    >>> k = psf_kernel(lens, 0.3, 0.2, pixel_pitch=4.65e-3, kernel_size=15)
    >>> tuple(k.shape), round(float(k.sum()), 6)
    ((15, 15), 1.0)
    >>> ks = psf_kernel(lens, torch.tensor([0.0, 0.3]), 0.0, 4.65e-3, 15, model="skew_normal")
    >>> tuple(ks.shape)
    (2, 15, 15)
    """
    if unexpected:
        raise TypeError(f"psf_kernel() got unexpected keyword arguments {sorted(unexpected)}")
    kernel_size = resolve_kernel_size(kernel_size, size, stacklevel=3)
    if photometry != "unit":  # the kernel carries the light that reaches the sensor (svblur/photometry/apply.py)
        from ..photometry.apply import check_photometry
        from ..photometry.relative_illumination import relative_illumination

        check_photometry(photometry)
        kern, info = psf_kernel(lens, x, y, pixel_pitch, kernel_size, model, center, plane=plane,
                                variance_floor=variance_floor, wavelength=wavelength, dtype=dtype, return_info=True,
                                supersample=supersample, q_max=q_max, n_radial=n_radial, n_angular=n_angular,
                                wavelength_weights=wavelength_weights, pupil_samples=pupil_samples,
                                ray_aiming=ray_aiming)
        if isinstance(lens, Lens):  # the paper's lens: at the sensor point (r·x* for a focused-plane point)
            r = 1.0 if plane == "sensor" else lens.ratio
            ri = relative_illumination(lens, r * as_float64("x", x), r * as_float64("y", y))
        else:
            ri = relative_illumination(lens, x, y, plane=plane)
        kern = kern * ri.to(dtype=kern.dtype, device=kern.device)[..., None, None]
        return (kern, info) if return_info else kern
    _check_request(kernel_size, supersample, n_radial, n_angular, pupil_samples)
    kind = optics_kind(lens)
    if kind is None:
        raise TypeError(f"lens must be a svblur.Lens or a svblur.Prescription, got {type(lens).__name__}")
    entry = get_model(model, kind, allowed=model_names(kind, per_lens_choice=False))
    compute, via_to_lens = entry.kernel_function(kind)
    if via_to_lens:  # a third-order model on a real lens: the paper's Lens of it (docs/lenses.md)
        if not hasattr(lens, "to_lens"):
            raise TypeError(f"model {model!r} needs a svblur.Prescription (to_lens()), got {type(lens).__name__}")
        lens = lens.to_lens(wavelength=None if wavelength is None else float(as_float64("wavelength", wavelength)))
    elif kind == "prescription":  # a real-lens model reads only its own options
        given = {"variance_floor": variance_floor, "wavelength_weights": wavelength_weights,
                 "pupil_samples": pupil_samples, "q_max": None if q_max == 0.98 else q_max}
        refused = sorted(k for k, v in given.items() if v is not None and k not in entry.options)
        if refused:
            raise TypeError(f"psf_kernel(model={model!r}) on a prescription got unexpected keywords {refused}")
    request = KernelRequest(lens, x, y, pixel_pitch, kernel_size, center, plane, variance_floor, wavelength, dtype,
                            supersample, q_max, n_radial, n_angular, wavelength_weights, pupil_samples, ray_aiming)
    kern, info = compute(request)
    return (kern, info) if return_info else kern


# ----------------------------------------------------------------------------- the catalogue's built-ins
def _lens_frame(req: KernelRequest, wave: bool = False) -> tuple[Lens, _FieldPoints, torch.dtype]:
    """The checked Lens, its field points and the output dtype, shared by the third-order models;
    the estimated peak memory is checked here (issue 18; ``wave``: with the pupil arrays)."""
    lens = req.optics
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    size = check_size(req.size)
    check_choice("plane", req.plane, ("focused", "sensor"))
    out_dtype = output_dtype(req.x, req.dtype)
    pts = _field_points(lens, req.x, req.y, req.pixel_pitch, req.center, req.plane)
    n_wl = req.wavelength_weights.shape[-1] if isinstance(req.wavelength_weights, Tensor) else 1
    check_kernel_bytes(pts.batch.numel(), size, out_dtype, "kernel_size or the number of field points per call",
                       copies=3 if wave else 2,  # the chunks' concatenation, the normalised copy
                       work_bytes=pupil_work_bytes(pts.batch.numel(), n_wl, req.pupil_samples) if wave else 0,
                       work="pupil arrays")
    return lens, pts, out_dtype


def _check_prescription_bytes(req: KernelRequest, wave: bool) -> None:
    """:func:`check_kernel_bytes` for a prescription's kernels (real rays, or its real exit pupil: ``wave``),
    before any ray is traced (issue 18)."""
    try:
        batch = broadcast_shapes(*(tuple(t.shape) for t in (req.x, req.y, req.pixel_pitch)
                                         if isinstance(t, Tensor)), tuple(getattr(req.optics, "batch_shape", ())))
    except RuntimeError:
        return  # the kernel function reports the shapes
    n = batch.numel()
    n_wl = (req.wavelength_weights.shape[-1] if isinstance(req.wavelength_weights, Tensor)
            else len(getattr(req.optics, "wavelengths", (0,))))
    check_kernel_bytes(n, check_size(req.size), output_dtype(req.x, req.dtype),
                       "kernel_size or the number of field points per call", copies=3 if wave else 2,
                       work_bytes=pupil_work_bytes(n, n_wl, req.pupil_samples) if wave else 0,
                       work=f"pupil arrays at {n_wl} wavelengths")


def _raw_cov_px(pts: _FieldPoints) -> Tensor:
    return (pts.moments.cov / (pts.pitch * pts.pitch)[..., None, None]).expand(pts.batch + (2, 2))


def _gaussian_model(req: KernelRequest) -> tuple[Tensor, PSFInfo]:
    lens, pts, out_dtype = _lens_frame(req)
    cov_px = _floored_covariance(lens, pts, req.variance_floor, req.wavelength)
    kern = _gaussian_branch(pts, cov_px, req.size, out_dtype, req.supersample)
    return kern, PSFInfo(pts.moments, None, "gaussian", None, pts.mean_px, cov_px)


def _skew_normal_model(req: KernelRequest) -> tuple[Tensor, PSFInfo]:
    lens, pts, out_dtype = _lens_frame(req)
    cov_px = _floored_covariance(lens, pts, req.variance_floor, req.wavelength)
    kern, clipped, fit = _skew_normal_branch(pts, cov_px, req.size, out_dtype, req.supersample, req.q_max)
    return kern, PSFInfo(pts.moments, clipped, "skew_normal", fit, pts.mean_px, cov_px)


def _rays_model(req: KernelRequest) -> tuple[Tensor, PSFInfo]:
    lens, pts, out_dtype = _lens_frame(req)
    kern = _rays_branch(lens, pts, req.size, req.plane, req.supersample, req.n_radial, req.n_angular).to(out_dtype)
    return kern, PSFInfo(pts.moments, None, "rays", None, pts.mean_px, _raw_cov_px(pts))


def _wave_model(name: str) -> KernelFunction:
    def compute(req: KernelRequest) -> tuple[Tensor, PSFInfo]:  # docs/diffraction.md
        lens, pts, out_dtype = _lens_frame(req, wave=True)
        kern, dinfo = wave_kernel(
            name, lens, pts.x, pts.y, pts.pitch, req.size, center=(pts.center_x, pts.center_y), plane=req.plane,
            wavelength=req.wavelength, wavelength_weights=req.wavelength_weights,  # type: ignore[arg-type]
            dtype=out_dtype, supersample=req.supersample, pupil_samples=req.pupil_samples, n_radial=req.n_radial,
            n_angular=req.n_angular,
        )
        # the raw moments describe the geometric spot
        return kern, PSFInfo(pts.moments, None, name, None, pts.mean_px, _raw_cov_px(pts), dinfo)

    return compute


def _real_rays_model(req: KernelRequest) -> tuple[Tensor, Any]:  # docs/real_rays.md
    _check_prescription_bytes(req, wave=False)
    spectrum = None if req.wavelength_weights is None else (req.wavelength, req.wavelength_weights)
    return real_ray_kernel(
        req.optics, req.x, req.y, req.pixel_pitch, req.size, req.center, plane=req.plane, ray_aiming=req.ray_aiming,
        wavelength=None if spectrum is not None else req.wavelength, spectrum=spectrum, dtype=req.dtype,
        supersample=req.supersample, n_radial=req.n_radial, n_angular=req.n_angular, return_info=True,
    )


def _real_pupil_model(req: KernelRequest) -> tuple[Tensor, Any]:  # the real exit pupil (docs/diffraction.md)
    _check_prescription_bytes(req, wave=True)
    spectrum = None if req.wavelength_weights is None else (req.wavelength, req.wavelength_weights)
    return prescription_diffraction_kernel(  # type: ignore[call-overload, misc]
        req.optics, req.x, req.y, req.pixel_pitch, req.size, req.center, plane=req.plane, ray_aiming=req.ray_aiming,
        wavelength=None if spectrum is not None else req.wavelength, spectrum=spectrum,
        pupil_samples=req.pupil_samples, supersample=req.supersample, dtype=req.dtype, return_info=True,
    )


def _wave_kernel_size(lens: Lens, pixel_pitch: float, wavelength: object, geometric_k: int) -> int:
    return diffraction_kernel_size(lens, pixel_pitch, wavelength, geometric_k)  # type: ignore[arg-type]


_GEOMETRIC_OPTIONS = ("supersample", "variance_floor", "wavelength", "dtype", "plane", "center")
_RAY_OPTIONS = ("supersample", "n_radial", "n_angular", "dtype", "plane", "center")
_WAVE_OPTIONS = ("supersample", "wavelength", "wavelength_weights", "pupil_samples", "dtype", "plane", "center")
_REAL_OPTIONS = ("supersample", "n_radial", "n_angular", "wavelength", "wavelength_weights", "ray_aiming", "dtype",
                 "plane", "center")

register_model(PSFModel(
    "gaussian", "Eq. 21: the Gaussian of the closed-form centroid and covariance", {"lens": _gaussian_model},
    variance=("pixel_box", "airy_floor"), options=_GEOMETRIC_OPTIONS, fittable=True))
register_model(PSFModel(
    "skew_normal", "Eq. 22-28 (corrected): the skew-normal fit of the closed-form moments",
    {"lens": _skew_normal_model}, variance=("pixel_box", "airy_floor"), options=_GEOMETRIC_OPTIONS + ("q_max",),
    fittable=True))
register_model(PSFModel(
    "rays", "the traced third-order spot diagram, splatted", {"lens": _rays_model},
    variance=("pixel_box", "splat_tent"),
    options=_RAY_OPTIONS, fittable=True))
register_model(PSFModel(
    "diffraction", "the pupil integral of the Hopkins wavefront (a Lens) or of the real exit pupil (a Prescription)",
    {"lens": _wave_model("diffraction"), "prescription": _real_pupil_model}, wave=True, variance=("pixel_box",),
    options=_WAVE_OPTIONS + ("ray_aiming",), kernel_size=_wave_kernel_size))
register_model(PSFModel(
    "diffraction_limited", "the Airy pattern at the centroid", {"lens": _wave_model("diffraction_limited")},
    wave=True, variance=("pixel_box",), options=_WAVE_OPTIONS, kernel_size=_wave_kernel_size))
register_model(PSFModel(
    "rays_airy", "the rays kernel convolved with the Airy pattern", {"lens": _wave_model("rays_airy")}, wave=True,
    variance=("pixel_box",), options=_WAVE_OPTIONS + ("n_radial", "n_angular"), kernel_size=_wave_kernel_size))
register_model(PSFModel(
    "real_rays", "exact real rays through the prescription, splatted", {"prescription": _real_rays_model},
    variance=("pixel_box", "splat_tent"), options=_REAL_OPTIONS))
register_model(PSFModel(
    "auto", "per lens and wavelength: rays or diffraction, from the Airy radius against the spot and the pixel",
    per_lens_choice=True))

def added_variance_px2(model: str, lens: Lens, pixel_pitch: float, *, supersample: int | None = None,
                       variance_floor: object | None = None, wavelength: object | None = None) -> float:
    """The variance (px², on μ20 and μ02) a model's kernel adds to the geometric spot, from the
    catalogue's :attr:`~svblur.psf.registry.PSFModel.variance` terms: ``"pixel_box"`` 1/12 (pixel
    integration), ``"splat_tent"`` h²/6 with h = 1/s (the ray splat's sub-pixel tent, s =
    ``supersample``, default 4), ``"airy_floor"`` the floor (0.42 λ N)²/p² (or ``variance_floor``/p²)
    plus ``PIXEL_INTEGRATION_FLOOR``. The largest over a lens batch."""
    entry = get_model(model)
    v = 0.0
    if "pixel_box" in entry.variance:
        v += PIXEL_BOX_VARIANCE
    if "splat_tent" in entry.variance:
        s = int(supersample or DEFAULT_RAY_SUPERSAMPLE)
        v += 1.0 / (6.0 * s * s)
    if "airy_floor" in entry.variance:
        if variance_floor is None:
            lam = DEFAULT_WAVELENGTH if wavelength is None else wavelength
            lam_t = as_float64("wavelength", lam, device=lens.device)
            floor = float(((AIRY_SIGMA_PER_LAMBDA_N * lam_t * lens.f_number) ** 2).detach().max())
        else:
            floor = float(variance_floor)  # type: ignore[arg-type]
        v += floor / pixel_pitch**2 + PIXEL_INTEGRATION_FLOOR
    return v


#: The PSF models :func:`psf_kernel` computes for a :class:`~svblur.optics.Lens` (the built-ins;
#: :func:`svblur.psf.registry.model_names` lists the registered ones for any optics).
MODELS: tuple[str, ...] = model_names("lens", per_lens_choice=False)
