"""The quickstart demo runs on a small picture and writes its PNGs."""
from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from svblur.demo import DEMO_DEFOCUS, kernel_mosaic, main, run_demo, shown_nodes

pytestmark = pytest.mark.cpu_only(reason="the svblur-demo CLI: image and PNG file IO")


# the telescope's defocus disk (radius 107 µm) is sub-pixel on a 64-px picture spread over its
# 7.7 mm sensor, so that case takes the pixel pitch of the default 384-px demo instead
@pytest.mark.parametrize("preset,pitch", [("single_lens_camera", None), ("ir_telescope", 0.02)])
def test_demo_writes_the_blurred_picture_and_the_psf_field(tmp_path, preset, pitch):
    res = run_demo(preset, out=tmp_path, size=64, pixel_pitch=pitch, verbose=False)
    for path in (res.original_path, res.blurred_path, res.psf_field_path):
        assert path.exists() and path.suffix == ".png" and path.parent == tmp_path
    orig = mpimg.imread(res.original_path)
    blur = mpimg.imread(res.blurred_path)
    assert orig.shape == blur.shape and orig.shape[:2] == res.image_size
    # the lens blurs: local contrast drops, mean brightness stays (flux is kept)
    grad = lambda a: np.abs(np.diff(a[..., :3].astype(np.float64), axis=1)).mean()  # noqa: E731
    assert grad(blur) < 0.8 * grad(orig)
    assert abs(blur[..., :3].mean() - orig[..., :3].mean()) < 0.05
    assert mpimg.imread(res.psf_field_path).ndim == 3
    assert f"defocus {DEMO_DEFOCUS[preset]:g} mm" in res.explanation and "PSFField" in res.explanation


def test_demo_command_line(tmp_path, capsys):
    rc = main(["--preset", "single_lens_camera", "--defocus", "-0.05", "--out", str(tmp_path / "o"),
               "--size", "48", "--grid", "3", "--kernel-size", "15", "--image", "camera"])
    assert rc == 0
    assert (tmp_path / "o" / "blurred.png").exists() and (tmp_path / "o" / "psf_field.png").exists()
    out = capsys.readouterr().out
    assert "grid 3x3 and kernel_size 15 given by the caller" in out and "3x3 grid, K=15" in out


def test_demo_rejects_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--preset", "no_such_lens", "--out", str(tmp_path)])
    assert main(["--size", "4", "--out", str(tmp_path)]) == 2
    assert "size" in capsys.readouterr().err


def test_kernel_mosaic_tiles_each_kernel_scaled_to_its_peak():
    import torch

    k = torch.rand(2, 3, 5, 5, generator=torch.Generator().manual_seed(0))
    m = kernel_mosaic(k, gap=1)
    assert m.shape == (2 * 6 - 1, 3 * 6 - 1)
    tile = m[6:11, 12:17]
    assert np.allclose(tile, (k[1, 2] / k[1, 2].max()).numpy())
    assert np.isnan(m[5, 0]) and np.isnan(m[0, 5])
    assert shown_nodes(20, 9)[0] == 0 and shown_nodes(20, 9)[-1] == 19 and len(shown_nodes(20, 9)) == 9
    assert shown_nodes(4, 9) == [0, 1, 2, 3]
