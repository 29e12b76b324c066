"""Lens files of ``svblur-simulate`` (TOML or JSON): what a lens spec holds and how it is read.

:class:`LensSpec` is one camera (a preset, fixed blur sizes, a random range, a Seidel lens or a
prescription, with its ``[render]`` options); :func:`load_lens_spec` reads a file (a ``.zmx``
file is a prescription), :func:`parse_lens_spec` a mapping, and every error is a
:class:`LensSpecError` naming the key.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..augmentation import (
    EFFECTS,
    LensParameterSampler,
    RenderOptions,
    VirtualCamera,
    blur_sizes_to_lens,
)
from ..augmentation.prescriptions import resolve_tolerances
from ..lenses import Prescription, Surface
from ..lenses.tolerances import DISTRIBUTIONS, Tolerance, Tolerances
from ..optics.lens import LENS_FIELDS, Lens
from ..presets import PRESETS
from ..psf.registry import get_model, model_names

__all__ = [
    "real_lens_models",
    "LensSpec",
    "LensSpecError",
    "load_lens_spec",
    "parse_lens_spec",
    "parse_tolerance_spec",
    "read_tolerance_option",
    "TOLERANCE_KEYS",
    "RENDER_KEYS",
    "DEFAULT_RANDOM",
    "REAL_RAYS",
    "REAL_RAYS_RENDER_KEYS",
    "SENSOR_KEYS",
    "SENSOR_OUTPUTS",
    "parse_sensor_table",
    "REAL_RAYS_CHANNELS",
    "PRESCRIPTION_EXTRA_KEYS",
    "ZEMAX_SUFFIX",
    "LENS_FILE_SUFFIXES",
]


#: The ``[render]`` keys of a lens file: every :class:`~svblur.augmentation.RenderOptions` field
#: except ``psf_kwargs`` (the wavelength comes from ``[camera]``).
RENDER_KEYS = tuple(n for n in RenderOptions.names() if n != "psf_kwargs")


DEFAULT_RANDOM = {"defocus": (-2.0, 2.0), "coma": (0.0, 1.0), "astigmatism": (0.0, 1.5),
                  "field_curvature": (0.0, 1.5)}


#: ``[render] model`` of a prescription rendered with exact real rays (``PSFField(prescription, model=...)``).
REAL_RAYS = "real_rays"


#: The ``[render]`` keys that ``model = "real_rays"`` uses (the others tune the third-order renderer).
REAL_RAYS_RENDER_KEYS = ("model", "boundary", "grid", "kernel_size", "window", "check_finite", "channels",
                         "photometry")


#: ``[render] channels`` values of ``model = "real_rays"``: per-channel kernels from the RGB responses
#: (svblur.psf.spectrum.rgb_response) for 3-channel pictures (lateral and axial colour).
REAL_RAYS_CHANNELS = ("rgb", "camera:sony_a7s2", "camera:nikon_d850", "camera:canon_5d4")  # + camera profiles
#: Keys of a ``[sensor]`` table (or ``--sensor NAME --iso ... --exposure ... --sensor-output ...``): a camera
#: profile (svblur.sensor.CAMERAS) captures each blurred image (docs/sensor.md).
SENSOR_KEYS = ("name", "iso", "exposure", "output")
SENSOR_OUTPUTS = ("processed", "raw")


#: Keys of a ``[prescription]`` table besides those of ``Prescription.to_dict()``.
PRESCRIPTION_EXTRA_KEYS = ("file", "defocus")


#: Keys of a tolerance spec (``tolerances = {...}`` in a lens file, or ``--tolerances JSON``).
TOLERANCE_KEYS = ("standard", "file", "operands", "refocus", "distribution")
#: Keys of one ``operands`` entry (``first``/``last``: 0-based indices of ``prescription.surfaces``).
TOLERANCE_OPERAND_KEYS = ("operand", "first", "last", "low", "high", "distribution", "n_sigma")
#: Keyword limits of ``{"standard": {...}}`` (those of :meth:`svblur.Tolerances.standard`).
STANDARD_KEYS = ("decenter", "tilt", "thickness", "fringes", "index", "abbe", "sensor_tilt")

ZEMAX_SUFFIX = ".zmx"
#: Lens-design files the readers take (Prescription.from_file picks the reader by content).
LENS_FILE_SUFFIXES = (".zmx", ".seq")


class LensSpecError(ValueError):
    """A lens file or lens option is invalid (the message names the file, key and value)."""


@dataclass
class LensSpec:
    """What lens each image gets, and how it is rendered.

    ``kind`` is one of ``"preset"`` (``preset``, ``preset_defocus`` mm), ``"lens"`` (a raw
    :class:`Lens` as ``lens`` dict + ``pixel_pitch``), ``"blur"`` (fixed blur sizes
    ``blur``), ``"random"`` (specs ``random`` for :class:`LensParameterSampler`, and
    ``seed``), ``"prescription"`` (a real lens: ``prescription`` in ``Prescription.to_dict()``
    form, read from the table or the Zemax file ``prescription_source``, the sensor shift
    ``prescription_defocus`` mm, and ``pixel_pitch`` or none: the picture's corner is then the
    lens's maximum field). ``camera`` holds the :class:`VirtualCamera` fields (blur and random
    kinds), ``render`` the options of :func:`svblur.augmentation.lens_blur` (or, with
    ``model = "real_rays"``, those of :data:`REAL_RAYS_RENDER_KEYS`).
    """

    kind: str
    preset: str | None = None
    preset_defocus: float = 0.0
    lens: dict[str, Any] | None = None
    pixel_pitch: float | None = None
    blur: dict[str, float] = field(default_factory=dict)
    random: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    camera: dict[str, Any] = field(default_factory=dict)
    render: dict[str, Any] = field(default_factory=dict)
    prescription: dict[str, Any] | None = None
    prescription_defocus: float = 0.0
    prescription_source: str | None = None
    sensor: dict[str, Any] | None = None  # a [sensor] table: the camera that captures the blurred image
    #: a manufactured copy per image: ``{"source", "refocus", "operands": [Tolerance fields, ...]}``
    tolerances: dict[str, Any] | None = None

    @property
    def real_rays(self) -> bool:
        """Whether the images are rendered through the real lens: a prescription with a real-lens model of
        the catalogue (``[render] model = "real_rays"`` or ``"diffraction"``, :func:`real_lens_models`)."""
        return self.kind == "prescription" and self.render.get("model") in real_lens_models()

    def prescription_obj(self) -> Prescription:
        """The :class:`~svblur.lenses.Prescription` of a ``"prescription"`` spec."""
        assert self.prescription is not None  # parse_lens_spec set it
        return Prescription.from_dict(self.prescription)

    def tolerances_obj(self) -> Tolerances | None:
        """The tolerance budget of the spec (None without ``tolerances``)."""
        if self.tolerances is None:
            return None
        return Tolerances([Tolerance(**t) for t in self.tolerances["operands"]], refocus=self.tolerances["refocus"])

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "preset":
            d.update(preset=self.preset, preset_defocus=self.preset_defocus)
            if self.pixel_pitch is not None:
                d["pixel_pitch"] = self.pixel_pitch
        elif self.kind == "lens":
            d.update(lens=self.lens, pixel_pitch=self.pixel_pitch)
        elif self.kind == "blur":
            d.update(blur=self.blur, camera=self.camera)
        elif self.kind == "prescription":
            # the prescription itself (not the file name): an edited lens file changes the hash
            d.update(prescription=self.prescription, prescription_defocus=self.prescription_defocus)
            if self.pixel_pitch is not None:
                d["pixel_pitch"] = self.pixel_pitch
        else:
            d.update(random=_jsonable(self.random), seed=self.seed, camera=self.camera)
        d["render"] = self.render
        if self.sensor is not None:
            d["sensor"] = self.sensor
        if self.tolerances is not None:
            d.update(tolerances=self.tolerances, seed=self.seed)
        return d

    def config_hash(self, output_format: str) -> str:
        text = json.dumps({"spec": self.to_dict(), "format": output_format}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def camera_obj(self) -> VirtualCamera:
        return VirtualCamera(**self.camera)

    def sampler(self) -> LensParameterSampler:
        return LensParameterSampler(**self.random)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def _fail(where: str, msg: str) -> LensSpecError:
    return LensSpecError(f"{where}: {msg}")


def _number(where: str, key: str, v: Any, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _fail(where, f"{key} must be a finite number, got {v!r}")
    if positive and float(v) <= 0:
        raise _fail(where, f"{key} must be > 0, got {v!r}")
    return float(v)


def _table(where: str, key: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise _fail(where, f"[{key}] must be a table/object, got {type(v).__name__}")
    return dict(v)


def parse_lens_spec(data: Mapping[str, Any], where: str = "lens spec",
                    base_dir: str | os.PathLike | None = None) -> LensSpec:
    """Validate a lens specification (the parsed TOML/JSON) and return a :class:`LensSpec`.

    Top-level keys: exactly one of ``preset`` (a name, or a table ``{name, defocus}``),
    ``lens`` (a table of :class:`Lens` fields, mm), ``blur`` (a table of fixed blur sizes),
    ``random`` (a table of parameter specs, see :class:`~svblur.augmentation.RandomLensBlur`),
    ``prescription`` (a real lens: a table in ``Prescription.to_dict()`` form, or the path of a
    Zemax ``.zmx`` file relative to ``base_dir`` (the lens file's folder), or a table
    ``{file = ...}``; either table may add ``defocus``, the sensor shift in mm passed to
    ``Prescription.to_lens``); optional ``seed`` (int, random only), ``pixel_pitch`` (mm),
    ``camera`` (a table of :class:`VirtualCamera` fields) and ``render`` (a table of render
    options: the fields of :class:`~svblur.augmentation.RenderOptions` but ``psf_kwargs``,
    :data:`RENDER_KEYS`; with a prescription also ``model = "real_rays"``, which takes only
    :data:`REAL_RAYS_RENDER_KEYS`).

    Raises
    ------
    LensSpecError
        With the location, the key (for a prescription, the surface) and the offending value.
    """
    if not isinstance(data, Mapping):
        raise _fail(where, f"the top level must be a table/object, got {type(data).__name__}")
    allowed = {"preset", "lens", "blur", "random", "prescription", "seed", "pixel_pitch", "camera", "render",
               "sensor", "tolerances"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise _fail(where, f"unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    kinds = [k for k in ("preset", "lens", "blur", "random", "prescription") if k in data]
    if len(kinds) != 1:
        raise _fail(where, f"give exactly one of preset / lens / blur / random / prescription, got {kinds or 'none'}")
    kind = kinds[0]
    spec = LensSpec(kind=kind)
    if "pixel_pitch" in data:
        spec.pixel_pitch = _number(where, "pixel_pitch", data["pixel_pitch"], positive=True)
    if "seed" in data:
        if kind != "random" and "tolerances" not in data:
            raise _fail(where, "seed is only used with [random] or tolerances")
        s = data["seed"]
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise _fail(where, f"seed must be an int >= 0, got {s!r}")
        spec.seed = s
    spec.camera = _parse_camera(where, data, kind, spec.pixel_pitch)
    if kind == "prescription":
        _parse_prescription(where, data[kind], spec, Path(base_dir) if base_dir is not None else Path.cwd())
    else:
        {"preset": _parse_preset, "lens": _parse_lens, "blur": _parse_blur_table, "random": _parse_random}[kind](
            where, data[kind], spec)
    spec.render = _parse_render(where, data.get("render", {}), kind)
    if kind == "prescription":
        _check_prescription_renders(where, spec)
    if "tolerances" in data:
        if kind != "prescription":
            raise _fail(where, "tolerances need a real lens: a [prescription] table or a lens-design file")
        spec.tolerances = parse_tolerance_spec(where, data["tolerances"], spec)
    if "sensor" in data:
        spec.sensor = parse_sensor_table(where, data["sensor"])
    return spec


def read_tolerance_option(value: str) -> Any:
    """The value of ``--tolerances``: ``standard``, ``file``, a ``.json`` file's content, or inline JSON."""
    text = value.strip()
    if text in ("standard", "file"):
        return text
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            raise LensSpecError(f"--tolerances: invalid JSON: {err}") from None
    path = Path(text)
    if path.suffix.lower() != ".json":
        raise LensSpecError(f"--tolerances must be 'standard', 'file' (the lens file's TOL operands), a .json file "
                            f"or inline JSON, got {value!r}")
    if not path.is_file():
        raise LensSpecError(f"--tolerances: {str(path)!r} not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LensSpecError(f"--tolerances {str(path)!r}: invalid JSON: {err}") from None


def parse_tolerance_spec(where: str, v: Any, spec: LensSpec) -> dict[str, Any]:
    """A tolerance spec (docs/augmentation.md, "Manufactured copies") made explicit for ``spec``'s lens.

    ``"standard"`` (:meth:`svblur.Tolerances.standard`), ``"file"`` (the ``TOL`` operands of the lens's
    ``.zmx`` file) or a table: exactly one of ``standard`` (``true`` or a table of its limits,
    :data:`STANDARD_KEYS`), ``file = true`` or ``operands`` (a list of ``{operand, first, last, low, high,
    distribution, n_sigma}``, surfaces 0-based), with optional ``refocus`` (default true) and
    ``distribution`` (the default of every operand: ``"normal"``). The result lists every operand (what the
    sidecar and the configuration hash hold).

    Raises
    ------
    LensSpecError
        Naming the key: an unknown key or operand, a bad limit, a budget the lens refuses, decentres or
        tilts that the chosen renderer cannot take.
    """
    where = where if where.startswith("--tolerances") else f"{where}: tolerances"
    t: dict[str, Any] = {str(v): True} if isinstance(v, str) else _table(where, "tolerances", v)
    bad = sorted(set(t) - set(TOLERANCE_KEYS))
    if bad:
        raise _fail(where, f"unknown key(s) {bad}; allowed: {list(TOLERANCE_KEYS)} (or 'standard' / 'file')")
    kinds = [k for k in ("standard", "file", "operands") if k in t]
    if len(kinds) != 1:
        raise _fail(where, f"give exactly one of standard / file / operands, got {kinds or 'none'}")
    refocus = t.get("refocus", True)
    dist = t.get("distribution", "normal")
    if not isinstance(refocus, bool):
        raise _fail(where, f"refocus must be true or false, got {refocus!r}")
    if dist not in DISTRIBUTIONS:
        raise _fail(where, f"distribution must be one of {list(DISTRIBUTIONS)}, got {dist!r}")
    presc = spec.prescription_obj()
    try:
        if "standard" in t:
            limits = t["standard"]
            limits = {} if limits is True else _table(where, "standard", limits)
            bad = sorted(set(limits) - set(STANDARD_KEYS))
            if bad:
                raise _fail(where, f"standard: unknown key(s) {bad}; allowed: {list(STANDARD_KEYS)}")
            budget = Tolerances.standard(presc, distribution=dist, refocus=refocus,
                                         **{k: _number(where, f"standard.{k}", x) for k, x in limits.items()})
        elif "file" in t:
            src = spec.prescription_source
            if t["file"] is not True or src is None or Path(src).suffix.lower() != ZEMAX_SUFFIX:
                raise _fail(where, "'file' reads the TOL operands of the lens's Zemax .zmx file: give the lens as a "
                                   ".zmx file (--lens lens.zmx, or prescription = 'lens.zmx')")
            budget = Tolerances.from_zemax(src, distribution=dist, refocus=refocus)
            if not budget.items:
                raise _fail(where, f"{src!r} has no TOL operands this reader takes (TEDX TEDY TETX TETY TTHI TRAD "
                                   "TFRN TIND TABB)")
        else:
            ops = t["operands"]
            if not isinstance(ops, list) or not ops:
                raise _fail(where, f"operands must be a non-empty list of tables, got {ops!r}")
            items = []
            for k, op in enumerate(ops):
                o = _table(where, f"operands[{k}]", op)
                bad = sorted(set(o) - set(TOLERANCE_OPERAND_KEYS))
                if bad:
                    raise _fail(where, f"operands[{k}]: unknown key(s) {bad}; allowed: {list(TOLERANCE_OPERAND_KEYS)}")
                o.setdefault("distribution", dist)
                try:
                    items.append(Tolerance(**o))
                except (TypeError, ValueError) as err:
                    raise _fail(where, f"operands[{k}]: {err}") from None
            budget = Tolerances(items, refocus=refocus)
        resolve_tolerances(budget, [presc], str(spec.render.get("model")) if spec.real_rays else "to_lens")
    except ValueError as err:
        if isinstance(err, LensSpecError):
            raise
        msg = str(err).replace("tolerances for lenses[0]: ", "").replace(
            "use model='real_rays'", 'use [render] model = "real_rays"')
        raise _fail(where, msg) from None
    return {"source": kinds[0], "refocus": refocus,
            "operands": [{"operand": x.operand, "first": x.first, "last": x.last, "low": x.low, "high": x.high,
                          "distribution": x.distribution, "n_sigma": x.n_sigma} for x in budget.items]}


def parse_sensor_table(where: str, v: Any) -> dict[str, Any]:
    """A ``[sensor]`` table: ``name`` (a camera profile), ``iso`` (default its base ISO), ``exposure`` (the
    picture's white as a fraction of the saturation signal, default 1) and ``output`` (``"processed"``: the
    developed, demosaicked image in the input's format; ``"raw"``: the 16-bit raw mosaic)."""
    from ..sensor import CAMERAS

    t = _table(where, "sensor", v)
    bad = sorted(set(t) - set(SENSOR_KEYS))
    if bad:
        raise _fail(where, f"[sensor] unknown key(s) {bad}; allowed: {list(SENSOR_KEYS)}")
    if t.get("name") not in CAMERAS:
        raise _fail(where, f"[sensor] name must be one of {list(CAMERAS)}, got {t.get('name')!r}")
    out: dict[str, Any] = {"name": t["name"], "output": t.get("output", "processed")}
    if out["output"] not in SENSOR_OUTPUTS:
        raise _fail(where, f"[sensor] output must be one of {list(SENSOR_OUTPUTS)}, got {out['output']!r}")
    out["iso"] = _number(where, "iso", t.get("iso", 100), positive=True)
    out["exposure"] = _number(where, "exposure", t.get("exposure", 1.0), positive=True)
    return out


def _parse_camera(where: str, data: Mapping[str, Any], kind: str, pixel_pitch: float | None) -> dict[str, Any]:
    camera = _table(where, "camera", data.get("camera", {}))
    cam_fields = {"pixel_pitch", "half_field_angle_deg", "pupil_magnification", "wavelength"}
    bad = sorted(set(camera) - cam_fields)
    if bad:
        raise _fail(where, f"[camera] unknown key(s) {bad}; allowed: {sorted(cam_fields)}")
    if camera and kind not in ("blur", "random"):
        raise _fail(where, "[camera] is only used with blur or random lenses")
    if pixel_pitch is not None and kind in ("blur", "random"):
        camera.setdefault("pixel_pitch", pixel_pitch)
    try:
        VirtualCamera(**camera)
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[camera] {err}") from None
    return camera


def _parse_preset(where: str, v: Any, spec: LensSpec) -> None:
    if isinstance(v, str):
        name, defocus = v, 0.0
    else:
        t = _table(where, "preset", v)
        bad = sorted(set(t) - {"name", "defocus"})
        if bad:
            raise _fail(where, f"[preset] unknown key(s) {bad}; allowed: ['defocus', 'name']")
        if "name" not in t:
            raise _fail(where, "[preset] needs a name")
        name, defocus = t["name"], _number(where, "preset.defocus", t.get("defocus", 0.0))
    if name not in PRESETS:
        raise _fail(where, f"unknown preset {name!r}; available: {sorted(PRESETS)}")
    spec.preset, spec.preset_defocus = name, defocus


def _parse_lens(where: str, v: Any, spec: LensSpec) -> None:
    t = _table(where, "lens", v)
    bad = sorted(set(t) - set(LENS_FIELDS))
    if bad:
        raise _fail(where, f"[lens] unknown key(s) {bad}; allowed: {list(LENS_FIELDS)}")
    for k, value in t.items():
        if isinstance(value, str) and value.strip().lstrip("+-").lower() in ("inf", "infinity"):
            continue
        _number(where, f"lens.{k}", value)
    try:
        Lens.from_dict(t)
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[lens] {err}") from None
    if spec.pixel_pitch is None:
        raise _fail(where, "a raw [lens] needs pixel_pitch (mm)")
    spec.lens = t


def _parse_blur_table(where: str, v: Any, spec: LensSpec) -> None:
    t = _table(where, "blur", v)
    allowed_b = set(EFFECTS) | {"f_number", "reference_f_number"}
    bad = sorted(set(t) - allowed_b)
    if bad:
        raise _fail(where, f"[blur] unknown key(s) {bad}; allowed: {sorted(allowed_b)}")
    spec.blur = {k: _number(where, f"blur.{k}", x) for k, x in t.items()}
    try:
        blur_sizes_to_lens((64, 64), camera=spec.camera_obj(), **spec.blur)
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[blur] {err}") from None


def _parse_random(where: str, v: Any, spec: LensSpec) -> None:
    t = _table(where, "random", v)
    allowed_r = set(LensParameterSampler.names)
    bad = sorted(set(t) - allowed_r)
    if bad:
        raise _fail(where, f"[random] unknown key(s) {bad}; allowed: {sorted(allowed_r)}")
    spec.random = {k: (tuple(x) if isinstance(x, list) else x) for k, x in t.items()}
    try:
        spec.sampler()
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[random] {err}") from None


def _parse_prescription(where: str, v: Any, spec: LensSpec, base_dir: Path) -> None:
    """``prescription = "lens.zmx"``, ``[prescription] file = ...`` or a ``Prescription.to_dict()`` table."""
    if isinstance(v, str):
        v = {"file": v}
    t = _table(where, "prescription", v)
    spec.prescription_defocus = _number(where, "prescription.defocus", t.pop("defocus", 0.0))
    if "file" in t:
        if set(t) != {"file"}:
            raise _fail(where, f"[prescription] give a Zemax file or the surfaces, not both (extra keys "
                               f"{sorted(set(t) - {'file'})}); with a file only 'defocus' may be added")
        name = t["file"]
        if not isinstance(name, str) or not name:
            raise _fail(where, f"prescription.file must be the path of a .zmx or .seq file, got {name!r}")
        path = Path(name) if Path(name).is_absolute() else base_dir / name
        if path.suffix.lower() not in LENS_FILE_SUFFIXES:
            raise _fail(where, f"prescription.file must be a Zemax .zmx or CODE V .seq file, got {name!r}")
        if not path.is_file():
            raise _fail(where, f"prescription.file {str(path)!r} not found (a relative path is taken from the lens "
                               "file's folder)")
        try:
            presc = Prescription.from_file(path)
        except (OSError, TypeError, ValueError, KeyError, IndexError) as err:
            raise _fail(where, f"prescription file {str(path)!r}: {err}") from None
        spec.prescription_source = str(path)
    else:
        if "surfaces" not in t:
            raise _fail(where, "[prescription] needs 'surfaces' (Prescription.to_dict() form) or 'file' (a .zmx/.seq "
                               f"file); allowed keys: the Prescription fields and {list(PRESCRIPTION_EXTRA_KEYS)}")
        _check_surfaces(where, t["surfaces"])
        try:
            presc = Prescription.from_dict(t)
        except (TypeError, ValueError, KeyError, IndexError, AttributeError) as err:
            raise _fail(where, f"[prescription] {err}") from None
    if len(presc.batch_shape) != 0:
        raise _fail(where, f"[prescription] must describe one lens, got a batch {tuple(presc.batch_shape)}")
    spec.prescription = presc.to_dict()
    if spec.pixel_pitch is None and presc.field_angle is None and presc.field_height is None:
        raise _fail(where, "a prescription without a maximum field (field_angle / field_height) needs pixel_pitch "
                           "(mm); with a field, the picture's corner is the lens's maximum field")


def _check_surfaces(where: str, surfaces: Any) -> None:
    """Each entry of ``[prescription] surfaces`` a table that ``Surface.from_dict`` takes (errors name the surface)."""
    if not isinstance(surfaces, (list, tuple)) or not surfaces:
        raise _fail(where, f"prescription.surfaces must be a non-empty list of surface tables, got {surfaces!r}")
    for i, sd in enumerate(surfaces):
        if not isinstance(sd, Mapping):
            raise _fail(where, f"[prescription] surface {i + 1} must be a table/object, got {type(sd).__name__}")
        try:
            Surface.from_dict(sd)
        except (TypeError, ValueError, KeyError, IndexError, AttributeError) as err:
            msg = str(err)
            raise _fail(where, f"[prescription] {msg if msg.startswith('surface') else f'surface {i + 1}: {msg}'}"
                        ) from None


def _check_prescription_renders(where: str, spec: LensSpec) -> None:
    """The third-order path needs ``to_lens()`` to work (air around the lens, a field, a finite exit pupil)."""
    if spec.real_rays:
        return
    try:
        spec.prescription_obj().to_lens(defocus=spec.prescription_defocus)
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[prescription] cannot become the paper's Lens (to_lens): {err}; "
                           f"[render] model = {REAL_RAYS!r} renders it with real rays instead") from None


def real_lens_models() -> tuple[str, ...]:
    """The catalogue's models that trace a prescription itself (``"real_rays"``, ``"diffraction"``: its
    real exit pupil); on a prescription they take :data:`REAL_RAYS_RENDER_KEYS`."""
    return tuple(n for n in model_names("prescription") if "prescription" in get_model(n).compute)


def _parse_render(where: str, v: Any, kind: str = "") -> dict[str, Any]:
    render = _table(where, "render", v)
    model = render.get("model")
    if model == REAL_RAYS or (kind == "prescription" and model in real_lens_models()):
        if kind != "prescription":
            raise _fail(where, f"[render] model = {REAL_RAYS!r} needs a real lens: a [prescription] table or a "
                               ".zmx file")
        bad = sorted(set(render) - set(REAL_RAYS_RENDER_KEYS))
        if bad:
            raise _fail(where, f"[render] key(s) {bad} are not used by model = {model!r}; allowed: "
                               f"{list(REAL_RAYS_RENDER_KEYS)}")
        if "channels" in render and render["channels"] not in REAL_RAYS_CHANNELS:
            raise _fail(where, f"[render] channels must be one of {list(REAL_RAYS_CHANNELS)}, got "
                               f"{render['channels']!r}")
        check = {k: x for k, x in render.items() if k not in ("model", "channels")}
    else:
        bad = sorted(set(render) - set(RENDER_KEYS))
        if bad:
            raise _fail(where, f"[render] unknown key(s) {bad}; allowed: {list(RENDER_KEYS)}")
        check = render
    if "grid" in check and isinstance(check["grid"], list):
        check["grid"] = tuple(check["grid"])
    try:
        RenderOptions(**check)
    except (TypeError, ValueError) as err:
        raise _fail(where, f"[render] {err}" + (f" (or {REAL_RAYS!r} with a prescription)"
                                                  if "model must be" in str(err) else "")) from None
    return {k: (list(x) if isinstance(x, tuple) else x) for k, x in render.items()}


def load_lens_spec(path: str | os.PathLike) -> LensSpec:
    """Read and validate a lens file: ``.toml`` (tomllib), ``.json``, or a Zemax ``.zmx`` / CODE V ``.seq`` file
    (the lens itself: ``{"prescription": {"file": path}}``).

    Example (TOML)::

        [random]
        defocus = [-2.0, 2.0]               # px, uniform
        coma = { uniform = [0.0, 1.0], p = 0.5 }
        distortion = { normal = [0.0, 1.0] }  # percent
        seed = 0                            # (top level also accepted)

        [render]
        boundary = "reflect"
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise LensSpecError(f"{where}: lens file not found")
    if p.suffix.lower() in LENS_FILE_SUFFIXES:
        return parse_lens_spec({"prescription": {"file": p.name}}, where, base_dir=p.parent)
    raw = p.read_bytes()
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(raw.decode("utf-8"))
        elif p.suffix.lower() == ".json":
            data = json.loads(raw.decode("utf-8"))
        else:
            raise LensSpecError(f"{where}: lens file must end in .toml, .json, .zmx or .seq, got {p.suffix!r}")
    except tomllib.TOMLDecodeError as err:
        raise LensSpecError(f"{where}: invalid TOML: {err}") from None
    except json.JSONDecodeError as err:
        raise LensSpecError(f"{where}: invalid JSON: {err}") from None
    except UnicodeDecodeError as err:
        raise LensSpecError(f"{where}: not UTF-8 text: {err}") from None
    if isinstance(data, Mapping) and isinstance(data.get("random"), Mapping) and "seed" in data["random"]:
        data = dict(data)
        data["random"] = dict(data["random"])
        data.setdefault("seed", data["random"].pop("seed"))
    return parse_lens_spec(data, where, base_dir=p.parent)
