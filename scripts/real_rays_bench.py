"""The real-ray section of ``scripts/bench_psf_kernel.py`` (RAYS): a real-ray PSF field against operator forwards.

The Cooke triplet (``svblur.presets.cooke_triplet()``, three wavelengths) on a 1024² sensor whose
half-diagonal is the lens's full field: ``PSFField(prescription, model="real_rays")`` with an 8×8
grid and K = 31 (real ray aiming, symmetry on), timed against ``SpatiallyVaryingBlur`` forwards of
the same image with the same kernels, side by side in one run (median of repeats). The kernel
noise is the relative L1 difference (:func:`svblur.psf.real_rays.kernel_noise`) of the field's
node kernels against 80 000 densely traced rays per wavelength splatted the same way, at the
centre node and at the corner node.

    python scripts/real_rays_bench.py           # 1024²
    python scripts/real_rays_bench.py --quick   # 256², fewer repeats
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchtools import env_line, markdown_table, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.field import PSFField  # noqa: E402
from svblur.lenses.raytrace import field_from_angle, trace_rays  # noqa: E402
from svblur.psf.rays import rasterize_spots  # noqa: E402
from svblur.psf.real_rays import kernel_noise  # noqa: E402

__all__ = ["real_rays_section"]


def _dense_kernel(lens: Any, field: Any, i: int, j: int) -> torch.Tensor:
    """The node (i, j) kernel from 400×800 rays per wavelength (paraxial-free reference)."""
    p = field.pixel_pitch
    qx, qy = float(field.node_x[i, j]) / p, float(field.node_y[i, j]) / p
    sx, sy = field.source_points(torch.tensor([qx], dtype=torch.float64), torch.tensor([qy], dtype=torch.float64))
    tr = trace_rays(lens, sx * p, sy * p, plane="sensor", n_radial=200, n_angular=400)
    w = (tr.weight * tr.wavelength_weights[:, None]).reshape(1, -1)
    return rasterize_spots(((tr.x.reshape(1, -1)) - qx * p) / p, ((tr.y.reshape(1, -1)) - qy * p) / p, w,
                           field.kernel_size)[0]


def real_rays_section(small: bool = False, repeats: int = 3) -> str:
    lens: Any = presets.cooke_triplet()
    H = 256 if small else 1024
    full = float(field_from_angle(lens, float(lens.field_angle))[1])
    pitch = full / (math.sqrt(2.0) * (H - 1) / 2)
    builds, fwds = [], []
    x = torch.rand(1, 1, H, H, generator=torch.Generator().manual_seed(0))
    field: Any = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        field = PSFField(lens, (H, H), pitch, grid=8, kernel_size=31, model="real_rays")
        builds.append(time.perf_counter() - t0)
        op = field.operator()
        op(x)  # plan and warm-up
        t0 = time.perf_counter()
        op(x)
        fwds.append(time.perf_counter() - t0)
    assert field is not None
    tb, tf = statistics.median(builds), statistics.median(fwds)
    noise = [float(kernel_noise(field.kernels[i, j].double(), _dense_kernel(lens, field, i, j)))
             for i, j in ((3, 3), (0, 0))]
    rows = [[f"{H}²", "8×8", 31, field.n_kernels_computed, 3, f"{tb:.3f}", f"{tf:.3f}", f"{tb / tf:.1f}",
             f"{100 * noise[0]:.2f} %", f"{100 * noise[1]:.2f} %"]]
    table = markdown_table(["image", "grid", "K", "kernels traced", "wavelengths", "field build (s)",
                            "operator forward (s)", "build / forward", "noise centre", "noise corner"], rows)
    target = "met" if tb <= 2 * tf and max(noise) < 0.01 else "NOT met"
    return "\n".join([
        "### Real-ray PSF field (Cooke triplet, `PSFField(prescription, model=\"real_rays\")`)",
        "",
        f"{env_line()}. Median of {repeats}. Half-diagonal = full field (20°), real ray aiming, symmetry on.",
        "",
        table,
        "",
        f"Target (build ≤ 2 forwards, kernel noise < 1 %): {target}.",
    ])


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256², one repeat")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    text = real_rays_section(args.quick, 1 if args.quick else 3)
    print(text)
    if not args.no_write and not args.quick:
        write_section("bench_psf_kernel_real_rays", text)
    return text


if __name__ == "__main__":
    main()
