"""Wave-optics PSFs: the pupil function of a lens, transformed straight onto the pixel grid.

The paper's model is geometric and "cannot present diffraction phenomenon" (its stated
limitation). This module computes the PSF a lens makes in scalar Fraunhofer/Fresnel optics
(Goodman, *Introduction to Fourier Optics*, §4–6; Born & Wolf §8.8, §9.1):

    I(o) ∝ | Σ_u A(u) exp(−i k W(u)) exp(−2πi (s/λ) u·o) |²,     k = 2π/λ,

with u the normalised exit-pupil point (|u| ≤ 1), A the pupil amplitude, W the optical path
difference (mm) on the reference sphere centred on the kernel's centre point, o the sensor
offset (mm) from that point and s the pupil's direction-cosine scale (s = M R/Z2 for a
:class:`~svblur.optics.Lens`: the exit-pupil radius |M| R seen from the sensor).

For a ``Lens`` (docs/model.md §2.2 and §2.4, the seed convention) the wavefront is the Hopkins
third-order one whose gradient *is* the model's ray map, plus defocus and the tilt that moves
the PSF to the kernel centre (derived in docs/diffraction.md)::

    W(u) = −B R⁴|u|⁴/4 + F R³|u|²(u·θ) − C R²(u·θ)² − D R²|θ|²|u|²/2 + E R|θ|²(u·θ)   (Seidel)
         + (M R)²|u|²/2 · (1/Z1 − 1/Z2)                                                 (W020)
         + M R u·(c − x_par)/Z2                                                          (tilt)

so W040 = −B R⁴/4, W131 = F R³ θ_max, W222 = −C R² θ_max², W220 = −D R² θ_max²/2,
W311 = E R θ_max³ (§2.4 inverted) and W020 = (M R)²(1/Z1 − 1/Z2)/2: positive when the sensor lies
beyond the focused plane (Z2 > Z1). Stationary phase of the integral gives back exactly the
ray map ``sensor = (Z2/Z1)x* + (1 − Z2/Z1)Mρ + (Z2/M)Δ(ρ, θ)`` of ``svblur.trace``, so the
diffraction PSF tends to the ``rays`` PSF as λ → 0, with the same orientation (no 180° flip).

Sampling (decided from the physics, reported in :class:`DiffractionInfo`):

* the transform lands directly on s×s Gauss–Legendre sub-samples of every pixel (a matrix DFT,
  two matrix products, :mod:`._czt`), integrated per pixel: s = ⌈2/Q⌉ + 2, Q = λN/p; the
  intensity is band-limited to 1/(λN), so the rule converges exponentially (measured: the
  pixel-integrated Airy pattern to ≤ 2e-4 of its peak at Q = 0.5–4);
* the pupil grid has n cells across the diameter with n ≥ 8|g|·r (g = s p/λ, r the farthest
  geometric ray from the kernel centre in pixels), which keeps the OPD change per sample below
  λ/4, and n ≥ 2|g|·(w/2 + max(w, r + 4Q)) for a window of w pixels, which puts the periodic
  copies of the PSF (period n/(2|g|) pixels) outside the kernel, and n ≥ 6|g|·w, which keeps the
  grey (anti-aliased) pupil edge from damping the far field by more than 9 % at the window's edge
  and 2 % halfway (the edge smoothed over one cell multiplies the intensity at o pixels by
  sinc²(π g o δu));
* the evaluated window is the kernel, or a smaller centred one when the PSF (geometric reach +
  20 λN, which holds 99 % of an Airy pattern's energy) is much smaller than the kernel;
* energy is normalised by Parseval (the pupil's total power Σ weight·amplitude²), so
  ``energy_outside`` is the true fraction of the PSF that falls outside the kernel; kernels are
  then normalised to sum 1 like every other svblur kernel.

The cheap alternatives: :func:`airy_kernel` (diffraction-limited only, ``model=
"diffraction_limited"``) and :func:`rays_airy_kernel` (geometric ⊛ diffraction-limited,
``model="rays_airy"``); :func:`diffraction_criterion` / :func:`choose_model` decide when the wave
model is needed (``PSFField(model="auto")``). Prescriptions: :mod:`svblur.psf.real_pupil`.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, overload

import torch
from torch import Tensor

from .._checks import (
    Number,
    _show,
    as_float64,
    check_choice,
    check_finite,
    check_positive_int,
    check_range,
    output_dtype,
)
from ..optics.lens import Lens
from ..optics.moments import psf_moments
from ..optics.trace import pupil_quadrature, ray_map
from ._czt import dft_matrix, matrix_dft, pupil_coordinates, subpixel_offsets
from .rays import ray_kernels
from .spectrum import SpectralResponse, rgb_response

__all__ = [
    "AIRY_CORE_SIGMA",
    "AIRY_PIXEL_RATIO",
    "AIRY_SPOT_RATIO",
    "WAVE_MODELS",
    "channel_diffraction_kernels",
    "AUTO_GEOMETRIC_MODEL",
    "ModelChoice",
    "choose_model",
    "auto_model_choice",
    "wave_identity",
    "diffraction_kernel_size",
    "wave_kernel",
    "MAX_DIFFRACTION_SUPERSAMPLE",
    "MAX_PUPIL_SAMPLES",
    "MIN_PUPIL_SAMPLES",
    "DiffractionCriterion",
    "DiffractionInfo",
    "DiffractionSamplingWarning",
    "Pupil",
    "airy_kernel",
    "diffraction_criterion",
    "diffraction_kernel",
    "diffraction_limited_otf",
    "lens_pupil",
    "lens_wavefront",
    "pupil_intensity",
    "pupil_kernel",
    "rays_airy_kernel",
]

#: Fewest pupil cells across the diameter (the disk's edge is grey-scale anti-aliased).
MIN_PUPIL_SAMPLES = 64
#: Most pupil cells across the diameter chosen automatically (a larger request warns).
MAX_PUPIL_SAMPLES = 1024
#: Most sub-samples per pixel side chosen automatically.
MAX_DIFFRACTION_SUPERSAMPLE = 32
#: Window reach beyond the geometric spot, in λN: an Airy pattern holds 1 − 2/(π²·20) ≈ 99 % of
#: its energy within 20 λN (1 − J0² − J1² ≈ 1 − 2/(πv) for large v = πr/(λN)).
_TAIL_REACH = 20.0
#: Reach (λN) of the PSF's main lobe and first rings used for the period condition.
_LOBE_REACH = 4.0
#: Bytes of complex work memory per chunk of kernels.
_CHUNK_BYTES = 256 << 20

#: ``diffraction_criterion`` thresholds: diffraction is simulated where the Airy radius 1.22 λN is
#: at least this fraction of the geometric RMS spot radius ...
AIRY_SPOT_RATIO = 0.05
#: ... and at least this fraction of the pixel pitch. Measured (``scripts/accuracy_vs_time.py``,
#: docs/diffraction.md): above both, the geometric kernel misses the monochromatic wave kernel by
#: 10-35 % (relative L2); below the spot ratio (> 16 waves of defocus) or the pixel ratio (pixel
#: ≥ 4 λN) it comes within about 5-15 %.
AIRY_PIXEL_RATIO = 0.3


class DiffractionSamplingWarning(UserWarning):
    """The requested or capped sampling does not meet the rules (the PSF may be aliased)."""


class Pupil(NamedTuple):
    """A sampled exit pupil on the normalised grid ``u`` (|u| ≤ 1 inside the pupil).

    weight : ``[..., n, n]`` float64 quadrature weight of each cell: the fraction of the cell inside
        the pupil (rows follow u_y, columns u_x); Σ weight·amplitude² is the pupil's power.
    amplitude : ``[..., n, n]`` float64 transmission of the pupil (vignetting), 1 for a clear pupil.
    opd : ``[..., n, n]`` float64 optical path difference W (mm), tilt to the kernel centre included.
    u : ``[n]`` cell centres on [−1, 1].
    scale : ``[...]`` direction-cosine scale s (signed): the far-field frequency is s/λ per unit u.
    reach : ``[...]`` farthest geometric ray from the kernel centre (mm), for the sampling plan.
    """

    weight: Tensor
    amplitude: Tensor
    opd: Tensor
    u: Tensor
    scale: Tensor
    reach: Tensor


@dataclass
class DiffractionInfo:
    """What :func:`diffraction_kernel` computed and how it was sampled.

    Per-kernel tensors have the kernels' batch shape; per-wavelength ones a trailing ``[L]``.
    """

    model: str
    wavelength: Tensor          # [..., L] mm
    f_number: Tensor            # [...] working N = 1/(2|s|)
    Q: Tensor                   # [..., L] λN/p (2 = Nyquist-sampled intensity)
    pupil_samples: int          # n cells across the pupil diameter
    supersample: int            # s sub-samples per pixel side
    window: int                 # side of the evaluated window (≤ K), centred in the kernel
    period_px: Tensor           # [..., L] period of the transform's copies, px
    opd_step_waves: Tensor      # [..., L] largest OPD change between neighbouring pupil samples (waves)
    energy_outside: Tensor      # [...] fraction of the PSF energy outside the kernel
    aliased: Tensor             # [...] bool: a sampling rule was not met
    notes: list[str] = field(default_factory=list)
    #: fraction of the (spectrally weighted) light the lens drops: vignetting, TIR (0 for a Lens)
    lost: Tensor = field(default_factory=lambda: torch.zeros((), dtype=torch.float64))

    def explain(self) -> str:
        """A readable summary: Q, pupil samples, largest OPD step, energy outside, warnings."""
        def rng(t: Tensor, fmt: str = ".3g") -> str:
            t = t.detach().double()
            lo, hi = float(t.min()), float(t.max())
            return f"{lo:{fmt}}" if math.isclose(lo, hi, rel_tol=1e-9) else f"{lo:{fmt}}-{hi:{fmt}}"

        lam_nm = self.wavelength.detach() * 1e6
        lines = [
            (f"{self.model}: wavelength {rng(lam_nm, '.4g')} nm, working F/{rng(self.f_number)}, "
             f"Q = lambda N / p = {rng(self.Q)}"),
            (f"pupil {self.pupil_samples} samples across (largest OPD step {rng(self.opd_step_waves)} waves; "
             "rule < 0.25)"),
            (f"output {self.supersample}x{self.supersample} Gauss-Legendre sub-samples per pixel on a "
             f"{self.window}x{self.window} window; copies every {rng(self.period_px)} px"),
            f"energy outside the kernel {rng(self.energy_outside)}",
        ]
        n_alias = int(self.aliased.sum())
        if n_alias:
            lines.append(f"ALIASED: {n_alias} of {self.aliased.numel()} kernels do not meet the sampling rules")
        lines += self.notes
        return "\n".join(lines)


# ----------------------------------------------------------------------------- inputs
def _check_lens(lens: object) -> Lens:
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    return lens


def _wavelengths(
    wavelength: Number | Tensor, weights: Number | Tensor | None, device: torch.device
) -> tuple[Tensor, Tensor]:
    """(λ ``[..., L]``, normalised weights ``[..., L]``); a monochromatic λ gets L = 1."""
    lam = check_range("wavelength", as_float64("wavelength", wavelength, device=device), low=0.0, low_inclusive=False)
    if weights is None:
        return lam[..., None], torch.ones_like(lam)[..., None]
    if lam.ndim == 0:
        raise ValueError("wavelength_weights needs wavelength as a tensor whose last dimension is the spectrum")
    w = check_range("wavelength_weights", as_float64("wavelength_weights", weights, device=device), low=0.0)
    try:
        shape = torch.broadcast_shapes(lam.shape, w.shape)
    except RuntimeError as err:
        raise ValueError(
            f"wavelength {tuple(lam.shape)} and wavelength_weights {tuple(w.shape)} must broadcast"
        ) from err
    lam, w = lam.expand(shape), w.expand(shape)
    tot = w.sum(-1, keepdim=True)
    if bool((tot <= 0).any()):
        raise ValueError(f"wavelength_weights must have a positive sum, got {_show(tot)}")
    return lam, w / tot


# ----------------------------------------------------------------------------- pupil of a Lens
def _disk_amplitude(u: Tensor) -> Tensor:
    """Grey-edge disk: the fraction of each cell inside |u| ≤ 1 (signed-distance ramp, one cell wide)."""
    du = 2.0 / u.numel()
    r = torch.sqrt(u[None, :] ** 2 + u[:, None] ** 2)
    return ((1.0 - r) / du + 0.5).clamp(0.0, 1.0)


def _slope_and_paraxial(lens: Lens, xt: Tensor, yt: Tensor, plane: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """θ = M x*/Z1 and the paraxial sensor point, as in :func:`svblur.trace.ray_map`."""
    M = lens.pupil_magnification
    if plane == "focused":
        return M * xt / lens.z1, M * yt / lens.z1, lens.ratio * xt, lens.ratio * yt
    return M * xt / lens.z2, M * yt / lens.z2, xt, yt


def lens_wavefront(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    ux: Tensor,
    uy: Tensor,
    *,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
) -> Tensor:
    """The wavefront W (mm) of a :class:`Lens` at normalised exit-pupil points ``(ux, uy)``.

    ``W(u) = W_Seidel(Ru, θ) + (MR)²|u|²(1/Z1 − 1/Z2)/2 + MR u·(c − x_par)/Z2`` with
    ``W_Seidel(ρ, θ) = −B|ρ|⁴/4 + F|ρ|²(ρ·θ) − C(ρ·θ)² − D|θ|²|ρ|²/2 + E|θ|²(ρ·θ)`` (whose
    −∇_ρ is the Born & Wolf ray error Δ, docs/model.md §2.1–2.2), θ = M x*/Z1, x_par the
    paraxial sensor point and c the kernel centre (default x_par). Its ray error
    ``−∇_u W / (MR/Z2)`` is the model's ray map minus c (docs/diffraction.md).

    Shapes: the field batch ``broadcast(lens.batch_shape, x, y, center)`` plus the trailing
    dimensions of ``ux``/``uy`` (which broadcast with each other). Differentiable in all inputs.
    """
    lens = _check_lens(lens)
    check_choice("plane", plane, ("focused", "sensor"))
    dev = lens.device
    xt = check_finite("x", as_float64("x", x, device=dev))
    yt = check_finite("y", as_float64("y", y, device=dev))
    thx, thy, parx, pary = _slope_and_paraxial(lens, xt, yt, plane)
    if center is None:
        cx, cy = parx, pary
    else:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = check_finite("center[0]", as_float64("center[0]", center[0], device=dev))
        cy = check_finite("center[1]", as_float64("center[1]", center[1], device=dev))
    nd = torch.broadcast_shapes(ux.shape, uy.shape)
    ux, uy = ux.to(torch.float64).expand(nd), uy.to(torch.float64).expand(nd)
    # W = Σ_k c_k(field) b_k(u): nine pupil monomials, so the batch costs one matrix product
    uu = ux * ux + uy * uy
    basis = torch.stack((uu * uu, uu, uu * ux, uu * uy, ux * ux, ux * uy, uy * uy, ux, uy), -1)  # nd + (9,)
    f = lens.fields()
    R, M, Z2 = f["aperture_radius"], f["pupil_magnification"], f["z2"]
    tt = thx * thx + thy * thy
    R2, R3 = R * R, R * R * R
    tilt = M * R / Z2
    dcx, dcy = cx - parx, cy - pary
    coef = [
        -f["B"] * R2 * R2 / 4,                                                  # |u|⁴
        -f["D"] * R2 * tt / 2 + (M * R) ** 2 / 2 * (1.0 / f["z1"] - 1.0 / Z2),  # |u|²: W220 and W020
        f["F"] * R3 * thx, f["F"] * R3 * thy,                                   # |u|²(u·θ): W131
        -f["C"] * R2 * thx * thx, -2 * f["C"] * R2 * thx * thy, -f["C"] * R2 * thy * thy,  # (u·θ)²: W222
        f["E"] * R * tt * thx + tilt * dcx, f["E"] * R * tt * thy + tilt * dcy,  # u: W311 and the tilt
    ]
    shape = torch.broadcast_shapes(*(c.shape for c in coef))
    c = torch.stack([t.expand(shape) for t in coef], -1)  # shape + (9,)
    flat = basis.reshape(-1, 9)
    return (c.reshape(-1, 9) @ flat.T).reshape(shape + nd)


def lens_pupil(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pupil_samples: int,
    *,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
) -> Pupil:
    """The sampled exit pupil of a :class:`Lens` at field points: grey disk and :func:`lens_wavefront`.

    Returns a :class:`Pupil` of batch shape ``broadcast(lens.batch_shape, x, y, center)`` on an
    n×n grid of cell centres (n = ``pupil_samples``), with the farthest geometric ray as ``reach``.
    """
    lens = _check_lens(lens)
    n = check_positive_int("pupil_samples", pupil_samples, minimum=2)
    u = pupil_coordinates(n, device=lens.device)
    w = lens_wavefront(lens, x, y, u[None, :], u[:, None], center=center, plane=plane)
    batch = w.shape[:-2]
    dev = lens.device
    xt = as_float64("x", x, device=dev)
    yt = as_float64("y", y, device=dev)
    if center is None:
        _, _, cx, cy = _slope_and_paraxial(lens, xt, yt, plane)
    else:
        cx, cy = as_float64("center[0]", center[0], device=dev), as_float64("center[1]", center[1], device=dev)
    cover = _disk_amplitude(u).expand(batch + (n, n))
    scale = (lens.pupil_magnification * lens.aperture_radius / lens.z2).expand(batch)
    reach = _ray_reach(lens, xt, yt, plane, cx, cy, batch)
    return Pupil(cover, torch.ones((), dtype=torch.float64, device=dev).expand(cover.shape), w, u, scale, reach)


def _ray_reach(lens: Lens, xt: Tensor, yt: Tensor, plane: str, cx: Tensor, cy: Tensor, batch: torch.Size) -> Tensor:
    """Farthest traced ray from the kernel centre (mm), over an interior quadrature and the rim."""
    with torch.no_grad():
        R = lens.aperture_radius.detach().expand(batch)
        px, py, _ = pupil_quadrature(R, 6, 24)
        phi = torch.arange(48, dtype=torch.float64, device=R.device) * (2 * math.pi / 48)
        px = torch.cat((px, R[..., None] * torch.cos(phi)), -1)
        py = torch.cat((py, R[..., None] * torch.sin(phi)), -1)
        sx, sy = ray_map(lens.detach(), xt.detach(), yt.detach(), px, py, plane=plane)
        d = torch.sqrt((sx - cx.detach()[..., None]) ** 2 + (sy - cy.detach()[..., None]) ** 2)
        return d.amax(-1).expand(batch)


# ----------------------------------------------------------------------------- the transform
@dataclass
class _Plan:
    n: int
    s: int
    window: int
    notes: list[str]
    aliased: Tensor  # [B, L]


def _plan(g_abs: Tensor, reach_px: Tensor, size: int, pupil_samples: int | None, supersample: int | None,
          max_pupil_samples: int, max_supersample: int) -> _Plan:
    """Pupil samples n, sub-samples s and window w from the physics (module docstring).

    ``g_abs`` ``[B, L]``: |s| p/λ, the frequency scale per unit u in cycles per pixel
    (Q = 1/(2|g|)); ``reach_px`` ``[B, 1]``: the farthest geometric ray from the kernel centre (px).
    """
    q = 0.5 / g_abs
    notes: list[str] = []
    half = size // 2
    hw_need = torch.ceil(reach_px + _TAIL_REACH * q + 0.5)
    hw = int(min(half, float(hw_need.max())))
    w = 2 * hw + 1
    a = reach_px + _LOBE_REACH * q
    n_opd = 8.0 * g_abs * reach_px * 1.1
    n_period = 2.0 * g_abs * (w / 2 + torch.clamp(a, min=float(w)))
    # The grey pupil edge is the hard edge smoothed over one cell δu: it damps the far field at
    # o px by sinc²(π g o δu); n = 6|g|w keeps that ≥ 0.91 at the window's edge, ≥ 0.98 halfway.
    n_edge = 6.0 * g_abs * w
    n_need = torch.maximum(torch.maximum(n_opd, n_period), n_edge)
    s_need = torch.ceil(2.0 / q) + 2.0
    if pupil_samples is None:
        n_req = max(MIN_PUPIL_SAMPLES, math.ceil(float(n_need.max()) / 8.0) * 8)
        n = min(n_req, max_pupil_samples)
        if n < n_req:
            notes.append(f"pupil samples capped at {n} (the rules ask for {n_req}): raise max_pupil_samples, or use "
                         "a geometric model for this aberration")
    else:
        n = check_positive_int("pupil_samples", pupil_samples, minimum=2)
    if supersample is None:
        s_req = max(1, int(s_need.max()))
        s = min(s_req, max_supersample)
        if s < s_req:
            notes.append(f"sub-samples per pixel capped at {s} (Q asks for {s_req}): the pixel is much larger than the "
                         "PSF, so the pixel integral of its core is coarse")
    else:
        s = check_positive_int("supersample", supersample)
    aliased = (n_need > n) | (s_need > s)
    return _Plan(n, s, w, notes, aliased)


def _opd_step(amplitude: Tensor, opd: Tensor, dtype: torch.dtype = torch.float64) -> Tensor:
    """Largest |ΔW| (mm) between horizontally or vertically neighbouring samples inside the pupil.

    Computed in ``dtype`` (the transform's: float32 resolves a step to 1e-7 of the OPD's range, far
    below the λ/4 rule), in place, with one mask for the batch when the pupils share it.
    """
    with torch.no_grad():
        if amplitude.ndim > 2 and all(st == 0 for st in amplitude.stride()[:-2]):
            amplitude = amplitude[(0,) * (amplitude.ndim - 2)]  # one mask for the whole batch
        inside = amplitude > 0
        w = opd.detach().to(dtype)
        dx = (w[..., :, 1:] - w[..., :, :-1]).abs_().mul_((inside[..., :, 1:] & inside[..., :, :-1]).to(dtype))
        dy = (w[..., 1:, :] - w[..., :-1, :]).abs_().mul_((inside[..., 1:, :] & inside[..., :-1, :]).to(dtype))
        return torch.maximum(dx.flatten(-2).amax(-1), dy.flatten(-2).amax(-1)).to(torch.float64)


def _is_clear(amplitude: Tensor) -> bool:
    """A clear pupil (an expanded scalar 1): the cell weights alone say where the pupil is."""
    return amplitude.numel() > 0 and all(st == 0 for st in amplitude.stride()) and bool(amplitude.reshape(-1)[0] == 1)


def pupil_kernel(
    pupil: Pupil,
    wavelength: Tensor,
    weights: Tensor,
    pixel_pitch: Tensor,
    size: int,
    *,
    dtype: torch.dtype = torch.float64,
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    resample: Callable[[int], Pupil] | None = None,
    model: str = "diffraction",
) -> tuple[Tensor, DiffractionInfo]:
    """Pixel-integrated, spectrally weighted PSF kernels of sampled pupils (the engine).

    Parameters
    ----------
    pupil : Pupil
        Batch ``[...]`` of sampled pupils. Its grid must already have the plan's size when
        ``resample`` is None; otherwise ``resample(n)`` is called to build the pupil at n samples.
    wavelength, weights : Tensor ``[..., L]``
        Wavelengths (mm) and normalised spectral weights (sum 1 over L).
    pixel_pitch : Tensor broadcastable to ``[...]`` (mm).
    size : int
        Kernel side K.

    Returns
    -------
    (kernels ``[..., K, K]`` summing to 1, DiffractionInfo)

    Notes
    -----
    Per wavelength, with g = s p/λ (cycles per pixel per unit u), δu = 2/n and sub-sample
    offsets o (px), ``U = A P Aᵀ`` with ``A[a, i] = exp(−2πi g u_i o_a)``,
    ``P = weight·amplitude·exp(−2πi W(u)/λ)``; the pixel value is the Gauss–Legendre mean of |U|²
    over its s×s sub-samples and, by Parseval over one period L = 1/(|g| δu) px, the fraction of
    the PSF energy in the pixel is ``mean|U|² / (L² Σ weight·amplitude²)``. Kernels are
    Σ_λ weight_λ·fraction_λ, then normalised to sum 1 (``energy_outside`` keeps the difference).

    Raises
    ------
    ValueError
        The pupil's grid does not match the plan and no ``resample`` is given.
    """
    batch = pupil.scale.shape
    dev = pupil.scale.device
    lam = wavelength.expand(batch + wavelength.shape[-1:])
    wts = weights.expand(lam.shape)
    p = pixel_pitch.expand(batch)
    g = (pupil.scale.detach()[..., None] * p.detach()[..., None] / lam.detach())  # [..., L]
    g_abs = g.abs().reshape(-1, lam.shape[-1])
    reach_px = (pupil.reach / p.detach()).reshape(-1, 1)
    plan = _plan(g_abs, reach_px, size, pupil_samples, supersample, max_pupil_samples, max_supersample)
    if pupil.u.numel() != plan.n:
        if resample is None:
            raise ValueError(f"pupil has {pupil.u.numel()} samples but the sampling plan needs {plan.n}")
        pupil = resample(plan.n)
    n, s, w = plan.n, plan.s, plan.window
    cdtype = torch.complex64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else torch.complex128
    rdtype = torch.float32 if cdtype == torch.complex64 else torch.float64

    # Frequency scale with gradients (it carries the lens through s and p), per kernel and λ.
    g_grad = pupil.scale[..., None] * p[..., None] / lam
    flat_g = g_grad.reshape(-1, lam.shape[-1])
    shared = bool((flat_g.detach() == flat_g.detach()[:1]).all())
    offsets, sub_w = subpixel_offsets(w, s, device=dev)
    sub_w2 = (sub_w[:, None] * sub_w[None, :]).to(rdtype)
    wgt = pupil.weight.expand(pupil.opd.shape).reshape((-1, n, n))
    amp = pupil.amplitude.expand(pupil.opd.shape).reshape((-1, n, n))
    opd = pupil.opd.reshape((-1, n, n))
    lam_f = lam.reshape(-1, lam.shape[-1])
    nb, nl = lam_f.shape
    wavenumber = ((-2.0 * math.pi) / lam_f).to(rdtype)
    # |P| = cell weight × amplitude, in the transform's dtype; one [n, n] mask when all pupils share it
    shared_mag = _is_clear(pupil.amplitude) and all(st == 0 for st in pupil.weight.stride()[:-2])
    mag = (pupil.weight.reshape((-1, n, n))[:1] if shared_mag else wgt * amp).to(rdtype)[:, None]
    m = w * s
    per = max(1, _CHUNK_BYTES // (16 * nl * (2 * n * n + 2 * m * n + m * m)))
    out = []
    for i in range(0, nb, per):
        sl = slice(i, i + per)
        # the phase in the transform's precision (float32: |error| ≈ 6e-8·|phase|, 6e-5 rad at 1000 rad)
        phase = opd[sl, None].to(rdtype) * wavenumber[sl, :, None, None]  # [b, L, n, n]
        P = torch.polar(mag if mag.shape[0] == 1 else mag[sl], phase)
        A = dft_matrix(pupil.u, offsets, flat_g[:1] if shared else flat_g[sl], cdtype)  # [b|1, L, m, n]
        U = matrix_dft(P, A)  # [b, L, m, m]
        inten = ((U.real ** 2 + U.imag ** 2).reshape(-1, nl, w, s, w, s) * sub_w2[:, None, :]).sum(dim=(3, 5))
        # Σ weight·|amplitude|²: the power of the continuous pupil by the same cell quadrature
        # (not Σ|P|², which under-weights the grey edge cells by δu/3 and biases the peak).
        power = (wgt[sl] * amp[sl] ** 2).sum(dim=(-2, -1))[:, None]
        period = 1.0 / (flat_g[sl].abs() * (2.0 / n))  # px
        frac = inten / (period ** 2 * power).to(rdtype)[..., None, None]
        out.append((frac * wts.reshape(-1, nl)[sl, :, None, None].to(rdtype)).sum(1))
    kern = torch.cat(out, 0)
    energy = kern.sum(dim=(-2, -1))
    kern = kern / energy[:, None, None]
    if w < size:
        pad = (size - w) // 2
        kern = torch.nn.functional.pad(kern, (pad, pad, pad, pad))
    kern = kern.reshape(batch + (size, size))
    opd_step = _opd_step(pupil.weight if _is_clear(pupil.amplitude) else pupil.weight * pupil.amplitude,
                         pupil.opd, rdtype)[..., None] / lam.detach()
    aliased = plan.aliased.reshape(batch + (nl,)).any(-1) | (opd_step > 0.25).any(-1)
    info = DiffractionInfo(
        model=model,
        wavelength=lam.detach(),
        f_number=(0.5 / pupil.scale.detach().abs()),
        Q=(0.5 / g.abs()).detach(),
        pupil_samples=n,
        supersample=s,
        window=w,
        period_px=(1.0 / (g.abs() * (2.0 / n))).detach(),
        opd_step_waves=opd_step,
        energy_outside=(1.0 - energy.detach().double()).clamp_min(0.0).reshape(batch),
        aliased=aliased,
        notes=list(plan.notes),
    )
    if bool(aliased.any()):
        warnings.warn(
            f"{model} PSF: {int(aliased.sum())} of {aliased.numel()} kernels are aliased (largest OPD step "
            f"{float(opd_step.max()):.3g} waves per pupil sample, rule < 0.25; {n} pupil samples, {s} sub-samples "
            f"per pixel). " + " ".join(plan.notes),
            DiffractionSamplingWarning, stacklevel=3,
        )
    return kern, info


def pupil_intensity(pupil: Pupil, wavelength: Number | Tensor, ox: Tensor, oy: Tensor) -> Tensor:
    """Point values of the PSF at sensor offsets ``(ox, oy)`` (mm), in Strehl units.

    ``I(o) = |Σ P e^{−2πi (s/λ) u·o}|² / (Σ A)²``: 1 at the peak of an aberration-free pupil.
    ``ox, oy`` ``[..., m]`` broadcast against the pupil batch; a monochromatic ``wavelength``
    (mm) broadcasting with the batch. Used by the closed-form tests (Airy, Maréchal, W020).
    """
    dev = pupil.scale.device
    lam = check_range("wavelength", as_float64("wavelength", wavelength, device=dev), low=0.0, low_inclusive=False)
    P = torch.polar(pupil.weight * pupil.amplitude, (-2.0 * math.pi) * pupil.opd / lam[..., None, None])
    f = (pupil.scale / lam)[..., None]
    u = pupil.u
    # e^{-2πi f (u_x o_x + u_y o_y)} summed over the grid: Σ_j e^{..u_j o_y} Σ_i P[j, i] e^{..u_i o_x}
    phx = (-2.0 * math.pi) * (f * ox)[..., None] * u  # [..., m, n]
    phy = (-2.0 * math.pi) * (f * oy)[..., None] * u
    ex, ey = torch.polar(torch.ones_like(phx), phx), torch.polar(torch.ones_like(phy), phy)
    row = torch.matmul(P, ex.transpose(-1, -2))  # [..., n(y), m]
    val = (ey * row.transpose(-1, -2)).sum(-1)  # [..., m]
    norm = pupil.weight.expand(pupil.opd.shape).sum(dim=(-2, -1))[..., None]
    return (val.real ** 2 + val.imag ** 2) / norm ** 2


# ----------------------------------------------------------------------------- public kernels
_Center = tuple[Number | Tensor, Number | Tensor] | None


def _prepare(
    lens: Lens, x: Number | Tensor, y: Number | Tensor, pixel_pitch: Number | Tensor, center: _Center, plane: str
) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor] | None, torch.Size]:
    dev = lens.device
    xt = check_finite("x", as_float64("x", x, device=dev))
    yt = check_finite("y", as_float64("y", y, device=dev))
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch, device=dev), low=0.0, low_inclusive=False)
    c = None
    if center is not None:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        c = (check_finite("center[0]", as_float64("center[0]", center[0], device=dev)),
             check_finite("center[1]", as_float64("center[1]", center[1], device=dev)))
    shapes = [lens.batch_shape, xt.shape, yt.shape, p.shape] + ([] if c is None else [c[0].shape, c[1].shape])
    try:
        batch = torch.broadcast_shapes(*shapes)
    except RuntimeError as err:
        raise ValueError(f"lens batch {tuple(lens.batch_shape)}, x, y, pixel_pitch and center must broadcast, "
                         f"got shapes {[tuple(s) for s in shapes]}") from err
    return xt, yt, p, c, batch


@overload
def diffraction_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = 550e-6,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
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
    wavelength: Number | Tensor = 550e-6,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
    return_info: Literal[True],
) -> tuple[Tensor, DiffractionInfo]: ...


def diffraction_kernel(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    *,
    wavelength: Number | Tensor = 550e-6,
    wavelength_weights: Number | Tensor | None = None,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_PUPIL_SAMPLES,
    max_supersample: int = MAX_DIFFRACTION_SUPERSAMPLE,
    dtype: torch.dtype | None = None,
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

    def build(n: int) -> Pupil:
        return lens_pupil(lens, xt, yt, n, center=cc, plane=plane)

    probe = lens_pupil(lens, xt, yt, 2, center=cc, plane=plane)
    kern, info = pupil_kernel(
        probe, lam.expand(batch + lam.shape[-1:]), wts.expand(batch + lam.shape[-1:]), p, size, dtype=out_dtype,
        pupil_samples=pupil_samples, supersample=supersample, max_pupil_samples=max_pupil_samples,
        max_supersample=max_supersample, resample=build,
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
    wavelength: Number | Tensor = 550e-6,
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
    wavelength: Number | Tensor = 550e-6,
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
    wavelength: Number | Tensor = 550e-6,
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
        u = pupil_coordinates(n, device=lens.device)
        opd = scale[..., None, None] * (u[None, :] * dx[..., None, None] + u[:, None] * dy[..., None, None])
        cover = _disk_amplitude(u).expand(batch + (n, n))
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
    wavelength: Number | Tensor = 550e-6,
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
    wavelength: Number | Tensor = 550e-6,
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


#: The wave-optics models of ``psf_kernel``: the full pupil integral and the two cheap alternatives.
WAVE_MODELS: tuple[str, ...] = ("diffraction", "diffraction_limited", "rays_airy")


def wave_kernel(
    model: str,
    lens: Lens,
    x: Tensor,
    y: Tensor,
    pixel_pitch: Tensor,
    size: int,
    *,
    center: tuple[Tensor, Tensor] | None,
    plane: str,
    wavelength: Number | Tensor | None,
    wavelength_weights: Number | Tensor | None = None,
    dtype: torch.dtype | None = None,
    supersample: int | None = None,
    pupil_samples: int | None = None,
    n_radial: int | None = None,
    n_angular: int | None = None,
) -> tuple[Tensor, DiffractionInfo | None]:
    """The ``psf_kernel`` branch of the wave models (``WAVE_MODELS``); λ defaults to 550 nm.

    ``"diffraction"``: :func:`diffraction_kernel`; ``"diffraction_limited"``: :func:`airy_kernel`;
    ``"rays_airy"``: :func:`rays_airy_kernel` (no info: returns None for it).
    """
    check_choice("model", model, WAVE_MODELS)
    lam = 550e-6 if wavelength is None else wavelength
    if model == "diffraction":
        return diffraction_kernel(lens, x, y, pixel_pitch, size, wavelength=lam, wavelength_weights=wavelength_weights,
                                  center=center, plane=plane, dtype=dtype, pupil_samples=pupil_samples,
                                  supersample=supersample, return_info=True)
    if model == "diffraction_limited":
        return airy_kernel(lens, x, y, pixel_pitch, size, wavelength=lam, wavelength_weights=wavelength_weights,
                           center=center, plane=plane, dtype=dtype, return_info=True)
    k = rays_airy_kernel(lens, x, y, pixel_pitch, size, wavelength=lam, wavelength_weights=wavelength_weights,
                         center=center, plane=plane, dtype=dtype, supersample=supersample, n_radial=n_radial,
                         n_angular=n_angular)
    return k, None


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
    lam = 550e-6 if wavelength is None else wavelength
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
AIRY_CORE_SIGMA = 0.42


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
    lam = as_float64("wavelength", 550e-6 if wavelength is None else wavelength)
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
    lam = as_float64("wavelength", 550e-6 if wavelength is None else wavelength)
    sigma_px = AIRY_CORE_SIGMA * float(lam.max()) * lens.f_number.detach().cpu() / pixel_pitch
    return (reach_px.cpu() + 2.0 * sigma_px) < identity_radius


def diffraction_kernel_size(
    lens: Lens, pixel_pitch: float, wavelength: Number | Tensor | None, geometric_size: int, *, max_size: int = 255
) -> int:
    """K for wave kernels: the geometric K's half-width plus 8 λN/p (97.5 % of an Airy pattern), odd."""
    lam = as_float64("wavelength", 550e-6 if wavelength is None else wavelength)
    lam_n = float((lam.cpu() * lens.f_number.detach().cpu()).max())
    half = geometric_size // 2 + math.ceil(_AIRY_KERNEL_REACH * lam_n / pixel_pitch)
    cap = max_size if max_size % 2 else max_size - 1
    return int(min(2 * half + 1, cap))


def channel_diffraction_kernels(
    lens: object,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    response: SpectralResponse | None = None,
    *,
    plane: str = "focused",
    pupil_samples: int | None = None,
    supersample: int | None = None,
    dtype: torch.dtype | None = None,
    ray_aiming: str = "real",
) -> Tensor:
    """Per-channel wave-optics kernels ``[C, *batch, K, K]`` from a sensor's spectral response.

    Channel c is ``h_c = Σ_λ w_{c,λ} h_λ`` (incoherent light; :mod:`svblur.psf.spectrum`), each
    monochromatic PSF at its energy, so longer wavelengths give wider Airy cores. ``response``
    defaults to :func:`svblur.psf.spectrum.rgb_response` (5 nodes per channel). A
    :class:`Lens` runs all channels and wavelengths in one batched transform
    (:func:`diffraction_kernel`); a prescription runs its real pupil per channel
    (:func:`svblur.psf.real_pupil.prescription_diffraction_kernel`, with ``ray_aiming``).

    Raises
    ------
    TypeError
        ``response`` is not a SpectralResponse; as the kernel functions otherwise.
    """
    resp = rgb_response(5) if response is None else response
    if not isinstance(resp, SpectralResponse):
        raise TypeError(f"response must be a SpectralResponse, got {type(resp).__name__}")
    if isinstance(lens, Lens):
        _, _, _, _, batch = _prepare(lens, x, y, pixel_pitch, None, plane)
        view = (resp.n_channels,) + (1,) * len(batch) + (resp.wavelengths.shape[-1],)
        return diffraction_kernel(lens, x, y, pixel_pitch, size, wavelength=resp.wavelengths.reshape(view),
                                  wavelength_weights=resp.weights.reshape(view), plane=plane,
                                  pupil_samples=pupil_samples, supersample=supersample, dtype=dtype)
    # a prescription: its real pupil per channel (imported here: real_pupil imports this module)
    from .real_pupil import prescription_diffraction_kernel

    chans = [prescription_diffraction_kernel(lens, x, y, pixel_pitch, size,
                                             spectrum=(resp.wavelengths[c], resp.weights[c]), plane=plane,
                                             ray_aiming=ray_aiming, pupil_samples=pupil_samples,
                                             supersample=supersample, dtype=dtype)
             for c in range(resp.n_channels)]
    return torch.stack(chans, 0)
