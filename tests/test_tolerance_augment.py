"""Tolerances as augmentation (issue 19): a manufactured copy per sample in RandomLensBlur and svblur-simulate."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from svblur import presets
from svblur.augmentation import RandomLensBlur
from svblur.augmentation.prescriptions import TOLERANCE_OPERANDS, TOLERANCE_PARAMS
from svblur.cli import simulate as sim
from svblur.cli.spec import LensSpecError, parse_lens_spec
from svblur.lenses.tolerances import Tolerance, Tolerances
from svblur.optics.lens import LENS_FIELDS, Lens

pytestmark = pytest.mark.cpu_only(reason="prescriptions, CLI files")


@pytest.fixture(scope="module")
def cooke():
    return presets.cooke_triplet()


@pytest.fixture(scope="module")
def budget(cooke):
    return Tolerances.standard(cooke, decenter=0.0, tilt=0.0)  # symmetric copies (today's PSFField)


def test_layer_draws_a_copy_per_sample_and_replays_it(cooke, budget) -> None:
    x = torch.rand(3, 1, 24, 24, generator=torch.Generator().manual_seed(0))
    aug = RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=budget, p=1.0,
                         generator=torch.Generator().manual_seed(1))
    y = aug(x)
    params = aug._params
    m = len(budget.items)
    assert all(tuple(params[k].shape) == (3, m) for k in TOLERANCE_PARAMS)
    assert torch.equal(aug(x, params=params), y)  # replay: the params alone rebuild the copies
    again = RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=budget, p=1.0,
                           generator=torch.Generator().manual_seed(1))
    redrawn = again.forward_parameters((3, 1, 24, 24))  # reproducible from the layer's generator
    assert all(torch.equal(redrawn[k], params[k]) for k in TOLERANCE_PARAMS)
    pool = aug.prescription_pool
    errors = pool.drawn_errors(params)
    values = params["tolerance_value"]
    assert not torch.equal(values[0], values[1])  # each sample its own copy
    assert [e["operand"] for e in errors[0]] == [t.operand for t in budget.items]
    assert [TOLERANCE_OPERANDS[int(c)] for c in params["tolerance_operand"][2]] == [t.operand for t in budget.items]
    for i in range(3):  # sample i is the budget applied to the nominal lens with its drawn values
        assert pool.prescription(params, i) == budget.apply(cooke, values[i])
        assert [e["value"] for e in errors[i]] == values[i].tolist()
    # the third-order path renders exactly each copy's to_lens()
    lens = aug.lens_from_params(params, (24, 24))
    ref = Lens.stack([budget.apply(cooke, values[i]).to_lens().broadcast() for i in range(3)])
    for name in LENS_FIELDS:
        assert torch.equal(getattr(lens, name), getattr(ref, name))
    text = aug.explain(x.shape)
    assert "one copy costs" in text and f"{m} operands" in text


def test_layer_refuses_what_it_cannot_render(cooke, budget) -> None:
    decentred = Tolerances([Tolerance("TEDY", 0, 1, -0.02, 0.02), Tolerance("TTHI", 1, low=-0.05, high=0.05)],
                           refocus=False)  # (refocusing a non-symmetric copy traces its real axis: slower)
    with pytest.raises(ValueError, match=r"non-symmetric copy.*model='real_rays'"):
        RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=decentred)
    with pytest.raises(ValueError, match=r"real-ray kernels only: use model='real_rays' \(not 'diffraction'\)"):
        with warnings.catch_warnings():  # the once-per-process note that 'diffraction' changed its meaning
            warnings.simplefilter("ignore", DeprecationWarning)
            RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=decentred, model="diffraction")
    # with real rays the copies are the decentred lenses, drawn and replayed like any other
    aug = RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=decentred, model="real_rays", p=1.0,
                         generator=torch.Generator().manual_seed(3))
    params = aug.forward_parameters((2, 1, 16, 16))
    copy = aug.prescription_pool.prescription(params, 1)
    assert not copy.rotationally_symmetric and copy == decentred.apply(cooke, params["tolerance_value"][1])
    with pytest.raises(ValueError, match="need the layer's render options"):  # its targets follow its own field
        aug.prescription_pool.map_points(torch.zeros(2, 1, 2), params, (16, 16))
    with pytest.raises(ValueError, match="tolerances= needs lenses="):
        RandomLensBlur(tolerances=budget)
    with pytest.raises(TypeError, match="tolerances must be"):
        RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=3)
    with pytest.raises(ValueError, match="one entry per prescription"):
        RandomLensBlur(lenses=[cooke, cooke], pixel_pitch=0.01, tolerances=[budget])
    with pytest.raises(ValueError, match=r"lenses\[0\].*outside the prescription"):
        RandomLensBlur(lenses=cooke, pixel_pitch=0.01, tolerances=Tolerances([Tolerance("TTHI", 40, low=0, high=1)]))


def test_layer_real_rays_copy_replays(cooke) -> None:
    small = Tolerances([Tolerance("TTHI", 1, low=-0.2, high=0.2), Tolerance("TRAD", 4, low=-2.0, high=2.0)])
    x = torch.rand(2, 1, 12, 12, generator=torch.Generator().manual_seed(0))
    aug = RandomLensBlur(lenses=cooke, pixel_pitch=0.02, tolerances=small, model="real_rays", p=1.0, grid=(1, 1),
                         kernel_size=5, generator=torch.Generator().manual_seed(2))
    y = aug(x)
    assert torch.equal(aug(x, params=aug._params), y)
    f0, f1 = aug.prescription_pool.last_fields
    assert f0 is not None and f1 is not None and not torch.equal(f0.kernels, f1.kernels)


def _images(tmp_path: Path) -> Path:
    from svblur.io.images import write_image

    src = tmp_path / "in"
    rng = np.random.default_rng(0)
    write_image(src / "a.png", (rng.random((20, 24, 3)) * 255).astype(np.uint8))
    return src


@pytest.mark.parametrize("model", ["to_lens", "real_rays"])
def test_simulate_records_the_errors_and_replays_bit_identically(tmp_path, model) -> None:
    src = _images(tmp_path)
    lens = Path(sim.__file__).parents[1] / "lenses" / "files" / "cooke_triplet.zmx"
    args = [str(src), str(tmp_path / "out"), "--lens", str(lens), "--quiet", "--seed", "5",  # [-4:]: tolerances
            "--tolerances", '{"operands": [{"operand": "TTHI", "first": 1, "low": -0.1, "high": 0.1}, '
                            '{"operand": "TIND", "first": 4, "low": -1e-3, "high": 1e-3}], "refocus": false}']
    if model == "real_rays":
        spec_file = tmp_path / "lens.toml"
        spec_file.write_text(f'prescription = "{lens}"\n[render]\nmodel = "real_rays"\ngrid = [1, 1]\n'
                             'kernel_size = 5\n')
        args[3] = str(spec_file)
    assert sim.main(args) == 0
    side = json.loads((tmp_path / "out" / "a.png.json").read_text())
    tol = side["tolerances"]
    assert [e["operand"] for e in tol["errors"]] == ["TTHI", "TIND"] and tol["refocus"] is False
    assert abs(tol["errors"][0]["value"]) <= 0.3  # normal, ±2σ = ±0.1
    out = sim.read_image(tmp_path / "out" / "a.png")
    assert np.array_equal(sim.rebuild_from_sidecar(tmp_path / "out" / "a.png.json", src / "a.png"), out)
    # the copy is not the nominal lens: the same run without tolerances differs
    assert sim.main(args[:-4] + ["--overwrite"]) == 0
    assert not np.array_equal(sim.read_image(tmp_path / "out" / "a.png"), out)


def test_tolerance_specs(tmp_path, cooke) -> None:
    table = {"prescription": cooke.to_dict(), "pixel_pitch": 0.01}
    with pytest.raises(LensSpecError, match="non-symmetric"):  # the standard budget decentres: not on to_lens
        parse_lens_spec({**table, "tolerances": "standard"})
    real = parse_lens_spec({**table, "tolerances": "standard", "render": {"model": "real_rays"}})  # the 2-D field
    assert real.tolerances_obj().labels == Tolerances.standard(cooke).labels
    spec = parse_lens_spec({**table, "tolerances": {"standard": {"decenter": 0, "tilt": 0}}, "seed": 3})
    assert spec.tolerances_obj().labels == Tolerances.standard(cooke, decenter=0, tilt=0).labels and spec.seed == 3
    for bad, msg in (({"standrd": True}, "unknown key"), ({"file": True}, "Zemax .zmx"),
                     ({"operands": [{"operand": "TXYZ", "first": 0}]}, r"operands\[0\].*operand"),
                     ({"operands": [{"operand": "TTHI", "first": 0}], "refocus": "yes"}, "refocus")):
        with pytest.raises(LensSpecError, match=msg):
            parse_lens_spec({**table, "tolerances": bad})
    with pytest.raises(LensSpecError, match="need a real lens"):
        parse_lens_spec({"preset": "ir_telescope", "tolerances": "standard"})
    # 'file': the TOL operands of the lens's .zmx file
    from svblur.lenses.zemax import decode_zemax

    text = decode_zemax((Path(sim.__file__).parents[1] / "lenses" / "files" / "cooke_triplet.zmx").read_bytes())
    zmx = tmp_path / "tol.zmx"
    zmx.write_text(text + "\nTOL TTHI 2 0 -0.02 0.02 0 0 0\nTOL TFRN 5 0 -1 1 0 0 0\n")
    spec = parse_lens_spec({"prescription": {"file": zmx.name}, "tolerances": "file"}, base_dir=tmp_path)
    assert spec.tolerances_obj().labels == ("TTHI 1", "TFRN 4")


def test_lens_blur_keeps_one_manufactured_copy(cooke, budget) -> None:
    from svblur.augmentation import LensBlur

    x = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
    layer = LensBlur(cooke, 0.01, model="gaussian", tolerances=budget, generator=torch.Generator().manual_seed(4))
    values = budget.draw(torch.Generator().manual_seed(4))[0]
    assert [e["value"] for e in layer.tolerance_errors] == values.tolist()
    assert layer.nominal_prescription is cooke
    same = LensBlur(budget.apply(cooke, values), 0.01, model="gaussian")
    assert torch.equal(layer(x), same(x))
    with pytest.raises(ValueError, match="needs lens to be a svblur.Prescription"):
        LensBlur("ir_telescope", tolerances=budget)


@pytest.mark.slow
def test_layer_decentred_copy_moves_the_image_by_the_closed_form(cooke) -> None:
    from svblur.lenses.tolerances import first_order_sensitivities

    lens, d, pitch = cooke.refocus(0.0), 0.005, 0.005
    tol = Tolerances([Tolerance("TEDY", 2, 3, low=d, high=d)], refocus=False)
    shift = float(first_order_sensitivities(lens, tol).image_shift[0, 1]) * d / pitch  # px, along the rows
    x = torch.zeros(1, 1, 21, 21, dtype=torch.float64)
    x[0, 0, 10, 10] = 1.0
    aug = RandomLensBlur(lenses=lens, pixel_pitch=pitch, tolerances=tol, model="real_rays", p=1.0, grid=(1, 1),
                         kernel_size=9, generator=torch.Generator().manual_seed(0))
    y = aug(x)[0, 0]
    r = torch.arange(21, dtype=torch.float64)
    row, col = float((y.sum(1) * r).sum() / y.sum()) - 10, float((y.sum(0) * r).sum() / y.sum()) - 10
    assert abs(col) < 1e-6 and float(y.sum()) == pytest.approx(1.0, abs=1e-6)
    # the Gaussian image point moves by the closed form; the decentre's field-constant coma adds a few % to
    # the centroid (2 % here: 2.28 px measured, 2.23 px closed form)
    assert row == pytest.approx(shift, rel=0.05) and abs(shift) > 2.0
    assert torch.equal(aug(x, params=aug._params)[0, 0], y)
    # targets follow the copy's 2-D warp: the centre goes where the chief ray goes (the closed form, to 1 %)
    # and the mask's D⁻¹ brings it back
    pool = aug.prescription_pool
    q = pool.map_points(torch.tensor([[[10.0, 10.0]]], dtype=torch.float64), aug._params, (21, 21), aug.options)
    assert float(q[0, 0, 0]) == pytest.approx(10.0, abs=1e-6)
    assert float(q[0, 0, 1]) - 10 == pytest.approx(shift, rel=0.01)
    mask = torch.zeros(1, 1, 21, 21)
    mask[0, 0, 10, 10] = 1.0
    moved = pool.remap_mask(mask, aug._params, aug.options)[0, 0]
    assert moved.sum() == 1 and int(moved.argmax()) == 21 * round(10 + shift) + 10


@pytest.mark.slow
def test_simulate_decentred_copy_replays_bit_identically(tmp_path) -> None:
    src = _images(tmp_path)
    lens = Path(sim.__file__).parents[1] / "lenses" / "files" / "cooke_triplet.zmx"
    spec_file = tmp_path / "lens.toml"
    spec_file.write_text(f'prescription = "{lens}"\npixel_pitch = 0.01\nseed = 1\n[render]\nmodel = "real_rays"\n'
                         'grid = [2, 2]\nkernel_size = 7\n[tolerances]\nrefocus = false\n'
                         '[tolerances.standard]\nthickness = 0\nfringes = 0\nindex = 0\nabbe = 0\n')
    assert sim.main([str(src), str(tmp_path / "out"), "--lens", str(spec_file), "--quiet"]) == 0
    side = json.loads((tmp_path / "out" / "a.png.json").read_text())
    assert {e["operand"] for e in side["tolerances"]["errors"]} == {"TEDX", "TEDY", "TETX", "TETY"}
    out = sim.read_image(tmp_path / "out" / "a.png")
    assert np.array_equal(sim.rebuild_from_sidecar(tmp_path / "out" / "a.png.json", src / "a.png"), out)
