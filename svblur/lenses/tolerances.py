"""Manufacturing tolerances: a perturbed copy of a prescription per draw (issue 19).

:class:`Tolerances` holds :class:`Tolerance` items, each a Zemax tolerance operand on a surface
or an element (a group of surfaces) with its limits and a distribution;
:meth:`Tolerances.sample` draws one manufactured copy of a prescription (reproducible with a
``torch.Generator``), :meth:`Tolerances.draw` and :meth:`Tolerances.apply` split that into the
drawn values and their application (so a draw can be stored and replayed).

Operands (surface numbers are 0-based indices into ``prescription.surfaces``):

========  =====================================================================  ==========
operand   what is perturbed                                                       unit
========  =====================================================================  ==========
TEDX/Y    element ``first..last`` decentred in x / y                              mm
TETX/Y    element ``first..last`` tilted about x / y, about ``first``'s vertex    degrees
TTHI      thickness after surface ``first``                                       mm
TRAD      radius of surface ``first``                                             mm
TFRN      power of surface ``first`` in fringes: Δc = N λ_t / h² (h its           fringes
          semi-diameter, λ_t = 632.8 nm): a sag change of N λ_t / 2 at h
TIND      n_d of the medium after ``first``                                       —
TABB      V_d of the medium after ``first``                                       —
SETX/Y    sensor tilt about x / y (the image plane about its centre)              degrees
SEDX/Y    sensor shift in x / y                                                   mm
SETH      sensor shift along the axis (after refocusing, if any)                  mm
========  =====================================================================  ==========

Element decentres and tilts are coordinate breaks inserted around the element, as Zemax's
tolerancing does: decentre, then tilt (order 0) before ``first``, and the exact inverse after
``last`` (before its thickness), so the rest of the system stays where it was. TIND/TABB turn a
catalog glass into the model glass (n_d + Δn, V_d + ΔV) of its catalog n_d, V_d.

Distributions over the limits ``[low, high]`` (a Zemax TOL line's min and max):
``"uniform"``; ``"normal"``, mean the centre, σ = (high − low)/(2 n_sigma) (Zemax's ±2σ
convention at ``n_sigma = 2``), not truncated; ``"truncated"``, that normal truncated to
``[low, high]`` (sampled by the inverse CDF, so never rejected or clipped).
"""
from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .._checks import check_generator, check_instance, check_positive_int, check_sequence, require_finite_float
from .frames import Frame
from .glass import find_glass
from .prescription import Prescription, Surface

__all__ = ["Tolerance", "Tolerances", "Sensitivities", "first_order_sensitivities", "OPERANDS", "DISTRIBUTIONS",
           "FRINGE_WAVELENGTH"]

#: Test wavelength of fringe (TFRN) tolerances, mm (He–Ne, Zemax's default).
FRINGE_WAVELENGTH = 632.8e-6
DISTRIBUTIONS = ("uniform", "normal", "truncated")
_ELEMENT = ("TEDX", "TEDY", "TETX", "TETY")
_SURFACE = ("TTHI", "TRAD", "TFRN", "TIND", "TABB")
_SENSOR = ("SETX", "SETY", "SEDX", "SEDY", "SETH")
#: Operands whose copies stay rotationally symmetric (today's PSFField and to_lens() take them).
_SYMMETRIC = _SURFACE + ("SETH",)
#: The operands and what they perturb (the module docstring's table).
OPERANDS = {
    "TEDX": "element decentre x (mm)", "TEDY": "element decentre y (mm)",
    "TETX": "element tilt about x (deg)", "TETY": "element tilt about y (deg)",
    "TTHI": "thickness (mm)", "TRAD": "radius (mm)", "TFRN": "power (fringes)",
    "TIND": "index n_d", "TABB": "Abbe number V_d",
    "SETX": "sensor tilt about x (deg)", "SETY": "sensor tilt about y (deg)",
    "SEDX": "sensor shift x (mm)", "SEDY": "sensor shift y (mm)", "SETH": "sensor defocus (mm)",
}


@dataclass(frozen=True)
class Tolerance:
    """One tolerance operand with its limits and distribution.

    Parameters
    ----------
    operand : str
        One of :data:`OPERANDS`.
    first : int
        The surface (0-based); the element's first surface for TEDX/TEDY/TETX/TETY; ignored
        for the sensor operands.
    last : int, optional
        The element's last surface (default ``first``).
    low, high : float
        The limits (``low <= high``); ``Tolerance("TTHI", 2, low=-0.05, high=0.05)``.
    distribution : {"uniform", "normal", "truncated"}
    n_sigma : float
        The limits are ±``n_sigma`` σ for the normal distributions (> 0).
    """

    operand: str
    first: int = 0
    last: int | None = None
    low: float = 0.0
    high: float = 0.0
    distribution: str = "normal"
    n_sigma: float = 2.0

    def __post_init__(self) -> None:
        op = self.operand.upper() if isinstance(self.operand, str) else self.operand
        if op not in OPERANDS:
            raise ValueError(f"Tolerance.operand must be one of {sorted(OPERANDS)}, got {self.operand!r}")
        object.__setattr__(self, "operand", op)
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"Tolerance.distribution must be one of {list(DISTRIBUTIONS)}, got {self.distribution!r}")
        lo, hi, ns = float(self.low), float(self.high), float(self.n_sigma)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"Tolerance {op}: limits must be finite with low <= high, got low={lo!r}, high={hi!r}")
        if not (math.isfinite(ns) and ns > 0):
            raise ValueError(f"Tolerance.n_sigma must be finite and > 0, got {self.n_sigma!r}")
        for name in ("first", "last"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise ValueError(f"Tolerance.{name} must be a surface index >= 0, got {v!r}")
        if self.last is not None and self.last < self.first:
            raise ValueError(f"Tolerance {op}: last ({self.last}) must be >= first ({self.first})")
        object.__setattr__(self, "low", lo)
        object.__setattr__(self, "high", hi)
        object.__setattr__(self, "n_sigma", ns)

    @property
    def label(self) -> str:
        """``"TEDX 2-3"``, ``"TTHI 4"``, ``"SETX"``: the key of its drawn value."""
        if self.operand in _SENSOR:
            return self.operand
        last = self.first if self.last is None else self.last
        return f"{self.operand} {self.first}" + (f"-{last}" if last != self.first else "")

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` draws (float64 ``[n]``) from this tolerance's distribution."""
        lo, hi = self.low, self.high
        dev = generator.device if generator is not None else None  # a CUDA generator draws on its device
        u = torch.rand(n, generator=generator, dtype=torch.float64, device=dev).cpu()
        if self.distribution == "uniform" or hi == lo:
            return lo + (hi - lo) * u
        mid, sigma = 0.5 * (lo + hi), (hi - lo) / (2.0 * self.n_sigma)
        if self.distribution == "normal":
            return mid + sigma * torch.special.ndtri(u.clamp(1e-300, 1 - 1e-16))
        # truncated at ±n_sigma: the inverse CDF of the normal restricted to [Φ(−n), Φ(n)]
        a = torch.special.ndtr(torch.tensor(-self.n_sigma, dtype=torch.float64))
        return mid + sigma * torch.special.ndtri(a + (1 - 2 * a) * u)


class Tolerances:
    """A tolerance budget: :class:`Tolerance` items, drawn together.

    Parameters
    ----------
    items : sequence of Tolerance
    refocus : bool
        After perturbing, move the sensor to the paraxial focus (along the real axis for a
        non-symmetric copy: the mean of the two sections' focus) before the sensor operands;
        False keeps it at the nominal distance.
    """

    def __init__(self, items: Sequence[Tolerance], *, refocus: bool = True) -> None:
        items = tuple(check_sequence("items", items, "svblur.Tolerance"))
        for t in items:
            if not isinstance(t, Tolerance):
                raise TypeError(f"Tolerances takes Tolerance items, got {type(t).__name__}")
        labels = [t.label for t in items]
        dup = sorted({x for x in labels if labels.count(x) > 1})
        if dup:
            raise ValueError(f"Tolerances: each operand once per surface or element, repeated: {dup}")
        self.items = items
        self.refocus = bool(refocus)

    def __repr__(self) -> str:
        return f"Tolerances({len(self.items)} operands: {', '.join(t.label for t in self.items)})"

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(t.label for t in self.items)

    @property
    def keeps_symmetry(self) -> bool:
        """True when every copy stays rotationally symmetric: only TTHI, TRAD, TFRN, TIND, TABB and
        SETH, or element and sensor decentres/tilts whose limits are both 0."""
        return all(t.operand in _SYMMETRIC or (t.low == 0.0 and t.high == 0.0) for t in self.items)

    def _values(self, values: Tensor | Sequence[float]) -> list[float]:
        """Drawn ``values`` as floats, one finite number per item (``TypeError``/``ValueError`` naming ``values``)."""
        seq = values.tolist() if isinstance(values, Tensor) else check_sequence("values", values)
        vals = [require_finite_float(f"values[{i}]", v) for i, v in enumerate(seq)]
        if len(vals) != len(self.items):
            raise ValueError(f"values must have {len(self.items)} entries (one per tolerance), got {len(vals)}")
        return vals

    def errors(self, values: Tensor | Sequence[float]) -> list[dict[str, Any]]:
        """The drawn errors as records ``{"operand", "first", "last", "value"}`` (what a sidecar stores;
        :meth:`replay` rebuilds the copy from them). ``last`` is None for one surface and the sensor."""
        vals = self._values(values)
        return [{"operand": t.operand, "first": t.first, "last": t.last, "value": v}
                for t, v in zip(self.items, vals, strict=True)]

    @classmethod
    def replay(cls, prescription: Prescription, errors: Sequence[Mapping[str, Any]], *, refocus: bool = True
               ) -> Prescription:
        """The copy of ``prescription`` with these recorded errors (:meth:`errors`): bit-identical to the
        draw that produced them (the same :meth:`apply`)."""
        items, vals = [], []
        for k, e in enumerate(errors):
            if not isinstance(e, Mapping) or not {"operand", "first", "value"} <= set(e):
                raise ValueError(f"errors[{k}] must be a mapping with operand, first, (last,) value; got {e!r}")
            v = float(e["value"])
            items.append(Tolerance(str(e["operand"]), int(e["first"]), None if e.get("last") is None
                                   else int(e["last"]), v, v, "uniform"))
            vals.append(v)
        return cls(items, refocus=refocus).apply(prescription, vals)

    def draw(self, generator: torch.Generator | None = None, n: int = 1) -> Tensor:
        """Drawn values ``[n, len(items)]`` (float64), in the order of :attr:`labels`."""
        check_generator("generator", generator)
        n = check_positive_int("n", n, minimum=0)
        if not self.items:
            return torch.zeros(n, 0, dtype=torch.float64)
        return torch.stack([t.sample(n, generator) for t in self.items], -1)

    def sample(
        self, prescription: Prescription, generator: torch.Generator | None = None, *, refocus: bool | None = None
    ) -> Prescription:
        """One manufactured copy of ``prescription`` (:meth:`draw`, then :meth:`apply`)."""
        check_instance("prescription", prescription, Prescription, "a svblur.Prescription")
        return self.apply(prescription, self.draw(generator)[0], refocus=refocus)

    def apply(self, prescription: Prescription, values: Tensor | Sequence[float], *,
              refocus: bool | None = None) -> Prescription:
        """The copy of ``prescription`` with these drawn ``values`` (one per item).

        Raises
        ------
        ValueError
            A surface index outside the prescription, TRAD on a flat surface, TFRN on a surface
            without a semi-diameter, TABB on a constant-index medium, a lens batch.
        """
        check_instance("prescription", prescription, Prescription, "a svblur.Prescription")
        vals = self._values(values)
        if prescription.batch_shape != torch.Size([]):
            raise ValueError("Tolerances.apply takes one lens, not a batch")
        n = prescription.num_surfaces
        for t in self.items:
            last = t.first if t.last is None else t.last
            if t.operand not in _SENSOR and last >= n:
                raise ValueError(f"Tolerance {t.label}: surface {last} is outside the prescription (0..{n - 1})")
        base = prescription
        if base.surfaces[-1].thickness is None:
            base = base.refocus(0.0)
        surfs = [s for s in base.surfaces]
        for t, v in zip(self.items, vals, strict=True):
            if t.operand in _SURFACE:
                surfs[t.first] = _perturb_surface(surfs[t.first], t.operand, v, t.first, base)
        # elements: a coordinate break before the first surface and its inverse after the last
        elements: dict[tuple[int, int], dict[str, float]] = {}
        for t, v in zip(self.items, vals, strict=True):
            if t.operand in _ELEMENT:
                key = (t.first, t.first if t.last is None else t.last)
                elements.setdefault(key, {})[t.operand] = v
        before: dict[int, list[Surface]] = {}
        after: dict[int, list[Surface]] = {}
        for (i, j), d in elements.items():
            f = Frame(d.get("TEDX", 0.0), d.get("TEDY", 0.0), d.get("TETX", 0.0), d.get("TETY", 0.0))
            if f.is_identity:
                continue
            medium_i = _medium_before(base, i)
            before.setdefault(i, []).append(Surface(thickness=0.0, material=medium_i, coordinate_break=True,
                                                    frame_before=f, comment=f"tolerance {i}-{j}"))
            # back along the tilted axis to the pivot (surface i's vertex), undo the frame there, then on
            # to where surface j + 1 was: the rest of the system stays in place (Zemax's dummy + break)
            span: Any = sum((_add(surfs[k].thickness, 0.0) for k in range(i, j)), 0.0)
            medium_j = surfs[j].material if not (surfs[j].mirror or surfs[j].coordinate_break) else medium_i
            after.setdefault(j, []).extend([
                Surface(thickness=-span, material=medium_j, coordinate_break=True,
                        comment=f"tolerance {i}-{j} (back to the pivot)"),
                Surface(thickness=_add(surfs[j].thickness, span), material=medium_j, coordinate_break=True,
                        frame_before=f.inverse(), comment=f"tolerance {i}-{j} (return)")])
        out: list[Surface] = []
        for k, s in enumerate(surfs):
            out += before.get(k, [])
            if k in after:
                out.append(s.replace(thickness=0.0))
                out += after[k]
            else:
                out.append(s)
        p = base.replace(surfaces=tuple(out))
        if self.refocus if refocus is None else refocus:
            p = _refocus(p)
        sensor = {t.operand: v for t, v in zip(self.items, vals, strict=True) if t.operand in _SENSOR}
        if sensor:
            final = p.surfaces[-1]
            moved: tuple[Surface, ...] = (final.replace(thickness=_add(final.thickness, sensor.get("SETH", 0.0))),)
            dx, dy, tx, ty = (sensor.get(k, 0.0) for k in ("SEDX", "SEDY", "SETX", "SETY"))
            if dx or dy or tx or ty:  # a zero sensor tilt/decentre adds no break: the copy stays symmetric
                moved += (Surface.make_coordinate_break(dx, dy, tx, ty, material=_medium_after(p),
                                                        comment="sensor tolerance"),)
            p = p.replace(surfaces=p.surfaces[:-1] + moved)
        return p

    def apply_batch(self, prescription: Prescription, values: Tensor, *, refocus: bool | None = None) -> Prescription:
        """Copies ``[B]`` of ``prescription`` as one batched prescription, one row of ``values [B, M]`` each.

        For a budget that :attr:`keeps_symmetry` (its copies differ in radii, thicknesses, glasses and the
        sensor distance only): the same operations as :meth:`apply` on tensors, so row b is
        ``apply(prescription, values[b])`` to the last bit, at the cost of about one copy for the batch.

        Raises
        ------
        ValueError
            A budget with decentres or tilts, ``values`` not ``[B, len(items)]``, what :meth:`apply` refuses.
        """
        if not self.keeps_symmetry:
            raise ValueError("Tolerances.apply_batch takes budgets whose copies stay symmetric (no decentres or "
                             "tilts); use apply() per copy")
        vals = torch.as_tensor(values, dtype=torch.float64).detach().cpu()
        if vals.ndim != 2 or vals.shape[1] != len(self.items):
            raise ValueError(f"values must have shape [B, {len(self.items)}], got {tuple(vals.shape)}")
        if prescription.batch_shape != torch.Size([]):
            raise ValueError("Tolerances.apply_batch takes one lens, not a batch")
        self.apply(prescription, [0.0] * len(self.items), refocus=False)  # the same checks as apply
        base = prescription if prescription.surfaces[-1].thickness is not None else prescription.refocus(0.0)
        surfs = list(base.surfaces)
        for j, t in enumerate(self.items):
            if t.operand in _SURFACE:
                surfs[t.first] = _perturb_surface(surfs[t.first], t.operand, vals[:, j], t.first, base)
        p = base.replace(surfaces=tuple(surfs))
        if self.refocus if refocus is None else refocus:
            p = p.refocus(0.0)
        seth = [j for j, t in enumerate(self.items) if t.operand == "SETH"]
        if seth:
            final = p.surfaces[-1]
            moved = final.replace(thickness=_add(final.thickness, vals[:, seth[0]]))
            p = p.replace(surfaces=p.surfaces[:-1] + (moved,))
        return p

    # ------------------------------------------------------------------ budgets and files
    @classmethod
    def standard(
        cls, prescription: Prescription, *, decenter: float = 0.02, tilt: float = 1 / 60, thickness: float = 0.05,
        fringes: float = 2.0, index: float = 5e-4, abbe: float = 0.5, sensor_tilt: float = 0.0,
        distribution: str = "normal", refocus: bool = True,
    ) -> Tolerances:
        """A budget over every element (a run of surfaces inside glass) of ``prescription``.

        The defaults are a "commercial" budget (Smith, *Modern Optical Engineering*, §16):
        ±0.02 mm decentre, ±1 arcmin tilt, ±0.05 mm thickness, ±2 fringes, ±5e-4 in n_d, ±0.5
        in V_d. A limit of 0 leaves that operand out.
        """
        if prescription.batch_shape != torch.Size([]):
            raise ValueError("Tolerances.standard takes one lens, not a batch")
        items: list[Tolerance] = []

        def add(op: str, first: int, last: int | None, lim: float) -> None:
            if lim > 0:
                items.append(Tolerance(op, first, last, -lim, lim, distribution))

        n = prescription.num_surfaces
        idx = prescription.tensors().index[0]
        for i, j in _elements(idx):
            for op, lim in (("TEDX", decenter), ("TEDY", decenter), ("TETX", tilt), ("TETY", tilt)):
                add(op, i, j, lim)
        for k, s in enumerate(prescription.surfaces):
            if k < n - 1:
                add("TTHI", k, None, thickness)
            h = s.semi_diameter if s.semi_diameter is not None else s.drawn_semi_diameter
            finite = h is not None and bool(torch.isfinite(torch.as_tensor(h, dtype=torch.float64)))
            if finite and not s.coordinate_break:
                add("TFRN", k, None, fringes)
            if bool(idx[k + 1] != 1.0) and not s.mirror and not s.coordinate_break:
                add("TIND", k, None, index)
                if not isinstance(s.material, (float, int, Tensor)):
                    add("TABB", k, None, abbe)
        if sensor_tilt > 0:
            add("SETX", 0, None, sensor_tilt)
            add("SETY", 0, None, sensor_tilt)
        return cls(items, refocus=refocus)

    @classmethod
    def from_zemax(cls, path: str | os.PathLike[str], *, distribution: str = "normal", refocus: bool = True,
                   text: str | None = None) -> Tolerances:
        """The ``TOL`` operands of a ``.zmx`` file (TEDX TEDY TETX TETY TTHI TRAD TFRN TIND TABB).

        A line ``TOL <op> <int1> <int2> <min> <max> ...``: for the element operands ``int1``,
        ``int2`` are the first and last Zemax surface numbers, for the surface operands ``int1``
        is the surface (Zemax's ``SURF n`` is ``prescription.surfaces[n − 1]``). Lengths are in
        the file's ``UNIT``. Other operands (compensators, TOFF, wavelength, ...) are skipped.
        """
        from .zemax import decode_zemax

        if text is None:
            text = decode_zemax(Path(path).read_bytes())
        unit = 1.0
        items: list[Tolerance] = []
        for line in text.splitlines():
            toks = line.split()
            if not toks:
                continue
            if toks[0].upper() == "UNIT" and len(toks) > 1:
                unit = {"MM": 1.0, "CM": 10.0, "IN": 25.4, "INCH": 25.4, "M": 1000.0, "METER": 1000.0}.get(
                    toks[1].upper(), 1.0)
            if toks[0].upper() != "TOL" or len(toks) < 6:
                continue
            op = toks[1].upper()
            if op not in _ELEMENT + _SURFACE:
                continue
            i1, i2 = int(float(toks[2])), int(float(toks[3]))
            lo, hi = float(toks[4]), float(toks[5])
            if op in ("TEDX", "TEDY", "TTHI", "TRAD"):
                lo, hi = lo * unit, hi * unit
            if i1 < 1:
                raise ValueError(f"{os.fspath(path)}: TOL {op} names surface {i1}; tolerances apply to surfaces >= 1")
            last = i2 - 1 if op in _ELEMENT and i2 >= i1 else None
            items.append(Tolerance(op, i1 - 1, last, lo, hi, distribution))
        return cls(items, refocus=refocus)


# ----------------------------------------------------------------------------- closed forms
@dataclass(frozen=True)
class Sensitivities:
    """First-order sensitivities of a nominal (rotationally symmetric) design to each operand.

    Attributes
    ----------
    labels : tuple of str
        The operands' labels (:attr:`Tolerances.labels`).
    focus : Tensor [M]
        ∂bfd/∂value: how far refocusing moves the sensor (mm per operand unit: mm, fringe, Δn_d, ΔV_d);
        0 for the element decentres and tilts (their focus change is second order), NaN for the sensor
        operands.
    image_shift : Tensor [M, 2]
        ∂(x, y)/∂value of the on-axis object's image on the Gaussian image plane, in the sensor's frame
        (mm per mm or per degree; 0 for the surface operands).
    """

    labels: tuple[str, ...]
    focus: Tensor
    image_shift: Tensor

    def as_dict(self) -> dict[str, tuple[float, float, float]]:
        """``label -> (focus, shift_x, shift_y)``."""
        return {lab: (float(f), float(d[0]), float(d[1]))
                for lab, f, d in zip(self.labels, self.focus, self.image_shift, strict=True)}


def first_order_sensitivities(prescription: Prescription, tolerances: Tolerances) -> Sensitivities:
    r"""Closed-form first-order sensitivities of ``prescription`` to the operands of ``tolerances``.

    From the paraxial marginal ray of the nominal design (heights :math:`y_s`, slopes :math:`u_s` after
    surface s, indices :math:`n_s` after it, :math:`n'u'` in image space; one y–nu trace, primary
    wavelength). A perturbation of the ray after surface s by a reduced angle :math:`\delta\omega`
    reaches the Gaussian image plane at height :math:`-y_s\,\delta\omega/(n'u')`, and one by a height
    :math:`\delta y` at :math:`\omega_s\,\delta y/(n'u')` (the Lagrange invariant of that ray with the
    marginal ray; derived in docs/lenses.md, "Tolerances"). Hence:

    * power change :math:`\delta\varphi_s` (TRAD: :math:`\delta c = -\delta R/R^2`; TFRN:
      :math:`\delta c = N\lambda_t/h^2`): :math:`\partial\,\mathrm{bfd} = -y_s^2\,\delta\varphi_s/(n'u'^2)`;
    * thickness after surface k (TTHI, not the sensor gap): :math:`\partial\,\mathrm{bfd}/\partial t_k =
      -n_k u_k^2/(n'u'^2)` (the rear group's longitudinal magnification);
    * index of the glass after k (TIND, TABB through :math:`\partial n/\partial` value at the primary
      wavelength): :math:`\partial\,\mathrm{bfd}/\partial n_k = (-y_k^2 c_k + y_{k+1}^2 c_{k+1} + t_k u_k^2)/(n'u'^2)`;
    * element decentre d (TEDX/TEDY, surfaces i..j): each surface deviates the beam by
      :math:`\delta\omega_s = (n_s - n_{s-1}) c_s d`, so the image moves by
      :math:`-d\sum_s y_s (n_s - n_{s-1}) c_s/(n'u')` (a thin lens in air: :math:`d(1 - m)`);
    * element tilt α about the first vertex (TETX about x, TETY about y): a sphere turned about the
      pivot is the sphere whose centre moved sideways by α(Z_s + R_s) (Z_s its vertex from the pivot),
      :math:`\delta\omega_s = \mp\alpha (n_s - n_{s-1})(c_s Z_s + 1)`;
    * sensor decentre (SEDX/SEDY): the image moves by −d in the sensor's frame.

    Raises
    ------
    ValueError
        A non-symmetric nominal design (what :meth:`Prescription.paraxial` refuses), a lens batch.
    """
    if prescription.batch_shape != torch.Size([]):
        raise ValueError("first_order_sensitivities takes one lens, not a batch")
    base = prescription if prescription.surfaces[-1].thickness is not None else prescription.refocus(0.0)
    par = base.paraxial()
    ten = base.tensors()
    n_idx = ten.index[0].detach()
    c = ten.curvature.detach()
    t = ten.thickness.detach()
    y = par.marginal.y.detach()
    u = par.marginal.u.detach()
    z = par.surface_z.detach()
    N = base.num_surfaces
    nu_img = n_idx[N] * u[N]
    den = nu_img * u[N]
    power_dn = n_idx[1:] - n_idx[:-1]  # n_s − n_{s−1} of surface s
    focus, shift = [], []
    for item in tolerances.items:
        op, k = item.operand, item.first
        last = k if item.last is None else item.last
        f, dx, dy = 0.0, 0.0, 0.0
        if op not in _SENSOR and last >= N:
            raise ValueError(f"Tolerance {item.label}: surface {last} is outside the prescription (0..{N - 1})")
        if op == "TTHI":
            f = 0.0 if k == N - 1 else float(-n_idx[k + 1] * u[k + 1] ** 2 / den)
        elif op in ("TRAD", "TFRN"):
            s = base.surfaces[k]
            if op == "TRAD":
                if float(c[k]) == 0.0:
                    raise ValueError(f"Tolerance TRAD {k}: surface {k} is flat; tolerance its power in fringes (TFRN)")
                dc = -float(c[k]) ** 2
            else:
                h = s.semi_diameter if s.semi_diameter is not None else s.drawn_semi_diameter
                if h is None or not math.isfinite(float(torch.as_tensor(h, dtype=torch.float64))):
                    raise ValueError(f"Tolerance TFRN {k}: surface {k} has no semi-diameter to count fringes over")
                dc = FRINGE_WAVELENGTH / float(torch.as_tensor(h, dtype=torch.float64)) ** 2
            f = float(-y[k] ** 2 * power_dn[k] * dc / den)
        elif op in ("TIND", "TABB"):
            step = 1e-4 if op == "TIND" else 1e-3  # the model glass's n(λ) is linear in n_d, smooth in V_d
            probe = Tolerances([Tolerance(op, k, low=-step, high=-step)], refocus=False)
            lo = float(probe.apply(base, [-step]).tensors().index[0, k + 1])
            hi = float(probe.apply(base, [step]).tensors().index[0, k + 1])
            dn = (hi - lo) / (2 * step)
            if k + 1 >= N:
                raise ValueError(f"Tolerance {op} {k}: the medium after surface {k} is image space")
            f = float(dn * (-y[k] ** 2 * c[k] + y[k + 1] ** 2 * c[k + 1] + t[k] * u[k + 1] ** 2) / den)
        elif op in ("TEDX", "TEDY"):
            g = float(-(y[k : last + 1] * power_dn[k : last + 1] * c[k : last + 1]).sum() / nu_img)
            dx, dy = (g, 0.0) if op == "TEDX" else (0.0, g)
        elif op in ("TETX", "TETY"):
            zz = z[k : last + 1] - z[k]
            g = float((y[k : last + 1] * power_dn[k : last + 1] * (c[k : last + 1] * zz + 1)).sum() / nu_img)
            g *= math.pi / 180.0  # per degree; tilt about x moves the image along +y, about y along −x
            dx, dy = (0.0, g) if op == "TETX" else (-g, 0.0)
        else:  # the sensor
            f = math.nan
            dx, dy = {"SEDX": (-1.0, 0.0), "SEDY": (0.0, -1.0)}.get(op, (0.0, 0.0))
        focus.append(f)
        shift.append((dx, dy))
    return Sensitivities(tolerances.labels, torch.tensor(focus, dtype=torch.float64),
                         torch.tensor(shift, dtype=torch.float64).reshape(-1, 2))


# ----------------------------------------------------------------------------- helpers
def _add(v: Any, d: Any) -> Any:
    return v + d


def _scalar_or_batch(v: Any) -> Any:
    """A float, or the tensor of a batch of copies as it is (apply_batch's glasses)."""
    return v if isinstance(v, Tensor) and v.ndim > 0 else float(torch.as_tensor(v, dtype=torch.float64))


def _medium_before(p: Prescription, i: int) -> Any:
    """The material of the medium in front of surface ``i``."""
    for s in reversed(p.surfaces[:i]):
        if not (s.mirror or s.coordinate_break):
            return s.material
    return p.object_material


def _medium_after(p: Prescription) -> Any:
    return _medium_before(p, p.num_surfaces)


def _perturb_surface(s: Surface, op: str, v: Any, k: int, p: Prescription) -> Surface:
    if op == "TTHI":
        return s.replace(thickness=_add(s.thickness, v))
    if op == "TRAD":
        r = float(torch.as_tensor(s.radius, dtype=torch.float64))
        if math.isinf(r):
            raise ValueError(f"Tolerance TRAD {k}: surface {k} is flat; tolerance its power in fringes (TFRN)")
        return s.replace(radius=r + v)
    if op == "TFRN":
        h = s.semi_diameter if s.semi_diameter is not None else s.drawn_semi_diameter
        if h is None or not math.isfinite(float(torch.as_tensor(h, dtype=torch.float64))):
            raise ValueError(f"Tolerance TFRN {k}: surface {k} has no semi-diameter to count fringes over")
        h_mm = float(torch.as_tensor(h, dtype=torch.float64))
        c = float(torch.as_tensor(s.curvature, dtype=torch.float64)) + v * FRINGE_WAVELENGTH / h_mm**2
        if isinstance(c, Tensor):  # a batch of copies (apply_batch)
            return s.replace(radius=torch.where(c == 0, torch.full_like(c, math.inf), 1.0 / c))
        return s.replace(radius=math.inf if c == 0 else 1.0 / c)
    # TIND / TABB: a model glass of the perturbed (n_d, V_d)
    m = s.material
    extra: tuple = ()  # a model glass's dP_gF stays as it is
    if isinstance(m, tuple):
        nd, vd = _scalar_or_batch(m[0]), _scalar_or_batch(m[1])
        extra = tuple(m[2:])
    elif isinstance(m, str) and m.lower() != "air":
        g = find_glass(m, p.catalogs, surface=k + 1)
        nd, vd = g.nd, g.vd
    elif isinstance(m, (int, float)) and not isinstance(m, bool):
        if op == "TABB":
            raise ValueError(f"Tolerance TABB {k}: surface {k}'s medium is a constant index (no dispersion)")
        return s.replace(material=float(m) + v)
    else:
        raise ValueError(f"Tolerance {op} {k}: the medium after surface {k} ({m!r}) is not a glass")
    return s.replace(material=((nd + v, vd) if op == "TIND" else (nd, vd + v)) + extra)


def _elements(index: Tensor) -> list[tuple[int, int]]:
    """(first, last) surface of each run inside glass: surface i enters glass, j leaves it."""
    out = []
    n = index.shape[-1] - 1
    i = 0
    while i < n:
        if bool(index[i] == 1.0) and bool(index[i + 1] != 1.0):
            j = i + 1
            while j < n and bool(index[j + 1] != 1.0):
                j += 1
            out.append((i, min(j, n - 1)))
            i = j
        i += 1
    return out


def _refocus(p: Prescription, iters: int = 3) -> Prescription:
    """The sensor at the paraxial focus (along the real axis when not symmetric)."""
    if p.rotationally_symmetric:
        return p.refocus(0.0)
    from .general_trace import first_order, general_system

    for _ in range(iters):
        fo = first_order(p)
        shift = fo.focus_shift[torch.isfinite(fo.focus_shift)]
        if shift.numel() == 0:
            return p
        delta = float(shift.mean())
        z_img = general_system(p).placement.image_rotation[:, 2]
        cos = float(fo.oar_direction @ z_img)
        if abs(delta) < 1e-12 or abs(cos) < 1e-6:
            return p
        last = p.surfaces[-1]
        p = p.replace(surfaces=p.surfaces[:-1] + (last.replace(thickness=_add(last.thickness, delta / cos)),))
    return p
