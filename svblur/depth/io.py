"""Reading depth maps: 16-bit PNG/TIFF, ``.npy``, and ``.exr`` when a reader is installed.

A depth map holds the object distance of each pixel. Stored values are converted to mm with
``units``: ``"mm"``, ``"cm"``, ``"m"``, or a number (mm per stored unit, e.g. ``3.90625`` for
KITTI's 1/256 m). Integer images are taken as raw counts (not normalised to [0, 1]).
Values that are 0, negative or non-finite (except ``inf``) mark *missing* depth: with
``missing="inf"`` (default) they become ``inf`` (the far background), with ``"error"`` they are
refused.
"""
from __future__ import annotations

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from torch import Tensor

__all__ = ["read_depth", "depth_units_mm", "DEPTH_EXTENSIONS", "find_depth_file"]

DEPTH_EXTENSIONS = (".npy", ".png", ".tif", ".tiff", ".exr")
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def depth_units_mm(units: str | float) -> float:
    """mm per stored unit for ``units`` (a name or a positive number).

    Raises
    ------
    ValueError
        An unknown name or a non-positive number.
    """
    if isinstance(units, str):
        if units in _UNITS:
            return _UNITS[units]
        try:
            units = float(units)
        except ValueError:
            raise ValueError(f"depth units must be one of {sorted(_UNITS)} or a number (mm per unit), "
                             f"got {units!r}") from None
    v = float(units)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"depth units must be a finite number > 0 (mm per unit), got {units!r}")
    return v


def _read_exr(path: Path) -> np.ndarray:
    try:
        return np.asarray(iio.imread(path))
    except Exception as err:  # no EXR plugin (imageio needs freeimage or OpenEXR support)
        raise OSError(f"cannot read {path}: no EXR reader is installed ({err}); convert it to .npy or a 16-bit PNG")\
            from err


def read_depth(path: str | Path, units: str | float = "mm", *, missing: str = "inf") -> Tensor:
    """A depth map file as a float64 tensor ``(1, 1, H, W)`` of object distances in mm.

    Multi-channel images take their first channel.

    Raises
    ------
    OSError
        Unreadable file or unsupported extension.
    ValueError
        Bad ``units``/``missing``, not a 2-D map, or missing values with ``missing="error"``.
    """
    p = Path(path)
    scale = depth_units_mm(units)
    if missing not in ("inf", "error"):
        raise ValueError(f"missing must be 'inf' or 'error', got {missing!r}")
    ext = p.suffix.lower()
    if ext not in DEPTH_EXTENSIONS:
        raise OSError(f"{p}: unsupported depth map extension {ext!r} (use one of {list(DEPTH_EXTENSIONS)})")
    if ext == ".npy":
        arr = np.load(p, allow_pickle=False)
    elif ext == ".exr":
        arr = _read_exr(p)
    else:
        arr = np.asarray(iio.imread(p))
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise ValueError(f"{p}: a depth map must be 2-D (H, W), got shape {arr.shape}")
    d = torch.from_numpy(np.ascontiguousarray(arr.astype(np.float64))) * scale
    bad = ~(d > 0) | torch.isnan(d)
    if bool(bad.any()):
        if missing == "error":
            raise ValueError(f"{p}: {int(bad.sum())} pixels have no valid depth (0, negative or NaN)")
        d = torch.where(bad, torch.full_like(d, math.inf), d)
    return d[None, None]


def find_depth_file(depth_root: Path, image_id: str) -> Path | None:
    """The depth map of image ``image_id`` (a relative path) under ``depth_root``: the same
    relative path with the image's extension, or with it replaced by (or followed by) one of
    :data:`DEPTH_EXTENSIONS`. ``None`` when there is none."""
    rel = Path(image_id)
    candidates = [depth_root / rel]
    for ext in DEPTH_EXTENSIONS:
        candidates += [(depth_root / rel).with_suffix(ext), (depth_root / rel).with_name(rel.name + ext)]
    for c in candidates:
        if c.is_file() and c.suffix.lower() in DEPTH_EXTENSIONS:
            return c
    return None
