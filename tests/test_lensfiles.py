"""Real lens files from other projects (tests/data/lensfiles, listed in tests/data/README.md).

Every rotationally symmetric refractive file loads; every other file is refused in one line that
names the file and its line. Loaded files round-trip through both writers to 1e-12. The
independent reader (optiland) is compared in the slow tier.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from fnmatch import fnmatch
from fractions import Fraction
from pathlib import Path

import pytest
import torch

from svblur.lenses import FieldPoint, Prescription, Surface
from svblur.lenses._surfaces import qcon_polynomial, qcon_to_even_asphere
from svblur.lenses.glass import find_glass, refractive_index, resolve_glass
from svblur.lenses.zemax import read_zemax_text

pytestmark = pytest.mark.cpu_only(reason="lens files on disk")

DATA = Path(__file__).parent / "data" / "lensfiles"
FILES = sorted(p for p in DATA.rglob("*") if p.suffix.lower() in (".zmx", ".seq"))

#: The rotationally symmetric refractive files: these must load (everything else is refused).
LOADS = {
    "dcclab/AC254-100-A.zmx",
    "dcclab/AC254-125-A.zmx",
    "dcclab/zmax_49270.zmx",
    "deeplens/zemax_double_gaussian.zmx",
    "optiland/circular_aperture_example_with_aperture.zmx",
    "optiland/circular_aperture_example_without_aperture.zmx",
    "optiland/lens1.zmx",
    "optiland/lens2.zmx",
    "optiland/lens_floa.zmx",
    "optiland/lens_thorlabs_iso_8859_1.zmx",
    "optiland/asphere.seq",
    "optiland/cooke_triplet.seq",
    "optiland/fno_fields.seq",
    "optiland/telescope_objective.seq",
    "rayoptics/354710-C.zmx",
    "rayoptics/ACL3026U.zmx",
    "rayoptics/US00583336-2-scaled.zmx",
    "rayoptics/US05831776-1.zmx",
    "rayoptics/US08427765-1.ZMX",
    "rayoptics/zmax_55278.zmx",
    "rayoptics/CODV_32327.seq",
    "rayoptics/CODV_49664.seq",
    "rayoptics/CODV_65564.seq",
    "rayoptics/CODV_65988_noDOE.seq",
    "rayoptics/ag_dblgauss.seq",
    "rayoptics/unfolded_lenses_w_ape.seq",
    # no RDM command, curvatures (ray-optics writes them so): read as curvatures with a warning
    "rayoptics/landscape_lens.seq",
    "rayoptics/singlet.seq",
    "rayoptics/test.seq",
    "zospy/simple_system.zmx",
    "zospy/huygens_psf_asymmetric_24.1.3.zmx",
    "zospy/object_height_25.1.1.zmx",
    # session 8: patent lenses (LensLibrary), OpticStudio 2014-2023 files in UTF-16, merit functions
    "lenslibrary/10281683.zmx", "lenslibrary/1792917.zmx", "lenslibrary/1975678.ZMX", "lenslibrary/2076190.zmx",
    "lenslibrary/4037934a.zmx", "lenslibrary/5852515a.zmx", "lenslibrary/6744570a.zmx", "lenslibrary/7301707.zmx",
    "lenslibrary/7643216c.zmx", "lenslibrary/7821720a.zmx", "lenslibrary/7558005c.zmx",
    # object NA with a virtual entrance pupil in front of the object (microscope objectives)
    "lenslibrary/2050024.zmx", "lenslibrary/5000548b.zmx", "lenslibrary/Liang2002b.zmx",
    "optrace/UK565851-1.zmx", "optrace/zmax_49360.zmx", "patent_to_zemax/EP0770895A2-embodiment-1.zmx",
    "skzemax/e01_new_file_and_quickfocus.zmx", "skzemax/e03_open_file_and_optimize.zmx",
    "cots_objective/COTS-0002-12-1.zmx",
    # CODE V 10.7 files (opticspy): NAME_MAKER glasses with and without hyphens, a curvature solve, zoom data
    "opticspy/ag_dblgauss.seq", "opticspy/ag_triplet.seq", "opticspy/cooke1.seq", "opticspy/petzval.seq",
    "opticspy/singlet.seq", "opticspy/triplet.seq", "opticspy/XF_HW3_PB2.seq", "opticspy/test.seq",
}
#: Files with mirrors, coordinate breaks, toroids, obscurations (issue 19): they load as
#: non-symmetric prescriptions (tests/test_general_lensfiles.py checks them against optiland).
LOADS_GENERAL = {
    "optiland/one_mirror_up_45deg.zmx", "optiland/simple_fold_mirror_up.zmx",
    "optiland/complicated_fold_mirrors_setup_v2.zmx", "rayoptics/HoO-V2C18Ex03.zmx", "rayoptics/HoO-V2C18Ex27.zmx",
    "rayoptics/HoO-V2C18Ex46.zmx", "rayoptics/HoO-V2C18Ex66.zmx", "rayoptics/HoO-V2C18Ex66NEW.zmx",
    "rayoptics/US05331467-1.zmx",
    # a Forbes Q-bfs asphere on a conic; rectangular apertures (SQAP), a surface tilt (SCBD)
    "rayoptics/ASL5040-UV.zmx",
    "optiland/thorlabs_lj1598l1.zmx", "rayoptics/US08011793-1.zmx", "rayoptics/zmax_37992.zmx", "zospy/prism_TIR.zmx",
    # CODE V mirrors (REFL), decentres (DAR, REV, BEN), obscurations (CIR OBS, HOL), rectangular apertures
    "optiland/mirror.seq", "rayoptics/CODV_35571.seq", "rayoptics/achroMangin_ok.seq", "rayoptics/dar_test.seq",
    "rayoptics/dec_rev_tilt_test.seq", "rayoptics/dec_test.seq", "rayoptics/dec_tilt_test.seq",
    "rayoptics/folded_lenses.seq", "rayoptics/lens_reflection_test.seq", "rayoptics/mangin.seq",
    "rayoptics/paraboloid.seq", "rayoptics/paraboloid_f8.seq", "rayoptics/questar35.seq", "rayoptics/rc_f16.seq",
    "rayoptics/schmidt.seq", "rayoptics/schmidt_sph.seq", "rayoptics/threemir.seq", "rayoptics/tilt_test.seq",
    # telescopes with obscurations and coordinate breaks, a three-mirror Shafer design, a tilted lens
    "lenslibrary/JWST.zmx", "lenslibrary/Keck_f13.zmx", "lenslibrary/Shafer1980.zmx",
    "skzemax/e07_TiltDecenterAndMFOperand.zmx",
    "lenslibrary/Dyson1959.zmx",  # an object height on a system with a mirror (session 8)
}
#: Every other file is refused, in one line that names this (tests/data/README.md, "Load and refusal counts").
REFUSALS = {
    "deeplens/ef35mm_f2.0.zmx": "float by stop size (FLOA), but the stop (surface 6) has no semi-diameter",
    "optiland/curved_reflective_grating.zmx": "a diffraction grating (TYPE DGRATING)",
    "optiland/curved_transmission_grating.zmx": "a diffraction grating (TYPE DGRATING)",
    "optiland/flat_transmission_grating.zmx": "a diffraction grating (TYPE DGRATING)",
    "lenslibrary/Montero-Orille2011.zmx": "a diffraction grating (TYPE DGRATING)",
    "lenslibrary/toroidal_grating_spectrometer.zmx": "a toroidal diffraction grating (TYPE TOROGRAT)",
    "lenslibrary/double_amici_spect.zmx": "a tilted surface (TYPE TILTSURF)",
    "zospy/polarization_pupil_map_24.1.3.zmx": "a Jones-matrix surface (TYPE JONESMAT)",
    "rayoptics/CODV_65988.seq": "a diffractive surface (DIF)",
    "zospy/Pseudophakic.zmx": "non-sequential mode (MODE NSC)",
    "skzemax/e02_SimpleRayTrace.zmx": "non-sequential mode (MODE NSC)",
    "rayoptics/asp46.seq": "afocal",
    "lenslibrary/9201224.zmx": "surface 2: an EVENASPH r^2 term (PARM 1 = -4.6774e-06)",
    "lenslibrary/Miyamoto1964.zmx": "a field angle of 90°",
    "optrace/zmax_45374.zmx": "puts the sensor in front of its vertex",  # a negative lens's virtual image
    # glasses no catalog here has (each message lists the close names; glass_substitutions= loads them)
    "rayoptics/achroMangin.seq": "unknown glass 'SK19_Schott'",
    "lenslibrary/Kidger2004.zmx": "unknown glass 'FK51'",
    "lenslibrary/Liang2006a.zmx": "unknown glass 'COC'",
    "lenslibrary/prism_spect.zmx": "unknown glass 'SF66'",
    "kurvits/Nikon_1p25NA_60x_US7889433B2_MultiConfig_v2.zmx": "unknown glass 'LAH55'",
    "kurvits/Nikon_1p4NA_100x_US6519092B2_Embodiment_2_v2.zmx": "unknown glass 'LAF7'",
    "opticspy/doublet.seq": "unknown glass 'BSM24_OHARA'",
    "opticspy/triplet_stop.seq": "unknown glass 'BSM18_OHARA'",
    "opticspy/microscope.seq": "unknown glass 'FDS30_hoya'",
}


def _name(p: Path) -> str:
    return p.relative_to(DATA).as_posix()


def _load(path: Path) -> Prescription:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Prescription.from_file(path)


def test_corpus_is_what_the_readme_lists():
    assert len(FILES) >= 40 and len({p.parent.name for p in FILES}) >= 5
    readme = (DATA.parent / "README.md").read_text(encoding="utf-8")
    patterns = [w.strip("`,") for w in readme.split() if "*" in w]
    missing = [_name(p) for p in FILES if p.name not in readme and not any(fnmatch(p.name, w) for w in patterns)]
    assert not missing, f"files not listed in tests/data/README.md: {missing}"


#: The fast tier reads these (one of each kind of case); the slow tier reads every file.
CORPUS_FAST = {
    "rayoptics/US05831776-1.zmx",
    "rayoptics/US08427765-1.ZMX",
    "rayoptics/354710-C.zmx",
    "rayoptics/ACL3026U.zmx",
    "rayoptics/ASL5040-UV.zmx",
    "deeplens/zemax_double_gaussian.zmx",
    "deeplens/ef35mm_f2.0.zmx",
    "optiland/lens_thorlabs_iso_8859_1.zmx",
    "zospy/Pseudophakic.zmx",
    "rayoptics/ag_dblgauss.seq",
    "rayoptics/landscape_lens.seq",
    "rayoptics/CODV_65988_noDOE.seq",
    "optiland/one_mirror_up_45deg.zmx",
    "lenslibrary/2050024.zmx",
    "skzemax/e03_open_file_and_optimize.zmx",
    "lenslibrary/Miyamoto1964.zmx",
    "opticspy/XF_HW3_PB2.seq",
}


@pytest.mark.parametrize(
    "path", [pytest.param(p, marks=() if _name(p) in CORPUS_FAST else pytest.mark.slow, id=_name(p)) for p in FILES]
)
def test_every_file_loads_or_is_refused_in_one_line(path):
    if _name(path) in LOADS:
        p = _load(path)
        px = p.paraxial()
        assert math.isfinite(float(px.efl)) and float(px.entrance_pupil.radius) > 0
    elif _name(path) in LOADS_GENERAL:
        from svblur.lenses.general_trace import first_order

        p = _load(path)
        assert not p.rotationally_symmetric and first_order(p).entrance_pupil_radius > 0
    else:
        with pytest.raises(ValueError) as err:
            _load(path)
        msg = str(err.value)
        assert "\n" not in msg and path.name in msg and REFUSALS[_name(path)] in msg, msg


def test_every_file_is_listed_once():
    names = {_name(p) for p in FILES}
    assert not LOADS & LOADS_GENERAL and not (LOADS | LOADS_GENERAL) & set(REFUSALS)
    assert names == LOADS | LOADS_GENERAL | set(REFUSALS), names ^ (LOADS | LOADS_GENERAL | set(REFUSALS))


def _first_order(p: Prescription) -> list[float]:
    px = p.paraxial()
    vals = [
        px.efl,
        px.bfd,
        px.image_distance,
        px.entrance_pupil.z,
        px.entrance_pupil.radius,
        px.exit_pupil.z,
        px.f_number,
        px.working_f_number,
    ]
    out = [float(v) for v in vals]
    fh = px.field_height if px.field_height is not None else torch.tensor(1.0)
    return out + p.seidel(field_height=float(fh)).total.tolist()


def _close(a: list[float], b: list[float], rtol: float = 1e-12) -> bool:
    scale = max(abs(v) for v in a)
    return all(abs(x - y) <= rtol * max(abs(x), 1e-9 * scale) for x, y in zip(a, b, strict=True))


ROUND_TRIP_FAST = ("rayoptics/US08427765-1.ZMX", "deeplens/zemax_double_gaussian.zmx", "rayoptics/ag_dblgauss.seq")


@pytest.mark.parametrize(
    "path",
    [
        pytest.param(p, marks=() if _name(p) in ROUND_TRIP_FAST else pytest.mark.slow, id=_name(p))
        for p in FILES
        if _name(p) in LOADS
    ],
)
def test_loaded_files_round_trip(path, tmp_path):
    p = _load(path)
    ref = _first_order(p)
    p.to_zemax(tmp_path / "a.zmx")
    assert _close(_first_order(Prescription.from_zemax(tmp_path / "a.zmx")), ref)
    if p.entrance_pupil_diameter is not None or p.f_number is not None:
        if all(s.focal_length is None for s in p.surfaces):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                p.to_codev(tmp_path / "a.seq")
            if not any("n:v model glass" in str(w.message) for w in caught):
                # else a Zemax model glass's dP_gF that CODE V's n:v cannot hold (warned): indices differ
                assert _close(_first_order(Prescription.from_codev(tmp_path / "a.seq")), ref)


def test_numbers_of_real_files():
    # the 248 nm lithography lens: SILICA is fused silica (the efl +494.0 mm), one wavelength in use
    p = _load(DATA / "rayoptics/US05831776-1.zmx")
    assert p.wavelengths == (0.248e-3,) and float(p.paraxial().efl) == pytest.approx(494.0, abs=0.05)
    assert p.surfaces[0].material == "SILICA" and find_glass("SILICA").qualified_name == "CRYSTAL:F_SILICA"
    # object NA as Zemax defines it: NA = n0 sin(theta), paraxial slope tan(theta)
    assert float(p.paraxial().object_na) == pytest.approx(math.tan(math.asin(0.15)), rel=1e-12)


def test_glass_warnings_point_at_the_caller_once():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Prescription.from_file(DATA / "rayoptics/US08427765-1.ZMX")
    molded = [w for w in caught if "L-TIM28_MOLD" in str(w.message)]
    assert len(molded) == 1 and molded[0].filename == __file__
    assert "OHARA:L-TIM28" in str(molded[0].message)


def test_unknown_glass_is_an_error_unless_substituted_or_modelled():
    text = _zmx(first=" STOP\n CURV 0.02\n DISZ 5\n GLAS XK-77 0 0 1.5 40\n")
    with pytest.raises(ValueError, match=r"<zmx>:10: surface 1: unknown glass 'XK-77'.*glass_substitutions"):
        read_zemax_text(text)
    assert read_zemax_text(text, glass_substitutions={"XK-77": "N-K5"}).surfaces[0].material == "N-K5"
    with pytest.warns(UserWarning, match="XK-77.*model glass n_d=1.5, V_d=40"):
        assert read_zemax_text(text, unknown_glass="model").surfaces[0].material == (1.5, 40.0, 0.0)  # its dP_gF
    # B270 (SCHOTT's B 270 window glass, the Thorlabs condenser's) is in the MISC catalog
    acl = _load(DATA / "rayoptics/ACL3026U.zmx")
    assert find_glass("B270").qualified_name == "MISC:B270"
    assert float(acl.paraxial().efl) == pytest.approx(26.0, abs=0.1)


def test_glass_names_as_programs_and_users_write_them():
    lam = torch.tensor([0.4e-3, 0.6e-3], dtype=torch.float64)
    for alias, real in (("SILICA", "F_SILICA"), ("C79-80", "F_SILICA"), ("Si", "SILICON"), ("Ge", "GERMANIUM")):
        assert torch.equal(
            refractive_index(alias, lam * (10 if real in ("SILICON", "GERMANIUM") else 1)),
            refractive_index(real, lam * (10 if real in ("SILICON", "GERMANIUM") else 1)),
        )
    assert resolve_glass("NSSK2_SCHOTT")[0].qualified_name == "SCHOTT:N-SSK2"
    assert resolve_glass("BK7_SCHOTT_LEGACY")[0].qualified_name == "SCHOTT_LEGACY:BK7"
    assert resolve_glass("E-LAFH3")[0].qualified_name == "HIKARI:J-LAFH3"
    g, note = resolve_glass("L-TIM28_MOLD")
    assert g.qualified_name == "OHARA:L-TIM28" and note is not None and "molded" in note
    with pytest.raises(ValueError, match="close names"):
        resolve_glass("N-BK8")


def test_ideal_thin_lens_closed_forms():
    f = 40.0
    p = Prescription(
        [Surface(math.inf, 0.0, stop=True, focal_length=f), Surface(math.inf, None)],
        entrance_pupil_diameter=10.0,
        field_angle=5.0,
    )
    px = p.paraxial()
    assert float(px.efl) == pytest.approx(f, rel=1e-14) and float(px.bfd) == pytest.approx(f, rel=1e-14)
    assert float(px.chief.y_image) == pytest.approx(f * math.tan(math.radians(5.0)), rel=1e-13)
    assert float(p.seidel().total.abs().max()) == 0.0  # perfect imaging
    # Gaussian lens law at finite conjugates: 1/s' = 1/f - 1/s
    q = p.replace(object_distance=200.0)
    assert float(q.paraxial().image_distance) == pytest.approx(1.0 / (1.0 / f - 1.0 / 200.0), rel=1e-13)


def test_qcon_polynomials_and_their_even_asphere():
    # Forbes (2010) Eq. (2.5): Q0 = 1, Q1 = -(5 - 6x), Q2 = 15 - 14x(3 - 2x), Q3 = -{35 - 12x[14 - x(21 - 10x)]}
    assert qcon_polynomial(1) == (Fraction(-5), Fraction(6))
    assert qcon_polynomial(2) == (Fraction(15), Fraction(-42), Fraction(28))
    assert qcon_polynomial(3) == (Fraction(-35), Fraction(168), Fraction(-252), Fraction(120))
    a, rn = (1e-3, -2e-4, 5e-5, 3e-6), 7.0
    asp = qcon_to_even_asphere(a, rn)
    for r in (0.5, 3.0, 7.0):
        u2 = (r / rn) ** 2
        direct = (
            u2
            * u2
            * sum(
                ai * float(sum(c * Fraction(u2) ** k for k, c in enumerate(qcon_polynomial(m))))
                for m, ai in enumerate(a)
            )
        )
        poly = sum(c * r ** (4 + 2 * k) for k, c in enumerate(asp))
        assert poly == pytest.approx(direct, rel=1e-12, abs=1e-18)
    text = (
        "MODE SEQ\nUNIT MM\nENPD 4\nSURF 0\n DISZ INFINITY\nSURF 1\n STOP\n TYPE QED_TYPE\n CURV 0.05\n"
        "XDAT 1 1\nXDAT 2 4\nXDAT 3 7\nXDAT 4 1e-3\nXDAT 5 -2e-4\nXDAT 6 5e-5\nXDAT 7 3e-6\n DISZ 3\n GLAS N-BK7\n"
        "SURF 2\n DISZ 30\nSURF 3\n"
    )
    assert read_zemax_text(text).surfaces[0].aspheric == pytest.approx(asp, rel=1e-15)
    from svblur.lenses.shapes import ForbesQbfs

    # Q-bfs (XDAT 1 = 0): the departure on the conic, not an even asphere (tests/test_general_lensfiles.py)
    qbfs = read_zemax_text(text.replace("XDAT 1 1", "XDAT 1 0")).surfaces[0]
    assert qbfs.shape == ForbesQbfs(norm_radius=7.0, coefficients=(1e-3, -2e-4, 5e-5, 3e-6)) and qbfs.aspheric == ()


def test_wavm_fillers_and_object_medium():
    base = (
        "MODE SEQ\nENPD 4\nFTYP 0 0 1 2 0 0 0\nWAVM 1 0.5 1\nWAVM 2 0.6 1\nWAVM 3 0.55 1\nWAVM 4 0.55 1\n"
        "SURF 0\n DISZ 100\n GLAS WATER_PLACEHOLDER\nSURF 1\n STOP\n CURV 0.05\n DISZ 3\n GLAS N-BK7\n"
        "SURF 2\n DISZ 30\nSURF 3\n"
    )
    p = read_zemax_text(base, glass_substitutions={"WATER_PLACEHOLDER": 1.333})
    assert p.wavelengths == (0.5e-3, 0.6e-3) and p.object_material == 1.333
    n = float(refractive_index("N-BK7", 0.5e-3))
    # the first surface refracts from water: power (n - 1.333) c; the flat back adds none
    assert float(p.paraxial().power) == pytest.approx((n - 1.333) * 0.05, rel=1e-12)


@pytest.mark.slow
def test_optiland_agrees():
    """Same indices in both programs: first-order data and Seidel sums to 1e-6 (tests/data/README.md)."""
    optiland = pytest.importorskip("optiland.fileio")
    from optiland.materials import IdealMaterial

    checked, flipped = 0, set()
    for path in FILES:
        if _name(path) not in LOADS or _name(path) in CURVATURES_WITHOUT_RDM:  # optiland reads radii there
            continue
        p = _load(path)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                load = optiland.load_zemax_file if path.suffix.lower() == ".zmx" else optiland.load_codev_file
                o = load(str(path))
                o.paraxial.f2()
        except Exception:  # optiland cannot read it (listed in tests/data/README.md)
            continue
        scale = 25.4 if "circular_aperture" in path.name else 1.0  # UNIT IN: optiland keeps lens units
        n = p.tensors([p.wavelength]).index[..., 0, :].tolist()
        for i, srf in enumerate(o.surface_group.surfaces):
            srf._material_post = IdealMaterial(n[min(i, len(n) - 1)])
        px = p.paraxial()
        import numpy as np

        def v(x: object) -> float:
            return float(np.asarray(x).ravel()[0])

        # optiland's f2 is the rear focal length n' f (its F/# f2/EPD): cots_objective's image is in water
        n_image = n[-1]
        ours = [float(px.efl) * n_image, 2 * float(px.entrance_pupil.radius), float(px.f_number) * n_image]
        theirs = [v(o.paraxial.f2()) * scale, v(o.paraxial.EPD()) * scale, v(o.paraxial.FNO())]
        floating = p.entrance_pupil_diameter is None and p.f_number is None
        if floating:  # FLOA: optiland takes the stop's DIAM, a semi-diameter, for the stop's diameter
            theirs = [theirs[0], 2.0 * theirs[1], theirs[2] / 2.0]
        assert ours == pytest.approx(theirs, rel=1e-6), path.name
        # US05831776: optiland imposes the file's telecentric object space on the chief ray (README)
        # optiland's Seidel sums have no aspheric (A4) term, only the conic's
        aspheric = any(any(float(a) != 0 for a in srf.aspheric) for srf in p.surfaces)
        fielded = p.field_angle is not None or p.field_height is not None
        # an ideal lens (PARAXIAL) adds no Seidel sums in svblur; optiland's reading of 2050024's adds to S_V
        ideal = any(srf.focal_length is not None for srf in p.surfaces)
        if _ftyp(path) == 3:
            # a real image height: both programs' real chief rays of the largest field land at the same height
            # on the image surface (svblur solves for its paraxial field; optiland for its object slope). Their
            # Seidel fields differ: optiland's is the paraxial chief ray of that height on the image surface
            from svblur.lenses import zemax

            chief = o.trace_generic(Hx=0, Hy=1, Px=0, Py=0, wavelength=o.primary_wavelength)
            ours_h = zemax._real_chief_height(p.replace(ray_aiming="off"), float(p.field_height))
            assert ours_h == pytest.approx(v(chief.y) * scale, rel=1e-3), path.name  # aiming: theirs paraxial
            if p.ray_aiming != "real":
                assert ours_h == pytest.approx(v(chief.y) * scale, rel=1e-9), path.name
            fielded = False
        if fielded and not floating and not aspheric and not ideal and path.name != "US05831776-1.zmx":
            s_o = [-float(x) * scale for x in np.asarray(o.aberrations.seidels()).ravel()]
            ours_s = p.seidel().total.tolist()
            if ours_s[1] * s_o[1] < 0:  # S_II and S_V are odd in each ray: a ray of the other sign flips both
                s_o[1], s_o[4] = -s_o[1], -s_o[4]
                flipped.add(_name(path))
            assert ours_s == pytest.approx(s_o, rel=1e-6, abs=1e-9 * max(map(abs, s_o))), path.name
        checked += 1
    assert checked == len(LOADS - CURVATURES_WITHOUT_RDM)  # optiland reads every other file svblur loads
    # optiland's chief ray starts at a positive object height (FTYP 1), its marginal ray with a positive slope;
    # svblur's chief ray has a positive image height and its marginal ray meets the pupil's top edge. They
    # differ in one ray's sign for an inverted image of an object height (EP0770895A2, m = -0.25) and for a
    # virtual entrance pupil before the object (5000548b, Liang2002b: svblur's marginal ray slopes down)
    assert flipped == {"patent_to_zemax/EP0770895A2-embodiment-1.zmx", "lenslibrary/5000548b.zmx",
                       "lenslibrary/Liang2002b.zmx"}, flipped


def _ftyp(path: Path) -> int | None:
    """A .zmx file's field type (FTYP's first number; 0 without one), None for a .seq file."""
    from svblur.lenses.zemax import decode_zemax

    if path.suffix.lower() != ".zmx":
        return None
    rows = [ln.split() for ln in decode_zemax(path.read_bytes()).splitlines() if ln.startswith("FTYP")]
    return int(rows[0][1]) if rows else 0


#: .seq files without RDM whose numbers are curvatures: svblur reads them so with a warning (read as
#: radii, CODE V's default, they describe no lens); ray-optics, which wrote them, reads curvatures
CURVATURES_WITHOUT_RDM = {"rayoptics/landscape_lens.seq", "rayoptics/singlet.seq", "rayoptics/test.seq"}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CURVATURES_WITHOUT_RDM))
def test_rayoptics_agrees_on_seq_files_without_rdm(name):
    """With the same indices (ray-optics resolves 'bk7'/'f2' to other makers' glasses), efl agrees with
    ray-optics, which reads these files as curvatures, to 1e-9; EPD and bfd where both define them alike
    (ray-optics's F/# of the finite-conjugate singlet is not efl/EPD; test.seq's bfd is measured from
    its trailing flat surface by svblur and from the curved one before it by ray-optics)."""
    from pathlib import Path as _P

    cmdproc = pytest.importorskip("rayoptics.codev.cmdproc")
    medium = pytest.importorskip("opticalglass.opticalmedium")
    handler = getattr(cmdproc, "_fh", None)  # ray-optics logs to ./cv_cmd_proc.log: not here
    if handler is not None and handler in cmdproc.logger.handlers:
        cmdproc.logger.removeHandler(handler)
    with pytest.warns(UserWarning, match="no RDM command.*read as curvatures"):
        p = Prescription.from_file(DATA / name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        opm, _ = cmdproc.read_lens(_P(DATA / name))
        sm = opm["seq_model"]
        n = p.tensors([sm.central_wavelength() * 1e-6]).index[..., 0, :].tolist()
        for i, gap in enumerate(sm.gaps[1:]):
            gap.medium = medium.ConstantIndex(n[i + 1] if i + 1 < len(n) else 1.0, "svblur")
        opm.update_model()
    fod = opm["analysis_results"]["parax_data"].fod
    px = p.paraxial()
    assert float(px.efl) == pytest.approx(fod.efl, rel=1e-9)
    if "singlet" not in name:
        assert 2 * float(px.entrance_pupil.radius) == pytest.approx(2 * fod.enp_radius, rel=1e-9)
    if "test.seq" not in name:
        assert float(px.bfd) == pytest.approx(fod.bfl, rel=1e-9)


def test_ideal_thin_lens_real_rays_image_perfectly():
    from svblur.lenses import trace_rays

    f = 40.0
    lens = Prescription(
        [Surface(math.inf, 10.0, stop=True, semi_diameter=5.0), Surface(math.inf, None, focal_length=f)],
        field_angle=5.0,
    )
    # a tilted collimated beam: every real ray lands on the Gaussian image point f tan(theta)
    h = f * math.tan(math.radians(5.0))
    tr = trace_rays(lens, 0.0, h, n_radial=6, n_angular=12)
    assert bool(tr.valid.all())
    assert float((tr.y - h).abs().max()) < 1e-12 and float(tr.x.abs().max()) < 1e-12
    # on axis the lens's phase brings the collimated beam to focus in phase: no OPD
    assert float(trace_rays(lens, 0.0, 0.0, n_radial=6, n_angular=12).opd.abs().max()) < 1e-12
    # finite conjugates: the object point at height Y, 150 mm in front of the lens, images at -(s'/s) Y
    near = lens.replace(object_distance=140.0, field_angle=None, field_height=-1.0)
    sp = 1.0 / (1.0 / f - 1.0 / 150.0)
    assert float(near.image_distance) == pytest.approx(sp, rel=1e-12)
    tr = trace_rays(near, 0.0, -1.0, n_radial=6, n_angular=12)
    assert float((tr.y + 1.0).abs().max()) < 1e-11


def test_odd_asphere_sag_slope_and_real_rays():
    from svblur.lenses import trace_rays
    from svblur.lenses._surfaces import sag, sag_slope

    b3, b5 = 2e-4, -3e-7
    u = torch.tensor([0.0, 1.0, 4.0, 9.0], dtype=torch.float64)
    r = u.sqrt()
    zero = torch.zeros(1, dtype=torch.float64)
    odd = torch.tensor([b3, b5], dtype=torch.float64)
    z, _ = sag(u, zero, zero, zero[:0], odd)
    assert torch.allclose(z, b3 * r**3 + b5 * r**5, rtol=1e-14, atol=0)
    ds, _ = sag_slope(u, zero, zero, zero[:0], odd)  # ds/du, so dz/dr = 2 r ds/du
    assert torch.allclose(2 * r * ds, 3 * b3 * r**2 + 5 * b5 * r**4, rtol=1e-14, atol=0)
    # a flat-based odd surface into glass, then a flat back: closed-form Snell at the tilted normal
    n = 1.5
    lens = Prescription(
        [Surface(math.inf, 4.0, n, stop=True, odd_aspheric=(b3, b5)), Surface(math.inf, 50.0)],
        entrance_pupil_diameter=10.0,
        ray_aiming="paraxial",
    )
    plain = lens.replace(surfaces=[Surface(math.inf, 4.0, n, stop=True), Surface(math.inf, 50.0)])
    with pytest.raises(ValueError):
        plain.paraxial()  # afocal without the odd terms: the odd terms add no paraxial power either
    lens = lens.replace(surfaces=[lens.surfaces[0].replace(radius=200.0), lens.surfaces[1]])
    py = torch.tensor([0.3, 0.6, 0.9], dtype=torch.float64)
    tr = trace_rays(lens, 0.0, 0.0, pupil=(torch.zeros(3), py), ray_aiming="paraxial")
    h = 5.0 * py
    c = 1.0 / 200.0
    slope = c * h / torch.sqrt(1 - c * c * h * h) + 3 * b3 * h**2 + 5 * b5 * h**4  # dz/dr of the surface
    incidence = torch.atan(slope)  # a ray along +z meets the normal at this angle
    inside = incidence - torch.asin(torch.sin(incidence) / n)  # its angle to the axis in the glass (toward it)
    out_angle = torch.asin(n * torch.sin(inside))  # after the flat back face
    assert torch.allclose(tr.M[0], -torch.sin(out_angle), rtol=1e-12, atol=1e-15)
    # the odd terms leave the first-order data alone
    sphere = lens.replace(surfaces=[lens.surfaces[0].replace(odd_aspheric=()), lens.surfaces[1]])
    assert float(lens.paraxial().efl) == float(sphere.paraxial().efl)


def test_odd_asphere_round_trips_through_zemax(tmp_path):
    p = Prescription(
        [
            Surface(30.0, 4.0, "N-BK7", stop=True, aspheric=(1e-6,), odd_aspheric=(2e-5, 0.0, -1e-9)),
            Surface(-80.0, None),
        ],
        entrance_pupil_diameter=8.0,
        field_angle=3.0,
    )
    p.to_zemax(tmp_path / "odd.zmx")
    text = (tmp_path / "odd.zmx").read_text()
    assert "TYPE ODDASPHE" in text and "PARM 3 2e-05" in text
    q = Prescription.from_zemax(tmp_path / "odd.zmx")
    assert q.surfaces[0].odd_aspheric == (2e-5, 0.0, -1e-9) and q.surfaces[0].aspheric == (1e-6,)
    with pytest.raises(ValueError, match="ODDASPHE r\\^2 term"):
        read_zemax_text(text.replace("PARM 2 0.0", "PARM 2 0.001"))
    with pytest.raises(ValueError, match="ODDASPHE r\\^1 term .*a cone at the vertex"):
        read_zemax_text(text.replace("PARM 1 0.0", "PARM 1 0.001", 1))


#: The corpus files that set an asphere's r or r² term (the reader refuses them: REFUSALS).
R2_TERM_FILES = {"lenslibrary/9201224.zmx"}


def test_no_corpus_file_has_an_r_or_r2_asphere_term():
    """The reader refuses EVENASPH PARM 1 (r²) and ODDASPHE PARM 1, 2 (r, r²); only the files of
    R2_TERM_FILES set them (tests/data/README.md). Scanned from the text, not the reader, so a file
    added with such a term makes this fail and the README claim is revisited."""
    seen, found = 0, set()
    for path in sorted(DATA.rglob("*")):
        if path.suffix.lower() != ".zmx":
            continue
        kind = None
        for line in path.read_bytes().decode("latin-1").replace("\x00", "").splitlines():
            w = line.split()
            if not w:
                continue
            if w[0] == "SURF":
                kind = None
            elif w[0] == "TYPE":
                kind = w[1] if len(w) > 1 else None
            elif w[0] == "PARM" and kind in ("EVENASPH", "ODDASPHE") and len(w) > 2:
                low = {"EVENASPH": (1,), "ODDASPHE": (1, 2)}[kind]
                seen += 1
                if int(w[1]) in low and float(w[2]) != 0.0:
                    found.add(_name(path))
    assert seen > 20  # the corpus files with EVENASPH/ODDASPHE surfaces were scanned
    assert found == R2_TERM_FILES and R2_TERM_FILES <= set(REFUSALS)


def _zmx(system: str = "", surface: str = "", first: str = " STOP\n CURV 0.02\n DISZ 5\n GLAS N-BK7\n") -> str:
    return (
        f"MODE SEQ\nUNIT MM\n{system or 'ENPD 10'}\nSURF 0\n DISZ 200\nSURF 1\n{first}{surface}"
        "SURF 2\n CURV -0.02\n DISZ 40\nSURF 3\n"
    )


def test_aperture_kinds_as_zemax_defines_them():
    # paraxial working F/#: 1/(2 n' |u'|) of the marginal ray at these conjugates
    assert float(read_zemax_text(_zmx("FNUM 6 1")).paraxial().working_f_number) == pytest.approx(6.0, rel=1e-12)
    # object cone angle: the marginal ray's object-space angle (its paraxial slope tan 3 deg)
    cone = read_zemax_text(_zmx("OBNA 3 1")).paraxial()
    assert float(cone.object_na) == pytest.approx(math.tan(math.radians(3.0)), rel=1e-12)
    with pytest.raises(ValueError, match=r"<zmx>:\d+: float by stop size \(FLOA\), but the stop \(surface 1\)"):
        read_zemax_text(_zmx("FLOA"))


def test_unknown_keys_and_configurations_warn_once_each():
    text = _zmx("ENPD 10\nMNUM 3 1\nFOOB 1\nBARZ 2", " QUUX 5\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_zemax_text(text)
    msgs = [str(w.message) for w in caught]
    assert sum("not known to svblur" in m for m in msgs) == 1
    unknown = next(m for m in msgs if "not known" in m)
    assert "FOOB (line 5)" in unknown and "BARZ (line 6)" in unknown and "QUUX" in unknown
    mnum = "3 configurations (MNUM); read as configuration 1, the one the surface data hold"
    assert sum(mnum in m for m in msgs) == 1
    assert all(w.filename == __file__ for w in caught)


def test_pickups_dummies_and_vignetting():
    # a glass pickup (GLAS ___BLANK 2 1: surface 1's glass), a DIAM 0 dummy and an all-zero coordinate break
    text = (
        "MODE SEQ\nENPD 8\nFTYP 0 0 2 1 0 0 0\nYFLN 0 5\nVDYN 0 0.2\nSURF 0\n DISZ INFINITY\n"
        "SURF 1\n STOP\n CURV 0.02\n DISZ 4\n GLAS N-BK7\nSURF 2\n CURV -0.01\n DISZ 1\n"
        "SURF 3\n CURV 0.015\n DISZ 4\n GLAS ___BLANK 2 1 0 0\nSURF 4\n DISZ 2\n DIAM 0 1 0 0 1\n"
        "SURF 5\n TYPE COORDBRK\n PARM 1 0\n DISZ 30\nSURF 6\n"
    )
    with pytest.warns(UserWarning, match="vignetting factors \\(VDYN\\) are stored in Prescription.field_points"):
        p = read_zemax_text(text)
    assert p.surfaces[2].material == "N-BK7" and p.surfaces[3].semi_diameter is None
    assert p.surfaces[3].drawn_semi_diameter == 0.0 and len(p.surfaces) == 5
    assert p.field_angle == 5.0
    assert p.field_points == (FieldPoint(0.0, 0.0), FieldPoint(0.0, 1.0, vdy=0.2))


def test_vignetting_factors_are_stored_per_field_and_round_trip(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = Prescription.from_zemax(DATA / "rayoptics/US00583336-2-scaled.zmx")
    # the file's VDYN/VCXN/VCYN columns, field by field (FTYP's field count), relative to the largest field
    assert [fp.vdy for fp in p.field_points] == [0.0, 6.208442661354e-2, 5.473246586901e-2]
    assert [fp.vcy for fp in p.field_points] == [0.0, 1.556542586327e-1, 3.64762539196e-1]
    assert [fp.vcx for fp in p.field_points] == [0.0, 2.455956935883e-3, 2.0477435112e-3]
    assert max(math.hypot(fp.hx, fp.hy) for fp in p.field_points) == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = Prescription.from_zemax(_write(tmp_path, p))
    for a, b in zip(q.field_points, p.field_points, strict=True):
        assert a == pytest.approx(b, rel=1e-15, abs=1e-15)
    assert Prescription.from_dict(p.to_dict()).field_points == p.field_points
    assert p.scaled(2.0).field_points == p.field_points  # relative coordinates, dimensionless factors
    with pytest.raises(ValueError, match="compression factors"):
        p.replace(field_points=[(0.0, 1.0, 0.0, 0.0, 1.0)])
    with pytest.raises(TypeError, match="field_points\\[0\\]"):
        p.replace(field_points=["x"])


def _write(tmp_path, p):
    p.to_zemax(tmp_path / "v.zmx")
    return tmp_path / "v.zmx"


def test_codev_apertures_glass_codes_and_radius_mode():
    from svblur.lenses.codev import read_codev_text

    base = "RDM\nLEN\n{ap}\nWL 587.56\nSO 0 {so}\nS 40 5 517000.520000\n STO\nS -60 50\nSI 0 0\nGO\n"
    p = read_codev_text(base.format(ap="NA 0.1", so="1e10"))
    assert p.surfaces[0].material == (1.517, 52.0)
    assert float(p.paraxial().marginal.u[..., -1].abs()) == pytest.approx(math.tan(math.asin(0.1)), rel=1e-12)
    q = read_codev_text(base.format(ap="NAO 0.05", so="300"))
    assert float(q.paraxial().object_na) == pytest.approx(math.tan(math.asin(0.05)), rel=1e-12)
    # without RDM the numbers are radii (CODE V's default); curvatures there describe no lens and say so
    with pytest.raises(ValueError, match=r"<seq>:5: surface 1: radius 0.025 is smaller than the beam.*RDM N"):
        read_codev_text(base.format(ap="EPD 10", so="1e10").replace("RDM\n", "").replace("S 40", "S 0.025"))
    radii = read_codev_text(base.format(ap="EPD 10", so="1e10"))
    # without RDM, numbers that describe no lens as radii but one as curvatures are read as curvatures
    # (ray-optics writes its files so), and a warning says it
    no_rdm = (base.format(ap="EPD 10", so="1e10").replace("RDM\n", "").replace("S 40", "S 0.025")
              .replace("S -60", "S -0.016666666666666666"))
    with pytest.warns(UserWarning, match="no RDM command.*read as curvatures"):
        guessed = read_codev_text(no_rdm)
    assert float(guessed.paraxial().efl) == pytest.approx(float(radii.paraxial().efl), rel=1e-14)
    curv = read_codev_text(
        base.format(ap="EPD 10", so="1e10")
        .replace("RDM\n", "RDM N\n")
        .replace("S 40", "S 0.025")
        .replace("S -60", "S -0.016666666666666666")
    )
    assert float(curv.surfaces[0].radius) == pytest.approx(40.0, rel=1e-15)
    assert float(curv.paraxial().efl) == pytest.approx(float(radii.paraxial().efl), rel=1e-14)


def test_catalog_glass_that_disagrees_with_the_file_is_named():
    text = _zmx(first=" STOP\n CURV 0.02\n DISZ 5\n GLAS N-BK7 0 0 1.6 40\n")
    with pytest.warns(UserWarning, match=r"glass 'N-BK7' is SCHOTT:N-BK7 with n_d 1.5168, but the file's GLAS line"):
        p = read_zemax_text(text)
    assert p.surfaces[0].material == "N-BK7"


def test_misc_materials_by_the_names_lens_files_use():
    # OpticStudio's MISC names resolve (PMMA n_d 1.4906: Sultanova et al. 2009); water at the sodium D
    # line, 20 °C, is 1.33299 relative to air (CRC Handbook): the absolute index is 2.7e-4 above it
    lam_d = torch.tensor([0.5875618e-3], dtype=torch.float64)
    assert float(refractive_index("PMMA", lam_d)) == pytest.approx(1.4906, abs=2e-4)
    assert float(refractive_index("ACRYLIC", lam_d)) == float(refractive_index("MISC:PMMA", lam_d))
    water = float(refractive_index("WATER", torch.tensor([0.5893e-3], dtype=torch.float64)))
    assert water / 1.000273 == pytest.approx(1.33299, abs=3e-5)
    assert resolve_glass("H2O")[0].qualified_name == "MISC:WATER"


def test_new_fields_serialise_scale_and_stack():
    p = Prescription(
        [
            Surface(30.0, 4.0, "N-BK7", stop=True, odd_aspheric=(2e-5,)),
            Surface(-80.0, 5.0),
            Surface(math.inf, None, focal_length=60.0),
        ],
        entrance_pupil_diameter=8.0,
        field_angle=3.0,
        object_distance=500.0,
        object_material=(1.333, 55.8),
    )
    assert Prescription.from_dict(p.to_dict()) == p
    q = p.scaled(2.0)
    assert q.surfaces[0].odd_aspheric == pytest.approx((2e-5 / 4,)) and q.surfaces[2].focal_length == 120.0
    assert float(q.paraxial().efl) == pytest.approx(2 * float(p.paraxial().efl), rel=1e-12)
    batch = Prescription.stack([p, p.replace(entrance_pupil_diameter=6.0)])
    assert batch.batch_shape == (2,) and batch.object_material == (1.333, 55.8)
    with pytest.raises(ValueError, match="object-space medium"):
        Prescription.stack([p, p.replace(object_material="air")])


def test_malformed_lines_are_refused_naming_the_line():
    with pytest.raises(ValueError, match=r"^<zmx>:9: surface 1: malformed DISZ line 'DISZ': too few values$"):
        read_zemax_text(_zmx().replace(" DISZ 5\n", " DISZ\n"))
    with pytest.raises(ValueError, match=r"^<zmx>:8: surface 1: not a number: 'nan'"):
        read_zemax_text(_zmx().replace(" CURV 0.02\n", " CURV nan\n"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rayoptics/US08427765-1.ZMX", "rayoptics/ag_dblgauss.seq"])
def test_damaged_files_load_or_are_refused_never_crash(name):
    """Lines dropped, cut short, doubled or given bad numbers: a ValueError or a lens, nothing else."""
    import random

    from svblur.lenses.codev import read_codev_text
    from svblur.lenses.zemax import decode_zemax

    reader = read_codev_text if name.endswith(".seq") else read_zemax_text
    lines = decode_zemax((DATA / name).read_bytes()).splitlines()
    rng = random.Random(0)
    for _ in range(40):
        ls = list(lines)
        i = rng.randrange(len(ls))
        toks = ls[i].split()
        op = rng.randrange(4)
        if op == 0:
            del ls[i]
        elif op == 1 and toks:
            ls[i] = toks[0]
        elif op == 2 and len(toks) > 1:
            toks[rng.randrange(1, len(toks))] = rng.choice(["x", "nan", "inf", "-1", "0", "1e400"])
            ls[i] = " ".join(toks)
        else:
            ls.insert(i, ls[i])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                reader("\n".join(ls)).paraxial()
            except ValueError as err:
                assert "\n" not in str(err)


@pytest.mark.cpu_only(reason="CLI and file IO")
def test_simulate_takes_a_codev_file_in_both_modes(tmp_path):
    # --lens FILE.seq (and [prescription] file = "x.seq") reach Prescription.from_file in both modes
    import imageio.v3 as iio
    import numpy as np

    from svblur.simulate import main

    seq = tmp_path / "cooke.seq"
    shutil.copy(DATA / "optiland" / "cooke_triplet.seq", seq)
    (tmp_path / "in").mkdir()
    (tmp_path / "depth").mkdir()
    img = (np.random.default_rng(0).random((12, 16)) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "in" / "a.png", img)
    iio.imwrite(tmp_path / "depth" / "a.png", np.full((12, 16), 700, np.uint16))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([str(tmp_path / "in"), str(tmp_path / "o1"), "--lens", str(seq), "--explain"]) == 0
        base = [str(tmp_path / "in"), str(tmp_path / "o2"), "--depth", str(tmp_path / "depth"), "--pixel-pitch",
                "0.05", "--focus-distance", "3000", "--quiet"]
        assert main(base + ["--lens", str(seq), "--model", "gaussian"]) == 0
    side = json.loads((tmp_path / "o2" / "a.png.json").read_text())
    assert side["optics"] == str(seq)
    spec = tmp_path / "lens.toml"
    spec.write_text('[prescription]\nfile = "cooke.seq"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([str(tmp_path / "in"), str(tmp_path / "o3"), "--lens", str(spec), "--explain"]) == 0


def test_vignetting_factors_give_the_pupil_the_apertures_leave():
    """The file's intent: OpticStudio's vignetting factors of US00583336 (set from its apertures, with
    real ray aiming) give the vignetted pupil whose top and bottom rays just pass the apertures."""
    from svblur.lenses import trace_rays
    from svblur.lenses.vignetting import apply_vignetting, field_fraction, vignetted_pupil_mask, vignetting_factors

    p = _load(DATA / "rayoptics/US00583336-2-scaled.zmx")
    assert p.ray_aiming == "real"
    y_max = float(p.paraxial().chief.y_image)
    py = torch.linspace(-1, 1, 401, dtype=torch.float64)
    px = torch.zeros_like(py)
    for fp in p.field_points[1:]:
        angle = math.radians(fp.hy * float(p.field_angle))
        y = y_max * math.tan(angle) / math.tan(math.radians(float(p.field_angle)))  # the paraxial chief height
        clipped = trace_rays(p, 0.0, y, pupil=(px, py), plane="sensor", wavelengths=[p.wavelength])
        assert field_fraction(p, clipped.paraxial_x, clipped.paraxial_y)[1] == pytest.approx(fp.hy, rel=1e-12)
        passing = py[clipped.valid[0]]
        vdy, vcy = fp.vdy, fp.vcy
        # the aperture-limited pupil spans the vignetted one, [VDY - (1 - VCY), VDY + (1 - VCY)], to 0.01
        assert float(passing.min()) == pytest.approx(vdy - (1 - vcy), abs=0.01)  # (the grid's step is 0.005)
        assert float(passing.max()) == pytest.approx(vdy + (1 - vcy), abs=0.01)
        inside = vignetted_pupil_mask(px, py, vignetting_factors(p, torch.tensor(0.0), torch.tensor(fp.hy)))
        assert float((inside ^ clipped.valid[0]).double().mean()) < 0.01
    # applied to an unclipped trace: the rays outside drop (reason 2), the weights renormalise, and the
    # light kept is the ellipse's share of the pupil, (1 - VCX)(1 - VCY) (it lies inside the unit disc)
    fp = p.field_points[1]
    y = y_max * math.tan(math.radians(fp.hy * 24.0)) / math.tan(math.radians(24.0))
    full = trace_rays(p, torch.tensor([0.0, 0.0]), torch.tensor([0.0, y]), clip=False, n_radial=16, n_angular=32,
                      wavelengths=[p.wavelength], plane="sensor")
    vig = apply_vignetting(p, full)
    assert float(vig.lost[0, 0]) == pytest.approx(0.0, abs=1e-12)  # on axis: no factors
    assert float(1 - vig.lost[1, 0]) == pytest.approx((1 - fp.vcx) * (1 - fp.vcy), abs=0.01)
    assert torch.allclose(vig.weight.sum(-1), torch.ones(2, 1, dtype=torch.float64), rtol=1e-12)
    assert bool((vig.reason[1, 0][~vig.valid[1, 0]] == 2).all())
    # a symmetric lens: the same field along +x has the pupil turned by 90 degrees with it
    a = vignetted_pupil_mask(px, py, vignetting_factors(p, torch.tensor(0.0), torch.tensor(fp.hy)))
    b = vignetted_pupil_mask(py, -px, vignetting_factors(p, torch.tensor(fp.hy), torch.tensor(0.0)))
    assert torch.equal(a, b)
    assert apply_vignetting(p.replace(field_points=None), full) is not None


def test_codev_vignetting_factors_are_zemax_factors():
    # CODE V's VUY/VLY cut the pupil's upper and lower edges: ag_dblgauss's 2nd field (VUY 0.2,
    # VLY 0.25) keeps pupil y in [-0.75, 0.8], the 3rd (0.4, 0.4) in [-0.6, 0.6]
    from svblur.lenses.vignetting import vignetted_pupil_mask, vignetting_factors

    p = _load(DATA / "rayoptics/ag_dblgauss.seq")
    assert [fp.hy for fp in p.field_points] == pytest.approx([0.0, 10.0 / 14.0, 1.0], rel=1e-9)
    py = torch.tensor([-0.7501, -0.7499, 0.7999, 0.8001], dtype=torch.float64)
    inside = vignetted_pupil_mask(torch.zeros(4), py, vignetting_factors(p, torch.tensor(0.0),
                                                                         torch.tensor(p.field_points[1].hy)))
    assert inside.tolist() == [False, True, True, False]
    fp = p.field_points[2]
    assert (fp.vdy, fp.vcy, fp.vdx, fp.vcx) == (0.0, 0.4, 0.0, 0.0)


def test_real_ray_kernels_apply_the_files_vignetting_factors():
    """real_ray_kernel restricts each field's pupil to the file's vignetted pupil: at the 2nd field of
    US00583336 it loses more light than the apertures alone clip (the factors were set with real
    aiming, the kernel's trace differs slightly) and its centroid moves; on axis (no factors) the
    kernel is the same; every kernel still sums to one."""
    from svblur.psf.real_rays import real_ray_kernel

    p = _load(DATA / "rayoptics/US00583336-2-scaled.zmx")
    bare = p.replace(field_points=None)
    fp = p.field_points[1]
    y_max = float(p.paraxial().chief.y_image)
    y = y_max * math.tan(math.radians(fp.hy * float(p.field_angle))) / math.tan(math.radians(float(p.field_angle)))
    on = [real_ray_kernel(q, 0.0, 0.0, 0.02, 21, dtype=torch.float64) for q in (p, bare)]
    assert torch.allclose(on[0], on[1], rtol=0, atol=1e-15)  # (the weights renormalise: rounding only)
    (k, info), (k0, info0) = (real_ray_kernel(q, 0.0, y, 0.02, 21, return_info=True, dtype=torch.float64)
                              for q in (p, bare))
    for kern in (k, k0):
        assert float(kern.sum()) == pytest.approx(1.0, abs=1e-9)
    assert float(info.lost.mean()) > float(info0.lost.mean()) + 0.005
    rows = torch.arange(21, dtype=torch.float64) - 10
    assert abs(float((k.sum(-1) * rows).sum() - (k0.sum(-1) * rows).sum())) > 0.01  # px


def test_merit_function_rows_are_skipped_without_a_warning():
    """OpticStudio saves the merit function after the surfaces (``EFFL 0 2 0 0 0 0 1.0E+2 1 0 0``: an
    unindented operand name and ten numbers); LensLibrary's 1792917 and skZemax's e03 carry one. They
    load without the unknown-keys warning, while an unknown key of another shape still warns."""
    for name in ("lenslibrary/1792917.zmx", "skzemax/e03_open_file_and_optimize.zmx",
                 "cots_objective/COTS-0002-12-1.zmx"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            Prescription.from_file(DATA / name)
        unknown = [str(w.message) for w in caught if "keys not known" in str(w.message)]
        assert all("EFFL" not in m and "MNCA" not in m and "CONS" not in m for m in unknown), unknown
    text = _zmx() + "EFFL 0 1 0 0 0 0 100 1 0 0\nQWER 0 1 0 0 0 0 100 1 0 0\n"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_zemax_text(text)
    assert not any("keys not known" in str(w.message) for w in caught)
    with pytest.warns(UserWarning, match=r"keys not known to svblur, ignored: QWER \(line 15\)"):
        read_zemax_text(_zmx() + "QWER 0 1 0 0 0 0 100 1 0\n")  # nine numbers: not an operand row


def test_object_na_with_a_virtual_entrance_pupil():
    """Three LensLibrary microscope objectives set OBNA with the entrance pupil imaged in front of the
    object: the pupil diameter is the size of the cone's footprint there (before session 8 its signed
    height, negative, and the files were refused). The paraxial marginal ray leaves the object with
    |slope| tan(asin(NA/n0)), as Zemax defines NA = n0 sin θ, and efl and EPD are optiland 0.6.3's
    reading of the same files (given the same indices)."""
    cases = {  # file: (OBNA of the file, optiland's efl and EPD)
        "lenslibrary/2050024.zmx": (0.4, -2.597146, 0.744919),
        "lenslibrary/5000548b.zmx": (0.25, 17.790153, 29.371001),
        "lenslibrary/Liang2002b.zmx": (0.4, 1.494893, 4.007969),
    }
    for name, (na, efl, epd) in cases.items():
        p = _load(DATA / name)
        px = p.paraxial()
        n0 = float(p.tensors([p.wavelength]).index[..., 0, 0])  # Liang2002b's object is in water (1.333)
        assert float(px.object_na) == pytest.approx(n0 * math.tan(math.asin(na / n0)), rel=1e-12), name
        assert float(px.entrance_pupil.z) + p.object_distance < 0, name  # the pupil lies before the object
        assert float(px.efl) == pytest.approx(efl, rel=1e-6) and 2 * float(px.entrance_pupil.radius) == (
            pytest.approx(epd, rel=1e-6)), name


def test_codev_real_image_height_is_the_real_chief_rays():
    """CODE V's YRI is Zemax's FTYP 3: opticspy's Cooke triplet (YAN 20°) written with its real chief ray's
    height as YRI reads back to the same paraxial field (CODE V aims the chief ray at the stop)."""
    from svblur.lenses import zemax
    from svblur.lenses.codev import codev_text, read_codev_text

    p = _load(DATA / "opticspy/ag_triplet.seq")
    y = float(p.paraxial().chief.y_image)
    h = zemax._real_chief_height(p, y, "real")
    assert abs(h / y - 1) > 1e-4  # its distortion: the two heights differ
    lines = [ln for ln in codev_text(p.replace(field_angle=None, field_height=y)).splitlines()]
    text = "\n".join(f"YRI 0 {h!r}" if ln.startswith("YIM") else ln for ln in lines)
    assert "YRI" in text
    q = read_codev_text(text)
    assert float(q.field_height) == pytest.approx(y, rel=1e-11)


def test_real_image_height_solve_refuses_a_map_that_does_not_reach_the_height(monkeypatch):
    """The FTYP 3 / YRI secant solve returns only where the real chief ray lands on the file's height: a chief-ray
    height that stops changing short of it (a flat map) is a LensFileError naming the file, not a silent field."""
    from svblur.lenses import zemax
    from svblur.lenses._messages import LensFileError

    p = _load(DATA / "opticspy/ag_triplet.seq")
    y = float(p.paraxial().chief.y_image)
    assert zemax.paraxial_height_of_real_image_height(p, y, "real", "probe") == pytest.approx(
        y, rel=0.05)  # the real solve converges near the paraxial height (distortion of a few %)
    monkeypatch.setattr(zemax, "_real_chief_height", lambda *_a, **_k: 0.9 * y)
    with pytest.raises(LensFileError, match="probe: the real image height"):
        zemax.paraxial_height_of_real_image_height(p, y, "real", "probe")


def test_codev_nao_with_a_virtual_entrance_pupil():
    """CODE V's NAO has the Zemax OBNA reading: LensLibrary's 5000548b written as a .seq with NAO 0.25
    in place of its EPD reads back to its EPD (its entrance pupil lies 65 mm before the object)."""
    from svblur.lenses.codev import codev_text, read_codev_text

    p = _load(DATA / "lenslibrary/5000548b.zmx")
    text = "\n".join("NAO 0.25" if ln.startswith("EPD") else ln for ln in codev_text(p).splitlines())
    q = read_codev_text(text)
    assert q.entrance_pupil_diameter == pytest.approx(float(p.entrance_pupil_diameter), rel=1e-12)
    assert float(q.paraxial().efl) == pytest.approx(float(p.paraxial().efl), rel=1e-12)


def test_numbers_of_the_new_real_files():
    """What the files and their sources state: the EFFL targets of LensLibrary's merit functions (the
    patents scaled to f = 100, 125 and 1 mm), the F/# and EPD the files set, OpticStudio's reading of
    SCHOTT's lithography glasses (their GLAS lines), a patent lens at 4x reduction."""
    from svblur.lenses.general_trace import first_order

    p = _load(DATA / "lenslibrary/1792917.zmx")  # EFFL target 100, FNUM 4.5
    assert float(p.paraxial().efl) == pytest.approx(100.0, rel=3e-3)
    assert float(p.paraxial().f_number) == pytest.approx(4.5, rel=1e-12)
    assert float(_load(DATA / "lenslibrary/4037934a.zmx").paraxial().efl) == pytest.approx(1.0, rel=2e-3)
    shafer = first_order(_load(DATA / "lenslibrary/Shafer1980.zmx"))  # three mirrors, EFFL target 125
    assert shafer.efl.flatten().tolist() == pytest.approx([125.0, 125.0], rel=1e-6)
    edmund = _load(DATA / "optrace/zmax_49360.zmx")  # Edmund 49-360: a 25 mm dia. x 100 mm FL achromat
    assert float(edmund.paraxial().efl) == pytest.approx(100.0, abs=0.05)
    e01 = _load(DATA / "skzemax/e01_new_file_and_quickfocus.zmx")  # a 400 mm F/10 singlet, ENPD 40
    assert (float(e01.paraxial().efl), float(e01.paraxial().f_number)) == pytest.approx((400.0, 10.0), rel=1e-4)
    # EP0770895A2: a mask-to-wafer projection lens (OBNA 0.184 on the mask) at 4x reduction
    ep = _load(DATA / "patent_to_zemax/EP0770895A2-embodiment-1.zmx")
    assert float(ep.paraxial().magnification) == pytest.approx(-0.25, abs=2e-3)
    # SCHOTT's Lithosil Q and Lithotec CaF2: the Kurvits objectives' GLAS lines give
    # 1.4585/67.8 and 1.43384927882/94.9958544133
    lam = torch.tensor([0.5875618e-3, 0.4861327e-3, 0.6562725e-3], dtype=torch.float64)
    for name, nd, vd, tol in (("LITHOSIL-Q", 1.4585, 67.8, (5e-5, 0.05)),
                              ("LITHOTEC-CAF2", 1.43384927882, 94.9958544133, (1e-6, 1e-3))):
        n_d, n_f, n_c = refractive_index(name, lam).tolist()
        assert n_d == pytest.approx(nd, abs=tol[0]) and (n_d - 1) / (n_f - n_c) == pytest.approx(vd, abs=tol[1])


def test_real_image_height_fields_are_solved_by_tracing_the_chief_ray():
    """``FTYP 3``: the file's heights are where the real chief ray (aimed as ``RAIM`` says) meets the
    image surface. svblur's field_height is the paraxial image height whose real chief ray lands
    there: 1.7 % above the file's 0.0556 mm in the miniature lens 4037934a (its distortion), 2.0 %
    above 13.6 mm in US08427765 (before session 8 the file's numbers were taken as paraxial)."""
    from svblur.lenses import zemax

    for name, height, excess in (("lenslibrary/4037934a.zmx", 0.0556, 0.0171),
                                 ("rayoptics/US08427765-1.ZMX", 13.6, 0.0195)):
        p = _load(DATA / name)
        assert p.ray_aiming == "real"
        assert zemax._real_chief_height(p, float(p.field_height)) == pytest.approx(height, rel=1e-11), name
        assert float(p.field_height) / height - 1 == pytest.approx(excess, abs=5e-4), name


def test_a_fixed_aperture_is_checked_against_its_neighbours_drawn_one():
    """7558005c (a cell-phone lens): surface 8 has a fixed semi-diameter of 1.9 mm, the surface before it
    (across an air gap) the automatic 1.189 mm. Its asphere, continued to 1.9 mm, crosses surface 8
    (edge -2.74 mm), so checking both at 1.9 mm refused the file; the gap is checked where both exist, at
    1.189 mm, where it is positive. Two automatic apertures are not checked (EP0770895A2's overlap)."""
    from svblur.lenses.prescription import _sag

    p = _load(DATA / "lenslibrary/7558005c.zmx")
    back, front = p.surfaces[5], p.surfaces[6]  # Zemax's surfaces 7 and 8 (svblur's messages: 6 and 7)
    assert back.semi_diameter is None and back.drawn_semi_diameter == pytest.approx(1.189000796286)
    assert front.semi_diameter == 1.9
    t = p.tensors()
    gap = float(t.thickness[..., 5])

    def edge(h: float) -> float:
        y = torch.tensor(h, dtype=torch.float64)
        return gap + float(_sag(t, 6, y) - _sag(t, 5, y))

    assert edge(1.9) == pytest.approx(-2.7426, abs=1e-4) and edge(back.drawn_semi_diameter) > 0
    with pytest.raises(ValueError, match="surface 6: edge thickness -2.7426 mm at height 1.9 mm"):
        p.replace(surfaces=[*p.surfaces[:5], back.replace(semi_diameter=1.9), *p.surfaces[6:]])


def test_codev_10_files_solves_zoom_and_makers():
    """opticspy's CODE V 10.7 files: the singlet's curvature solve ``CUY UMY -0.1`` (its result is the S
    command's radius: the image-space marginal slope is -0.1, F/5, efl 100 as its title's lens), zoom data
    warned once (24 ZOO commands), a glass whose maker's catalog here lacks it named as such."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        singlet = Prescription.from_file(DATA / "opticspy/singlet.seq")
    assert not any("not known" in str(w.message) for w in caught), [str(w.message) for w in caught]
    px = singlet.paraxial()
    assert float(px.marginal.u[..., -1]) == pytest.approx(-0.1, rel=1e-9)
    assert float(px.efl) == pytest.approx(100.0, rel=1e-9) and float(px.f_number) == pytest.approx(5.0, rel=1e-9)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        zoom = Prescription.from_file(DATA / "opticspy/XF_HW3_PB2.seq")
    assert sum("ZOO" in str(w.message) for w in caught) == 1
    assert float(zoom.paraxial().f_number) == pytest.approx(12.0, rel=1e-9)  # FNO 12
    with pytest.warns(UserWarning, match="'F4' is not in the HOYA catalog here; using CDGM:F4, another maker's"):
        cooke = Prescription.from_file(DATA / "opticspy/cooke1.seq")
    assert float(cooke.paraxial().f_number) == pytest.approx(4.5, rel=1e-9)  # 'Cooke Triplet f/4.5'
    tri = _load(DATA / "opticspy/ag_triplet.seq")  # 'Cooke Triplet f/5.0', EPD 10
    assert (float(tri.paraxial().efl), float(tri.paraxial().f_number)) == pytest.approx((50.0, 5.0), rel=1e-6)
