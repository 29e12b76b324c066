"""``svblur-simulate``: turn a file or a folder of sharp images into a lens-blurred dataset.

For every input image it writes the blurred image and a sidecar JSON (``<output>.json``)
holding everything needed to rebuild it: the lens (Seidel coefficients and geometry), the pixel
pitch, the render options, and for random lenses the person-friendly parameters and the seed.

* Lens: a preset (``--preset ir_telescope``), fixed blur sizes (``--blur defocus=2 coma=1``),
  random per-image lenses (``--random`` with the default ranges, or a ``[random]`` table), a
  lens file (TOML or JSON, see :func:`load_lens_spec`), or a real lens: a ``[prescription]``
  table or a Zemax file (``--lens lens.zmx``), rendered through ``Prescription.to_lens()`` or,
  with ``[render] model = "real_rays"``, with exact real-ray kernels.
* Random lenses are derived from ``--seed`` and the image's relative path only, so sharding,
  resuming and the number of workers never change which lens an image gets.
* Resumable: an image whose output and sidecar exist (with the same configuration hash) is
  skipped. Writes go to a temporary name and are renamed into place, so an interrupted run
  leaves no half-written file; rerun the same command to continue.
* ``--workers N`` processes in parallel; ``--rank/--world-size`` (default: torchrun's
  ``RANK``/``WORLD_SIZE``) split the sorted file list so the same command scales out.
* Unreadable images are reported and skipped (exit status 1 at the end if any failed).

Example::

    svblur-simulate sharp/ blurred/ --random --seed 0 --workers 2
    torchrun --nproc-per-node 4 -m svblur.simulate sharp/ blurred/ --lens lens.toml
"""
from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .. import __version__
from ..augmentation import (
    DEFAULT_RENDER_OPTIONS,
    LensBlur,
    RenderOptions,
    blur_sizes_to_lens,
    lens_blur_sizes,
)
from ..field import PSFField
from ..io.images import (  # re-exported: svblur.simulate.<name> keeps working
    IMAGE_EXTENSIONS,
    LOSSLESS_EXTENSIONS,
    from_tensor,
    list_images,
    read_image,
    read_image_info,
    to_tensor,
    write_image,
    write_json,
)
from ..lenses import Prescription
from ..lenses.tolerances import Tolerances
from ..optics.lens import Lens
from ..presets import PRESETS, SENSORS
from .outputs import (  # re-exported: svblur.simulate.<name> keeps working
    OUTPUT_FORMATS,
    SIDECAR_SUFFIX,
    check_folders,
    check_output_format,
    output_clashes,
    output_paths,
)
from .spec import (  # re-exported: svblur.simulate.<name> keeps working
    DEFAULT_RANDOM,
    PRESCRIPTION_EXTRA_KEYS,
    REAL_RAYS,
    REAL_RAYS_CHANNELS,
    REAL_RAYS_RENDER_KEYS,
    RENDER_KEYS,
    SENSOR_OUTPUTS,
    ZEMAX_SUFFIX,
    LensSpec,
    LensSpecError,
    load_lens_spec,
    parse_lens_spec,
    parse_sensor_table,
    parse_tolerance_spec,
    read_tolerance_option,
    real_lens_models,
)

__all__ = [
    "LensSpec",
    "LensSpecError",
    "load_lens_spec",
    "parse_lens_spec",
    "list_images",
    "shard",
    "image_seed",
    "capture_array",
    "process_image",
    "rebuild_from_sidecar",
    "prescription_for_image",
    "main",
    # moved to svblur.cli.spec and svblur.io.images (issue 17), still reachable here
    "LOSSLESS_EXTENSIONS", "SIDECAR_SUFFIX", "PRESCRIPTION_EXTRA_KEYS", "REAL_RAYS_CHANNELS", "REAL_RAYS_RENDER_KEYS",
    "RENDER_KEYS", "ZEMAX_SUFFIX",
]

SIDECAR_FORMAT = "svblur-simulate/1"


# ----------------------------------------------------------------------------------------
# the lens specification
# ----------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------
# files, shards, seeds
# ----------------------------------------------------------------------------------------


def shard(items: Sequence[Any], rank: int, world_size: int) -> list[Any]:
    """Items ``rank, rank + world_size, ...``: the shards of all ranks partition ``items``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
    return list(items[rank::world_size])


def image_seed(seed: int, image_id: str) -> int:
    """A 63-bit seed from the run seed and the image's identity (its relative path)."""
    digest = hashlib.sha256(f"{int(seed)}\0{image_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


# ----------------------------------------------------------------------------------------
# image I/O
# ----------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------
# one image
# ----------------------------------------------------------------------------------------
def prescription_for_image(spec: LensSpec, image_id: str) -> tuple[Prescription, dict[str, Any] | None]:
    """The prescription an image is rendered with, and its tolerance record (None without tolerances).

    With ``tolerances``: a manufactured copy, its errors drawn from ``image_seed(seed, "tolerances/" + id)``
    (the run's seed and the image's relative path only, so shards, resumes and workers agree); the record
    holds them (``errors``: operand, first, last, value) and ``refocus``, which
    :meth:`svblur.Tolerances.replay` turns back into the same copy.
    """
    presc = spec.prescription_obj()
    budget = spec.tolerances_obj()
    if budget is None:
        return presc, None
    assert spec.tolerances is not None  # tolerances_obj() read it
    s = image_seed(spec.seed, "tolerances/" + image_id)
    values = budget.draw(torch.Generator().manual_seed(s))[0]
    record = {"source": spec.tolerances["source"], "refocus": budget.refocus, "seed": spec.seed, "image_seed": s,
              "errors": budget.errors(values)}
    return budget.apply(presc, values), record


def lens_for_image(spec: LensSpec, image_id: str,
                   image_size: tuple[int, int]) -> tuple[Lens | None, float, dict[str, Any]]:
    """The lens, pixel pitch and sidecar extras for one image (deterministic in its id).

    The lens is ``None`` for a prescription rendered with real rays (``spec.real_rays``): the
    prescription (in the extras) is then the lens.
    """
    extras: dict[str, Any] = {}
    if spec.kind == "prescription":
        presc = spec.prescription_obj()
        copy, tol_record = prescription_for_image(spec, image_id)
        extras["prescription"] = spec.prescription  # the nominal lens; a copy is its errors applied to it
        if tol_record is not None:
            extras["tolerances"] = tol_record
        extras["prescription_defocus_mm"] = spec.prescription_defocus
        if spec.prescription_source is not None:
            extras["prescription_source"] = spec.prescription_source
        if spec.pixel_pitch is not None:
            pitch = spec.pixel_pitch
        else:
            pitch = prescription_pixel_pitch(presc, image_size)
            corner_mm = pitch * max(math.hypot((image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0), 0.5)
            extras["sensor_mapping"] = (
                f"the {image_size[0]}x{image_size[1]} picture's corner is the lens's maximum field "
                f"({corner_mm:.4g} mm image height): pixel pitch {pitch * 1000:.4g} µm "
                "(--pixel-pitch or pixel_pitch overrides)"
            )
        lens = None if spec.real_rays else copy.to_lens(defocus=spec.prescription_defocus)
        return lens, float(pitch), extras
    if spec.kind == "preset":
        assert spec.preset is not None  # parse_lens_spec set it
        lens = PRESETS[spec.preset](defocus=spec.preset_defocus)
        sensor = SENSORS[spec.preset]
        extras["preset"] = {"name": spec.preset, "defocus_mm": spec.preset_defocus}
        if spec.pixel_pitch is not None:
            pitch = spec.pixel_pitch
        else:
            # the picture spans the preset's sensor (as svblur-demo does), whatever its size
            pitch = sensor.pixel_pitch_for(image_size)
            extras["sensor_mapping"] = (
                f"the {image_size[0]}x{image_size[1]} picture spans the preset's {sensor.image_size[0]}x"
                f"{sensor.image_size[1]} px x {sensor.pixel_pitch * 1000:.4g} µm sensor: pixel pitch "
                f"{pitch * 1000:.4g} µm (--pixel-pitch overrides)"
            )
    elif spec.kind == "lens":
        assert spec.lens is not None and spec.pixel_pitch is not None  # parse_lens_spec checked them
        lens = Lens.from_dict(spec.lens)
        pitch = float(spec.pixel_pitch)
    elif spec.kind == "blur":
        cam = spec.camera_obj()
        lens = blur_sizes_to_lens(image_size, camera=cam, **spec.blur)
        pitch = cam.pixel_pitch
        extras["blur_sizes"] = dict(spec.blur)
        extras["camera"] = cam.to_dict()
    else:
        cam = spec.camera_obj()
        s = image_seed(spec.seed, image_id)
        g = torch.Generator().manual_seed(s)
        params = spec.sampler()(1, generator=g)
        values = {k: float(v[0]) for k, v in params.items()}
        lens = blur_sizes_to_lens(image_size, camera=cam, **values)
        pitch = cam.pixel_pitch
        extras.update(blur_sizes=values, camera=cam.to_dict(), seed=spec.seed, image_seed=s)
    return lens, float(pitch), extras


def prescription_pixel_pitch(prescription: Prescription, image_size: tuple[int, int]) -> float:
    """Pixel pitch (mm) that puts the corner pixel's centre at the lens's maximum field.

    ``p = h_max / hypot((H − 1)/2, (W − 1)/2)``, ``h_max`` the paraxial image height of the
    prescription's maximum field (``paraxial().field_height``); the optical axis is the image
    centre, as in :class:`svblur.PSFField`.

    Raises
    ------
    ValueError
        The prescription states no maximum field.
    """
    if prescription.field_angle is None and prescription.field_height is None:
        raise ValueError("the prescription has no maximum field (field_angle / field_height): give pixel_pitch")
    h, w = image_size
    corner = max(math.hypot((h - 1) / 2.0, (w - 1) / 2.0), 0.5)
    field_height = prescription.paraxial().field_height
    assert field_height is not None  # the prescription has a field (checked above)
    return abs(float(field_height)) / corner


def shift_sensor(prescription: Prescription, defocus: float) -> Prescription:
    """The prescription with its sensor moved ``defocus`` mm (+ away from the lens), as
    ``Prescription.to_lens(defocus=...)`` moves it in the paper's model (Z2 + defocus)."""
    if defocus == 0.0:
        return prescription
    last = prescription.surfaces[-1]
    moved = last.replace(thickness=float(prescription.image_distance) + float(defocus))
    return prescription.replace(surfaces=prescription.surfaces[:-1] + (moved,))


def _render_options(spec: LensSpec) -> RenderOptions:
    """The render options of a spec (its ``[render]`` table, the camera's wavelength)."""
    opts = RenderOptions.from_dict(spec.render)
    kw = _psf_kwargs(spec)
    return opts.with_psf_kwargs(**kw) if kw else opts


def blur_array(arr: np.ndarray, lens: Lens, pixel_pitch: float, render: RenderOptions | Mapping[str, Any],
               device: str = "cpu", psf_kwargs: Mapping[str, Any] | None = None) -> tuple[np.ndarray, Any]:
    """Blur one image array with ``lens``; returns the array (input dtype) and the plan.

    An alpha channel (LA, RGBA: the last of 2 or 4 channels) is treated as coverage: the colour
    is blurred premultiplied, ``c' = blur(α·c) / blur(α)`` (0 where ``blur(α) = 0``), and the
    alpha is blurred as the coverage it is, ``α' = blur(α)``, so that transparent pixels lend
    no colour to their neighbours.
    """
    opts = render if isinstance(render, RenderOptions) else RenderOptions.from_dict(render)
    if psf_kwargs:
        opts = opts.with_psf_kwargs(**psf_kwargs)
    x, dtype = to_tensor(arr)
    x = x.to(device)
    layer = LensBlur(lens, pixel_pitch, options=opts)
    with torch.no_grad():
        y = _blur_with_alpha(x, layer)
    return from_tensor(y, dtype, arr.ndim), layer.last_plan


def _blur_with_alpha(x: torch.Tensor, blur: Any) -> torch.Tensor:
    """``blur(x)``, with a last alpha channel (2 or 4 channels) blurred premultiplied (see :func:`blur_array`)."""
    if x.shape[1] not in (2, 4):
        return blur(x)
    alpha = x[:, -1:]
    y = blur(torch.cat([x[:, :-1] * alpha, alpha], dim=1))
    a_out = y[:, -1:]
    eps = torch.finfo(y.dtype).eps
    colour = torch.where(a_out > eps, y[:, :-1] / a_out.clamp_min(eps), torch.zeros_like(y[:, :-1]))
    return torch.cat([colour, a_out], dim=1)


def blur_array_real_rays(arr: np.ndarray, prescription: Prescription, pixel_pitch: float,
                         render: Mapping[str, Any], defocus: float = 0.0,
                         device: str = "cpu") -> tuple[np.ndarray, dict[str, Any]]:
    """Blur one image array with the real-lens PSF field of ``prescription``.

    ``PSFField(prescription, model=render["model"])`` (``"real_rays"``, or ``"diffraction"``: the real
    exit pupil; docs/real_rays.md) with the sensor moved
    ``defocus`` mm (:func:`shift_sensor`), the ``[render]`` options ``grid``, ``kernel_size``
    (otherwise the field's own suggestion), ``boundary``, ``window``, ``check_finite`` and ``channels``
    (``"rgb"``: per-channel kernels from :func:`svblur.psf.spectrum.rgb_response`, lateral and axial
    colour, for 3-channel pictures); alpha as in :func:`blur_array`. Returns the array (input dtype)
    and the plan record of the sidecar.

    Raises
    ------
    ValueError
        NaN/inf pixels (unless ``check_finite`` is false), or what the field refuses (a grid
        larger than the image, a lost chief ray, a folding distortion).
    """
    opts = dict(render)
    grid = opts.get("grid")
    x, dtype = to_tensor(arr)
    x = x.to(device)
    if opts.get("check_finite", True) and not bool(torch.isfinite(x).all()):
        raise ValueError("the image has NaN/inf pixels (a NaN pixel spreads over its whole PSF); clean the input, or "
                         "set check_finite = false in [render]")
    h, w = arr.shape[:2]
    channels = opts.get("channels")  # "rgb": per-channel kernels (colour), for 3-channel pictures only
    if channels is not None and int(x.shape[1]) != 3:
        raise ValueError(f"[render] channels = {channels!r} needs a 3-channel (RGB) picture, got {int(x.shape[1])} "
                         "channel(s) (grey, grey+alpha and RGBA pictures: leave channels out)")
    fld = PSFField(shift_sensor(prescription, defocus), (h, w), pixel_pitch,
                   grid=tuple(grid) if grid is not None else None, kernel_size=opts.get("kernel_size"),
                   model=opts.get("model", REAL_RAYS), dtype=x.dtype, device=device, channels=channels,
                   photometry=opts.get("photometry", "unit"))
    boundary = opts.get("boundary", DEFAULT_RENDER_OPTIONS.boundary)
    op_kw = {"window": opts.get("window", DEFAULT_RENDER_OPTIONS.window), "check_finite": False}
    with torch.no_grad():
        y = _blur_with_alpha(x, lambda t: fld.apply(t, boundary=boundary, **op_kw))
    record = {"model": fld.model, "grid": list(fld.grid), "kernel_size": fld.kernel_size,
              "settings": fld.settings.reason, "ray_aiming": fld.ray_aiming, "lost": float(fld.lost),
              "real_distortion": float(fld.real_distortion), "blurred": True, "warped": fld.real_distortion >= 1e-9,
              "channels": None if fld.channels is None else list(fld.channels)}
    return from_tensor(y, dtype, arr.ndim), record


def capture_array(arr: np.ndarray, sensor_table: Mapping[str, Any], seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Capture a blurred picture (values read as linear light, 1 = the format's white) with a camera profile.

    ``processed``: the developed, demosaicked image in the input's dtype; ``raw``: the raw mosaic as
    ``uint16`` (the CFA pattern, black level and gain are in the returned sidecar record).
    """
    from ..sensor import camera_sensor

    sensor = camera_sensor(sensor_table["name"])
    iso, exposure = float(sensor_table["iso"]), float(sensor_table["exposure"])
    x, dtype = to_tensor(arr)
    if sensor.cfa is not None and int(x.shape[1]) not in (1, 3):
        raise ValueError(f"[sensor] needs a grey or RGB picture, got {int(x.shape[1])} channels")
    per_unit = exposure * sensor.saturation_electrons(iso)
    raw = sensor.capture(x.clamp_min(0) * per_unit, iso=iso, generator=torch.Generator().manual_seed(seed))
    record = {"sensor": sensor.to_dict(), "iso": iso, "exposure": exposure, "electrons_per_unit": per_unit,
              "gain_at_iso": sensor.gain_at(iso), "noise_seed": seed, "output": sensor_table["output"]}
    if sensor_table["output"] == "raw":
        return raw[0, 0].numpy().astype(np.uint16), record
    img = sensor.develop(raw, iso=iso, scale=per_unit, demosaic_method="malvar")
    if int(x.shape[1]) == 1 and int(img.shape[1]) == 3:
        img = img.mean(1, keepdim=True)
    return from_tensor(img.clamp(0, 1) if dtype.kind in "ui" else img, dtype, arr.ndim), record


def _psf_kwargs(spec: LensSpec) -> dict[str, Any] | None:
    if spec.kind in ("blur", "random") and spec.camera.get("wavelength") is not None:
        return {"wavelength": spec.camera["wavelength"]}
    return None


def source_stamp(path: Path) -> dict[str, int]:
    """Size and modification time of a source image: a changed source is redone on resume."""
    st = Path(path).stat()
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def _plan_record(plan: Any) -> dict[str, Any]:
    return {"effects": list(plan.effects), "model": plan.model, "grid": list(plan.grid),
            "kernel_size": plan.kernel_size, "kernel_size_needed": plan.kernel_size_needed,
            "kernel_capped": bool(plan.kernel_capped), "path": plan.path, "blurred": bool(plan.n_blurred),
            "warped": bool(plan.n_warped)}


def process_image(path: Path, image_id: str, out_root: Path, spec: LensSpec, *, output_format: str = "auto",
                  overwrite: bool = False, device: str = "cpu") -> dict[str, Any]:
    """Blur one image and write its output and sidecar. Returns a status record.

    ``status`` is ``"done"``, ``"skipped"`` (finished before with the same configuration and
    the same source: size and modification time) or ``"failed"`` (with ``error``); never raises
    for a bad image. ``warning`` is set when the result is not the model's (a capped kernel).
    """
    out_path, side_path = output_paths(out_root, image_id, output_format)
    chash = spec.config_hash(output_format)
    try:
        stamp = source_stamp(path)
    except OSError as err:
        return {"id": image_id, "status": "failed", "error": f"{image_id}: cannot read the source: {err}"}
    if not overwrite and out_path.exists() and side_path.exists():
        try:
            old = json.loads(side_path.read_text())
            if old.get("config_hash") == chash and old.get("source_stamp") == stamp:
                return {"id": image_id, "status": "skipped"}
        except (OSError, ValueError):
            pass  # a damaged sidecar: redo the image
    t0 = time.perf_counter()
    try:
        arr, notes = read_image_info(path)
    except OSError as err:
        return {"id": image_id, "status": "failed", "error": str(err)}
    h, w = arr.shape[:2]
    plan: Any = None
    try:
        lens, pitch, extras = lens_for_image(spec, image_id, (h, w))
        if lens is None:  # a prescription rendered with real rays (its manufactured copy with tolerances)
            out, plan_record = blur_array_real_rays(arr, prescription_for_image(spec, image_id)[0], pitch,
                                                    spec.render, spec.prescription_defocus, device=device)
            render_record: dict[str, Any] = dict(spec.render)
            psf_kwargs_record = None
        else:
            render = _render_options(spec)
            out, plan = blur_array(arr, lens, pitch, render, device=device)
            plan_record = _plan_record(plan)
            render_record = {k: v for k, v in render.to_dict().items() if k != "psf_kwargs"}
            psf_kwargs_record = dict(render.psf_kwargs) or None
    except Exception as err:  # e.g. a lens out of range for this image size, or out of memory
        return {"id": image_id, "status": "failed", "error": f"{image_id}: {_one_line(err)}"}
    sensor_record = None
    if spec.sensor is not None:  # the camera that captures the blurred image (docs/sensor.md)
        try:
            out, sensor_record = capture_array(out, spec.sensor, image_seed(spec.seed, image_id))
        except Exception as err:
            return {"id": image_id, "status": "failed", "error": f"{image_id}: [sensor] {_one_line(err)}"}
    try:
        write_image(out_path, out)
    except Exception as err:  # the encoder could not write this array (format/dtype)
        return {"id": image_id, "status": "failed", "error": f"{image_id}: cannot write {out_path}: {err}"}
    sidecar = {
        "format": SIDECAR_FORMAT,
        "svblur_version": __version__,
        "source": image_id,
        "source_shape": list(arr.shape),
        "source_dtype": str(arr.dtype),
        "source_stamp": stamp,
        "output": out_path.name,
        "lens": None if lens is None else lens.to_dict(),
        "pixel_pitch": pitch,
        "render": render_record,
        "psf_kwargs": psf_kwargs_record,
        **({} if lens is None else
           {"blur_sizes_at_corner": {k: float(v) for k, v in lens_blur_sizes(lens, (h, w), pitch).items()}}),
        "plan": plan_record,
        **({} if sensor_record is None else {"sensor": sensor_record}),
        "spec": spec.to_dict(),
        "config_hash": chash,
        **({"read": notes} if notes else {}),
        **extras,
    }
    warning = plan.warning if plan is not None else None
    if warning:
        sidecar["warning"] = warning
    write_json(side_path, sidecar)  # last: its presence marks the image as finished
    res: dict[str, Any] = {"id": image_id, "status": "done", "seconds": time.perf_counter() - t0}
    if warning:
        res["warning"] = f"{image_id}: {warning}"
    return res


def _one_line(err: BaseException) -> str:
    """An exception as one line: ``Type: message`` (the first line of the message)."""
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}"


def rebuild_from_sidecar(sidecar: str | os.PathLike | Mapping[str, Any], image: np.ndarray | str | os.PathLike,
                         device: str = "cpu") -> np.ndarray:
    """Recompute a blurred image from its sidecar and the source image (bit-identical on the same setup).

    A real-ray rendering (``render.model == "real_rays"``) is rebuilt from the sidecar's
    ``prescription`` and ``prescription_defocus_mm`` (and, with ``tolerances``, its recorded errors applied
    to it: :meth:`svblur.Tolerances.replay`); every other from its ``lens`` (a copy's ``to_lens()``).
    """
    side = json.loads(Path(sidecar).read_text()) if not isinstance(sidecar, Mapping) else sidecar
    if side.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"not an svblur-simulate sidecar (format {side.get('format')!r})")
    arr = read_image(Path(image)) if not isinstance(image, np.ndarray) else image
    if "prescription" in side and side.get("render", {}).get("model") in real_lens_models():
        presc = Prescription.from_dict(side["prescription"])
        tol = side.get("tolerances")
        if tol is not None:  # the manufactured copy: the recorded errors on the nominal lens
            presc = Tolerances.replay(presc, tol["errors"], refocus=bool(tol["refocus"]))
        out, _ = blur_array_real_rays(arr, presc, float(side["pixel_pitch"]), side["render"],
                                      float(side.get("prescription_defocus_mm", 0.0)), device=device)
    else:
        lens = Lens.from_dict(side["lens"])
        render = dict(side.get("render", {}))
        if isinstance(render.get("grid"), list):
            render["grid"] = tuple(render["grid"])
        out, _ = blur_array(arr, lens, float(side["pixel_pitch"]), render, device=device,
                            psf_kwargs=side.get("psf_kwargs"))
    if side.get("sensor") is not None:  # the same capture: the sensor, ISO, exposure and noise seed it recorded
        rec = side["sensor"]
        table = {"name": rec["sensor"]["name"], "iso": rec["iso"], "exposure": rec["exposure"], "output": rec["output"]}
        out, _ = capture_array(out, table, int(rec["noise_seed"]))
    return out


# ----------------------------------------------------------------------------------------
# workers
# ----------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _exit_with_parent(parent_pid: int) -> None:
    """Make this worker exit when its parent dies (a SIGKILLed run leaves no orphans).

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; everywhere: a daemon thread that polls the
    parent's pid once a second (an orphan is re-parented, so ``getppid()`` changes).
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the thread below does it
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="svblur-parent-watch", daemon=True).start()


def _worker_init(out_root: str, spec: LensSpec, output_format: str, overwrite: bool, device: str, threads: int,
                 parent_pid: int | None = None) -> None:
    if parent_pid is not None:  # a worker process (not an in-process call)
        # Ctrl-C goes to the whole process group: the parent decides (it cancels pending images
        # and waits for the ones in progress, whose writes are atomic), so workers ignore SIGINT
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        _exit_with_parent(parent_pid)
    torch.set_num_threads(max(1, threads))
    _WORKER.update(out_root=Path(out_root), spec=spec, output_format=output_format, overwrite=overwrite,
                   device=device)


def _worker_run(path: str, image_id: str) -> dict[str, Any]:
    w = _WORKER
    return process_image(Path(path), image_id, w["out_root"], w["spec"], output_format=w["output_format"],
                         overwrite=w["overwrite"], device=w["device"])


# ----------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------
def _parse_blur(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        for part in item.split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise LensSpecError(f"--blur: expected KEY=VALUE, got {part!r}")
            k, v = part.split("=", 1)
            try:
                out[k.strip()] = float(v)
            except ValueError:
                raise LensSpecError(f"--blur: {k.strip()} must be a number, got {v!r}") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="svblur-simulate",
        description="Blur a file or folder of images with a lens (preset, lens file, fixed blur sizes or random "
                    "per-image lenses); writes the blurred images and a sidecar JSON per image.",
    )
    ap.add_argument("input", help="an image file or a folder of images (searched recursively)")
    ap.add_argument("output", help="output folder (mirrors the input tree)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--preset", help="a preset lens name (svblur.presets.PRESETS)")
    src.add_argument("--lens", metavar="FILE", help="a lens file (.toml or .json; see docs/augmentation.md) or a "
                     "lens-design file (Zemax .zmx or CODE V .seq)")
    src.add_argument("--blur", nargs="+", metavar="KEY=VALUE",
                     help="fixed blur sizes: defocus, spherical, coma, astigmatism, field_curvature (px at the "
                          "corner), distortion (%%), f_number")
    src.add_argument("--random", action="store_true",
                     help="a random lens per image with the default ranges (a lens file's [random] sets others)")
    ap.add_argument("--preset-defocus", type=float, default=0.0, help="sensor shift for --preset, mm (default 0)")
    ap.add_argument("--tolerances", metavar="SPEC", default=None,
                    help="a manufactured copy of the --lens prescription per image: 'standard' (Tolerances.standard), "
                         "'file' (the .zmx file's TOL operands), a .json file or inline JSON (docs/augmentation.md, "
                         "\"Manufactured copies\"); the drawn errors go to the sidecar")
    ap.add_argument("--seed", type=int, default=None, help="seed for random lenses and tolerances (default 0)")
    ap.add_argument("--pixel-pitch", type=float, default=None, help="pixel pitch in mm (overrides the preset's)")
    ap.add_argument("--format", default="auto", type=str.lower, choices=OUTPUT_FORMATS, metavar="FORMAT",
                    help="output format: auto (keep png/tif/bmp, write png for lossy inputs; the output keeps the "
                         "source name, with the new extension appended when it changes: a.jpg -> a.jpg.png), "
                         + ", ".join(OUTPUT_FORMATS[1:]))
    ap.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    ap.add_argument("--rank", type=int, default=None, help="this shard (default: $RANK or 0)")
    ap.add_argument("--world-size", type=int, default=None, help="number of shards (default: $WORLD_SIZE or 1)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (cuda:$LOCAL_RANK when available)")
    ap.add_argument("--overwrite", action="store_true", help="redo finished images")
    ap.add_argument("--explain", action="store_true", help="say what would be computed for the first image; exit")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--photometry", choices=("unit", "relative"), default=None,
                    help="relative: the lens's relative illumination darkens the corners (docs/sensor.md); "
                         "overrides [render] photometry")
    ap.add_argument("--sensor", metavar="NAME", default=None,
                    help="capture each blurred image with a camera profile (sony_a7s2, nikon_d850, canon_5d4; "
                         "docs/sensor.md); the sidecar records the sensor")
    ap.add_argument("--iso", type=float, default=None, help="ISO of --sensor (default the camera's base ISO)")
    ap.add_argument("--exposure", type=float, default=None,
                    help="--sensor: the picture's white as a fraction of the saturation signal (default 1)")
    ap.add_argument("--sensor-output", choices=SENSOR_OUTPUTS, default=None,
                    help="--sensor: processed (developed, demosaicked; default) or raw (16-bit mosaic)")
    ap.add_argument("--depth", metavar="DIR", help="depth of field from the depth maps in DIR: a separate mode with "
                    "its own options (--focus-distance, --depth-units; `svblur-simulate --depth DIR --help`)")
    return ap


def spec_from_args(args: argparse.Namespace) -> LensSpec:
    from .spec import _parse_render

    spec = _lens_spec_from_args(args)
    tol = getattr(args, "tolerances", None)
    if tol is not None:
        if spec.kind != "prescription":
            raise LensSpecError("--tolerances needs --lens with a real lens (a [prescription] table or a .zmx/.seq "
                                "file)")
        spec.tolerances = parse_tolerance_spec("--tolerances", read_tolerance_option(tol), spec)
    photometry = getattr(args, "photometry", None)
    if photometry is not None:
        spec.render = _parse_render("--photometry", {**spec.render, "photometry": photometry}, spec.kind)
    name = getattr(args, "sensor", None)
    sensor_flags = {k: getattr(args, a, None) for k, a in (("iso", "iso"), ("exposure", "exposure"),
                                                            ("output", "sensor_output"))}
    if name is not None or any(v is not None for v in sensor_flags.values()):
        table = dict(spec.sensor or {})
        if name is not None:
            table["name"] = name
        table.update({k: v for k, v in sensor_flags.items() if v is not None})
        spec.sensor = parse_sensor_table("command line", table)
    return spec


def _lens_spec_from_args(args: argparse.Namespace) -> LensSpec:
    if args.lens is not None:
        spec = load_lens_spec(args.lens)
        if args.seed is not None:
            if spec.kind != "random" and spec.tolerances is None and getattr(args, "tolerances", None) is None:
                raise LensSpecError("--seed is only used with random lenses or --tolerances")
            spec.seed = args.seed
        if args.pixel_pitch is not None:
            spec.pixel_pitch = args.pixel_pitch
            if spec.kind in ("blur", "random"):
                spec.camera["pixel_pitch"] = args.pixel_pitch
        return spec
    data: dict[str, Any] = {}
    if args.preset is not None:
        data["preset"] = {"name": args.preset, "defocus": args.preset_defocus}
    elif args.blur is not None:
        data["blur"] = _parse_blur(args.blur)
    else:
        data["random"] = {k: list(v) for k, v in DEFAULT_RANDOM.items()}
        data["seed"] = 0 if args.seed is None else args.seed
    if args.seed is not None and "random" not in data:
        raise LensSpecError("--seed is only used with random lenses")
    if args.pixel_pitch is not None:
        data["pixel_pitch"] = args.pixel_pitch
    return parse_lens_spec(data, "command line")


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    if v is None or v == "":
        return default
    try:
        return int(v)
    except ValueError:
        raise SystemExit(f"svblur-simulate: environment variable {name}={v!r} is not an integer") from None


def _resolve_device(device: str) -> str:
    if device == "auto":
        if torch.cuda.is_available():
            return f"cuda:{_env_int('LOCAL_RANK', 0) % torch.cuda.device_count()}"
        return "cpu"
    try:
        torch.device(device)
    except (RuntimeError, TypeError):
        raise LensSpecError(f"--device: unknown device {device!r}") from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise LensSpecError(f"--device {device}: CUDA is not available")
    return device


def _error(msg: str) -> int:
    print(f"svblur-simulate: error: {msg}", file=sys.stderr)
    return 2


def _make_output_folder(out_root: Path) -> str | None:
    try:
        out_root.mkdir(parents=True, exist_ok=True)
        probe = out_root / f".svblur-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        return f"cannot create or write the output folder {str(out_root)!r}: {err.strerror or err}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``svblur-simulate``; returns the exit status (0 ok, 1 some images failed,
    2 bad arguments, lens file or folders, 130 interrupted)."""
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if any(a == "--depth" or a.startswith("--depth=") for a in argv_list):
        # depth of field from depth maps (svblur.depth.cli imports this module: imported here)
        from .depth import main as depth_main

        return depth_main(argv_list)
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        spec = spec_from_args(args)
        device = _resolve_device(args.device)
        output_format = check_output_format(args.format)
    except LensSpecError as err:
        return _error(str(err))
    rank = args.rank if args.rank is not None else _env_int("RANK", 0)
    world = args.world_size if args.world_size is not None else _env_int("WORLD_SIZE", 1)
    if world < 1 or not 0 <= rank < world:
        return _error(f"need 0 <= rank < world_size, got rank={rank}, world_size={world}")
    if args.workers < 1:
        return _error(f"--workers must be >= 1, got {args.workers}")
    in_root, out_root = Path(args.input), Path(args.output)
    why = check_folders(in_root, out_root)
    if why:
        return _error(why)
    try:
        files = list_images(in_root, exclude=out_root)
    except FileNotFoundError as err:
        return _error(str(err))
    clashes = output_clashes(files, out_root, output_format)
    if clashes:
        shown = "; ".join(" and ".join(ids) for ids in clashes[:3])
        return _error(f"{len(clashes)} group(s) of inputs would write the same output file ({shown}"
                      f"{'; ...' if len(clashes) > 3 else ''}): rename them")
    if not files:
        print(f"svblur-simulate: no images under {str(in_root)!r} (extensions {', '.join(IMAGE_EXTENSIONS)}); "
              "nothing to do", file=sys.stderr)
        return 0
    mine = shard(files, rank, world)
    if args.explain:
        return _explain(mine, spec, device)
    why = _make_output_folder(out_root)
    if why:
        return _error(why)
    return _run(args, spec, device, output_format, out_root, mine, files, rank, world)


def _run(args: argparse.Namespace, spec: LensSpec, device: str, output_format: str, out_root: Path,
         mine: Sequence[tuple[Path, str]], files: Sequence[tuple[Path, str]], rank: int, world: int) -> int:
    counts = {"done": 0, "skipped": 0, "failed": 0}
    failures: list[str] = []
    warned: list[str] = []
    bar = tqdm(total=len(mine), desc=f"svblur-simulate [{rank}/{world}]", unit="img", disable=args.quiet,
               file=sys.stderr)

    def record(res: dict[str, Any]) -> None:
        counts[res["status"]] += 1
        if res["status"] == "failed":
            failures.append(res["error"])
            bar.write(f"skipped (failed): {res['error']}", file=sys.stderr)
        if res.get("warning"):
            warned.append(res["warning"])
            bar.write(f"warning: {res['warning']}", file=sys.stderr)
        bar.set_postfix(done=counts["done"], skipped=counts["skipped"], failed=counts["failed"], refresh=False)
        bar.update(1)

    interrupted = False
    try:
        if args.workers == 1:
            for path, image_id in mine:
                record(process_image(path, image_id, out_root, spec, output_format=output_format,
                                     overwrite=args.overwrite, device=device))
        else:
            interrupted = _run_pool(args, spec, device, output_format, out_root, mine, record, bar)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    summary = (f"svblur-simulate [{rank}/{world}]: {counts['done']} done, {counts['skipped']} already finished, "
               f"{counts['failed']} failed, of {len(mine)} in this shard ({len(files)} in all)")
    if warned:
        summary += f"; {len(warned)} with a warning (see above and the sidecars' 'warning')"
    print(summary, file=sys.stderr)
    if interrupted:
        print("svblur-simulate: interrupted; finished images are kept, rerun the same command to resume",
              file=sys.stderr)
        return 130
    return 1 if failures else 0


def _run_pool(args: argparse.Namespace, spec: LensSpec, device: str, output_format: str, out_root: Path,
              mine: Sequence[tuple[Path, str]], record: Any, bar: Any) -> bool:
    """Process ``mine`` with ``args.workers`` spawned workers; returns True when interrupted.

    Ctrl-C: pending images are cancelled at once and the images in progress (at most one per
    worker, written atomically) are awaited and counted, so the summary matches the disk; a
    second Ctrl-C kills the workers (their images in progress are then not written).
    """
    threads = max(1, (os.cpu_count() or 1) // args.workers)
    pool = ProcessPoolExecutor(
        max_workers=args.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
        initargs=(str(out_root), spec, output_format, args.overwrite, device, threads, os.getpid()),
    )
    futures = [pool.submit(_worker_run, str(path), image_id) for path, image_id in mine]
    recorded: set[int] = set()
    try:
        for fut in as_completed(futures):
            recorded.add(id(fut))
            record(fut.result())
        pool.shutdown(wait=True)
        return False
    except KeyboardInterrupt:
        pass
    except BrokenProcessPool:
        pool.shutdown(wait=False, cancel_futures=True)
        return True
    for fut in futures:
        fut.cancel()
    running = [f for f in futures if not f.cancelled() and not f.done()]
    bar.write(f"svblur-simulate: stopping; waiting for {len(running)} image(s) in progress (Ctrl-C again to abort "
              "them)", file=sys.stderr)
    try:
        wait(running)
    except KeyboardInterrupt:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.kill()
    for fut in futures:  # every finished image is counted once: the summary matches the disk
        if id(fut) not in recorded and fut.done() and not fut.cancelled() and fut.exception() is None:
            record(fut.result())
    pool.shutdown(wait=False, cancel_futures=True)
    return True


def _explain(mine: Sequence[tuple[Path, str]], spec: LensSpec, device: str) -> int:
    print(f"lens spec: {json.dumps(spec.to_dict(), sort_keys=True, default=str)}")
    for path, image_id in mine:
        try:
            arr = read_image(path)
        except OSError as err:
            print(f"skipped (unreadable): {err}")
            continue
        h, w = arr.shape[:2]
        c = 1 if arr.ndim == 2 else arr.shape[2]
        print(f"first image {image_id} ({h}x{w}x{c}):")
        try:
            lens, pitch, extras = lens_for_image(spec, image_id, (h, w))
            plan = None if lens is None else LensBlur(lens, pitch, options=_render_options(spec)).plan((1, c, h, w))
        except Exception as err:  # what the run would report for this image, as one line
            print(f"  the run would fail on this image: {_one_line(err)}")
            return 1
        if "sensor_mapping" in extras:
            print("  sensor mapping: " + extras["sensor_mapping"])
        if "tolerances" in extras:
            errs = extras["tolerances"]["errors"]
            print(f"  a manufactured copy per image ({len(errs)} operands drawn from --seed and the image's path, "
                  "recorded in the sidecar): one Tolerances.apply (and refocus) per image, then "
                  + ("its own real-lens PSF field" if plan is None else "its to_lens()"))
        if plan is None:
            print(f"  real-lens PSF field of the prescription (PSFField(prescription, model="
                  f"{spec.render.get('model')!r})) at pixel "
                  f"pitch {pitch * 1000:.4g} µm, sensor shift {spec.prescription_defocus:g} mm; grid and kernel size "
                  + ("from [render]" if "grid" in spec.render and "kernel_size" in spec.render
                     else "suggested by the field when it is built"))
            return 0
        if "blur_sizes" in extras:
            print("  blur sizes: " + ", ".join(f"{k}={v:.3g}" for k, v in extras["blur_sizes"].items()))
        print(plan.explain())
        return 0
    print("no readable image in this shard")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
