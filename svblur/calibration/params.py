"""The fitted parameters of a calibration: names, the vector ↔ Lens map, pixel ↔ sensor geometry.

A calibration fits a subset of the lens fields (``FITTABLE``) and keeps the rest at the values
of a base :class:`~svblur.Lens`. The vector of fitted values is float64, in the lens's own
units (mm⁻³ for B, …, mm for z2 and aperture_radius). Pixel (row, col) maps to the paraxial
sensor point ``u = ((col − axis_col)·p, (row − axis_row)·p)`` (``docs/architecture.md``), the
point that :func:`~svblur.psf_moments` and :func:`~svblur.psf_kernel` take with
``plane="sensor"``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.autograd.forward_ad as fwAD
from torch import Tensor

from .._checks import as_float64
from ..optics import Lens

__all__ = [
    "known_geometry",
    "FITTABLE",
    "COEFFICIENTS",
    "check_fit_names",
    "source_points",
    "lens_from_vector",
    "vector_from_lens",
    "pixel_to_sensor",
    "sensor_to_pixel",
    "forward_jacobian",
    "natural_units",
    "difference_steps",
]

#: Lens fields a calibration may fit.
FITTABLE: tuple[str, ...] = ("B", "C", "D", "E", "F", "z2", "aperture_radius")
#: The five Seidel coefficients.
COEFFICIENTS: tuple[str, ...] = ("B", "C", "D", "E", "F")


def check_fit_names(fit: object) -> tuple[str, ...]:
    """Validate ``fit=``: a non-empty sequence of distinct names from ``FITTABLE``.

    Raises
    ------
    TypeError, ValueError
    """
    if isinstance(fit, str):
        fit = (fit,)
    if not isinstance(fit, Sequence) or not all(isinstance(n, str) for n in fit):
        raise TypeError(f"fit must be a sequence of parameter names from {FITTABLE}, got {fit!r}")
    names = tuple(fit)
    bad = [n for n in names if n not in FITTABLE]
    if bad:
        raise ValueError(f"fit names {bad} are not fittable; choose from {FITTABLE}")
    if not names:
        raise ValueError(f"fit must name at least one parameter from {FITTABLE}")
    if len(set(names)) != len(names):
        raise ValueError(f"fit lists a parameter twice: {names}")
    return tuple(n for n in FITTABLE if n in names)  # canonical order


def lens_from_vector(base: Lens, names: Sequence[str], values: Tensor) -> Lens:
    """``base`` with the fields ``names`` set to ``values`` (differentiable)."""
    return base.replace(**{n: values[i] for i, n in enumerate(names)})


def vector_from_lens(lens: Lens, names: Sequence[str]) -> Tensor:
    """The fields ``names`` of a scalar lens as a float64 vector."""
    return torch.stack([getattr(lens, n).detach().reshape(()) for n in names]).double()


def pixel_to_sensor(rows: Tensor, cols: Tensor, axis: tuple[float, float], pitch: float) -> tuple[Tensor, Tensor]:
    """Pixel (row, col) → paraxial sensor point (x, y) in mm."""
    return (cols - axis[1]) * pitch, (rows - axis[0]) * pitch


def sensor_to_pixel(x: Tensor, y: Tensor, axis: tuple[float, float], pitch: float) -> tuple[Tensor, Tensor]:
    """Sensor point (x, y) in mm → pixel (row, col)."""
    return y / pitch + axis[0], x / pitch + axis[1]


def forward_jacobian(fn: Callable[[Tensor], Tensor], v: Tensor, tangents: Tensor | None = None) -> Tensor:
    """Columns ∂fn/∂v · e_k by forward-mode AD, one pass per column: ``[n_out, n_cols]``.

    ``tangents`` ``[n_cols, n]`` (default the identity) are the directions; a tangent that moves
    several independent parameters at once (one per spot) gives all their columns in one pass
    when each output depends on one of them only.
    """
    n = v.numel()
    tan = torch.eye(n, dtype=v.dtype) if tangents is None else tangents
    cols = []
    for k in range(tan.shape[0]):
        with fwAD.dual_level():
            out = fn(fwAD.make_dual(v, tan[k].reshape(v.shape)))
            t = fwAD.unpack_dual(out).tangent
        cols.append(torch.zeros(out.numel(), dtype=torch.float64) if t is None else t.reshape(-1).double())
    return torch.stack(cols, dim=1)


def natural_units(base: Lens, names: Sequence[str], pitch: float) -> Tensor:
    """The change of each field that alters the blur by about one pixel (third-order estimates).

    B: p/(Z2R³) (spherical blur Z2·B·R³); C, D: 100p/(R Z2) (astigmatic blur C R θ² Z2 at
    θ ≈ 0.1); F: 10p/(R²Z2) (coma F R² θ Z2); E: 0.01; z2: p Z2/(|M|R) (defocus blur);
    aperture_radius: 1 % of R.
    """
    R, Z2 = float(base.aperture_radius), float(base.z2)
    M = abs(float(base.pupil_magnification))
    u = {
        "B": pitch / (Z2 * R**3),
        "C": 100 * pitch / (R * Z2),
        "D": 100 * pitch / (R * Z2),
        "E": 1e-2,
        "F": 10 * pitch / (R * R * Z2),
        "z2": pitch * Z2 / (M * R),
        "aperture_radius": 1e-2 * R,
    }
    return torch.tensor([u[n] for n in names], dtype=torch.float64)


def difference_steps(v: Tensor, base: Lens, names: Sequence[str], pitch: float, rel: float = 1e-6) -> Tensor:
    """Central-difference steps: ``rel`` of each field's size or of its natural unit, whichever is larger."""
    unit = natural_units(base, names, pitch)
    steps = rel * torch.maximum(v.detach().abs(), unit)
    assert all(math.isfinite(float(h)) for h in steps)
    return steps


def source_points(
    lens: Lens, pitch: float, axis: tuple[float, float], positions: Tensor | None, centroids: Tensor
) -> tuple[Tensor, Tensor]:
    """Paraxial sensor points u (mm) of the spots.

    The given ideal positions (pixel row, column) when there are any; otherwise the measured
    centroids c mapped back through the centroid law (``docs/model.md`` §4, first moments)
    ``c = u · (1 − F R² − E M² |u|²/Z2²)`` by a fixed-point iteration (8 steps: the bracket is
    within a few per cent of 1, so each step gains about two digits).
    """
    if positions is not None:
        r, c = positions[:, 0], positions[:, 1]
        return (c - axis[1]) * pitch, (r - axis[0]) * pitch
    cx = (centroids[:, 1] - axis[1]) * pitch
    cy = (centroids[:, 0] - axis[0]) * pitch
    k2 = (lens.pupil_magnification / lens.z2) ** 2
    ux, uy = cx, cy
    for _ in range(8):
        shrink = 1.0 - lens.F * lens.aperture_radius**2 - lens.E * k2 * (ux * ux + uy * uy)
        ux, uy = cx / shrink, cy / shrink
    return ux, uy


def known_geometry(lens: Any, aperture_radius: float | None, pupil_magnification: float | None, z1: float | None,
                   z2: float | None) -> tuple[float, float, float, float]:
    """The known geometry of a fit, ``(R, M, Z1, Z2)``: from ``lens`` (a scalar :class:`~svblur.optics.Lens`,
    its coefficients ignored) or from the four numbers.

    Raises
    ------
    TypeError
        Both or neither given, or ``lens`` not a Lens.
    ValueError
        A batched ``lens``.
    """
    numbers = (aperture_radius, pupil_magnification, z1, z2)
    if lens is not None:
        if any(v is not None for v in numbers):
            raise TypeError("give the known geometry as lens= or as aperture_radius=, pupil_magnification=, z1=, z2=, "
                            "not both")
        if not isinstance(lens, Lens):
            raise TypeError(f"lens must be a svblur.Lens (its geometry is used), got {type(lens).__name__}")
        if lens.ndim != 0:
            raise ValueError(f"lens must be a scalar Lens (batch_shape ()), got {tuple(lens.batch_shape)}")
        return (float(lens.aperture_radius), float(lens.pupil_magnification), float(lens.z1), float(lens.z2))
    missing = [n for n, v in zip(("aperture_radius", "pupil_magnification", "z1", "z2"), numbers, strict=True)
               if v is None]
    if missing:
        raise TypeError(f"the known geometry is missing {missing}: pass lens=svblur.Lens(...) or all of "
                        "aperture_radius=, pupil_magnification=, z1=, z2=")
    for n, v in zip(("aperture_radius", "pupil_magnification", "z1", "z2"), numbers, strict=True):
        as_float64(n, v)  # a real number (a string or a list is a TypeError naming it)
    Lens(aperture_radius=aperture_radius, pupil_magnification=pupil_magnification, z1=z1, z2=z2)  # type: ignore[arg-type]  # the ranges
    return tuple(float(v) for v in numbers)  # type: ignore[return-value, arg-type]
