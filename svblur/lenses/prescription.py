"""A real lens: a sequence of refracting surfaces (:class:`Surface`) and its :class:`Prescription`.

Conventions (every module of ``svblur.lenses`` uses them)
----------------------------------------------------------
* The optical axis is +z, light travels toward +z, lengths in **mm**, wavelengths in mm.
* Axial **positions** are measured from the vertex of the first surface along +z (surface i's
  vertex sits at ``z_i = thickness_0 + ... + thickness_{i-1}``); the object plane is at
  ``z = −object_distance`` (``object_distance = inf``: object at infinity).
* ``radius > 0`` when the centre of curvature lies on the +z side of the vertex (a biconvex
  lens is ``(+R, −R)``); ``radius = inf`` is flat; curvature ``c = 1/radius``.
* Sag of a surface (Zemax ``EVENASPH``): ``z = c r²/(1+√(1−(1+k)c²r²)) + A4 r⁴ + A6 r⁶ + ...``.
* ``thickness`` of surface i: axial distance from its vertex to the next one (the last
  surface's: to the image plane, the sensor). ``None`` on the last surface: the sensor sits at
  the paraxial image plane at the primary wavelength.
* ``material`` of surface i: the medium *after* it (object space is air).
* Paraxial slopes ``u`` are positive for rays rising toward +z; heights ``y`` positive up.
* Field: the chief ray through the centre of the paraxial entrance pupil; a positive field
  (angle or height) gives a positive ideal image height on the Gaussian image plane.

Internal interface (``Prescription.tensors``) used by the real-ray tracer and the first/third
order code: see :class:`SurfaceTensors`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from torch import Tensor

from .._checks import (
    Number,
    as_float64,
    check_float_dtype,
    check_instance,
    check_range,
    check_sequence,
    finite_value,
    real_values,
)
from .frames import Frame
from .glass import LINE_D, Material, MaterialStack, describe_material, material_key, refractive_index
from .paraxial import Paraxial, image_distance_from_last, paraxial_data
from .shapes import Aperture, Biconic, ForbesQbfs, Toroid, shape_from_dict

if TYPE_CHECKING:  # pragma: no cover
    from ..optics.lens import Lens
    from .seidel import Seidel

__all__ = ["Surface", "Prescription", "SurfaceTensors", "MaterialStack", "FieldPoint", "lens_file_format"]

Value = Number | Tensor


class FieldPoint(NamedTuple):
    """One field of a lens file, relative to the maximum field, with its vignetting factors.

    ``hx``, ``hy`` are the field's coordinates as fractions of the prescription's maximum field
    (``field_angle`` or ``field_height``), so they survive ``scaled``. ``vdx``, ``vdy`` (decentre),
    ``vcx``, ``vcy`` (compression) and ``van`` (rotation, degrees) are Zemax's vignetting factors
    (``VDXN VDYN VCXN VCYN VANN``), which define the vignetted pupil in normalised pupil
    coordinates: P'x = VDX + Px (1 − VCX), P'y = VDY + Py (1 − VCY) (OpticStudio manual,
    "Vignetting factors"; CODE V's ``VUY``/``VLY`` are read into them). The tracer samples the full
    pupil; :func:`svblur.lenses.vignetting.apply_vignetting` restricts a trace to this one.
    """

    hx: float
    hy: float
    vdx: float = 0.0
    vdy: float = 0.0
    vcx: float = 0.0
    vcy: float = 0.0
    van: float = 0.0


def _field_points(points: Sequence[Any] | None) -> tuple[FieldPoint, ...] | None:
    if points is None:
        return None
    out = []
    for i, fp in enumerate(points):
        try:
            p = FieldPoint(*(float(v) for v in fp))
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"field_points[{i}] must be a FieldPoint or (hx, hy[, vdx, vdy, vcx, vcy, van]) numbers, got {fp!r}"
            ) from err
        if not all(math.isfinite(v) for v in p):
            raise ValueError(f"field_points[{i}] must be finite, got {p}")
        if p.vcx >= 1.0 or p.vcy >= 1.0:
            raise ValueError(
                f"field_points[{i}]: compression factors vcx, vcy must be < 1 (1 closes the pupil), got {p}"
            )
        out.append(p)
    return tuple(out)


class SurfaceTensors(NamedTuple):
    """A prescription as tensors (``*b`` is the batch shape, N surfaces, W wavelengths, A >= 1).

    Attributes
    ----------
    curvature : Tensor [*b, N]
        1/radius (0 for flat).
    conic : Tensor [*b, N]
        Conic constant k.
    aspheric : Tensor [*b, N, A]
        Even-asphere coefficients A4, A6, ... (zero-padded).
    thickness : Tensor [*b, N]
        Axial distance from surface i to i+1; the last to the image plane (resolved).
    index : Tensor [*b, W, N+1]
        ``index[..., 0]`` object-space medium, ``index[..., i+1]`` the medium after surface i.
    semi_diameter : Tensor [*b, N]
        Clipping semi-aperture (+inf where none).
    stop : int
        Index of the aperture-stop surface (0-based).
    object_distance : Tensor [*b]
        Object plane distance in front of the first vertex (+inf allowed).
    wavelengths : Tensor [W]
        Wavelengths (mm); the first is the primary one.
    ideal_power : Tensor [*b, N] or None
        1/focal_length of the ideal thin lenses (``Surface(focal_length=f)``, a lens file's
        ``PARAXIAL`` surface), 0 elsewhere; ``None`` when the prescription has none.
    odd_aspheric : Tensor [N, P] or None
        Odd sag terms B3, B5, ... (``Surface(odd_aspheric=...)``, zero-padded; not batched);
        ``None`` when no surface has any.
    """

    curvature: Tensor
    conic: Tensor
    aspheric: Tensor
    thickness: Tensor
    index: Tensor  # type: ignore[assignment]  # the agreed field name; it shadows tuple.index
    semi_diameter: Tensor
    stop: int
    object_distance: Tensor
    wavelengths: Tensor
    ideal_power: Tensor | None = None
    odd_aspheric: Tensor | None = None


# ----------------------------------------------------------------------------- helpers
def _is_tensor(v: Any) -> bool:
    return isinstance(v, Tensor)


def _num_or_tensor(where: str, name: str, value: Any, *, allow_inf: bool = False) -> Value:
    """Validate a scalar-or-tensor field (float64 tensor kept with its autograd graph)."""
    if isinstance(value, Tensor):
        if value.dtype == torch.bool or not value.is_floating_point() and value.dtype.is_complex:
            raise TypeError(f"{where}{name} must be a real number or tensor, got dtype {value.dtype}")
        t = value.to(torch.float64)
        bad = torch.isnan(t) if allow_inf else ~torch.isfinite(t)
        if bool(bad.any()):
            raise ValueError(
                f"{where}{name} must be {'non-NaN' if allow_inf else 'finite'}, "
                f"got {t.detach().reshape(-1)[:3].tolist()}"
            )
        return t
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{where}{name} must be a real number or a tensor, got {type(value).__name__}")
    v = float(value)
    if math.isnan(v) or (not allow_inf and math.isinf(v)):
        raise ValueError(f"{where}{name} must be {'a number (inf allowed)' if allow_inf else 'finite'}, got {v!r}")
    return v


def _shape(v: Any) -> tuple[int, ...]:
    return tuple(v.shape) if isinstance(v, Tensor) else ()


def _key(v: Any) -> Any:
    if isinstance(v, Tensor):
        return ("t", tuple(v.shape), tuple(v.detach().reshape(-1).tolist()))
    if isinstance(v, (tuple, list)):
        return tuple(_key(x) for x in v)
    return v


def _fmt(v: Any, spec: str = ".6g") -> str:
    if v is None:
        return "-"
    if isinstance(v, Tensor):
        if v.numel() == 1:
            v = float(v.detach())
        else:
            return f"[{tuple(v.shape)}]"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return format(float(v), spec)


def _plain(v: Any) -> Any:
    """JSON-able: floats (inf as the string "inf"), tensors as nested lists."""
    if isinstance(v, Tensor):
        v = v.detach().tolist()
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _unplain(v: Any) -> Any:
    if isinstance(v, str) and v in ("inf", "-inf", "Infinity", "-Infinity"):
        return math.inf if not v.startswith("-") else -math.inf
    if isinstance(v, list):
        vals = [_unplain(x) for x in v]
        return torch.tensor(vals, dtype=torch.float64)
    return v


# ----------------------------------------------------------------------------- Surface
@dataclass(frozen=True, eq=False)
class Surface:
    """One refracting surface of a sequential, rotationally symmetric system.

    Parameters
    ----------
    radius : float or Tensor
        Radius of curvature (mm), > 0 when the centre of curvature is on the +z side;
        ``math.inf`` for a flat surface. Not 0.
    thickness : float, Tensor or None
        Axial distance to the next surface (for the last surface: to the image plane);
        ``None`` only on the last surface: the paraxial image plane (primary wavelength).
    material : str, float, Tensor or (n_d, V_d)
        Medium after the surface (:mod:`svblur.lenses.glass`).
    semi_diameter : float, Tensor or None
        Clipping semi-aperture (mm, > 0); ``None``: does not clip.
    conic : float or Tensor
        Conic constant k (0 sphere, −1 paraboloid).
    aspheric : sequence of float, or Tensor [..., A]
        Even-asphere coefficients (A4, A6, ...) of the sag (module docstring), mm^(1−2j).
    stop : bool
        This surface is the aperture stop (exactly one per prescription).
    drawn_semi_diameter : float, optional
        The drawn (non-clipping) semi-diameter, for reference (a lens file's ``DIAM``).
    comment : str
        Free text (a lens file's ``COMM``).
    focal_length : float, optional
        Makes the surface an *ideal thin lens* of this focal length (mm, non-zero; a lens file's
        ``PARAXIAL`` surface): a flat surface (``radius`` must be ``inf``, no conic or aspheric
        terms) that refracts every paraxial ray by ``n'u' = n u − y/f`` and contributes no
        aberration (its Seidel terms are 0).
    odd_aspheric : sequence of float
        Odd sag terms (B3, B5, B7, ...): ``+ B3 r³ + B5 r⁵ + ...`` (mm^(1−i); Zemax ``ODDASPHE``
        ``PARM 3, 5, 7``). Numbers only. They leave the paraxial data and the Seidel sums
        unchanged (no r² or r⁴ part) and are traced exactly by the real-ray tracer.
    mirror : bool
        The surface reflects (a lens file's ``GLAS MIRROR``). The medium after it is the medium
        before it (``material`` is not read); the next thickness is negative when the light
        goes back toward −z, as lens files write it (:mod:`svblur.lenses.frames`).
    frame_before, frame_after : Frame, "reverse" or None
        Decentre and tilt before the surface (it is defined in the new frame) and after it
        (``"reverse"``: undo ``frame_before``); :mod:`svblur.lenses.frames`.
    coordinate_break : bool
        The surface is only a change of frame (``frame_before``) and a thickness, a Zemax
        ``COORDBRK``: it neither refracts nor clips (:meth:`Surface.make_coordinate_break`).
    shape : Biconic, Toroid or ForbesQbfs, optional
        A surface with two curvatures (:mod:`svblur.lenses.shapes`); ``radius`` and ``conic``
        are then those of the y section.
    aperture : Aperture, optional
        An annular, rectangular or decentred aperture, or an obscuration (local frame).

    A surface with any of the last six set makes its prescription non-symmetric:
    :attr:`Prescription.rotationally_symmetric` is False, the general tracer
    (:mod:`svblur.lenses.general_trace`) traces it and the symmetric-only methods
    (``paraxial``, ``seidel``, ``trace_rays``) refuse it.

    Raises
    ------
    ValueError
        NaN/infinite values where a finite one is needed, radius 0, semi-diameter <= 0.
    TypeError
        A field of the wrong type.
    """

    radius: Value = math.inf
    thickness: Value | None = 0.0
    material: Material = "air"
    semi_diameter: Value | None = None
    conic: Value = 0.0
    aspheric: tuple[Value, ...] | Tensor = ()
    stop: bool = False
    drawn_semi_diameter: float | None = None
    comment: str = ""
    focal_length: float | None = None
    mirror: bool = False
    frame_before: Frame | None = None
    frame_after: Frame | str | None = None
    coordinate_break: bool = False
    shape: Biconic | Toroid | ForbesQbfs | None = None
    aperture: Aperture | None = None
    odd_aspheric: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        self._validate("")

    def _validate(self, where: str) -> None:
        s = object.__setattr__
        r = _num_or_tensor(where, "radius", self.radius, allow_inf=True)
        if (isinstance(r, Tensor) and bool((r == 0).any())) or (not isinstance(r, Tensor) and r == 0):
            raise ValueError(f"{where}radius must be non-zero (use math.inf for a flat surface), got 0")
        s(self, "radius", r)
        if self.thickness is not None:
            s(self, "thickness", _num_or_tensor(where, "thickness", self.thickness))
        if self.semi_diameter is not None:
            sd = _num_or_tensor(where, "semi_diameter", self.semi_diameter, allow_inf=True)
            if (isinstance(sd, Tensor) and bool((sd <= 0).any())) or (not isinstance(sd, Tensor) and sd <= 0):
                raise ValueError(f"{where}semi_diameter must be > 0 (mm) or None, got {_fmt(sd)}")
            s(self, "semi_diameter", sd)
        s(self, "conic", _num_or_tensor(where, "conic", self.conic))
        asp = self.aspheric
        if isinstance(asp, Tensor):
            if asp.ndim == 0:
                raise ValueError(f"{where}aspheric must be a sequence (A4, A6, ...) or a tensor [..., A]")
            s(self, "aspheric", _num_or_tensor(where, "aspheric", asp))
        else:
            if isinstance(asp, (int, float)):
                raise TypeError(f"{where}aspheric must be a sequence (A4, A6, ...), got a number")
            vals = tuple(_num_or_tensor(where, f"aspheric[{i}] (A{2 * i + 4})", a) for i, a in enumerate(asp))
            s(self, "aspheric", vals)
        if not isinstance(self.stop, bool):
            raise TypeError(f"{where}stop must be a bool, got {type(self.stop).__name__}")
        if self.drawn_semi_diameter is not None:
            d = float(self.drawn_semi_diameter)
            if not (math.isfinite(d) and d >= 0):
                raise ValueError(f"{where}drawn_semi_diameter must be finite and >= 0, got {d!r}")
            s(self, "drawn_semi_diameter", d)
        if isinstance(self.material, list):
            s(self, "material", tuple(self.material))
        if self.focal_length is not None:
            f = float(self.focal_length)
            if not (math.isfinite(f) and f != 0):
                raise ValueError(f"{where}focal_length (an ideal thin lens) must be finite and non-zero, got {f!r}")
            flat = _everywhere(self.radius, math.inf) and _everywhere(self.conic, 0.0)
            if not (flat and _everywhere(self.aspheric, 0.0)):
                raise ValueError(
                    f"{where}an ideal thin lens (focal_length) must be flat: radius=inf, no conic or aspheric terms"
                )
            s(self, "focal_length", f)
        odd = tuple(float(b) for b in self.odd_aspheric)
        if not all(math.isfinite(b) for b in odd):
            raise ValueError(f"{where}odd_aspheric must be finite numbers (B3, B5, ...), got {odd}")
        while odd and odd[-1] == 0.0:
            odd = odd[:-1]
        s(self, "odd_aspheric", odd)
        self._validate_placement(where)

    def _validate_placement(self, where: str) -> None:
        for name in ("mirror", "coordinate_break"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{where}{name} must be a bool, got {type(getattr(self, name)).__name__}")
        if self.frame_before is not None and not isinstance(self.frame_before, Frame):
            raise TypeError(f"{where}frame_before must be a svblur.lenses.Frame or None, got {self.frame_before!r}")
        fa = self.frame_after
        if fa is not None and not isinstance(fa, Frame) and fa != "reverse":
            raise TypeError(f"{where}frame_after must be a Frame, 'reverse' or None, got {fa!r}")
        if self.shape is not None and not isinstance(self.shape, (Biconic, Toroid, ForbesQbfs)):
            raise TypeError(f"{where}shape must be a Biconic, a Toroid, a ForbesQbfs or None, got "
                            f"{type(self.shape).__name__}")
        if self.aperture is not None and not isinstance(self.aperture, Aperture):
            raise TypeError(
                f"{where}aperture must be a svblur.lenses.Aperture or None, got {type(self.aperture).__name__}"
            )
        if self.coordinate_break and (self.mirror or self.shape is not None or self.focal_length is not None
                                      or _key(self.radius) != math.inf or self.stop):
            raise ValueError(f"{where}a coordinate break is flat and only moves the frame: no radius, mirror, "
                             "shape, focal_length or stop")
        if (self.mirror or self.shape is not None) and self.focal_length is not None:
            raise ValueError(f"{where}an ideal thin lens (focal_length) cannot be a mirror or have a shape")
        if self.shape is not None and self.odd_aspheric:
            raise ValueError(f"{where}odd_aspheric terms are for rotationally symmetric sags, not a {self.shape!r}")

    @property
    def rotationally_symmetric(self) -> bool:
        """Nothing here breaks the symmetry the symmetric tracer and the paraxial code assume."""
        fa = self.frame_after
        return not (  # an all-zero coordinate break is a dummy surface
            self.mirror or self.shape is not None
            or (self.frame_before is not None and not self.frame_before.is_identity)
            or (isinstance(fa, Frame) and not fa.is_identity)
            or self.aperture is not None  # the symmetric tracer clips by semi_diameter only
        )

    @staticmethod
    def make_coordinate_break(
        decenter_x: float = 0.0, decenter_y: float = 0.0, tilt_x: float = 0.0, tilt_y: float = 0.0,
        tilt_z: float = 0.0, order: int = 0, *, thickness: Value = 0.0, material: Material = "air",
        comment: str = "",
    ) -> Surface:
        """A coordinate break (Zemax ``COORDBRK``): :class:`Frame` of these values, then ``thickness``.

        ``material`` is the medium the break sits in (the medium before it, which it keeps).
        """
        return Surface(thickness=thickness, material=material, coordinate_break=True, comment=comment,
                       frame_before=Frame(decenter_x, decenter_y, tilt_x, tilt_y, tilt_z, order))

    # -- identity
    def _identity(self) -> tuple:
        return (
            _key(self.radius),
            _key(self.thickness),
            material_key(self.material),
            _key(self.semi_diameter),
            _key(self.conic),
            _key(self.aspheric),
            self.stop,
            self.drawn_semi_diameter,
            self.comment,
            self.focal_length,
            self.mirror,
            self.frame_before,
            self.frame_after,
            self.coordinate_break,
            self.shape,
            self.aperture,
            self.odd_aspheric,
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Surface) and self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    @property
    def curvature(self) -> Value:
        """1/radius (0 for flat)."""
        return 1.0 / self.radius if not isinstance(self.radius, float) or math.isfinite(self.radius) else 0.0

    @property
    def batch_shape(self) -> torch.Size:
        shapes = [_shape(self.radius), _shape(self.thickness), _shape(self.semi_diameter), _shape(self.conic)]
        if isinstance(self.aspheric, Tensor):
            shapes.append(tuple(self.aspheric.shape[:-1]))
        else:
            shapes += [_shape(a) for a in self.aspheric]
        shapes += _material_shapes(self.material)
        return torch.Size(torch.broadcast_shapes(*shapes))

    def replace(self, **changes: Any) -> Surface:
        """A copy with some fields changed."""
        d = {f: getattr(self, f) for f in _SURFACE_FIELDS}
        d.update(changes)
        return Surface(**d)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "radius": _plain(self.radius),
            "thickness": _plain(self.thickness),
            "material": _plain_material(self.material),
        }
        if self.semi_diameter is not None:
            d["semi_diameter"] = _plain(self.semi_diameter)
        if _key(self.conic) != 0.0:
            d["conic"] = _plain(self.conic)
        if isinstance(self.aspheric, Tensor) or len(self.aspheric):
            d["aspheric"] = (
                _plain(self.aspheric) if isinstance(self.aspheric, Tensor) else [_plain(a) for a in self.aspheric]
            )
        if self.stop:
            d["stop"] = True
        if self.drawn_semi_diameter is not None:
            d["drawn_semi_diameter"] = self.drawn_semi_diameter
        if self.comment:
            d["comment"] = self.comment
        if self.focal_length is not None:
            d["focal_length"] = self.focal_length
        for name in ("mirror", "coordinate_break"):
            if getattr(self, name):
                d[name] = True
        for name in ("frame_before", "frame_after", "shape", "aperture"):
            v = getattr(self, name)
            if v is not None:
                d[name] = v if isinstance(v, str) else v.to_dict()
        if self.odd_aspheric:
            d["odd_aspheric"] = list(self.odd_aspheric)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Surface:
        unknown = set(d) - set(_SURFACE_FIELDS)
        if unknown:
            raise ValueError(f"unknown Surface keys {sorted(unknown)}; allowed: {list(_SURFACE_FIELDS)}")
        raw = ("material", "aspheric", "comment", "stop", "focal_length", "mirror", "coordinate_break",
               "odd_aspheric")
        placed = {"frame_before": Frame.from_dict, "frame_after": Frame.from_dict, "shape": shape_from_dict,
                  "aperture": Aperture.from_dict}
        kw = {k: (_unplain(v) if k not in raw else v) for k, v in d.items() if k not in placed}
        for k, make in placed.items():
            if k in d:
                kw[k] = d[k] if isinstance(d[k], str) else make(d[k])
        if "material" in kw:
            kw["material"] = _unplain_material(kw["material"])
        if "aspheric" in kw:
            kw["aspheric"] = tuple(_unplain(a) for a in kw["aspheric"])
        return cls(**kw)


_SURFACE_FIELDS = (
    "radius",
    "thickness",
    "material",
    "semi_diameter",
    "conic",
    "aspheric",
    "stop",
    "drawn_semi_diameter",
    "comment",
    "focal_length",
    "mirror",
    "frame_before",
    "frame_after",
    "coordinate_break",
    "shape",
    "aperture",
    "odd_aspheric",
)


def _material_shapes(m: Material) -> list[tuple[int, ...]]:
    if isinstance(m, MaterialStack):
        return [(len(m),)]
    if isinstance(m, Tensor):
        return [tuple(m.shape)]
    if isinstance(m, tuple):
        return [_shape(v) for v in m]
    return [()]


def _plain_material(m: Material) -> Any:
    if isinstance(m, MaterialStack):
        return {"stack": [_plain_material(x) for x in m]}
    if isinstance(m, tuple):
        if len(m) > 2:
            return {"nd": _plain(m[0]), "vd": _plain(m[1]), "dpgf": _plain(m[2])}
        return {"nd": _plain(m[0]), "vd": _plain(m[1])}
    if isinstance(m, Tensor):
        return {"index": _plain(m)}
    return m


def _unplain_material(m: Any) -> Material:
    if isinstance(m, dict):
        if "stack" in m:
            return MaterialStack(_unplain_material(x) for x in m["stack"])
        if "index" in m:
            v = _unplain(m["index"])
            return v if isinstance(v, Tensor) else torch.tensor(float(v), dtype=torch.float64)
        if "dpgf" in m:
            return (_unplain(m["nd"]), _unplain(m["vd"]), _unplain(m["dpgf"]))
        return (_unplain(m["nd"]), _unplain(m["vd"]))
    if isinstance(m, list):
        return tuple(_unplain(x) for x in m[:3])
    return m


def _index_of(m: Material, wavelengths: Tensor, catalogs: Sequence[str] | None, surface: int) -> Tensor:
    """Index of one material at ``wavelengths [W]``: ``[W]`` or ``[*mb, W]``."""
    if isinstance(m, MaterialStack):
        parts = [_index_of(x, wavelengths, catalogs, surface) for x in m]
        shape = torch.broadcast_shapes(*(p.shape for p in parts))
        return torch.stack([p.expand(shape) for p in parts], 0)
    return refractive_index(m, wavelengths, catalogs=catalogs, surface=surface)


# ----------------------------------------------------------------------------- Prescription
_PRESCRIPTION_FIELDS = (
    "entrance_pupil_diameter",
    "f_number",
    "object_distance",
    "wavelength",
    "wavelengths",
    "wavelength_weights",
    "field_angle",
    "field_height",
)


class Prescription:
    """A sequential, rotationally symmetric lens: surfaces, aperture, object, wavelengths, field.

    Parameters
    ----------
    surfaces : sequence of Surface
        In order from the object; exactly one has ``stop=True``.
    entrance_pupil_diameter : float or Tensor, optional
        Paraxial entrance-pupil diameter (mm).
    f_number : float or Tensor, optional
        Image-space F-number efl/EPD (instead of ``entrance_pupil_diameter``). With neither,
        the stop surface's ``semi_diameter`` sets the aperture ("float by stop size").
    object_distance : float or Tensor
        Object plane distance in front of the first vertex (mm, > 0, ``inf`` allowed).
    wavelength : float
        Primary wavelength (mm), default the d line 587.5618 nm.
    wavelengths : sequence of float, optional
        All wavelengths (mm); the primary is put first. Default ``(wavelength,)``.
    wavelength_weights : sequence of float, optional
        Weights (>= 0) of ``wavelengths`` (default all 1).
    field_angle : float or Tensor, optional
        Maximum field: chief-ray angle in object space (degrees; paraxial slope tan θ).
    field_height : float or Tensor, optional
        Maximum field as the ideal image height on the Gaussian image plane (mm).
    catalogs : sequence of str, optional
        Glass-catalog search order (a lens file's ``GCAT``).
    ray_aiming : str
        ``"off"``, ``"paraxial"`` or ``"real"``: what the lens file asked for (the real-ray
        tracer reads it).
    name : str
        A title (a lens file's ``NAME``).
    object_material : str, float or (n_d, V_d)
        The medium of object space (default air); a lens file's ``SURF 0`` glass (an immersion
        objective, an eye model). ``to_lens()`` still needs air.
    field_points : sequence of FieldPoint, optional
        A lens file's fields relative to the maximum field, with their vignetting factors
        (stored, not applied; :class:`FieldPoint`).

    Raises
    ------
    ValueError
        An empty lens; a missing or double stop; ``thickness=None`` before the last surface;
        non-finite values; surfaces that cross (negative glass thickness or edge thickness);
        both or invalid aperture specifications; both field specifications; an unknown glass
        (named by surface, with close names); bad wavelengths.
    TypeError
        ``surfaces`` holds something other than :class:`Surface`.
    """

    def __init__(
        self,
        surfaces: Sequence[Surface],
        entrance_pupil_diameter: Value | None = None,
        f_number: Value | None = None,
        object_distance: Value = math.inf,
        wavelength: float = LINE_D,
        wavelengths: Sequence[float] | None = None,
        wavelength_weights: Sequence[float] | None = None,
        field_angle: Value | None = None,
        field_height: Value | None = None,
        *,
        catalogs: Sequence[str] | None = None,
        ray_aiming: str = "off",
        name: str = "",
        object_material: Material = "air",
        field_points: Sequence[Any] | None = None,
    ) -> None:
        set_ = object.__setattr__
        surfaces = (tuple(check_sequence("surfaces", surfaces, "svblur.Surface")) if not isinstance(surfaces, Surface)
                    else (surfaces,))
        if not surfaces:
            raise ValueError("a prescription needs at least one surface, got an empty sequence")
        for i, s in enumerate(surfaces):
            if not isinstance(s, Surface):
                raise TypeError(f"surface {i + 1}: expected a Surface, got {type(s).__name__}")
        set_(self, "surfaces", surfaces)
        stops = [i for i, s in enumerate(surfaces) if s.stop]
        if not stops:
            raise ValueError("no surface is the aperture stop: mark exactly one with stop=True")
        if len(stops) > 1:
            raise ValueError(
                f"surfaces {', '.join(str(i + 1) for i in stops)} are all marked stop=True; mark exactly one"
            )
        set_(self, "stop_index", stops[0])
        for i, s in enumerate(surfaces[:-1]):
            if s.thickness is None:
                raise ValueError(
                    f"surface {i + 1}: thickness=None is allowed only on the last surface (the image plane)"
                )
        # aperture
        if entrance_pupil_diameter is not None and f_number is not None:
            raise ValueError("give entrance_pupil_diameter or f_number, not both")
        epd = None if entrance_pupil_diameter is None else _positive("entrance_pupil_diameter", entrance_pupil_diameter)
        fno = None if f_number is None else _positive("f_number", f_number)
        if epd is None and fno is None and surfaces[stops[0]].semi_diameter is None:
            raise ValueError(
                f"no aperture: give entrance_pupil_diameter or f_number, or a semi_diameter on the stop "
                f"(surface {stops[0] + 1})"
            )
        set_(self, "entrance_pupil_diameter", epd)
        set_(self, "f_number", fno)
        od = _num_or_tensor("", "object_distance", object_distance, allow_inf=True)
        if (isinstance(od, Tensor) and bool((od <= 0).any())) or (not isinstance(od, Tensor) and od <= 0):
            raise ValueError(f"object_distance must be > 0 (mm, from the first vertex) or inf, got {_fmt(od)}")
        set_(self, "object_distance", od)
        # wavelengths
        prim = float(wavelength)
        if not (math.isfinite(prim) and prim > 0):
            raise ValueError(f"wavelength must be finite and > 0 (mm), got {wavelength!r}")
        if prim > 0.1:
            raise ValueError(f"wavelength is in mm (0.5876e-3 for the d line); got {prim!r}, which is over 0.1 mm")
        wls = [prim] if wavelengths is None else [float(w) for w in check_sequence("wavelengths", wavelengths)]
        if not wls or not all(math.isfinite(w) and 0 < w <= 0.1 for w in wls):
            raise ValueError(f"wavelengths must be finite, > 0 and in mm (<= 0.1), got {list(wavelengths or [])}")
        weights = ([1.0] * len(wls) if wavelength_weights is None
                   else [float(w) for w in check_sequence("wavelength_weights", wavelength_weights)])
        if len(weights) != len(wls) or not all(math.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
            raise ValueError(
                f"wavelength_weights must be {len(wls)} finite numbers >= 0 with a positive sum, "
                f"got {wavelength_weights!r}"
            )
        if prim in wls:
            k = wls.index(prim)
            wls.insert(0, wls.pop(k))
            weights.insert(0, weights.pop(k))
        else:
            wls.insert(0, prim)
            weights.insert(0, 0.0 if wavelengths is not None else 1.0)
        set_(self, "wavelength", prim)
        set_(self, "wavelengths", tuple(wls))
        set_(self, "wavelength_weights", tuple(weights))
        # field
        if field_angle is not None and field_height is not None:
            raise ValueError("give field_angle (degrees) or field_height (mm), not both")
        fa = None if field_angle is None else _num_or_tensor("", "field_angle", field_angle)
        if fa is not None and bool(torch.as_tensor(fa).abs().max() >= 90):
            raise ValueError(f"field_angle must lie in (-90, 90) degrees, got {_fmt(fa)}")
        fh = None if field_height is None else _num_or_tensor("", "field_height", field_height)
        set_(self, "field_angle", fa)
        set_(self, "field_height", fh)
        set_(self, "catalogs", tuple(c.upper() for c in catalogs) if catalogs else None)
        if ray_aiming not in ("off", "paraxial", "real"):
            raise ValueError(f"ray_aiming must be one of ['off', 'paraxial', 'real'], got {ray_aiming!r}")
        set_(self, "ray_aiming", ray_aiming)
        set_(self, "name", str(name))
        set_(self, "object_material", _object_material(object_material))
        set_(self, "field_points", _field_points(field_points))
        set_(self, "rotationally_symmetric", _symmetric(surfaces))
        try:
            shapes = [s.batch_shape for s in surfaces] + [torch.Size(_shape(v)) for v in (epd, fno, od, fa, fh)]
            set_(self, "batch_shape", torch.Size(torch.broadcast_shapes(*shapes)))
        except RuntimeError as err:
            raise ValueError(f"prescription fields must broadcast to one batch shape: {err}") from err
        # materials (unknown names fail here, naming the surface) and the geometry
        set_(self, "_cache", {})
        self._check_geometry()

    # ------------------------------------------------------------------ immutability, identity
    surfaces: tuple[Surface, ...]
    stop_index: int
    entrance_pupil_diameter: Value | None
    f_number: Value | None
    object_distance: Value
    wavelength: float
    wavelengths: tuple[float, ...]
    wavelength_weights: tuple[float, ...]
    field_angle: Value | None
    field_height: Value | None
    catalogs: tuple[str, ...] | None
    ray_aiming: str
    name: str
    object_material: Material
    field_points: tuple[FieldPoint, ...] | None
    batch_shape: torch.Size
    #: No mirror, tilt, decentre, coordinate break, anamorphic shape or Aperture
    #: (:attr:`Surface.rotationally_symmetric` of every surface): the symmetric fast path applies.
    rotationally_symmetric: bool

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("Prescription is immutable; use .replace(...) or the helpers (refocus, scaled, with_stop)")

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_cache"] = {}
        return d

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def _identity(self) -> tuple:
        return (
            tuple(s._identity() for s in self.surfaces),
            _key(self.entrance_pupil_diameter),
            _key(self.f_number),
            _key(self.object_distance),
            self.wavelengths,
            self.wavelength_weights,
            _key(self.field_angle),
            _key(self.field_height),
            self.catalogs,
            self.ray_aiming,
            self.name,
            material_key(self.object_material),
            self.field_points,
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Prescription) and self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    @property
    def num_surfaces(self) -> int:
        return len(self.surfaces)

    def _kwargs(self) -> dict[str, Any]:
        return dict(
            surfaces=self.surfaces,
            entrance_pupil_diameter=self.entrance_pupil_diameter,
            f_number=self.f_number,
            object_distance=self.object_distance,
            wavelength=self.wavelength,
            wavelengths=self.wavelengths,
            wavelength_weights=self.wavelength_weights,
            field_angle=self.field_angle,
            field_height=self.field_height,
            catalogs=self.catalogs,
            ray_aiming=self.ray_aiming,
            name=self.name,
            object_material=self.object_material,
            field_points=self.field_points,
        )

    def replace(self, **changes: Any) -> Prescription:
        """A copy with some constructor arguments changed (``surfaces=`` too)."""
        kw = self._kwargs()
        unknown = set(changes) - set(kw)
        if unknown:
            raise ValueError(f"unknown Prescription fields {sorted(unknown)}; allowed: {sorted(kw)}")
        kw.update(changes)
        return Prescription(**kw)

    # ------------------------------------------------------------------ tensors
    def tensors(
        self,
        wavelengths: Sequence[float] | Tensor | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> SurfaceTensors:
        """The prescription as tensors (:class:`SurfaceTensors`), differentiable.

        Parameters
        ----------
        wavelengths : sequence or Tensor, optional
            Wavelengths (mm) for ``index``; default :attr:`wavelengths`.
        dtype, device
            Of the returned tensors (float64 default).

        Returns
        -------
        SurfaceTensors
            The last thickness resolved (``None`` -> paraxial image distance at the primary
            wavelength).
        """
        check_float_dtype("dtype", dtype)
        t = self._base_tensors()
        if wavelengths is None:
            wl = t.wavelengths
            index = t.index
        else:
            wl = real_values("wavelengths", wavelengths).reshape(-1).to(t.wavelengths.device)
            index = self._index(wl)
        dev = torch.device(device) if device is not None else None

        def cv(x: Tensor) -> Tensor:
            return x.to(dtype=dtype, device=dev) if dev is not None else x.to(dtype=dtype)

        return SurfaceTensors(
            cv(t.curvature),
            cv(t.conic),
            cv(t.aspheric),
            cv(t.thickness),
            cv(index),
            cv(t.semi_diameter),
            t.stop,
            cv(t.object_distance),
            cv(wl),
            None if t.ideal_power is None else cv(t.ideal_power),
            None if t.odd_aspheric is None else cv(t.odd_aspheric),
        )

    @property
    def device(self) -> torch.device:
        """Device of the tensors built from this prescription: that of its first tensor field (else CPU)."""
        vals: list[Any] = [
            self.entrance_pupil_diameter,
            self.f_number,
            self.object_distance,
            self.field_angle,
            self.field_height,
        ]
        for srf in self.surfaces:
            vals += [srf.radius, srf.thickness, srf.semi_diameter, srf.conic, srf.aspheric, srf.material]
            vals += list(srf.aspheric) if not isinstance(srf.aspheric, Tensor) else []
            vals += list(srf.material) if isinstance(srf.material, tuple) else []
        return next((v.device for v in vals if isinstance(v, Tensor)), torch.device("cpu"))

    def _index(self, wl: Tensor) -> Tensor:
        b = self.batch_shape
        wl = wl.to(self.device)
        n0 = refractive_index(self.object_material, wl, catalogs=self.catalogs, surface=0).to(wl.device)
        cols = [n0.expand(*b, wl.shape[0])]
        for i, s in enumerate(self.surfaces):
            if s.mirror or s.coordinate_break:  # the medium after is the one before
                cols.append(cols[-1])
                continue
            n = _index_of(s.material, wl, self.catalogs, i + 1)
            cols.append(n.expand(*b, wl.shape[0]) if n.shape != (*b, wl.shape[0]) else n)
        return torch.stack(cols, -1)

    def _base_tensors(self) -> SurfaceTensors:
        cache = self.__dict__["_cache"]
        if "base" in cache and not _needs_grad(self):
            return cache["base"]
        b = self.batch_shape

        dev = self.device

        def col(vals: Iterable[Any]) -> Tensor:
            out = [torch.as_tensor(v, dtype=torch.float64, device=dev).expand(b) for v in vals]
            return torch.stack(out, -1)

        surfs = self.surfaces
        curvature = col(1.0 / s.radius if isinstance(s.radius, Tensor) else s.curvature for s in surfs)
        conic = col(s.conic for s in surfs)
        a_len = max([1] + [s.aspheric.shape[-1] if isinstance(s.aspheric, Tensor) else len(s.aspheric) for s in surfs])
        rows = []
        for s in surfs:
            if isinstance(s.aspheric, Tensor):
                a = s.aspheric.expand(*b, s.aspheric.shape[-1])
            else:
                a = (
                    torch.stack([torch.as_tensor(v, dtype=torch.float64, device=dev).expand(b) for v in s.aspheric], -1)
                    if len(s.aspheric)
                    else torch.zeros(*b, 0, dtype=torch.float64, device=dev)
                )
            rows.append(torch.nn.functional.pad(a, (0, a_len - a.shape[-1])))
        aspheric = torch.stack(rows, -2)
        sd = col(math.inf if s.semi_diameter is None else s.semi_diameter for s in surfs)
        wl = torch.tensor(self.wavelengths, dtype=torch.float64, device=dev)
        index = self._index(wl)
        od = torch.as_tensor(self.object_distance, dtype=torch.float64, device=dev).expand(b)
        last = surfs[-1].thickness
        head = [s.thickness for s in surfs[:-1]]
        if last is None:
            t_head = col(head) if head else torch.zeros(*b, 0, dtype=torch.float64, device=dev)
            t_last = image_distance_from_last(
                curvature, t_head, index[..., 0, :], od, ideal_power=self._ideal_power(b, dev)
            )
            thickness = torch.cat([t_head, t_last[..., None]], -1)
        else:
            thickness = col(head + [last])
        out = SurfaceTensors(
            curvature, conic, aspheric, thickness, index, sd, self.stop_index, od, wl, self._ideal_power(b, dev),
            self._odd_aspheric(dev),
        )
        if not _needs_grad(self):
            cache["base"] = out
        return out

    def _odd_aspheric(self, dev: torch.device) -> Tensor | None:
        """``[N, P]`` odd sag terms (zero-padded), or None when no surface has any."""
        p = max(len(s.odd_aspheric) for s in self.surfaces)
        if p == 0:
            return None
        rows = [list(s.odd_aspheric) + [0.0] * (p - len(s.odd_aspheric)) for s in self.surfaces]
        return torch.tensor(rows, dtype=torch.float64, device=dev)

    def _ideal_power(self, b: torch.Size, dev: torch.device) -> Tensor | None:
        """``[*b, N]`` 1/f of the ideal thin lenses, or None when there is none."""
        if all(s.focal_length is None for s in self.surfaces):
            return None
        p = [0.0 if s.focal_length is None else 1.0 / s.focal_length for s in self.surfaces]
        return torch.tensor(p, dtype=torch.float64, device=dev).expand(*b, len(p))

    # ------------------------------------------------------------------ validation
    def _check_geometry(self) -> None:
        t = self._base_tensors()  # resolves materials: unknown glass names fail here
        if not self.rotationally_symmetric:  # negative thicknesses after mirrors, tilted neighbours
            return
        n = t.index[..., 0, :]
        surfs = self.surfaces
        last_th = t.thickness[..., -1].detach()
        if bool((last_th < 0).any()):  # issue 22: a sensor before the last vertex renders a meaningless kernel
            given = ("thickness" if surfs[-1].thickness is not None
                     else "paraxial image distance (thickness=None; the image is virtual)")
            raise ValueError(
                f"surface {len(surfs)} (the last): {given} {_fmt(last_th.min())} mm puts the sensor in front of its "
                f"vertex; the sensor must lie behind the last surface (thickness >= 0 mm)"
            )
        for i in range(len(surfs) - 1):
            th = t.thickness[..., i].detach()
            solid = bool((n[..., i + 1] != 1.0).any())
            if solid and bool((th <= 0).any()):
                raise ValueError(
                    f"surface {i + 1}: thickness {_fmt(th.min())} mm inside {describe_material(surfs[i].material)} "
                    f"must be > 0 (surfaces {i + 1} and {i + 2} would cross)"
                )
            refracting = bool((n[..., i] != n[..., i + 1]).any()) and bool((n[..., i + 1] != n[..., i + 2]).any())
            if refracting and not solid and bool((th < 0).any()):
                raise ValueError(
                    f"surface {i + 1}: negative air thickness {_fmt(th.min())} mm between two refracting surfaces "
                    f"(surfaces {i + 1} and {i + 2} would cross)"
                )
            h = _edge_height(t, surfs, i)
            if bool(torch.isfinite(h).all()) and (solid or refracting):
                edge = th + _sag(t, i + 1, h) - _sag(t, i, h)
                if bool((edge < -1e-9).any()):
                    raise ValueError(
                        f"surface {i + 1}: edge thickness {_fmt(edge.min())} mm at height {_fmt(h.max())} mm is "
                        f"negative (surfaces {i + 1} and {i + 2} cross inside their semi-diameters)"
                    )

    # ------------------------------------------------------------------ optics
    def paraxial(self, wavelength: float | None = None) -> Paraxial:
        """First-order data by a y–nu trace (:class:`svblur.lenses.paraxial.Paraxial`).

        Parameters
        ----------
        wavelength : float, optional
            mm; default the primary wavelength.

        Raises
        ------
        ValueError
            An afocal lens, an entrance pupil at infinity, or a paraxial ray that would be
            totally internally reflected (naming the surface); a system that is not rotationally
            symmetric (its first-order data along the real axis: ``general_trace.first_order``).
        """
        self._require_symmetric("paraxial()")
        t = self._base_tensors()
        if wavelength is None:
            n = t.index[..., 0, :]
        else:
            n = self._index(torch.tensor([float(wavelength)], dtype=torch.float64, device=self.device))[..., 0, :]
        sd_stop = self.surfaces[self.stop_index].semi_diameter
        return paraxial_data(
            t.curvature,
            t.thickness,
            n,
            self.stop_index,
            t.object_distance,
            entrance_pupil_diameter=self.entrance_pupil_diameter,
            f_number=self.f_number,
            stop_semi_diameter=sd_stop,
            field_angle=self.field_angle,
            field_height=self.field_height,
            ideal_power=t.ideal_power,
        )

    def seidel(self, wavelength: float | None = None, field_height: Value | None = None, **kw: Any) -> Seidel:
        """Seidel sums in Welford's convention: see :func:`svblur.lenses.seidel.seidel`."""
        from .seidel import seidel  # import cycle: seidel imports this module

        self._require_symmetric("Seidel sums (seidel())")
        return seidel(self, wavelength=wavelength, field_height=field_height, **kw)

    def to_lens(self, wavelength: float | None = None, **kw: Any) -> Lens:
        """The paper's :class:`svblur.Lens`: see :func:`svblur.lenses.seidel.to_lens`."""
        from .seidel import to_lens  # import cycle: seidel imports this module

        self._require_symmetric("the paper's Lens (to_lens(), from the Seidel sums)")
        return to_lens(self, wavelength=wavelength, **kw)

    def _require_symmetric(self, what: str) -> None:
        if self.rotationally_symmetric:
            return
        bad = next(i for i, s in enumerate(self.surfaces) if not s.rotationally_symmetric)
        raise ValueError(
            f"{what} is defined only for a rotationally symmetric system; surface {bad + 1} is not (a mirror, "
            "tilt, decentre, coordinate break, biconic/toroid or an Aperture). Trace it with "
            "svblur.lenses.trace_general; first-order data along its real axis: svblur.lenses.first_order"
        )
    # ------------------------------------------------------------------ the optics protocol
    #: The kind of optics (svblur/optics/protocol.py): the key of the PSF-model catalogue.
    optics_kind = "prescription"

    def focus(self, distance: float) -> Prescription:
        """The lens with its sensor at the paraxial image of an object at ``distance`` (mm from the
        first vertex, ``inf`` allowed): ``replace(object_distance=distance).refocus(0)``."""
        return self.replace(object_distance=distance).refocus(0.0)

    def at_object_distance(self, distance: Value) -> Prescription:
        """The same lens and sensor imaging an object at ``distance`` (mm from the first vertex; a
        tensor gives a batch): ``replace(object_distance=distance)``."""
        return self.replace(object_distance=distance)

    def paraxial_image_point(self, x: object, y: object) -> tuple[Tensor, Tensor]:
        """The paraxial sensor point (mm) of the focused-plane point x* = (x, y): r·x*, r = Z2/Z1 of
        :meth:`to_lens` (exit pupil to sensor over exit pupil to the paraxial image)."""
        return self.to_lens().paraxial_image_point(finite_value("x", x), finite_value("y", y))

    @property
    def max_field(self) -> float | None:
        """The paraxial image height (mm) of the specified field (``field_angle``/``field_height``),
        or None when the prescription has no field."""
        if self.field_angle is None and self.field_height is None:
            return None
        h = self.paraxial().field_height
        return None if h is None else float(h.abs().max())

    @property
    def spectrum(self) -> tuple[Tensor, Tensor]:
        """``(wavelengths [W] mm, weights [W])`` of the prescription, weights normalised to sum 1."""
        wl = torch.tensor(self.wavelengths, dtype=torch.float64)
        w = torch.tensor(self.wavelength_weights, dtype=torch.float64)
        return wl, w / w.sum()

    # ------------------------------------------------------------------ helpers
    @property
    def total_track(self) -> Tensor:
        """First vertex to the image plane (mm), float64 ``[*b]``."""
        return self._base_tensors().thickness.sum(-1)

    @property
    def image_distance(self) -> Tensor:
        """Last vertex to the image plane (the resolved last thickness), ``[*b]``."""
        return self._base_tensors().thickness[..., -1]

    def refocus(self, dz: Value = 0.0) -> Prescription:
        """The sensor moved to the paraxial image plane plus ``dz`` (mm, + away from the lens)."""
        dz = finite_value("dz", dz)
        img = self.paraxial().image_distance
        if not isinstance(dz, Tensor) and not _needs_grad(self) and img.ndim == 0:
            new: Value = float(img) + float(dz)
        else:
            new = img + dz
        last = self.surfaces[-1].replace(thickness=new)
        return self.replace(surfaces=self.surfaces[:-1] + (last,))

    def with_stop(self, surface: int) -> Prescription:
        """The aperture stop moved to ``surface`` (0-based index)."""
        if not (isinstance(surface, int) and -len(self.surfaces) <= surface < len(self.surfaces)):
            raise ValueError(f"surface must be an index in [0, {len(self.surfaces) - 1}], got {surface!r}")
        k = surface % len(self.surfaces)
        surfs = tuple(s.replace(stop=(i == k)) for i, s in enumerate(self.surfaces))
        return self.replace(surfaces=surfs)

    def scaled(self, factor: Value | None = None, *, focal_length: Value | None = None) -> Prescription:
        """All lengths scaled by ``factor`` (or to effective focal length ``focal_length``).

        Radii, thicknesses, semi-diameters, object distance, pupil diameter and field height
        scale by s; A_{2j} by s^(1−2j); conic, F-number, field angle and wavelengths stay.
        """
        if (factor is None) == (focal_length is None):
            raise ValueError("give exactly one of factor and focal_length")
        if focal_length is not None:
            check_range("focal_length", as_float64("focal_length", finite_value("focal_length", focal_length)),
                        low=0.0, low_inclusive=False)
        if factor is not None:
            check_range("factor", as_float64("factor", finite_value("factor", factor)), low=0.0, low_inclusive=False)
        self._require_symmetric("scaled()")  # decentres and radii of rotation would not scale
        if focal_length is not None:
            efl = self.paraxial().efl
            s: Value = (
                (focal_length / efl)
                if isinstance(focal_length, Tensor) or efl.ndim
                else float(focal_length) / float(efl)
            )
        else:
            s = factor  # type: ignore[assignment]
        if not isinstance(s, Tensor) and not (math.isfinite(float(s)) and float(s) > 0):
            raise ValueError(f"the scale factor must be finite and > 0, got {s!r}")

        def sc(v: Any) -> Any:
            return None if v is None else v * s

        surfs = []
        for srf in self.surfaces:
            asp = srf.aspheric
            if isinstance(asp, Tensor):
                powers = torch.tensor(
                    [1.0 - (2 * j + 4) for j in range(asp.shape[-1])], dtype=torch.float64, device=asp.device
                )
                new_asp: Any = asp * torch.as_tensor(s, dtype=torch.float64)[..., None] ** powers
            else:
                new_asp = tuple(a * s ** (1 - (2 * j + 4)) for j, a in enumerate(asp))
            surfs.append(
                srf.replace(
                    radius=srf.radius * s,
                    thickness=sc(srf.thickness),
                    semi_diameter=sc(srf.semi_diameter),
                    aspheric=new_asp,
                    drawn_semi_diameter=None
                    if srf.drawn_semi_diameter is None or isinstance(s, Tensor)
                    else srf.drawn_semi_diameter * float(s),
                    focal_length=None
                    if srf.focal_length is None
                    else srf.focal_length * float(s)
                    if not isinstance(s, Tensor)
                    else _no_tensor_scale(srf.focal_length),
                    odd_aspheric=tuple(b * float(s) ** (-2 - 2 * j) for j, b in enumerate(srf.odd_aspheric))
                    if not isinstance(s, Tensor) or not srf.odd_aspheric
                    else _no_tensor_scale(0.0),
                )
            )
        return self.replace(
            surfaces=tuple(surfs),
            entrance_pupil_diameter=sc(self.entrance_pupil_diameter),
            object_distance=self.object_distance * s,
            field_height=sc(self.field_height),
        )

    def reversed(self) -> Prescription:
        """The lens turned around (light entering from the old image side), object at infinity.

        Surface order reversed, radii negated, materials shifted; the old image-space gap
        becomes unused. The stop stays on the same physical surface; the entrance-pupil
        diameter is not carried over (the stop's semi-diameter or ``f_number`` sets the
        aperture, so give one of those).
        """
        self._require_symmetric("reversed()")
        surfs = self.surfaces
        n = len(surfs)
        new = []
        for j in range(n):
            old = surfs[n - 1 - j]
            mat = surfs[n - 2 - j].material if n - 2 - j >= 0 else "air"
            thick = surfs[n - 2 - j].thickness if j < n - 1 else None
            new.append(
                old.replace(
                    radius=-old.radius,
                    thickness=thick,
                    material=mat,
                    conic=old.conic,
                    aspheric=tuple(-a for a in old.aspheric) if not isinstance(old.aspheric, Tensor) else -old.aspheric,
                    odd_aspheric=tuple(-b for b in old.odd_aspheric),
                )
            )
        kw = self._kwargs()
        kw.update(surfaces=tuple(new), object_distance=math.inf, field_height=None, field_angle=None)
        if kw["f_number"] is None:
            kw["entrance_pupil_diameter"] = None
            if surfs[self.stop_index].semi_diameter is None:
                kw["entrance_pupil_diameter"] = self.entrance_pupil_diameter
        else:
            kw["entrance_pupil_diameter"] = None
        return Prescription(**kw)

    # ------------------------------------------------------------------ batching
    def __getitem__(self, index: Any) -> Prescription:
        """Index the batch dimensions (``p[3]``, ``p[1:4]``); a batched prescription only.

        Raises
        ------
        IndexError
            An unbatched prescription, or a material stack indexed other than along one axis.
        """
        b = self.batch_shape
        if not b:
            raise IndexError("an unbatched prescription (batch_shape ()) cannot be indexed")

        def pick(v: Any) -> Any:
            if isinstance(v, Tensor):
                return v.expand(b)[index] if v.shape != b else v[index]
            return v

        def pick_material(m: Any) -> Any:
            if isinstance(m, MaterialStack):
                if len(b) != 1:
                    raise IndexError("a surface with per-lens catalog glasses indexes along one batch axis only")
                got = list(m)[index] if isinstance(index, slice) else m[int(index)]
                return MaterialStack(got) if isinstance(index, slice) else got
            if isinstance(m, tuple):
                return tuple(pick(x) for x in m)
            return pick(m)

        surfs = []
        for srf in self.surfaces:
            asp = srf.aspheric
            if isinstance(asp, Tensor):
                asp = asp.expand(*b, asp.shape[-1])[index] if asp.shape[:-1] != b else asp[index]
            else:
                asp = tuple(pick(a) for a in asp)
            surfs.append(
                srf.replace(
                    radius=pick(srf.radius),
                    thickness=pick(srf.thickness),
                    semi_diameter=pick(srf.semi_diameter),
                    conic=pick(srf.conic),
                    aspheric=asp,
                    material=pick_material(srf.material),
                )
            )
        return self.replace(
            surfaces=tuple(surfs),
            entrance_pupil_diameter=pick(self.entrance_pupil_diameter),
            f_number=pick(self.f_number),
            object_distance=pick(self.object_distance),
            field_angle=pick(self.field_angle),
            field_height=pick(self.field_height),
        )

    @staticmethod
    def stack(prescriptions: Sequence[Prescription]) -> Prescription:
        """Stack single prescriptions with the same surface count and stop into a batch [B].

        Scalar fields become tensors ``[B]``; materials that differ at a surface become a
        :class:`MaterialStack`. Wavelengths, weights and ray aiming must agree.

        Raises
        ------
        ValueError
            Empty input, different surface counts, stops, wavelengths, batched members, or
            aperture/field given differently (EPD in one, F-number in another).
        """
        ps = list(prescriptions)
        if not ps:
            raise ValueError("stack needs at least one prescription")
        first = ps[0]
        for k, p in enumerate(ps):
            if not isinstance(p, Prescription):
                raise TypeError(f"prescriptions[{k}] is a {type(p).__name__}, not a Prescription")
            if p.batch_shape != torch.Size([]):
                raise ValueError(f"prescriptions[{k}] is already batched (batch_shape {tuple(p.batch_shape)})")
            p._require_symmetric(f"stack() (prescriptions[{k}])")  # batches are symmetric systems
            if len(p.surfaces) != len(first.surfaces):
                raise ValueError(
                    f"prescriptions[{k}] has {len(p.surfaces)} surfaces, the first has {len(first.surfaces)}"
                )
            if p.stop_index != first.stop_index:
                raise ValueError(
                    f"prescriptions[{k}] has its stop on surface {p.stop_index + 1}, "
                    f"the first on {first.stop_index + 1}"
                )
            if material_key(p.object_material) != material_key(first.object_material):
                raise ValueError(f"prescriptions[{k}] has another object-space medium than the first")
            if p.wavelengths != first.wavelengths or p.wavelength_weights != first.wavelength_weights:
                raise ValueError(f"prescriptions[{k}] has other wavelengths or weights than the first")
            for f in ("entrance_pupil_diameter", "f_number", "field_angle", "field_height"):
                if (getattr(p, f) is None) != (getattr(first, f) is None):
                    raise ValueError(
                        f"prescriptions[{k}] gives {f} differently from the first (set in one, not the other)"
                    )
            if [s.thickness is None for s in p.surfaces] != [s.thickness is None for s in first.surfaces]:
                raise ValueError(f"prescriptions[{k}]: the last thickness is None in some members only")
            if [s.semi_diameter is None for s in p.surfaces] != [s.semi_diameter is None for s in first.surfaces]:
                raise ValueError(f"prescriptions[{k}]: semi_diameter is None on different surfaces than in the first")

        def st(vals: list[Any]) -> Any:
            if all(v is None for v in vals):
                return None
            dev = next((v.device for v in vals if isinstance(v, Tensor)), None)
            return torch.stack([torch.as_tensor(v, dtype=torch.float64, device=dev) for v in vals])

        surfs = []
        for i in range(len(first.surfaces)):
            col = [p.surfaces[i] for p in ps]
            a_len = max(len(s.aspheric) if not isinstance(s.aspheric, Tensor) else s.aspheric.shape[-1] for s in col)
            asp: Any = ()
            if a_len:
                asp = torch.stack(
                    [
                        torch.nn.functional.pad(
                            torch.as_tensor(
                                s.aspheric if isinstance(s.aspheric, Tensor) else list(s.aspheric), dtype=torch.float64
                            ).reshape(-1),
                            (0, a_len - (s.aspheric.shape[-1] if isinstance(s.aspheric, Tensor) else len(s.aspheric))),
                        )
                        for s in col
                    ]
                )
            mats = [s.material for s in col]
            keys = {material_key(m) for m in mats}
            mat: Material = mats[0] if len(keys) == 1 else MaterialStack(mats)
            surfs.append(
                Surface(
                    radius=st([s.radius for s in col]),
                    thickness=st([s.thickness for s in col]),
                    material=mat,
                    semi_diameter=st([s.semi_diameter for s in col]),
                    conic=st([s.conic for s in col]),
                    aspheric=asp,
                    stop=col[0].stop,
                    drawn_semi_diameter=col[0].drawn_semi_diameter,
                    comment=col[0].comment,
                    focal_length=_same_focal_length(col, i),
                    odd_aspheric=_same_odd(col, i),
                )
            )
        return Prescription(
            surfs,
            entrance_pupil_diameter=st([p.entrance_pupil_diameter for p in ps]),
            f_number=st([p.f_number for p in ps]),
            object_distance=st([p.object_distance for p in ps]),
            wavelength=first.wavelength,
            wavelengths=first.wavelengths,
            wavelength_weights=first.wavelength_weights,
            field_angle=st([p.field_angle for p in ps]),
            field_height=st([p.field_height for p in ps]),
            catalogs=first.catalogs,
            ray_aiming=first.ray_aiming,
            name=first.name,
            object_material=first.object_material,
            field_points=first.field_points,
        )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description (floats, lists; ``"inf"`` for infinity)."""
        d: dict[str, Any] = {"surfaces": [s.to_dict() for s in self.surfaces]}
        for f in _PRESCRIPTION_FIELDS:
            v = getattr(self, f)
            if v is not None:
                d[f] = _plain(list(v)) if isinstance(v, tuple) else _plain(v)
        if self.catalogs:
            d["catalogs"] = list(self.catalogs)
        if self.ray_aiming != "off":
            d["ray_aiming"] = self.ray_aiming
        if self.name:
            d["name"] = self.name
        if material_key(self.object_material) != material_key("air"):
            d["object_material"] = _plain_material(self.object_material)
        if self.field_points is not None:
            d["field_points"] = [list(fp) for fp in self.field_points]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Prescription:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ValueError
            Unknown keys or a missing ``surfaces`` list.
        """
        check_instance("d", d, Mapping, "a mapping (what Prescription.to_dict returns)")
        allowed = set(_PRESCRIPTION_FIELDS) | {
            "surfaces", "catalogs", "ray_aiming", "name", "object_material", "field_points"
        }
        unknown = set(d) - allowed
        if unknown:
            raise ValueError(f"unknown Prescription keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        if "surfaces" not in d or not isinstance(d["surfaces"], (list, tuple)):
            raise ValueError("a prescription dict needs a 'surfaces' list")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "surfaces":
                kw[k] = [Surface.from_dict(s) for s in v]
            elif k in ("wavelengths", "wavelength_weights"):
                kw[k] = [float(x) for x in v]
            elif k in ("catalogs", "ray_aiming", "name", "wavelength", "field_points"):
                kw[k] = v
            elif k == "object_material":
                kw[k] = _unplain_material(v)
            else:
                kw[k] = _unplain(v)
        return cls(**kw)

    @classmethod
    def from_zemax(cls, path: Any, **kw: Any) -> Prescription:
        """Read a Zemax ``.zmx`` file: see :func:`svblur.lenses.zemax.read_zemax`."""
        from .zemax import read_zemax  # import cycle: zemax imports this module

        return read_zemax(path, **kw)

    @classmethod
    def from_codev(cls, path: Any, **kw: Any) -> Prescription:
        """Read a CODE V ``.seq`` file: see :func:`svblur.lenses.codev.read_codev`."""
        from .codev import read_codev  # import cycle: codev imports this module

        return read_codev(path, **kw)

    @classmethod
    def from_file(cls, path: Any, **kw: Any) -> Prescription:
        """Read a lens file of either format, chosen by its content (not its name).

        A Zemax file has ``SURF`` lines (and usually ``VERS``/``MODE``); a CODE V sequence file
        has ``S``/``SO``/``SI`` commands. ``**kw`` go to the reader (``catalogs=``,
        ``glass_substitutions=``, ``unknown_glass=``).

        Raises
        ------
        ValueError
            A file that is neither, or any error of the reader.
        """
        from .codev import read_codev_text
        from .zemax import decode_zemax, read_zemax_text

        text = decode_zemax(Path(path).read_bytes())
        kind = lens_file_format(text)
        if kind == "zemax":
            return read_zemax_text(text, source=str(path), **kw)
        if kind == "codev":
            return read_codev_text(text, source=str(path), **kw)
        raise ValueError(f"{path}: neither a Zemax .zmx file (SURF lines) nor a CODE V .seq file (S/SO/SI commands)")

    def to_codev(self, path: Any) -> None:
        """Write a CODE V ``.seq`` file: see :func:`svblur.lenses.codev.write_codev`."""
        from .codev import write_codev  # import cycle: codev imports this module

        self._require_symmetric("writing a lens file (write_codev)")
        write_codev(self, path)

    def to_zemax(self, path: Any) -> None:
        """Write a Zemax ``.zmx`` file: see :func:`svblur.lenses.zemax.write_zemax`."""
        from .zemax import write_zemax  # import cycle: zemax imports this module

        write_zemax(self, path)  # frames as coordinate breaks, mirrors, shapes and apertures too

    def __repr__(self) -> str:
        head = f"Prescription({self.name!r}, " if self.name else "Prescription("
        aperture = (
            f"EPD {_fmt(self.entrance_pupil_diameter)}"
            if self.entrance_pupil_diameter is not None
            else f"F/{_fmt(self.f_number)}"
            if self.f_number is not None
            else "float by stop size"
        )
        field_ = (
            f"field {_fmt(self.field_angle)} deg"
            if self.field_angle is not None
            else f"field {_fmt(self.field_height)} mm"
            if self.field_height is not None
            else "no field"
        )
        lines = [
            f"{head}{len(self.surfaces)} surfaces, {aperture}, object {_fmt(self.object_distance)} mm, "
            f"{field_}, wavelengths {', '.join(f'{w * 1e6:.1f}' for w in self.wavelengths)} nm"
            + (f", batch {tuple(self.batch_shape)}" if self.batch_shape else "")
            + ")",
            f"{'surf':>5} {'radius':>12} {'thickness':>11} {'material':>14} {'semi-diam':>10} {'conic':>9}  aspheric",
            f"{'OBJ':>5} {'inf':>12} {_fmt(self.object_distance):>11} "
            f"{describe_material(self.object_material)[:14]:>14}",
        ]
        for i, s in enumerate(self.surfaces):
            tag = f"{'STO' if s.stop else i + 1:>5}"
            asp = (
                ""
                if isinstance(s.aspheric, Tensor) and s.aspheric.numel() == 0 or s.aspheric == ()
                else (
                    " ".join(_fmt(a, ".4g") for a in s.aspheric)
                    if not isinstance(s.aspheric, Tensor)
                    else f"[{tuple(s.aspheric.shape)}]"
                )
            )
            th = "paraxial" if s.thickness is None else _fmt(s.thickness)
            if s.focal_length is not None:
                asp = f"ideal lens f={_fmt(s.focal_length)}"
            if s.odd_aspheric:
                asp = (asp + " odd " + " ".join(_fmt(b, ".4g") for b in s.odd_aspheric)).strip()
            lines.append(
                f"{tag} {_fmt(s.radius):>12} {th:>11} {describe_material(s.material)[:14]:>14} "
                f"{_fmt(s.semi_diameter):>10} {_fmt(s.conic):>9}  {asp}"
            )
        lines.append(f"{'IMA':>5}")
        return "\n".join(lines)


def lens_file_format(text: str) -> str:
    """``"zemax"``, ``"codev"`` or ``""``: which lens-file format ``text`` is, from its first commands."""
    zemax = codev = 0
    for raw in text.splitlines()[:400]:
        words = raw.replace(";", " ").split()
        if not words:
            continue
        w = words[0].upper()
        zemax += w in ("SURF", "VERS", "MODE", "CURV", "DISZ", "GCAT", "WAVM", "ENPD")
        codev += w in ("S", "SO", "SI", "RDM", "LEN", "YAN", "WL", "EPD", "TIT", "TITLE", "DIM", "STO")
    if zemax == codev == 0:
        return ""
    return "zemax" if zemax >= codev else "codev"


def _symmetric(surfaces: Sequence[Surface]) -> bool:
    """Every surface is rotationally symmetric; a non-symmetric system needs its sensor distance."""
    sym = all(s.rotationally_symmetric for s in surfaces)
    if not sym and surfaces[-1].thickness is None:
        raise ValueError(
            "the last surface's thickness=None (the paraxial image plane) needs a rotationally symmetric "
            "system; give the distance to the sensor (general first-order data: svblur.lenses.first_order)"
        )
    return sym
def _everywhere(v: Any, value: float) -> bool:
    """Every element of a number, tensor or sequence equals ``value`` (True for an empty one)."""
    if isinstance(v, Tensor):
        return bool((v.detach() == value).all())
    if isinstance(v, (list, tuple)):
        return all(_everywhere(x, value) for x in v)
    return float(v) == value


def _object_material(m: Material) -> Material:
    if isinstance(m, (Tensor, MaterialStack)):
        raise TypeError("object_material must be 'air', a catalog name, a number or (n_d, V_d) (not a tensor)")
    return m


def _no_tensor_scale(f: float) -> float:
    raise ValueError("an ideal thin lens (focal_length) cannot be scaled by a tensor factor; scale by a number")


def _same_focal_length(col: Sequence[Surface], i: int) -> float | None:
    fs = {s.focal_length for s in col}
    if len(fs) != 1:
        raise ValueError(f"surface {i + 1}: the ideal thin lens (focal_length) differs between the prescriptions")
    return col[0].focal_length


def _same_odd(col: Sequence[Surface], i: int) -> tuple[float, ...]:
    if len({s.odd_aspheric for s in col}) != 1:
        raise ValueError(f"surface {i + 1}: the odd aspheric terms differ between the prescriptions")
    return col[0].odd_aspheric


def _needs_grad(p: Prescription) -> bool:
    for s in p.surfaces:
        for v in (s.radius, s.thickness, s.semi_diameter, s.conic):
            if isinstance(v, Tensor) and v.requires_grad:
                return True
        asp = s.aspheric
        if (
            isinstance(asp, Tensor)
            and asp.requires_grad
            or not isinstance(asp, Tensor)
            and any(isinstance(a, Tensor) and a.requires_grad for a in asp)
        ):
            return True
        m = s.material
        if isinstance(m, Tensor) and m.requires_grad:
            return True
        if isinstance(m, tuple) and any(isinstance(x, Tensor) and x.requires_grad for x in m):
            return True
    return any(
        isinstance(v, Tensor) and v.requires_grad
        for v in (p.entrance_pupil_diameter, p.f_number, p.object_distance, p.field_angle, p.field_height)
    )


def _positive(name: str, value: Any) -> Value:
    v = _num_or_tensor("", name, value)
    if (isinstance(v, Tensor) and bool((v <= 0).any())) or (not isinstance(v, Tensor) and v <= 0):
        raise ValueError(f"{name} must be > 0, got {_fmt(v)}")
    return v


def _edge_height(t: SurfaceTensors, surfaces: Sequence[Surface], i: int) -> Tensor:
    """The height at which the gap after surface i is checked: the smaller semi-diameter of the two.

    Only a clear (clipping) semi-diameter bounds a surface; with none on either side there is no
    check (inf). When only one of the two has one, the other's drawn semi-diameter (a lens file's
    automatic ``DIAM``, the beam's footprint) bounds it: checking a neighbour's larger fixed aperture
    against it would evaluate it where it does not exist, and an asphere's polynomial can turn
    anywhere beyond (LensLibrary's 7558005c). Two drawn ones are not checked: OpticStudio's automatic
    apertures of a design may overlap where the surfaces are never used (three patent lenses).
    """
    a, b = t.semi_diameter[..., i], t.semi_diameter[..., i + 1]
    for k, other in ((i, b), (i + 1, a)):
        drawn = surfaces[k].drawn_semi_diameter
        if surfaces[k].semi_diameter is None and drawn and bool(torch.isfinite(other).all()):
            if k == i:
                a = torch.full_like(a, float(drawn))
            else:
                b = torch.full_like(b, float(drawn))
    return torch.minimum(a, b).detach()


def _sag(t: SurfaceTensors, i: int, h: Tensor) -> Tensor:
    """Sag of surface i at height h (for the edge-thickness check; h inside the conic's rim)."""
    c, k = t.curvature[..., i].detach(), t.conic[..., i].detach()
    h2 = h * h
    arg = 1.0 - (1.0 + k) * c * c * h2
    z = c * h2 / (1.0 + torch.sqrt(arg.clamp_min(0.0)))
    a = t.aspheric[..., i, :].detach()
    for j in range(a.shape[-1]):
        z = z + a[..., j] * h2 ** (j + 2)
    if t.odd_aspheric is not None:
        for j, b in enumerate(t.odd_aspheric[i].tolist()):
            z = z + b * h.abs() ** (2 * j + 3)
    return z
