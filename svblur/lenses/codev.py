"""CODE V ``.seq`` sequence files (the lens-entry commands): read, and write for round trips.

A ``.seq`` file is a list of commands separated by new lines or ``;``; ``&`` at a line's end
continues it, ``!`` starts a comment, case does not matter. Understood (CODE V's lens-entry
commands):

* system: ``LEN``, ``TITLE``/``TIT``, ``DIM`` (M mm, C cm, I inch), ``RDM`` (``RDM N``: the
  surface data are curvatures; default radii), ``EPD``, ``FNO`` (image-space F/# = efl/EPD),
  ``NAO`` (object-space NA = n₀ sin θ, as in Zemax), ``NA`` (image-space NA = n′ sin θ′: the
  paraxial marginal slope is tan θ′), ``WL`` (nm), ``REF`` (the primary, 1-based), ``WTW``,
  fields ``XAN``/``YAN`` (degrees), ``XOB``/``YOB`` (object heights), ``XIM``/``YIM``
  (paraxial image heights), ``XRI``/``YRI`` (real image heights: the paraxial height whose real chief
  ray lands there, solved by tracing it; a non-symmetric system's read as paraxial with a
  warning), vignetting ``VUX VUY VLX VLY`` (kept per field in ``Prescription.field_points`` as
  Zemax's factors: :func:`_field`), ``TEM``/``PRE``
  (other than 20 °C / 1 atm warn), a private glass catalog ``PRV`` ... ``END`` (``PWL``
  wavelengths and ``'NAME' n1 n2 ...``: the indices at the d, F and C lines, interpolated,
  make a model glass, with a warning);
* surfaces: ``SO`` (object: radius/curvature and distance), ``S`` (radius/curvature,
  thickness, glass), ``SI`` (image), ``STO``, ``CIR`` (a circular clear aperture that clips;
  ``CIR EDG`` is the drawn edge), ``ASP`` with ``K A B C D E F G H J`` (r⁴ ... r²² terms), ``CON``
  with ``K``, ``SPH``; glass names ``NAME_MAKER`` (``NBK7_SCHOTT``), a six-digit glass code
  ``nnn.vvv`` (n_d = 1.nnn, V_d = vv.v), ``n:v`` (n_d:V_d).

Ignored (no optical effect here): optimisation variables and solves whose results the file
stores (``CCY THC GLC CCK PIM PIK ...``, curvature solves ``CUY UMY -0.1``), labels (``SLB``, the colour
labels ``CLS``), ``INI``, ``DER``, ``GO``, ``CUF``.
Refused in one line (file and line, surface, feature): mirrors (``REFL``), decentres and tilts
(``XDE YDE ZDE ADE BDE CDE DAR BEN REV``), diffractive surfaces (``DIF``, ``HOE``), special
surfaces (``SPS``), obscurations and non-circular apertures (``CIR OBS``, ``REX``, ``REY``,
``ELX``), zoom/multi-position data (``ZOO``: position 1 is read, with a warning).
Unknown commands warn once.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

from ._messages import LensFileError, WarningLog, user_stacklevel
from .frames import Frame
from .glass import CAUCHY_PGF, Glass, describe_material, find_glass, glass_names, normal_line_pgf, resolve_glass
from .prescription import FieldPoint, Prescription, Surface
from .shapes import Aperture

__all__ = ["read_codev", "read_codev_text", "codev_text", "write_codev"]

_DIM = {"M": 1.0, "C": 10.0, "I": 25.4}
_IGNORED = frozenset(
    "LEN INI DER GO CUF CCY THC GLC CCK PIM PIK PUX PUY PUI PUB SLB AUT END NBR WTF TOL HTB RED RDY "
    "SPH THI DSC CVT LBL SCO SCC SDI MFR DIM_ CA EDG SAV RES CLS".split()
)
_REFUSED = {
    "DIF": "a diffractive surface (DIF)",
    "HOE": "a holographic surface (HOE)",
    "SPS": "a special surface (SPS)",
    "ELX": "an elliptical aperture (ELX)",
    "ELY": "an elliptical aperture (ELY)",
    "GRT": "a grating (GRT)",
    "XTO": "a toroid (XTO)",
    "YTO": "a toroid (YTO)",
    "ARO": "a rotated aperture (ARO)",
}
#: Decentre commands (CODE V's "surface decentres"): the values, then the kind (DAR, REV, BEN).
_DECENTRES = ("XDE", "YDE", "ZDE", "ADE", "BDE", "CDE")
_DECENTRE_KINDS = ("DAR", "REV", "BEN")
_ASPHERIC_LETTERS = "ABCDEFGHJ"  # r^4, r^6, ... r^20


class _Surf:
    def __init__(self, line: int, number: int) -> None:
        self.line = line
        self.number = number
        self.curv = 0.0
        self.thickness = 0.0
        self.glass: str | None = None
        self.glass_line = line
        self.stop = False
        self.conic = 0.0
        self.asp: dict[int, float] = {}
        self.clip: float | None = None
        self.edge: float | None = None
        self.mirror = False
        self.dec: dict[str, float] = {}  # XDE ... CDE
        self.dec_kind = ""  # "", DAR, REV or BEN
        self.dec_line = line
        self.rect: dict[str, float] = {}  # REX, REY half widths
        self.ap_offset: dict[str, float] = {}  # ADX, ADY
        self.obscuration: tuple[str, float] | None = None  # (OBS or HOL, radius)


def _commands(text: str) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of each command: ``&`` continuations joined, ``;`` split, ``!`` dropped."""
    out: list[tuple[int, list[str]]] = []
    pending = ""
    start = 0
    for no, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw).rstrip()
        if not pending:
            start = no
        if line.endswith("&"):
            pending += line[:-1] + " "
            continue
        line = pending + line
        pending = ""
        for part in line.split(";"):
            toks = _tokens(part)
            if toks:
                out.append((start, toks))
    return out


def _strip_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if ch in "'\"":
            quote = "" if quote == ch else (quote or ch)
        elif ch == "!" and not quote:
            return line[:i]
    return line


def _tokens(part: str) -> list[str]:
    toks: list[str] = []
    cur = ""
    quote = ""
    for ch in part:
        if quote:
            cur += ch
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
            cur += ch
        elif ch.isspace():
            if cur:
                toks.append(cur)
            cur = ""
        else:
            cur += ch
    if cur:
        toks.append(cur)
    return toks


def read_codev(path: str | os.PathLike[str], **kw: Any) -> Prescription:
    """Read a CODE V ``.seq`` file into a :class:`Prescription` (module docstring).

    ``**kw`` go to :func:`read_codev_text` (``catalogs=``, ``glass_substitutions=``,
    ``unknown_glass=``). Raises ``ValueError`` (one line: file and line, surface, feature).
    """
    from .zemax import decode_zemax  # the same text decoding (BOMs, UTF-16, Latin-1)

    return read_codev_text(decode_zemax(Path(path).read_bytes()), source=os.fspath(path), **kw)


class _Seq:
    def __init__(self, source: str) -> None:
        self.source = source
        self.log = WarningLog()
        self.unit = 1.0
        self.curvature_mode = False
        self.name = ""
        self.aperture: tuple[str, float] | None = None
        self.wl: list[float] = []
        self.ref = 1
        self.wtw: list[float] = []
        self.fields: dict[str, list[float]] = {}
        self.private: dict[str, tuple[float, float]] = {}
        self.private_refused: dict[str, str] = {}
        self.radius_mode_given = False
        self.curvatures_guessed = False  # no RDM, and the radius reading described no lens
        self.obj: _Surf | None = None
        self.surfs: list[_Surf] = []
        self.image: _Surf | None = None
        self.unknown: dict[str, int] = {}
        self.zoom_seen = False  # ZOO warns once
        self.line = 0

    def fail(self, what: str, s: _Surf | None = None) -> LensFileError:
        where = f"surface {s.number}: " if s is not None else ""
        return LensFileError(f"{self.source}:{self.line}: {where}{what}")

    def num(self, tok: str, s: _Surf | None = None) -> float:
        try:
            v = float(tok)
        except ValueError as err:
            raise self.fail(f"not a number: {tok!r}", s) from err
        if math.isnan(v):
            raise self.fail(f"not a number: {tok!r}", s)
        return v


def read_codev_text(
    text: str,
    *,
    catalogs: list[str] | None = None,
    glass_substitutions: dict[str, Any] | None = None,
    unknown_glass: str = "error",
    source: str = "<seq>",
) -> Prescription:
    """Parse the text of a ``.seq`` file (see :func:`read_codev`; the keywords as in
    :func:`svblur.lenses.zemax.read_zemax_text`).

    A file without an ``RDM`` command has its ``S`` numbers read as radii (CODE V's default). When
    that reading describes no lens (a radius smaller than the beam, or no first-order data) and the
    same numbers read as curvatures do (ray-optics writes its ``.seq`` files so), the file is read
    as curvatures with a warning that says so; otherwise the radius reading's one-line error stands.
    """
    if unknown_glass not in ("error", "model"):
        raise ValueError(f"unknown_glass must be 'error' or 'model', got {unknown_glass!r}")
    try:
        return _read_codev_text(text, catalogs, glass_substitutions, unknown_glass, source, curvatures=False)
    except LensFileError as err:
        if "no RDM command" not in str(err):
            raise
        try:
            return _read_codev_text(text, catalogs, glass_substitutions, unknown_glass, source, curvatures=True)
        except LensFileError:
            raise err from None


def _read_codev_text(
    text: str,
    catalogs: list[str] | None,
    glass_substitutions: dict[str, Any] | None,
    unknown_glass: str,
    source: str,
    *,
    curvatures: bool,
) -> Prescription:
    q = _Seq(source)
    if curvatures:  # the second reading of a file without RDM (read_codev_text)
        q.curvature_mode = q.radius_mode_given = q.curvatures_guessed = True
        q.log.add(
            f"{source}: the file has no RDM command and its S numbers read as radii (CODE V's default) describe "
            "no lens; read as curvatures (RDM N), as ray-optics writes its files: add 'RDM N' to say so"
        )
    cmds = _commands(text)
    i = 0
    cur: _Surf | None = None
    while i < len(cmds):
        q.line, toks = cmds[i]
        key, args = toks[0].upper(), toks[1:]
        i += 1
        try:
            if key == "PRV":
                i = _private_catalog(q, cmds, i)
            elif key in ("SO", "S", "SI"):
                cur = _surface_command(q, key, args)
            elif _system_command(q, key, args):
                pass
            elif cur is not None and _surface_option(q, cur, key, args):
                pass
            elif key in _REFUSED:
                raise q.fail(f"{_REFUSED[key]} is not supported", cur)
            elif key in ("CUX", "CUY") and args and not _is_number(args[0]):
                pass  # a curvature solve (CUY UMY -0.1): the file's S command holds the curvature it gave
            elif key not in _IGNORED:
                q.unknown.setdefault(key, q.line)
        except LensFileError:
            raise
        except (ValueError, IndexError, OverflowError) as err:  # too few or unreadable values
            why = "too few values" if isinstance(err, IndexError) else str(err)
            raise q.fail(f"malformed {key} command {' '.join(toks)!r}: {why}", cur) from None
    if q.unknown:
        q.log.add(
            f"{source}: commands not known to svblur, ignored: "
            + ", ".join(f"{k} (line {n})" for k, n in sorted(q.unknown.items(), key=lambda kv: kv[1]))
        )
    try:
        p = _build(q, catalogs, glass_substitutions or {}, unknown_glass)
    except LensFileError:
        raise
    except ValueError as err:  # a Prescription or paraxial error: name the file
        raise LensFileError(f"{source}: {err}{_radius_hint(q)}") from None
    q.log.emit()
    return p


def _radius_hint(q: _Seq) -> str:
    """What a file without ``RDM`` should be told when its lens makes no sense."""
    if q.radius_mode_given:
        return ""
    return (" (the file has no RDM command, so its S numbers were read as radii, CODE V's default; if they are "
            "curvatures, add 'RDM N')")


def _private_catalog(q: _Seq, cmds: list[tuple[int, list[str]]], i: int) -> int:
    """``PRV`` ... ``END``: a table of indices per glass; returns the index after ``END``."""
    pwl: list[float] = []
    while i < len(cmds):
        q.line, toks = cmds[i]
        i += 1
        key = toks[0].upper()
        if key == "END":
            break
        if key == "PWL":
            pwl = [q.num(t) for t in toks[1:]]
        elif toks[0][:1] in "'\"":
            name = toks[0].strip("'\"").upper()
            if len(toks) > 1 and not _is_number(toks[1]):
                q.private_refused[name] = f"private glass {name!r} given by a dispersion formula ({toks[1]})"
                continue
            n = [q.num(t) for t in toks[1:]]
            if len(n) != len(pwl) or len(pwl) < 2:
                raise q.fail(f"private glass {name!r}: {len(n)} indices for {len(pwl)} PWL wavelengths")
            pairs = sorted(zip(pwl, n, strict=True))
            nd, nf, nc = (_interpolate(q, name, pairs, lam) for lam in (587.5618, 486.1327, 656.2725))
            q.private[name] = (nd, (nd - 1.0) / (nf - nc))
    return i


def _interpolate(q: _Seq, name: str, pairs: list[tuple[float, float]], lam: float) -> float:
    for (l0, n0), (l1, n1) in zip(pairs, pairs[1:], strict=False):
        if l0 <= lam <= l1:
            return n0 + (n1 - n0) * (lam - l0) / (l1 - l0)
    raise q.fail(f"private glass {name!r}: its PWL wavelengths do not span 486-656 nm")


def _surface_command(q: _Seq, key: str, args: list[str]) -> _Surf:
    s = _Surf(q.line, 0 if key == "SO" else len(q.surfs) + 1)
    if args:
        v = q.num(args[0], s)
        s.curv = v if q.curvature_mode else (0.0 if v == 0 else 1.0 / v)
    if len(args) > 1:
        s.thickness = q.num(args[1], s)
    if len(args) > 2:
        s.glass, s.glass_line = args[2], q.line
        if args[2].upper() == "REFL":
            s.mirror, s.glass = True, None  # the medium after a mirror is the one before it
    if key == "SO":
        q.obj = s
    elif key == "SI":
        s.number = len(q.surfs) + 1
        q.image = s
    else:
        q.surfs.append(s)
    return s


def _system_command(q: _Seq, key: str, args: list[str]) -> bool:
    if key in ("TITLE", "TIT"):
        q.name = " ".join(args).strip("'\"")
    elif key == "DIM":
        u = (args[0][:1] if args else "M").upper()
        if u not in _DIM:
            raise q.fail(f"unknown dimension DIM {args[0]!r}; known: M, C, I")
        q.unit = _DIM[u]
    elif key == "RDM":
        q.curvature_mode = bool(args) and args[0].upper().startswith("N")
        q.radius_mode_given = True
    elif key in ("EPD", "FNO", "NAO", "NA"):
        q.aperture = (key, q.num(args[0]))
    elif key == "WL":
        q.wl = [q.num(t) for t in args]
    elif key == "REF":
        q.ref = int(q.num(args[0]))
    elif key == "WTW":
        q.wtw = [q.num(t) for t in args]
    elif key in ("XAN", "YAN", "XOB", "YOB", "XIM", "YIM", "XRI", "YRI", "VUX", "VUY", "VLX", "VLY"):
        q.fields[key] = [q.num(t) for t in args]
    elif key in ("TEM", "PRE"):
        if args and q.num(args[0]) != (20.0 if key == "TEM" else 760.0) and q.num(args[0]) != 1.0:
            q.log.add(f"{q.source}:{q.line}: {key} {args[0]} is not applied: indices are the catalogs' (20 °C, 1 atm)")
    elif key == "ZOO":  # one warning for the file's zoom data (an opticspy file has 24 ZOO commands)
        if not q.zoom_seen:
            q.log.add(f"{q.source}:{q.line}: zoom/multi-position data (ZOO): position 1 is read")
        q.zoom_seen = True
    else:
        return False
    return True


def _surface_option(q: _Seq, s: _Surf, key: str, args: list[str]) -> bool:
    if key == "STO":
        s.stop = True
    elif key == "CIR":
        sub = args[0].upper() if args else ""
        vals = [a for a in args if _is_number(a)]  # qualifiers (EDG, OBS, HOL) and labels (L'A') dropped
        if sub in ("OBS", "HOL"):
            # an obscuration, or a hole in a mirror: the light inside it leaves the sequential path
            s.obscuration = (sub, q.num(vals[0], s))
        elif sub == "EDG":
            s.edge = q.num(vals[0], s)
        elif vals:
            s.clip = q.num(vals[0], s)
    elif key in ("REX", "REY"):
        if args and not _is_number(args[0]):
            raise q.fail(f"a rectangular obscuration or hole ({key} {' '.join(args)}) is not supported", s)
        s.rect[key] = q.num(args[0], s)
    elif key in ("ADX", "ADY"):
        s.ap_offset[key] = q.num(args[-1], s)
    elif key in _DECENTRES:
        s.dec[key] = q.num(args[0], s)
        s.dec_line = q.line
    elif key in _DECENTRE_KINDS:
        s.dec_kind = key
        s.dec_line = q.line
    elif key in ("ASP", "CON"):
        pass
    elif key == "K":
        s.conic = q.num(args[0], s)
    elif len(key) == 1 and key in _ASPHERIC_LETTERS:
        s.asp[_ASPHERIC_LETTERS.index(key)] = q.num(args[0], s)
    else:
        return False
    return True


def _material(q: _Seq, s: _Surf, catalogs: list[str] | None, subs: dict[str, Any], unknown: str) -> Any:
    g = s.glass
    if g is None or g.upper() in ("AIR", "''"):
        return "air"
    name = g.strip("'\"")
    up = name.upper()
    for k, v in subs.items():
        if k.upper() == up:
            return v
    if up in q.private_refused:
        raise LensFileError(f"{q.source}:{s.glass_line}: surface {s.number}: {q.private_refused[up]} is not supported")
    if up in q.private:
        nd, vd = q.private[up]
        q.log.add(
            f"{q.source}:{s.glass_line}: surface {s.number}: private glass {name!r} (PRV) becomes the model glass "
            f"n_d={nd:.6g}, V_d={vd:.4g} (its indices at d, F, C, linearly interpolated)"
        )
        return (nd, vd)
    if ":" in name and _is_number(name.split(":")[0]):
        nd, vd = (float(x) for x in name.split(":")[:2])
        return (nd, vd)
    if _is_number(name) and "." in name and name.index(".") >= 3:
        # a glass code: n_d = 1.nnn..., V_d = 100 * the fraction (500.700 -> 1.5, 70; 517000.520000 -> 1.517, 52)
        whole, frac = name.split(".")
        return (1.0 + int(whole) / 10 ** len(whole.lstrip("-")), round(100.0 * float("0." + frac), 6))
    try:
        glass, note = resolve_glass(name, catalogs, surface=s.number)
    except ValueError as err:
        stem, _, maker = name.rpartition("_")
        if stem:
            try:
                glass, _ = resolve_glass(stem, catalogs, surface=s.number)
            except ValueError:
                pass
            else:
                q.log.add(f"{q.source}:{s.glass_line}: surface {s.number}: {_maker_fallback(stem, maker, glass)}")
                return glass.qualified_name
        raise LensFileError(
            f"{q.source}:{s.glass_line}: {err}; or pass glass_substitutions={{name: material}}"
        ) from None
    if note is not None:
        q.log.add(f"{q.source}:{s.glass_line}: surface {s.number}: {note}")
    try:
        find_glass(name, catalogs)
        return name
    except ValueError:
        return glass.qualified_name


def _maker_fallback(stem: str, maker: str, glass: Glass) -> str:
    """Why ``STEM_MAKER`` became ``glass``: the maker's catalog here lacks the name (or there is none)."""
    makers = {n.split(":")[0] for n in glass_names()}
    used = glass.qualified_name
    if maker.upper() not in makers:
        return f"glass maker {maker!r} is not a catalog here; using {used} for {stem}_{maker}"
    if used.split(":")[0] in (maker.upper(), maker.upper() + "_LEGACY"):
        return f"{stem!r} is not in the {maker.upper()} catalog here; using {used}, its entry for that name"
    return (f"{stem!r} is not in the {maker.upper()} catalog here; using {used}, another maker's glass of that "
            "name (its indices may differ from the file's maker's)")


def _is_number(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _frames(q: _Seq, s: _Surf) -> tuple[dict[str, Any], float]:
    """The surface's decentre as Surface keywords, and its z decentre (``ZDE``, lens units).

    CODE V's tilts α (``ADE``), β (``BDE``) are left-handed about x and y, γ (``CDE``)
    right-handed about z, applied after the decentre in the order α, β, γ about the moving
    axes, so the frame is svblur's order-0 :class:`Frame` (x, y, −α, −β, γ) (the rotation
    ray-optics builds from CODE V's Euler angles, ``misc_math.euler2rot3d``). The kinds: a basic
    decentre moves this surface and all that follow; ``DAR`` returns to the frame before it
    after the surface; ``REV`` applies the inverse after the surface only; ``BEN`` (a fold
    mirror) applies the tilts a second time after the surface, so the axis follows the beam.
    """
    k = q.unit
    d = s.dec
    if not any(d.values()):
        return {}, 0.0
    frame = Frame(d.get("XDE", 0.0) * k, d.get("YDE", 0.0) * k, -d.get("ADE", 0.0), -d.get("BDE", 0.0),
                  d.get("CDE", 0.0))
    dz = d.get("ZDE", 0.0)
    kind = s.dec_kind
    if kind == "REV":
        if dz:
            q.line = s.dec_line
            raise q.fail("a z decentre (ZDE) with a reverse decentre (REV) is not supported", s)
        return {"frame_after": frame.inverse()}, 0.0
    if kind == "DAR":
        return {"frame_before": frame, "frame_after": "reverse"}, dz
    if kind == "BEN":
        return {"frame_before": frame, "frame_after": Frame(0.0, 0.0, frame.tilt_x, frame.tilt_y, frame.tilt_z)}, dz
    return {"frame_before": frame}, dz


def _aperture(q: _Seq, s: _Surf) -> tuple[Aperture | None, float | None]:
    """The surface's :class:`Aperture` (rectangular, decentred or an obscuration) and its
    centred circular clip (semi-diameter, lens units) where that is all it has."""
    k = q.unit
    clip = s.clip if s.clip and s.clip > 0 else None
    dx, dy = s.ap_offset.get("ADX", 0.0) * k, s.ap_offset.get("ADY", 0.0) * k
    if s.obscuration is not None:
        if s.rect or dx or dy:
            q.line = s.line
            raise q.fail("an obscuration together with a rectangular or decentred aperture is not supported", s)
        r = s.obscuration[1] * k
        if not r > 0:
            q.line = s.line
            raise q.fail(f"an obscuration (CIR {s.obscuration[0]}) needs a radius > 0, got {r:g}", s)
        return Aperture(radius=r, obscuration=True), clip
    if s.rect:
        hw, hh = s.rect.get("REX"), s.rect.get("REY")
        hw = hh if hw is None else hw
        hh = hw if hh is None else hh
        assert hw is not None and hh is not None
        return Aperture(shape="rectangular", half_width=hw * k, half_height=hh * k, decenter_x=dx,
                        decenter_y=dy), None
    if (dx or dy) and clip is not None:  # a decentred circle clips in its place, not the centred one
        return Aperture(radius=clip * k, decenter_x=dx, decenter_y=dy), None
    return None, clip


def _surfaces(
    q: _Seq, catalogs: list[str] | None, subs: dict[str, Any], unknown: str
) -> tuple[list[Surface], Any, float]:
    """The S commands as Surfaces, the image-space medium, and the shift of the first surface along z (ZDE)."""
    k = q.unit
    out: list[Surface] = []
    medium: Any = "air"
    od_shift = 0.0  # a z decentre of the first surface moves it from the object
    if q.obj is not None and q.obj.glass:
        medium = _material(q, q.obj, catalogs, subs, unknown)
    for s in q.surfs:
        top = max(s.asp) + 1 if s.asp else 0
        placed, dz = _frames(q, s)
        if dz:
            if out:
                out[-1] = out[-1].replace(thickness=float(out[-1].thickness or 0.0) + dz * k)
            else:
                od_shift = dz * k
        thickness = s.thickness * k - (dz * k if placed.get("frame_after") == "reverse" else 0.0)
        aperture, clip = _aperture(q, s)
        before = medium
        if not s.mirror:
            medium = _material(q, s, catalogs, subs, unknown)
        if (s.curv == 0 and not any(s.asp.values()) and not s.mirror and not s.stop and aperture is None
                and clip is None and medium == before and set(placed) == {"frame_before"}):
            # a decentred flat dummy between equal media only moves the frame: a coordinate break (so a
            # beam folded into its plane, as after a 90-degree off-axis parabola, is not traced into it)
            out.append(Surface(thickness=thickness, material=medium, coordinate_break=True, **placed))
            continue
        out.append(
            Surface(
                radius=math.inf if s.curv == 0 else k / s.curv,
                thickness=thickness,
                material=medium,
                semi_diameter=None if clip is None else clip * k,
                conic=s.conic,
                aspheric=tuple(s.asp.get(j, 0.0) * k ** (-3 - 2 * j) for j in range(top)),
                stop=s.stop,
                drawn_semi_diameter=None if s.edge is None else s.edge * k,
                mirror=s.mirror,
                aperture=aperture,
                **placed,
            )
        )
    return out, medium, od_shift


def _image_frame(q: _Seq, image: _Surf, out: list[Surface], medium: Any) -> list[Surface]:
    """A decentred or tilted image plane: a coordinate break in front of it (nothing follows it)."""
    placed, dz = _frames(q, image)
    if dz:
        out[-1] = out[-1].replace(thickness=float(out[-1].thickness or 0.0) + dz * q.unit)
    frame = placed.get("frame_before")
    if frame is None:
        frame = placed["frame_after"]  # REV on the image: its inverse frame, after the last gap
    return out + [Surface(thickness=0.0, material=medium, coordinate_break=True, frame_before=frame)]


def _build(q: _Seq, catalogs: list[str] | None, subs: dict[str, Any], unknown: str) -> Prescription:
    if not q.surfs:
        raise LensFileError(f"{q.source}: no surfaces (S commands) found")
    k = q.unit
    out, medium, od_shift = _surfaces(q, catalogs, subs, unknown)
    if not any(s.stop for s in out):
        out[0] = out[0].replace(stop=True)
    # the image surface's own thickness (defocus) adds to the last gap
    if q.image is not None and q.image.thickness:
        last = out[-1]
        out[-1] = last.replace(thickness=float(last.thickness or 0.0) + q.image.thickness * k)
    if q.image is not None and any(q.image.dec.values()):
        out = _image_frame(q, q.image, out, medium)
    wl = [w * 1e-6 for w in (q.wl or [587.5618])]
    wt = (q.wtw + [1.0] * len(wl))[: len(wl)]
    prim = min(max(q.ref - 1, 0), len(wl) - 1)
    od = q.obj.thickness * k if q.obj is not None else math.inf
    if od >= 1e10 * k:  # CODE V writes infinity as 1e10 or more
        od = math.inf
    od += od_shift
    kw: dict[str, Any] = dict(
        object_distance=od,
        wavelength=wl[prim],
        wavelengths=wl,
        wavelength_weights=wt,
        name=q.name,
        catalogs=catalogs,
    )
    if q.obj is not None and q.obj.glass:
        kw["object_material"] = _material(q, q.obj, catalogs, subs, unknown)
    fkind, fmax, points = _field(q)
    if fmax == 0:
        fkind = ""  # an on-axis-only lens: no field
    if points is not None and fkind:
        kw["field_points"] = points
    if fkind == "angle":
        kw["field_angle"] = fmax
    elif fkind in ("image", "real image"):
        kw["field_height"] = fmax * k  # a real image height: resolved by _real_field
    kind, value = q.aperture or ("EPD", 0.0)
    if kind == "EPD":
        if value <= 0:
            raise LensFileError(f"{q.source}: no aperture (EPD, FNO, NAO or NA)")
        kw["entrance_pupil_diameter"] = value * k
        if fkind != "object":
            return _real_field(q, _checked(q, Prescription(out, **kw)), fkind)
    elif kind == "FNO":
        kw["f_number"] = value
        if fkind != "object":
            return _real_field(q, _checked(q, Prescription(out, **kw)), fkind)
    if not all(s.rotationally_symmetric for s in out):
        raise LensFileError(
            f"{q.source}: this aperture or field ({kind}{', object heights XOB/YOB' if fkind == 'object' else ''}) "
            "of a non-symmetric system (mirrors, decentres, apertures) is not supported yet; EPD or FNO are"
        )
    probe = {key: v for key, v in kw.items() if key not in ("entrance_pupil_diameter", "f_number")}
    px = Prescription(out, **dict(probe, entrance_pupil_diameter=kw.get("entrance_pupil_diameter", 1.0))).paraxial()
    if kind in ("NAO", "NA"):
        kw["entrance_pupil_diameter"] = _pupil_from_na(q, kind, value, px, od)
    if fkind == "object":
        if math.isinf(od):
            raise LensFileError(f"{q.source}: object-height fields (XOB/YOB) need a finite object distance")
        kw["field_height"] = abs(float(px.magnification)) * fmax * k
    return _real_field(q, _checked(q, Prescription(out, **kw)), fkind)


def _real_field(q: _Seq, p: Prescription, fkind: str) -> Prescription:
    """``XRI``/``YRI``: the paraxial image height whose real chief ray (CODE V aims it at the stop's
    centre) meets the image surface at the file's height; a non-symmetric system's is read as
    paraxial, with a warning."""
    if fkind != "real image" or p.field_height is None:
        return p
    if not p.rotationally_symmetric:
        q.log.add(f"{q.source}: real image heights (YRI) of a non-symmetric system are read as paraxial image heights")
        return p
    from .zemax import paraxial_height_of_real_image_height

    return p.replace(field_height=paraxial_height_of_real_image_height(p, float(p.field_height), "real", q.source))


def _pupil_from_na(q: _Seq, kind: str, value: float, px: Any, od: float) -> float:
    """The entrance-pupil diameter that an object-space (NAO) or image-space (NA) NA sets, given the
    paraxial data ``px`` of the lens with any pupil (the image-space case scales linearly)."""
    if kind == "NAO":
        if math.isinf(od):
            raise LensFileError(f"{q.source}: NAO (object-space NA) needs a finite object distance")
        n0 = float(px.index[..., 0])
        if not 0 < value < n0:
            raise LensFileError(f"{q.source}: object-space NA {value:g} must lie in (0, n0 = {n0:g})")
        # the cone's footprint on the entrance-pupil plane, which may lie in front of the object (a
        # virtual pupil: a negative height for the same cone): the pupil's diameter is its size
        return abs(2.0 * math.tan(math.asin(value / n0)) * (float(px.entrance_pupil.z) + od))
    # image-space NA = n' sin(theta'): the paraxial marginal slope is tan(theta'), W = 1/(2 n' u')
    nk = float(px.index[..., -1])
    if not 0 < value < nk:
        raise LensFileError(f"{q.source}: image-space NA {value:g} must lie in (0, n' = {nk:g})")
    return float(px.working_f_number) * 2.0 * nk * math.tan(math.asin(value / nk))


def _checked(q: _Seq, p: Prescription) -> Prescription:
    """First-order data exist, and radii read without an ``RDM`` command are plausible as radii."""
    if not p.rotationally_symmetric:
        from .general_trace import first_order  # the general tracer imports this family's prescription

        try:
            first_order(p)
        except ValueError as err:
            raise LensFileError(f"{q.source}: {err}") from None
        return p
    try:
        px = p.paraxial()
    except ValueError as err:
        raise LensFileError(f"{q.source}: {err}{_radius_hint(q)}") from None
    if not q.radius_mode_given or q.curvatures_guessed:  # the guess must describe a lens too
        y = px.marginal.y.abs()
        for i, s in enumerate(p.surfaces):
            r = float(s.radius)
            if math.isfinite(r) and float(y[..., i]) > abs(r):
                raise LensFileError(
                    f"{q.source}:{q.surfs[i].line}: surface {i + 1}: radius {r:g} is smaller than the beam "
                    f"(height {float(y[..., i]):.4g}) there: the file has no RDM command, and read as radii "
                    "(CODE V's default) its data describe no lens; if they are curvatures, add 'RDM N'"
                )
    return p


def _field(q: _Seq) -> tuple[str, float, tuple[FieldPoint, ...] | None]:
    """("angle" | "object" | "image" | "real image" | "", the largest radial field, the fields with their
    vignetting).

    CODE V's vignetting factors ``VUY``/``VLY`` (``VUX``/``VLX``) are the fractions of the pupil
    cut from its upper and lower (+ and −) edges: the pupil spans −(1 − VLY) .. 1 − VUY, so in
    Zemax's terms (:class:`FieldPoint`) VDY = (VLY − VUY)/2 and VCY = (VUY + VLY)/2.
    """
    for kind, (xk, yk) in (
        ("angle", ("XAN", "YAN")),
        ("object", ("XOB", "YOB")),
        ("image", ("XIM", "YIM")),
        ("real image", ("XRI", "YRI")),
    ):
        if xk in q.fields or yk in q.fields:
            x, y = q.fields.get(xk, []), q.fields.get(yk, [])
            n = max(len(x), len(y))
            x, y = (x + [0.0] * n)[:n], (y + [0.0] * n)[:n]
            fmax = max(math.hypot(a, b) for a, b in zip(x, y, strict=True))
            vig = {key: (q.fields.get(key, []) + [0.0] * n)[:n] for key in ("VUX", "VLX", "VUY", "VLY")}
            points = None
            if fmax > 0 and any(v != 0 for col in vig.values() for v in col):
                points = tuple(
                    FieldPoint(x[i] / fmax, y[i] / fmax, (vig["VLX"][i] - vig["VUX"][i]) / 2,
                               (vig["VLY"][i] - vig["VUY"][i]) / 2, (vig["VUX"][i] + vig["VLX"][i]) / 2,
                               (vig["VUY"][i] + vig["VLY"][i]) / 2)
                    for i in range(n)
                )
            return kind, fmax, points
    return "", 0.0, None


# ------------------------------------------------------------------------------- writing
def codev_text(p: Prescription) -> str:
    """The ``.seq`` text of a single prescription (radii mode, mm). Catalog glasses are written
    ``NAME_MAKER``; model glasses ``n:v``; numbers ``n:0`` is not CODE V, so a number is written
    as the model glass ``n:1e9`` (no dispersion to 1e-9)."""
    if p.batch_shape != ():
        raise ValueError(f"to_codev writes one lens; this prescription has batch_shape {tuple(p.batch_shape)}")
    if any(s.focal_length is not None for s in p.surfaces):
        raise ValueError("an ideal thin lens (focal_length) has no CODE V lens-entry form here")
    if any(s.odd_aspheric for s in p.surfaces):
        raise ValueError("odd aspheric terms have no CODE V lens-entry form here (CODE V writes them as SPS ODD)")
    t = p.tensors()
    lines = ["RDM", "LEN", f"TITLE '{p.name}'", "DIM M"]
    if p.entrance_pupil_diameter is not None:
        lines.append(f"EPD {_num(p.entrance_pupil_diameter)}")
    elif p.f_number is not None:
        lines.append(f"FNO {_num(p.f_number)}")
    else:
        raise ValueError("to_codev needs entrance_pupil_diameter or f_number (CODE V has no float-by-stop aperture)")
    lines.append("WL " + " ".join(_num(w * 1e6) for w in p.wavelengths))
    lines.append("REF 1")
    lines.append("WTW " + " ".join(_num(w) for w in p.wavelength_weights))
    if p.field_angle is not None:
        lines.append(f"YAN 0 {_num(p.field_angle)}")
    elif p.field_height is not None:
        lines.append(f"YIM 0 {_num(p.field_height)}")
    od = float(p.object_distance)
    lines.append(f"SO 0 {'1e20' if math.isinf(od) else _num(od)} {_glass(p.object_material)}".rstrip())
    for i, s in enumerate(p.surfaces):
        r = float(s.radius)
        lines.append(f"S {0 if math.isinf(r) else _num(r)} {_num(t.thickness[..., i])} {_glass(s.material)}".rstrip())
        if s.stop:
            lines.append("  STO")
        if s.semi_diameter is not None:
            lines.append(f"  CIR {_num(s.semi_diameter)}")
        asp = s.aspheric if isinstance(s.aspheric, tuple) else tuple(float(a) for a in s.aspheric.reshape(-1))
        if float(s.conic) != 0 or any(float(a) != 0 for a in asp):
            lines.append("  ASP")
            lines.append(f"  K {_num(s.conic)}")
            for j, a in enumerate(asp):
                lines.append(f"  {_ASPHERIC_LETTERS[j]} {_num(a)}")
    lines += ["SI 0 0", "GO"]
    return "\n".join(lines) + "\n"


def _num(v: Any) -> str:
    return repr(float(v))


def _glass(m: Any) -> str:
    if isinstance(m, str):
        if m.strip().lower() in ("air", "", "vacuum"):
            return ""
        g = find_glass(m)
        return f"{g.name.replace(' ', '')}_{g.catalog}"
    if isinstance(m, tuple):
        if len(m) > 2 and math.isfinite(float(m[1])):
            pgf = float(normal_line_pgf(float(m[1]))) + float(m[2])
            if abs(pgf - CAUCHY_PGF) > 1e-9:
                # CODE V's n:v glass has no partial dispersion: n_d and V_d are kept, P_g,F is not
                warnings.warn(
                    f"model glass {describe_material(m)} has P_g,F {pgf:.6f}; CODE V's n:v model glass is "
                    f"written with n_d and V_d only (P_g,F {CAUCHY_PGF:.6f}): indices away from d change",
                    UserWarning,
                    stacklevel=user_stacklevel(),
                )
        return f"{_num(m[0])}:{_num(m[1])}"
    return f"{_num(m)}:1e300"


def write_codev(p: Prescription, path: str | os.PathLike[str]) -> None:
    """Write ``p`` as a CODE V ``.seq`` file (see :func:`codev_text`)."""
    Path(path).write_text(codev_text(p), encoding="utf-8")
