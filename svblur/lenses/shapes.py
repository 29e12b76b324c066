"""Surface shapes without rotational symmetry, and apertures (issue 19).

* :class:`Biconic`: Zemax ``BICONIC``; two curvatures and two conics,
  ``z = (cx x² + cy y²) / (1 + √(1 − (1+kx) cx² x² − (1+ky) cy² y²))``; the surface's own
  ``radius`` and ``conic`` are the y ones.
* :class:`Toroid`: Zemax ``TOROIDAL``; the y–z profile ``z_y(y) = cy y²/(1 + √(1 − (1+k) cy² y²))
  + α₁ y² + α₂ y⁴ + ...`` (``radius``, ``conic`` of the surface, :attr:`Toroid.coefficients` the
  α) swept about an axis parallel to y at ``z = radius_x`` (the radius of rotation; ``inf``:
  a cylinder with power in y only). In closed form, with ``c_ρ = 1/(radius_x − z_y)``:
  ``z = z_y + c_ρ x²/(1 + √(1 − c_ρ² x²))``.
* :class:`ForbesQbfs`: Zemax ``QED_TYPE``/``QTYPE`` Q-bfs (``XDAT 1 = 0``); a Forbes Q-bfs departure
  (normalisation radius, coefficients a_m) on the surface's conic, measured along the conic's
  normal (:func:`svblur.lenses._surfaces.qbfs_conic_sag`). Rotationally symmetric, but traced by
  the general tracer (its paraxial data come from the exact Jacobian of :func:`first_order`).
* :class:`Aperture`: a circular (optionally annular: a central obscuration), or rectangular
  aperture, decentred, or the same shape as an obscuration (it blocks instead of passing).
  Checked at the ray's intersection in the surface's local frame; a surface's
  ``semi_diameter`` still clips as before.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from torch import Tensor

__all__ = ["Biconic", "Toroid", "ForbesQbfs", "Aperture", "APERTURE_SHAPES"]

APERTURE_SHAPES = ("circular", "rectangular")


def _finite(cls: str, name: str, v: Any, *, allow_inf: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{cls}.{name} must be a real number, got {type(v).__name__}")
    f = float(v)
    if math.isnan(f) or (math.isinf(f) and not allow_inf):
        raise ValueError(f"{cls}.{name} must be {'a number (inf allowed)' if allow_inf else 'finite'}, got {v!r}")
    return f


@dataclass(frozen=True)
class Biconic:
    """The x section of a biconic surface: ``radius_x`` (mm, ``inf`` flat, not 0) and ``conic_x``."""

    radius_x: float = math.inf
    conic_x: float = 0.0

    def __post_init__(self) -> None:
        r = _finite("Biconic", "radius_x", self.radius_x, allow_inf=True)
        if r == 0:
            raise ValueError("Biconic.radius_x must be non-zero (math.inf for a flat x section), got 0")
        object.__setattr__(self, "radius_x", r)
        object.__setattr__(self, "conic_x", _finite("Biconic", "conic_x", self.conic_x))

    @property
    def curvature_x(self) -> float:
        return 0.0 if math.isinf(self.radius_x) else 1.0 / self.radius_x

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "biconic", "radius_x": "inf" if math.isinf(self.radius_x) else self.radius_x,
                "conic_x": self.conic_x}


@dataclass(frozen=True)
class Toroid:
    """A toroid's radius of rotation ``radius_x`` (mm; ``inf``: a cylinder) and the y profile's
    polynomial ``coefficients`` (α₁, α₂, ...: of y², y⁴, ...; Zemax ``PARM 2 ...``)."""

    radius_x: float = math.inf
    coefficients: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        r = _finite("Toroid", "radius_x", self.radius_x, allow_inf=True)
        if r == 0:
            raise ValueError("Toroid.radius_x (radius of rotation) must be non-zero (math.inf: a cylinder), got 0")
        object.__setattr__(self, "radius_x", r)
        coef = tuple(_finite("Toroid", f"coefficients[{i}]", a) for i, a in enumerate(self.coefficients))
        object.__setattr__(self, "coefficients", coef)

    @property
    def curvature_x(self) -> float:
        return 0.0 if math.isinf(self.radius_x) else 1.0 / self.radius_x

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "toroid", "radius_x": "inf" if math.isinf(self.radius_x) else self.radius_x,
                "coefficients": list(self.coefficients)}


@dataclass(frozen=True)
class ForbesQbfs:
    """A Forbes Q-bfs departure: normalisation radius ``norm_radius`` (mm, > 0) and the
    coefficients a_0, a_1, ... (mm) of the Q_m^bfs polynomials (Zemax ``XDAT 3``, ``XDAT 4 ...``)."""

    norm_radius: float = 1.0
    coefficients: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        r = _finite("ForbesQbfs", "norm_radius", self.norm_radius)
        if not r > 0:
            raise ValueError(f"ForbesQbfs.norm_radius must be > 0 (mm), got {self.norm_radius!r}")
        object.__setattr__(self, "norm_radius", r)
        coef = tuple(_finite("ForbesQbfs", f"coefficients[{i}]", a) for i, a in enumerate(self.coefficients))
        object.__setattr__(self, "coefficients", coef)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "qbfs", "norm_radius": self.norm_radius, "coefficients": list(self.coefficients)}


def shape_from_dict(d: dict[str, Any]) -> Biconic | Toroid | ForbesQbfs:
    d = dict(d)
    kind = d.pop("kind")
    if d.get("radius_x") == "inf":
        d["radius_x"] = math.inf
    if kind == "biconic":
        return Biconic(**d)
    if kind == "toroid":
        return Toroid(radius_x=d["radius_x"], coefficients=tuple(d.get("coefficients", ())))
    if kind == "qbfs":
        return ForbesQbfs(norm_radius=d["norm_radius"], coefficients=tuple(d.get("coefficients", ())))
    raise ValueError(f"unknown surface shape kind {kind!r}; allowed: 'biconic', 'toroid', 'qbfs'")


@dataclass(frozen=True)
class Aperture:
    """A clear aperture or an obscuration of a surface, in its local frame (mm).

    Parameters
    ----------
    shape : {"circular", "rectangular"}
    radius : float
        Circular: the outer radius (``inf``: none).
    inner_radius : float
        Circular: the inner radius (a central obscuration; 0: none). Must be < ``radius``.
    half_width, half_height : float
        Rectangular: half sizes along x and y (> 0).
    decenter_x, decenter_y : float
        The aperture's centre in the surface's local frame.
    obscuration : bool
        True: the shape blocks the light that falls inside it (a secondary-mirror shadow, a
        spider hub) instead of passing it.
    """

    shape: str = "circular"
    radius: float = math.inf
    inner_radius: float = 0.0
    half_width: float = math.inf
    half_height: float = math.inf
    decenter_x: float = 0.0
    decenter_y: float = 0.0
    obscuration: bool = False

    def __post_init__(self) -> None:
        if self.shape not in APERTURE_SHAPES:
            raise ValueError(f"Aperture.shape must be one of {list(APERTURE_SHAPES)}, got {self.shape!r}")
        for f in fields(self)[1:7]:
            v = _finite("Aperture", f.name, getattr(self, f.name), allow_inf=f.name in ("radius", "half_width",
                                                                                       "half_height"))
            object.__setattr__(self, f.name, v)
        if not self.radius > 0 or not 0 <= self.inner_radius < self.radius:
            raise ValueError(
                f"Aperture needs radius > 0 and 0 <= inner_radius < radius (mm), got radius={self.radius!r}, "
                f"inner_radius={self.inner_radius!r}"
            )
        if not (self.half_width > 0 and self.half_height > 0):
            raise ValueError(
                f"Aperture.half_width and half_height must be > 0 (mm), got {self.half_width!r}, {self.half_height!r}"
            )
        if not isinstance(self.obscuration, bool):
            raise TypeError(f"Aperture.obscuration must be a bool, got {type(self.obscuration).__name__}")

    def passes(self, x: Tensor, y: Tensor) -> Tensor:
        """Where a ray meeting the surface at local (x, y) gets through (bool, broadcast shape)."""
        u, v = x - self.decenter_x, y - self.decenter_y
        if self.shape == "circular":
            r2 = u * u + v * v
            inside = (r2 <= self.radius**2) & (r2 >= self.inner_radius**2)
        else:
            inside = (u.abs() <= self.half_width) & (v.abs() <= self.half_height)
        return ~inside if self.obscuration else inside

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        default = Aperture()
        for f in fields(self):
            v = getattr(self, f.name)
            if v != getattr(default, f.name):
                out[f.name] = "inf" if isinstance(v, float) and math.isinf(v) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Aperture:
        kw: dict[str, Any] = {k: (math.inf if v == "inf" else v) for k, v in d.items()}
        return cls(**kw)
