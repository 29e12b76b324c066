"""Benchmark psf_kernel: the PSFField hot path (a 32×256 node grid of 31×31 kernels).

For each preset case it times, interleaved in one run (median of repeats):

* ``adaptive``  — the default: per-kernel sub-pixel factor and windows (what svblur does);
* ``s=8 full``  — the simple way to be right for sub-pixel PSFs: 8×8 supersampling of the
  whole support for every kernel (same renderer, no adaptive factor, no windows; Gaussian);
* ``point``     — point sampling at pixel centres (s = 1, no box correction): fast but wrong
  when the PSF is narrower than a pixel.

Accuracy column: max |kernel − reference| over all kernels (kernels sum to 1), the reference
being ``s=8 full`` rendered in float64. The skew-normal rows time the default path only.

    python scripts/bench_psf_kernel.py            # full size
    python scripts/bench_psf_kernel.py --small    # quick check (4×32 grid)
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchtools import env_line, markdown_table, sync, write_section  # noqa: E402

from svblur import presets  # noqa: E402
from svblur.psf import psf_kernel  # noqa: E402
from svblur.psf._pixel import _inv2, _render  # noqa: E402


def _point_sampled(lens, x, y, p, size, wavelength):
    """Baseline: Gaussian density at pixel centres only (no pixel integration)."""
    _, info = psf_kernel(lens, x, y, p, 3, plane="sensor", wavelength=wavelength, return_info=True, dtype=torch.float64)
    mean, cov = info.mean_px.to(x.dtype), info.cov_px.to(x.dtype)
    half = size // 2
    c = torch.arange(size, dtype=x.dtype) - half
    dx = c.view(1, 1, 1, size) - mean[..., 0, None, None]
    dy = c.view(1, 1, size, 1) - mean[..., 1, None, None]
    a, b, d = cov[..., 0, 0, None, None], cov[..., 0, 1, None, None], cov[..., 1, 1, None, None]
    det = a * d - b * b
    q = (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    k = torch.exp(-0.5 * (q - q.amin(dim=(-2, -1), keepdim=True)))
    return k / k.sum(dim=(-2, -1), keepdim=True)


def _full_s8(lens, x, y, p, size, wavelength, dtype):
    """Baseline: every kernel 8×8-supersampled over the whole support (Gaussian)."""
    _, info = psf_kernel(lens, x, y, p, 3, plane="sensor", wavelength=wavelength, return_info=True, dtype=torch.float64)
    mean = info.mean_px.reshape(-1, 2).to(dtype)
    cov = info.cov_px.reshape(-1, 2, 2).to(dtype)
    box = 1.0 / (12 * 64)
    ia, ib, ic = _inv2(cov[:, 0, 0] + box, cov[:, 0, 1], cov[:, 1, 1] + box)
    return _render(mean, ia, ib, ic, None, size, 8).reshape(info.mean_px.shape[:-1] + (size, size))


def interleaved(fns: dict, repeats: int) -> dict:
    times = {k: [] for k in fns}
    for f in fns.values():
        f()
    for _ in range(repeats):
        for k, f in fns.items():
            sync()
            t0 = time.perf_counter()
            f()
            sync()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="4×32 grid instead of 32×256")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    gy, gx = (4, 32) if args.small else (32, 256)
    K = 31
    cases = [("ir_telescope", 0.0, "in focus (σ 0.1-0.35 px)"), ("ir_telescope", 0.2, "defocused (σ 3.2-3.5 px)"),
             ("single_lens_camera", -0.084, "camera (σ 3-14 px, 31 px support)")]
    rows = []
    for name, dz, label in cases:
        lens, s = presets.PRESETS[name](defocus=dz), presets.SENSORS[name]
        H, W = s.image_size
        ys = ((torch.arange(gy) + 0.5) * H / gy - 0.5 - (H - 1) / 2) * s.pixel_pitch
        xs = ((torch.arange(gx) + 0.5) * W / gx - 0.5 - (W - 1) / 2) * s.pixel_pitch
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        xx, yy = xx.float(), yy.float()
        kw = dict(plane="sensor", wavelength=s.wavelength)
        ref = _full_s8(lens, xx, yy, s.pixel_pitch, K, s.wavelength, torch.float64)
        fns = {
            "adaptive": lambda: psf_kernel(lens, xx, yy, s.pixel_pitch, K, **kw),
            "s=8 full": lambda: _full_s8(lens, xx, yy, s.pixel_pitch, K, s.wavelength, torch.float32),
            "point": lambda: _point_sampled(lens, xx, yy, s.pixel_pitch, K, s.wavelength),
            "skew_normal": lambda: psf_kernel(lens, xx, yy, s.pixel_pitch, K, model="skew_normal", **kw),
        }
        t = interleaved(fns, args.repeats)
        err = {k: float((fns[k]().double() - ref).abs().max()) for k in ("adaptive", "s=8 full", "point")}
        rows.append([f"{name} {label}", t["adaptive"], t["s=8 full"], t["s=8 full"] / t["adaptive"], t["point"],
                     err["adaptive"], err["s=8 full"], err["point"], t["skew_normal"]])
    table = markdown_table(
        ["case", "gaussian adaptive (s)", "s=8 full (s)", "speed-up", "point-sampled (s)", "max err adaptive",
         "max err s=8 full (f32)", "max err point", "skew_normal adaptive (s)"],
        rows,
    )
    text = (
        f"### psf_kernel hot path: {gy}×{gx} kernels of {K}×{K}, float32\n\n"
        f"{env_line()}. Interleaved, median of {args.repeats}. Errors: max |k − k_ref| of unit-sum kernels,"
        " reference = 8×8 supersampled float64.\n\n" + table
    )
    print(text)
    if not args.no_write and not args.small:
        write_section("bench_psf_kernel", text)
    return text


if __name__ == "__main__":
    main()
