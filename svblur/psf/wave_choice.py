"""When the wave model is needed: the Airy radius against the geometric spot and the pixel,
and the sizes and identity test a field of wave kernels uses (``PSFField(model="auto")``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import Number, as_float64, check_finite, check_range, require_finite_float
from .._constants import AIRY_SIGMA_PER_LAMBDA_N, DEFAULT_WAVELENGTH
from ..optics.lens import Lens
from ..optics.moments import psf_moments
from .hopkins_pupil import _check_lens

__all__ = [
    "AIRY_CORE_SIGMA", "AIRY_PIXEL_RATIO", "AIRY_SPOT_RATIO", "AUTO_GEOMETRIC_MODEL", "DiffractionCriterion",
    "ModelChoice", "auto_model_choice", "choose_model", "diffraction_criterion", "diffraction_kernel_size",
    "wave_identity",
]

#: ``diffraction_criterion`` thresholds: diffraction is simulated where the Airy radius 1.22 λN is
#: at least this fraction of the geometric RMS spot radius ...
AIRY_SPOT_RATIO = 0.05
#: ... and at least this fraction of the pixel pitch. Measured (``scripts/accuracy_vs_time.py``,
#: docs/diffraction.md): above both, the geometric kernel misses the monochromatic wave kernel by
#: 10-35 % (relative L2); below the spot ratio (> 16 waves of defocus) or the pixel ratio (pixel
#: ≥ 4 λN) it comes within about 5-15 %.
AIRY_PIXEL_RATIO = 0.3


class DiffractionCriterion(NamedTuple):
    """When diffraction must be simulated (:func:`diffraction_criterion`), per lens and wavelength.

    airy_radius : 1.22 λN (mm), N = Z2/(2|M|R) the working F-number.
    rms_spot : the geometric RMS spot radius √(μ20 + μ02) (mm), smallest over the field points.
    airy_to_spot, airy_to_pixel : the two ratios the rule compares.
    use_diffraction : bool, ratios ≥ (AIRY_SPOT_RATIO, AIRY_PIXEL_RATIO).
    """

    airy_radius: Tensor
    rms_spot: Tensor
    airy_to_spot: Tensor
    airy_to_pixel: Tensor
    use_diffraction: Tensor

    def reason(self) -> str:
        def rng(t: Tensor) -> str:
            lo, hi = float(t.min()), float(t.max())
            return f"{lo:.3g}" if math.isclose(lo, hi, rel_tol=1e-9) else f"{lo:.3g}-{hi:.3g}"

        verdict = ("diffraction" if bool(self.use_diffraction.all()) else
                   "geometric" if not bool(self.use_diffraction.any()) else "mixed (per lens/wavelength)")
        return (f"{verdict}: Airy radius 1.22 lambda N = {rng(self.airy_radius * 1e3)} um is {rng(self.airy_to_spot)}x "
                f"the geometric RMS spot (rule >= {AIRY_SPOT_RATIO}) and {rng(self.airy_to_pixel)}x the pixel "
                f"(rule >= {AIRY_PIXEL_RATIO})")


def diffraction_criterion(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    wavelength: Number | Tensor = DEFAULT_WAVELENGTH,
    *,
    plane: str = "sensor",
    spot_ratio: float = AIRY_SPOT_RATIO,
    pixel_ratio: float = AIRY_PIXEL_RATIO,
) -> DiffractionCriterion:
    """Whether a lens needs the diffraction PSF: the Airy radius against the geometric spot and the pixel.

    Diffraction is simulated where the Airy radius 1.22 λN is at least ``spot_ratio`` times the
    geometric RMS spot radius (so the geometric PSF misses a significant part of the blur) and
    at least ``pixel_ratio`` times the pixel (so the pixel does not hide it), at the field point
    where the geometric spot is smallest (one model per lens and wavelength).

    Parameters
    ----------
    lens : Lens
        Batch shape ``[...]``.
    x, y : float or Tensor
        Probe field points; their trailing dimension ``[..., P]`` (if any) is reduced over.
    pixel_pitch : float
    wavelength : float or Tensor
        λ (mm), broadcasting with the lens batch.

    Returns
    -------
    DiffractionCriterion with tensors of shape ``broadcast(lens.batch_shape, λ)``.
    """
    lens = _check_lens(lens)
    dev = lens.device
    lam = check_range("wavelength", as_float64("wavelength", wavelength, device=dev), low=0.0, low_inclusive=False)
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch, device=dev), low=0.0, low_inclusive=False)
    xt = check_finite("x", as_float64("x", x, device=dev))
    yt = check_finite("y", as_float64("y", y, device=dev))
    spot_ratio = require_finite_float("spot_ratio", spot_ratio, nonnegative=True)
    pixel_ratio = require_finite_float("pixel_ratio", pixel_ratio, nonnegative=True)
    mom = psf_moments(Lens(**{k: v[..., None] for k, v in lens.fields().items()}),
                      xt.reshape(-1) if xt.ndim else xt[None], yt.reshape(-1) if yt.ndim else yt[None], plane=plane)
    rms = torch.sqrt((mom.mu20 + mom.mu02).clamp_min(0.0)).amin(-1)
    airy = 1.22 * lam * lens.f_number
    to_spot = torch.where(rms > 0, airy / rms.clamp_min(1e-300), torch.full_like(rms, math.inf))
    to_pix = (airy / p).expand(to_spot.shape) if to_spot.ndim >= airy.ndim else airy / p
    use = (to_spot >= spot_ratio) & (to_pix >= pixel_ratio)
    shape = torch.broadcast_shapes(airy.shape, rms.shape)
    return DiffractionCriterion(airy.expand(shape), rms.expand(shape), to_spot.expand(shape),
                                to_pix.expand(shape), use.expand(shape))




# ----------------------------------------------------------------------------- PSFField support
#: The geometric model ``PSFField(model="auto")`` uses where diffraction is not needed.
AUTO_GEOMETRIC_MODEL = "rays"
#: Airy radius (λN) that holds 97.5 % of the energy (1 − EE ≈ 2/(π² r/λN)), added to the
#: geometric kernel half-width when a field of wave kernels sizes K.
_AIRY_KERNEL_REACH = 8.0


class ModelChoice(NamedTuple):
    """What ``PSFField(model="auto")`` chose, per lens (and wavelength), and why.

    use_diffraction : bool ``lens.batch_shape`` (broadcast with λ).
    criterion : the :class:`DiffractionCriterion` over a 5×5 probe lattice of the image.
    model : ``"diffraction"``, the geometric model, or ``"mixed"`` (each lens its own).
    geometric_model : the geometric model used where diffraction is not needed.
    """

    use_diffraction: Tensor
    criterion: DiffractionCriterion
    model: str
    geometric_model: str

    def reason(self) -> str:
        return f"model auto -> {self.model} ({self.geometric_model} where geometric): {self.criterion.reason()}"


def choose_model(
    lens: Lens,
    image_size: tuple[int, int],
    pixel_pitch: float,
    axis: tuple[float, float],
    wavelength: Number | Tensor | None = None,
    *,
    geometric_model: str = AUTO_GEOMETRIC_MODEL,
) -> ModelChoice:
    """Geometric or diffraction per lens and wavelength for an image (:func:`diffraction_criterion`).

    The field points probed are a 5×5 lattice over the image (corners and centre included),
    as paraxial sensor points about ``axis`` (row, col in pixels).
    """
    lens = _check_lens(lens)
    H, W = image_size
    lam = DEFAULT_WAVELENGTH if wavelength is None else wavelength
    rows = torch.linspace(0, H - 1, 5, dtype=torch.float64) - axis[0]
    cols = torch.linspace(0, W - 1, 5, dtype=torch.float64) - axis[1]
    qy, qx = torch.meshgrid(rows, cols, indexing="ij")
    lam_cpu = lam.detach().cpu() if isinstance(lam, Tensor) else lam
    if isinstance(lam_cpu, Tensor) and lam_cpu.ndim > lens.ndim and all(d == 1 for d in lam_cpu.shape[lens.ndim:]):
        lam_cpu = lam_cpu.reshape(lam_cpu.shape[:lens.ndim])  # a field's per-lens λ, shaped [..., 1] for the nodes
    crit = diffraction_criterion(lens.detach().to("cpu"), (qx * pixel_pitch).reshape(-1),
                                 (qy * pixel_pitch).reshape(-1), pixel_pitch, lam_cpu)
    use = crit.use_diffraction
    model = "diffraction" if bool(use.all()) else geometric_model if not bool(use.any()) else "mixed"
    return ModelChoice(use, crit, model, geometric_model)


#: σ of the Gaussian fitted to the Airy core, in λN (Zhang, Zerubia & Olivo-Marin 2007), for the
#: identity test of wave kernels (the Airy pattern's own second moment diverges).
AIRY_CORE_SIGMA = AIRY_SIGMA_PER_LAMBDA_N


def auto_model_choice(
    lens: Lens,
    image_size: tuple[int, int],
    pixel_pitch: float,
    axis: tuple[float, float],
    wavelength: Number | Tensor | None = None,
    *,
    geometric_model: str = AUTO_GEOMETRIC_MODEL,
) -> ModelChoice | None:
    """:func:`choose_model`, or ``None`` (geometric everywhere) when no lens meets the pixel condition.

    The rule is the conjunction ``1.22 λN/p ≥ AIRY_PIXEL_RATIO`` and ``1.22 λN/rms ≥
    AIRY_SPOT_RATIO``; the first needs only the working F-number, so a batch that fails it
    everywhere skips the moments (the augmentation layers' hot path: about 2 ms per call saved).
    """
    lens = _check_lens(lens)
    lam = as_float64("wavelength", DEFAULT_WAVELENGTH if wavelength is None else wavelength)
    n_w = lens.f_number.detach().cpu()
    if not bool((1.22 * lam.cpu() * n_w[..., None] / pixel_pitch >= AIRY_PIXEL_RATIO).any()):
        return None
    return choose_model(lens, image_size, pixel_pitch, axis, wavelength, geometric_model=geometric_model)


def wave_identity(
    reach_px: Tensor, lens: Lens, pixel_pitch: float, wavelength: Number | Tensor | None, identity_radius: float
) -> Tensor:
    """Whether a wave kernel stays within ``identity_radius`` px: ``reach + 2·0.42 λN/p < radius``.

    ``reach_px`` (``lens.batch_shape``) is the geometric ``|centroid offset| + 2σ_max`` of
    :func:`svblur.field.suggest_field_settings`; the Airy core adds its Gaussian-equivalent σ
    (:data:`AIRY_CORE_SIGMA` λN), bounded above by the sum since √(σ² + σ_A²) ≤ σ + σ_A.
    """
    lam = as_float64("wavelength", DEFAULT_WAVELENGTH if wavelength is None else wavelength)
    sigma_px = AIRY_CORE_SIGMA * float(lam.max()) * lens.f_number.detach().cpu() / pixel_pitch
    return (reach_px.cpu() + 2.0 * sigma_px) < identity_radius


def diffraction_kernel_size(
    lens: Lens, pixel_pitch: float, wavelength: Number | Tensor | None, geometric_size: int, *, max_size: int = 255
) -> int:
    """K for wave kernels: the geometric K's half-width plus 8 λN/p (97.5 % of an Airy pattern), odd."""
    lam = as_float64("wavelength", DEFAULT_WAVELENGTH if wavelength is None else wavelength)
    lam_n = float((lam.cpu() * lens.f_number.detach().cpu()).max())
    half = geometric_size // 2 + math.ceil(_AIRY_KERNEL_REACH * lam_n / pixel_pitch)
    cap = max_size if max_size % 2 else max_size - 1
    return int(min(2 * half + 1, cap))

