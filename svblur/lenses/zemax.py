"""Zemax OpticStudio ``.zmx`` lens files (sequential mode): read and write.

Read: UTF-8 (with or without BOM), UTF-16 (with BOM) or Latin-1 text, any line ending. Every
key is in one of three tables below: understood, known to be irrelevant to the optics
(:data:`IGNORED_SYSTEM_KEYS`, :data:`IGNORED_SURFACE_KEYS`), or refused; a key in none of them
warns once (all such keys in one warning). A refusal is one ``ValueError`` line naming the
file and line, the surface and the feature.

Understood:

* system: ``UNIT`` (MM, CM, M, IN), ``NAME``, ``MODE SEQ``; apertures ``ENPD`` (entrance-pupil
  diameter), ``FNUM v 0`` (image-space F/# = efl/EPD), ``FNUM v 1`` (paraxial working F/#
  1/(2n'|u'|)), ``OBNA v 0`` (object-space NA = n₀ sin θ, so the paraxial marginal slope is
  tan(asin(NA/n₀)) as Zemax traces it), ``OBNA v 1`` (object cone angle θ in degrees), ``FLOA``
  (float by stop size: the stop's ``DIAM``); ``RAIM`` (its second number: 0 off, 1 paraxial,
  2 real); ``WAVM``/``WAVL``/``WWGT`` and ``PWAV``, only the first *n* wavelength slots where
  ``FTYP``'s fourth number is *n* (OpticStudio fills the others of its 24 slots with 0.55 µm,
  or leaves an earlier design's values there); ``FTYP type telecentric n_fields n_waves
  normalisation`` (0 angle, 1 object height, 2 paraxial image height, 3 real image height: the
  paraxial height whose real chief ray lands there, solved by tracing it);
  ``XFLN``/``YFLN`` (``XFLD``/``YFLD``; the first *n_fields* values, the largest radial field
  kept); vignetting factors ``VDXN VDYN VCXN VCYN VANN`` (non-zero ones: every field is kept in
  ``Prescription.field_points`` with its factors, warned: :mod:`svblur.lenses.vignetting`
  applies them to a traced pupil); ``GCAT`` (catalog search order); ``MNUM`` (more
  than one configuration: configuration 1 is read, with a warning); ``ENVD`` (temperature
  and pressure other than 20 °C, 1 atm warn: indices are the catalogs' at 20 °C);
* surfaces: ``TYPE`` ``STANDARD``, ``EVENASPH`` (``PARM 2`` = A4, ``PARM 3`` = A6, ...),
  ``ODDASPHE`` (``PARM i`` the coefficient of rⁱ: the even terms from r⁴ on become A4, A6, ...,
  the odd ones from r³ on ``Surface.odd_aspheric``; an r or r² term is refused),
  ``QED_TYPE``/``QTYPE`` (Forbes Q-con, ``XDAT 1 = 1``, converted exactly to even-asphere terms;
  Q-bfs, ``XDAT 1 = 0``: a :class:`~svblur.lenses.shapes.ForbesQbfs` departure on the conic, traced by
  the general tracer), ``BICONICX`` (``PARM 1, 2`` the x radius, 0 flat, and x conic: a
  :class:`~svblur.lenses.shapes.Biconic`), ``PARAXIAL`` (an ideal
  thin lens of focal length ``PARM 1``), ``COORDBRK`` (``PARM 1–5`` decentre x, y and tilts
  about x, y, z in degrees, ``PARM 6`` the order flag: :class:`svblur.lenses.frames.Frame`),
  ``TOROIDAL`` (``PARM 1`` the radius of rotation, 0 a cylinder; ``PARM 2 ...`` the y², y⁴, ...
  terms of the y profile), ``GLAS MIRROR`` (a mirror: the medium after it is the one before it,
  the thicknesses after it are negative as the file writes them); ``CLAP``/``FLAP`` with an
  inner radius (an annulus), ``OBSC`` (a circular obscuration), ``OBDC`` (the aperture's
  decentre). Files with those load as non-symmetric prescriptions (issue 19): the general
  tracer (:mod:`svblur.lenses.general_trace`) traces them and ``paraxial()``/``seidel()``
  refuse them;
  ``CURV``, ``DISZ`` (``INFINITY``), ``GLAS`` (a catalog name, a model glass ``___BLANK 1``
  or ``GLAS name 1 ...`` of n_d, V_d, a pickup ``GLAS ... 2 k`` of surface k's glass),
  ``CONI``, ``PARM``, ``XDAT``, ``DIAM`` (the drawn semi-diameter; it clips only when fixed,
  solve type 1, and not when 0: a ``DIAM 0`` dummy), ``CLAP 0 r`` / ``FLAP 0 r`` (apertures
  that clip), ``STOP``, ``COMM``. ``SURF 0`` is the object (its ``DISZ`` the object distance,
  its ``GLAS`` the object-space medium), the last ``SURF`` the image.

Glass: a catalog name is resolved by :func:`svblur.lenses.glass.resolve_glass` (the makers'
catalogs, the program's own names such as ``SILICA``, molded ``_MOLD`` variants with a
warning). A name found nowhere is a ``ValueError`` (surface, glass, closest names) unless
``glass_substitutions={"K-XYZ9": "N-K5"}`` names a stand-in or ``unknown_glass="model"``
makes the ``GLAS`` line's n_d/V_d a model glass (warned once per glass): for catalog glasses
those two numbers are often placeholders (1.5, 40).

Also understood: rectangular apertures and obscurations ``SQAP``/``SQOB`` (half widths x, y;
with ``OBDC`` decentred; the ``DIAM`` then does not clip), a surface tilt/decentre before the
surface ``SCBD`` (``SCBD m o n dx dy tx ty tz``, read where its order flag cannot matter: a
decentre alone or a tilt about one axis; on the image surface it tilts the image plane).

Refused: other surface tilts and decentres (``DECX``/``TILX``/``SCAD`` and an ``SCBD`` whose
order matters: write them as coordinate breaks), biconic polynomial terms, gratings and every
other surface type, gradient index, non-sequential mode (``MODE NSC``, ``NSOB`` objects; the
``NSCD`` header line of sequential files is not that), elliptical, spider and user apertures,
telecentric object space; object NA, cone angle and working F/# of a non-symmetric file (its
object-height field is read: the ideal image height is ``|m|`` times it, ``m = 1/D`` of the
first-order matrix along the real axis).

Skipped without a warning: the merit function's operand rows (an unindented four-letter name and
ten numbers, after the surfaces: ``EFFL 0 1 0 0 0 0 100 1 0 0``), which change nothing svblur
computes.

Warnings point at the caller's line and are emitted once per cause.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from torch import Tensor

from .._checks import check_instance
from ._messages import LensFileError, WarningLog
from ._surfaces import qcon_to_even_asphere
from .frames import Frame
from .glass import CAUCHY_PGF, describe_material, find_glass, normal_line_pgf, refractive_index, resolve_glass
from .prescription import FieldPoint, MaterialStack, Prescription, Surface
from .shapes import Aperture, Biconic, ForbesQbfs, Toroid

__all__ = [
    "read_zemax",
    "write_zemax",
    "read_zemax_text",
    "zemax_text",
    "decode_zemax",
    "IGNORED_SYSTEM_KEYS",
    "IGNORED_SURFACE_KEYS",
]

_UNITS = {"MM": 1.0, "CM": 10.0, "IN": 25.4, "INCH": 25.4, "M": 1000.0, "METER": 1000.0}

#: System keys that do not change the first-order or real-ray optics svblur computes
#: (file metadata, program settings, merit functions, tolerances, drawing, field weights).
IGNORED_SYSTEM_KEYS = frozenset(
    "VERS NOTE AUTH PFIL LANG GFAC SDMA OMMA ROPD HYPR PICB POLS GLRS GSTD NSCD COFN PUSH BLNK TOL TOLE TCMM "
    "MOFF DMFS EERA IWDP LUID ACOS STUD EFLY REAX REAY GLCB OPDX TRAC RCMF DBDT FWGN ZVDX ZVDY ZVCX ZVCY "
    "ZVAN WFNO BLNK SLAB FLAT CONF MAZH PRIM".split()
)
#: Surface keys that do not change the optics (drawing, coatings, labels, mechanical data,
#: solves and pickups already applied to the stored values, optimisation-variable flags ``VDSZ VPAR VCON``,
#: the mirror substrate's drawing).
IGNORED_SURFACE_KEYS = frozenset(
    "HIDE MIRR SLAB POPS FIMP COAT MEMA OEMA MAZH PZUP VPAR PPAR SSID VDSZ VCON TCE BLNK NSCS FLAT "
    "THIC CUFF ZEMT EDGE SDMA".split()
)
_APERTURE_REFUSED = {
    "OBSC": "an obscuration",
    "ELAP": "an elliptical aperture",
    "SPID": "a spider aperture",
    "UDAP": "a user-defined aperture",
    "UDOB": "a user-defined obscuration",
    "ELOB": "an elliptical obscuration",
}
_TYPES_REFUSED = {
    "DGRATING": "a diffraction grating",
    "BINARY_1": "a diffractive surface",
    "BINARY_2": "a diffractive surface",
    "GRINSUR1": "gradient index",
    "GRINSUR4": "gradient index",
    "TILTSURF": "a tilted surface",
    "NONSEQCO": "a non-sequential component",
    "SZERNSAG": "a Zernike sag surface",
    "XOSPHERE": "an extended polynomial surface",
    "XPOLYNOM": "an extended polynomial surface",
    "USERSURF": "a user-defined surface",
    "FZERNSAG": "a Zernike sag surface",
    "CYLINDER": "a cylinder",
    "TOROGRAT": "a toroidal diffraction grating",
    "JONESMAT": "a Jones-matrix surface",
}
_TILTS = ("DECX", "DECY", "TILX", "TILY", "TILZ", "SCAD")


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


class _Surf:
    def __init__(self, number: int, line: int) -> None:
        self.number = number
        self.line = line
        self.type = "STANDARD"
        self.type_line = line
        self.curv = 0.0
        self.disz = 0.0
        self.glas: list[str] | None = None
        self.glas_line = line
        self.coni = 0.0
        self.parm: dict[int, float] = {}
        self.xdat: dict[int, float] = {}
        self.diam: float | None = None
        self.diam_fixed = False
        self.clip: float | None = None
        self.stop = False
        self.comment = ""
        self.mirror = False
        self.inner = 0.0  # CLAP/FLAP inner radius (an annulus)
        self.obsc: tuple[float, float] | None = None  # OBSC inner, outer
        self.obdc = (0.0, 0.0)  # aperture decentre
        self.rect: tuple[float, float, bool] | None = None  # SQAP / SQOB half widths, obscuration
        self.tilt_before: Frame | None = None  # SCBD


class _Reader:
    """State of one parse: the system keys, the surfaces, the warnings and the source name."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.log = WarningLog()
        self.surfs: list[_Surf] = []
        self.unit = 1.0
        self.name = ""
        self.aperture: tuple[str, float, int] | None = None
        self.aiming = "off"
        self.waves: dict[int, tuple[float, float]] = {}
        self.wavl: list[float] | None = None
        self.wwgt: list[float] | None = None
        self.pwav = 1
        self.ftyp = 0
        self.telecentric = False
        self.nfields: int | None = None
        self.nwaves: int | None = None
        self.fields: dict[str, list[float]] = {}
        self.gcat: list[str] | None = None
        self.unknown: dict[str, int] = {}
        self.line = 0
        self.field_line = 0  # the last XFLN/YFLN line

    def fail(self, what: str, surface: _Surf | None = None, line: int | None = None) -> LensFileError:
        where = f"surface {surface.number}: " if surface is not None else ""
        return LensFileError(f"{self.source}:{line or self.line}: {where}{what}")

    def num(self, tok: str, surface: _Surf | None = None) -> float:
        t = tok.strip().upper()
        if t in ("INFINITY", "INF"):
            return math.inf
        try:
            v = float(tok)
        except ValueError as err:
            raise self.fail(f"not a number: {tok!r}", surface) from err
        if math.isnan(v):
            raise self.fail(f"not a number: {tok!r}", surface)
        return v


def read_zemax(path: str | os.PathLike[str], **kw: Any) -> Prescription:
    """Read a ``.zmx`` file into a :class:`Prescription` (module docstring).

    Parameters
    ----------
    path : str or path-like
    **kw
        Passed to :func:`read_zemax_text`: ``catalogs=`` (overrides ``GCAT``),
        ``glass_substitutions=``, ``unknown_glass=``.

    Raises
    ------
    ValueError
        A refused feature or an unknown glass (one line: file and line, surface, feature),
        a malformed line, or any :class:`Prescription` error.
    """
    return read_zemax_text(decode_zemax(Path(path).read_bytes()), source=os.fspath(path), **kw)


def read_zemax_text(
    text: str,
    *,
    catalogs: list[str] | None = None,
    glass_substitutions: dict[str, Any] | None = None,
    unknown_glass: str = "error",
    source: str = "<zmx>",
) -> Prescription:
    """Parse the text of a ``.zmx`` file (see :func:`read_zemax`).

    Parameters
    ----------
    catalogs : list of str, optional
        Glass-catalog search order (default the file's ``GCAT``).
    glass_substitutions : dict, optional
        Glass name in the file -> the material to use instead (a catalog name, a number or
        ``(n_d, V_d)``), for glasses no catalog has.
    unknown_glass : {"error", "model"}
        A catalog glass found nowhere: a ``ValueError`` (default), or the ``GLAS`` line's
        n_d/V_d as a model glass (warned once per glass).
    source : str
        The file name used in messages.
    """
    if unknown_glass not in ("error", "model"):
        raise ValueError(f"unknown_glass must be 'error' or 'model', got {unknown_glass!r}")
    r = _Reader(source)
    cur: _Surf | None = None
    for line_no, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        r.line = line_no
        key, _, rest = line.partition(" ")
        key = key.upper()
        rest = rest.strip()
        toks = rest.split()
        try:
            if key == "SURF":
                cur = _Surf(int(toks[0]) if toks else len(r.surfs), line_no)
                r.surfs.append(cur)
            elif _system_key(r, key, toks, rest):
                pass
            elif cur is not None and _surface_key(r, cur, key, toks, rest):
                pass
            elif _merit_operand(raw, toks):
                pass
            elif key not in IGNORED_SYSTEM_KEYS and key not in IGNORED_SURFACE_KEYS and not key.startswith("NSO"):
                r.unknown.setdefault(key, line_no)
        except LensFileError:
            raise
        except (ValueError, IndexError, OverflowError) as err:  # a line with too few or unreadable values
            where = f"surface {cur.number}: " if cur is not None else ""
            why = "too few values" if isinstance(err, IndexError) else str(err)
            raise LensFileError(f"{source}:{line_no}: {where}malformed {key} line {line!r}: {why}") from None
    if r.unknown:
        r.log.add(
            f"{source}: keys not known to svblur, ignored: "
            + ", ".join(f"{k} (line {n})" for k, n in sorted(r.unknown.items(), key=lambda kv: kv[1]))
        )
    try:
        p = _build(r, catalogs, glass_substitutions or {}, unknown_glass)
        if p.rotationally_symmetric:
            p.paraxial()
        else:
            from .general_trace import first_order  # the general tracer imports this family's prescription

            first_order(p)
    except LensFileError:
        raise
    except ValueError as err:  # a Prescription or paraxial error: name the file
        raise LensFileError(f"{source}: {err}") from None
    r.log.emit()
    return p


def _merit_operand(raw: str, toks: list[str]) -> bool:
    """Whether a line no table knows is a row of the file's merit function (``EFFL 0 1 0 0 0 0 100 1 0 0``).

    OpticStudio writes each merit-function operand after the surfaces, unindented, as its
    four-character name and ten numbers (two integers, four data, target, weight and two more);
    there are hundreds of operand names, so the row's shape identifies it rather than a list. An
    operand changes nothing svblur computes, so it is skipped without a warning.
    """
    if raw[:1].isspace() or len(toks) != 10 or len(raw.split()[0]) != 4:
        return False
    try:
        return all(math.isfinite(float(t)) for t in toks)
    except ValueError:
        return False


def _system_key(r: _Reader, key: str, toks: list[str], rest: str) -> bool:
    """Apply one system-level key; False when ``key`` is not one."""
    if key == "MODE":
        if toks and toks[0].upper() != "SEQ":
            raise r.fail(f"non-sequential mode (MODE {rest}) is not supported")
    elif key == "NSOB":
        raise r.fail("non-sequential objects (NSOB) are not supported")
    elif key == "UNIT":
        u = toks[0].upper() if toks else "MM"
        if u not in _UNITS:
            raise r.fail(f"unknown lens unit {u!r}; known: {sorted(_UNITS)}")
        r.unit = _UNITS[u]
    elif key == "NAME":
        r.name = rest.strip('"')
    elif _aperture_key(r, key, toks):
        pass
    elif key == "RAIM":
        mode = int(float(toks[1])) if len(toks) > 1 else 0
        r.aiming = {0: "off", 1: "paraxial", 2: "real"}.get(mode, "real")
    elif key == "WAVM":
        if len(toks) >= 2:
            r.waves[int(toks[0])] = (r.num(toks[1]), r.num(toks[2]) if len(toks) > 2 else 1.0)
    elif key == "WAVL":
        r.wavl = [r.num(t) for t in toks]
    elif key == "WWGT":
        r.wwgt = [r.num(t) for t in toks]
    elif key == "PWAV":
        r.pwav = int(toks[0])
    elif key == "FTYP":
        r.ftyp = int(toks[0])
        r.telecentric = len(toks) > 1 and toks[1] not in ("0",)
        r.nfields = int(toks[2]) if len(toks) > 2 else None
        r.nwaves = int(toks[3]) if len(toks) > 3 else None
    elif key in ("XFLN", "XFLD", "YFLN", "YFLD", "VDXN", "VDYN", "VCXN", "VCYN", "VANN"):
        r.fields[key[:3] if key[:3] in ("XFL", "YFL") else key] = [r.num(t) for t in toks]
        if key[:3] in ("XFL", "YFL"):
            r.field_line = r.line
    elif key == "GCAT":
        r.gcat = [t.upper() for t in toks]
    elif key in ("MNUM", "ENVD"):
        _notice_key(r, key, toks)
    else:
        return False
    return True


def _notice_key(r: _Reader, key: str, toks: list[str]) -> None:
    """Keys that are read only to warn: several configurations, a non-standard environment."""
    if key == "MNUM":
        if toks and int(r.num(toks[0])) > 1:
            active = toks[1] if len(toks) > 1 else "1"
            r.log.add(
                f"{r.source}:{r.line}: {toks[0]} configurations (MNUM); read as configuration {active}, the one "
                "the surface data hold (active when the file was saved); the others are not read"
            )
    elif key == "ENVD":
        if len(toks) >= 2 and (r.num(toks[0]) != 20 or r.num(toks[1]) != 1):
            r.log.add(
                f"{r.source}:{r.line}: environment {toks[0]} °C, {toks[1]} atm (ENVD) is not applied: "
                "indices are the catalogs' (20 °C, 1 atm)"
            )


def _aperture_key(r: _Reader, key: str, toks: list[str]) -> bool:
    """The aperture keys; False for any other."""
    if key == "ENPD":
        r.aperture = ("epd", r.num(toks[0]), r.line)
    elif key == "FNUM":
        kind = int(r.num(toks[1])) if len(toks) > 1 else 0
        r.aperture = ("fnum" if kind == 0 else "wfno", r.num(toks[0]), r.line)
    elif key == "OBNA":
        kind = int(r.num(toks[1])) if len(toks) > 1 else 0
        r.aperture = ("obna" if kind == 0 else "cone", r.num(toks[0]), r.line)
    elif key == "FLOA":
        r.aperture = ("float", 0.0, r.line)
    else:
        return False
    return True


def _surface_key(r: _Reader, cur: _Surf, key: str, toks: list[str], rest: str) -> bool:
    """Apply one surface-level key; False when it is not one."""
    if key == "TYPE":
        t = toks[0].upper() if toks else "STANDARD"
        if t in _TYPES_REFUSED:
            raise r.fail(f"{_TYPES_REFUSED[t]} (TYPE {t}) is not supported", cur)
        if t not in ("STANDARD", "EVENASPH", "ODDASPHE", "QED_TYPE", "QTYPE", "PARAXIAL", "COORDBRK", "TOROIDAL",
                     "BICONICX"):
            raise r.fail(f"surface type {t} is not supported", cur)
        cur.type, cur.type_line = t, r.line
    elif key == "CURV":
        cur.curv = r.num(toks[0], cur)
    elif key == "DISZ":
        cur.disz = r.num(toks[0], cur)
    elif key == "GLAS":
        if toks and toks[0].upper() == "MIRROR":
            cur.mirror = True  # the medium after a mirror is the one before it
        else:
            cur.glas, cur.glas_line = toks, r.line
    elif key == "CONI":
        cur.coni = r.num(toks[0], cur)
    elif key == "PARM":
        cur.parm[int(toks[0])] = r.num(toks[1], cur)
    elif key == "XDAT":
        cur.xdat[int(toks[0])] = r.num(toks[1], cur)
    elif key == "DIAM":
        cur.diam = r.num(toks[0], cur)
        cur.diam_fixed = len(toks) > 1 and toks[1] == "1"
    elif _surface_aperture_key(r, cur, key, toks, rest):
        pass
    elif key == "STOP":
        cur.stop = True
    elif key == "COMM":
        cur.comment = rest.strip('"')
    elif key == "GRIN":
        raise r.fail("gradient index (GRIN) is not supported", cur)
    else:
        return False
    return True


def _surface_aperture_key(r: _Reader, cur: _Surf, key: str, toks: list[str], rest: str) -> bool:
    """Surface apertures, tilts and decentres; False for any other key."""
    if key in ("CLAP", "FLAP"):
        lo, hi = r.num(toks[0], cur), r.num(toks[1], cur)
        if not 0 <= lo < hi:
            raise r.fail(f"an aperture ({key} {rest}) needs 0 <= inner < outer radius", cur)
        cur.clip, cur.inner = hi, lo
    elif key == "OBSC":
        lo, hi = r.num(toks[0], cur), r.num(toks[1], cur)
        if not 0 <= lo < hi:
            raise r.fail(f"an obscuration (OBSC {rest}) needs 0 <= inner < outer radius", cur)
        cur.obsc = (lo, hi)
    elif key == "OBDC":
        cur.obdc = (r.num(toks[0], cur), r.num(toks[1], cur) if len(toks) > 1 else 0.0)
    elif key in ("SQAP", "SQOB"):
        hw, hh = r.num(toks[0], cur), r.num(toks[1], cur)
        if not (hw > 0 and hh > 0):
            raise r.fail(f"a rectangular aperture ({key} {rest}) needs half widths > 0", cur)
        cur.rect = (hw, hh, key == "SQOB")
    elif key == "SCBD":
        cur.tilt_before = _surface_tilt(r, cur, toks, rest)
    elif key in _APERTURE_REFUSED:
        raise r.fail(f"{_APERTURE_REFUSED[key]} ({key}) is not supported", cur)
    elif key in _TILTS:
        vals = toks[1:] if key in ("SCBD", "SCAD") else toks
        if any(_is_nonzero(t) for t in vals):
            raise r.fail(f"a tilt or decentre ({key} {rest}) is not supported", cur)
    else:
        return False
    return True


def _surface_tilt(r: _Reader, cur: _Surf, toks: list[str], rest: str) -> Frame | None:
    """The frame of a surface tilt/decentre before the surface (``SCBD``), or None if it is zero.

    Read as ``SCBD m o n dx dy tx ty tz``: the last five numbers the decentres x, y and the tilts
    about x, y, z, applied before the surface as a coordinate break would (OpticStudio manual,
    "Tilt/Decenter"). The format of the first three numbers (the order flag among them) is not
    documented publicly, so only a tilt/decentre whose result does not depend on the order is read
    (a decentre alone, or a tilt about one axis alone); any other is refused. The reading of the
    last five comes from the one public file with the line (an off-axis parabola whose image
    plane is tilted 90 degrees about x to face the reflected beam; tests/data/README.md).
    """
    vals = [r.num(t, cur) for t in toks]
    if len(vals) < 8:
        raise r.fail(f"malformed SCBD line 'SCBD {rest}': 8 numbers expected", cur)
    dx, dy, tx, ty, tz = vals[3:8]
    tilts = [t for t in (tx, ty, tz) if t != 0]
    if not (dx or dy or tilts):
        return None
    if len(tilts) > 1 or (tilts and (dx or dy)):
        raise r.fail(
            f"a surface tilt/decentre (SCBD {rest}) whose result depends on its order flag (a decentre with a "
            "tilt, or tilts about several axes) is not supported: write it as a coordinate break", cur)
    return Frame(dx * r.unit, dy * r.unit, tx, ty, tz)


def _is_nonzero(tok: str) -> bool:
    try:
        return float(tok) != 0.0
    except ValueError:
        return False


def _material(
    r: _Reader, s: _Surf, gcat: list[str] | None, subs: dict[str, Any], unknown: str, by_number: dict[int, _Surf]
) -> Any:
    """The medium after surface ``s`` (a catalog name, a model glass or a number)."""
    g = s.glas
    if not g:
        return "air"
    name = g[0]
    solve = g[1] if len(g) > 1 else "0"
    if solve == "2" and len(g) > 2:  # a pickup of another surface's glass
        src = by_number.get(int(r.num(g[2], s)))
        if src is None or src is s:
            raise r.fail(f"GLAS pickup from surface {g[2]}, which does not exist", s, s.glas_line)
        return _material(r, src, gcat, subs, unknown, by_number)
    nd = r.num(g[3], s) if len(g) > 3 else 0.0
    vd = r.num(g[4], s) if len(g) > 4 else 0.0
    # the model glass: GLAS name 1 0 n_d V_d dP_gF ... (V_d = 0: a constant index)
    model: Any = float(nd)
    if vd > 0:
        dpgf = float(r.num(g[5], s)) if len(g) > 5 else 0.0
        two_term = math.isfinite(vd) and abs(dpgf - (CAUCHY_PGF - float(normal_line_pgf(vd)))) < 1e-12
        # what to_zemax writes for a two-term (n_d, V_d) glass reads back as that glass
        model = (float(nd), float(vd)) if two_term or math.isinf(vd) else (float(nd), float(vd), dpgf)
    if name.upper() in ("AIR", ""):
        return "air"
    if name.upper() == "___BLANK" or solve == "1":
        if nd <= 0:
            raise r.fail(f"model glass GLAS {' '.join(g)} gives no n_d", s, s.glas_line)
        return model
    if name in subs or name.upper() in {k.upper() for k in subs}:
        return next(v for k, v in subs.items() if k.upper() == name.upper())
    try:
        glass, note = resolve_glass(name, gcat, surface=s.number)
    except ValueError as err:
        if unknown == "model" and nd > 0:
            r.log.add(
                f"{r.source}:{s.glas_line}: surface {s.number}: glass {name!r} is in no catalog; using the model glass "
                f"n_d={nd:g}, V_d={vd:g} of its GLAS line (unknown_glass='model')"
            )
            return model
        hint = "; or pass glass_substitutions={name: material} or unknown_glass='model'"
        raise LensFileError(f"{r.source}:{s.glas_line}: {err}{hint}") from None
    if note is not None:
        placeholder = (nd, vd) in ((1.5, 40.0), (0.0, 0.0)) or nd <= 0
        if not placeholder and abs(glass.nd - nd) > 5e-4:
            # the file carries the molded glass's own n_d/V_d, far from the base glass: trust the file
            r.log.add(
                f"{r.source}:{s.glas_line}: surface {s.number}: {note}, but its n_d {glass.nd:g} differs by "
                f"{glass.nd - nd:+.5f} from the file's {nd:g}: using the GLAS line's model glass "
                f"n_d={nd:g}, V_d={vd:g} instead"
            )
            return model
        diff = (
            "the file gives no molded n_d"
            if placeholder
            else f"n_d differs by {glass.nd - nd:+.5f} from the file's {nd:g}"
        )
        r.log.add(f"{r.source}:{s.glas_line}: surface {s.number}: {note} ({diff})")
        return glass.qualified_name
    if nd > 0 and (nd, vd) != (1.5, 40.0) and abs(glass.nd - nd) > 1e-3:
        # the file's own copy of the glass data disagrees with the catalog found: say which was used
        r.log.add(
            f"{r.source}:{s.glas_line}: surface {s.number}: glass {name!r} is {glass.qualified_name} with n_d "
            f"{glass.nd:g}, but the file's GLAS line says {nd:g}; the catalog's data are used"
        )
    return name if _catalog_name_resolves(name, gcat) else glass.qualified_name


def _catalog_name_resolves(name: str, gcat: list[str] | None) -> bool:
    try:
        find_glass(name, gcat)
        return True
    except ValueError:
        return False


def _aspheric(r: _Reader, s: _Surf, k: float) -> tuple[tuple[float, ...], float | None, tuple[float, ...]]:
    """(A4, A6, ... in mm, the ideal lens's focal length or None, odd terms B3, B5, ...) of a surface type."""
    t = s.type
    if t == "EVENASPH":
        if s.parm.get(1, 0.0) != 0:
            raise r.fail(
                f"an EVENASPH r^2 term (PARM 1 = {s.parm[1]:g}) is not supported (it moves the paraxial "
                "curvature to c + 2 PARM 1, which the paraxial, Seidel and real-ray code do not model yet)",
                s,
                s.type_line,
            )
        top = max([i for i, v in s.parm.items() if v != 0 and i >= 2] or [1])
        return tuple(s.parm.get(i, 0.0) * k ** (1 - 2 * i) for i in range(2, top + 1)), None, ()
    if t == "ODDASPHE":
        bad = sorted(i for i, v in s.parm.items() if v != 0 and i < 3)
        if bad:
            raise r.fail(
                f"an ODDASPHE r^{bad[0]} term (PARM {bad[0]} = {s.parm[bad[0]]:g}) is not supported "
                "(r^1 is a cone at the vertex, where the sag is not smooth and no paraxial data exist; "
                "r^2 moves the paraxial curvature; terms from r^3 on are supported)",
                s,
                s.type_line,
            )
        top = max([i for i, v in s.parm.items() if v != 0] or [2])
        top_even = max([i for i, v in s.parm.items() if v != 0 and i % 2 == 0] or [2])
        even = tuple(s.parm.get(i, 0.0) * k ** (1 - i) for i in range(4, top_even + 1, 2))
        odd = tuple(s.parm.get(i, 0.0) * k ** (1 - i) for i in range(3, top + 1, 2))
        return even, None, odd
    if t in ("QED_TYPE", "QTYPE"):
        a = [s.xdat.get(4 + m, 0.0) for m in range(int(s.xdat.get(2, 0)))]
        if not any(a):
            return (), None, ()
        if int(s.xdat.get(1, 0)) != 1:
            return (), None, ()  # Q-bfs: a ForbesQbfs shape (_placed)
        return qcon_to_even_asphere(a, s.xdat.get(3, 1.0) * k), None, ()
    if t == "PARAXIAL":
        f = s.parm.get(1, 0.0)
        if f == 0:
            raise r.fail("a PARAXIAL surface with focal length 0 (PARM 1)", s, s.type_line)
        return (), f * k, ()
    return (), None, ()


def _placed(r: _Reader, s: _Surf) -> dict[str, Any]:
    """A surface's coordinate break, mirror, toroid and aperture as Surface keywords (issue 19).

    ``COORDBRK``: ``PARM 1, 2`` decentre x, y, ``PARM 3, 4, 5`` tilts about x, y, z (degrees),
    ``PARM 6`` the order flag (:class:`svblur.lenses.frames.Frame`). ``TOROIDAL``: ``PARM 1``
    the radius of rotation (0: a cylinder), ``PARM 2 ...`` the y profile's y², y⁴, ... terms.
    ``CLAP``/``FLAP`` with an inner radius, ``OBSC`` and ``OBDC``: an :class:`Aperture`.
    """
    k = r.unit
    kw: dict[str, Any] = {}
    if s.type == "COORDBRK":
        if s.stop:
            raise r.fail("a coordinate break cannot be the stop", s, s.type_line)
        pm = s.parm
        kw["frame_before"] = Frame(pm.get(1, 0.0) * k, pm.get(2, 0.0) * k, pm.get(3, 0.0), pm.get(4, 0.0),
                                   pm.get(5, 0.0), 1 if pm.get(6, 0.0) != 0 else 0)
        kw["coordinate_break"] = True
    if s.type in ("QED_TYPE", "QTYPE") and int(s.xdat.get(1, 0)) != 1:
        a = [s.xdat.get(4 + m, 0.0) * k for m in range(int(s.xdat.get(2, 0)))]
        if any(a):
            rn = s.xdat.get(3, 0.0)
            if not rn > 0:
                raise r.fail(f"a Forbes Q-bfs asphere (TYPE {s.type}) needs a normalisation radius XDAT 3 > 0, got "
                             f"{rn:g}", s, s.type_line)
            kw["shape"] = ForbesQbfs(norm_radius=rn * k, coefficients=tuple(a))
    if s.type == "BICONICX":
        extra = sorted(i for i, v in s.parm.items() if v != 0 and i > 2) + sorted(i for i, v in s.xdat.items() if v)
        if extra:
            raise r.fail(f"a biconic's polynomial or extra-data terms (TYPE BICONICX, PARM/XDAT {extra[0]}) are not "
                         "supported (its radius and conic in x, PARM 1 and 2, are)", s, s.type_line)
        rx = s.parm.get(1, 0.0)
        kw["shape"] = Biconic(radius_x=math.inf if rx == 0 else rx * k, conic_x=s.parm.get(2, 0.0))
    if s.type == "TOROIDAL":
        top = max([i for i, v in s.parm.items() if v != 0 and i >= 2] or [1])
        coef = tuple(s.parm.get(i, 0.0) * k ** (1 - 2 * (i - 1)) for i in range(2, top + 1))
        rot = s.parm.get(1, 0.0)
        kw["shape"] = Toroid(radius_x=math.inf if rot == 0 else rot * k, coefficients=coef)
    if s.tilt_before is not None:
        if s.type == "COORDBRK":
            raise r.fail("a coordinate break cannot carry a surface tilt/decentre (SCBD)", s)
        kw["frame_before"] = s.tilt_before
    if s.mirror:
        kw["mirror"] = True
    dx, dy = s.obdc
    if s.rect is not None:
        if s.obsc is not None or s.inner > 0:
            raise r.fail("a rectangular aperture (SQAP/SQOB) together with an obscuration or annulus", s)
        hw, hh, blocks = s.rect
        kw["aperture"] = Aperture(shape="rectangular", half_width=hw * k, half_height=hh * k, decenter_x=dx * k,
                                  decenter_y=dy * k, obscuration=blocks)
        return kw
    if s.obsc is not None:
        kw["aperture"] = Aperture(radius=s.obsc[1] * k, inner_radius=s.obsc[0] * k, decenter_x=dx * k,
                                  decenter_y=dy * k, obscuration=True)
    elif s.inner > 0 or (s.clip is not None and (dx, dy) != (0.0, 0.0)):
        if s.clip is None:
            raise r.fail("an aperture decentre (OBDC) without an aperture", s)
        kw["aperture"] = Aperture(radius=s.clip * k, inner_radius=s.inner * k, decenter_x=dx * k, decenter_y=dy * k)
    return kw


def _surface(r: _Reader, s: _Surf, material: Any) -> Surface:
    """One lens-file surface (lengths scaled by the unit factor)."""
    k = r.unit
    asp, focal, odd = _aspheric(r, s, k)
    placed = _placed(r, s)
    if placed.get("coordinate_break"):
        return Surface(thickness=s.disz * k, material=material, comment=s.comment, **placed)
    ap = placed.get("aperture")
    if ap is not None and ((ap.decenter_x, ap.decenter_y) != (0.0, 0.0) or (ap.shape == "rectangular"
                                                                           and not ap.obscuration)):
        clip = None  # the decentred or rectangular aperture clips, not a centred semi-diameter (nor DIAM)
    else:
        clip = s.clip if s.clip is not None else (s.diam if s.diam_fixed else None)
    if clip is not None and clip <= 0:
        clip = None  # DIAM 0 / CLAP 0 0: a dummy surface with no aperture
    return Surface(
        radius=math.inf if s.curv == 0 or focal is not None else 1.0 / (s.curv / k),
        thickness=s.disz * k,
        material=material,
        semi_diameter=None if clip is None else clip * k,
        conic=s.coni if focal is None else 0.0,
        aspheric=asp,
        stop=s.stop,
        drawn_semi_diameter=None if s.diam is None or not math.isfinite(s.diam) else s.diam * k,
        comment=s.comment,
        focal_length=focal,
        **placed,
        odd_aspheric=odd,
    )


def _wavelengths(r: _Reader) -> tuple[list[float], list[float], int]:
    """(wavelengths in mm, weights, index of the primary); only the slots in use."""
    if r.waves:
        nums = sorted(r.waves)
        if r.nwaves is not None and 0 < r.nwaves < len(nums):
            # FTYP's count is the number in use: OpticStudio keeps all 24 slots, the unused ones
            # filled with 0.55 µm or left with an earlier design's values (ASL5040-UV.zmx: 0.527, 0.532)
            nums = [i for i in nums if i <= r.nwaves]
        if not nums or any(r.waves[i][0] <= 0 for i in nums):
            raise LensFileError(
                f"{r.source}: no usable wavelength: WAVM slots {sorted(r.waves)}, FTYP count {r.nwaves}"
            )
        wl = [r.waves[i][0] * 1e-3 for i in nums]
        wt = [r.waves[i][1] for i in nums]
        return wl, wt, nums.index(r.pwav) if r.pwav in nums else 0
    if r.wavl:
        n = r.nwaves if r.nwaves else len(r.wavl)
        wl = [w * 1e-3 for w in r.wavl[:n]]
        wt = (r.wwgt or [1.0] * len(wl))[: len(wl)]
        return wl, wt, min(max(r.pwav - 1, 0), len(wl) - 1)
    return [0.55e-3], [1.0], 0


_VIGNETTING_KEYS = ("VDXN", "VDYN", "VCXN", "VCYN", "VANN")


def _max_field(r: _Reader) -> tuple[float, tuple[FieldPoint, ...] | None]:
    """The largest radial field and, when the file has vignetting factors, every field with them."""
    xf, yf = r.fields.get("XFL", []), r.fields.get("YFL", [])
    n_f = r.nfields or max(len(yf), len(xf), 1)
    xf = (xf + [0.0] * n_f)[:n_f]
    yf = (yf + [0.0] * n_f)[:n_f]
    fmax = max([math.hypot(x, y) for x, y in zip(xf, yf, strict=True)] + [0.0])
    vig = [(key, v) for key in _VIGNETTING_KEYS for v in r.fields.get(key, [])[:n_f] if v != 0]
    if not vig:
        return fmax, None
    r.log.add(
        f"{r.source}: vignetting factors ({', '.join(sorted({key for key, _ in vig}))}) are stored in "
        "Prescription.field_points; real-ray kernels restrict each field's pupil to them "
        "(svblur.lenses.vignetting.apply_vignetting; the surfaces' apertures clip rays as well)"
    )
    cols = [(r.fields.get(key, []) + [0.0] * n_f)[:n_f] for key in _VIGNETTING_KEYS]
    scale = 1.0 / fmax if fmax > 0 else 0.0
    points = tuple(
        FieldPoint(xf[i] * scale, yf[i] * scale, *(c[i] for c in cols)) for i in range(n_f)
    )
    return fmax, points


def _field(r: _Reader, ftyp: int, fmax: float) -> dict[str, float]:
    """The maximum field as a Prescription keyword (object heights are resolved later)."""
    if fmax > 0 and ftyp == 0:
        if fmax >= 90.0:  # a fisheye's full field: tan θ, the paraxial chief ray's slope, is infinite
            raise LensFileError(
                f"{r.source}:{r.field_line}: a field angle of {fmax:g}° (XFLN/YFLN) is not supported: svblur's field "
                "is the paraxial chief ray's slope tan θ, which needs |θ| < 90°"
            )
        return {"field_angle": fmax}
    if fmax > 0 and ftyp in (2, 3):  # FTYP 3: the real image height, resolved by _real_image_height
        return {"field_height": fmax * r.unit}
    if fmax > 0 and ftyp != 1:
        raise LensFileError(
            f"{r.source}: field type FTYP {ftyp} is not supported (0 angle, 1 object height, 2/3 image height)"
        )
    return {}


def _build(r: _Reader, catalogs: list[str] | None, subs: dict[str, Any], unknown: str) -> Prescription:
    surfs = r.surfs
    if len(surfs) < 3:
        raise LensFileError(
            f"{r.source}: a lens file needs an object, a surface and an image surface; found {len(surfs)} SURF"
        )
    k = r.unit
    gcat = catalogs or r.gcat
    by_number = {s.number: s for s in surfs}
    obj, body, img = surfs[0], surfs[1:-1], surfs[-1]
    if img.stop:
        raise r.fail("the image surface cannot be the stop", img, img.line)
    out = [_surface(r, s, _material(r, s, gcat, subs, unknown, by_number)) for s in body]
    if img.tilt_before is not None:  # a tilted or decentred image plane: a coordinate break before it
        out.append(Surface(thickness=0.0, material=out[-1].material, coordinate_break=True,
                           frame_before=img.tilt_before))
    if not any(s.stop for s in out):
        first = next(i for i, s in enumerate(out) if not s.coordinate_break)
        out[first] = out[first].replace(stop=True)  # Zemax's default: the stop on surface 1
    wl, wt, prim_i = _wavelengths(r)
    kw: dict[str, Any] = dict(
        object_distance=obj.disz * k,
        wavelength=wl[prim_i],
        wavelengths=wl,
        wavelength_weights=wt,
        catalogs=gcat,
        ray_aiming=r.aiming,
        name=r.name,
        object_material=_material(r, obj, gcat, subs, unknown, by_number),
    )
    ftyp, (fmax, points) = r.ftyp, _max_field(r)
    kw.update(_field(r, ftyp, fmax))
    if points is not None:
        kw["field_points"] = points
    kind, value, ap_line = r.aperture or ("float", 0.0, 0)
    if kind == "epd":
        kw["entrance_pupil_diameter"] = value * k
    elif kind == "fnum":
        kw["f_number"] = value
    elif kind == "float":
        i = [s.stop for s in out].index(True)
        if out[i].semi_diameter is None and out[i].drawn_semi_diameter:
            out[i] = out[i].replace(semi_diameter=out[i].drawn_semi_diameter)
    if kind == "float" and out[[s.stop for s in out].index(True)].semi_diameter is None:
        i = [s.stop for s in out].index(True)
        raise LensFileError(
            f"{r.source}:{ap_line}: float by stop size (FLOA), but the stop (surface {body[i].number}) has no "
            "semi-diameter (DIAM): no aperture"
        )
    if r.telecentric:
        r.log.add(
            f"{r.source}: telecentric object space (FTYP) is not imposed: the pupils are those of the file's stop"
        )
    if kind in ("epd", "fnum", "float") and not (ftyp == 1 and fmax > 0):
        return _real_image_height(r, _prescription(r, out, kw), ftyp)
    # apertures and fields that need the paraxial data of a provisional lens
    if not all(s.rotationally_symmetric for s in out):
        if kind in ("epd", "fnum", "float") and math.isfinite(obj.disz):  # an object height (FTYP 1)
            return _prescription(r, out, dict(kw, field_height=_general_magnification(r, out, kw) * fmax * k))
        raise LensFileError(
            f"{r.source}:{ap_line}: this aperture type (object NA, cone angle, working F/#) of a non-symmetric "
            "system (mirrors, coordinate breaks, toroids) is not supported yet; ENPD, FNUM or FLOA are"
        )
    kw.update(_conjugate_aperture_and_field(r, out, kw, (kind, value, ap_line), ftyp, fmax, obj.disz * k))
    return _real_image_height(r, _prescription(r, out, kw), ftyp)


def _conjugate_aperture_and_field(
    r: _Reader, out: list[Surface], kw: dict[str, Any], aperture: tuple[str, float, int], ftyp: int, fmax: float,
    object_distance: float,
) -> dict[str, float]:
    """The EPD of an object-space NA, cone angle or working F/#, and the ideal image height of an
    object height, from the paraxial data of a provisional lens (EPD 1) of a symmetric system."""
    kind, value, ap_line = aperture
    k = r.unit
    probe = {key: v for key, v in kw.items() if key not in ("entrance_pupil_diameter", "f_number")}
    px = _prescription(r, out, dict(probe, entrance_pupil_diameter=1.0), quiet=True).paraxial()
    finite = math.isfinite(object_distance)
    got: dict[str, float] = {}
    if kind in ("obna", "cone"):
        if not finite:
            raise LensFileError(
                f"{r.source}:{ap_line}: an object-space NA or cone angle needs a finite object distance"
            )
        n0 = float(px.index[..., 0])
        if kind == "obna" and not 0 < value < n0:
            raise LensFileError(f"{r.source}:{ap_line}: object-space NA {value:g} must lie in (0, n0 = {n0:g})")
        # Zemax: NA = n0 sin(theta) of the marginal ray, whose paraxial slope is tan(theta)
        slope = math.tan(math.asin(value / n0)) if kind == "obna" else math.tan(math.radians(value))
        # the marginal ray's height on the entrance-pupil plane; a virtual pupil in front of the object
        # (z_EP < -object distance, as in microscope objectives traced from the specimen) gives a negative
        # height for the same cone: the pupil's diameter is its size
        got["entrance_pupil_diameter"] = abs(2.0 * slope * (float(px.entrance_pupil.z) + object_distance))
    elif kind == "wfno":
        got["entrance_pupil_diameter"] = float(px.working_f_number) / value  # W ∝ 1/EPD at fixed conjugates
    if ftyp == 1 and fmax > 0:
        if not finite:
            raise LensFileError(f"{r.source}: FTYP 1 (object height) needs a finite object distance")
        got["field_height"] = abs(float(px.magnification)) * fmax * k
    return got


def _general_magnification(r: _Reader, surfaces: list[Surface], kw: dict[str, Any]) -> float:
    """|m| of a non-symmetric system at its object plane, along its real axis (the y section).

    The first-order transfer matrix from the object plane to the sensor, in reduced slopes
    ``(y, n u)``, has determinant 1, so moving to where ``B = 0`` (the Gaussian image plane) leaves
    ``A - B C / D = 1 / D``: the magnification is ``1 / D`` (equal to ``paraxial().magnification`` of
    symmetric lenses to 1e-15). An object height ``h`` then has the ideal image height ``|m| h``.
    """
    from .general_trace import first_order  # the general tracer imports this family's prescription

    probe = {key: v for key, v in kw.items() if key not in ("field_height", "field_angle")}
    d = float(first_order(_prescription(r, surfaces, probe, quiet=True)).matrix[3, 3])
    return abs(1.0 / d)


def _real_image_height(r: _Reader, p: Prescription, ftyp: int) -> Prescription:
    """``FTYP 3``: the field whose real chief ray meets the image surface at the file's height.

    OpticStudio's real image height is where the traced chief ray (aimed as the file's ``RAIM``
    says) lands on the image surface; svblur's ``field_height`` is the paraxial image height on the
    Gaussian image plane. The two differ by the lens's distortion (1.7 % in LensLibrary's 4037934a),
    so the paraxial height is solved for (:func:`paraxial_height_of_real_image_height`).
    Non-symmetric systems keep the file's number as the paraxial height, with a warning.
    """
    if ftyp != 3 or p.field_height is None:
        return p
    if not p.rotationally_symmetric:
        r.log.add(f"{r.source}: FTYP 3 (real image height) of a non-symmetric system is read as the paraxial "
                  "image height")
        return p
    aiming = "paraxial" if p.ray_aiming == "off" else "real"
    return p.replace(field_height=paraxial_height_of_real_image_height(p, float(p.field_height), aiming, r.source))


def paraxial_height_of_real_image_height(p: Prescription, target: float, aiming: str, source: str) -> float:
    """The paraxial image height whose real chief ray meets the image surface at ``target``.

    Secant steps on one traced chief ray (``aiming``: ``"real"``, through the stop's centre, or
    ``"paraxial"``, toward the paraxial entrance pupil's), to 1e-12 relative; shared by the Zemax
    (``FTYP 3``) and CODE V (``XRI``/``YRI``) readers. A lost ray or no convergence is a
    :class:`LensFileError` naming ``source``.
    """
    y_prev, h_prev = target, _real_chief_height(p, target, aiming)
    y = target * target / h_prev if h_prev else target
    h = h_prev
    for _ in range(30):
        h = _real_chief_height(p, y, aiming)
        if not math.isfinite(h):
            raise LensFileError(f"{source}: no real chief ray reaches the image surface near the real image height "
                                f"{target:g} mm of the file's largest field")
        if abs(h - target) <= 1e-12 * abs(target):
            return y
        if h == h_prev:  # the secant has no slope left: converged to float precision, or the map is flat here
            if abs(h - target) <= 1e-9 * abs(target):
                return y
            break
        y_prev, y, h_prev = y, y + (target - h) * (y - y_prev) / (h - h_prev), h
    raise LensFileError(f"{source}: the real image height {target:g} mm was not reached (the closest real chief ray "
                        f"lands at {h:g} mm)")


def _real_chief_height(p: Prescription, y: float, aiming: str | None = None) -> float:
    """Height on the image surface of the real chief ray of paraxial image height ``y`` (NaN if lost);
    ``aiming`` ``"real"`` or ``"paraxial"``, by default as the prescription's ``ray_aiming``."""
    import torch

    from .raytrace import trace_rays  # the tracer imports this family's prescription

    # OpticStudio's paraxial and real ray aiming both trace the chief ray to the stop's centre (paraxial
    # aiming only scales the pupil by the paraxial stop size); with aiming off it heads for the paraxial pupil's
    aiming = aiming or ("paraxial" if p.ray_aiming == "off" else "real")
    zero = torch.zeros(1, dtype=torch.float64)
    tr = trace_rays(p, 0.0, y, ray_aiming=aiming, plane="focused",
                    pupil=(zero, zero), wavelengths=[p.wavelength], clip=False, reference_sphere=False)
    return float(tr.chief_y.reshape(-1)[0]) if bool(tr.chief_valid.all()) else math.nan


def _prescription(r: _Reader, surfaces: list[Surface], kw: dict[str, Any], *, quiet: bool = False) -> Prescription:
    """Build the prescription; its glass-range warnings join the log (once each, at the caller)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p = Prescription(surfaces, **kw)
    if not quiet:
        for w in caught:
            r.log.add(f"{r.source}: {w.message}", w.category)
    return p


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
    lines = _header_lines(p)
    lines += ["SURF 0", "  TYPE STANDARD", "  CURV 0.0", f"  DISZ {_num(p.object_distance)}"]
    lines += _glas_lines(p.object_material, 0)
    # frames become coordinate breaks around their surface (Zemax's own reading of a surface
    # tilt/decentre); a break sits in, and carries, the medium the light is in there
    number, medium = 0, p.object_material
    for i, s in enumerate(p.surfaces):
        thickness = float(t.thickness[..., i])
        if s.coordinate_break:
            number += 1
            lines += _break_lines(number, s.frame_before, thickness, s.comment, medium)
            continue
        if s.frame_before is not None and not s.frame_before.is_identity:
            number += 1
            lines += _break_lines(number, s.frame_before, 0.0, "", medium)
        after = s.frame_before.inverse() if s.frame_after == "reverse" and s.frame_before is not None else s.frame_after
        after = None if isinstance(after, str) or (after is not None and after.is_identity) else after
        number += 1
        lines += _surface_lines(number, s, 0.0 if after is not None else thickness)
        medium = medium if s.mirror else s.material
        if after is not None:
            number += 1
            lines += _break_lines(number, after, thickness, "", medium)
    lines += [f"SURF {number + 1}", "  TYPE STANDARD", "  CURV 0.0", "  DISZ 0"]
    return "\r\n".join(lines) + "\r\n"


def _break_lines(number: int, frame: Any, thickness: float, comment: str, medium: Any) -> list[str]:
    """A ``COORDBRK`` surface of this frame (identity when None), thickness and medium."""
    f = frame if frame is not None else Frame()
    out = [f"SURF {number}", "  TYPE COORDBRK"]
    if comment:
        out.append(f'  COMM "{comment}"')
    vals = (f.decenter_x, f.decenter_y, f.tilt_x, f.tilt_y, f.tilt_z, float(f.order))
    out += [f"  PARM {j} {_num(v)}" for j, v in enumerate(vals, 1)]
    return out + [f"  DISZ {_num(thickness)}"] + _glas_lines(medium, number)


def _surface_lines(number: int, s: Surface, thickness: float) -> list[str]:
    """One optical surface: its type, shape, glass (or mirror), aperture."""
    asp = s.aspheric
    if isinstance(asp, Tensor):
        asp = tuple(float(a) for a in asp.reshape(-1))
    has_asp = any(float(a) != 0 for a in asp)
    shape = s.shape
    lines = [f"SURF {number}"]
    if s.stop:
        lines.append("  STOP")
    if s.comment:
        lines.append(f'  COMM "{s.comment}"')
    if shape is not None and (has_asp or s.odd_aspheric):
        raise ValueError(f"surface {number}: a {type(shape).__name__} with aspheric terms has no Zemax surface "
                         "type here")
    kind = (
        "PARAXIAL"
        if s.focal_length is not None
        else {Toroid: "TOROIDAL", Biconic: "BICONICX", ForbesQbfs: "QTYPE"}[type(shape)]
        if shape is not None
        else "ODDASPHE"
        if s.odd_aspheric
        else "EVENASPH"
        if has_asp
        else "STANDARD"
    )
    lines.append(f"  TYPE {kind}")
    curv = 0.0 if math.isinf(float(s.radius)) else 1.0 / float(s.radius)
    lines.append(f'  CURV {_num(curv)} 0 0 0 0 ""')
    if s.focal_length is not None:
        lines += [f"  PARM 1 {_num(s.focal_length)}", "  PARM 2 0"]
    if isinstance(shape, (Toroid, Biconic)):
        rx = 0.0 if math.isinf(shape.radius_x) else shape.radius_x
        parms = (rx, *shape.coefficients) if isinstance(shape, Toroid) else (rx, shape.conic_x)
        lines += [f"  PARM {j} {_num(v)}" for j, v in enumerate(parms, 1)]
    elif isinstance(shape, ForbesQbfs):
        xdat = (0.0, float(len(shape.coefficients)), shape.norm_radius, *shape.coefficients)
        lines += [f"  XDAT {j} {_num(v)}" for j, v in enumerate(xdat, 1)]
    elif kind == "ODDASPHE":
        terms = {2 * j + 4: a for j, a in enumerate(asp)} | {2 * j + 3: b for j, b in enumerate(s.odd_aspheric)}
        for j in range(1, max(terms) + 1):
            lines.append(f"  PARM {j} {_num(terms.get(j, 0.0))}")
    elif has_asp:
        lines.append("  PARM 1 0")
        for j, a in enumerate(asp):
            lines.append(f"  PARM {j + 2} {_num(a)}")
    lines.append(f"  DISZ {_num(thickness)}")
    lines += ["  GLAS MIRROR 0 0 0 0 0 0 0 0 0 0"] if s.mirror else _glas_lines(s.material, number)
    if float(s.conic) != 0:
        lines.append(f"  CONI {_num(s.conic)}")
    if s.drawn_semi_diameter is not None:
        lines.append(f'  DIAM {_num(s.drawn_semi_diameter)} 0 0 0 1 ""')
    return lines + _aperture_lines(number, s)


def _aperture_lines(number: int, s: Surface) -> list[str]:
    """``CLAP``/``OBSC``/``SQAP``/``SQOB`` with ``OBDC``: one aperture per surface, as Zemax has it."""
    ap, sd = s.aperture, s.semi_diameter
    if ap is None:
        return [] if sd is None else [f"  CLAP 0 {_num(sd)} 0"]
    if sd is not None and not (ap.shape == "circular" and not ap.obscuration and float(sd) == ap.radius):
        raise ValueError(f"surface {number}: a semi-diameter and an {'obscuration' if ap.obscuration else 'aperture'} "
                         "on one surface have no single Zemax aperture")
    if ap.shape == "rectangular":
        out = [f"  {'SQOB' if ap.obscuration else 'SQAP'} {_num(ap.half_width)} {_num(ap.half_height)} 0"]
    else:
        out = [f"  {'OBSC' if ap.obscuration else 'CLAP'} {_num(ap.inner_radius)} {_num(ap.radius)} 0"]
    if (ap.decenter_x, ap.decenter_y) != (0.0, 0.0):
        out.append(f"  OBDC {_num(ap.decenter_x)} {_num(ap.decenter_y)}")
    return out




def _header_lines(p: Prescription) -> list[str]:
    """The system lines of a written file: name, aperture, catalogs, ray aiming, field, wavelengths."""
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
    n_w = len(p.wavelengths)
    fmax = p.field_angle if p.field_angle is not None else p.field_height
    if p.field_points and fmax is not None:
        pts = p.field_points
        lines.append(f"FTYP {0 if p.field_angle is not None else 2} 0 {len(pts)} {n_w} 0 0 0")
        lines.append("XFLN " + " ".join(_num(fp.hx * float(fmax)) for fp in pts))
        lines.append("YFLN " + " ".join(_num(fp.hy * float(fmax)) for fp in pts))
        for key, col in zip(_VIGNETTING_KEYS, list(zip(*pts, strict=True))[2:], strict=True):
            lines.append(f"{key} " + " ".join(_num(v) for v in col))
    elif p.field_angle is not None:
        lines += [f"FTYP 0 0 2 {n_w} 0 0 0", "XFLN 0 0", f"YFLN 0 {_num(p.field_angle)}"]
    elif p.field_height is not None:
        lines += [f"FTYP 2 0 2 {n_w} 0 0 0", "XFLN 0 0", f"YFLN 0 {_num(p.field_height)}"]
    else:
        lines += [f"FTYP 0 0 1 {n_w} 0 0 0", "XFLN 0", "YFLN 0"]
    for i, (w, wt) in enumerate(zip(p.wavelengths, p.wavelength_weights, strict=True), 1):
        lines.append(f"WAVM {i} {_num(w * 1e3)} {_num(wt)}")
    lines.append("PWAV 1")
    return lines


def _glas_lines(m: Any, number: int) -> list[str]:
    if isinstance(m, MaterialStack) or isinstance(m, Tensor) and m.numel() != 1:
        raise ValueError(f"surface {number}: material {describe_material(m)} cannot be written to a lens file")
    if isinstance(m, str):
        if m.strip().lower() in ("air", "", "vacuum"):
            return []
        g = find_glass(m, surface=number)
        return [f"  GLAS {g.name} 0 0 {_num(g.nd)} {_num(g.vd)} 0 0 0 0 0 0"]
    if isinstance(m, tuple):
        # a two-term model glass is the three-term one whose P_g,F is the two-term law's own
        vd = float(m[1])
        dpgf = float(m[2]) if len(m) > 2 else CAUCHY_PGF - float(normal_line_pgf(vd)) if math.isfinite(vd) else 0.0
        return [f"  GLAS ___BLANK 1 0 {_num(m[0])} {_num(m[1])} {_num(dpgf)} 0 0 0 0 0"]
    n = float(refractive_index(m, 0.5875618e-3))
    return [f"  GLAS ___BLANK 1 0 {_num(n)} 0 0 0 0 0 0 0"]


def write_zemax(p: Prescription, path: str | os.PathLike[str], *, encoding: str = "utf-8") -> None:
    """Write ``p`` as a ``.zmx`` file; ``encoding="utf-16"`` writes UTF-16 with a BOM (what
    OpticStudio writes), the default UTF-8 without one. Lines end with CRLF."""
    check_instance("p", p, Prescription, "a svblur.Prescription (Prescription.from_file reads one)")
    if encoding.lower().replace("-", "") not in ("utf8", "utf16"):
        raise ValueError(f"encoding must be 'utf-8' or 'utf-16', got {encoding!r}")
    Path(path).write_bytes(zemax_text(p).encode("utf-16" if "16" in encoding else "utf-8"))
