"""The wave-optics engine: a sampled pupil transformed onto the pixel grid (:func:`pupil_kernel`).

Shared by the wave kernels of a :class:`~svblur.optics.Lens` (:mod:`svblur.psf.wave_kernels`) and
of a prescription (:mod:`svblur.psf.real_pupil`); the physics and the sampling rules are stated in
:mod:`svblur.psf.diffraction` and docs/diffraction.md.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import Number, _show, as_float64, check_positive_int, check_range, records_graph, user_stacklevel
from ._czt import SINGLE_DFT_MAX_SCALES, matrix_dft, pixel_dft_matrix, single_pixel_dft_matrix, subpixel_weights2

__all__ = [
    "MAX_DIFFRACTION_SUPERSAMPLE", "MAX_PUPIL_SAMPLES", "MIN_PUPIL_SAMPLES", "DiffractionInfo",
    "DiffractionSamplingWarning", "DiffractionSampling", "Pupil", "clear_frozen_sampling", "pupil_intensity",
    "pupil_kernel",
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
_CHUNK_BYTES = 4 << 20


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


class DiffractionSampling(NamedTuple):
    """The discrete sampling of a wave kernel: pupil cells across, sub-samples per pixel side, window side.

    Pass one back (``sampling=info.sampling``) to compute other kernels on exactly the same grids:
    what a finite difference or an optimiser needs, since a change of plan is a jump of the kernel.
    """

    pupil_samples: int
    supersample: int
    window: int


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

    @property
    def sampling(self) -> DiffractionSampling:
        """The plan's (pupil samples, sub-samples, window): pass it as ``sampling=`` to reuse it exactly."""
        return DiffractionSampling(self.pupil_samples, self.supersample, self.window)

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



def _wavelengths(
    wavelength: Number | Tensor, weights: Number | Tensor | None, device: torch.device
) -> tuple[Tensor, Tensor]:
    """(λ ``[..., L]``, normalised weights ``[..., L]``); a monochromatic λ gets L = 1."""
    if weights is None and isinstance(wavelength, float) and math.isfinite(wavelength) and wavelength > 0.0:
        # one Python float (the default 550 nm): checked here, one tensor made (issue 23: not eight scalar ops)
        lam1 = torch.tensor([wavelength], dtype=torch.float64, device=device)
        return lam1, torch.ones_like(lam1)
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



# ----------------------------------------------------------------------------- the transform
@dataclass
class _Plan:
    n: int
    s: int
    window: int
    notes: list[str]
    aliased: Tensor  # [B, L]
    #: what the rules ask for (n, s), for the warning's cause
    n_req: int = 0
    s_req: int = 0
    #: where n and s came from: "rules", "cap", "given" (pupil_samples=/supersample=) or "frozen"
    n_from: str = "rules"
    s_from: str = "rules"


#: Plans frozen while autograd records (:func:`pupil_kernel`), by problem: most recent last.
_FROZEN: dict[tuple, DiffractionSampling] = {}
_FROZEN_MAX = 64


def clear_frozen_sampling() -> None:
    """Forget the sampling plans frozen while gradients were recorded (the next call re-plans)."""
    _FROZEN.clear()


#: Most kernels × wavelengths planned on Python floats (:func:`_plan`): a handful of values costs less
#: as floats than as the plan's ~30 tensor operations (issue 23: a single call's setup).
_PLAN_FLOATS_MAX = 256


def _plan_values(g_abs: Tensor, reach_px: Tensor) -> tuple[list[list[float]], list[float]] | None:
    """``g_abs`` ``[B, L]`` and ``reach_px`` ``[B, 1]`` as Python floats when there are few of them and
    every g is positive and finite and every reach finite (else None: the tensor rules, where torch's
    inf and NaN stand in for what Python would raise on)."""
    if g_abs.numel() > _PLAN_FLOATS_MAX:
        return None
    gl: list[list[float]] = g_abs.tolist()
    rl: list[float] = reach_px.reshape(-1).tolist()
    if not all(math.isfinite(r) for r in rl) or not all(v > 0.0 and math.isfinite(v) for row in gl for v in row):
        return None
    return gl, rl


def _plan(g_abs: Tensor, reach_px: Tensor, size: int, pupil_samples: int | None, supersample: int | None,
          max_pupil_samples: int, max_supersample: int, frozen: DiffractionSampling | None = None) -> _Plan:
    """Pupil samples n, sub-samples s and window w from the physics (module docstring).

    ``g_abs`` ``[B, L]``: |s| p/λ, the frequency scale per unit u in cycles per pixel
    (Q = 1/(2|g|)); ``reach_px`` ``[B, 1]``: the farthest geometric ray from the kernel centre (px).
    Few kernels (B·L ≤ ``_PLAN_FLOATS_MAX``) are planned on Python floats, by the same float64
    expressions in the same order (so the same plan), else on tensors.
    """
    dev = g_abs.device
    floats = _plan_values(g_abs, reach_px)
    notes: list[str] = []
    half = size // 2
    if floats is not None:
        gl, rl = floats
        # q = ½/g; window half-width, then the pupil and sub-sample needs per kernel and λ
        hw = int(min(half, max(math.ceil(r + _TAIL_REACH * (0.5 / g) + 0.5)
                               for row, r in zip(gl, rl, strict=True) for g in row)))
        w = 2 * hw + 1 if frozen is None else frozen.window
        n_list: list[list[float]] = []
        s_list: list[list[float]] = []
        for row, r in zip(gl, rl, strict=True):
            nr, sr = [], []
            for g in row:
                q = 0.5 / g
                a = r + _LOBE_REACH * q
                n_opd = 8.0 * g * r * 1.1
                n_period = 2.0 * g * (w / 2 + max(a, float(w)))
                nr.append(max(max(n_opd, n_period), 6.0 * g * w))
                sr.append(math.ceil(2.0 / q) + 2.0)
            n_list.append(nr)
            s_list.append(sr)
        n_max = max(v for row in n_list for v in row)
        s_max = max(v for row in s_list for v in row)
    else:
        q_t = 0.5 / g_abs
        hw_need = torch.ceil(reach_px + _TAIL_REACH * q_t + 0.5)
        hw = int(min(half, float(hw_need.max())))
        w = 2 * hw + 1 if frozen is None else frozen.window
        a_t = reach_px + _LOBE_REACH * q_t
        n_opd_t = 8.0 * g_abs * reach_px * 1.1
        n_period_t = 2.0 * g_abs * (w / 2 + torch.clamp(a_t, min=float(w)))
        # The grey pupil edge is the hard edge smoothed over one cell δu: it damps the far field at
        # o px by sinc²(π g o δu); n = 6|g|w keeps that ≥ 0.91 at the window's edge, ≥ 0.98 halfway.
        n_need_t = torch.maximum(torch.maximum(n_opd_t, n_period_t), 6.0 * g_abs * w)
        s_need_t = torch.ceil(2.0 / q_t) + 2.0
        n_max, s_max = float(n_need_t.max()), float(s_need_t.max())
    n_req = max(MIN_PUPIL_SAMPLES, math.ceil(n_max / 8.0) * 8)
    s_req = max(1, int(s_max))
    n_from = s_from = "rules"
    if frozen is not None:
        n, s, n_from, s_from = frozen.pupil_samples, frozen.supersample, "frozen", "frozen"
    if pupil_samples is not None:
        n, n_from = check_positive_int("pupil_samples", pupil_samples, minimum=2), "given"
    elif frozen is None:
        n = min(n_req, max_pupil_samples)
        if n < n_req:
            n_from = "cap"
            notes.append(f"pupil samples capped at {n} (the rules ask for {n_req}): raise max_pupil_samples, or use "
                         "a geometric model for this aberration")
    if supersample is not None:
        s, s_from = check_positive_int("supersample", supersample), "given"
    elif frozen is None:
        s = min(s_req, max_supersample)
        if s < s_req:
            s_from = "cap"
            notes.append(f"sub-samples per pixel capped at {s} (Q asks for {s_req}): the pixel is much larger than the "
                         "PSF, so the pixel integral of its core is coarse")
    if floats is not None:
        aliased = torch.tensor([[nv > n or sv > s for nv, sv in zip(nr, sr, strict=True)]
                                for nr, sr in zip(n_list, s_list, strict=True)], device=dev).reshape(g_abs.shape)
    else:
        aliased = (n_need_t > n) | (s_need_t > s)
    return _Plan(n, s, w, notes, aliased, n_req, s_req, n_from, s_from)


def _alias_cause(plan: _Plan, opd_step: float) -> str:
    """The sampling warning's first sentence: which limit was hit, and the setting that lifts it."""
    causes = []
    if plan.s < plan.s_req:
        fix = {"cap": f"raise max_supersample= to {plan.s_req}", "given": f"pass supersample={plan.s_req} or None",
               "frozen": "re-plan with clear_frozen_sampling() or freeze_sampling=False"}.get(plan.s_from, "")
        causes.append(f"sub-samples per pixel limited to {plan.s} ({plan.s_from}; Q asks for {plan.s_req}): {fix}")
    if plan.n < plan.n_req or opd_step > 0.25:
        need = max(plan.n_req, plan.n + 8)
        fix = {"cap": f"raise max_pupil_samples= to {need}", "given": f"pass pupil_samples={need} or None",
               "frozen": "re-plan with clear_frozen_sampling() or freeze_sampling=False"}.get(plan.n_from, "")
        causes.append(f"pupil samples limited to {plan.n} ({plan.n_from}; the rules ask for {plan.n_req}, largest OPD "
                      f"step {opd_step:.3g} waves per sample, rule < 0.25): {fix}")
    return "; ".join(causes) if causes else "the sampling rules are not met"


def _pair_masks(inside: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """1 where both horizontal (vertical) neighbours are inside the pupil, in ``dtype``."""
    return ((inside[..., :, 1:] & inside[..., :, :-1]).to(dtype), (inside[..., 1:, :] & inside[..., :-1, :]).to(dtype))


def _opd_step(amplitude: Tensor, opd: Tensor, dtype: torch.dtype = torch.float64,
              masks: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Largest |ΔW| (mm) between horizontally or vertically neighbouring samples inside the pupil.

    Computed in ``dtype`` (the transform's: float32 resolves a step to 1e-7 of the OPD's range, far
    below the λ/4 rule), in place, with one mask for the batch when the pupils share it (``masks``: its
    :func:`_pair_masks`, when the caller has them).
    """
    with torch.no_grad():
        w = opd.detach().to(dtype)
        dx = (w[..., :, 1:] - w[..., :, :-1]).abs_()
        dy = (w[..., 1:, :] - w[..., :-1, :]).abs_()
        if masks is None:
            if amplitude.ndim > 2 and all(st == 0 for st in amplitude.stride()[:-2]):
                amplitude = amplitude[(0,) * (amplitude.ndim - 2)]  # one mask for the whole batch
            # boolean pair masks (a quarter of the float ones' memory): the steps outside set to 0, the
            # values of the product by the 0/1 mask (the steps are finite and ≥ 0)
            inside = amplitude > 0
            dx.masked_fill_((inside[..., :, 1:] & inside[..., :, :-1]).logical_not_(), 0.0)
            dy.masked_fill_((inside[..., 1:, :] & inside[..., :-1, :]).logical_not_(), 0.0)
        else:
            dx.mul_(masks[0])
            dy.mul_(masks[1])
        return torch.maximum(dx.flatten(-2).amax(-1), dy.flatten(-2).amax(-1)).to(torch.float64)


class _MaskTerms(NamedTuple):
    source: Tensor  # the [n, n] cell weights these were made from (held: its memory is not reused meanwhile)
    magnitude: Tensor  # [1, 1, n, n] |P| in the transform's dtype
    power: Tensor  # [] Σ weight (the clear pupil's power)
    pairs: tuple[Tensor, Tensor]  # _pair_masks of weight > 0


#: What a clear pupil's shared cell weights give the transform, by the identity of those weights (their
#: memory, view and version: an in-place edit changes the version): a Lens's disk is one cached grid,
#: so its single kernels reuse its magnitude, power and OPD-step masks (issue 23).
_MASK_TERMS: dict[tuple, _MaskTerms] = {}
_MASK_TERMS_MAX = 8


def _mask_terms(weight: Tensor, dtype: torch.dtype) -> _MaskTerms:
    """:class:`_MaskTerms` of a shared ``[n, n]`` weight grid, cached by identity (not while it records a graph)."""
    key = (weight.data_ptr(), weight.storage_offset(), tuple(weight.shape), tuple(weight.stride()), weight._version,
           dtype, weight.device)
    hit = _MASK_TERMS.get(key)
    if hit is not None and hit.source._version == weight._version:
        return hit
    with torch.no_grad():
        terms = _MaskTerms(weight, weight.to(dtype)[None, None], weight.sum(dim=(-2, -1)),
                           _pair_masks(weight > 0, dtype))
    if not weight.requires_grad:
        while len(_MASK_TERMS) >= _MASK_TERMS_MAX:
            _MASK_TERMS.pop(next(iter(_MASK_TERMS)))
        _MASK_TERMS[key] = terms
    return terms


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
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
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
    sampling : DiffractionSampling, optional
        Use exactly this plan (``info.sampling`` of an earlier call) instead of the rules' choice;
        the rules are still checked (``aliased`` and the warning). ``pupil_samples``/``supersample``
        given as well override its n or s.
    freeze_sampling : bool, optional
        Freeze the plan per problem (model, K, batch shape, wavelengths, pixel pitch, requests): the
        first call plans by the rules, later calls reuse it however the lens changes, so a gradient
        or a finite difference never straddles a change of grid (the kernel is piecewise smooth in
        the lens otherwise). Default (None): frozen while autograd records a graph through the
        pupil, the pitch or the wavelengths. :func:`clear_frozen_sampling` forgets the plans.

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
    # Frequency scale with gradients (it carries the lens through s and p), per kernel and λ; the plan
    # reads its value
    g_full = pupil.scale[..., None] * p[..., None] / lam  # [..., L]
    probe_scale = pupil.scale
    g_abs_b = g_full.detach().abs()
    g_abs = g_abs_b.reshape(-1, lam.shape[-1])
    reach_px = (pupil.reach / p.detach()).reshape(-1, 1)
    if sampling is not None and not isinstance(sampling, DiffractionSampling):
        raise TypeError(f"sampling must be a DiffractionSampling (info.sampling), got {type(sampling).__name__}")
    if freeze_sampling is None:
        freeze_sampling = records_graph(pupil.opd, pupil.scale, p, lam)
    key = None
    if sampling is None and freeze_sampling:
        key = (model, size, tuple(batch), tuple(lam.detach().reshape(-1).tolist()),
               tuple(p.detach().reshape(-1).tolist()), pupil_samples, supersample, max_pupil_samples, max_supersample)
        sampling = _FROZEN.get(key)
    plan = _plan(g_abs, reach_px, size, pupil_samples, supersample, max_pupil_samples, max_supersample, sampling)
    if key is not None:
        if sampling is None:
            while len(_FROZEN) >= _FROZEN_MAX:
                _FROZEN.pop(next(iter(_FROZEN)))
            _FROZEN[key] = DiffractionSampling(plan.n, plan.s, plan.window)
        else:
            plan.notes.append("sampling frozen while gradients are recorded (the first such call's plan: "
                              "clear_frozen_sampling() or freeze_sampling=False re-plans)")
    if pupil.u.numel() != plan.n:
        if resample is None:
            raise ValueError(f"pupil has {pupil.u.numel()} samples but the sampling plan needs {plan.n}")
        pupil = resample(plan.n)
    n, s, w = plan.n, plan.s, plan.window
    cdtype = torch.complex64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else torch.complex128
    rdtype = torch.float32 if cdtype == torch.complex64 else torch.float64

    g_grad = g_full if pupil.scale is probe_scale else pupil.scale[..., None] * p[..., None] / lam
    flat_g = g_grad.reshape(-1, lam.shape[-1])
    period = 1.0 / (flat_g.abs() * (2.0 / n))  # px: the transform's copies lie this far apart
    if flat_g.shape[0] == 1:
        shared = True
    elif flat_g.numel() <= _PLAN_FLOATS_MAX:  # a few values: compared as floats (one read, not six operations)
        rows = flat_g.detach().tolist()
        shared = all(r == rows[0] for r in rows)
    else:
        shared = bool((flat_g.detach() == flat_g.detach()[:1]).all())
    sub_w2 = subpixel_weights2(s, rdtype, dev)
    wgt = pupil.weight.expand(pupil.opd.shape).reshape((-1, n, n))
    amp = pupil.amplitude.expand(pupil.opd.shape).reshape((-1, n, n))
    opd = pupil.opd.reshape((-1, n, n))
    lam_f = lam.reshape(-1, lam.shape[-1])
    nb, nl = lam_f.shape
    wavenumber = ((-2.0 * math.pi) / lam_f).to(rdtype)
    # |P| = cell weight × amplitude, in the transform's dtype; one [n, n] mask when all pupils share it
    clear = _is_clear(pupil.amplitude)
    shared_mag = clear and all(st == 0 for st in pupil.weight.stride()[:-2])
    terms = None
    wa = None
    if shared_mag and not records_graph(pupil.weight):
        terms = _mask_terms(pupil.weight[(0,) * (pupil.weight.ndim - 2)], rdtype)
        mag = terms.magnitude
    else:
        wa = None if shared_mag else wgt * amp  # (also the OPD step's mask, below)
        mag = (pupil.weight.reshape((-1, n, n))[:1] if wa is None else wa).to(rdtype)[:, None]
    m = w * s
    per = max(1, _CHUNK_BYTES // (16 * nl * (2 * n * n + 2 * m * n + m * m)))
    out = []
    one_chunk = per >= nb  # (then no slicing: a dozen view operations fewer for a single kernel)

    def part(t: Tensor, sl: slice) -> Tensor:
        return t if one_chunk else t[sl]

    # Σ weight·|amplitude|² of a pupil with its own amplitude, for the whole batch at once: a sum over n² cells
    # is grouped by the batch's shape (one chunk's sum may differ in the last bit)
    power_all = terms.power.expand(nb) if terms is not None else (wgt * amp ** 2).sum(dim=(-2, -1))
    for i in range(0, nb, per):
        sl = slice(i, i + per)
        # the phase in the transform's precision (float32: |error| ≈ 6e-8·|phase|, 6e-5 rad at 1000 rad)
        phase = part(opd, sl)[:, None].to(rdtype) * part(wavenumber, sl)[:, :, None, None]  # [b, L, n, n]
        # P = mag·e^{iφ}: cos and sin scaled in place (2.4x faster than torch.polar on CPU, same values to
        # the rounding of the dtype)
        mg = mag if mag.shape[0] == 1 else part(mag, sl)
        P = torch.complex(torch.cos(phase).mul_(mg), torch.sin(phase).mul_(mg))
        del phase
        g_sl = flat_g[:1] if shared and flat_g.shape[0] > 1 else part(flat_g, sl)
        # one kernel's matrices (its wavelengths, or one λ shared by the batch) cached for the next such call
        A = (single_pixel_dft_matrix(pupil.u, w, s, g_sl, cdtype) if g_sl.numel() <= SINGLE_DFT_MAX_SCALES
             and (shared or nb * nl <= SINGLE_DFT_MAX_SCALES)
             else pixel_dft_matrix(pupil.u, w, s, g_sl, cdtype))  # [b|1, L, m, n]
        U = matrix_dft(P, A)  # [b, L, m, m]
        inten = ((U.real ** 2 + U.imag ** 2).reshape(-1, nl, w, s, w, s) * sub_w2[:, None, :]).sum(dim=(3, 5))
        # Σ weight·|amplitude|²: the power of the continuous pupil by the same cell quadrature
        # (not Σ|P|², which under-weights the grey edge cells by δu/3 and biases the peak).
        power = part(power_all, sl)[:, None]
        frac = inten / (part(period, sl) ** 2 * power).to(rdtype)[..., None, None]
        out.append((frac * part(wts.reshape(-1, nl), sl)[:, :, None, None].to(rdtype)).sum(1))
    kern = out[0] if len(out) == 1 else torch.cat(out, 0)
    energy = kern.sum(dim=(-2, -1))
    kern = kern / energy[:, None, None]
    if w < size:
        pad = (size - w) // 2
        kern = torch.nn.functional.pad(kern, (pad, pad, pad, pad))
    kern = kern.reshape(batch + (size, size))
    opd_step = _opd_step(pupil.weight if clear else (wa.reshape(pupil.opd.shape) if wa is not None
                                                     else pupil.weight * pupil.amplitude),
                         pupil.opd, rdtype, None if terms is None else terms.pairs)[..., None] / lam.detach()
    aliased = plan.aliased.reshape(batch + (nl,)).any(-1) | (opd_step > 0.25).any(-1)
    info = DiffractionInfo(
        model=model,
        wavelength=lam.detach(),
        f_number=(0.5 / pupil.scale.detach().abs()),
        Q=0.5 / g_abs_b,  # (g_abs_b is detached)
        pupil_samples=n,
        supersample=s,
        window=w,
        period_px=period.detach().reshape(g_abs_b.shape),
        opd_step_waves=opd_step,
        energy_outside=(1.0 - energy.detach().double()).clamp_min(0.0).reshape(batch),
        aliased=aliased,
        notes=list(plan.notes),
    )
    if bool(aliased.any()):
        warnings.warn(
            f"{model} PSF: {_alias_cause(plan, float(opd_step.max()))}; so {int(aliased.sum())} of "
            f"{aliased.numel()} kernels may be aliased ({n} pupil samples, {s} sub-samples per pixel)",
            DiffractionSamplingWarning, stacklevel=user_stacklevel(),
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

