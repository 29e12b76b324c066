"""Random real lenses for :class:`~svblur.augmentation.RandomLensBlur`: prescriptions, defocus, aperture, colour.

``RandomLensBlur(lenses=prescription_or_list, pixel_pitch=..., sensor_shift=..., aperture_scale=...)``
draws, per sample, what makes sense for a real lens (:class:`PrescriptionPool`):

* ``prescription_index``: which prescription of the pool (uniform; always 0 for one prescription);
* ``sensor_shift`` (mm, + away from the lens): the sensor moved from where the prescription puts it,
  i.e. the last thickness ``t_k → t_k + Δz`` (:attr:`svblur.Prescription.image_distance`; call
  ``prescription.refocus()`` first to start from the paraxial focus);
* ``aperture_scale`` a (dimensionless): the aperture stopped down (a < 1) or opened (a > 1): the
  entrance-pupil diameter ``EPD → a·EPD`` (a prescription given by ``f_number``: ``N → N/a``) and the
  stop's semi-diameter ``r_stop → a·r_stop`` (a lens floating by stop size: the stop alone). The other
  semi-diameters stay, so opening a lens up vignettes as the real one does.

With ``tolerances=`` (a :class:`svblur.Tolerances` budget, ``"standard"``, or one per prescription) each sample
is a manufactured copy first: :meth:`svblur.Tolerances.apply` of errors drawn after the parameters above (so a
pool without tolerances draws what it drew before), held in the params (:data:`TOLERANCE_PARAMS`, ``[B, M]``) and
replayed from them. On the ``to_lens`` path a batch's copies of one prescription are one batched prescription
(:meth:`svblur.Tolerances.apply_batch`); decentred or tilted copies (not symmetric) need ``model="real_rays"``.

Rendering (``model=``):

* default (any :class:`~svblur.augmentation.RenderOptions` model): the per-sample prescriptions become
  the paper's lenses by :meth:`svblur.Prescription.to_lens` (Seidel sums, third order; one batched
  prescription per pool member, one ``to_lens`` call) and the batch is blurred by the batched renderer
  (:func:`svblur.augmentation.lens_blur`): exactly ``LensBlur(to_lens_lens)`` per sample;
* a real-lens model of the catalogue (:mod:`svblur.psf.registry`: ``model="real_rays"``, exact real
  rays, or ``"diffraction"``, the real exit pupil): each sample's ``svblur.PSFField(prescription,
  model=...)`` with the real chief ray's distortion, one field per sample (a Python loop: real-lens
  fields are not batched), the most recent ones cached. A third-order model of the catalogue
  (``gaussian``, ``skew_normal``, ``rays``, ``diffraction_limited``, ``rays_airy``) or the
  renderer's ``"geometric"``/``"auto"`` runs on the ``to_lens`` path above: the names and meanings
  of ``PSFField(prescription, model=...)`` and ``LensBlur(prescription, model=...)``
  (:func:`prescription_render_models`). Before, ``"diffraction"`` meant Hopkins diffraction on the
  ``to_lens()`` lenses; it now warns once (DeprecationWarning) that its meaning changed.

Targets (masks, boxes, keypoints) follow the image's distortion: the ``to_lens`` lens's E on the default
path (:class:`RandomLensBlur`'s own code), the real chief ray's radial map with real rays
(:meth:`PrescriptionPool.map_points`, :meth:`~PrescriptionPool.remap_mask`, :meth:`~PrescriptionPool.map_boxes`).

Colour (``channels="rgb"`` or a :class:`svblur.psf.spectrum.SpectralResponse`, 3-channel images for
RGB): with real rays, per-channel kernels ``[C, gy, gx, K, K]`` from the channel responses (lateral
colour as channel-dependent centroids, axial colour as channel-dependent blur). On the ``to_lens``
path, channel c is the lens ``to_lens(wavelength=λ̄_c)`` at the channel's mean wavelength
``λ̄_c = Σ_λ w_{c,λ} λ`` (axial colour: Z1 moves with λ while the sensor stays) plus the first-order
lateral colour, a per-channel magnification ``m_c = ȳ_c / ȳ_0`` of the paraxial chief-ray heights on
the sensor at λ̄_c and at the primary wavelength (Welford, *Aberrations of Optical Systems*, §8.3,
transverse chromatic aberration), applied as a radial resampling of that channel about the image
centre (flux kept: divided by m_c²) before the blur.
"""
from __future__ import annotations

import math
import time
import warnings
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import check_choice, require_finite_float
from ..field import PSFField, real_distortion_table, resolve_channels, suggest_real_ray_settings
from ..field.general import suggest_general_settings
from ..lenses.prescription import Prescription
from ..lenses.tolerances import OPERANDS, Tolerances
from ..optics.lens import Lens
from ..psf.registry import get_model, model_names
from ..psf.spectrum import SpectralResponse
from ._render import LensBlurPlan, _MetaShape, _render
from .blur_sizes import EffectDistribution
from .options import RENDER_CHOICES, RenderOptions

__all__ = [
    "PrescriptionPool",
    "PRESCRIPTION_PARAMS",
    "TOLERANCE_PARAMS",
    "check_layer_arguments",
    "is_prescription_pool",
    "pop_prescription_model",
    "prescription_render_models",
    "shift_and_stop",
]

#: The params keys of a prescription draw (besides kornia's ``batch_prob`` and ``forward_input_shape``).
PRESCRIPTION_PARAMS = ("prescription_index", "sensor_shift", "aperture_scale")
#: The params keys of a manufactured copy (``tolerances=``): per sample ``[B, M]`` tensors, M the largest
#: budget of the pool; operand codes index :data:`TOLERANCE_OPERANDS`, -1 pads a shorter budget.
TOLERANCE_PARAMS = ("tolerance_operand", "tolerance_first", "tolerance_last", "tolerance_value")
#: Operand codes of ``params["tolerance_operand"]``.
TOLERANCE_OPERANDS = tuple(OPERANDS)
#: The one model whose PSFField takes a non-symmetric prescription (svblur/field/general.py): a copy with
#: element decentres or tilts, or a sensor tilt or shift, is rendered by it.
NONSYMMETRIC_MODEL = "real_rays"
#: Real-ray fields kept per layer (keyed by the draw and the image): repeated draws reuse them.
_FIELD_CACHE_SIZE = 8
#: Below this many px of lateral-colour shift at the image corner the channel resampling is skipped.
_LATERAL_COLOUR_MIN_PX = 1e-3


def is_prescription_pool(lenses: Any) -> bool:
    """True when ``lenses`` is a :class:`svblur.Prescription` or a non-empty sequence of them."""
    if isinstance(lenses, Prescription):
        return True
    return isinstance(lenses, (list, tuple)) and len(lenses) > 0 and all(isinstance(p, Prescription) for p in lenses)


def prescription_render_models() -> tuple[str, ...]:
    """The ``model=`` values of ``RandomLensBlur(lenses=prescriptions)``: the renderer's
    :data:`~svblur.augmentation.options.RENDER_CHOICES` (on ``to_lens()``) and every model of the
    catalogue for prescription optics (:func:`svblur.psf.registry.model_names`), with the meaning
    ``PSFField(prescription, model=...)`` gives them."""
    return RENDER_CHOICES + tuple(n for n in model_names("prescription") if n not in RENDER_CHOICES)


def traces_prescription(model: str) -> bool:
    """Does the catalogue model ``model`` trace a prescription itself (``"real_rays"``,
    ``"diffraction"``: the real exit pupil), rather than run on its third-order ``to_lens()``?"""
    return model not in RENDER_CHOICES and "prescription" in get_model(model).compute


#: Causes already warned about (a DeprecationWarning once per cause, not per layer).
_WARNED: set[str] = set()


def pop_prescription_model(lenses: Any, overrides: dict[str, Any]) -> str | None:
    """The pool's model for ``RandomLensBlur(lenses=..., model=...)``, read from the catalogue.

    With a prescription pool: a real-lens model (``"real_rays"``, ``"diffraction"``) is taken out of
    ``overrides`` and returned (each sample's ``PSFField(prescription, model=...)``); any other valid
    name stays in ``overrides`` (the :class:`RenderOptions` model of the ``to_lens`` path) and
    ``"to_lens"`` is returned; no ``model`` returns None (the ``to_lens`` path, the layer's default
    options). ``model="diffraction"`` warns once that its meaning changed (before: Hopkins diffraction
    on the ``to_lens()`` lenses; now the real exit pupil, as ``PSFField``).

    Raises
    ------
    TypeError
        A model that is not a string.
    ValueError
        A name not valid for prescription optics (the message lists :func:`prescription_render_models`);
        ``model="real_rays"`` without prescriptions.
    """
    name = overrides.get("model")
    if not is_prescription_pool(lenses):
        if name == "real_rays":
            raise ValueError("model='real_rays' needs lenses= to be a svblur.Prescription or a list of them")
        return None
    if name is None:
        return None
    valid = prescription_render_models()
    if not isinstance(name, str):
        raise TypeError(f"model must be a string, one of {valid} for prescription optics, got {type(name).__name__}")
    if name not in valid:
        raise ValueError(f"model must be one of {valid} for prescription optics (lenses= holds prescriptions), "
                         f"got {name!r}")
    if not traces_prescription(name):
        return "to_lens"
    if name == "diffraction" and "diffraction" not in _WARNED:
        _WARNED.add("diffraction")
        warnings.warn("RandomLensBlur(lenses=prescriptions, model='diffraction') now renders each sample's real "
                      "exit pupil, as PSFField(prescription, model='diffraction') (a per-sample field); before, it "
                      "meant Hopkins diffraction on the to_lens() lenses (third order, batched): for wave kernels "
                      "on to_lens() use model='diffraction_limited', 'rays_airy' or 'auto'",
                      DeprecationWarning, stacklevel=3)
    del overrides["model"]
    return name


def shift_and_stop(prescription: Prescription, sensor_shift: float | Tensor, aperture_scale: float | Tensor
                   ) -> Prescription:
    """The prescription with its sensor moved by ``sensor_shift`` (mm) and its aperture scaled by ``aperture_scale``.

    Last thickness ``t_k + Δz``; aperture: ``EPD·a`` (or ``N/a`` for an F-number lens), the stop's
    semi-diameter ``·a`` where it is set. Scalars give an unbatched prescription, tensors ``[B]`` a
    batched one (what :meth:`PrescriptionPool.lenses` feeds to ``to_lens``).

    Raises
    ------
    ValueError
        A shift that puts the sensor at or in front of the last surface (named ``sensor_shift``), a
        non-positive ``aperture_scale``.
    """
    dz = torch.as_tensor(sensor_shift, dtype=torch.float64)
    a = torch.as_tensor(aperture_scale, dtype=torch.float64)
    if not bool((a > 0).all()) or not bool(torch.isfinite(a).all()):
        raise ValueError(f"aperture_scale must be finite and > 0, got {a.min().item():g}")
    t_last = prescription.image_distance.detach() + dz
    if not bool((t_last > 0).all()):
        raise ValueError(f"sensor_shift {dz.min().item():g} mm puts the sensor at or in front of the last surface "
                         f"(last thickness {float(prescription.image_distance.detach().min()):g} mm)")
    scalar = dz.ndim == 0 and a.ndim == 0

    def val(t: Tensor) -> float | Tensor:
        return float(t) if scalar else t

    surfs = list(prescription.surfaces)
    k = prescription.stop_index
    stop = surfs[k]
    if stop.semi_diameter is not None:
        surfs[k] = stop.replace(semi_diameter=val(torch.as_tensor(stop.semi_diameter, dtype=torch.float64) * a))
    surfs[-1] = surfs[-1].replace(thickness=val(t_last))
    changes: dict[str, Any] = {"surfaces": tuple(surfs)}
    if prescription.entrance_pupil_diameter is not None:
        changes["entrance_pupil_diameter"] = val(
            torch.as_tensor(prescription.entrance_pupil_diameter, dtype=torch.float64) * a)
    elif prescription.f_number is not None:
        changes["f_number"] = val(torch.as_tensor(prescription.f_number, dtype=torch.float64) / a)
    return prescription.replace(**changes)


def _parse_spec(name: str, spec: Any, *, positive: bool) -> EffectDistribution:
    """A spec of ``name`` (limits ``blur_sizes.LIMITS[name]``, checked by :meth:`EffectDistribution.parse`)."""
    dist = EffectDistribution.parse(name, spec)
    if positive and (dist.p < 1.0 or dist.random_sign):
        raise ValueError(f"{name} must always be > 0: 'p' < 1 and 'random_sign' are not allowed, got {spec!r}")
    return dist


def check_layer_arguments(prescriptions: bool, unset: object, **given: Any) -> None:
    """Refuse RandomLensBlur arguments that do not go with (or without) prescriptions, naming them.

    With prescriptions the per-sample draws are ``sensor_shift`` (mm) and ``aperture_scale``: the paper-model
    sizes (``defocus`` in px, ``spherical``, ``coma``, ``astigmatism``, ``field_curvature``, ``distortion``)
    must be left unset or 0. Without prescriptions ``sensor_shift``, ``aperture_scale``, ``channels``,
    ``ray_aiming`` and ``tolerances`` must stay ``None``.

    Raises
    ------
    ValueError
        Naming the first offending argument.
    """
    real_lens_args = ("sensor_shift", "aperture_scale", "channels", "ray_aiming", "tolerances")
    if not prescriptions:
        for name in real_lens_args:
            if given.get(name) is not None:
                raise ValueError(f"{name}= needs lenses= to be a svblur.Prescription or a list of them")
        return
    for name, v in given.items():
        if name in real_lens_args or v is unset:
            continue
        if not EffectDistribution.parse(name, v).always_zero:
            hint = " (give the defocus as sensor_shift, in mm)" if name == "defocus" else ""
            raise ValueError(f"with prescriptions, {name} must be 0 or left unset{hint}; the drawn parameters are "
                             "sensor_shift (mm) and aperture_scale")


def resolve_tolerances(tolerances: Any, prescriptions: Sequence[Prescription], model: str
                       ) -> tuple[Tolerances | None, ...]:
    """One budget (or None) per prescription of the pool, each checked on its lens.

    Raises
    ------
    TypeError
        Not a Tolerances, ``"standard"``, None, or a sequence of them.
    ValueError
        A sequence of the wrong length; a budget its lens refuses (a surface outside it, TRAD on a flat
        surface, ...), naming the lens; a budget with decentres or tilts (a non-symmetric copy) with a
        model other than ``"real_rays"`` (the non-symmetric field's one model).
    """
    n = len(prescriptions)
    if tolerances is None:
        return (None,) * n
    if isinstance(tolerances, (str, Tolerances)):
        items: list[Any] = [tolerances] * n
    elif isinstance(tolerances, (list, tuple)):
        if len(tolerances) != n:
            raise ValueError(f"tolerances must have one entry per prescription ({n}), got {len(tolerances)}")
        items = list(tolerances)
    else:
        raise TypeError(f"tolerances must be a svblur.Tolerances, 'standard', or a list of them (one per "
                        f"prescription), got {type(tolerances).__name__}")
    out: list[Tolerances | None] = []
    for i, (t, p) in enumerate(zip(items, prescriptions, strict=True)):
        if isinstance(t, str):
            if t != "standard":
                raise ValueError(f"tolerances must be a svblur.Tolerances or 'standard', got {t!r}")
            t = Tolerances.standard(p)
        if t is None or not t.items:
            out.append(None)
            continue
        if not isinstance(t, Tolerances):
            raise TypeError(f"tolerances[{i}] must be a svblur.Tolerances, 'standard' or None, got "
                            f"{type(t).__name__}")
        try:
            t.apply(p, [0.0] * len(t.items))
        except ValueError as err:
            raise ValueError(f"tolerances for lenses[{i}]: {err}") from None
        if not t.keeps_symmetry:
            ops = sorted({x.operand for x in t.items if x.operand in ("TEDX", "TEDY", "TETX", "TETY", "SETX", "SETY",
                                                                      "SEDX", "SEDY") and (x.low or x.high)})
            fix = "leave them out (Tolerances.standard(lens, decenter=0, tilt=0))"
            if model == "to_lens":
                raise ValueError(f"tolerances for lenses[{i}]: {ops} make a non-symmetric copy, which to_lens() (the "
                                 f"third-order path) cannot model: use model={NONSYMMETRIC_MODEL!r}, or {fix}")
            if model != NONSYMMETRIC_MODEL:
                raise ValueError(f"tolerances for lenses[{i}]: {ops} make a non-symmetric copy, whose PSFField has "
                                 f"real-ray kernels only: use model={NONSYMMETRIC_MODEL!r} (not {model!r}), or {fix}")
        out.append(t)
    return tuple(out)


class PrescriptionPool:
    """Prescriptions to draw real lenses from, with per-sample defocus and aperture (module notes).

    Parameters
    ----------
    prescriptions : Prescription or sequence of Prescription
        Unbatched prescriptions (air in front and behind, a finite exit pupil for the ``to_lens`` path).
    pixel_pitch : float
        mm.
    sensor_shift : spec
        mm, + away from the lens (a number, a ``(low, high)`` pair, or a spec of
        :class:`~svblur.augmentation.EffectDistribution`); must keep the sensor behind the last
        surface of every prescription.
    aperture_scale : spec
        Factor on the entrance pupil (and stop) diameter, in (0, 4]; ``p`` and ``random_sign`` refused.
    model : str
        ``"to_lens"`` (default: the batched renderer on ``to_lens()``, its kernels the
        :class:`RenderOptions` model) or a real-lens model of the catalogue (``"real_rays"``,
        ``"diffraction"``: each sample's ``PSFField(prescription, model=...)``).
    channels : "rgb", SpectralResponse or None
    ray_aiming : {"real", "paraxial"}
        For real rays.
    tolerances : Tolerances, "standard", or a sequence of them (one per prescription, None for none)
        A manufactured copy per sample (:meth:`svblur.Tolerances.apply` of the drawn errors, then the
        sensor shift and aperture): one budget for every prescription, ``"standard"``
        (:meth:`svblur.Tolerances.standard` of each), or one per prescription. The errors are in the
        params (:data:`TOLERANCE_PARAMS`; :meth:`drawn_errors` reads them).

    Raises
    ------
    ValueError
        An empty pool, a batched prescription, a range outside the limits (named), a shift range
        that puts a sensor in front of its last surface (named ``sensor_shift``).
    TypeError
        A pool member that is not a Prescription.
    """

    names: tuple[str, ...] = PRESCRIPTION_PARAMS

    def __init__(
        self,
        prescriptions: Prescription | Sequence[Prescription],
        pixel_pitch: float | None,
        *,
        sensor_shift: Any = 0.0,
        aperture_scale: Any = 1.0,
        model: str = "to_lens",
        channels: SpectralResponse | str | None = None,
        ray_aiming: str = "real",
        tolerances: Any = None,
    ) -> None:
        items = [prescriptions] if isinstance(prescriptions, Prescription) else list(prescriptions)
        if not items:
            raise ValueError("lenses must not be empty")
        for i, p in enumerate(items):
            if not isinstance(p, Prescription):
                raise TypeError(f"lenses[{i}] must be a svblur.Prescription, got {type(p).__name__}")
            if len(p.batch_shape) != 0:
                raise ValueError(f"lenses[{i}] must be an unbatched prescription, got batch shape "
                                 f"{tuple(p.batch_shape)}")
        self.prescriptions: tuple[Prescription, ...] = tuple(items)
        if pixel_pitch is None:
            raise ValueError("pixel_pitch (mm) is required with prescriptions")
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        real_models = tuple(n for n in model_names("prescription") if traces_prescription(n))
        self.model = check_choice("model", model, ("to_lens",) + real_models)
        self.ray_aiming = check_choice("ray_aiming", ray_aiming, ("real", "paraxial"))
        self.channels = channels
        self.channel_names, self._spectra = resolve_channels(channels)
        self.sensor_shift = _parse_spec("sensor_shift", sensor_shift, positive=False)
        self.aperture_scale = _parse_spec("aperture_scale", aperture_scale, positive=True)
        lo_shift = -self.sensor_shift.max_abs()
        for i, p in enumerate(self.prescriptions):
            t_last = float(p.image_distance.detach())
            if t_last + lo_shift <= 0:
                raise ValueError(f"sensor_shift reaches {lo_shift:g} mm, which puts the sensor of lenses[{i}] at or "
                                 f"in front of its last surface (last thickness {t_last:g} mm)")
        if self.model == "to_lens":  # refuse now what the third-order path cannot model, naming the lens
            for i, p in enumerate(self.prescriptions):
                try:
                    p.to_lens()
                except ValueError as err:
                    raise ValueError(f"lenses[{i}]: {err}; model='real_rays' renders it with real rays") from None
        self.budgets = resolve_tolerances(tolerances, self.prescriptions, self.model)
        self.max_operands = max((len(b.items) for b in self.budgets if b is not None), default=0)
        self.names = PRESCRIPTION_PARAMS + (TOLERANCE_PARAMS if self.max_operands else ())
        self._fields: OrderedDict[tuple, PSFField] = OrderedDict()
        self._tables: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._copies: OrderedDict[tuple, Prescription] = OrderedDict()
        self.last_fields: list[PSFField | None] = []
        self.last_copy_seconds: float | None = None  # per manufactured copy in the last call

    @property
    def traces(self) -> bool:
        """True when the samples are rendered by a real-lens model (per-sample fields, the real distortion),
        False on the batched ``to_lens`` path."""
        return self.model != "to_lens"

    # -- draws -------------------------------------------------------------------------------
    def draw(self, b: int, generator: torch.Generator | None, same_on_batch: bool) -> dict[str, Tensor]:
        """Per-sample parameters ``{prescription_index: long [b], sensor_shift, aperture_scale: float64 [b]}``."""
        m = 1 if same_on_batch and b > 0 else b
        dev = generator.device if generator is not None else torch.device("cpu")
        n = len(self.prescriptions)
        idx = (torch.randint(n, (m,), generator=generator, device=dev).cpu() if n > 1
               else torch.zeros(m, dtype=torch.long))
        shift = self.sensor_shift.sample(m, generator).cpu()
        scale = self.aperture_scale.sample(m, generator).cpu()
        out = {"prescription_index": idx, "sensor_shift": shift, "aperture_scale": scale}
        if self.max_operands:  # after the other draws: a pool without tolerances draws what it drew before
            out.update(self._draw_errors(idx, generator))
        return {k: (v.expand(b, *v.shape[1:]).clone() if m != b else v) for k, v in out.items()}

    def _draw_errors(self, idx: Tensor, generator: torch.Generator | None) -> dict[str, Tensor]:
        """Each sample's errors from its prescription's budget, as the ``[m, M]`` params tensors."""
        m, width = int(idx.numel()), self.max_operands
        code = torch.full((m, width), -1, dtype=torch.long)
        first = torch.zeros(m, width, dtype=torch.long)
        last = torch.zeros(m, width, dtype=torch.long)
        value = torch.zeros(m, width, dtype=torch.float64)
        for i in range(m):
            budget = self.budgets[int(idx[i])]
            if budget is None:
                continue
            k = len(budget.items)
            code[i, :k] = torch.tensor([TOLERANCE_OPERANDS.index(t.operand) for t in budget.items])
            first[i, :k] = torch.tensor([t.first for t in budget.items])
            last[i, :k] = torch.tensor([t.first if t.last is None else t.last for t in budget.items])
            value[i, :k] = budget.draw(generator)[0]
        return {"tolerance_operand": code, "tolerance_first": first, "tolerance_last": last, "tolerance_value": value}

    def errors_key(self, params: Mapping[str, Tensor], i: int) -> tuple[tuple[int, int, int, float], ...]:
        """Sample ``i``'s drawn errors ``((operand code, first, last, value), ...)`` (empty without tolerances)."""
        if not self.max_operands:
            return ()
        missing = [k for k in TOLERANCE_PARAMS if k not in params]
        if missing:
            raise ValueError(f"params is missing {missing} (this layer draws manufactured copies: tolerances=)")
        rows = [params[k][i].detach().cpu().reshape(-1) for k in TOLERANCE_PARAMS]
        n_codes = len(TOLERANCE_OPERANDS)
        out = []
        for c, f, la, v in zip(*(r.tolist() for r in rows), strict=True):
            c = int(c)
            if c < 0:
                continue
            if c >= n_codes:
                raise ValueError(f"params['tolerance_operand'] must hold codes in [-1, {n_codes - 1}], got {c}")
            out.append((c, int(f), int(la), float(v)))
        return tuple(out)

    def drawn_errors(self, params: Mapping[str, Tensor]) -> list[list[dict[str, Any]]]:
        """Per sample, its manufacturing errors ``{"operand", "first", "last", "value"}`` (surfaces are
        0-based indices of its prescription; units those of :data:`svblur.lenses.tolerances.OPERANDS`)."""
        b = int(params["prescription_index"].numel())
        return [[{"operand": TOLERANCE_OPERANDS[c], "first": f, "last": la, "value": v}
                 for c, f, la, v in self.errors_key(params, i)] for i in range(b)]

    def copy(self, index: int, errors: tuple[tuple[int, int, int, float], ...]) -> Prescription:
        """The manufactured copy of pool member ``index`` with these errors (cached; the nominal one without)."""
        if not errors:
            return self.prescriptions[index]
        key = (index, errors)
        hit = self._copies.get(key)
        if hit is not None:
            self._copies.move_to_end(key)
            return hit
        budget = self.budgets[index]
        records = [{"operand": TOLERANCE_OPERANDS[c], "first": f, "last": la, "value": v} for c, f, la, v in errors]
        out = Tolerances.replay(self.prescriptions[index], records,
                                refocus=True if budget is None else budget.refocus)
        self._copies[key] = out
        while len(self._copies) > 4 * _FIELD_CACHE_SIZE:
            self._copies.popitem(last=False)
        return out

    def worst_case(self, b: int) -> dict[str, Tensor]:
        """Parameters that bound the blur: the largest |shift| and aperture, cycling through the pool."""
        n = len(self.prescriptions)
        out = {
            "prescription_index": torch.arange(b) % n,
            "sensor_shift": torch.full((b,), self._signed_extreme(self.sensor_shift), dtype=torch.float64),
            "aperture_scale": torch.full((b,), self.aperture_scale.max_abs(), dtype=torch.float64),
        }
        if self.max_operands:  # the nominal lenses: a copy's errors move its blur by a little
            width = self.max_operands
            out.update(tolerance_operand=torch.full((b, width), -1, dtype=torch.long),
                       tolerance_first=torch.zeros(b, width, dtype=torch.long),
                       tolerance_last=torch.zeros(b, width, dtype=torch.long),
                       tolerance_value=torch.zeros(b, width, dtype=torch.float64))
        return out

    @staticmethod
    def _signed_extreme(dist: EffectDistribution) -> float:
        if dist.kind in ("uniform", "loguniform", "constant", "choice"):
            return max(dist.args, key=abs)
        return dist.max_abs()

    def check_params(self, params: Mapping[str, Tensor], b: int) -> tuple[Tensor, Tensor, Tensor]:
        """The three per-sample tensors of ``params`` (CPU), checked against the pool and the batch size."""
        missing = [k for k in self.names if k not in params]
        if missing:
            raise ValueError(f"params is missing {missing}; expected keys {list(self.names)}")
        idx = params["prescription_index"].detach().cpu().long().reshape(-1)
        shift = params["sensor_shift"].detach().cpu().to(torch.float64).reshape(-1)
        scale = params["aperture_scale"].detach().cpu().to(torch.float64).reshape(-1)
        for name, v in (("prescription_index", idx), ("sensor_shift", shift), ("aperture_scale", scale)):
            if v.shape[0] != b:
                raise ValueError(f"params were drawn for a batch of {v.shape[0]} ({name!r} has shape "
                                 f"{tuple(v.shape)}) but the input has batch size {b}: draw new parameters "
                                 "(call without params=) or pass the params of a batch of the same size")
        for name in TOLERANCE_PARAMS if self.max_operands else ():
            v = params[name]
            if v.ndim != 2 or v.shape[0] != b:
                raise ValueError(f"params[{name!r}] must have shape [{b}, M] (one row of errors per sample), got "
                                 f"{tuple(v.shape)}")
        n = len(self.prescriptions)
        if b and (int(idx.min()) < 0 or int(idx.max()) >= n):
            raise ValueError(f"params['prescription_index'] must lie in [0, {n - 1}], got {idx.tolist()}")
        return idx, shift, scale

    def prescription(self, params: Mapping[str, Tensor], i: int) -> Prescription:
        """Sample ``i``'s prescription (``shift_and_stop`` of its pool member)."""
        idx, shift, scale = self.check_params(params, int(params["prescription_index"].numel()))
        errors = self.errors_key(params, i)
        pres = self.copy(int(idx[i]), errors)
        if errors and float(shift[i]) == 0.0 and float(scale[i]) == 1.0:
            return pres  # a copy has its sensor set (refocused or nominal): nothing to move or scale
        return shift_and_stop(pres, float(shift[i]), float(scale[i]))

    # -- the to_lens path ----------------------------------------------------------------------
    def lenses(self, params: Mapping[str, Tensor], b: int, *, colour: bool = True) -> tuple[Lens, Tensor | None]:
        """The per-sample lenses ``[B]`` (``[B, C]`` with channels) and the channel magnifications ``[B, C]``.

        One batched prescription per pool member used, one ``to_lens`` call per channel wavelength;
        ``colour=False``: the primary wavelength's lenses ``[B]`` only (magnifications None).
        """
        idx, shift, scale = self.check_params(params, b)
        lam_c = self.channel_wavelengths() if colour else None
        parts: list[tuple[Tensor, Lens, Tensor | None]] = []
        t0 = time.perf_counter()
        for k in sorted(set(idx.tolist())):
            rows = torch.nonzero(idx == k).reshape(-1)
            batched = shift_and_stop(self._batched_copies(k, rows, params), shift[rows], scale[rows])
            if lam_c is None:
                parts.append((rows, batched.to_lens(), None))
                continue
            per_channel = [batched.to_lens(wavelength=lam) for lam in lam_c]
            y0 = batched.paraxial().chief.y_sensor
            ratio = torch.stack([batched.paraxial(lam).chief.y_sensor / y0 for lam in lam_c], -1)
            parts.append((rows, Lens.stack([ln.broadcast() for ln in per_channel], dim=-1), ratio))
        order = torch.cat([rows for rows, _, _ in parts])
        inverse = torch.argsort(order)
        lens = Lens.stack([lens_k[j] for _, lens_k, _ in parts for j in range(lens_k.batch_shape[0])])[inverse]
        mags = [m for _, _, m in parts if m is not None]
        mag = torch.cat(mags, 0)[inverse] if mags else None
        if self.max_operands:
            self.last_copy_seconds = (time.perf_counter() - t0) / max(b, 1)
        return lens, mag

    def _batched_copies(self, k: int, rows: Tensor, params: Mapping[str, Tensor]) -> Prescription:
        """Pool member ``k`` (unbatched), or its copies for these rows as one batched prescription
        (:meth:`svblur.Tolerances.apply_batch`: row by row :meth:`copy`'s numbers, at about one copy's cost)."""
        budget = self.budgets[k]
        if budget is None:
            return self.prescriptions[k]
        m = len(budget.items)
        want = torch.tensor([TOLERANCE_OPERANDS.index(t.operand) for t in budget.items])
        first = torch.tensor([t.first for t in budget.items])
        got = params["tolerance_operand"].detach().cpu().long()[rows]
        if bool((got == -1).all()):  # no errors (worst_case's nominal lenses)
            return self.prescriptions[k]
        if not (bool((got[:, :m] == want).all()) and bool((got[:, m:] == -1).all())
                and bool((params["tolerance_first"].detach().cpu().long()[rows, :m] == first).all())):
            raise ValueError(f"params' tolerance operands of lenses[{k}] are not those of its budget "
                             f"({', '.join(budget.labels[:4])}, ...): pass the params this layer drew")
        return budget.apply_batch(self.prescriptions[k], params["tolerance_value"].detach().cpu()[rows, :m])

    def channel_wavelengths(self) -> list[float] | None:
        """Each channel's response-weighted mean wavelength ``λ̄_c = Σ w λ`` (mm), or None without channels."""
        if self.channel_names is None:
            return None
        return [float((lam * w).sum() / w.sum()) for lam, w in self._spectra]

    # -- rendering -----------------------------------------------------------------------------
    def render(self, x: Tensor, params: Mapping[str, Tensor], options: RenderOptions, apply: Tensor | None,
               same_on_batch: bool) -> tuple[Tensor, LensBlurPlan | None]:
        """Blur the batch ``x`` [B, C, H, W] with the drawn lenses (only where ``apply``)."""
        b, c = int(x.shape[0]), int(x.shape[1])
        if self.channel_names is not None and len(self.channel_names) != c:
            raise ValueError(f"channels has {len(self.channel_names)} responses {self.channel_names} but the image "
                             f"has {c} channels")
        if self.traces:
            return self._render_real_rays(x, params, options, apply), None
        lens, mag = self.lenses(params, b)
        if mag is not None:
            x = self._lateral_colour(x, mag, apply, options.boundary)
        if same_on_batch and b > 1:
            lens = lens[0]
        out, plan = _render(x, lens, self.pixel_pitch, options, apply=apply)
        assert out is not None  # not planning: an image comes back
        self.last_fields = []
        return out, plan

    def plan(self, shape: tuple[int, int, int, int], params: Mapping[str, Tensor], options: RenderOptions,
             apply: Tensor | None, same_on_batch: bool) -> LensBlurPlan:
        """The ``to_lens`` path's plan (what :meth:`render` computes), no image work.

        Raises
        ------
        ValueError
            A real-lens model (no batched plan: each sample's :class:`PSFField` explains itself).
        """
        if self.traces:
            raise ValueError(f"plan() describes the batched to_lens renderer; with model={self.model!r} each sample "
                             "has its own PSFField (after a call: layer.prescription_pool.last_fields[i].explain())")
        lens, _ = self.lenses(params, shape[0])
        if same_on_batch and shape[0] > 1:
            lens = lens[0]
        dummy = _MetaShape(torch.empty(shape, device="meta"))
        return _render(dummy, lens, self.pixel_pitch, options, apply=apply, plan_only=True)[1]

    def _lateral_colour(self, x: Tensor, mag: Tensor, apply: Tensor | None, boundary: str) -> Tensor:
        """Channel c of sample b magnified by ``mag[b, c]`` about the image centre: ``y(q) = x(q/m)/m²``."""
        b, c, h, w = x.shape
        corner = math.hypot((h - 1) / 2.0, (w - 1) / 2.0)
        if float((mag - 1.0).abs().max()) * corner < _LATERAL_COLOUR_MIN_PX:
            return x
        dt = x.dtype
        rows = torch.linspace(-1.0, 1.0, h, dtype=torch.float64) if h > 1 else torch.zeros(1, dtype=torch.float64)
        cols = torch.linspace(-1.0, 1.0, w, dtype=torch.float64) if w > 1 else torch.zeros(1, dtype=torch.float64)
        gy, gx = torch.meshgrid(rows, cols, indexing="ij")
        inv = (1.0 / mag).reshape(b * c, 1, 1)
        grid = torch.stack([gx * inv, gy * inv], -1).to(device=x.device, dtype=dt)
        pad = {"zero": "zeros", "reflect": "reflection", "replicate": "border", "circular": "border"}[boundary]
        src = x.reshape(b * c, 1, h, w)
        y = F_nn.grid_sample(src, grid, mode="bilinear", padding_mode=pad, align_corners=True)
        y = (y * (inv * inv).to(device=x.device, dtype=dt).reshape(b * c, 1, 1, 1)).reshape(b, c, h, w)
        if apply is None:
            return y
        keep = apply.to(x.device).reshape(b, 1, 1, 1)
        return torch.where(keep, y, x)

    def _render_real_rays(self, x: Tensor, params: Mapping[str, Tensor], options: RenderOptions,
                          apply: Tensor | None) -> Tensor:
        b, _, h, w = x.shape
        idx, shift, scale = self.check_params(params, b)
        out = x.clone()
        self.last_fields = []
        t0, n_copies = time.perf_counter(), 0
        for i in range(b):
            if apply is not None and not bool(apply[i]):
                self.last_fields.append(None)
                continue
            errors = self.errors_key(params, i)
            n_copies += bool(errors)
            fld = self.real_ray_field((h, w), int(idx[i]), float(shift[i]), float(scale[i]), options, x.dtype,
                                      x.device, errors=errors)
            out[i : i + 1] = fld.apply(x[i : i + 1], boundary=options.boundary)
            self.last_fields.append(fld)
        if self.max_operands:  # a copy is a new lens: its field (and the blur) per sample
            self.last_copy_seconds = (time.perf_counter() - t0) / max(n_copies, 1)
        return out

    def real_ray_field(self, image_size: tuple[int, int], index: int, shift: float, scale: float,
                       options: RenderOptions, dtype: torch.dtype = torch.float32,
                       device: torch.device | str | None = None,
                       errors: tuple[tuple[int, int, int, float], ...] = ()) -> PSFField:
        """The real-ray field of one draw (cached): grid and K by :func:`suggest_real_ray_settings` under
        the options' ``grid``, ``kernel_size``, ``tolerance``, ``max_grid``, ``max_kernel_size``, ``n_sigma``."""
        key = (image_size, index, shift, scale, str(dtype), str(device), options.grid, options.kernel_size,
               options.tolerance, options.max_grid, options.max_kernel_size, options.n_sigma, options.psf_kwargs,
               errors)
        fld = self._fields.get(key)
        if fld is not None:
            self._fields.move_to_end(key)
            return fld
        pres = shift_and_stop(self.copy(index, errors), shift, scale)
        if pres.rotationally_symmetric:
            settings = suggest_real_ray_settings(
                pres, image_size, self.pixel_pitch, grid=options.grid, kernel_size=options.kernel_size,
                ray_aiming=self.ray_aiming, n_sigma=options.n_sigma, tolerance=options.tolerance,
                max_grid=options.max_grid, max_kernel_size=options.max_kernel_size,
            )
        else:  # a decentred or tilted copy: the 2-D field's own criterion, under the layer's options
            settings = suggest_general_settings(
                pres, image_size, self.pixel_pitch, axis=((image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0),
                grid=options.grid, kernel_size=options.kernel_size, n_sigma=options.n_sigma,
                tolerance=options.tolerance, max_grid=options.max_grid, max_kernel_size=options.max_kernel_size)
        read = get_model(self.model, "prescription").options  # the psf_kwargs this model takes
        kw = {k: v for k, v in dict(options.psf_kwargs).items()
              if k in ("supersample", "n_radial", "n_angular") and k in read}
        fld = PSFField(pres, image_size, self.pixel_pitch, grid=settings.grid, kernel_size=settings.kernel_size,
                       model=self.model, channels=self.channels, ray_aiming=self.ray_aiming, dtype=dtype,
                       device=device, **kw)
        if options.grid is None or options.kernel_size is None:  # explain() gives the reason of the suggestion
            fld.settings, fld._settings_suggested = settings, True
        self._fields[key] = fld
        while len(self._fields) > _FIELD_CACHE_SIZE:
            self._fields.popitem(last=False)
        return fld

    def explain(self, shape: tuple[int, int, int, int], params: Mapping[str, Tensor] | None, options: RenderOptions,
                same_on_batch: bool, head: str) -> str:
        """What a call computes: the draws, then the to_lens plan or the real-ray fields of the last call."""
        lines = [f"{head}: draws {self.describe()}"]
        if self.max_operands:
            lines.append(self._explain_copies())
        if self.traces:
            lines.append(f"{self.model} fields (PSFField(prescription, model={self.model!r})), one per blurred "
                         f"sample (grid <= {options.max_grid}, tolerance "
                         f"{options.tolerance:g}); the last call's:")
            done = [f for f in self.last_fields if f is not None]
            lines.extend(f.explain() for f in done[:1])
            if not done:
                lines.append("  (none yet)")
            return "\n".join(lines)
        lines.append("worst case over the ranges:" if params is None else "for the given parameters:")
        use = self.worst_case(shape[0]) if params is None else params
        gate = use.get("batch_prob")
        plan = self.plan(shape, use, options, None if gate is None else gate.detach().cpu() > 0.5, same_on_batch)
        return "\n".join(lines) + "\n" + plan.explain()

    # -- targets under the real distortion (a real-lens model) ----------------------------------------
    def distortion_tables(self, params: Mapping[str, Tensor], image_size: tuple[int, int], b: int
                          ) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Per sample, the real chief ray's radial map ``ρ_s -> ρ_q`` (px from the image centre; the table of
        :func:`svblur.field.real_distortion_table`, the one the sample's PSFField warps with); None for a
        decentred or tilted copy (its map is two-dimensional: :meth:`map_points` uses its field)."""
        idx, shift, scale = self.check_params(params, b)
        h, w = image_size
        corner = math.hypot((h - 1) / 2.0, (w - 1) / 2.0)
        out: list[tuple[np.ndarray, np.ndarray] | None] = []
        for i in range(b):
            errors = self.errors_key(params, i)
            key = (image_size, int(idx[i]), float(shift[i]), float(scale[i]), errors)
            table = self._tables.get(key)
            if table is None:
                pres = shift_and_stop(self.copy(int(idx[i]), errors), float(shift[i]), float(scale[i]))
                if not pres.rotationally_symmetric:
                    out.append(None)
                    continue
                table = real_distortion_table(pres, corner, self.pixel_pitch, ray_aiming=self.ray_aiming)
                self._tables[key] = table
                while len(self._tables) > 4 * _FIELD_CACHE_SIZE:
                    self._tables.popitem(last=False)
            out.append(table)
        return out

    def _copy_field(self, params: Mapping[str, Tensor], i: int, image_size: tuple[int, int],
                    options: RenderOptions | None) -> PSFField:
        """Sample i's field (the one its image was blurred with: cached), for a non-symmetric copy's 2-D map."""
        if options is None:
            raise ValueError("a decentred or tilted copy's targets need the layer's render options "
                             "(call through RandomLensBlur, or pass options=)")
        idx, shift, scale = self.check_params(params, int(params["prescription_index"].numel()))
        return self.real_ray_field(image_size, int(idx[i]), float(shift[i]), float(scale[i]), options,
                                   errors=self.errors_key(params, i))

    @staticmethod
    def _forward_2d(fld: PSFField, sx: Tensor, sy: Tensor, iters: int = 50) -> tuple[Tensor, Tensor]:
        """``q = D(s)`` (px from the axis) from the field's ``D⁻¹``: the fixed point ``q ← q + s − D⁻¹(q)``
        (D is near a shift plus the identity; stops at 1e-6 px)."""
        qx, qy = sx.clone(), sy.clone()
        for _ in range(iters):
            bx, by = fld.source_points(qx, qy)
            rx, ry = sx - bx, sy - by
            qx, qy = qx + rx, qy + ry
            if rx.numel() == 0 or float(torch.maximum(rx.abs().max(), ry.abs().max())) < 1e-6:
                break
        return qx, qy

    def map_points(self, pts: Tensor, params: Mapping[str, Tensor], image_size: tuple[int, int],
                   options: RenderOptions | None = None) -> Tensor:
        """Points ``[B, ..., 2]`` (x = column, y = row, px) through the real distortion ``q = D(s)``.

        ``D`` is radial about the image centre: ``ρ_q = interp(ρ_s; table)``, ``q = c + (s − c) ρ_q / ρ_s``;
        for a decentred or tilted copy, the 2-D map of its field (``options``: the layer's render options).
        """
        b = int(pts.shape[0])
        h, w = image_size
        ar, ac = (h - 1) / 2.0, (w - 1) / 2.0
        rows = []
        for i, table in enumerate(self.distortion_tables(params, image_size, b)):
            p64 = pts[i].detach().cpu().to(torch.float64)
            dx, dy = p64[..., 0] - ac, p64[..., 1] - ar
            if table is None:
                qx, qy = self._forward_2d(self._copy_field(params, i, image_size, options), dx, dy)
                rows.append(torch.stack([qx + ac, qy + ar], -1))
                continue
            rho_s, rho_q = table
            rs = torch.sqrt(dx * dx + dy * dy)
            rq = torch.as_tensor(np.interp(rs.numpy(), rho_s, rho_q), dtype=torch.float64)
            ratio = torch.where(rs > 0, rq / torch.where(rs > 0, rs, torch.ones_like(rs)), torch.ones_like(rs))
            rows.append(torch.stack([dx * ratio + ac, dy * ratio + ar], -1))
        return torch.stack(rows, 0).to(device=pts.device, dtype=pts.dtype) if rows else pts

    def map_boxes(self, boxes: Tensor, params: Mapping[str, Tensor], image_size: tuple[int, int],
                  options: RenderOptions | None = None) -> Tensor:
        """Boxes ``[B, N, 4, 2]`` (corners) -> the axis-aligned boxes enclosing their distorted outlines
        (16 points per edge), as :class:`RandomLensBlur` does for the paper model's distortion."""
        t = torch.linspace(0.0, 1.0, 17, dtype=boxes.dtype, device=boxes.device)[:-1].reshape(-1, 1)
        corners = boxes.unsqueeze(-2)
        nxt = torch.roll(boxes, -1, dims=-2).unsqueeze(-2)
        outline = (corners + (nxt - corners) * t).flatten(-3, -2)
        moved = self.map_points(outline, params, image_size, options)
        lo, hi = moved.amin(-2), moved.amax(-2)
        x0, y0, x1, y1 = lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]
        return torch.stack([torch.stack([x0, y0], -1), torch.stack([x1, y0], -1), torch.stack([x1, y1], -1),
                            torch.stack([x0, y1], -1)], dim=-2).to(boxes.dtype)

    def remap_mask(self, mask: Tensor, params: Mapping[str, Tensor], options: RenderOptions | None = None) -> Tensor:
        """Masks ``[B, C, H, W]``: output pixel q takes the mask at ``D⁻¹(q)`` (nearest neighbour, zeros outside;
        a decentred or tilted copy: its field's 2-D ``D⁻¹``)."""
        b, c, h, w = mask.shape
        rows = torch.arange(h, dtype=torch.float64) - (h - 1) / 2.0
        cols = torch.arange(w, dtype=torch.float64) - (w - 1) / 2.0
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        rq = torch.sqrt(qx * qx + qy * qy)
        grids = []
        for i, table in enumerate(self.distortion_tables(params, (h, w), b)):
            if table is None:
                sx, sy = self._copy_field(params, i, (h, w), options).source_points(qx, qy)
            else:
                rho_s, rho_q = table
                rs = torch.as_tensor(np.interp(rq.numpy(), rho_q, rho_s), dtype=torch.float64)
                ratio = torch.where(rq > 0, rs / torch.where(rq > 0, rq, torch.ones_like(rq)), torch.ones_like(rq))
                sx, sy = qx * ratio, qy * ratio
            gx = 2 * (sx + (w - 1) / 2.0) / (w - 1) - 1 if w > 1 else torch.zeros_like(sx)
            gy = 2 * (sy + (h - 1) / 2.0) / (h - 1) - 1 if h > 1 else torch.zeros_like(sy)
            grids.append(torch.stack([gx, gy], -1))
        if not grids:
            return mask
        src = mask if mask.is_floating_point() else mask.to(torch.float32)
        grid = torch.stack(grids, 0).to(device=mask.device, dtype=src.dtype)
        out = F_nn.grid_sample(src, grid, mode="nearest", padding_mode="zeros", align_corners=True)
        return out.to(mask.dtype)

    def _explain_copies(self) -> str:
        """The tolerance line of :meth:`explain`: the budgets and what a new copy costs (timed now)."""
        parts = [f"lenses[{i}]: {len(b.items)} operands ({', '.join(b.labels[:6])}"
                 f"{', ...' if len(b.items) > 6 else ''}), refocus {b.refocus}"
                 for i, b in enumerate(self.budgets) if b is not None]
        k = next(i for i, b in enumerate(self.budgets) if b is not None)
        budget = self.budgets[k]
        assert budget is not None
        values = budget.draw(torch.Generator().manual_seed(0))[0]
        t0 = time.perf_counter()
        pres = budget.apply(self.prescriptions[k], values)
        t_copy = time.perf_counter() - t0
        t_lens = 0.0
        if not self.traces:  # the copies of a batch are one batched prescription: about one copy's cost
            t0 = time.perf_counter()
            pres.to_lens()
            t_lens = time.perf_counter() - t0
        cost = (f"one copy costs {1e3 * (t_copy + t_lens):.2g} ms here (Tolerances.apply and refocus "
                f"{1e3 * t_copy:.2g} ms, to_lens {1e3 * t_lens:.2g} ms); a batch's copies are one batched "
                "prescription per lens (Tolerances.apply_batch, one to_lens), about that cost per batch"
                if not self.traces else
                f"a new copy costs {1e3 * t_copy:.2g} ms here (Tolerances.apply and refocus) plus its own PSFField "
                "(no field is reused across draws)")
        last = ("" if self.last_copy_seconds is None else
                f"; the last call: {1e3 * self.last_copy_seconds:.2g} ms per sample"
                + (" (its field included)" if self.traces else " (copies and to_lens)"))
        return "tolerances: a manufactured copy per sample (" + "; ".join(parts) + f"): {cost}{last}"

    def describe(self) -> str:
        n = len(self.prescriptions)
        colour = "" if self.channel_names is None else f", channels {self.channel_names}"
        if self.max_operands:
            colour += ", a manufactured copy per sample (tolerances)"
        return (f"a prescription from a pool of {n}, sensor shift {self.sensor_shift.describe()}, aperture scale "
                f"{self.aperture_scale.describe()}, rendered by "
                + (f"{self.model} (each sample's PSFField)" if self.traces else "to_lens (third order)") + colour)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_fields"] = OrderedDict()  # fields hold operator closures; rebuilt on first use
        state["_copies"] = OrderedDict()
        state["last_fields"] = []
        return state
