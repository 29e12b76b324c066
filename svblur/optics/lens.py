"""The lens: five Seidel coefficients plus the pupil and defocus geometry.

A :class:`Lens` holds the parameters of the Simpkins & Stevenson ray model as used by
Wang et al. (2015), in the *seed convention* of ``docs/model.md`` §2:

* ``B`` (mm⁻³) spherical aberration, ``F`` (mm⁻²) coma, ``C`` and ``D`` (mm⁻¹) astigmatism and
  field curvature (``2C + D`` tangential, ``D`` sagittal), ``E`` (dimensionless) distortion;
* ``aperture_radius`` R: entrance-pupil radius (mm);
* ``pupil_magnification`` M: entrance-to-exit pupil magnification (only M² enters the moments);
* ``z1``: exit pupil to the focused-image plane (mm; may be ``±inf`` when the object sits at the
  front focal point, negative for a virtual image, never 0);
* ``z2``: exit pupil to the sensor (mm, > 0).

The ray map is ``sensor = (Z2/Z1) x* + (1 − Z2/Z1) M ρ + (Z2/M) Δ(ρ, θ)`` with
``θ = M x*/Z1`` and Δ the Born & Wolf primary ray aberration (``docs/model.md`` §2.1–2.2).

Every field is a float64 tensor; fields broadcast against each other (``batch_shape``), so one
``Lens`` can describe a batch of lenses, and gradients flow to any field given as a tensor
with ``requires_grad``.
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .._checks import (
    Number,
    _show,
    as_float64,
    broadcast_shapes,
    check_choice,
    check_finite,
    check_range,
    require_finite_float,
)
from .._constants import DEFAULT_WAVELENGTH
from .protocol import BARE_LENS_MESSAGE

__all__ = ["Lens", "LENS_FIELDS"]

#: Field names in positional order.
LENS_FIELDS: tuple[str, ...] = (
    "B", "C", "D", "E", "F", "aperture_radius", "pupil_magnification", "z1", "z2",
)



def _shape_arg(shape: tuple[int | Sequence[int], ...]) -> tuple[int, ...]:
    """``reshape(2, 3)`` and ``reshape((2, 3))`` alike."""
    first = shape[0] if len(shape) == 1 else None
    items = first if first is not None and not isinstance(first, int) else shape
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"a batch shape holds ints, got {v!r}")
        out.append(v)
    return tuple(out)


def _validate_field(name: str, value: Tensor) -> Tensor:
    """Range checks for one field (errors name the parameter, the value and what is allowed)."""
    if name in ("B", "C", "D", "E", "F"):
        return check_finite(name, value)
    if name == "aperture_radius":
        return check_range(name, value, low=0.0, low_inclusive=False)
    if name == "pupil_magnification":
        check_finite(name, value)
        if (value == 0).any():
            raise ValueError(
                f"pupil_magnification must be finite and non-zero (any sign), got {_show(value)}"
            )
        return value
    if name == "z1":
        if (value == 0).any():
            raise ValueError(
                "z1 (exit pupil to focused-image plane) must be non-zero: finite (negative for a "
                f"virtual image) or +-inf (object at the front focal point), got {_show(value)}"
            )
        return value
    if name == "z2":
        return check_range(name, value, low=0.0, low_inclusive=False)
    raise KeyError(name)


@dataclass(frozen=True, eq=False, init=False, repr=False)
class Lens:
    """Seidel coefficients and pupil/defocus geometry of one lens, or a batch of lenses.

    Parameters
    ----------
    B, C, D, E, F : float or Tensor
        Seidel ray-aberration coefficients in the seed convention (``docs/model.md`` §2.2):
        B mm⁻³ (spherical), C and D mm⁻¹ (astigmatism, field curvature), E dimensionless
        (distortion), F mm⁻² (coma). Default 0 (aberration-free).
    aperture_radius : float or Tensor
        Entrance-pupil radius R in mm, > 0 (the paper's R_Ap read as a radius).
    pupil_magnification : float or Tensor
        Pupil magnification M, finite and non-zero. Only M² enters the PSF.
    z1 : float or Tensor
        Exit pupil to focused-image plane (paper Eq. 2), mm. Non-zero; may be ``±inf``.
    z2 : float or Tensor
        Exit pupil to sensor (paper Eq. 3), mm, > 0.

    Raises
    ------
    TypeError
        A field is not a real number or real tensor, or a required field is missing.
    ValueError
        A field is NaN or out of range (see above), or the fields do not broadcast.

    Notes
    -----
    A frozen dataclass: the nine fields are float64 tensors on one device (the first tensor
    argument's) that broadcast to ``batch_shape``; ``dataclasses.replace(lens, z2=...)`` and
    :meth:`replace` build validated copies. Batch methods work like a tensor's on the batch
    dimensions: ``lens[i]``, :meth:`reshape`, :meth:`expand`, :meth:`stack`, :meth:`to`,
    plus :meth:`scaled` (every length times k). ``ratio`` is r = Z2/Z1, which is 0 at
    Z1 = ±inf; the paraxial sensor point is r·x*.

    Examples
    --------
    >>> lens = Lens(B=-0.04, aperture_radius=0.9, z1=4.08, z2=4.0)
    >>> lens.batch_shape
    torch.Size([])
    >>> batch = Lens.stack([lens, lens.replace(z2=4.1)])
    >>> batch.batch_shape, batch.reshape(2, 1).batch_shape
    (torch.Size([2]), torch.Size([2, 1]))
    """

    B: Tensor
    C: Tensor
    D: Tensor
    E: Tensor
    F: Tensor
    aperture_radius: Tensor
    pupil_magnification: Tensor
    z1: Tensor
    z2: Tensor
    batch_shape: torch.Size = field(init=False, compare=False)

    def __init__(
        self,
        B: Number | Tensor = 0.0,
        C: Number | Tensor = 0.0,
        D: Number | Tensor = 0.0,
        E: Number | Tensor = 0.0,
        F: Number | Tensor = 0.0,
        aperture_radius: Number | Tensor | None = None,
        pupil_magnification: Number | Tensor = 1.0,
        z1: Number | Tensor | None = None,
        z2: Number | Tensor | None = None,
    ) -> None:
        values = dict(
            B=B, C=C, D=D, E=E, F=F, aperture_radius=aperture_radius,
            pupil_magnification=pupil_magnification, z1=z1, z2=z2,
        )
        missing = [k for k, v in values.items() if v is None]
        if missing:
            raise TypeError(f"Lens() missing required argument(s): {', '.join(missing)}")
        device = next((v.device for v in values.values() if isinstance(v, Tensor)), None)
        checked: dict[str, Tensor] = {}
        for name in LENS_FIELDS:
            value = values[name]
            assert value is not None  # checked above
            checked[name] = _validate_field(name, as_float64(name, value, device=device))
        self._set_fields(checked)

    def _set_fields(self, fields: Mapping[str, Tensor]) -> None:
        for name in LENS_FIELDS:
            object.__setattr__(self, name, fields[name])
        try:
            shape = broadcast_shapes(*(fields[n].shape for n in LENS_FIELDS))  # plain Python: every Lens op pays it
        except RuntimeError as err:
            shapes = {n: tuple(fields[n].shape) for n in LENS_FIELDS}
            raise ValueError(f"Lens fields must broadcast to one batch shape, got shapes {shapes}") from err
        object.__setattr__(self, "batch_shape", torch.Size(shape))

    @classmethod
    def _of_valid(cls, fields: Mapping[str, Tensor]) -> Lens:
        """A lens from fields that are already valid float64 tensors (reshaped, indexed, moved)."""
        lens = cls.__new__(cls)
        lens._set_fields(fields)
        return lens

    def _map(self, fn: Callable[[Tensor], Tensor]) -> Lens:
        return Lens._of_valid({n: fn(t) for n, t in self.fields().items()})

    # Pickle / copy (DataLoader workers, deepcopy of modules) rebuild through the constructor.
    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (Lens, tuple(getattr(self, n) for n in LENS_FIELDS))

    def __deepcopy__(self, memo: dict[int, Any]) -> Lens:
        return Lens(*(copy.deepcopy(getattr(self, n), memo) for n in LENS_FIELDS))

    # ------------------------------------------------------------------ derived quantities
    @property
    def device(self) -> torch.device:
        return self.z2.device

    @property
    def ratio(self) -> Tensor:
        """r = Z2/Z1 (0 at Z1 = ±inf): the paraxial magnification from focused plane to sensor."""
        return self.z2 / self.z1

    @property
    def inv_z1(self) -> Tensor:
        """w = 1/Z1 (0 at Z1 = ±inf)."""
        return 1.0 / self.z1

    @property
    def defocus_factor(self) -> Tensor:
        """t = 1 − Z2/Z1: the fraction of the exit-pupil disk that survives to the sensor."""
        return 1.0 - self.ratio

    @property
    def f_number(self) -> Tensor:
        """Working f-number at the sensor, N = Z2 / (2 |M| R) (exit-pupil cone seen from the sensor).

        Used for the diffraction core of the variance floor, (0.42 λ N)².
        """
        return self.z2 / (2.0 * self.pupil_magnification.abs() * self.aperture_radius)

    @property
    def ndim(self) -> int:
        return len(self.batch_shape)

    @property
    def requires_grad(self) -> bool:
        """Whether any field requires grad."""
        return any(t.requires_grad for t in self.fields().values())

    # ------------------------------------------------------------------ the optics protocol
    #: The kind of optics (svblur/optics/protocol.py): the key of the PSF-model catalogue.
    optics_kind = "lens"

    def focus(self, distance: float) -> Lens:
        """Not for a bare Lens (it has no focal length): raises TypeError saying to use ThickLens."""
        raise TypeError(BARE_LENS_MESSAGE)

    def at_object_distance(self, distance: float | Tensor) -> Lens:
        """Not for a bare Lens (it has no focal length): raises TypeError saying to use ThickLens."""
        raise TypeError(BARE_LENS_MESSAGE)

    def paraxial_image_point(self, x: object, y: object) -> tuple[Tensor, Tensor]:
        """The paraxial sensor point r·x* (mm) of the focused-plane point x* = (x, y), r = Z2/Z1."""
        r = self.ratio
        return r * as_float64("x", x, device=self.device), r * as_float64("y", y, device=self.device)

    @property
    def max_field(self) -> float | None:
        """None: the paper's Lens is not specified for a field of view."""
        return None

    @property
    def spectrum(self) -> tuple[Tensor, Tensor]:
        """One wavelength, the default (550 nm), weight 1: a Lens is monochromatic."""
        return (torch.tensor([DEFAULT_WAVELENGTH], dtype=torch.float64, device=self.device),
                torch.ones(1, dtype=torch.float64, device=self.device))

    # ------------------------------------------------------------------ container protocol
    def fields(self) -> dict[str, Tensor]:
        """The nine fields by name (the stored tensors, not broadcast)."""
        return {n: getattr(self, n) for n in LENS_FIELDS}

    def broadcast(self) -> Lens:
        """A lens whose fields all have shape ``batch_shape``."""
        return self.expand(self.batch_shape)

    def expand(self, *shape: int | Sequence[int]) -> Lens:
        """The lens broadcast to batch shape ``shape`` (views, as ``Tensor.expand``; -1 keeps a size).

        Raises
        ------
        ValueError
            ``batch_shape`` does not broadcast to ``shape``.
        """
        size = _shape_arg(shape)
        if len(size) < self.ndim:
            raise ValueError(f"Lens.expand: cannot expand batch shape {tuple(self.batch_shape)} to {size}")
        lead = len(size) - self.ndim
        target = tuple(self.batch_shape[i - lead] if v == -1 and i >= lead else v for i, v in enumerate(size))
        try:
            return self._map(lambda t: torch.broadcast_to(t, target))
        except RuntimeError as err:
            raise ValueError(
                f"Lens.expand: batch shape {tuple(self.batch_shape)} does not broadcast to {size}") from err

    def reshape(self, *shape: int | Sequence[int]) -> Lens:
        """The lens with its batch reshaped (as ``Tensor.reshape``; one -1 allowed).

        Raises
        ------
        ValueError
            ``shape`` does not hold ``batch_shape.numel()`` lenses.
        """
        size = _shape_arg(shape)
        try:
            return self._map(lambda t: torch.broadcast_to(t, self.batch_shape).reshape(size))
        except RuntimeError as err:
            raise ValueError(f"Lens.reshape: cannot reshape batch shape {tuple(self.batch_shape)} to {size}") from err

    def scaled(self, k: float) -> Lens:
        """The same optical system with every length multiplied by ``k`` (> 0).

        Pixel blur is unchanged when the pixel pitch is scaled by ``k`` too: R, Z1, Z2 scale as
        k, B (mm⁻³) as k⁻³, F (mm⁻²) as k⁻², C and D (mm⁻¹) as k⁻¹, E is dimensionless
        (``docs/model.md`` §2.2 units).
        """
        k = require_finite_float("k", k, positive=True)
        if k == 1.0:
            return self
        return self._of_valid({
            "B": self.B / k**3, "C": self.C / k, "D": self.D / k, "E": self.E, "F": self.F / k**2,
            "aperture_radius": self.aperture_radius * k, "pupil_magnification": self.pupil_magnification,
            "z1": self.z1 * k, "z2": self.z2 * k,
        })

    def to(self, device: torch.device | str | None = None) -> Lens:
        """The same lens on ``device`` (fields stay float64)."""
        if device is None:
            return self
        return self._map(lambda t: t.to(device=device))

    def replace(self, **fields: Number | Tensor) -> Lens:
        """A copy with some fields replaced (validated like the constructor; = ``dataclasses.replace``)."""
        unknown = set(fields) - set(LENS_FIELDS)
        if unknown:
            raise TypeError(f"Lens.replace got unknown field(s) {sorted(unknown)}; fields are {list(LENS_FIELDS)}")
        return Lens(**{**self.fields(), **fields})

    def detach(self) -> Lens:
        return self._map(lambda t: t.detach())

    def __getitem__(self, index: Any) -> Lens:
        if self.ndim == 0:
            raise IndexError("a scalar Lens (batch_shape ()) cannot be indexed")
        return self._map(lambda t: t.expand(self.batch_shape)[index])

    def __len__(self) -> int:
        if self.ndim == 0:
            raise TypeError("len() of a scalar Lens")
        return self.batch_shape[0]

    @staticmethod
    def stack(lenses: Sequence[Lens], dim: int = 0) -> Lens:
        """Stack lenses of equal batch shape along a new batch dimension ``dim``."""
        items = list(lenses)
        if not items or not all(isinstance(item, Lens) for item in items):
            raise TypeError("Lens.stack needs a non-empty sequence of Lens objects")
        shapes = {tuple(item.batch_shape) for item in items}
        if len(shapes) != 1:
            raise ValueError(f"Lens.stack needs equal batch shapes, got {sorted(shapes)}")
        devices = {item.device for item in items}
        if len(devices) != 1:
            raise ValueError(f"Lens.stack needs lenses on one device, got {sorted(map(str, devices))}")
        return Lens._of_valid({
            n: torch.stack([getattr(item, n).expand(item.batch_shape) for item in items], dim=dim)
            for n in LENS_FIELDS
        })

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict: floats (or nested lists), ``inf`` kept as a float.

        ``json.dumps`` writes ``inf`` as ``Infinity`` (its default ``allow_nan=True``);
        :meth:`from_dict` also accepts the strings ``"inf"``/``"-inf"``.
        """
        return {n: t.detach().cpu().tolist() for n, t in self.fields().items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Lens:
        """The lens of :meth:`to_dict` (lists become float64 tensors; ``"inf"`` strings are read).

        Raises
        ------
        TypeError, ValueError
            Not a mapping, an unknown key, a value that is not a number, or a field out of range.
        """
        if not isinstance(d, Mapping):
            raise TypeError(f"Lens.from_dict needs a mapping, got {type(d).__name__}")
        unknown = set(d) - set(LENS_FIELDS)
        if unknown:
            raise ValueError(f"Lens.from_dict got unknown key(s) {sorted(unknown)}; keys are {list(LENS_FIELDS)}")

        def conv(v: Any) -> Any:
            if isinstance(v, str):
                try:
                    return float(v)
                except ValueError:
                    raise ValueError(f"Lens.from_dict: cannot read {v!r} as a number") from None
            if isinstance(v, (list, tuple)):
                return [conv(e) for e in v]
            return v

        def tensor(v: Any) -> Any:
            v = conv(v)
            return torch.tensor(v, dtype=torch.float64) if isinstance(v, list) else v

        return cls(**{k: tensor(v) for k, v in d.items()})

    def __repr__(self) -> str:
        if self.ndim == 0:
            body = ", ".join(f"{n}={float(getattr(self, n).detach()):.6g}" for n in LENS_FIELDS)
        else:
            body = f"batch_shape={tuple(self.batch_shape)}"
        return f"Lens({body})"

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_thick_lens(
        cls,
        t_lens: Number | Tensor,
        z_enter: Number | Tensor,
        z_exit: Number | Tensor,
        z_obj: Number | Tensor,
        z_img: Number | Tensor,
        aperture_radius: Number | Tensor,
        focal_length: Number | Tensor | None = None,
        *,
        B: Number | Tensor = 0.0,
        C: Number | Tensor = 0.0,
        D: Number | Tensor = 0.0,
        E: Number | Tensor = 0.0,
        F: Number | Tensor = 0.0,
        pupil_reading: str = "as_printed",
        defocus: Number | Tensor = 0.0,
    ) -> Lens:
        """A lens from the paper's table quantities (Eq. 1–3), read as in ``docs/model.md`` §3.

        Parameters
        ----------
        t_lens, z_enter, z_exit : float or Tensor
            T_Lens, Z_Enter, Z_Exit of the paper's tables (mm).
        z_obj : float or Tensor
            Object distance from the front principal plane (mm; ``inf`` allowed). The paper's
            tables give it in metres: multiply by 1000.
        z_img : float or Tensor
            Sensor distance from the rear principal plane (mm).
        aperture_radius : float or Tensor
            R_Ap read as the entrance-pupil radius (mm).
        focal_length : float or Tensor, optional
            f (mm, > 0). The paper gives none; by default it is derived from the pupil imaging
            law 1/f = 1/s + 1/s′ (below).
        B, C, D, E, F : float or Tensor
            Seidel coefficients (seed convention).
        pupil_reading : {"as_printed", "flipped"}
            How the pupil distances are signed. ``"as_printed"`` (Table 1): the entrance pupil
            is at object distance s = T_Lens − Z_Enter from the front principal plane and the
            exit pupil at image distance s′ = Z_Exit from the rear one. ``"flipped"`` (Table 2,
            whose printed values give a negative f): s = Z_Enter − T_Lens and s′ = −Z_Exit
            (the exit pupil virtual, in front of the rear principal plane).
        defocus : float or Tensor
            Added to Z2: the sensor moved this far away from the lens (mm), from the sensor at
            ``z_img`` (the Gaussian focus only when ``z_img`` is the image of ``z_obj``).

        Returns
        -------
        Lens
            M = s′/s (Eq. 1; its sign is irrelevant, only M² enters), Z1 = Z_Foc,Img − s′ with
            1/Z_Obj + 1/Z_Foc,Img = 1/f (Eq. 2), Z2 = Z_img − s′ + defocus (Eq. 3).

        Raises
        ------
        ValueError
            Z_Enter = T_Lens (M infinite), Z_Exit = 0 (M = 0), a derived or given focal length
            that is not positive (try the other ``pupil_reading``), Z1 = 0, or Z2 <= 0.
        """
        check_choice("pupil_reading", pupil_reading, ("as_printed", "flipped"))
        t_lens = check_finite("t_lens", as_float64("t_lens", t_lens))
        z_enter = check_finite("z_enter", as_float64("z_enter", z_enter))
        z_exit = check_finite("z_exit", as_float64("z_exit", z_exit))
        z_img = check_finite("z_img", as_float64("z_img", z_img))
        defocus = check_finite("defocus", as_float64("defocus", defocus))
        z_obj = as_float64("z_obj", z_obj)
        if (z_obj == 0).any() or (z_obj < 0).any():
            raise ValueError(f"z_obj (object distance, mm) must be > 0 or inf, got {_show(z_obj)}")
        if pupil_reading == "as_printed":
            s, s_prime = t_lens - z_enter, z_exit
        else:
            s, s_prime = z_enter - t_lens, -z_exit
        if (s == 0).any():
            raise ValueError(
                f"z_enter must differ from t_lens (Eq. 1 divides by T_Lens - Z_Enter), got "
                f"t_lens={_show(t_lens)}, z_enter={_show(z_enter)}"
            )
        if (s_prime == 0).any():
            raise ValueError(f"z_exit must be non-zero (it gives M = 0), got {_show(z_exit)}")
        if focal_length is None:
            f = 1.0 / (1.0 / s + 1.0 / s_prime)
            if not torch.isfinite(f).all() or (f <= 0).any():
                raise ValueError(
                    f"the pupil imaging law 1/f = 1/s + 1/s' with pupil_reading={pupil_reading!r} gives "
                    f"focal length f={_show(f)} mm; a focal length must be finite and > 0 "
                    "(try pupil_reading='flipped' or give focal_length)"
                )
        else:
            f = check_range("focal_length", as_float64("focal_length", focal_length), low=0.0, low_inclusive=False)
        m = s_prime / s
        z_foc = 1.0 / (1.0 / f - 1.0 / z_obj)  # inf when z_obj == f
        z1 = z_foc - s_prime
        z2 = z_img - s_prime + defocus
        if (z2 <= 0).any():
            raise ValueError(f"z2 = z_img - s' + defocus must be > 0, got {_show(z2)}")
        return cls(B, C, D, E, F, aperture_radius, m, z1, z2)

    @classmethod
    def from_wavefront(
        cls,
        W040: Number | Tensor = 0.0,
        W131: Number | Tensor = 0.0,
        W222: Number | Tensor = 0.0,
        W220: Number | Tensor = 0.0,
        W311: Number | Tensor = 0.0,
        field_height: Number | Tensor | None = None,
        *,
        aperture_radius: Number | Tensor,
        z1: Number | Tensor,
        z2: Number | Tensor,
        pupil_magnification: Number | Tensor = 1.0,
        wavelength: Number | Tensor | None = None,
        field_slope: Number | Tensor | None = None,
    ) -> Lens:
        """A lens from lens-design Seidel wavefront coefficients (``docs/model.md`` §2.4).

        The wavefront is ``W = W040|u|⁴ + W131|u|²(u·H) + W222(u·H)² + W220|H|²|u|² + W311|H|²(u·H)``
        with u the normalised exit-pupil point and H = x*/h_max the normalised field; its
        transverse aberration ε = −(Z1/(|M|R)) ∇_u W equals the model's (Z1/M) Δ(ρ, θ) when

            B = −4 W040/R⁴,  F = W131/(R³ θ_max),  C = −W222/(R² θ_max²),
            D = −2 W220/(R² θ_max²),  E = W311/(R θ_max³),

        with θ_max = |M| h_max / Z1 the object-space field slope at H = 1 (any sign of M).

        Parameters
        ----------
        W040, W131, W222, W220, W311 : float or Tensor
            Wavefront coefficients in mm, or in waves when ``wavelength`` (mm) is given.
            W220 is the full sagittal term, (S_III + S_IV)/4 in Welford's notation.
        field_height : float or Tensor, optional
            h_max, the ideal image height on the focused-image plane at H = 1 (mm, > 0).
        aperture_radius, z1, z2, pupil_magnification : float or Tensor
            As in :class:`Lens`.
        wavelength : float or Tensor, optional
            λ in mm; when given, the W are in waves.
        field_slope : float or Tensor, optional
            θ_max directly (> 0); use it instead of ``field_height`` when Z1 = ±inf.

        Raises
        ------
        ValueError
            Neither or both of ``field_height``/``field_slope`` given, a non-positive field
            height/slope/wavelength, θ_max = 0 (Z1 infinite with ``field_height``), or any
            :class:`Lens` range error.
        """
        if (field_height is None) == (field_slope is None):
            raise ValueError("give exactly one of field_height (mm) and field_slope (rad)")
        R = check_range("aperture_radius", as_float64("aperture_radius", aperture_radius), low=0.0, low_inclusive=False)
        m = _validate_field("pupil_magnification", as_float64("pupil_magnification", pupil_magnification))
        z1_t = _validate_field("z1", as_float64("z1", z1))
        if field_slope is not None:
            theta = check_range("field_slope", as_float64("field_slope", field_slope), low=0.0, low_inclusive=False)
        else:
            h = check_range("field_height", as_float64("field_height", field_height), low=0.0, low_inclusive=False)
            theta = m.abs() * h / z1_t.abs()
            if (theta == 0).any():
                raise ValueError(
                    f"field_height gives field slope |M| h / |Z1| = 0 (z1={_show(z1_t)}); give field_slope instead"
                )
        scale: float | Tensor = 1.0
        if wavelength is not None:
            scale = check_range("wavelength", as_float64("wavelength", wavelength), low=0.0, low_inclusive=False)
        w = {k: check_finite(k, as_float64(k, v)) * scale
             for k, v in dict(W040=W040, W131=W131, W222=W222, W220=W220, W311=W311).items()}
        B = -4.0 * w["W040"] / R**4
        F = w["W131"] / (R**3 * theta)
        C = -w["W222"] / (R**2 * theta**2)
        D = -2.0 * w["W220"] / (R**2 * theta**2)
        E = w["W311"] / (R * theta**3)
        return cls(B, C, D, E, F, R, m, z1_t, z2)

