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
from svblur.lenses.general_trace import GeneralRays, first_order, general_system, trace_general_rays
from svblur.lenses.shapes import Toroid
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
)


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
