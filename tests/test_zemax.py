"""Zemax .zmx files: the shipped lens files, both encodings, round trips, refused features."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from svblur import presets
from svblur.lenses import Prescription, Surface
from svblur.lenses.zemax import decode_zemax, read_zemax_text, write_zemax, zemax_text

pytestmark = pytest.mark.cpu_only(reason="lens file IO (.zmx); the real-lens family runs on the CPU by design")

FILES = [
    "cooke_triplet.zmx",
    "double_gauss.zmx",
    "achromat_AC254-100.zmx",
    "plano_convex_LA1131.zmx",
    "even_asphere_singlet.zmx",
]


def shipped(name: str) -> Path:
    return Path(str(resources.files("svblur.lenses").joinpath("files").joinpath(name)))


@pytest.mark.parametrize("name", FILES)
def test_shipped_files_in_both_encodings(name, tmp_path):
    p = Prescription.from_zemax(shipped(name))
    text = decode_zemax(shipped(name).read_bytes())
    for enc, data in [
        ("utf-8", text.encode("utf-8")),
        ("utf-16", text.encode("utf-16")),
        ("utf-8-sig", text.encode("utf-8-sig")),
        ("lf", text.replace("\r\n", "\n").encode()),
    ]:
        f = tmp_path / f"{enc}.zmx"
        f.write_bytes(data)
        assert Prescription.from_zemax(f) == p, enc
    out = tmp_path / "rt.zmx"
    p.to_zemax(out)
    assert Prescription.from_zemax(out) == p


def test_presets_are_the_files():
    assert presets.cooke_triplet().name.startswith("Cooke")
    assert float(presets.cooke_triplet().paraxial().efl) == pytest.approx(50.0, abs=0.05)
    assert float(presets.double_gauss().paraxial().efl) == pytest.approx(99.5, abs=0.05)
    assert float(presets.achromat().paraxial().efl) == pytest.approx(100.0, abs=0.1)
    assert shipped("cooke_triplet.zmx").read_bytes()[:2] == b"\xff\xfe"


def test_round_trip_of_everything(tmp_path):
    p = Prescription(
        [
            Surface(math.inf, 2.0, stop=True, semi_diameter=2.0),
            Surface(20.0, 3.0, "N-BK7", conic=-0.5, aspheric=(1e-5, -2e-7), drawn_semi_diameter=3.0, comment="front"),
            Surface(-64.0, 25.0, (1.6, 40.0)),
            Surface(math.inf, 20.0, 1.5),
        ],
        field_height=4.0,
        object_distance=5000.0,
        wavelengths=[0.4861327e-3, 0.5875618e-3],
        ray_aiming="real",
        name="t",
    )
    for enc in ("utf-8", "utf-16"):
        f = tmp_path / f"{enc}.zmx"
        write_zemax(p, f, encoding=enc)
        assert Prescription.from_zemax(f) == p


BASE = (
    "MODE SEQ\nUNIT MM\nENPD 10\nSURF 0\n DISZ INFINITY\nSURF 1\n STOP\n CURV 0.02\n DISZ 5\n GLAS N-BK7\n"
    "{extra}SURF 2\n CURV -0.02\n DISZ 40\nSURF 3\n"
)


@pytest.mark.parametrize(
    "extra, match",
    [
        (" TYPE BICONICX\n PARM 3 1e-5\n", "surface 1: a biconic's polynomial"),
        (" ELAP 1 2\n", "surface 1: an elliptical aperture"),
        (" TYPE EVENASPH\n PARM 1 0.001\n", "surface 1: an EVENASPH r\\^2 term"),
        (" CLAP 6 5 0\n", "surface 1: an aperture"),
        (" DECX 1\n", "surface 1: a tilt or decentre"),
    ],
)
def test_refused_features(extra, match):
    with pytest.raises(ValueError, match=match):
        read_zemax_text(BASE.format(extra=extra))


def test_non_sequential_and_unknown_glass():
    with pytest.raises(ValueError, match="non-sequential"):
        read_zemax_text(BASE.format(extra="").replace("MODE SEQ", "MODE NSC"))
    with pytest.raises(ValueError, match="surface 1: unknown glass 'XYZ'"):
        read_zemax_text(BASE.format(extra="").replace("GLAS N-BK7", "GLAS XYZ"))
    with pytest.raises(ValueError, match="<zmx>:10: surface 1: unknown glass 'XYZ'.*unknown_glass='model'"):
        read_zemax_text(BASE.format(extra="").replace("GLAS N-BK7", "GLAS XYZ 0 0 1.6 40"))
    with pytest.warns(UserWarning, match="model glass"):
        p = read_zemax_text(BASE.format(extra="").replace("GLAS N-BK7", "GLAS XYZ 0 0 1.6 40"), unknown_glass="model")
    assert p.surfaces[0].material == (1.6, 40.0, 0.0)  # a Zemax model glass: n_d, V_d, dP_gF


def test_units_and_cosmetic_keys():
    mm = read_zemax_text(BASE.format(extra=" MAZH 0 0\n COAT AR\n"))
    inch = read_zemax_text(BASE.format(extra="").replace("UNIT MM", "UNIT IN"))
    assert float(inch.paraxial().efl) == pytest.approx(25.4 * float(mm.paraxial().efl), rel=1e-12)
    assert "SURF 3" in zemax_text(mm)


def test_aperture_and_field_types():
    base = BASE.format(extra="").replace("DISZ INFINITY", "DISZ 200")
    # OBNA: object-space NA = n0 sin(theta) as Zemax defines it; the paraxial slope is tan(theta)
    p = read_zemax_text(base.replace("ENPD 10", "OBNA 0.2"))
    assert float(p.paraxial().object_na) == pytest.approx(math.tan(math.asin(0.2)), rel=1e-12)
    # FTYP 1: object height; the ideal image height is |m| times it
    q = read_zemax_text(base + "FTYP 1 0 2 2 0 0 0\nYFLN 0 5\n")
    qx = q.paraxial()
    assert qx.field_height is not None
    assert float(qx.field_height) == pytest.approx(5.0 * abs(float(qx.magnification)), rel=1e-12)
    # FLOA: the stop's fixed DIAM sets the aperture
    r = read_zemax_text(BASE.format(extra=" DIAM 3 1 0 0 1\n").replace("ENPD 10", "FLOA"))
    assert r.surfaces[0].semi_diameter == 3.0 and float(r.paraxial().entrance_pupil.radius) == 3.0
    # FNUM: image-space F/# = efl / EPD
    s = read_zemax_text(BASE.format(extra="").replace("ENPD 10", "FNUM 8 0"))
    assert float(s.paraxial().f_number) == pytest.approx(8.0, rel=1e-12)


def test_wavelengths_and_catalog_order():
    p = read_zemax_text(BASE.format(extra="") + "WAVL 0.4861327 0.5875618 0.6562725\nWWGT 1 2 1\nPWAV 2\n")
    assert p.wavelength == pytest.approx(0.5875618e-3) and p.wavelength_weights == (2.0, 1.0, 1.0)
    # GCAT decides which maker's glass of a shared name is used
    shared = "BAF10"
    hoya = read_zemax_text(BASE.format(extra="").replace("GLAS N-BK7", f"GLAS {shared}") + "GCAT HOYA\n")
    assert hoya.catalogs == ("HOYA",)
    assert float(hoya.paraxial().efl) > 0


def test_double_gauss_file_is_opticstudio_style():
    p = presets.double_gauss()
    assert p.catalogs == ("SCHOTT",) and p.field_angle == 14.0 and p.wavelength == pytest.approx(0.5875618e-3)
    assert p.surfaces[0].drawn_semi_diameter == 29.225 and p.surfaces[0].semi_diameter is None
    assert p.stop_index == 5


@settings(max_examples=20, deadline=None, derandomize=True)
@given(st.lists(st.floats(5.0, 500.0), min_size=2, max_size=4), st.floats(0.5, 10.0))
def test_round_trip_of_random_radii(radii, t):
    """Zemax stores curvatures: 1/(1/R) is R to 1 ulp, and a file read back is a fixed point."""
    surfs = [Surface(r * (-1) ** i, t, "N-BK7" if i % 2 == 0 else "air", stop=(i == 0)) for i, r in enumerate(radii)]
    p = Prescription(surfs, entrance_pupil_diameter=1.0)
    q = read_zemax_text(zemax_text(p))
    for a, b in zip(p.surfaces, q.surfaces, strict=True):
        assert float(b.radius) == pytest.approx(float(a.radius), rel=2.5e-16)
    assert read_zemax_text(zemax_text(q)) == q
