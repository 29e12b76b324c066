"""Lens files with mirrors, coordinate breaks, toroids and obscurations (issue 19).

The Zemax reader loads them as non-symmetric prescriptions; with optiland installed (the
``oracle`` extra) their real rays agree with optiland's trace of the same file to 1e-9 mm and
1e-9 (direction cosines), given the same refractive indices (the two programs' glass data
differ in the last digits for model glasses, which is a glass question, not a geometry one).
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch

from svblur.lenses import Prescription
from svblur.lenses.frames import Frame
from svblur.lenses.general_trace import GeneralRays, first_order, general_system, trace_general, trace_general_rays
from svblur.lenses.shapes import Biconic, Toroid
from svblur.lenses.zemax import read_zemax_text

pytestmark = pytest.mark.cpu_only(reason="lens files on disk")

DATA = Path(__file__).parent / "data" / "lensfiles"
F64 = torch.float64

HEAD = "MODE SEQ\nUNIT MM\nENPD 10\nSURF 0\n DISZ INFINITY\n"


def test_reader_coordinate_break_mirror_toroid_and_apertures() -> None:
    text = HEAD + (
        "SURF 1\n TYPE COORDBRK\n PARM 1 0.5\n PARM 3 10\n PARM 4 -3\n PARM 6 1\n DISZ 0\n"
        "SURF 2\n STOP\n TYPE TOROIDAL\n CURV -0.005\n CONI -0.2\n PARM 1 -180\n PARM 2 1e-6\n GLAS MIRROR\n"
        " CLAP 2 20 0\n DISZ -50\n"
        "SURF 3\n OBSC 0 1\n OBDC 0.5 0\n DISZ -40\n"
        "SURF 4\n"
    )
    p = read_zemax_text(text)
    cb, mirror, dummy = p.surfaces
    assert cb.coordinate_break and cb.frame_before is not None
    assert (cb.frame_before.decenter_x, cb.frame_before.tilt_x, cb.frame_before.tilt_y, cb.frame_before.order) == (
        0.5, 10.0, -3.0, 1)
    assert mirror.mirror and mirror.stop and float(mirror.radius) == -200.0 and float(mirror.conic) == -0.2
    assert mirror.shape == Toroid(radius_x=-180.0, coefficients=(1e-6,))
    assert mirror.aperture is not None and mirror.aperture.inner_radius == 2.0 and mirror.aperture.radius == 20.0
    assert dummy.aperture is not None and dummy.aperture.obscuration and dummy.aperture.decenter_x == 0.5
    assert not p.rotationally_symmetric
    # the medium after the mirror is the air before it, and the gaps after it are negative
    assert general_system(p).index[0].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert float(p.tensors().thickness[1]) == -50.0
    with pytest.raises(ValueError, match="rotationally symmetric"):
        p.seidel()
    # a unit other than mm scales decentres and radii of rotation, not tilts
    q = read_zemax_text(text.replace("UNIT MM", "UNIT CM"))
    assert q.surfaces[0].frame_before.decenter_x == 5.0 and q.surfaces[0].frame_before.tilt_x == 10.0
    assert q.surfaces[1].shape == Toroid(radius_x=-1800.0, coefficients=(1e-6 / 10,))


def _load(name: str) -> Prescription:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Prescription.from_file(DATA / name)


def test_real_files_with_mirrors_load_with_their_first_order_data() -> None:
    # a Cassegrain-like two-mirror file: coaxial, so its first-order data are those of y–nu
    # algebra of two mirrors: 1/f = 1/f1 + 1/f2 − d/(f1 f2), f_i = −R_i/2 (mirror signs)
    p = _load("rayoptics/HoO-V2C18Ex03.zmx")
    r1, r2 = (float(s.radius) for s in p.surfaces if s.mirror)
    d = next(float(s.thickness) for s in p.surfaces if s.mirror)
    f1, f2 = -r1 / 2, r2 / 2  # the second mirror sees the light coming back (n′ = −n in Welford's rule)
    efl = 1 / (1 / f1 + 1 / f2 + d / (f1 * f2))
    fo = first_order(p)
    assert float(fo.efl[1]) == pytest.approx(efl, rel=1e-12)


ORACLE_FILES = (
    "optiland/one_mirror_up_45deg.zmx", "optiland/simple_fold_mirror_up.zmx",
    "optiland/complicated_fold_mirrors_setup_v2.zmx", "rayoptics/HoO-V2C18Ex03.zmx", "rayoptics/HoO-V2C18Ex27.zmx",
    "rayoptics/HoO-V2C18Ex46.zmx", "rayoptics/HoO-V2C18Ex66.zmx", "rayoptics/HoO-V2C18Ex66NEW.zmx",
    "rayoptics/US05331467-1.zmx", "optiland/thorlabs_lj1598l1.zmx", "rayoptics/US08011793-1.zmx", "zospy/prism_TIR.zmx",
    "lenslibrary/JWST.zmx", "lenslibrary/Keck_f13.zmx", "lenslibrary/Shafer1980.zmx",
)  # not Dyson1959 (optiland's trace of it is NaN: test_dyson_relay_images_at_unit_magnification)
# nor skzemax/e07 (test_a_tilted_element_returns_to_the_axis)


def test_dyson_relay_images_at_unit_magnification() -> None:
    """LensLibrary's Dyson (1959) relay: an object height field (FTYP 1) on a system with a mirror.
    Its magnification, 1/D of the first-order matrix along the real axis, is the y–nu product of the
    unfolded system (a mirror is a refraction into n' = -n): -1.000019 (a Dyson relay is
    unit-magnification by design), and the field is |m| times the file's 4 mm object height."""
    p = _load("lenslibrary/Dyson1959.zmx")
    n = float(p.tensors([p.wavelength]).index[..., 0, 0])  # F_SILICA at 253 nm, the object's medium
    r1, r2 = float(p.surfaces[0].radius), float(p.surfaces[1].radius)
    t = [float(v) for v in p.tensors().thickness.reshape(-1)]

    def transfer(reduced: float) -> torch.Tensor:
        return torch.tensor([[1.0, reduced], [0.0, 1.0]], dtype=F64)

    def refract(power: float) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0], [-power, 1.0]], dtype=F64)

    m = (transfer(t[2] / -n) @ refract((-n + 1.0) / r1) @ transfer(t[1] / -1.0) @ refract((-1.0 - 1.0) / r2)
         @ transfer(t[0] / 1.0) @ refract((1.0 - n) / r1) @ transfer(p.object_distance / n))
    magnification = 1.0 / float(m[1, 1])
    assert magnification == pytest.approx(-1.000019026, rel=1e-8)
    assert 1.0 / float(first_order(p).matrix[3, 3]) == pytest.approx(magnification, rel=1e-12)
    # and a real ray, no matrix at all: from the axial object point (y = 0), m = n u / n′u′ of a marginal ray of
    # vanishing aperture (the reduced slopes' ratio; its aperture error is ~eps², below 1e-14 at eps 1e-5)
    eps = 1e-5
    f64 = dict(dtype=F64)
    tr = trace_general(p, (0.0, 0.0), pupil=(torch.zeros(1, **f64), torch.full((1,), eps, **f64)), record=True,
                       clip=False)
    start = torch.tensor([0.0, 0.0, -p.object_distance], **f64)
    d_object = tr.surface_positions[0][..., -1, :] - start
    index = general_system(p).index[0]
    slope_ratio = (float(index[0]) * float(d_object[1] / d_object.norm())) / (
        float(index[-1]) * float(tr.direction[..., -1, 1]))
    assert slope_ratio == pytest.approx(magnification, rel=1e-12)
    assert float(p.field_height) == pytest.approx(4.0 * abs(magnification), rel=1e-12)


def test_a_tilted_element_returns_to_the_axis() -> None:
    """skZemax's e07 tilts and decentres the Cooke triplet's middle element as OpticStudio's Tilt/Decenter
    Elements tool does: a break (order 0), the element, a -1 mm dummy back to its vertex, and the inverse
    break (order 1: the negated tilts in reverse order, then the negated decentres). Every surface after it
    is back on the axis, unturned. (optiland 0.6.3 leaves 6e-7 rad and 5e-5 mm there, so its rays differ from
    the element on; up to the element they agree to 4e-8 mm.)"""
    p = _load("skzemax/e07_TiltDecenterAndMFOperand.zmx")
    breaks = [s.frame_before for s in p.surfaces if s.coordinate_break]
    assert [f.order for f in breaks] == [0, 1] and breaks[1].tilt_y == -breaks[0].tilt_y
    pl = general_system(p).placement
    eye = torch.eye(3, dtype=F64)
    for i in range(5, len(p.surfaces)):
        assert float((pl.rotations[i] - eye).abs().max()) < 1e-15
        assert float(pl.origins[i][:2].abs().max()) < 1e-15
    z = [0.0] + [float(v) for v in torch.cumsum(p.tensors().thickness.reshape(-1), 0)]
    assert float(pl.origins[6][2]) == pytest.approx(z[6], abs=1e-12)  # the gaps after it add along the axis
    assert float((pl.rotations[2] - eye).abs().max()) == pytest.approx(math.radians(0.0723800022075038), rel=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("name", ORACLE_FILES)
def test_optiland_traces_the_same_rays(name: str) -> None:
    np = pytest.importorskip("numpy")
    zemax = pytest.importorskip("optiland.fileio")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        op = zemax.load_zemax_file(str(DATA / name))
    p = _load(name)
    real = [i for i, s in enumerate(p.surfaces) if not s.coordinate_break]
    surfs = op.surface_group.surfaces
    assert len(surfs) == len(real) + 2  # object, the real surfaces, image
    for j, i in enumerate(real, start=1):
        if isinstance(p.surfaces[i].shape, Toroid):
            # optiland's reader takes PARM 2 as the radius of rotation (its writer writes PARM 1,
            # as OpticStudio does): give its toroid the file's radius to compare the geometry
            surfs[j].geometry.R_rot = p.surfaces[i].shape.radius_x
    wl = op.primary_wavelength
    px = np.array([0.0, 0.3, -0.5, 0.0, 0.6, -0.2])
    py = np.array([0.5, 0.2, 0.1, -0.7, 0.0, -0.4])
    op.trace_generic(0.0, 0.0, px, py, wl)
    sg = op.surface_group
    pos = np.stack([np.asarray(sg.x), np.asarray(sg.y), np.asarray(sg.z)], -1)
    dirs = np.stack([np.asarray(sg.L), np.asarray(sg.M), np.asarray(sg.N)], -1)
    # the same media: optiland's index after each of its surfaces, carried across the breaks
    n_op = [float(np.asarray(s.material_post.n(wl)).reshape(-1)[0]) for s in surfs]
    gs = general_system(p)
    cols = [n_op[0]]
    k = 0
    for s in p.surfaces:
        if not s.coordinate_break:
            k += 1
        cols.append(n_op[k] if not s.coordinate_break else cols[-1])
    gs = gs._replace(index=torch.tensor([cols], dtype=F64))
    rays = GeneralRays(torch.tensor(pos[1]), torch.tensor(dirs[1]), torch.zeros(len(px), dtype=F64),
                       torch.zeros(len(px), dtype=torch.int8))
    tr = trace_general_rays(gs, rays, first=real[0] + 1, clip=False, record=True)
    offset = real[0] + 1
    for j, i in enumerate(real[1:], start=2):
        got_p = tr.surface_positions[i - offset].numpy()
        got_d = tr.surface_directions[i - offset].numpy()
        assert np.abs(got_p - pos[j]).max() < 1e-9, (name, j)
        assert np.abs(got_d - dirs[j]).max() < 1e-9, (name, j)
    assert np.abs(tr.position.numpy() - pos[-1]).max() < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("name", ("rayoptics/HoO-V2C18Ex03.zmx",))
def test_optiland_first_order_of_coaxial_mirror_files(name: str) -> None:
    # optiland's paraxial data exist for coaxial (untilted) mirror systems; ours are along the OAR
    zemax = pytest.importorskip("optiland.fileio")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        op = zemax.load_zemax_file(str(DATA / name))
    fo = first_order(_load(name))
    assert float(fo.efl[1]) == pytest.approx(float(op.paraxial.f2()), rel=1e-6)
    assert math.isfinite(float(fo.bfd[1]))


# ----------------------------------------------------------------------------- CODE V, SQAP, SCBD
SEQ_HEAD = "RDM N\nLEN\nEPD 4\nWL 550\nDIM M\nSO 0 1e11\n"


def _codev(text: str) -> Prescription:
    from svblur.lenses.codev import read_codev_text

    return read_codev_text(SEQ_HEAD + text)


def _on_axis_ray(p: Prescription, height: float = 0.0):
    """The ray parallel to the axis at height y through the whole system (global frame)."""
    rays = GeneralRays(torch.tensor([0.0, height, -1.0], dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64),
                       torch.zeros((), dtype=F64), torch.zeros((), dtype=torch.int8))
    return trace_general_rays(general_system(p), rays, clip=False, record=True)


def test_codev_fold_mirror_bend_sends_the_axis_along_the_beam():
    # a flat mirror tilted by ADE 45 with BEN: the beam (along +z) leaves along -y, and the frame
    # after the mirror is turned twice (90 degrees), so its -10 thickness lands 10 mm down the beam
    p = _codev("S 0 5\nSTO\nS 0 -10 REFL\nADE 45\nBEN\nSI 0 0\n")
    mirror = p.surfaces[1]
    assert mirror.mirror and mirror.frame_before is not None and mirror.frame_after is not None
    tr = _on_axis_ray(p, 0.3)
    assert torch.allclose(tr.direction, torch.tensor([0.0, -1.0, 0.0], dtype=F64), atol=1e-15)
    pl = general_system(p).placement
    assert torch.allclose(pl.image_origin, torch.tensor([0.0, -10.0, 5.0], dtype=F64), atol=1e-14)
    # the ray 0.3 above the axis meets the plane 10 mm down the beam 0.3 from its centre, along its z
    assert float(tr.x) == pytest.approx(0.0, abs=1e-14) and abs(float(tr.y)) == pytest.approx(0.3, abs=1e-14)


def test_codev_decentre_kinds_return_reverse_and_persist():
    # DAR: only that surface moves; a basic decentre moves all that follow; REV undoes a decentre after it
    dar = _codev("S 0 5\nSTO\nS 0 5\nYDE 1\nADE 10\nDAR\nS 0 5\nSI 0 0\n")
    basic = _codev("S 0 5\nSTO\nS 0 5\nYDE 1\nS 0 5\nSI 0 0\n")
    rev = _codev("S 0 5\nSTO\nS 0 0\nYDE 1\nADE 10\nS 0 5\nREV\nYDE 1\nADE 10\nSI 0 0\n")
    o = general_system(dar).placement.origins
    assert torch.allclose(o[2], torch.tensor([0.0, 0.0, 10.0], dtype=F64), atol=1e-14)  # back on the axis
    assert general_system(basic).placement.origins[2].tolist() == [0.0, 1.0, 10.0]
    assert basic.surfaces[1].coordinate_break  # a decentred flat dummy in air only moves the frame
    # a z decentre moves the surface along the axis (basic: with all that follow; DAR: it alone)
    zb = general_system(_codev("S 0 5\nSTO\nS 0.02 5 500.700\nZDE 2\nS 0 5\nSI 0 0\n")).placement.origins
    zd = general_system(_codev("S 0 5\nSTO\nS 0.02 5 500.700\nZDE 2\nDAR\nS 0 5\nSI 0 0\n")).placement.origins
    assert zb[1, 2].item() == 7.0 and zb[2, 2].item() == 12.0 and zd[1, 2].item() == 7.0 and zd[2, 2].item() == 10.0
    pr = general_system(rev).placement
    assert torch.allclose(pr.image_origin, torch.tensor([0.0, 0.0, 10.0], dtype=F64), atol=1e-14)
    assert torch.allclose(pr.image_rotation, torch.eye(3, dtype=F64), atol=1e-15)


def test_codev_obscuration_hole_and_rectangular_apertures():
    p = _codev("S -0.01 -50 REFL\nSTO\nCIR 20\nCIR HOL 3\nS 0 30\nCIR OBS L'A' 2\nS 0 0\nREX 4\nREY 2\nADY 1\n"
               "SI 0 0\n")
    m, obs, rect = p.surfaces
    assert m.semi_diameter == 20.0 and m.aperture is not None and m.aperture.obscuration and m.aperture.radius == 3
    assert obs.aperture is not None and obs.aperture.obscuration and obs.aperture.radius == 2.0
    assert rect.aperture is not None and rect.aperture.shape == "rectangular" and rect.semi_diameter is None
    assert (rect.aperture.half_width, rect.aperture.half_height, rect.aperture.decenter_y) == (4.0, 2.0, 1.0)
    # a concave mirror of radius R focuses at R/2: its efl is |R|/2 (positive, as Zemax reports it)
    assert float(first_order(p).efl[1]) == pytest.approx(50.0, rel=1e-12)


def test_zemax_rectangular_aperture_and_surface_tilt():
    text = HEAD + (
        "SURF 1\n STOP\n DISZ 20\n DIAM 30 1 0 0 1\n SQAP 6 4 0\n OBDC 0 1\n"
        "SURF 2\n CURV -0.01\n GLAS MIRROR\n DISZ -50\n SCBD 1 0 0 0 0 10 0 0\n"
        "SURF 3\n SCBD 1 0 0 0 0 20 0 0\n"
    )
    p = read_zemax_text(text)
    stop, mirror, image = p.surfaces
    assert stop.aperture is not None and stop.aperture.shape == "rectangular" and stop.semi_diameter is None
    assert (stop.aperture.half_width, stop.aperture.half_height, stop.aperture.decenter_y) == (6.0, 4.0, 1.0)
    assert mirror.frame_before == Frame(tilt_x=10.0) and image.coordinate_break
    assert image.frame_before == Frame(tilt_x=20.0)  # the tilted image plane (SCBD on the image surface)
    # a tilt 10 degrees about x turns the mirror's normal, so the axial ray leaves 20 degrees off the axis
    tr = _on_axis_ray(p)
    assert math.degrees(math.atan2(float(tr.direction[1]), -float(tr.direction[2]))) == pytest.approx(20.0, abs=1e-12)
    with pytest.raises(ValueError, match=r"<zmx>:\d+: surface 2: a surface tilt/decentre \(SCBD .*order flag"):
        read_zemax_text(text.replace("SCBD 1 0 0 0 0 10 0 0", "SCBD 1 0 0 0 1 10 0 0"))


@pytest.mark.parametrize("name, efl", [("rayoptics/zmax_37992.zmx", 190.6), ("rayoptics/CODV_35571.seq", 177.8)])
def test_off_axis_parabola_files_focus_on_their_tilted_image_plane(name, efl):
    # a 90-degree off-axis paraboloid (parent focal length f, used 2f off axis): an axial collimated
    # beam meets at one point of the image plane the file tilts to face it, at the distance 2f
    p = _load(name)
    tr = trace_general(p, (0.0, 0.0), n_radial=3, n_angular=6)
    assert bool(tr.valid.all())
    assert float(tr.x.std()) < 1e-12 and float(tr.y.std()) < 1e-12
    assert torch.allclose(tr.direction[0], torch.tensor([0.0, -1.0, 0.0], dtype=F64), atol=1e-12)
    assert float(first_order(p).efl.abs().min()) == pytest.approx(efl, rel=1e-12)


#: CODE V files with mirrors, decentres, obscurations: ray-optics (which reads .seq natively) traces them too.
RAYOPTICS_FILES = (
    "optiland/mirror.seq", "rayoptics/achroMangin_ok.seq", "rayoptics/dar_test.seq", "rayoptics/dec_rev_tilt_test.seq",
    "rayoptics/dec_test.seq", "rayoptics/dec_tilt_test.seq", "rayoptics/folded_lenses.seq",
    "rayoptics/lens_reflection_test.seq", "rayoptics/mangin.seq", "rayoptics/paraboloid.seq",
    "rayoptics/paraboloid_f8.seq", "rayoptics/questar35.seq", "rayoptics/rc_f16.seq", "rayoptics/schmidt.seq",
    "rayoptics/schmidt_sph.seq", "rayoptics/threemir.seq", "rayoptics/tilt_test.seq",
)


def _rayoptics(path: Path, tmp: Path):
    cmdproc = pytest.importorskip("rayoptics.codev.cmdproc")
    # ray-optics logs every command to ./cv_cmd_proc.log (a file handler made at import): not here
    handler = getattr(cmdproc, "_fh", None)
    if handler is not None and handler in cmdproc.logger.handlers:
        cmdproc.logger.removeHandler(handler)
    text = path.read_text(encoding="latin-1")
    if not any(w.upper() == "RDM" or w.upper().startswith("RDM ") for w in text.replace(";", "\n").split("\n")):
        # CODE V's default is radii; ray-optics's is curvatures: say it for the files that rely on it
        path = tmp / path.name
        path.write_text("RDM Y\n" + text, encoding="latin-1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        opm, _ = cmdproc.read_lens(path)
    scale = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4, "inches": 25.4}[opm.system_spec.dimensions]
    return opm, scale


@pytest.mark.slow
@pytest.mark.parametrize("name", RAYOPTICS_FILES)
def test_rayoptics_traces_the_same_rays(name: str, tmp_path: Path) -> None:
    """Real-ray intercepts and directions in each surface's local frame agree with ray-optics to 1e-9."""
    np = pytest.importorskip("numpy")
    raytrace = pytest.importorskip("rayoptics.raytr.raytrace")
    opm, k = _rayoptics(DATA / name, tmp_path)
    sm = opm["seq_model"]
    p = _load(name)
    surfs = list(p.surfaces)
    if surfs[-1].coordinate_break and len(surfs) == len(sm.ifcs) - 1:
        surfs = surfs[:-1]  # the coordinate break svblur puts before a decentred image surface
    assert len(surfs) == len(sm.ifcs) - 2  # object, the surfaces, image
    last = max(i for i, s in enumerate(surfs) if not s.coordinate_break)
    sm.gaps[0].thi = 20.0  # launch 20 mm before surface 1 (not from 1e11 away)
    # ray-optics drops the SI command's thickness (CODE V's defocus of the image, which svblur adds to
    # the last gap: it is what brings threemir.seq to focus): give it the same last gap
    sm.gaps[len(surfs)].thi = float(p.surfaces[last].thickness) / k if last == len(surfs) - 1 else sm.gaps[-1].thi
    opm.update_model()
    wvl = sm.central_wavelength()
    w = list(sm.wvlns).index(wvl)
    n_ro = [abs(float(np.asarray(r).ravel()[w])) for r in sm.rndx]  # the same media, the same indices
    cols = [n_ro[0]] + [n_ro[min(i + 1, len(n_ro) - 1)] for i in range(len(p.surfaces))]
    gs = general_system(p)
    gs = gs._replace(index=torch.tensor([cols], dtype=F64))
    pl = gs.placement
    r = 0.2 * float(p.entrance_pupil_diameter or 10.0) / k
    checked = 0
    for hx, hy in ((0.0, 0.0), (0.3, 0.5), (-0.4, 0.1), (0.0, -0.6), (0.5, 0.0)):
        d0 = np.array([0.01 * hx, 0.005, 1.0])
        ray, _, _ = raytrace.trace(sm, np.array([hx * r, hy * r, 0.0]), d0 / np.linalg.norm(d0), wvl)
        o, rot = pl.origins[0].numpy(), pl.rotations[0].numpy()
        p1, d1 = o + rot @ (k * np.asarray(ray[1][0])), rot @ np.asarray(ray[1][1])
        start = GeneralRays(torch.tensor(p1), torch.tensor(d1),
                            torch.zeros((), dtype=F64), torch.zeros((), dtype=torch.int8))
        tr = trace_general_rays(gs, start, first=1, clip=False, record=True)
        for i in range(1, len(surfs)):
            if surfs[i].coordinate_break:
                continue
            oi, ri = pl.origins[i].numpy(), pl.rotations[i].numpy()
            local_p = ri.T @ (tr.surface_positions[i - 1].numpy() - oi)
            local_d = ri.T @ tr.surface_directions[i - 1].numpy()
            assert np.abs(local_p - k * np.asarray(ray[i + 1][0])).max() < 1e-9, (name, i)
            assert np.abs(local_d - np.asarray(ray[i + 1][1])).max() < 1e-9, (name, i)
            checked += 1
        img = pl.image_rotation.numpy().T @ (tr.position.numpy() - pl.image_origin.numpy())
        assert np.abs(img - k * np.asarray(ray[-1][0])).max() < 1e-9, name
        checked += 1
    assert checked >= 5


#: coaxial CODE V mirror systems: ray-optics's paraxial data exist (svblur's efl sign is Zemax's: a concave mirror > 0)
RAYOPTICS_COAXIAL = (
    "optiland/mirror.seq", "rayoptics/paraboloid.seq", "rayoptics/paraboloid_f8.seq", "rayoptics/rc_f16.seq",
    "rayoptics/schmidt.seq", "rayoptics/mangin.seq", "rayoptics/achroMangin_ok.seq", "rayoptics/questar35.seq",
    "rayoptics/lens_reflection_test.seq", "rayoptics/folded_lenses.seq",
)


@pytest.mark.slow
@pytest.mark.parametrize("name", RAYOPTICS_COAXIAL)
def test_rayoptics_first_order_of_coaxial_mirror_files(name: str, tmp_path: Path) -> None:
    opm, k = _rayoptics(DATA / name, tmp_path)
    opm.update_model()
    fod = opm["analysis_results"]["parax_data"].fod
    fo = first_order(_load(name))
    # |efl|, |bfd| and the EPD to 1e-6 (ray-optics signs them by the image space's direction, -z after a mirror)
    assert abs(float(fo.efl[1])) == pytest.approx(abs(fod.efl) * k, rel=1e-6)
    assert abs(float(fo.bfd[1])) == pytest.approx(abs(fod.bfl) * k, rel=1e-6)
    assert 2 * fo.entrance_pupil_radius == pytest.approx(2 * fod.enp_radius * k, rel=1e-6)


def test_zemax_biconic_is_a_cylinder_or_the_standard_surface():
    text = HEAD + ("SURF 1\n STOP\n TYPE BICONICX\n CURV 0.02\n CONI -0.5\n PARM 1 {rx}\n PARM 2 {kx}\n DISZ 5\n"
                   " GLAS N-BK7\nSURF 2\n DISZ 40\nSURF 3\n")
    standard = read_zemax_text(text.replace("TYPE BICONICX", "TYPE STANDARD").format(rx=0, kx=0))
    cylinder = read_zemax_text(text.format(rx=0, kx=0))  # PARM 1 = 0: flat in x
    assert cylinder.surfaces[0].shape == Biconic(radius_x=math.inf, conic_x=0.0)
    fo = first_order(cylinder)
    assert math.isinf(float(fo.efl[0]))  # a cylinder has power in y only, that of the sphere's y section
    assert float(fo.efl[1]) == pytest.approx(float(standard.paraxial().efl), rel=1e-9)
    # equal radii and conics in x and y: the standard surface's real rays
    same = read_zemax_text(text.format(rx=50, kx=-0.5))
    a, b = (trace_general(p, (0.5, 1.0), n_radial=3, n_angular=6) for p in (same, standard))
    assert float((a.position - b.position).abs().max()) < 1e-12
    assert float((a.direction - b.direction).abs().max()) < 1e-12


def test_qbfs_on_a_conic_reduces_to_forbes_2007_and_has_its_slope():
    from svblur.lenses._surfaces import qbfs_conic_sag, qbfs_sag

    a = torch.tensor([0.3, -0.1, 0.02], dtype=F64)
    x = torch.linspace(-6.0, 6.0, 13, dtype=F64)
    y = 0.5 * x
    c = 1 / 25.0
    # k = 0: the sphere of Forbes 2007, whose normal factor is 1/sqrt(1 - c^2 u)
    z, zx, zy, ok = qbfs_conic_sag(x, y, c, 0.0, 8.0, a)
    ref, _ = qbfs_sag(x * x + y * y, torch.tensor(c, dtype=F64), torch.tensor(8.0, dtype=F64), a)
    assert bool(ok.all()) and torch.allclose(z, ref, rtol=1e-14, atol=1e-15)
    # the gradient is the sag's (central differences, a conic base)
    h = 1e-6
    zp = qbfs_conic_sag(x + h, y, c, -0.7, 8.0, a)[0]
    zm = qbfs_conic_sag(x - h, y, c, -0.7, 8.0, a)[0]
    assert torch.allclose(qbfs_conic_sag(x, y, c, -0.7, 8.0, a)[1], (zp - zm) / (2 * h), rtol=1e-7, atol=1e-9)
    zp = qbfs_conic_sag(x, y + h, c, -0.7, 8.0, a)[0]
    zm = qbfs_conic_sag(x, y - h, c, -0.7, 8.0, a)[0]
    assert torch.allclose(qbfs_conic_sag(x, y, c, -0.7, 8.0, a)[2], (zp - zm) / (2 * h), rtol=1e-7, atol=1e-9)


def test_qbfs_asphere_file_focuses_where_its_image_surface_is():
    """Thorlabs ASL5040-UV (f 40 mm, NA 0.65, 405 nm): its Q-bfs departure on the conic base,
    measured along the conic's normal, brings the full 45.72 mm beam to a sub-micrometre focus at
    the file's own image surface (the base sphere, radius 17.4 mm, is smaller than the 22.9 mm
    aperture, so Forbes 2007's sphere-normal reading has no sag there; with no normal factor the
    spot is 0.18 mm: tests/data/README.md)."""
    from svblur.lenses.shapes import ForbesQbfs

    p = _load("rayoptics/ASL5040-UV.zmx")
    assert isinstance(p.surfaces[0].shape, ForbesQbfs) and p.wavelengths == pytest.approx((0.405e-3,), rel=1e-14)
    assert Prescription.from_dict(p.to_dict()) == p  # the shape serialises
    fo = first_order(p)
    assert float(fo.efl[1]) == pytest.approx(40.0, abs=1e-3)  # Thorlabs' nominal focal length
    assert float(fo.focus_shift.abs().max()) < 1e-3  # the paraxial focus is on the file's image surface
    tr = trace_general(p, (0.0, 0.0), n_radial=4, n_angular=6, stop_radius=tuple(fo.stop_radius.tolist()))
    assert bool(tr.valid.all()) and float(torch.hypot(tr.x, tr.y).max()) < 1e-3


@pytest.mark.slow
def test_qbfs_on_a_conic_is_optilands_forbes_surface():
    np = pytest.importorskip("numpy")
    forbes = pytest.importorskip("optiland.geometries.forbes.geometry")
    from optiland.coordinate_system import CoordinateSystem

    from svblur.lenses._surfaces import qbfs_conic_sag

    # coefficients exact in float32 (optiland keeps them in single precision)
    a = (-0.8125, -0.3125, 0.125, -0.0625, 0.0078125, -0.001953125)
    c, k, rn = 5.756078762782423e-02, -0.67609120640407927, 27.0
    cfg = forbes.ForbesSurfaceConfig(radius=1 / c, conic=k, norm_radius=rn, terms=dict(enumerate(a)))
    geo = forbes.ForbesQNormalSlopeGeometry(CoordinateSystem(), cfg)
    x = np.linspace(-22.0, 22.0, 23)
    y = 0.4 * x[::-1]
    z = qbfs_conic_sag(torch.tensor(x), torch.tensor(y), c, k, rn, torch.tensor(a, dtype=F64))[0].numpy()
    assert np.abs(z - np.asarray(geo.sag(x, y))).max() < 1e-12


def _general_files() -> list[str]:
    from test_lensfiles import LOADS_GENERAL  # the corpus's non-symmetric files (tests/ is on the path)

    return sorted(LOADS_GENERAL)


ROUND_TRIP_FAST = ("rayoptics/CODV_35571.seq",)  # decentres, a mirror, breaks; the slow tier: every file


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=() if n in ROUND_TRIP_FAST else pytest.mark.slow) for n in _general_files()]
)
def test_non_symmetric_files_round_trip_through_zemax(name: str, tmp_path: Path) -> None:
    # frames are written as coordinate breaks around their surface, mirrors, shapes and apertures
    # as Zemax writes them: the same first-order matrix and the same real rays to 1e-12
    p = _load(name)
    p.to_zemax(tmp_path / "a.zmx")
    q = _load_path(tmp_path / "a.zmx")
    a, b = first_order(p), first_order(q)
    assert torch.allclose(a.matrix, b.matrix, rtol=1e-12, atol=1e-12)
    ta, tb = (trace_general(x, (0.0, 0.0), n_radial=2, n_angular=4, clip=False) for x in (p, q))
    assert torch.equal(ta.valid, tb.valid)
    assert float((ta.position - tb.position).abs().max()) < 1e-12


def _load_path(path: Path) -> Prescription:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Prescription.from_file(path)
