"""Tests of the svblur-simulate command: end to end on a folder of tiny images, sidecars,
resume, sharding, bad files and bad lens files."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from svblur import simulate
from svblur.simulate import (
    LensSpecError,
    image_seed,
    list_images,
    load_lens_spec,
    main,
    parse_lens_spec,
    rebuild_from_sidecar,
    shard,
)


def _write(path: Path, arr: np.ndarray) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, arr)


@pytest.fixture()
def image_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    root = tmp_path / "in"
    _write(root / "a.png", rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    _write(root / "b.png", rng.integers(0, 256, (20, 20), dtype=np.uint8))
    _write(root / "sub" / "c.png", rng.integers(0, 65536, (18, 26), dtype=np.uint16))
    _write(root / "sub" / "d.tif", rng.random((16, 22, 3)).astype(np.float32))
    return root


def _outputs(out: Path) -> dict[str, Path]:
    return {p.relative_to(out).as_posix(): p for p in sorted(out.rglob("*")) if p.is_file()}


def test_end_to_end_random_lenses_sidecars_rebuild(image_dir: Path, tmp_path: Path):
    import imageio.v3 as iio

    out = tmp_path / "out"
    assert main([str(image_dir), str(out), "--random", "--seed", "3", "--quiet"]) == 0
    files = _outputs(out)
    expected = {"a.png", "b.png", "sub/c.png", "sub/d.tif"}
    assert {k for k in files if not k.endswith(".json")} == expected
    assert {k[:-5] for k in files if k.endswith(".json")} == expected
    for name in expected:
        src = np.asarray(iio.imread(image_dir / name))
        dst = np.asarray(iio.imread(out / name))
        assert dst.shape == src.shape and dst.dtype == src.dtype
        side = json.loads((out / (name + ".json")).read_text())
        assert side["source"] == name and side["seed"] == 3 and side["image_seed"] == image_seed(3, name)
        assert set(side["blur_sizes"]) >= {"defocus", "coma", "astigmatism", "field_curvature"}
        # the sidecar rebuilds the output exactly
        rebuilt = rebuild_from_sidecar(out / (name + ".json"), image_dir / name)
        assert np.array_equal(rebuilt, dst), name
        if side["plan"]["blurred"]:
            assert not np.array_equal(dst, src)
    # each image gets its own lens
    lenses = {json.dumps(json.loads((out / (n + ".json")).read_text())["lens"]) for n in expected}
    assert len(lenses) == len(expected)


def test_resume_skips_finished_and_redoes_missing(image_dir: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    assert main([str(image_dir), str(out), "--blur", "defocus=1.5", "coma=0.5", "--quiet"]) == 0
    first = {k: p.read_bytes() for k, p in _outputs(out).items()}
    os.remove(out / "b.png.json")  # as if interrupted after writing b.png but before its sidecar
    mtime_a = (out / "a.png").stat().st_mtime_ns
    capsys.readouterr()
    assert main([str(image_dir), str(out), "--blur", "defocus=1.5", "coma=0.5", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "1 done, 3 already finished" in err
    assert (out / "a.png").stat().st_mtime_ns == mtime_a
    assert {k: p.read_bytes() for k, p in _outputs(out).items()}.keys() == first.keys()
    assert (out / "b.png").read_bytes() == first["b.png"]
    # a different configuration is not mistaken for finished work
    assert main([str(image_dir), str(out), "--blur", "defocus=2.5", "--quiet"]) == 0
    assert "4 done, 0 already finished" in capsys.readouterr().err
    # no temporary files are left behind
    assert not [p for p in out.rglob(".*")]


def test_sharding_partitions_and_matches_single_run(image_dir: Path, tmp_path: Path, monkeypatch):
    whole = tmp_path / "whole"
    assert main([str(image_dir), str(whole), "--random", "--seed", "1", "--quiet"]) == 0
    parts = tmp_path / "parts"
    monkeypatch.setenv("WORLD_SIZE", "3")
    for r in range(3):
        monkeypatch.setenv("RANK", str(r))
        assert main([str(image_dir), str(parts), "--random", "--seed", "1", "--quiet"]) == 0
    a, b = _outputs(whole), _outputs(parts)
    assert a.keys() == b.keys()
    for k in a:
        if k.endswith(".json"):
            assert json.loads(a[k].read_text())["lens"] == json.loads(b[k].read_text())["lens"]
        else:
            assert a[k].read_bytes() == b[k].read_bytes(), k
    items = list(range(10))
    shards = [shard(items, r, 3) for r in range(3)]
    assert sorted(sum(shards, [])) == items and all(set(s).isdisjoint(t) for s in shards for t in shards if s is not t)
    with pytest.raises(ValueError):
        shard(items, 3, 3)


def test_worker_functions_in_process(image_dir: Path, tmp_path: Path):
    """The code a worker process runs gives the single-process result (fast, no subprocess)."""
    one, two = tmp_path / "one", tmp_path / "two"
    assert main([str(image_dir), str(one), "--random", "--seed", "2", "--quiet"]) == 0
    spec = simulate.spec_from_args(simulate.build_parser().parse_args([str(image_dir), str(two), "--random",
                                                                       "--seed", "2"]))
    simulate._worker_init(str(two), spec, "auto", False, "cpu", 1)
    for path, image_id in list_images(image_dir):
        assert simulate._worker_run(str(path), image_id)["status"] == "done"
    for name in ("a.png", "sub/c.png"):
        assert (one / name).read_bytes() == (two / name).read_bytes()


@pytest.mark.slow
def test_workers_give_the_same_result(image_dir: Path, tmp_path: Path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert main([str(image_dir), str(one), "--random", "--seed", "2", "--quiet"]) == 0
    assert main([str(image_dir), str(two), "--random", "--seed", "2", "--quiet", "--workers", "2"]) == 0
    a, b = _outputs(one), _outputs(two)
    assert a.keys() == b.keys()
    for k in a:
        if not k.endswith(".json"):
            assert a[k].read_bytes() == b[k].read_bytes(), k


def test_bad_files_are_reported_and_skipped(image_dir: Path, tmp_path: Path, capsys):
    (image_dir / "broken.png").write_bytes(b"not a png at all")
    (image_dir / "empty.jpg").write_bytes(b"")
    out = tmp_path / "out"
    assert main([str(image_dir), str(out), "--preset", "single_lens_camera", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "broken.png" in err and "empty.jpg" in err and "4 done" in err and "2 failed" in err
    names = _outputs(out)
    assert "broken.png" not in names and "empty.png" not in names and "a.png" in names


def test_single_file_input_and_explain(image_dir: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    assert main([str(image_dir / "a.png"), str(out), "--blur", "astigmatism=2", "distortion=1", "--quiet"]) == 0
    assert (out / "a.png").exists() and (out / "a.png.json").exists()
    capsys.readouterr()
    assert main([str(image_dir), str(out), "--blur", "astigmatism=2", "distortion=1", "--explain"]) == 0
    text = capsys.readouterr().out
    assert "astigmatism" in text and "grid" in text and "distortion warp" in text


def test_lens_files_toml_and_json(tmp_path: Path, image_dir: Path):
    toml = tmp_path / "lens.toml"
    toml.write_text(
        "[random]\n"
        "defocus = [-1.0, 1.0]\n"
        "coma = { uniform = [0.0, 1.0], p = 0.5 }\n"
        "seed = 4\n"
        "[render]\n"
        "boundary = \"replicate\"\n"
        "max_grid = 3\n"
    )
    spec = load_lens_spec(toml)
    assert spec.kind == "random" and spec.seed == 4 and spec.render["boundary"] == "replicate"
    js = tmp_path / "lens.json"
    js.write_text(json.dumps({"lens": {"C": -0.01, "D": -0.02, "aperture_radius": 0.5, "z1": 5.0, "z2": 5.05},
                              "pixel_pitch": 0.004}))
    spec = load_lens_spec(js)
    assert spec.kind == "lens" and spec.pixel_pitch == 0.004
    out = tmp_path / "out"
    assert main([str(image_dir), str(out), "--lens", str(js), "--quiet"]) == 0
    side = json.loads((out / "a.png.json").read_text())
    assert side["lens"]["C"] == -0.01 and side["pixel_pitch"] == 0.004


@pytest.mark.parametrize(
    "content, suffix, message",
    [
        ("[random]\ndefocus = [3.0, 1.0]\n", ".toml", "low must be <= high"),
        ("[blur]\nkoma = 1.0\n", ".toml", "unknown key"),
        ("[lens]\nC = 0.1\n", ".toml", "aperture_radius"),
        ("preset = \"no_such\"\n", ".toml", "unknown preset"),
        ("[blur]\ndefocus = 1\n[random]\ncoma = [0, 1]\n", ".toml", "exactly one"),
        ("[render]\nboundary = \"wrap\"\n[blur]\ndefocus = 1\n", ".toml", "boundary"),
        ("this is = = not toml", ".toml", "invalid TOML"),
        ("{\"blur\": {\"defocus\": \"two\"}}", ".json", "blur.defocus"),
        ("{}", ".yaml", "must end in .toml or .json"),
    ],
)
def test_bad_lens_file_gives_a_clear_error(tmp_path: Path, image_dir: Path, capsys, content, suffix, message):
    f = tmp_path / f"lens{suffix}"
    f.write_text(content)
    with pytest.raises(LensSpecError, match=message) as info:
        load_lens_spec(f)
    assert str(f) in str(info.value)
    assert main([str(image_dir), str(tmp_path / "out"), "--lens", str(f), "--quiet"]) == 2
    assert message.split()[0] in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_listing_ignores_outputs_and_temporaries(image_dir: Path):
    (image_dir / ".a.tmp-123.png").write_bytes(b"partial")
    (image_dir / "notes.txt").write_text("x")
    ids = [i for _, i in list_images(image_dir, exclude=image_dir / "sub")]
    assert ids == ["a.png", "b.png"]
    with pytest.raises(LensSpecError, match="seed"):
        parse_lens_spec({"blur": {"defocus": 1.0}, "seed": 3})
