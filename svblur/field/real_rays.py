"""What a PSF field of a real lens (a :class:`svblur.Prescription`) needs besides its kernels.

:class:`svblur.PSFField` is one class for every kind of optics (issue 17); for a prescription with a
real-lens model of the catalogue (``"real_rays"``, ``"diffraction"``) it reads this module: the real
distortion table and the per-channel spectra (its settings from real spots are
:func:`svblur.field.settings.suggest_real_ray_settings`, beside the one criterion).

``model="real_rays"``: node kernels are exact real-ray PSFs (:func:`svblur.psf.real_rays.real_ray_kernel`);
the distortion is the real chief ray's: a radial map q = D(s) of the paraxial sensor point s
(traced at 129 radii and inverted by monotone interpolation), applied by :meth:`warp` exactly as
the Seidel field applies its cubic map (flux kept: the irradiance is divided by the area ratio
det ∂D/∂s = (ρ_q/ρ_s)·dρ_q/dρ_s), and the kernels are rendered about the real chief ray
(``distortion="warp"``) or about the paraxial point (``"kernel"``). The lens is rotationally
symmetric, so the octant/quadrant symmetry of :class:`svblur.PSFField` applies unchanged.

``channels``: a :class:`svblur.psf.spectrum.SpectralResponse` (or ``"rgb"`` for
:func:`~svblur.psf.spectrum.rgb_response`) gives per-channel kernels ``[C, gy, gx, K, K]``, each the
response-weighted sum over its wavelengths, so lateral colour shows as channel-dependent
centroids (one warp, at the primary wavelength, for all channels) and axial colour as
channel-dependent blur.

Any other model runs on ``prescription.to_lens()`` (the paper's third-order model of the lens),
and the field measures, at a few real-ray probes along the diagonal, how well that model's
kernels correlate (the paper's Eq. 29) with the real-ray kernels; ``explain()`` reports it and a
correlation below :data:`WARN_CORRELATION` warns.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ..lenses.raytrace import chief_ray_table, trace_rays
from ..operator.heap import settle_heap
from ..psf.spectrum import SpectralResponse, rgb_response

__all__ = [
    "real_distortion_table", "resolve_channels", "corner_radius_px", "WARN_CORRELATION",
]

#: Below this Eq. 29 correlation against real rays a cheap model on a prescription warns.
WARN_CORRELATION = 0.9
_N_TABLE = 129


def corner_radius_px(image_size: tuple[int, int], axis: tuple[float, float]) -> float:
    H, W = image_size
    return max(math.hypot(r - axis[0], c - axis[1]) for r in (0, H - 1) for c in (0, W - 1))


def real_distortion_table(
    prescription: Any, radius_px: float, pixel_pitch: float, *, ray_aiming: str = "real", n: int = _N_TABLE,
) -> tuple[np.ndarray, np.ndarray]:
    """Paraxial sensor radius ρ_s (px) and the real chief ray's radius ρ_q (px), ``n`` samples on
    [0, 1.05·radius_px], along +y (the lens is rotationally symmetric), primary wavelength.

    Real aiming: chief rays through the stop centre from :func:`svblur.lenses.raytrace.chief_ray_table`
    (two passes, no iteration), interpolated onto the ρ_s samples; paraxial aiming: one trace.
    Raises ValueError if a chief ray is lost or ρ_q(ρ_s) is not increasing (the warp would fold)."""
    # the first real-ray work of a field build: raise glibc's heap thresholds now, as the operator does
    # on its first call, so that the build's temporaries are reused from the heap from the start instead
    # of mapped and faulted in afresh until the dynamic threshold has climbed past them (issue 21 item 3)
    settle_heap()
    rho = np.linspace(0.0, 1.05 * max(radius_px, 1.0), n)
    if ray_aiming == "real":
        with torch.no_grad():
            s_mm, q_mm, ok = chief_ray_table(prescription, float(rho[-1]) * pixel_pitch, n=2 * n)
        s_px, q_px = s_mm.numpy() / pixel_pitch, q_mm.numpy() / pixel_pitch
        good = ok.numpy()
        if not good.all() or not np.all(np.diff(s_px) > 0) or s_px[-1] < rho[-1]:
            # lost chief rays, a pupil that folds, or too short a table: aim each chief ray instead
            return _distortion_by_aiming(prescription, rho, pixel_pitch, ray_aiming)
        rq = np.interp(rho, s_px, q_px)
    else:
        return _distortion_by_aiming(prescription, rho, pixel_pitch, ray_aiming)
    if not np.all(np.diff(rq) > 0):
        raise ValueError("the real distortion folds the image (chief-ray height not increasing with field)")
    return rho, rq


def _distortion_by_aiming(prescription: Any, rho: np.ndarray, pixel_pitch: float, ray_aiming: str
                          ) -> tuple[np.ndarray, np.ndarray]:
    lam = torch.as_tensor([float(prescription.wavelength)], dtype=torch.float64)
    zero = torch.zeros(1, dtype=torch.float64)
    with torch.no_grad():
        tr = trace_rays(prescription, 0.0, torch.as_tensor(rho * pixel_pitch), plane="sensor", ray_aiming=ray_aiming,
                        pupil=(zero, zero), wavelengths=lam)
    if not bool(tr.chief_valid.all()):
        raise ValueError("the real chief ray is lost inside the image (vignetted or missed); cannot map distortion")
    rq = tr.chief_y[..., 0].numpy() / pixel_pitch
    if not np.all(np.diff(rq) > 0):
        raise ValueError("the real distortion folds the image (chief-ray height not increasing with field)")
    return rho, rq


def resolve_channels(channels: SpectralResponse | str | None) -> tuple[tuple[str, ...] | None, list[Any]]:
    """``channels=`` of a real-lens field: (channel names or None, one spectrum per channel or ``[None]``)."""
    if channels is None:
        return None, [None]
    if isinstance(channels, str):
        if channels.startswith("camera:"):  # a camera profile's spectral sensitivities (docs/sensor.md)
            from ..sensor.cameras import camera_response

            channels = camera_response(channels[len("camera:"):])
        elif channels != "rgb":
            raise ValueError(f"channels must be 'rgb', 'camera:NAME', a SpectralResponse or None, got {channels!r}")
        else:
            channels = rgb_response()
    if not isinstance(channels, SpectralResponse):
        raise TypeError(f"channels must be 'rgb', 'camera:NAME', a SpectralResponse or None, got "
                        f"{type(channels).__name__}")
    return channels.names, [(channels.wavelengths[c], channels.weights[c]) for c in range(channels.n_channels)]
