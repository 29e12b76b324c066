"""The quickstart demo: blur a scikit-image picture with a preset lens (``svblur-demo``).

It takes a bundled picture (``skimage.data``), places it on the preset's sensor, builds the
lens's :class:`~svblur.field.PSFField` (grid and kernel size suggested from the lens, and said
why), applies distortion and the spatially varying blur, and writes

* ``original.png`` and ``blurred.png`` (the picture before and after the lens),
* ``psf_field.png`` (the node kernels tiled on their grid, each scaled to its own peak),

then prints what it did (``field.explain()`` and the operator's plan).

Sensor mapping: the picture is resized to ``--size`` pixels on its longer side and spread over
the preset sensor's height (``SENSORS[preset]``; its diagonal for a picture wider than the
sensor: :meth:`svblur.presets.Sensor.pixel_pitch_for`, the rule ``svblur-simulate`` uses for
photos too), so the picture sees the lens's field of view; the demo pixel pitch is therefore
``sensor pitch × sensor height / picture height`` and the blur, in demo pixels, shrinks by the
same factor. ``--pixel-pitch`` overrides it.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import skimage.data
import torch
from skimage.transform import resize

from . import presets
from .field import PSFField
from .operator import BOUNDARIES

PICTURES = ("astronaut", "camera", "chelsea", "coffee", "rocket")

#: Defocus (mm) the demo uses when ``--defocus`` is not given: where each preset shows its
#: spatially varying blur best. The camera's table sensor position lies 84 µm beyond the
#: paraxial focus, which blurs the whole frame (σ ≈ 8–16 px at 1.4 µm); at the paraxial focus
#: the centre is sharp (σ ≈ 3 px) and the corners are not (≈ 11 px). The telescope is sharper
#: than a pixel in focus, so the demo shows the paper's defocused case (0.2 mm).
DEMO_DEFOCUS = {"single_lens_camera": -0.084, "ir_telescope": 0.2}


@dataclass
class DemoResult:
    """What :func:`run_demo` produced."""

    original_path: Path
    blurred_path: Path
    psf_field_path: Path
    explanation: str
    pixel_pitch: float
    image_size: tuple[int, int]
    seconds: float


def load_picture(name: str, size: int) -> torch.Tensor:
    """A ``skimage.data`` picture as a float32 ``[1, C, H, W]`` tensor in [0, 1], longer side ``size``."""
    if name not in PICTURES:
        raise ValueError(f"image must be one of {list(PICTURES)}, got {name!r}")
    img = getattr(skimage.data, name)()
    img = img.astype(np.float64) / (255.0 if img.dtype == np.uint8 else 1.0)
    h, w = img.shape[:2]
    scale = size / max(h, w)
    new = (max(1, round(h * scale)), max(1, round(w * scale)))
    if new != (h, w):
        img = resize(img, new + img.shape[2:], anti_aliasing=scale < 1, order=1)
    if img.ndim == 2:
        img = img[:, :, None]
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().unsqueeze(0).clamp(0, 1)


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    a = x.detach().squeeze(0).clamp(0, 1).mul(255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    return a[:, :, 0] if a.shape[2] == 1 else a


def save_image(x: torch.Tensor, path: Path) -> Path:
    """Write a ``[1, C, H, W]`` image in [0, 1] as PNG (grey for one channel)."""
    # not a cycle: Agg must be chosen before pyplot is imported, at call time, so that importing
    # svblur.demo leaves the caller's matplotlib backend alone
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = _to_uint8(x)
    plt.imsave(path, a, cmap="gray" if a.ndim == 2 else None, vmin=0, vmax=255)
    return path


def shown_nodes(n: int, max_shown: int) -> list[int]:
    """Evenly spaced node indices, first and last included, at most ``max_shown``."""
    if n <= max_shown:
        return list(range(n))
    return sorted({round(i * (n - 1) / (max_shown - 1)) for i in range(max_shown)})


def kernel_mosaic(kernels: torch.Tensor, gap: int = 2) -> np.ndarray:
    """Tile ``[gy, gx, K, K]`` kernels into one array, each scaled to its own peak; NaN gaps."""
    k = kernels.detach().to(torch.float64).cpu()
    gy, gx, K, _ = k.shape
    peak = k.amax(dim=(-1, -2), keepdim=True).clamp_min(1e-300)
    scaled = (k / peak).numpy()
    out = np.full((gy * (K + gap) - gap, gx * (K + gap) - gap), np.nan)
    for i in range(gy):  # display only: a handful of tiles
        for j in range(gx):
            out[i * (K + gap) : i * (K + gap) + K, j * (K + gap) : j * (K + gap) + K] = scaled[i, j]
    return out


def save_psf_field(field, path: Path, title: str, max_shown: int = 9) -> Path:
    """Write the PSF-field picture: node kernels on their grid (channel 0 / sample 0 if batched).

    At most ``max_shown`` nodes per axis are drawn (evenly spaced, corners included).
    """
    # not a cycle: Agg must be chosen before pyplot is imported, at call time, so that importing
    # svblur.demo leaves the caller's matplotlib backend alone
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = field.kernels
    while k.ndim > 4:
        k = k[0]
    gy, gx = field.grid
    rows, cols = shown_nodes(gy, max_shown), shown_nodes(gx, max_shown)
    mosaic = kernel_mosaic(k[rows][:, cols])
    subset = "" if (len(rows), len(cols)) == (gy, gx) else f", {len(rows)}x{len(cols)} of them shown"
    H, W = field.image_size
    fig_w = 7.0
    fig_h = fig_w * mosaic.shape[0] / mosaic.shape[1] + 0.9
    fig, ax = plt.subplots(figsize=(fig_w, fig_h), dpi=120)
    cmap = plt.get_cmap("magma").with_extremes(bad="white")
    ax.imshow(np.sqrt(np.clip(mosaic, 0, None)), cmap=cmap, interpolation="nearest", vmin=0, vmax=1)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(
        f"{gy}x{gx} node kernels ({field.kernel_size}x{field.kernel_size} px) of a {H}x{W} image{subset};\n"
        "each scaled to its own peak, sqrt intensity", fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def run_demo(
    preset: str = "single_lens_camera",
    defocus: float | None = None,
    out: str | Path = "out",
    *,
    image: str = "astronaut",
    size: int = 384,
    model: str = "gaussian",
    grid: tuple[int, int] | None = None,
    kernel_size: int | None = None,
    pixel_pitch: float | None = None,
    boundary: str = "reflect",
    verbose: bool = True,
) -> DemoResult:
    """Blur a picture with a preset lens and write the PNGs; see the module docstring."""
    t0 = time.perf_counter()
    if preset not in presets.PRESETS:
        raise ValueError(f"preset must be one of {sorted(presets.PRESETS)}, got {preset!r}")
    if isinstance(size, bool) or not isinstance(size, int) or size < 16:
        raise ValueError(f"size must be an integer >= 16, got {size!r}")
    if defocus is None:
        defocus = DEMO_DEFOCUS.get(preset, 0.0)
    lens = presets.PRESETS[preset](defocus=defocus)
    sensor = presets.SENSORS[preset]
    x = load_picture(image, size)
    H, W = x.shape[-2:]
    if pixel_pitch is None:
        pixel_pitch = sensor.pixel_pitch_for((H, W))
    field = PSFField(lens, (H, W), pixel_pitch, grid=grid, kernel_size=kernel_size, model=model,
                     wavelength=sensor.wavelength)
    with torch.no_grad():
        y = field.apply(x, boundary=boundary)
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    original_path = save_image(x, outdir / "original.png")
    blurred_path = save_image(y, outdir / "blurred.png")
    title = f"svblur: {preset} (defocus {defocus:g} mm), {model} PSF field"
    psf_path = save_psf_field(field, outdir / "psf_field.png", title)
    op = field.operator(boundary=boundary)
    explanation = "\n".join([
        f"svblur demo: skimage.data.{image}() {H}x{W}, preset {preset!r}, defocus {defocus:g} mm",
        f"  sensor mapping: the picture spans the {sensor.image_size[0]}x{sensor.image_size[1]} px x "
        f"{sensor.pixel_pitch * 1000:.4g} µm sensor: demo pixel pitch {pixel_pitch * 1000:.4g} µm",
        field.explain(),
        op.explain(tuple(x.shape)),
    ])
    seconds = time.perf_counter() - t0
    explanation += (
        f"\nwrote {original_path}, {blurred_path}, {psf_path} in {seconds:.1f} s"
    )
    if verbose:
        print(explanation)
    return DemoResult(original_path, blurred_path, psf_path, explanation, pixel_pitch, (H, W), seconds)


def _grid_arg(text: str) -> tuple[int, int]:
    parts = text.lower().replace("x", ",").split(",")
    try:
        vals = [int(p) for p in parts if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid must be N or GYxGX, got {text!r}") from None
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"grid must be N or GYxGX with positive ints, got {text!r}")
    return vals[0], vals[1]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="svblur-demo",
        description="Blur a scikit-image picture with a preset lens; write the result and a PSF-field picture.",
    )
    p.add_argument("--preset", default="single_lens_camera", choices=sorted(presets.PRESETS),
                   help="lens preset (default single_lens_camera)")
    p.add_argument("--defocus", type=float, default=None,
                   help="sensor displacement in mm (default: -0.084 for single_lens_camera, its paraxial focus; "
                        "0.2 for ir_telescope, the paper's defocused case)")
    p.add_argument("--out", default="out", help="output folder (default out/)")
    p.add_argument("--image", default="astronaut", choices=PICTURES, help="skimage.data picture")
    p.add_argument("--size", type=int, default=384, help="longer side of the picture in pixels (default 384)")
    p.add_argument("--model", default="gaussian", choices=("gaussian", "skew_normal", "rays"), help="PSF model")
    p.add_argument("--grid", type=_grid_arg, default=None, help="node grid N or GYxGX (default: suggested)")
    p.add_argument("--kernel-size", type=int, default=None, help="kernel size K (default: suggested)")
    p.add_argument("--pixel-pitch", type=float, default=None,
                   help="demo pixel pitch in mm (default: the picture spans the sensor height)")
    p.add_argument("--boundary", default="reflect", choices=BOUNDARIES)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``svblur-demo``."""
    args = build_parser().parse_args(argv)
    try:
        run_demo(args.preset, args.defocus, args.out, image=args.image, size=args.size, model=args.model,
                 grid=args.grid, kernel_size=args.kernel_size, pixel_pitch=args.pixel_pitch,
                 boundary=args.boundary)
    except (ValueError, TypeError) as err:
        print(f"svblur-demo: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
