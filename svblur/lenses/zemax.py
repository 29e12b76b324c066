"""Zemax OpticStudio ``.zmx`` lens files (sequential mode): read and write.

Read: UTF-8 (with or without BOM), UTF-16 (with BOM) or Latin-1 text, any line ending.
Understood keys (everything else that is purely cosmetic is ignored):

* system: ``UNIT`` (MM, CM, M, IN; converted to mm), ``NAME``, ``MODE SEQ``, ``ENPD`` (entrance
  pupil diameter), ``FNUM v 0`` (image-space F/#), ``OBNA`` (object-space NA, paraxial slope
  NA/n₀, finite objects), ``FLOA`` (float by stop size), ``RAIM`` (ray aiming: its second
  number, 0 off, 1 paraxial, 2 real), ``WAVM``/``WAVL``/``WWGT`` and ``PWAV`` (wavelengths in
  µm), ``FTYP`` (0 angle, 1 object height, 2 paraxial image height, 3 real image height read as
  paraxial), ``XFLN``/``YFLN`` (``XFLD``/``YFLD``; the largest radial field is kept), ``GCAT``
  (catalog search order);
* surfaces: ``SURF``, ``TYPE STANDARD`` / ``TYPE EVENASPH``, ``CURV``, ``DISZ`` (``INFINITY``),
  ``GLAS`` (catalog name; ``___BLANK`` or an unknown name with n_d/V_d on the line: a model
  glass; V_d = 0: a constant index), ``CONI``, ``PARM`` (EVENASPH: ``PARM 2`` = A4,
  ``PARM 3`` = A6, ...; ``PARM 1``, the r² term, must be 0), ``DIAM`` (the drawn
  semi-diameter, kept as ``drawn_semi_diameter``; it clips only when fixed, solve type 1),
  ``CLAP 0 r`` and ``FLAP 0 r`` (apertures that clip: ``semi_diameter``), ``STOP``, ``COMM``.
  ``SURF 0`` is the object (its ``DISZ`` the object distance), the last ``SURF`` the image.

Refused with a ``ValueError`` naming the surface and the feature: mirrors, coordinate breaks,
tilts/decentres, toroids and every other surface type, gradient index, diffractive surfaces,
non-sequential mode, annular or off-centre apertures, an unknown glass without n_d/V_d.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

from torch import Tensor

from .glass import describe_material, find_glass, refractive_index
from .prescription import MaterialStack, Prescription, Surface

__all__ = ["read_zemax", "write_zemax", "read_zemax_text", "zemax_text", "decode_zemax"]

_UNITS = {"MM": 1.0, "CM": 10.0, "IN": 25.4, "INCH": 25.4, "M": 1000.0, "METER": 1000.0}
_REFUSED_KEYS = {
    "GRIN": "gradient index",
    "DECX": "a decentre",
    "DECY": "a decentre",
    "TILX": "a tilt",
    "TILY": "a tilt",
    "TILZ": "a tilt",
    "SCBD": "a surface tilt/decentre",
    "SCAD": "a surface tilt/decentre",
    "MIRR": "a mirror",
    "NSCD": "non-sequential components",
    "NSOB": "non-sequential objects",
}
_OK_TYPES = {"STANDARD", "EVENASPH"}


def decode_zemax(data: bytes) -> str:
    """Bytes of a lens file as text: BOM-detected UTF-16/UTF-8, else UTF-8, else Latin-1."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return data.decode("utf-16")
    if data.startswith(b"\xef\xbb\xbf"):
        return data[3:].decode("utf-8")
    if len(data) > 1 and data[1:2] == b"\x00":  # UTF-16-LE without BOM
        return data.decode("utf-16-le")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _float(tok: str, what: str) -> float:
    t = tok.strip().upper()
    if t in ("INFINITY", "INF", "1.0E+10", "1E+10"):
        return math.inf
    try:
        return float(tok)
    except ValueError as err:
        raise ValueError(f"{what}: not a number: {tok!r}") from err


class _Surf:
    def __init__(self, number: int) -> None:
        self.number = number
        self.type = "STANDARD"
        self.curv = 0.0
        self.disz = 0.0
        self.glas: list[str] | None = None
        self.coni = 0.0
        self.parm: dict[int, float] = {}
        self.diam: float | None = None
        self.diam_fixed = False
        self.clip: float | None = None
        self.stop = False
        self.comment = ""


def read_zemax(path: str | os.PathLike[str], **kw: Any) -> Prescription:
    """Read a ``.zmx`` file into a :class:`Prescription` (module docstring).

    Parameters
    ----------
    path : str or path-like
    **kw
        Passed to :func:`read_zemax_text` (``catalogs=`` to override ``GCAT``).

    Raises
    ------
    ValueError
        An unsupported feature (naming the surface number and the feature), an unknown glass,
        a malformed line, or any :class:`Prescription` error.
    """
    return read_zemax_text(decode_zemax(Path(path).read_bytes()), **kw)


def read_zemax_text(text: str, *, catalogs: list[str] | None = None) -> Prescription:
    """Parse the text of a ``.zmx`` file (see :func:`read_zemax`)."""
    surfs: list[_Surf] = []
    sys: dict[str, Any] = dict(
        unit=1.0,
        name="",
        aperture=None,
        aiming="off",
        waves={},
        wavl=None,
        wwgt=None,
        pwav=1,
        ftyp=0,
        nfields=None,
        xf=[],
        yf=[],
        gcat=None,
    )
    cur: _Surf | None = None
    for line_no, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        key, _, rest = line.partition(" ")
        key = key.upper()
        rest = rest.strip()
        toks = rest.split()
        where = f"surface {cur.number}" if cur is not None else f"line {line_no}"
        if key == "SURF":
            cur = _Surf(int(toks[0]) if toks else len(surfs))
            surfs.append(cur)
            continue
        if key in _REFUSED_KEYS:
            raise ValueError(f"{where}: {_REFUSED_KEYS[key]} ({key}) is not supported")
        if not _system_key(sys, key, toks, rest, where, line_no) and cur is not None:
            _surface_key(cur, key, toks, rest, where)
    return _build(surfs, sys, catalogs)


def _system_key(sys: dict[str, Any], key: str, toks: list[str], rest: str, where: str, line_no: int) -> bool:
    """Apply one system-level key; False when ``key`` is not one."""
    if key == "MODE":
        if toks and toks[0].upper() != "SEQ":
            raise ValueError(f"line {line_no}: non-sequential mode ({rest}) is not supported")
    elif key == "UNIT":
        u = toks[0].upper() if toks else "MM"
        if u not in _UNITS:
            raise ValueError(f"line {line_no}: unknown lens unit {u!r}; known: {sorted(_UNITS)}")
        sys["unit"] = _UNITS[u]
    elif key == "NAME":
        sys["name"] = rest.strip('"')
    elif key == "ENPD":
        sys["aperture"] = ("epd", _float(toks[0], where))
    elif key == "FNUM":
        if len(toks) > 1 and _float(toks[1], where) != 0:
            raise ValueError(f"line {line_no}: aperture type FNUM {rest} (not image-space F/#) is not supported")
        sys["aperture"] = ("fnum", _float(toks[0], where))
    elif key == "OBNA":
        sys["aperture"] = ("obna", _float(toks[0], where))
    elif key == "FLOA":
        sys["aperture"] = ("float", 0.0)
    elif key == "RAIM":
        mode = int(float(toks[1])) if len(toks) > 1 else 0
        sys["aiming"] = {0: "off", 1: "paraxial", 2: "real"}.get(mode, "real")
    elif key in ("WAVM", "WAVL", "WWGT", "PWAV", "FTYP", "XFLN", "XFLD", "YFLN", "YFLD"):
        _spectrum_field_key(sys, key, toks, where)
    elif key == "GCAT":
        sys["gcat"] = [t.upper() for t in toks]
    else:
        return False
    return True


def _spectrum_field_key(sys: dict[str, Any], key: str, toks: list[str], where: str) -> None:
    """Wavelength and field keys."""
    if key == "WAVM":
        if len(toks) >= 2:
            sys["waves"][int(toks[0])] = (_float(toks[1], where), _float(toks[2], where) if len(toks) > 2 else 1.0)
    elif key == "WAVL":
        sys["wavl"] = [_float(t, where) for t in toks]
    elif key == "WWGT":
        sys["wwgt"] = [_float(t, where) for t in toks]
    elif key == "PWAV":
        sys["pwav"] = int(toks[0])
    elif key == "FTYP":
        sys["ftyp"] = int(toks[0])
        if len(toks) > 2:
            sys["nfields"] = int(toks[2])
    elif key in ("XFLN", "XFLD"):
        sys["xf"] = [_float(t, where) for t in toks]
    elif key in ("YFLN", "YFLD"):
        sys["yf"] = [_float(t, where) for t in toks]


def _surface_key(cur: _Surf, key: str, toks: list[str], rest: str, where: str) -> None:
    """Apply one surface-level key (unknown keys are cosmetic and ignored)."""
    if key == "TYPE":
        t = toks[0].upper() if toks else "STANDARD"
        if t not in _OK_TYPES:
            feature = {
                "COORDBRK": "a coordinate break",
                "TOROIDAL": "a toroid",
                "PARAXIAL": "a paraxial lens",
                "DGRATING": "a diffraction grating",
                "BINARY_1": "a diffractive surface",
                "BINARY_2": "a diffractive surface",
                "GRINSUR1": "gradient index",
                "TILTSURF": "a tilted surface",
            }.get(t, f"surface type {t}")
            raise ValueError(f"{where}: {feature} (TYPE {t}) is not supported (only STANDARD and EVENASPH)")
        cur.type = t
    elif key == "CURV":
        cur.curv = _float(toks[0], where)
    elif key == "DISZ":
        cur.disz = _float(toks[0], where)
    elif key == "GLAS":
        if toks and toks[0].upper() == "MIRROR":
            raise ValueError(f"{where}: a mirror (GLAS MIRROR) is not supported")
        cur.glas = toks
    elif key == "CONI":
        cur.coni = _float(toks[0], where)
    elif key == "PARM":
        cur.parm[int(toks[0])] = _float(toks[1], where)
    elif key == "DIAM":
        cur.diam = _float(toks[0], where)
        cur.diam_fixed = len(toks) > 1 and toks[1] == "1"
    elif key in ("CLAP", "FLAP"):
        lo, hi = _float(toks[0], where), _float(toks[1], where)
        if lo != 0:
            raise ValueError(f"{where}: an annular aperture ({key} {rest}) is not supported")
        cur.clip = hi
    elif key == "OBDC":
        if any(_float(t, where) != 0 for t in toks[:2]):
            raise ValueError(f"{where}: an off-centre aperture (OBDC {rest}) is not supported")
    elif key == "STOP":
        cur.stop = True
    elif key == "COMM":
        cur.comment = rest.strip('"')


def _material(s: _Surf, gcat: list[str] | None) -> Any:
    if not s.glas:
        return "air"
    name = s.glas[0]
    nd = _float(s.glas[3], f"surface {s.number}") if len(s.glas) > 4 else 0.0
    vd = _float(s.glas[4], f"surface {s.number}") if len(s.glas) > 4 else 0.0
    if name.upper() != "___BLANK":
        try:
            find_glass(name, gcat, surface=s.number)
            return name
        except ValueError:
            if nd <= 0:
                raise
            warnings.warn(
                f"surface {s.number}: glass {name!r} is in no catalog; using the model glass "
                f"n_d={nd}, V_d={vd} from the GLAS line",
                stacklevel=3,
            )
    if nd <= 0:
        raise ValueError(f"surface {s.number}: GLAS {' '.join(s.glas)} gives no index")
    return float(nd) if vd == 0 else (float(nd), float(vd))


def _surface(s: _Surf, k: float, gcat: list[str] | None) -> Surface:
    """One lens-file surface (lengths scaled by the unit factor ``k``)."""
    a1 = s.parm.get(1, 0.0) if s.type == "EVENASPH" else 0.0
    if a1 != 0:
        raise ValueError(f"surface {s.number}: an EVENASPH r^2 term (PARM 1 = {a1}) is not supported")
    asp: tuple[float, ...] = ()
    if s.type == "EVENASPH":
        top = max([i for i, v in s.parm.items() if v != 0 and i >= 2] or [1])
        asp = tuple(s.parm.get(i, 0.0) * k ** (1 - 2 * i) for i in range(2, top + 1))
    clip = s.clip if s.clip is not None else (s.diam if s.diam_fixed else None)
    return Surface(
        radius=math.inf if s.curv == 0 else 1.0 / (s.curv / k),
        thickness=s.disz * k,
        material=_material(s, gcat),
        semi_diameter=None if clip is None else clip * k,
        conic=s.coni,
        aspheric=asp,
        stop=s.stop,
        drawn_semi_diameter=None if s.diam is None else s.diam * k,
        comment=s.comment,
    )


def _wavelengths(sys: dict[str, Any]) -> tuple[list[float], list[float], int]:
    """(wavelengths in mm, weights, index of the primary)."""
    if sys["waves"]:
        nums = sorted(sys["waves"])
        wl = [sys["waves"][i][0] * 1e-3 for i in nums]
        wt = [sys["waves"][i][1] for i in nums]
        return wl, wt, nums.index(sys["pwav"]) if sys["pwav"] in nums else 0
    if sys["wavl"]:
        wl = [w * 1e-3 for w in sys["wavl"]]
        return wl, sys["wwgt"] or [1.0] * len(wl), min(max(sys["pwav"] - 1, 0), len(wl) - 1)
    return [0.55e-3], [1.0], 0


def _max_field(sys: dict[str, Any]) -> float:
    n_f = sys["nfields"] or max(len(sys["yf"]), len(sys["xf"]), 1)
    xf = (sys["xf"] + [0.0] * n_f)[:n_f]
    yf = (sys["yf"] + [0.0] * n_f)[:n_f]
    return max([math.hypot(x, y) for x, y in zip(xf, yf, strict=True)] + [0.0])


def _build(surfs: list[_Surf], sys: dict[str, Any], catalogs: list[str] | None) -> Prescription:
    if len(surfs) < 3:
        raise ValueError(f"a lens file needs an object, a surface and an image surface; found {len(surfs)} SURF")
    k = sys["unit"]
    gcat = catalogs or sys["gcat"]
    obj, body, img = surfs[0], surfs[1:-1], surfs[-1]
    if obj.glas and obj.glas[0].upper() not in ("AIR", ""):
        raise ValueError("surface 0: an object space that is not air is not supported")
    if img.stop:
        raise ValueError(f"surface {img.number}: the image surface cannot be the stop")
    out = [_surface(s, k, gcat) for s in body]
    if not any(s.stop for s in out):
        out[0] = out[0].replace(stop=True)  # Zemax's default: the stop on surface 1
    wl, wt, prim_i = _wavelengths(sys)
    kw: dict[str, Any] = dict(
        object_distance=obj.disz * k,
        wavelength=wl[prim_i],
        wavelengths=wl,
        wavelength_weights=wt,
        catalogs=gcat,
        ray_aiming=sys["aiming"],
        name=sys["name"],
    )
    ftyp, fmax = sys["ftyp"], _max_field(sys)
    if fmax > 0 and ftyp == 0:
        kw["field_angle"] = fmax
    elif fmax > 0 and ftyp in (2, 3):
        kw["field_height"] = fmax * k
        if ftyp == 3:
            warnings.warn("FTYP 3 (real image height) is read as the paraxial image height", stacklevel=3)
    elif fmax > 0 and ftyp != 1:
        raise ValueError(f"field type FTYP {ftyp} is not supported (0 angle, 1 object height, 2/3 image height)")
    ap: tuple[str, float] = sys["aperture"] or ("float", 0.0)
    if ap[0] == "epd":
        kw["entrance_pupil_diameter"] = ap[1] * k
    elif ap[0] == "fnum":
        kw["f_number"] = ap[1]
    elif ap[0] == "float":
        i = [s.stop for s in out].index(True)
        if out[i].semi_diameter is None and out[i].drawn_semi_diameter:
            out[i] = out[i].replace(semi_diameter=out[i].drawn_semi_diameter)
    if ap[0] != "obna" and not (ftyp == 1 and fmax > 0):
        return Prescription(out, **kw)
    # OBNA and object-height fields: resolved through the paraxial data of a provisional lens
    if math.isinf(obj.disz):
        raise ValueError("OBNA (object-space NA) and FTYP 1 (object height) need a finite object distance")
    probe = {key: v for key, v in kw.items() if key not in ("entrance_pupil_diameter", "f_number")}
    px = Prescription(out, entrance_pupil_diameter=1.0, **probe).paraxial()
    if ap[0] == "obna":
        kw["entrance_pupil_diameter"] = 2.0 * float(ap[1]) * (float(px.entrance_pupil.z) + obj.disz * k)
    if ftyp == 1 and fmax > 0:
        kw["field_height"] = abs(float(px.magnification)) * fmax * k
    return Prescription(out, **kw)


# ------------------------------------------------------------------------------- writing
def _num(v: Any) -> str:
    f = float(v)
    if math.isinf(f):
        return "INFINITY"
    return repr(f)


def zemax_text(p: Prescription) -> str:
    """The ``.zmx`` text of a single (unbatched) prescription (CRLF line ends).

    Catalog glasses are written by name with their n_d, V_d; numbers and model glasses as
    ``___BLANK``. A ``thickness=None`` last surface is written as its resolved value.

    Raises
    ------
    ValueError
        A batched prescription, or a material that is a tensor stack.
    """
    if p.batch_shape != ():
        raise ValueError(f"to_zemax writes one lens; this prescription has batch_shape {tuple(p.batch_shape)}")
    t = p.tensors()
    lines = ["VERS 190513 80 123457", "MODE SEQ", f"NAME {p.name}" if p.name else "NAME", "UNIT MM X W X CM MR CPMM"]
    if p.entrance_pupil_diameter is not None:
        lines.append(f"ENPD {_num(p.entrance_pupil_diameter)}")
    elif p.f_number is not None:
        lines.append(f"FNUM {_num(p.f_number)} 0")
    else:
        lines.append("FLOA")
    cats = list(p.catalogs or [])
    for s in p.surfaces:
        if isinstance(s.material, str) and ":" in s.material:
            c = s.material.split(":")[0].upper()
            if c not in cats:
                cats.append(c)
    if cats:
        lines.append("GCAT " + " ".join(cats))
    lines.append(f"RAIM 0 {dict(off=0, paraxial=1, real=2)[p.ray_aiming]} 1 1 0 0 0 0 0")
    if p.field_angle is not None:
        lines += ["FTYP 0 0 2 2 0 0 0", "XFLN 0 0", f"YFLN 0 {_num(p.field_angle)}"]
    elif p.field_height is not None:
        lines += ["FTYP 2 0 2 2 0 0 0", "XFLN 0 0", f"YFLN 0 {_num(p.field_height)}"]
    for i, (w, wt) in enumerate(zip(p.wavelengths, p.wavelength_weights, strict=True), 1):
        lines.append(f"WAVM {i} {_num(w * 1e3)} {_num(wt)}")
    lines.append("PWAV 1")
    lines += ["SURF 0", "  TYPE STANDARD", "  CURV 0.0", f"  DISZ {_num(p.object_distance)}"]
    for i, s in enumerate(p.surfaces):
        asp = s.aspheric
        if isinstance(asp, Tensor):
            asp = tuple(float(a) for a in asp.reshape(-1))
        has_asp = any(float(a) != 0 for a in asp)
        lines.append(f"SURF {i + 1}")
        if s.stop:
            lines.append("  STOP")
        if s.comment:
            lines.append(f'  COMM "{s.comment}"')
        lines.append(f"  TYPE {'EVENASPH' if has_asp else 'STANDARD'}")
        curv = 0.0 if math.isinf(float(s.radius)) else 1.0 / float(s.radius)
        lines.append(f'  CURV {_num(curv)} 0 0 0 0 ""')
        if has_asp:
            lines.append("  PARM 1 0")
            for j, a in enumerate(asp):
                lines.append(f"  PARM {j + 2} {_num(a)}")
        lines.append(f"  DISZ {_num(t.thickness[..., i])}")
        lines += _glas_lines(s.material, i + 1)
        if float(s.conic) != 0:
            lines.append(f"  CONI {_num(s.conic)}")
        if s.drawn_semi_diameter is not None:
            lines.append(f'  DIAM {_num(s.drawn_semi_diameter)} 0 0 0 1 ""')
        if s.semi_diameter is not None:
            lines.append(f"  CLAP 0 {_num(s.semi_diameter)} 0")
    lines += [f"SURF {len(p.surfaces) + 1}", "  TYPE STANDARD", "  CURV 0.0", "  DISZ 0"]
    return "\r\n".join(lines) + "\r\n"


def _glas_lines(m: Any, number: int) -> list[str]:
    if isinstance(m, MaterialStack) or isinstance(m, Tensor) and m.numel() != 1:
        raise ValueError(f"surface {number}: material {describe_material(m)} cannot be written to a lens file")
    if isinstance(m, str):
        if m.strip().lower() in ("air", "", "vacuum"):
            return []
        g = find_glass(m, surface=number)
        return [f"  GLAS {g.name} 0 0 {_num(g.nd)} {_num(g.vd)} 0 0 0 0 0 0"]
    if isinstance(m, tuple):
        return [f"  GLAS ___BLANK 1 0 {_num(m[0])} {_num(m[1])} 0 0 0 0 0 0"]
    n = float(refractive_index(m, 0.5875618e-3))
    return [f"  GLAS ___BLANK 1 0 {_num(n)} 0 0 0 0 0 0 0"]


def write_zemax(p: Prescription, path: str | os.PathLike[str], *, encoding: str = "utf-8") -> None:
    """Write ``p`` as a ``.zmx`` file; ``encoding="utf-16"`` writes UTF-16 with a BOM (what
    OpticStudio writes), the default UTF-8 without one. Lines end with CRLF."""
    if encoding.lower().replace("-", "") not in ("utf8", "utf16"):
        raise ValueError(f"encoding must be 'utf-8' or 'utf-16', got {encoding!r}")
    Path(path).write_bytes(zemax_text(p).encode("utf-16" if "16" in encoding else "utf-8"))
