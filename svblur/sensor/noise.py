r"""The sensor: expected photo-electrons -> raw digital numbers, with the noise of a real camera.

:class:`Sensor` models one pixel array and its readout (EMVA 1288's linear camera model, with the
two-stage read noise of Clark and of Foi et al.). For the expected photo-electrons
:math:`\bar e` of a pixel (after the lens: the blur is applied before, so the shot noise follows
the blurred image), :meth:`Sensor.capture` draws

.. math::

    e &= \min\!\big(\mathcal P\big(\bar e\,(1 + \text{PRNU}) + \text{DSNU} + I_d t\big),\ e_{\text{fw}}\big)
          + \mathcal N(0, \sigma_r^2) \\
    \text{DN} &= \operatorname{clip}\!\Big(\operatorname{round}\!\big(e / g_{\text{iso}}
          + \mathcal N(0, \sigma_{\text{adc}}^2) + \text{black}\big),\ 0,\ 2^{\text{bits}} - 1\Big),
    \qquad g_{\text{iso}} = g\,\frac{\text{ISO}_{\text{base}}}{\text{ISO}},

with PRNU (gain) and DSNU (dark-signal offset, e⁻) fixed patterns drawn once per sensor, the same at
every call. ``shot_noise="auto"`` (the default, the training path) draws shot and read noise as one
Gaussian of the summed variance above 25 e⁻ (exact in distribution, one draw per pixel) and exact
Poisson counts below; ``"poisson"`` is the exact model above everywhere.
The variance of a flat field in DN is then (the photon-transfer line, tested)

.. math::

    \sigma^2_{\text{DN}} = \frac{\mu_{\text{DN}} - \text{black}}{g_{\text{iso}}}
        + \frac{\sigma_r^2}{g_{\text{iso}}^2} + \sigma_{\text{adc}}^2 + \frac{1}{12}.

References: EMVA Standard 1288 (release 4.0, 2021); A. Foi et al., "Practical Poissonian-Gaussian
noise modeling and fitting for single-image raw-data", IEEE TIP 17 (2008); R. N. Clark,
"Procedures for evaluating digital camera sensor noise" (clarkvision.com).
"""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import (
    check_choice,
    check_finite_pixels,
    check_generator,
    check_range,
    compute_dtype,
    finite_float64,
    require_finite_float,
    to_bchw,
)
from .mosaic import CFA_PATTERNS, DEMOSAIC_METHODS, demosaic, mosaic
from .normals import NORMAL_GENERATORS, normal_quantile_table, standard_normal, standard_normal_

__all__ = ["Sensor", "SHOT_NOISE_MODES", "GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS"]

#: Pixels per chunk of the batch in the capture's element-wise passes (they stay in the CPU's cache).
_CACHE_BLOCK_PIXELS: int = 1 << 17
#: Pixels per chunk of samples of the ``normals="inverse_cdf"`` capture (and of RandomSensor's fused
#: one): the draws follow the chunks, so a change of it changes that stream (a new noise version).
GAUSSIAN_BLOCK_PIXELS: int = 1 << 18
#: ``Sensor.capture(shot_noise=...)`` modes.
SHOT_NOISE_MODES: tuple[str, ...] = ("auto", "poisson", "gaussian")
#: ``shot_noise="auto"`` draws exact Poisson counts below this mean and the Gaussian of the same mean
#: and variance above it (the Poisson's skewness there is 1/sqrt(25) = 0.2 and falls as the signal
#: grows; the variance, what photon transfer sees, is exact either way). Exact counts cost ~10x a
#: Gaussian draw on the CPU, so the threshold is kept low: a training augmentation pays for them only
#: in the darkest pixels.
GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS: float = 25.0


def _nonneg(name: str, v: object) -> float:
    x = require_finite_float(name, v)
    if x < 0:
        raise ValueError(f"{name} must be >= 0, got {x}")
    return x


class Sensor:
    r"""A camera sensor and its readout: photo-electrons to raw digital numbers (DN).

    Parameters
    ----------
    gain : float
        Conversion gain at ``base_iso``, electrons per DN (e⁻/DN), > 0. At another ISO the gain
        is ``gain * base_iso / iso`` (a higher ISO amplifies more: fewer electrons per DN).
    read_noise : float
        Read noise before the amplifier, electrons rms (e⁻), >= 0 (the same at every ISO).
    full_well : float
        Full-well capacity, electrons (e⁻), > 0: the charge a pixel holds; more is clipped.
    black_level : float
        Offset added to every pixel, DN, in ``[0, 2**bit_depth - 1)``.
    bit_depth : int
        ADC resolution, bits (1..24); the largest code is ``2**bit_depth - 1``.
    base_iso : float
        ISO at which ``gain`` holds, > 0 (default 100).
    dark_current : float
        Mean dark signal, electrons per second per pixel (e⁻/s), >= 0; multiplied by the
        exposure time and shot-noisy like the signal.
    prnu : float
        Photo-response non-uniformity: rms of the per-pixel gain deviation, a fraction
        (0.01 = 1 %), in [0, 0.5).
    dsnu : float
        Dark-signal non-uniformity: rms of the per-pixel dark-signal offset, electrons (e⁻), >= 0
        (shot-noisy like the signal; clipped at 0 per pixel).
    cfa : str, optional
        Colour filter array, one of ``"RGGB"``, ``"BGGR"``, ``"GRBG"``, ``"GBRG"``: ``capture``
        then samples one channel per pixel of an RGB input. ``None``: every channel is read at
        every pixel (a monochrome or stacked-photodiode sensor).
    quantum_efficiency : float or sequence of float, optional
        Electrons per incident photon, in (0, 1], one value or one per channel; used by
        :meth:`photons_to_electrons`. ``None``: 1.
    adc_noise : float
        Read noise after the amplifier, DN rms, >= 0 (default 0): the part that does not shrink
        with ISO; the input-referred read noise at an ISO is
        ``sqrt(read_noise**2 + (adc_noise * gain_at(iso))**2)`` e⁻.
    read_noise_law : (float, float), optional
        ``(slope, bias)`` of the log-linear read-noise law of Wei et al. (CVPR 2020, the "ELD"
        calibration): the read noise at an ISO is ``σ = exp(slope·ln K + bias)`` DN with
        ``K = 1/gain_at(iso)`` DN/e⁻. Replaces ``read_noise`` and ``adc_noise`` in the capture
        when given (the camera profiles use it: their calibrations are published in this form).
    pattern_seed : int
        Seed of the PRNU/DSNU fixed patterns (drawn once per sensor and image size).
    name : str
        A label (camera profiles set it).

    Raises
    ------
    ValueError
        A parameter out of its range (the message names it and the range).
    TypeError
        A parameter of the wrong type.

    Examples
    --------
    >>> import torch
    >>> s = Sensor(gain=2.0, read_noise=3.0, full_well=30000, black_level=512, bit_depth=14)
    >>> raw = s.capture(torch.full((1, 1, 64, 64), 1000.0), iso=400, generator=torch.Generator().manual_seed(0))
    >>> abs(float(raw.mean()) - 512 - 2000) < 5     # 1000 e- at 0.5 e-/DN, above the black level
    True
    >>> float(s.saturation_electrons(400))    # the ADC clips before the well fills at ISO 400
    7935.5
    """

    def __init__(
        self,
        gain: float,
        read_noise: float,
        full_well: float,
        black_level: float,
        bit_depth: int,
        *,
        base_iso: float = 100,
        dark_current: float = 0.0,
        prnu: float = 0.0,
        dsnu: float = 0.0,
        cfa: str | None = None,
        quantum_efficiency: float | Sequence[float] | None = None,
        adc_noise: float = 0.0,
        read_noise_law: tuple[float, float] | None = None,
        pattern_seed: int = 0,
        name: str = "",
    ) -> None:
        self.gain = require_finite_float("gain", gain, positive=True)
        self.read_noise = _nonneg("read_noise", read_noise)
        self.full_well = require_finite_float("full_well", full_well, positive=True)
        if isinstance(bit_depth, bool) or not isinstance(bit_depth, int) or not 1 <= bit_depth <= 24:
            raise ValueError(f"bit_depth must be an integer in [1, 24], got {bit_depth!r}")
        self.bit_depth = bit_depth
        self.black_level = _nonneg("black_level", black_level)
        if self.black_level >= self.max_code:
            raise ValueError(f"black_level must lie in [0, {self.max_code}) for bit_depth={bit_depth}, "
                             f"got {self.black_level}")
        self.base_iso = require_finite_float("base_iso", base_iso, positive=True)
        self.dark_current = _nonneg("dark_current", dark_current)
        self.prnu = _nonneg("prnu", prnu)
        if self.prnu >= 0.5:
            raise ValueError(f"prnu must lie in [0, 0.5), got {self.prnu}")
        self.dsnu = _nonneg("dsnu", dsnu)
        if cfa is not None:
            cfa = check_choice("cfa", cfa.upper() if isinstance(cfa, str) else cfa, CFA_PATTERNS)
        self.cfa = cfa
        self.quantum_efficiency: tuple[float, ...] | None = None
        if quantum_efficiency is not None:
            qe = (quantum_efficiency,) if isinstance(quantum_efficiency, (int, float)) else tuple(quantum_efficiency)
            vals = tuple(require_finite_float("quantum_efficiency", q) for q in qe)
            if not vals or any(not 0 < q <= 1 for q in vals):
                raise ValueError(f"quantum_efficiency must be one value or one per channel in (0, 1], got {qe}")
            self.quantum_efficiency = vals
        self.adc_noise = _nonneg("adc_noise", adc_noise)
        self.read_noise_law: tuple[float, float] | None = None
        if read_noise_law is not None:
            if not isinstance(read_noise_law, (tuple, list)) or len(read_noise_law) != 2:
                raise TypeError(f"read_noise_law must be a pair (slope, bias), got {read_noise_law!r}")
            self.read_noise_law = (require_finite_float("read_noise_law[0]", read_noise_law[0]),
                                   require_finite_float("read_noise_law[1]", read_noise_law[1]))
        if isinstance(pattern_seed, bool) or not isinstance(pattern_seed, int):
            raise TypeError(f"pattern_seed must be an int, got {type(pattern_seed).__name__}")
        self.pattern_seed = pattern_seed
        self.name = str(name)
        self._patterns: dict[tuple[Any, ...], tuple[Tensor, Tensor]] = {}

    # -- derived quantities ------------------------------------------------------------------
    @property
    def max_code(self) -> int:
        """The largest code of the ADC, ``2**bit_depth - 1`` (DN)."""
        return (1 << self.bit_depth) - 1

    def _iso(self, iso: float | None) -> float:
        return self.base_iso if iso is None else require_finite_float("iso", iso, positive=True)

    def gain_at(self, iso: float | None = None) -> float:
        """Conversion gain at ``iso`` (default ``base_iso``), e⁻/DN: ``gain * base_iso / iso``."""
        return self.gain * self.base_iso / self._iso(iso)

    def saturation_electrons(self, iso: float | None = None) -> float:
        """Electrons that reach the largest code at ``iso`` (the full well, or the ADC's top, whichever first)."""
        return min(self.full_well, self.gain_at(iso) * (self.max_code - self.black_level))

    def read_noise_dn(self, iso: float | None = None) -> float:
        """Read noise at ``iso``, DN rms (the law's, or ``sqrt((read_noise/g_iso)² + adc_noise²)``)."""
        g = self.gain_at(iso)
        if self.read_noise_law is not None:
            slope, bias = self.read_noise_law
            return math.exp(slope * math.log(1.0 / g) + bias)
        return math.hypot(self.read_noise / g, self.adc_noise)

    def read_noise_electrons(self, iso: float | None = None) -> float:
        """Input-referred read noise at ``iso``, e⁻ rms: ``sqrt(read_noise² + (adc_noise·g_iso)²)``
        (or the ``read_noise_law``'s, times the gain)."""
        return self.read_noise_dn(iso) * self.gain_at(iso)

    def variance_dn(self, mean_electrons: Tensor | float, iso: float | None = None, *,
                    quantization: bool = True) -> Tensor:
        """Variance (DN²) of a pixel with ``mean_electrons`` expected e⁻ (no clipping, no fixed pattern):
        ``ē/g² + σ_r²/g² + σ_adc² (+ 1/12)``, the photon-transfer line."""
        g = self.gain_at(iso)
        e = check_range("mean_electrons", finite_float64("mean_electrons", mean_electrons), low=0.0)
        return e.clamp_min(0) / g**2 + self.read_noise_dn(iso) ** 2 + (1 / 12 if quantization else 0.0)

    def photons_to_electrons(self, photons: Tensor) -> Tensor:
        """Expected photo-electrons from expected photons per pixel (times the quantum efficiency per channel)."""
        x, restore = to_bchw(photons, "photons")
        if self.quantum_efficiency is None:
            return photons
        qe = x.new_tensor(self.quantum_efficiency)
        if qe.numel() not in (1, x.shape[1]):
            raise ValueError(f"this sensor has {qe.numel()} quantum efficiencies, photons has {x.shape[1]} channels")
        return restore(x * qe.reshape(1, -1, 1, 1))

    # -- fixed pattern -------------------------------------------------------------------------
    def fixed_pattern(self, channels: int, height: int, width: int, *, dtype: torch.dtype = torch.float32,
                      device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
        """The PRNU gain map (``1 + prnu·N(0,1)``) and DSNU offset map (e⁻), each ``[channels, H, W]``.

        Drawn once per sensor and size from ``pattern_seed`` (on the CPU, so every device sees the
        same pattern) and cached: every capture of this sensor has the same fixed pattern.
        """
        dev = torch.device("cpu") if device is None else torch.device(device)
        key = (channels, height, width, dtype, dev)
        if key not in self._patterns:
            g = torch.Generator().manual_seed(self.pattern_seed)
            n = torch.randn(2, channels, height, width, generator=g, dtype=torch.float64)
            prnu = (1 + self.prnu * n[0]).clamp_min(0)
            dsnu = self.dsnu * n[1]
            self._patterns[key] = (prnu.to(dtype=dtype, device=dev), dsnu.to(dtype=dtype, device=dev))
        return self._patterns[key]

    # -- capture -------------------------------------------------------------------------------
    def _per_sample(self, iso: float | Tensor | None, b: int, dtype: torch.dtype,
                    device: torch.device) -> tuple[Tensor, Tensor]:
        """Gain (e⁻/DN) and read noise after the gain (DN) per sample, ``[B, 1, 1, 1]``."""
        if isinstance(iso, Tensor):
            iso_t = iso.detach().to(torch.float64).reshape(-1).cpu()
            if iso_t.numel() not in (1, b) or not bool(torch.isfinite(iso_t).all()) or bool((iso_t <= 0).any()):
                raise ValueError(f"iso must be a finite number > 0, one or one per sample ({b}), got {iso}")
            isos = iso_t.expand(b).tolist()
        else:
            isos = [self._iso(iso)] * b
        g = torch.tensor([self.gain_at(v) for v in isos], dtype=dtype, device=device).reshape(b, 1, 1, 1)
        after = [self.read_noise_dn(v) if self.read_noise_law is not None else self.adc_noise for v in isos]
        return g, torch.tensor(after, dtype=dtype, device=device).reshape(b, 1, 1, 1)

    def capture(self, electrons: Tensor, *, iso: float | Tensor | None = None, exposure: float = 1.0,
                generator: torch.Generator | None = None, shot_noise: str = "auto",
                normals: str = "randn") -> Tensor:
        """Raw digital numbers of a capture of ``electrons`` (the expected photo-electrons per pixel).

        Parameters
        ----------
        electrons : Tensor
            Expected photo-electrons per pixel, >= 0, HW/CHW/BCHW: the image after the lens (blur,
            relative illumination). Round-off negatives of an FFT blur (above −1e-4 of the peak)
            count as 0. With a ``cfa`` a 3-channel (R, G, B) input is mosaicked first; a
            1-channel input is taken as already mosaicked.
        iso : float or Tensor, optional
            ISO speed (default ``base_iso``); a tensor ``[B]`` gives each sample its own. The default
            is the sensor's base ISO rather than 100: for a camera whose base ISO is 64 or 200, 100
            would apply a gain it was not asked for (the shipped profiles' base ISO is 100).
        exposure : float
            Exposure time, seconds, >= 0: multiplies the dark current (the signal is already in
            ``electrons``).
        generator : torch.Generator, optional
            Source of the random draws (on the input's device); default torch's global generator.
        shot_noise : {"auto", "poisson", "gaussian"}
            ``"poisson"``: exact counts; ``"gaussian"``: a normal of the same mean and variance;
            ``"auto"`` (default): exact below :data:`GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS` e⁻, Gaussian above
            (the cost of a training augmentation; the variance is exact either way).
        normals : {"randn", "inverse_cdf"}
            The standard normals' generator (:mod:`svblur.sensor.normals`): ``"randn"`` (default;
            ``torch.randn``, the stream of every earlier release, so a stored seed replays as before)
            or ``"inverse_cdf"`` (16-bit uniforms from the generator's 64-bit integers through the
            normal's quantile table; half the cost, a different stream; what
            :class:`~svblur.sensor.RandomSensor` uses).

        Returns
        -------
        Tensor
            Raw DN, integer-valued, in ``[0, 2**bit_depth - 1]``; same rank as the input (one
            channel with a ``cfa``); float32 (float64 for a float64 input), on the input's device.

        Raises
        ------
        ValueError
            Negative or non-finite ``electrons``, bad ``iso``/``exposure``/``shot_noise``.
        TypeError
            ``electrons`` not a floating tensor, ``generator`` not a torch.Generator.
        """
        x, restore = to_bchw(electrons, "electrons")
        check_choice("shot_noise", shot_noise, SHOT_NOISE_MODES)
        check_choice("normals", normals, NORMAL_GENERATORS)
        check_generator("generator", generator)
        t = _nonneg("exposure", exposure)
        dt = compute_dtype(x.dtype)
        g_iso, after_gain = self._per_sample(iso, x.shape[0], dt, x.device)
        lo, hi = torch.aminmax(x.detach()) if x.numel() else (x.new_zeros(()), x.new_zeros(()))
        # FFT blurs leave round-off negatives (~1e-7 of the peak): those are zeros; anything below is an error
        if not (bool(torch.isfinite(lo)) and bool(torch.isfinite(hi))) or float(lo) < -1e-4 * max(float(hi), 1.0):
            raise ValueError("electrons must be finite and >= 0 (expected photo-electrons per pixel), got minimum "
                             f"{float(lo):.4g}")
        x = x.to(dt).clamp_min(0) if float(lo) < 0 else x.to(dt)
        if self.cfa is not None and x.shape[1] == 3:
            x = mosaic(x, self.cfa, check_finite=False)  # checked above
        # read noise as electrons before the gain (the ELD law gives it in DN after the gain)
        read_e2 = (self.read_noise**2 if self.read_noise_law is None else 0.0)
        after_e2 = (after_gain * g_iso) ** 2  # the part after the gain, referred to the input
        if shot_noise == "poisson":
            mean = self._mean_electrons(x, t)
            e = torch.poisson(mean, generator=generator).clamp_(max=self.full_well)
            if read_e2 > 0:
                e = e + math.sqrt(read_e2) * standard_normal(e.shape, generator=generator, dtype=e.dtype,
                                                             device=e.device, method=normals)
            dn = e / g_iso + self.black_level
            if bool((after_gain > 0).any()):
                dn = dn + after_gain * standard_normal(dn.shape, generator=generator, dtype=dn.dtype,
                                                       device=dn.device, method=normals)
            return restore(dn.round_().clamp_(0, self.max_code))
        # quantise and clip in one pass: round(min(e, fw)/g + black) = min(round(e/g + black),
        # round(fw/g + black)) (rounding is monotone), so the full well folds into the top code
        top = torch.full_like(g_iso, self.full_well).div_(g_iso).add_(self.black_level).round_()
        top.clamp_(max=self.max_code)
        mean = self._mean_electrons(x, t)
        if normals == "randn":  # the stream of earlier releases, kept bit for bit
            return restore(self._gaussian_capture(mean, read_e2 + after_e2, g_iso, top,
                                                  exact_dark=shot_noise == "auto", generator=generator))
        # expected DN above black; the variance in DN² is q/g + σ_r²/g²
        q = torch.div(mean, g_iso)
        read_var_dn = (read_e2 + after_e2) / g_iso**2
        consts = CaptureConstants(1 / g_iso, read_var_dn, torch.full_like(g_iso, self.black_level), top,
                                  g_iso, read_var_dn.sqrt() * g_iso)
        per = q[0].numel() if q.shape[0] else 1
        step = max(1, GAUSSIAN_BLOCK_PIXELS // max(per, 1))
        scratch = torch.empty(q[:step].shape, dtype=q.dtype, device=q.device)
        for i in range(0, q.shape[0], step):
            chunk = q[i:i + step]
            gaussian_dn_(chunk, consts.rows(i, chunk.shape[0]), scratch=scratch[:chunk.shape[0]],
                         exact_dark=shot_noise == "auto", generator=generator, normals=normals)
        return restore(q)

    def _mean_electrons(self, x: Tensor, exposure: float) -> Tensor:
        """The expected electrons of each pixel: the signal through the PRNU gain map, the DSNU offset and
        the dark current (``x`` itself when there is none of them; never modified in place)."""
        mean = x
        if self.prnu > 0 or self.dsnu > 0:
            prnu_map, dsnu_map = self.fixed_pattern(x.shape[1], x.shape[-2], x.shape[-1], dtype=x.dtype,
                                                    device=x.device)
            mean = mean * prnu_map if self.prnu > 0 else mean
            if self.dsnu > 0:  # a fixed offset: not shot-noisy, only its mean matters for the draw
                mean = (mean + dsnu_map).clamp_min(0)
        if self.dark_current > 0 and exposure > 0:
            mean = mean + self.dark_current * exposure
        return mean

    def _gaussian_capture(self, mean: Tensor, read_var: Tensor, g_iso: Tensor, top: Tensor, *,
                          exact_dark: bool, generator: torch.Generator | None) -> Tensor:
        """The raw DN of ``mean`` electrons by one Gaussian draw per pixel (shot + read noise),
        exact Poisson counts below :data:`GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS` when ``exact_dark``.

        Shot and read noise are independent Gaussians here, so their sum is the Gaussian of the summed
        variance (exact in distribution). Clipping at the full well acts on the sum, so a saturated pixel
        carries no read noise on this path ("poisson" keeps it). ``read_var``, ``g_iso``, ``top``:
        per-sample read-noise variance (e⁻²), gain (e⁻/DN) and top code, ``[B, 1, 1, 1]``.
        """
        e = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        # the element-wise passes run over chunks of the batch that stay in the CPU's cache; the draws
        # are taken as over the whole batch (all the normals, then the dark pixels' counts in flat order)
        b = mean.shape[0]
        per = mean[0].numel() if b else 1
        step = max(1, _CACHE_BLOCK_PIXELS // max(per, 1))
        darks: list[Tensor] = []
        for i in range(0, b, step):
            m, ei = mean[i:i + step], e[i:i + step]
            torch.addcmul(m, torch.add(m, _rows(read_var, i, step)).sqrt_(), ei, out=ei)
            if exact_dark:  # exact counts where the Gaussian would be visibly wrong (the darkest pixels)
                d = torch.nonzero(m.reshape(-1) < GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS).reshape(-1)
                if d.numel():
                    darks.append(d.add_(i * per))
        if darks:
            dark = torch.cat(darks) if len(darks) > 1 else darks[0]
            m_dark = mean.reshape(-1)[dark]
            sd = read_var.expand(b, 1, 1, 1).reshape(b)[torch.div(dark, per, rounding_mode="floor")].sqrt()
            exact = torch.poisson(m_dark, generator=generator).addcmul_(sd, torch.randn(
                m_dark.shape, generator=generator, dtype=mean.dtype, device=mean.device))
            e.view(-1)[dark] = exact
        for i in range(0, b, step):
            ei = e[i:i + step]
            ei.div_(_rows(g_iso, i, step)).add_(self.black_level).round_()
            # a binary op with the per-sample top: vectorised; in the draws' buffer (no fresh one to fault in)
            torch.minimum(ei.clamp_min_(0), _rows(top, i, step), out=ei)
        return e

    # -- back to an image ----------------------------------------------------------------------
    def to_electrons(self, raw: Tensor, *, iso: float | Tensor | None = None) -> Tensor:
        """Black-subtracted raw DN back to electrons: ``(raw − black)·g_iso`` (noise and all)."""
        x, restore = to_bchw(raw, "raw")
        check_finite_pixels("raw", x)
        g, _ = self._per_sample(iso, x.shape[0], x.dtype, x.device)
        return restore((x - self.black_level) * g)

    def develop(self, raw: Tensor, *, iso: float | Tensor | None = None, scale: float | Tensor | None = None,
                demosaic_method: str = "bilinear") -> Tensor:
        """A linear image from raw DN: electrons divided by ``scale`` (default: the saturation
        electrons at ``iso``, so the clipping point is 1; a tensor ``[B]`` per sample),
        demosaicked when the sensor has a CFA and ``raw`` one channel (HW input -> ``[3, H, W]``)."""
        x, restore = to_bchw(raw, "raw")
        check_finite_pixels("raw", x)
        check_choice("demosaic_method", demosaic_method, DEMOSAIC_METHODS)
        g, _ = self._per_sample(iso, x.shape[0], x.dtype, x.device)
        if scale is None:
            s = torch.clamp(g * (self.max_code - self.black_level), max=self.full_well)
        elif isinstance(scale, Tensor):
            s = scale.to(dtype=x.dtype, device=x.device).reshape(-1, 1, 1, 1)
        else:
            s = torch.full((1, 1, 1, 1), require_finite_float("scale", scale, positive=True), dtype=x.dtype,
                           device=x.device)
        img = (x - self.black_level) * g / s
        if self.cfa is not None and img.shape[1] == 1:
            img = demosaic(img, self.cfa, method=demosaic_method, check_finite=False)  # raw checked above
            return img[0] if raw.ndim == 2 else restore(img)
        return restore(img)

    def to_dict(self) -> dict[str, Any]:
        """The parameters, as plain Python values (a sidecar entry; ``Sensor(**d)`` rebuilds it)."""
        return {
            "gain": self.gain, "read_noise": self.read_noise, "full_well": self.full_well,
            "black_level": self.black_level, "bit_depth": self.bit_depth, "base_iso": self.base_iso,
            "dark_current": self.dark_current, "prnu": self.prnu, "dsnu": self.dsnu, "cfa": self.cfa,
            "quantum_efficiency": None if self.quantum_efficiency is None else list(self.quantum_efficiency),
            "adc_noise": self.adc_noise,
            "read_noise_law": None if self.read_noise_law is None else list(self.read_noise_law),
            "pattern_seed": self.pattern_seed, "name": self.name,
        }

    def __repr__(self) -> str:
        d = self.to_dict()
        return "Sensor(" + ", ".join(f"{k}={v!r}" for k, v in d.items() if v not in (None, "", 0.0) or k in (
            "gain", "read_noise", "black_level")) + ")"


class CaptureConstants(NamedTuple):
    """Per-sample constants of a Gaussian capture in DN, each ``[B, 1, 1, 1]`` (or ``[1, 1, 1, 1]`` for all):
    ``inv_gain`` (DN/e⁻), ``read_var`` (read noise, DN², before quantisation), ``black`` (DN), ``top``
    (largest code: the full well or the ADC's), ``gain`` (e⁻/DN), ``read_sd`` (read noise, e⁻ rms)."""

    inv_gain: Tensor
    read_var: Tensor
    black: Tensor
    top: Tensor
    gain: Tensor
    read_sd: Tensor

    def rows(self, start: int, count: int) -> CaptureConstants:
        """The constants of samples ``start:start + count``."""
        return CaptureConstants(*(_rows(t, start, count) for t in self))


def gaussian_dn_(q: Tensor, consts: CaptureConstants, *, scratch: Tensor, exact_dark: bool = True,
                 generator: torch.Generator | None = None, normals: str = "inverse_cdf") -> Tensor:
    """Raw DN from the expected DN above black ``q`` (>= 0, contiguous ``[n, ...]``), in place.

    ``DN = min(max(round(q + black + sqrt(q/g + σ²)·z), 0), top)`` with one standard normal ``z``
    per pixel (shot and read noise together: their sum is the Gaussian of the summed variance; with
    ``exact_dark`` the pixels below :data:`GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS` e⁻ draw exact Poisson
    counts instead, as :meth:`Sensor.capture` does). ``scratch``: a buffer of ``q``'s shape.
    Draws: the normals of ``q`` (:func:`~svblur.sensor.normals.standard_normal_`), then the dark
    pixels' counts and read noise in flat order.
    """
    n = q.shape[0]
    per = q[0].numel() if n else 1
    flat = q.view(-1)
    dark: Tensor | None = None
    q_dark: Tensor | None = None
    if exact_dark:
        # q·g < 25 e⁻: exact counts where the Gaussian would be visibly wrong (the darkest pixels);
        # the per-sample minimum first (one reduction) spares the scan where no pixel is that dark
        limit = consts.inv_gain * GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS
        if n and bool((q.amin(dim=tuple(range(1, q.ndim)), keepdim=True) < limit).any()):
            found = torch.nonzero(torch.lt(q, limit).view(-1)).view(-1)
            if found.numel():
                dark, q_dark = found, flat[found]
    # one per-sample operand per pass: torch's CPU loops vectorise a broadcast scalar only when it is
    # the sole one (two of them, as in addcmul(read_var, q, inv_gain), run ~10x slower)
    z = standard_normal_(scratch, generator=generator, method=normals)
    sd = torch.mul(q, consts.inv_gain).add_(consts.read_var).sqrt_()
    q.addcmul_(sd, z).add_(consts.black).round_().clamp_min_(0)
    torch.minimum(q, consts.top, out=q)
    if dark is not None and q_dark is not None:
        sample = torch.div(dark, per, rounding_mode="floor")
        g = consts.gain.expand(n, *consts.gain.shape[1:]).reshape(n)[sample]
        sd = consts.read_sd.expand(n, *consts.read_sd.shape[1:]).reshape(n)[sample]
        counts = torch.poisson(q_dark * g, generator=generator)
        counts.addcmul_(sd, standard_normal(counts.shape, generator=generator, dtype=q.dtype, device=q.device,
                                            method=normals))
        black = consts.black.expand(n, *consts.black.shape[1:]).reshape(n)[sample]
        top = consts.top.expand(n, *consts.top.shape[1:]).reshape(n)[sample]
        flat[dark] = torch.minimum(counts.div_(g).add_(black).round_().clamp_min_(0), top)
    return q


def _rows(per_sample: Tensor, start: int, count: int) -> Tensor:
    """Samples ``start:start + count`` of a per-sample ``[B, 1, 1, 1]`` tensor (a ``[1, ...]`` one as it is)."""
    return per_sample if per_sample.shape[0] == 1 else per_sample[start:start + count]



class DevelopConstants(NamedTuple):
    """Per-sample constants of :func:`gaussian_developed_`, each ``[B, 1, 1, 1]`` (or ``[1, 1, 1, 1]``):
    ``read_var`` (read noise, e⁻², input-referred), ``inv_gain`` (DN/e⁻), ``black`` (DN), ``low``
    (``−black``) and ``high`` (the top code minus black, DN), ``develop`` (scene units per DN: gain over
    the electrons per unit), ``read_sd`` (e⁻ rms)."""

    read_var: Tensor
    inv_gain: Tensor
    black: Tensor
    low: Tensor
    high: Tensor
    develop: Tensor
    read_sd: Tensor

    def rows(self, start: int, count: int) -> DevelopConstants:
        """The constants of samples ``start:start + count``."""
        return DevelopConstants(*(_rows(t, start, count) for t in self))


def gaussian_developed_(q: Tensor, consts: DevelopConstants, *, normals: Tensor, scratch: Tensor,
                        generator: torch.Generator | None = None, integer_black: bool = True,
                        dark_generator: torch.Generator | None = None, clip_low: bool = True,
                        clip_high: bool = True, words: Tensor | None = None,
                        index: Tensor | None = None) -> Tensor:
    r"""A capture developed back to scene units, from the expected electrons ``q`` (>= 0), in place.

    .. math::

        v = \Big(\operatorname{clip}\big(\operatorname{round}(e/g + b),\ 0,\ \text{top}\big) - b\Big)
            \cdot \frac{g}{P}, \qquad e = \bar e + \sqrt{\bar e + \sigma_r^2}\; z,

    one standard normal ``z`` per pixel (:func:`~svblur.sensor.normals.standard_normal_`,
    ``"inverse_cdf"``, into ``normals``): shot and read noise as the heteroscedastic Gaussian of the
    Poisson–Gaussian's mean and variance (Foi et al. 2008), the model of
    :meth:`Sensor.capture` with ``shot_noise="gaussian"``; the raw DN is that of the capture, ``v`` is
    :meth:`Sensor.develop`'s value of it. Worked in electrons so that the noise passes take no per-sample
    operand (torch's CPU loops vectorise one broadcast operand per pass, ~10x slower with two). With
    ``integer_black`` (every sample's black level an integer) ``round(y + b) − b = round(y)`` exactly
    and the black level never enters. ``dark_generator``: the pixels below
    :data:`GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS` e⁻ draw exact Poisson counts plus Gaussian read noise from
    it instead (``shot_noise="auto"``; a separate stream, so the other pixels' noise is the same in both
    modes). ``scratch``, ``normals``: buffers of ``q``'s shape. ``clip_low``/``clip_high``: ``False``
    skips a clip that :func:`clip_bounds_hold` shows cannot act (the normals are bounded). ``words``,
    ``index``: the normals' scratch (:func:`~svblur.sensor.normals.standard_normal_`).
    """
    flat = q.view(-1)
    dark: Tensor | None = None
    q_dark: Tensor | None = None
    n = q.shape[0]
    if dark_generator is not None and n and bool(q.amin() < GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS):
        found = torch.nonzero(torch.lt(flat, GAUSSIAN_SHOT_NOISE_MIN_ELECTRONS)).view(-1)
        dark, q_dark = found, flat[found]
    z = standard_normal_(normals, generator=generator, method="inverse_cdf", words=words, index=index)
    sd = torch.add(q, consts.read_var, out=scratch).sqrt_()
    q.addcmul_(sd, z)
    if dark is not None and q_dark is not None:
        per = q[0].numel()
        sample = torch.div(dark, per, rounding_mode="floor")
        read_sd = consts.read_sd.expand(n, *consts.read_sd.shape[1:]).reshape(n)[sample]
        counts = torch.poisson(q_dark, generator=dark_generator)
        flat[dark] = counts.addcmul_(read_sd, standard_normal(counts.shape, generator=dark_generator,
                                                              dtype=q.dtype, device=q.device))
    q.mul_(consts.inv_gain)
    if integer_black:
        q.round_()
    else:
        q.add_(consts.black).round_().sub_(consts.black)
    if clip_low:
        torch.maximum(q, consts.low, out=q)
    if clip_high:
        torch.minimum(q, consts.high, out=q)
    return q.mul_(consts.develop)


@functools.lru_cache(maxsize=1)
def _normal_bound() -> float:
    """An upper bound of ``|z|`` for the inverse-CDF normals (the table's last entry, 4.32), in float32 or
    float64 (float32 rounds it up by ~2e-7)."""
    return max(float(normal_quantile_table(dt).abs().max()) for dt in (torch.float32, torch.float64)) * (1 + 1e-6)


def clip_bounds_hold(read_var: float, gain: float, black: float, high: float, max_electrons: float | None,
                     ) -> tuple[bool, bool]:
    r"""Whether :func:`gaussian_developed_`'s clips at 0 DN and at the top code provably never act on a
    sample: ``(low, high)``. The inverse-CDF normals are bounded, :math:`|z| \le z_{\max}` (4.32), so
    :math:`ar e + \sqrt{ar e + \sigma_r^2}\,z` is at least
    :math:`\min_{ar e \ge 0} (ar e - z_{\max}\sqrt{ar e + \sigma_r^2})` (:math:`-z_{\max}^2/4 -
    \sigma_r^2` where :math:`\sigma_r^2 \le z_{\max}^2/4`, else :math:`-z_{\max}\sigma_r`: an exact count
    plus its read noise is too) and at most :math:`ar e_{\max} + z_{\max}\sqrt{ar e_{\max} +
    \sigma_r^2}`. With a margin of one DN. ``max_electrons`` None: the top is not bounded (exact
    Poisson counts have no upper bound)."""
    z = _normal_bound()
    low_e = -z * z / 4 - read_var if read_var <= z * z / 4 else -z * math.sqrt(read_var)
    low_ok = low_e / gain >= -black + 1
    high_ok = max_electrons is not None and (max_electrons + z * math.sqrt(max_electrons + read_var)) / gain <= high - 1
    return low_ok, high_ok


def dn_distribution(sensor: Sensor, mean_electrons: float, iso: float | None = None, *,
                    shot_noise: str = "poisson") -> tuple[Tensor, Tensor]:
    r"""The exact distribution of one pixel's raw DN: ``(codes, probabilities)``, float64.

    A pixel of ``mean_electrons`` expected e⁻ (no fixed pattern or dark current; far below the full
    well) at ``iso``: its electrons ``e`` are ``"poisson"``: a Poisson count plus Gaussian read noise
    (:meth:`Sensor.capture`'s exact model), or ``"gaussian"``: one Gaussian of the same mean and
    variance, :math:`\mathcal N(\bar e, \bar e + \sigma_r^2)` (``RandomSensor``'s default); the code is
    :math:`\operatorname{clip}(\operatorname{round}(e/g + b), 0, 2^{\text{bits}} - 1)`, so code ``d``
    collects :math:`e \in [(d - b - \tfrac12)g, (d - b + \tfrac12)g)` (the end codes their tails):

    .. math::

        P(d) = \sum_k \frac{\bar e^k e^{-\bar e}}{k!}
              \Big[\Phi\big(\tfrac{u_d - k}{\sigma_r}\big) - \Phi\big(\tfrac{l_d - k}{\sigma_r}\big)\Big]
        \quad\text{or}\quad
        \Phi\big(\tfrac{u_d - \bar e}{s}\big) - \Phi\big(\tfrac{l_d - \bar e}{s}\big),\ s^2 = \bar e + \sigma_r^2,

    with the input-referred read noise :math:`\sigma_r` (:meth:`Sensor.read_noise_electrons`). The codes
    span the mean ± 12 standard deviations (clipped to the ADC's range); the probabilities sum to 1.
    Used to measure what the Gaussian shot noise changes (``docs/sensor.md``).
    """
    check_choice("shot_noise", shot_noise, ("poisson", "gaussian"))
    lam = _nonneg("mean_electrons", mean_electrons)
    g = sensor.gain_at(iso)
    sigma = sensor.read_noise_electrons(iso)
    sd = math.sqrt(lam + sigma * sigma)
    b = sensor.black_level
    lo_code = max(0, math.floor((lam - 12 * sd - 1) / g + b))
    hi_code = min(sensor.max_code, math.ceil((lam + 12 * sd + 1) / g + b))
    codes = torch.arange(lo_code, hi_code + 1, dtype=torch.float64)
    lower = (codes - b - 0.5) * g
    upper = (codes - b + 0.5) * g
    lower[0] = -math.inf if lo_code == 0 else lower[0]
    upper[-1] = math.inf if hi_code == sensor.max_code else upper[-1]

    def mass(centre: Tensor, scale: float) -> Tensor:  # P(l <= e < u) for e ~ N(centre, scale²), per code
        if scale == 0:
            return ((centre >= lower) & (centre < upper)).to(torch.float64)
        return torch.special.ndtr((upper - centre) / scale) - torch.special.ndtr((lower - centre) / scale)

    if shot_noise == "gaussian":
        p = mass(torch.tensor(lam, dtype=torch.float64), sd)
    else:
        k = torch.arange(0, math.ceil(lam + 12 * math.sqrt(lam) + 12) + 1, dtype=torch.float64)
        weights = torch.exp(k * math.log(lam) - lam - torch.lgamma(k + 1)) if lam > 0 else (k == 0).double()
        p = (weights[:, None] * mass(k[:, None], sigma)).sum(0)
    # the tails beyond ±12 sd (< 1e-30) are left out: normalised, the distribution sums to one
    return codes, p / p.sum()
