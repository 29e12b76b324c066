"""Calibration demo: photograph a star grid through a lens, fit the lens, deblur with the fit.

1. The true lens is the paper's Table-2 singlet (``svblur.presets.single_lens_camera``), PSFs
   from traced rays (``model="rays"``). A 6×6 star grid on a 320² sensor (2×2-binned pixels,
   2.8 µm) is imaged with photon noise, read noise and a background.
2. ``svblur.fit_lens`` fits B..F from that photograph (positions = the grid's layout), timed on
   one core; the kernels are then compared at held-out points between the grid's spots.
3. A photo (skimage's camera) blurred by the true lens, with noise, is deconvolved with the
   fitted lens, with the true lens, and with the best shift-invariant restorer (the true centre
   PSF). PSNR table; target: the fitted lens within 0.3 dB of the true lens.
4. ``docs/figures/calibration_spots.png``: measured against predicted spots across the field.

Usage: ``python scripts/calibrate_demo.py [--quick]`` (``--quick``: one regularisation weight
and fewer iterations in step 3; the fit of step 2 is the same 6×6 / 320² fit).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import matplotlib
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchtools as bt  # noqa: E402
import svblur  # noqa: E402
from svblur.calibration.synthetic import add_sensor_noise, render_point_sources  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIG = ROOT / "docs" / "figures" / "calibration_spots.png"
PITCH = 2.8e-3
SIZE = 320


def _geometry(lens: svblur.Lens, pitch: float) -> dict[str, float]:
    """The known camera geometry fit_lens takes (what a user reads off the lens and sensor)."""
    return dict(
        pixel_pitch=pitch,
        aperture_radius=float(lens.aperture_radius),
        pupil_magnification=float(lens.pupil_magnification),
        z1=float(lens.z1),
        z2=float(lens.z2),
    )


def star_grid(n: int = 6, lo: float = 32.0, size: int = SIZE, offset: float = 0.0) -> torch.Tensor:
    step = (size - 1 - 2 * lo) / (n - 1)
    r = lo + offset * step + step * torch.arange(n if offset == 0 else n - 1, dtype=torch.float64)
    R, C = torch.meshgrid(r, r, indexing="ij")
    return torch.stack((R.reshape(-1), C.reshape(-1)), -1)


def psnr(x: torch.Tensor, ref: torch.Tensor, margin: int) -> float:
    sl = (slice(margin, -margin), slice(margin, -margin))
    mse = float(((x[sl] - ref[sl]) ** 2).mean())
    return 10 * torch.log10(torch.tensor(1.0 / mse)).item()


def photo() -> torch.Tensor:
    from skimage import data, transform

    img = data.camera().astype("float64") / 255.0
    img = transform.resize(img, (SIZE, SIZE), anti_aliasing=True)
    return torch.from_numpy(img) ** 2.2  # undo the display gamma: a linear scene


def restore(y: torch.Tensor, op, weights, n_iter: int) -> list[tuple[torch.Tensor, float]]:
    """TV deconvolutions of ``y`` for each weight: (image, weight) pairs."""
    out = []
    for w in weights:
        res = svblur.deconvolve(y[None, None], op, method="total_variation", weight=w, n_iter=n_iter)
        out.append((res.image[0, 0], w))
    return out


def figure(fit, path: Path) -> None:
    spots = sorted(fit.spots, key=lambda s: (round(s.row / 10), s.col))  # the grid's layout, row by row
    n = len(spots)
    cols = 6
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, 2 * cols, figsize=(2 * cols * 1.1, rows * 1.2))
    for ax in axes.reshape(-1):
        ax.axis("off")
    for i, s in enumerate(spots):
        r, c = divmod(i, cols)
        vmax = float(s.measured_kernel.max())
        axes[r, 2 * c].imshow(s.measured_kernel.numpy(), cmap="magma", vmin=0, vmax=vmax)
        axes[r, 2 * c + 1].imshow(s.predicted_kernel.numpy(), cmap="magma", vmin=0, vmax=vmax)
        axes[r, 2 * c].set_title(f"({s.row:.0f},{s.col:.0f})", fontsize=5)
        axes[r, 2 * c + 1].set_title(f"r={s.correlation:.3f}", fontsize=5)
    fig.suptitle(
        "calibration: measured (left) vs fitted-lens prediction (right) per spot, across the field", fontsize=8
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def results_weight(rows: list, name: str) -> float:
    """The best TV weight found for ``name`` in the PSNR table."""
    return next(float(r[2]) for r in rows if r[0] == name)


def real_lens_case(x: torch.Tensor, gen: torch.Generator, *, n_iter: int, weight: float, quick: bool) -> str:
    """A real lens: real-ray PSFs of the prescription that reproduces Table 2 (``presets.table2_singlet``).

    The Seidel model cannot reproduce them exactly; the fit finds the effective Seidel lens.
    Compared at held-out points with the third-order coefficients of the prescription itself
    (``Prescription.to_lens()``), and, unless ``quick``, by deblurring.
    """
    pitch = 3.5e-3
    pr = svblur.presets.table2_singlet()
    seidel = pr.to_lens()
    grid = star_grid(5)
    img = render_point_sources(pr, (SIZE, SIZE), pitch, grid, model="real_rays", kernel_size=61)
    img = add_sensor_noise(0.8 * img / img.max() + 0.01, photons_per_unit=2000.0, read_noise=2e-3, generator=gen)
    geo = _geometry(seidel, pitch)
    t0 = time.perf_counter()
    fit = svblur.fit_lens(img, positions=grid, model="rays", **geo)
    t_fit = time.perf_counter() - t0
    held = star_grid(5, offset=0.5)
    ux, uy = (held[:, 1] - (SIZE - 1) / 2) * pitch, (held[:, 0] - (SIZE - 1) / 2) * pitch
    kt = svblur.psf_kernel(pr, ux, uy, pitch, 51, model="real_rays", plane="sensor", dtype=torch.float64)
    kf = fit.predict_kernels(held[:, 0], held[:, 1], 51)
    ks = svblur.psf_kernel(seidel, ux, uy, pitch, 51, model="rays", plane="sensor", dtype=torch.float64)

    def err(k: torch.Tensor) -> torch.Tensor:
        return (k - kt).norm(dim=(-1, -2)) / kt.norm(dim=(-1, -2))

    rows = [
        ["fitted Seidel lens (fit_lens)", float(err(kf).median()), float(err(kf).max())],
        ["the prescription's own Seidel coefficients", float(err(ks).median()), float(err(ks).max())],
    ]
    print(f"real lens: fit {t_fit:.1f} s, {len(fit.spots)} spots")
    held_table = bt.markdown_table(["PSF model at held-out points", "rel. L2 error median", "max"], rows)
    print(held_table)
    md = (
        f"Real lens (`presets.table2_singlet()`, a plano-convex N-BK7 singlet behind a stop that reproduces "
        f'Table 2; real-ray PSFs, `model="real_rays"`): 5×5 star grid, {SIZE}² px of {pitch * 1e3:.1f} µm, '
        f"same noise; the Seidel fit took {t_fit:.1f} s ({len(fit.spots)} spots, kernel-space χ²/dof "
        f"{fit.reduced_chi2:.3f}, spot correlation min {float(fit.correlations.min()):.4f}).\n\n{held_table}\n"
    )
    if quick:
        return md
    kw = dict(distortion="kernel", dtype=torch.float64)
    f_true = svblur.PSFField(pr, (SIZE, SIZE), pitch, model="real_rays", **kw)
    ops = {
        "fitted Seidel lens": svblur.PSFField(
            fit.lens, (SIZE, SIZE), pitch, model="rays", grid=f_true.grid, kernel_size=f_true.kernel_size, **kw
        ).operator(boundary="reflect"),
        "prescription's Seidel coefficients": svblur.PSFField(
            seidel, (SIZE, SIZE), pitch, model="rays", grid=f_true.grid, kernel_size=f_true.kernel_size, **kw
        ).operator(boundary="reflect"),
        "true (real-ray) PSF field": f_true.operator(boundary="reflect"),
    }
    y = ops["true (real-ray) PSF field"](x[None, None])[0, 0] + 0.005 * torch.randn(
        x.shape, generator=gen, dtype=torch.float64
    )
    margin = f_true.kernel_size // 2
    prow = [["blurred input", psnr(y.clamp(0, 1), x, margin)]]
    for name, op in ops.items():
        img_r = restore(y, op, [weight], n_iter)[0][0]
        prow.append([name, psnr(img_r.clamp(0, 1), x, margin)])
    ptable = bt.markdown_table([f"restorer (TV, weight {weight:.3g}, {n_iter} iterations)", "PSNR dB"], prow)
    print(ptable)
    return md + f"\nDeblurring with each (the photo blurred by the real-ray field, noise σ = 0.005):\n\n{ptable}\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one TV weight, fewer iterations (the fit is the same)")
    ap.add_argument("--no-write", action="store_true", help="do not write docs/benchmarks.md and the figure")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)

    true = svblur.presets.single_lens_camera(defocus=-0.06)
    geo = _geometry(true, PITCH)

    # 1. the star-grid photograph
    grid = star_grid()
    stars = render_point_sources(true, (SIZE, SIZE), PITCH, grid, flux=1.0, model="rays", kernel_size=45)
    stars = 0.8 * stars / stars.max() + 0.01
    shot = add_sensor_noise(stars, photons_per_unit=2000.0, read_noise=2e-3, generator=gen)

    # 2. the fit (one core), and held-out kernels
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    fit = svblur.fit_lens(shot, positions=grid, model="rays", **geo)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    svblur.fit_lens(shot, positions=grid, model="gaussian", **geo)  # the same photograph, the cheapest model
    t_gauss = time.perf_counter() - t0
    print(fit.explain())
    held = star_grid(offset=0.5)
    kf = fit.predict_kernels(held[:, 0], held[:, 1], 41)
    ux, uy = (held[:, 1] - (SIZE - 1) / 2) * PITCH, (held[:, 0] - (SIZE - 1) / 2) * PITCH
    kt = svblur.psf_kernel(true, ux, uy, PITCH, 41, model="rays", plane="sensor", dtype=torch.float64)
    held_err = (kf - kt).norm(dim=(-1, -2)) / kt.norm(dim=(-1, -2))
    print(
        f"fit: {t_fit:.1f} s on 1 thread (gaussian model {t_gauss:.1f} s, load average {load:.1f}); "
        f"held-out kernel error median {float(held_err.median()):.4f}, "
        f"max {float(held_err.max()):.4f}"
    )

    # 3. deblurring with the fitted lens, the true lens and the best centre PSF
    x = photo()
    field_kw = dict(model="rays", distortion="kernel", dtype=torch.float64)
    f_true = svblur.PSFField(true, (SIZE, SIZE), PITCH, **field_kw)
    f_fit = svblur.PSFField(fit.lens, (SIZE, SIZE), PITCH, grid=f_true.grid, kernel_size=f_true.kernel_size, **field_kw)
    centre = f_true.kernels[f_true.grid[0] // 2, f_true.grid[1] // 2]
    op_true = f_true.operator(boundary="reflect")
    op_fit = f_fit.operator(boundary="reflect")
    op_centre = svblur.SpatiallyVaryingBlur(
        centre[None, None].expand(1, 1, *centre.shape).contiguous(), boundary="reflect"
    )
    sigma = 0.005
    y = op_true(x[None, None])[0, 0] + sigma * torch.randn(x.shape, generator=gen, dtype=torch.float64)
    weights = [2.5e-4] if args.quick else [6e-5, 1.25e-4, 2.5e-4, 5e-4]
    n_iter = 10 if args.quick else 50
    margin = f_true.kernel_size // 2
    rows = []
    results = {}
    for name, op in (("fitted lens", op_fit), ("true lens", op_true), ("true centre PSF (shift-invariant)", op_centre)):
        t0 = time.perf_counter()
        best = max(((psnr(img.clamp(0, 1), x, margin), w) for img, w in restore(y, op, weights, n_iter)))
        results[name] = best[0]
        rows.append([name, best[0], best[1], time.perf_counter() - t0])
    rows.insert(0, ["blurred input", psnr(y.clamp(0, 1), x, margin), "-", 0.0])
    gap = results["true lens"] - results["fitted lens"]
    table = bt.markdown_table(["restorer (TV)", "PSNR dB", "best weight", "s"], rows)
    print(table)
    print(f"fitted lens vs true lens: {gap:+.3f} dB (target <= 0.3 dB)")
    errs = {n: fit.values[n] / float(getattr(true, n)) - 1 for n in fit.fitted}
    fit_rows = [
        [n, fit.values[n], float(getattr(true, n)), errs[n], fit.uncertainties[n] / abs(float(getattr(true, n)))]
        for n in fit.fitted
    ]
    fit_table = bt.markdown_table(["field", "fitted", "true", "rel. error", "rel. std error"], fit_rows)
    print(fit_table)
    real_md = real_lens_case(x, gen, n_iter=n_iter, weight=results_weight(rows, "fitted lens"), quick=args.quick)
    if not args.no_write:
        figure(fit, FIG)
        md = (
            f"### Calibration (`scripts/calibrate_demo.py{' --quick' if args.quick else ''}`)\n\n"
            f"{bt.env_line()}. True lens: Table-2 singlet, defocus −0.06 mm, traced-ray PSFs; 6×6 star grid on "
            f"{SIZE}² px of {PITCH * 1e3:.1f} µm, 2000 photons per unit signal, read noise 2e-3, background 0.01. "
            f'`fit_lens(model="rays", positions=grid)`: **{t_fit:.1f} s on one thread** '
            f"({len(fit.spots)} spots, {len(fit.rejected)} rejected, "
            f"{int(fit.timings.get('lbfgs_evaluations', 0))} LBFGS evaluations; the same fit with the Gaussian "
            f"model: {t_gauss:.1f} s; load average {load:.1f} at the start — the machine is shared, so quiet-machine "
            "timings are lower); held-out kernels (between the grid's "
            f"spots) relative L2 error median {float(held_err.median()):.4f}, max {float(held_err.max()):.4f}.\n\n"
            f"{fit_table}\n\nDeblurring a photo blurred by the true lens (noise σ = {sigma}), total variation, "
            f"weight chosen per restorer from {weights} (oracle), {n_iter} iterations, PSNR on the interior:\n\n"
            f"{table}\n\nFitted lens vs true lens: {gap:+.3f} dB (target ≤ 0.3 dB). "
            "Figure: `docs/figures/calibration_spots.png`.\n\n" + real_md
        )
        bt.write_section("calibration", md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
