"""``RandomSensor``: a camera's noise and mosaic as a kornia augmentation, per sample.

It follows :class:`~svblur.RandomLensBlur` in an ``AugmentationSequential``, so the noise is added
after the blur (shot noise follows the blurred image). Each sample draws a camera (from a pool of
sensors or camera profiles), an ISO and an exposure; the image is taken as linear scene values
with 1 the exposure that just saturates at that ISO (``exposure`` scales it), turned into
expected electrons, captured (:meth:`Sensor.capture`) and developed back to the input's scale
(black level subtracted, divided by the same electrons-per-unit, demosaicked for a CFA sensor).
Every draw takes the layer's generator; ``aug(x, params=aug._params)`` replays a call
bit-identically (the noise seed is one of the parameters).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from kornia.augmentation import IntensityAugmentationBase2D
from torch import Tensor

from .._checks import check_choice, check_generator, check_has_data, check_sequence, compute_dtype, require_finite_float
from .cameras import camera_sensor
from .mosaic import (
    DEMOSAIC_METHODS,
    _bilinear,
    _bilinear_phase_terms,
    _bilinear_phases_into,
    _mosaic_planes_into,
    _mosaic_row_weights,
    _mosaic_rows_into,
    _mosaic_scaled_into,
    _phase_rows,
    _PlanesDemosaic,
    _RowsDemosaic,
    _scaled_phase_terms,
    demosaic,
    mosaic,
)
from .noise import (
    GAUSSIAN_BLOCK_PIXELS,
    CaptureConstants,
    DevelopConstants,
    Sensor,
    clip_bounds_hold,
    gaussian_developed_,
    gaussian_dn_,
)
from .normals import NORMAL_GENERATORS

__all__ = ["RandomSensor", "NOISE_VERSIONS", "DEFAULT_NOISE_VERSION", "AUGMENT_SHOT_NOISE"]

_MAX_SEED = 2**62
#: Pixels per piece of the fused path's demosaic (smaller than the capture's chunks: its neighbour
#: sums and three output planes must stay in the cache; no draws, so the stream does not depend on it).
_DEMOSAIC_BLOCK_PIXELS: int = 1 << 17
#: Pixels per chunk of samples of noise version 3's fused path: large enough that torch's dispatch of the
#: ~50 calls per chunk stays small (L2-sized chunks lose more to it than they gain in cache; measured best
#: at 2^19 on a 32 x 256² batch). The draws do not depend on it: the normals are drawn in sample order,
#: the exact dark counts from their own generator in pixel order.
_PLANAR_BLOCK_PIXELS: int = 1 << 19
#: Pixels per chunk of samples of noise version 4 (the mosaic, the noise and the demosaic at full
#: resolution). The draws do not depend on it (the normals in sample order, a chunk a multiple of 4 of
#: them). Measured on a 32 x 256² batch at load ~5 (thread CPU time, medians of 25): 2^17 / 2^18 / 2^19
#: pixels per chunk cost 1.25 / 1.07 / 1.00 (the dispatch of ~25 calls per chunk against the cache).
_ROWS_BLOCK_PIXELS: int = 1 << 19
#: ``params["noise_version"]``: how the noise of a call is drawn from its ``noise_seed``. 1: each
#: camera's samples through :meth:`Sensor.capture` with ``torch.randn`` normals (the stream before
#: the version field; parameters without the field replay so); 2: one fused pass per chunk of samples
#: (mosaic, capture, develop, demosaic at full resolution) with inverse-CDF normals from 16-bit uniforms
#: (:mod:`svblur.sensor.normals`), exact counts below 25 e⁻; 3: the fused pass on the four CFA phase
#: planes, in electrons, with the shot noise of ``params["shot_noise"]`` (:data:`AUGMENT_SHOT_NOISE`);
#: 4 (``normals="inverse_cdf"``, the default): the same model and shot noise, the fused pass on the
#: mosaic in the image's own layout (the normals drawn in raster order of the mosaic, sample after
#: sample; any size >= 2). Versions 1 to 3 replay bit for bit.
NOISE_VERSIONS: dict[int, str] = {1: "randn", 2: "inverse_cdf", 3: "inverse_cdf_planes", 4: "inverse_cdf_rows"}
#: The version ``RandomSensor(normals="inverse_cdf")`` draws (version 3 before this release).
DEFAULT_NOISE_VERSION: int = 4
#: ``RandomSensor(shot_noise=...)`` and its code in ``params["shot_noise"]`` (noise versions 3 and 4):
#: ``"gaussian"`` (0; the default) one heteroscedastic Gaussian N(ē, ē + σ_r²) per pixel; ``"auto"``
#: (1) exact Poisson counts below 25 e⁻ as :meth:`Sensor.capture` draws them, the Gaussian above.
AUGMENT_SHOT_NOISE: dict[int, str] = {0: "gaussian", 1: "auto"}
#: Xor-ed into the noise seed for the generator of versions 3 and 4's exact dark-pixel counts.
_DARK_SEED_SALT: int = 0x2545F4914F6CDD1D


def _range(name: str, value: Any, *, positive: bool) -> tuple[float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        lo = hi = require_finite_float(name, value, positive=positive)
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        lo, hi = (require_finite_float(f"{name}[{i}]", v, positive=positive) for i, v in enumerate(value))
    else:
        raise TypeError(f"{name} must be a number or a pair (low, high), got {value!r}")
    if lo > hi:
        raise ValueError(f"{name} must have low <= high, got {value!r}")
    return lo, hi


class _ElectronPlan(NamedTuple):
    """The per-sample constants of noise versions 3 and 4 (the capture and develop in electrons) for one
    group of samples that share a CFA, and the chunk step both versions run on them."""

    cfa: str
    gain: list[float]
    read_e: list[float]
    black: list[float]
    top: list[int]
    consts: DevelopConstants
    to_e: Tensor  # [N, 1, 1, 1]: scene value -> expected electrons
    integer_black: bool
    dark_gen: torch.Generator | None

    def develop_(self, q: Tensor, i: int, m: int, gen: torch.Generator, normals: Tensor, scratch: Tensor,
                 words: Tensor, index: Tensor) -> None:
        """Samples ``i .. i+m`` of the group, their expected electrons ``q`` (in place): the finiteness
        check, the clip at 0 only where a value is negative, the clips at the codes' ends only where
        they can bind (:func:`clip_bounds_hold`), then :func:`gaussian_developed_`."""
        lo, hi = torch.aminmax(q)  # one reduction: finiteness, and the clip at 0 only where it is needed
        if not (bool(torch.isfinite(lo)) and bool(torch.isfinite(hi))):
            raise ValueError("the input must be finite (linear scene values)")
        if float(lo) < 0:
            q.clamp_min_(0)
        q_max = None if self.dark_gen is not None else max(float(hi), 0.0)
        holds = [clip_bounds_hold(self.read_e[k] ** 2, self.gain[k], self.black[k], self.top[k] - self.black[k],
                                  q_max) for k in range(i, i + m)]
        gaussian_developed_(q, self.consts.rows(i, m), normals=normals, scratch=scratch, generator=gen,
                            integer_black=self.integer_black, dark_generator=self.dark_gen,
                            clip_low=not all(h[0] for h in holds), clip_high=not all(h[1] for h in holds),
                            words=words, index=index)


class RandomSensor(IntensityAugmentationBase2D):
    """Sensor noise (shot, read, fixed pattern, quantisation, clipping) and the colour mosaic, per sample.

    Parameters
    ----------
    sensors : Sensor, str, or sequence of them
        The cameras to draw from: :class:`Sensor` objects or camera profile names
        (:data:`svblur.sensor.CAMERAS`); each sample picks one uniformly. Default: all profiles.
    iso : float or (low, high)
        ISO speed; a pair draws it log-uniformly per sample (default ``(100, 6400)``).
    exposure : float or (low, high)
        Relative exposure, > 0: the scene value 1 gives ``exposure`` times the saturation signal at
        the drawn ISO (1 = just saturating; 0.25 = two stops under). A pair draws it log-uniformly.
    demosaic : {"bilinear", "malvar"}
        How a CFA sensor's mosaic is turned back into RGB.
    normals : {"inverse_cdf", "randn"}
        The noise's normal generator, stored with the draw as ``params["noise_version"]``
        (:data:`NOISE_VERSIONS`): ``"inverse_cdf"`` (default; version 4: 16 random bits per normal
        through the normal's quantile table, and one fused pass per chunk of samples on the mosaic)
        or ``"randn"`` (version 1, the stream of earlier releases: their seeds replay bit for bit).
        Stored parameters of versions 2 and 3 replay with the code that drew them.
    shot_noise : {"gaussian", "auto"}, optional
        Versions 3 and 4's shot noise, stored as ``params["shot_noise"]`` (:data:`AUGMENT_SHOT_NOISE`):
        ``"gaussian"`` (default with ``"inverse_cdf"``): one draw of N(ē, ē + σ_r²) per pixel, the
        Poisson–Gaussian's mean and variance exactly (the model of Foi et al. 2008 and of Brooks et
        al. 2019 for training data; ``docs/sensor.md`` measures what it changes); ``"auto"``: exact
        Poisson counts below 25 e⁻, as :meth:`Sensor.capture` draws them (the only choice, and the
        default, with ``"randn"``).
    generator : torch.Generator, optional
        Source of every draw (camera, ISO, exposure, the noise seed, the gate).
    p : float
        Probability that a sample is captured (others pass unchanged).
    same_on_batch, keepdim : bool
        kornia's options.

    Notes
    -----
    Input: linear images (BCHW) with 1 channel, or 3 (R, G, B) for a CFA sensor's mosaic; values
    above ``1/exposure`` clip. Output: same shape, dtype and device. Parameters of the last call are
    in ``self._params``: ``camera_index`` (long), ``iso``, ``exposure`` (float64), ``noise_seed``
    (long), ``noise_version`` (long; absent: 1), ``shot_noise`` (long, versions 3
    and 4: :data:`AUGMENT_SHOT_NOISE`), ``batch_prob``.

    Examples
    --------
    >>> import torch
    >>> aug = RandomSensor("nikon_d850", iso=(800, 3200), p=1.0, generator=torch.Generator().manual_seed(0))
    >>> x = torch.rand(2, 3, 32, 32)
    >>> y = aug(x)
    >>> torch.equal(aug(x, params=aug._params), y), y.shape
    (True, torch.Size([2, 3, 32, 32]))
    """

    def __init__(
        self,
        sensors: Sensor | str | Sequence[Sensor | str] | None = None,
        iso: float | tuple[float, float] = (100.0, 6400.0),
        exposure: float | tuple[float, float] = 1.0,
        *,
        demosaic: str = "bilinear",
        normals: str = "inverse_cdf",
        shot_noise: str | None = None,
        generator: torch.Generator | None = None,
        p: float = 1.0,
        same_on_batch: bool = False,
        keepdim: bool = False,
    ) -> None:
        p = require_finite_float("p", p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        super().__init__(p=p, same_on_batch=same_on_batch, keepdim=keepdim)
        from .cameras import CAMERAS

        items: Sequence[Sensor | str]
        if sensors is None:
            items = CAMERAS
        elif isinstance(sensors, (Sensor, str)):
            items = (sensors,)
        else:
            items = tuple(check_sequence("sensors", sensors, "svblur.Sensor or camera names"))
        if not items:
            raise ValueError("sensors must name at least one sensor")
        self.sensors: tuple[Sensor, ...] = tuple(
            s if isinstance(s, Sensor) else camera_sensor(s) if isinstance(s, str) else _bad_sensor(s) for s in items)
        self.iso_range = _range("iso", iso, positive=True)
        self.exposure_range = _range("exposure", exposure, positive=True)
        self.demosaic = check_choice("demosaic", demosaic, DEMOSAIC_METHODS)
        self.normals = check_choice("normals", normals, NORMAL_GENERATORS)
        self.noise_version = 1 if self.normals == "randn" else DEFAULT_NOISE_VERSION
        if shot_noise is None:
            shot_noise = "auto" if self.normals == "randn" else "gaussian"
        self.shot_noise = check_choice("shot_noise", shot_noise, tuple(AUGMENT_SHOT_NOISE.values()))
        if self.normals == "randn" and self.shot_noise != "auto":
            raise ValueError('shot_noise must be "auto" with normals="randn" (noise version 1 draws exact counts '
                             f"below 25 e-), got {shot_noise!r}")
        self.generator = check_generator("generator", generator)

    # -- parameters -------------------------------------------------------------------------
    def _rand(self, n: int) -> Tensor:
        g = self.generator
        return torch.rand(n, generator=g, device=g.device if g is not None else "cpu", dtype=torch.float64).cpu()

    def _loguniform(self, lohi: tuple[float, float], n: int) -> Tensor:
        lo, hi = lohi
        if lo == hi:
            return torch.full((n,), lo, dtype=torch.float64)
        return torch.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * self._rand(n))

    def generate_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        b = int(batch_shape[0])
        m = 1 if self.same_on_batch and b > 0 else b
        cam = torch.floor(self._rand(m) * len(self.sensors)).long().clamp_(max=len(self.sensors) - 1)
        iso = self._loguniform(self.iso_range, m)
        expo = self._loguniform(self.exposure_range, m)
        g = self.generator
        seed = torch.randint(_MAX_SEED, (1,), generator=g, device=g.device if g is not None else "cpu").cpu()
        if m != b:
            cam, iso, expo = cam.expand(b).clone(), iso.expand(b).clone(), expo.expand(b).clone()
        params = {"camera_index": cam, "iso": iso, "exposure": expo, "noise_seed": seed,
                  "noise_version": torch.tensor([self.noise_version], dtype=torch.long)}
        if self.noise_version >= 3:
            code = next(k for k, v in AUGMENT_SHOT_NOISE.items() if v == self.shot_noise)
            params["shot_noise"] = torch.tensor([code], dtype=torch.long)
        return params

    def forward_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        b = int(batch_shape[0])
        if self.p == 1.0:
            gate = torch.ones(b)
        elif self.same_on_batch:
            gate = (self._rand(1) < self.p).float().expand(b).clone()
        else:
            gate = (self._rand(b) < self.p).float()
        params = self.generate_parameters(batch_shape)
        params["batch_prob"] = gate
        params["forward_input_shape"] = torch.tensor(tuple(batch_shape), dtype=torch.long)
        return params

    # -- the capture --------------------------------------------------------------------------
    def apply_transform(self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any],
                        transform: Tensor | None = None) -> Tensor:
        check_has_data("input", input)
        b = input.shape[0]
        for k in ("camera_index", "iso", "exposure", "noise_seed"):
            if k not in params:
                raise ValueError(f"params is missing {k!r}; expected camera_index, iso, exposure, noise_seed")
        cam, iso, expo = params["camera_index"].long().cpu(), params["iso"].cpu(), params["exposure"].cpu()
        if cam.numel() != b:
            raise ValueError(f"params were drawn for a batch of {cam.numel()}, the input has {b}")
        gate = params.get("batch_prob")
        active = torch.ones(b, dtype=torch.bool) if gate is None else gate.detach().cpu().reshape(-1) > 0.5
        gen = torch.Generator(device=input.device).manual_seed(int(params["noise_seed"].reshape(-1)[0]))
        version = int(params["noise_version"].reshape(-1)[0]) if "noise_version" in params else 1
        if version not in NOISE_VERSIONS:
            raise ValueError(f"params['noise_version'] must be one of {sorted(NOISE_VERSIONS)}, got {version}")
        shot = "auto"
        if version >= 3:
            code = int(params["shot_noise"].reshape(-1)[0]) if "shot_noise" in params else 0
            if code not in AUGMENT_SHOT_NOISE:
                raise ValueError(f"params['shot_noise'] must be one of {sorted(AUGMENT_SHOT_NOISE)} "
                                 f"({AUGMENT_SHOT_NOISE}), got {code}")
            shot = AUGMENT_SHOT_NOISE[code]
        out: Tensor | None = None
        # one pass per CFA (the profiles share RGGB): mosaic the batch once, capture each camera's samples,
        # develop them together, demosaic once; every step after the mosaic runs on one channel per pixel
        for cfa in dict.fromkeys(s.cfa for s in self.sensors):
            group = [ci for ci, s in enumerate(self.sensors) if s.cfa == cfa]
            sel = torch.isin(cam, torch.tensor(group)) & active
            if not bool(sel.any()):
                continue
            whole = bool(sel.all())
            idx = torch.nonzero(sel).reshape(-1)
            dark_seed = int(params["noise_seed"].reshape(-1)[0]) ^ _DARK_SEED_SALT if shot == "auto" else None
            if version == 4 and self._fuses(input, group, rows=True):
                img = self._capture_rows(input, None if whole else idx, cam[idx], iso[idx], expo[idx], gen,
                                         dark_seed=dark_seed)
            elif version == 3 and self._fuses(input, group, planes=True):
                img = self._capture_planes(input, None if whole else idx, cam[idx], iso[idx], expo[idx], gen,
                                           dark_seed=dark_seed)
            elif version == 2 and self._fuses(input, group):
                img = self._capture_fused(input, None if whole else idx, cam[idx], iso[idx], expo[idx], gen)
            else:
                img = self._capture_group(input, None if whole else idx, cam[idx], iso[idx], expo[idx], gen,
                                          normals="randn" if version == 1 else "inverse_cdf",
                                          shot_noise="gaussian" if version >= 3 and shot == "gaussian" else "auto")
            if whole:
                return img.to(input.dtype)
            if out is None:
                out = input.clone()
            out.index_copy_(0, idx.to(input.device), img.to(input.dtype))
        return input if out is None else out

    def _fuses(self, x: Tensor, group: list[int], *, planes: bool = False, rows: bool = False) -> bool:
        """Whether the fused capture (:meth:`_capture_fused`; :meth:`_capture_planes` with ``planes``,
        which needs an even width too; :meth:`_capture_rows` with ``rows``, any height) covers these
        sensors and this input: a CFA, RGB input of even height (>= 2) and width >= 2, the bilinear
        demosaic, a float32/64 input, no fixed pattern or dark current."""
        h, w = x.shape[-2:]
        if planes and w % 2:
            return False
        return (self.sensors[group[0]].cfa is not None and x.shape[1] == 3 and (rows or h % 2 == 0)
                and h >= 2 and w >= 2
                and self.demosaic == "bilinear" and compute_dtype(x.dtype) == x.dtype
                and all(self.sensors[c].prnu == 0 and self.sensors[c].dsnu == 0 and self.sensors[c].dark_current == 0
                        for c in group))

    def _capture_fused(self, x: Tensor, idx: Tensor | None, cam: Tensor, iso: Tensor, exposure: Tensor,
                       gen: torch.Generator) -> Tensor:
        """:meth:`_capture_group` in one pass per chunk of samples that stays in the CPU's cache: the
        mosaic scaled to expected DN, the capture (:func:`~svblur.sensor.noise.gaussian_dn_`, inverse-CDF
        normals), and the bilinear demosaic with the develop folded into its weights; every sample with
        its own camera and ISO (no per-camera passes). Noise version 2."""
        sensors = [self.sensors[int(c)] for c in cam]
        cfa = sensors[0].cfa
        assert cfa is not None
        n, h, w = cam.numel(), x.shape[-2], x.shape[-1]
        gain = [s.gain_at(float(v)) for s, v in zip(sensors, iso, strict=True)]
        read_dn = [s.read_noise_dn(float(v)) for s, v in zip(sensors, iso, strict=True)]
        black = [s.black_level for s in sensors]
        # the full well folds into the top code (rounding is monotone), as in Sensor.capture
        top = [min(round(s.full_well / g + s.black_level), s.max_code) for s, g in zip(sensors, gain, strict=True)]
        per_unit = [s.saturation_electrons(float(v)) * float(e) for s, v, e in zip(sensors, iso, exposure, strict=True)]

        def col(values: list[float]) -> Tensor:
            return torch.tensor(values, dtype=torch.float64).reshape(-1, 1, 1, 1).to(dtype=x.dtype, device=x.device)

        read_e = [r * g for r, g in zip(read_dn, gain, strict=True)]
        consts = CaptureConstants(col([1 / g for g in gain]), col([r * r for r in read_dn]), col(black),
                                  col([float(t) for t in top]), col(gain), col(read_e))
        to_dn = col([p / g for p, g in zip(per_unit, gain, strict=True)])  # scene value -> expected DN above black
        scale = col([g / p for p, g in zip(per_unit, gain, strict=True)])  # develop: DN above black -> scene value
        offset = col([-b * g / p for b, p, g in zip(black, per_unit, gain, strict=True)])
        out = x.new_empty((n, 3, h, w))
        mosaic_rows = _mosaic_row_weights(cfa, w, to_dn)
        phases = _scaled_phase_terms(_bilinear_phase_terms(cfa, w, x.dtype, x.device), scale)
        # chunks of samples: each pass reads the cache, and the ~40 passes per chunk stay few
        step = max(1, GAUSSIAN_BLOCK_PIXELS // (h * w))
        sub = max(1, _DEMOSAIC_BLOCK_PIXELS // (h * w))
        q_buf = x.new_empty((min(step, n), 1, h, w))
        scratch = torch.empty_like(q_buf)
        for i in range(0, n, step):
            m = min(step, n - i)
            xc = x[i:i + m] if idx is None else x.index_select(0, idx[i:i + m].to(x.device))
            q = q_buf[:m]
            rows = tuple(tuple((c, wc[i:i + m]) for c, wc in row) for row in mosaic_rows)
            _mosaic_scaled_into(xc, (rows[0], rows[1]), q)
            if not bool(torch.isfinite(q.sum())):
                raise ValueError("the input must be finite (linear scene values)")
            q.clamp_min_(0)
            gaussian_dn_(q, consts.rows(i, m), scratch=scratch[:m], generator=gen, normals="inverse_cdf")
            # the demosaic's neighbour sums and output rows stay in the cache in smaller pieces
            for k in range(0, m, sub):
                e = min(k + sub, m)
                _bilinear_phases_into(q[k:e], _phase_rows(phases, i + k, e - k), out[i + k:i + e],
                                      offset=offset[i + k:i + e])
        return out

    def _electron_plan(self, x: Tensor, cam: Tensor, iso: Tensor, exposure: Tensor,
                       dark_seed: int | None) -> _ElectronPlan:
        """The per-sample constants of noise versions 3 and 4 (:class:`_ElectronPlan`), on ``x``'s dtype
        and device; ``dark_seed``: the exact dark-pixel counts' generator (``shot_noise="auto"``)."""
        sensors = [self.sensors[int(c)] for c in cam]
        cfa = sensors[0].cfa
        assert cfa is not None
        gain = [s.gain_at(float(v)) for s, v in zip(sensors, iso, strict=True)]
        read_e = [s.read_noise_dn(float(v)) * g for s, v, g in zip(sensors, iso, gain, strict=True)]
        black = [s.black_level for s in sensors]
        # the full well folds into the top code (rounding is monotone), as in Sensor.capture
        top = [min(round(s.full_well / g + s.black_level), s.max_code) for s, g in zip(sensors, gain, strict=True)]
        per_unit = [s.saturation_electrons(float(v)) * float(e) for s, v, e in zip(sensors, iso, exposure, strict=True)]

        def col(values: list[float]) -> Tensor:
            return torch.tensor(values, dtype=torch.float64).reshape(-1, 1, 1, 1).to(dtype=x.dtype, device=x.device)

        consts = DevelopConstants(col([r * r for r in read_e]), col([1 / g for g in gain]), col(black),
                                  col([-b for b in black]), col([t - b for t, b in zip(top, black, strict=True)]),
                                  col([g / p for g, p in zip(gain, per_unit, strict=True)]), col(read_e))
        dark_gen = None if dark_seed is None else torch.Generator(device=x.device).manual_seed(dark_seed)
        return _ElectronPlan(cfa, gain, read_e, black, top, consts, col(per_unit),
                             all(float(b).is_integer() for b in black), dark_gen)

    def _capture_planes(self, x: Tensor, idx: Tensor | None, cam: Tensor, iso: Tensor, exposure: Tensor,
                        gen: torch.Generator, dark_seed: int | None) -> Tensor:
        """Noise version 3: :meth:`_capture_group` in one pass per chunk of samples on the four CFA phase
        planes (quarter-size, contiguous): the mosaic as the planes scaled to expected electrons
        (:func:`~svblur.sensor.mosaic._mosaic_planes_into`), the capture and develop in electrons
        (:func:`~svblur.sensor.noise.gaussian_developed_`), the bilinear demosaic by pair means on the
        planes, interleaved into the output (:class:`~svblur.sensor.mosaic._PlanesDemosaic`).
        Every sample keeps its own camera and ISO. The normals are drawn chunk after chunk in sample
        order (a chunk holds a multiple of 4 values, so the stream is that of one draw over the batch);
        ``dark_seed``: the exact dark-pixel counts' generator (``shot_noise="auto"``), else none."""
        plan = self._electron_plan(x, cam, iso, exposure, dark_seed)
        cfa, to_e = plan.cfa, plan.to_e
        n, h, w = cam.numel(), x.shape[-2], x.shape[-1]
        out = x.new_empty((n, 3, h, w))
        step = max(1, _PLANAR_BLOCK_PIXELS // (h * w))
        m0 = min(step, n)
        q_buf = x.new_empty((m0, 4, h // 2, w // 2))
        normals, scratch = torch.empty_like(q_buf), torch.empty_like(q_buf)
        words = torch.empty((q_buf.numel() + 3) // 4, dtype=torch.int64, device=x.device)
        index = torch.empty(q_buf.numel(), dtype=torch.int32, device=x.device)
        work = x.new_empty((m0, 6, h // 2, w // 2))
        demosaic_chunk = _PlanesDemosaic(q_buf, cfa, work, out)
        for i in range(0, n, step):
            m = min(step, n - i)
            xc = x[i:i + m] if idx is None else x.index_select(0, idx[i:i + m].to(x.device))
            q = q_buf[:m]
            _mosaic_planes_into(xc, cfa, to_e[i:i + m], q)
            plan.develop_(q, i, m, gen, normals[:m], scratch[:m], words, index)
            demosaic_chunk.run(i, m)
        return out

    def _capture_rows(self, x: Tensor, idx: Tensor | None, cam: Tensor, iso: Tensor, exposure: Tensor,
                      gen: torch.Generator, dark_seed: int | None) -> Tensor:
        """Noise version 4: :meth:`_capture_group` in one pass per chunk of samples on the mosaic in the
        image's own layout: the mosaic scaled to expected electrons by one ``lerp`` per row phase
        (:func:`~svblur.sensor.mosaic._mosaic_rows_into`), the capture and develop in electrons
        (:func:`~svblur.sensor.noise.gaussian_developed_`, as version 3), the bilinear demosaic at full
        resolution, each output row written once (:class:`~svblur.sensor.mosaic._RowsDemosaic`, in the
        noise's spent buffers). Every sample keeps its own camera and ISO. The normals are drawn chunk
        after chunk in sample order, raster order within a sample (a chunk holds a multiple of 4 of them,
        so the stream is that of one draw over the batch: ``standard_normal((n, 1, H, W))``);
        ``dark_seed``: the exact dark-pixel counts' generator (``shot_noise="auto"``), else none."""
        plan = self._electron_plan(x, cam, iso, exposure, dark_seed)
        cfa, to_e = plan.cfa, plan.to_e
        n, h, w = cam.numel(), x.shape[-2], x.shape[-1]
        out = x.new_empty((n, 3, h, w))
        # a chunk of a multiple of 4 normals (whole 64-bit words): the stream does not depend on the chunks
        quad = 4 // math.gcd(h * w, 4)
        step = max(quad, _ROWS_BLOCK_PIXELS // (h * w) // quad * quad)
        m0 = min(step, n)
        q_buf = x.new_empty((m0, 1, h, w))  # [M, 1, H, W]: the per-sample constants are [M, 1, 1, 1]
        normals, scratch = torch.empty_like(q_buf), torch.empty_like(q_buf)
        words = torch.empty((q_buf.numel() + 3) // 4, dtype=torch.int64, device=x.device)
        index = torch.empty(q_buf.numel(), dtype=torch.int32, device=x.device)
        demosaic_chunk = _RowsDemosaic(q_buf[:, 0], normals[:, 0], scratch[:, 0], cfa, out)  # in the spent buffers
        for i in range(0, n, step):
            m = min(step, n - i)
            xc = x[i:i + m] if idx is None else x.index_select(0, idx[i:i + m].to(x.device))
            q = q_buf[:m]
            _mosaic_rows_into(xc, cfa, to_e[i:i + m], q[:, 0])
            plan.develop_(q, i, m, gen, normals[:m], scratch[:m], words, index)
            demosaic_chunk.run(i, m)
        return out

    def _capture_group(self, x: Tensor, idx: Tensor | None, cam: Tensor, iso: Tensor, exposure: Tensor,
                       gen: torch.Generator, normals: str = "randn", shot_noise: str = "auto") -> Tensor:
        """Scene values -> expected electrons -> raw -> the input's scale (demosaicked), for the samples
        ``idx`` of ``x`` (``None``: all), whose sensors share one CFA; ``cam``/``iso``/``exposure`` per sample."""
        first = self.sensors[int(cam[0])]
        cfa = first.cfa
        channels = x.shape[1]
        if cfa is not None and channels not in (1, 3):
            raise ValueError(f"a CFA sensor needs 1- or 3-channel images, got {channels} channels")
        dt = compute_dtype(x.dtype)
        if cfa is not None and channels == 3:
            # sample first (one read of the kept pixels); then pick the group's samples on one channel
            m = mosaic(x, cfa, check_finite=False).to(dt)  # NaN/inf: refused in develop_ (its one reduction)
            m = m if idx is None else m.index_select(0, idx.to(x.device))
        else:
            m = (x if idx is None else x.index_select(0, idx.to(x.device))).to(dt, copy=True)
        n = m.shape[0]
        sensors = [self.sensors[int(c)] for c in cam]
        sat = torch.tensor([s.saturation_electrons(float(v)) for s, v in zip(sensors, iso, strict=True)],
                           dtype=torch.float64)
        per_unit = (sat * exposure).to(dtype=dt, device=x.device).reshape(-1, 1, 1, 1)
        electrons = m.clamp_min_(0).mul_(per_unit)  # our own buffer: in place
        raw = electrons if len(set(cam.tolist())) > 1 else None
        for ci in sorted(set(cam.tolist())):  # camera order, as the draws have always been taken
            sensor = self.sensors[ci]
            if raw is None:  # one camera: its capture is the batch
                raw = sensor.capture(electrons, iso=iso, generator=gen, normals=normals, shot_noise=shot_noise)
                break
            pos = torch.nonzero(cam == ci).reshape(-1).to(x.device)
            # the capture reads its electrons before the copy back overwrites them (disjoint samples)
            raw.index_copy_(0, pos, sensor.capture(electrons.index_select(0, pos), iso=iso[pos.cpu()], generator=gen,
                                                   normals=normals, shot_noise=shot_noise))
        assert raw is not None
        # develop: black level off, electrons per DN at the ISO, over the electrons per unit (per sample)
        black = torch.tensor([s.black_level for s in sensors], dtype=dt, device=x.device).reshape(-1, 1, 1, 1)
        gain = torch.tensor([s.gain_at(float(v)) for s, v in zip(sensors, iso, strict=True)], dtype=dt,
                            device=x.device).reshape(-1, 1, 1, 1)
        if cfa is not None and raw.shape[1] == 1 and self.demosaic == "bilinear" and dt == x.dtype:
            # the develop runs inside the demosaic, chunk by chunk while the chunk is in the cache
            img = _bilinear(raw, cfa, develop=(black, gain, per_unit))
            if channels == 1:
                img = img.mean(1, keepdim=True)
            assert img.shape[0] == n
            return img
        img = raw.sub_(black).mul_(gain).div_(per_unit)
        if cfa is not None and img.shape[1] == 1:
            img = demosaic(img, cfa, method=self.demosaic, check_finite=False)  # finite: made here
            if channels == 1:  # a 1-channel image through a CFA sensor keeps one channel
                img = img.mean(1, keepdim=True)
        assert img.shape[0] == n
        return img


def _bad_sensor(s: object) -> Sensor:
    raise TypeError(f"sensors must hold svblur.Sensor objects or camera names, got {type(s).__name__}")
