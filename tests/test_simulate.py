"""Tests of the svblur-simulate command: end to end on a folder of tiny images, sidecars,
resume, sharding, bad files and bad lens files."""
from __future__ import annotations

import json
import math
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

pytestmark = pytest.mark.cpu_only(reason="svblur-simulate CLI: subprocess runs and image file IO")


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


@pytest.mark.slow  # the fast tier resumes in test_resume_redoes_a_changed_source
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


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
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


@pytest.mark.slow  # 0.4 s: in the slow tier to keep the fast one under 60 s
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
        ("[render]\nkernel_size = 100001\n[blur]\ndefocus = 1\n", ".toml", "kernel_size"),
        ("[render]\nmax_grid = 100000\n[blur]\ndefocus = 1\n", ".toml", "max_grid"),
        ("this is = = not toml", ".toml", "invalid TOML"),
        ("{\"blur\": {\"defocus\": \"two\"}}", ".json", "blur.defocus"),
        ("{}", ".yaml", "must end in .toml, .json, .zmx or .seq"),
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


# ----------------------------------------------------------------------------- hardening (issue 9)
def test_same_stem_different_extensions_get_their_own_outputs(tmp_path: Path, capsys):
    rng = np.random.default_rng(1)
    src = tmp_path / "in"
    _write(src / "x.png", rng.integers(0, 256, (16, 20, 3), dtype=np.uint8))
    _write(src / "x.jpg", rng.integers(0, 256, (16, 20, 3), dtype=np.uint8))
    out = tmp_path / "out"
    assert main([str(src), str(out), "--blur", "defocus=1.5", "--quiet"]) == 0
    assert "2 done, 0 already finished" in capsys.readouterr().err
    names = set(_outputs(out))
    assert names == {"x.png", "x.png.json", "x.jpg.png", "x.jpg.png.json"}
    assert json.loads((out / "x.jpg.png.json").read_text())["source"] == "x.jpg"
    assert main([str(src), str(out), "--blur", "defocus=1.5", "--quiet"]) == 0
    assert "0 done, 2 already finished" in capsys.readouterr().err


def test_an_output_clash_is_refused_before_any_work(tmp_path: Path, capsys):
    src = tmp_path / "in"
    _write(src / "x.tif.png", np.zeros((8, 8), np.uint8))
    _write(src / "x.tif", np.zeros((8, 8), np.uint8))
    out = tmp_path / "out"
    assert main([str(src), str(out), "--blur", "defocus=1", "--format", "png", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "x.tif" in err and "same output" in err and "Traceback" not in err
    assert not out.exists()


def test_preset_maps_a_photo_of_any_size_onto_its_sensor(tmp_path: Path, capsys):
    from svblur.presets import SENSORS

    spec = simulate.spec_from_args(simulate.build_parser().parse_args(
        ["i", "o", "--preset", "single_lens_camera", "--preset-defocus", "-0.084"]))
    sensor = SENSORS["single_lens_camera"]
    lens, pitch, extras = simulate.lens_for_image(spec, "photo.jpg", (3000, 4000))
    assert pitch == pytest.approx(sensor.pixel_pitch * sensor.image_size[0] / 3000, rel=1e-12)
    assert "spans" in extras["sensor_mapping"]
    # the README's first command on a photo of another size than the sensor runs
    src = tmp_path / "in"
    _write(src / "photo.jpg", np.random.default_rng(2).integers(0, 256, (60, 80, 3), dtype=np.uint8))
    out = tmp_path / "out"
    assert main([str(src), str(out), "--preset", "single_lens_camera", "--preset-defocus", "-0.084", "--quiet"]) == 0
    side = json.loads((out / "photo.jpg.png.json").read_text())
    assert side["pixel_pitch"] == pytest.approx(sensor.pixel_pitch * 480 / 60, rel=1e-12)
    assert "sensor_mapping" in side


def test_a_photo_wider_than_the_sensor_spans_its_diagonal():
    from svblur.presets import SENSORS

    sensor = SENSORS["single_lens_camera"]  # 480 x 640
    h, w = 100, 400  # 4:1: spanning the height would put the corners beyond the sensor's
    p = sensor.pixel_pitch_for((h, w))
    assert 0.5 * p * math.hypot(h, w) == pytest.approx(sensor.half_diagonal, rel=1e-12)
    assert p < sensor.pixel_pitch * 480 / h


def test_a_capped_kernel_is_reported_in_the_output_and_the_sidecar(tmp_path: Path, capsys):
    src = tmp_path / "in"
    _write(src / "a.png", np.random.default_rng(3).integers(0, 256, (24, 24), dtype=np.uint8))
    lens = tmp_path / "lens.toml"
    lens.write_text("[blur]\ndefocus = 6.0\n[render]\nmax_kernel_size = 5\n")
    out = tmp_path / "out"
    assert main([str(src), str(out), "--lens", str(lens), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: a.png: kernel size capped" in err and "1 with a warning" in err
    side = json.loads((out / "a.png.json").read_text())
    assert side["plan"]["kernel_capped"] and side["plan"]["kernel_size"] == 5
    assert side["plan"]["kernel_size_needed"] > 5 and "capped" in side["warning"]


def test_resume_redoes_a_changed_source(image_dir: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    args = [str(image_dir), str(out), "--blur", "defocus=1.5", "--quiet"]
    assert main(args) == 0
    before = (out / "a.png").read_bytes()
    _write(image_dir / "a.png", np.full((24, 32, 3), 200, np.uint8))  # same name, new content
    os.utime(image_dir / "a.png", ns=(1, 1))
    capsys.readouterr()
    assert main(args) == 0
    assert "1 done, 3 already finished" in capsys.readouterr().err
    assert (out / "a.png").read_bytes() != before


@pytest.mark.parametrize("where", ["same", "inside"])
def test_output_folder_equal_to_or_inside_the_input_is_refused(image_dir: Path, capsys, where):
    out = image_dir if where == "same" else image_dir / "blurred"
    assert main([str(image_dir), str(out), "--blur", "defocus=1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert ("is the input folder" if where == "same" else "inside the input folder") in err
    assert not (image_dir / "blurred").exists() and "Traceback" not in err


def test_empty_input_folder_and_uncreatable_output(tmp_path: Path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([str(empty), str(tmp_path / "out"), "--blur", "defocus=1", "--quiet"]) == 0
    assert "no images under" in capsys.readouterr().err
    src = tmp_path / "in"
    _write(src / "a.png", np.zeros((8, 8), np.uint8))
    blocker = tmp_path / "file.txt"
    blocker.write_text("a file, not a folder")
    assert main([str(src), str(blocker / "out"), "--blur", "defocus=1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot create or write the output folder" in err[0]


def test_explain_reports_a_failure_in_one_line(tmp_path: Path, capsys):
    src = tmp_path / "in"
    _write(src / "a.png", np.zeros((64, 64), np.uint8))
    lens = tmp_path / "lens.json"  # far more distortion than the warp allows on this image
    lens.write_text(json.dumps({"lens": {"E": 500.0, "aperture_radius": 0.5, "z1": 5.0, "z2": 5.05},
                                "pixel_pitch": 0.004}))
    assert main([str(src), str(tmp_path / "out"), "--lens", str(lens), "--explain"]) == 1
    text = capsys.readouterr().out
    assert "the run would fail on this image: ValueError:" in text and "pixel_pitch" in text
    assert "Traceback" not in text and "distortion='kernel'" not in text
    assert main([str(src), str(tmp_path / "out"), "--lens", str(lens), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "pixel_pitch" in err and "distortion='kernel'" not in err


def test_format_is_validated(image_dir: Path, tmp_path: Path, capsys):
    with pytest.raises(SystemExit) as info:
        main([str(image_dir), str(tmp_path / "out"), "--blur", "defocus=1", "--format", "gif"])
    assert info.value.code == 2
    assert "--format" in capsys.readouterr().err and not (tmp_path / "out").exists()
    with pytest.raises(LensSpecError, match="--format"):
        simulate.output_paths(tmp_path, "a.png", "exr")


def _pil_save(path: Path, img, **kw) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, **kw)


def test_reading_cmyk_multipage_la_exif_and_corrupt_files(tmp_path: Path):
    from PIL import Image

    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)
    _pil_save(tmp_path / "cmyk.jpg", Image.fromarray(rgb).convert("CMYK"), quality=95)
    arr, notes = simulate.read_image_info(tmp_path / "cmyk.jpg")
    assert arr.shape == (12, 20, 3) and notes["converted"] == "CMYK -> RGB"
    # multi-page TIFF: the first page, not a page axis mistaken for channels
    import tifffile

    pages = rng.integers(0, 256, (3, 10, 14), dtype=np.uint8)
    with tifffile.TiffWriter(tmp_path / "pages.tif") as tw:
        for page in pages:
            tw.write(page)
    arr, notes = simulate.read_image_info(tmp_path / "pages.tif")
    assert np.array_equal(arr, pages[0]) and "3 pages" in notes["pages"]
    # a 3 x 50 grey + alpha image stays 3 x 50 x 2 (no channel-first guess)
    la = rng.integers(0, 256, (3, 50, 2), dtype=np.uint8)
    _pil_save(tmp_path / "la.png", Image.fromarray(la, mode="LA"))
    arr, _ = simulate.read_image_info(tmp_path / "la.png")
    assert np.array_equal(arr, la)
    # EXIF orientation 6 (rotate 90° clockwise to display): applied
    img = Image.fromarray(rgb)
    exif = img.getexif()
    exif[0x0112] = 6
    _pil_save(tmp_path / "rot.jpg", img, exif=exif, quality=95)
    arr, notes = simulate.read_image_info(tmp_path / "rot.jpg")
    assert arr.shape == (20, 12, 3) and "orientation 6" in notes["exif_orientation"]
    # a corrupt file: a one-line "cannot decode" message, no plugin advice
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(OSError, match="cannot decode image") as info:
        simulate.read_image(tmp_path / "bad.png")
    assert "install" not in str(info.value) and "\n" not in str(info.value)


def test_alpha_is_blurred_premultiplied(tmp_path: Path):
    from svblur.augmentation import blur_sizes_to_lens

    h, w = 16, 24
    rgba = np.zeros((h, w, 4), np.float32)
    rgba[:, : w // 2, 0] = 1.0  # red where fully transparent: must not bleed into the opaque half
    rgba[:, w // 2 :, 3] = 1.0
    rgba[:, w // 2 :, 2] = 0.5  # opaque blue
    lens = blur_sizes_to_lens((h, w), defocus=2.0)
    out, _ = simulate.blur_array(rgba, lens, 0.005, {"boundary": "replicate"})
    opaque = out[:, :, 3] > 1e-3
    assert np.all(out[..., 0][opaque] < 1e-5)  # no red from transparent pixels
    assert np.allclose(out[..., 2][opaque], 0.5, atol=1e-5)  # the colour of the only opaque pixels
    assert 0.0 < out[h // 2, w // 2 - 1, 3] < 1.0  # alpha blurred as coverage


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start_run(tmp_path: Path, n: int = 200):
    # Enough images that a fast machine is still mid-run when the signal comes (24 finished first).
    import subprocess
    import sys

    rng = np.random.default_rng(5)
    src = tmp_path / "in"
    for i in range(n):
        _write(src / f"img{i:02d}.png", rng.integers(0, 256, (96, 96, 3), dtype=np.uint8))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "svblur.simulate", str(src), str(out), "--random", "--workers", "2",
                             "--quiet"], stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    import time

    t0 = time.time()
    while not list(out.glob("*.json")) and time.time() - t0 < 60:
        time.sleep(0.05)
    return proc, out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_ctrl_c_with_workers_stops_promptly_and_the_summary_matches_the_disk(tmp_path: Path):
    import signal
    import time

    proc, out = _start_run(tmp_path)
    workers = _children(proc.pid)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and time.time() - t0 < 15
    done = int(err.split(" done,")[0].rsplit(" ", 1)[1])
    assert done == len(list(out.glob("*.json"))) and done < 200
    assert not [p for p in out.rglob(".*")]  # no temporaries left
    time.sleep(0.5)
    assert not [w for w in workers if _alive(w)]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_workers_exit_when_the_parent_is_killed(tmp_path: Path):
    import signal
    import time

    proc, _ = _start_run(tmp_path)
    workers = _children(proc.pid)
    assert workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    t0 = time.time()
    while [w for w in workers if _alive(w)] and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)]
