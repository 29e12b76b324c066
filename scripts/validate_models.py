"""The paper's evaluation, against exact real rays: how good are the third-order kernels of a real lens?

For each lens (the Table 2 singlet at several defocus values, the Cooke triplet, the double
Gauss) and field angles from 0 to the lens's full field, the kernels of the ``gaussian``,
``skew_normal`` and third-order ``rays`` models of ``prescription.to_lens()`` are compared with
the exact ``real_rays`` kernel of the same prescription (primary wavelength, all kernels centred on
the real chief ray's sensor point, so the third-order models' distortion and coma-shift errors
count too, while the real distortion itself, a pure displacement that a field applies by warp,
does not push the kernels off their support):

* ``corr``: the paper's Eq. 29 correlation coefficient;
* ``Δμ2``: the relative error of the kernel's second moment (trace of its covariance about its own
  centroid), which correlation alone hides;
* time per kernel of each model (ms, batched over the fields).

Writes the table to docs/benchmarks.md (section ``validate_models``) and the plot of correlation
against field angle to docs/figures/validate_models.png.

    python scripts/validate_models.py           # 5 fields per lens
    python scripts/validate_models.py --quick   # 3 fields, fewer defocus values
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchtools import env_line, markdown_table, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.lenses.raytrace import field_from_angle, trace_rays  # noqa: E402
from svblur.psf import psf_kernel  # noqa: E402
from svblur.psf.real_rays import correlation  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FIGURE = ROOT / "docs" / "figures" / "validate_models.png"
CHEAP = ("gaussian", "skew_normal", "rays")


def _second_moment(k: torch.Tensor) -> torch.Tensor:
    K = k.shape[-1]
    c = torch.arange(K, dtype=k.dtype) - K // 2
    m = k.sum((-1, -2))
    px, py = k.sum(-2), k.sum(-1)
    mx, my = (px * c).sum(-1) / m, (py * c).sum(-1) / m
    return (px * c**2).sum(-1) / m - mx**2 + (py * c**2).sum(-1) / m - my**2


def _lenses(quick: bool) -> list[tuple[str, Any]]:
    singlet = presets.table2_singlet()
    dzs = (0.0, 0.02) if quick else (0.0, 0.01, 0.02, 0.04)
    out: list[tuple[str, Any]] = [
        (f"Table 2 singlet, defocus {dz:+.2f} mm", singlet.refocus(dz) if dz else singlet) for dz in dzs
    ]
    out += [("Cooke triplet", presets.cooke_triplet()), ("double Gauss", presets.double_gauss())]
    return out


def _sizing(lens: Any, ys: torch.Tensor) -> tuple[float, int, torch.Tensor]:
    """Pixel pitch (≈ the largest real RMS spot radius / 4, 1–10 µm), K holding every real spot about
    its real chief ray, and the real chief ray's sensor heights (the kernel centres)."""
    with torch.no_grad():
        tr = trace_rays(lens, 0.0, ys, n_radial=8, n_angular=16, wavelengths=[lens.wavelength])
    w = tr.weight[:, 0]
    cy = (w * tr.y[:, 0]).sum(-1)
    cx = (w * tr.x[:, 0]).sum(-1)
    var = (w * ((tr.x[:, 0] - cx[:, None]) ** 2 + (tr.y[:, 0] - cy[:, None]) ** 2)).sum(-1)
    rms = float(torch.sqrt(var).max())
    pitch = min(max(rms / 4, 1e-3), 10e-3)
    off = (cy - tr.chief_y[:, 0]).abs() / pitch
    extent = float((off + 3.5 * torch.sqrt(var) / pitch).max()) + 1
    return pitch, int(min(2 * math.ceil(extent) + 1, 127)), tr.chief_y[:, 0]


def evaluate(quick: bool) -> tuple[list[list[object]], dict[str, dict[str, list[float]]]]:
    fracs = (0.0, 0.5, 1.0) if quick else (0.0, 0.25, 0.5, 0.75, 1.0)
    rows: list[list[object]] = []
    curves: dict[str, dict[str, list[float]]] = {}
    for name, lens in _lenses(quick):
        full = float(lens.field_angle)
        angles = [f * full for f in fracs]
        ys = torch.stack([field_from_angle(lens, a)[1] for a in angles]).reshape(-1)
        pitch, K, chief = _sizing(lens, ys)
        centre = (0.0, chief)
        lens3 = lens.to_lens()
        # K also holds the third-order spot (its centroid offset + 3.5σ), up to 127
        _, inf3 = psf_kernel(lens3, 0.0, ys, pitch, 3, center=centre, return_info=True, dtype=torch.float64)
        assert inf3.mean_px is not None and inf3.cov_px is not None
        ext3 = inf3.mean_px.abs().amax(-1) + 3.5 * torch.sqrt(inf3.cov_px.diagonal(dim1=-2, dim2=-1).amax(-1))
        K = int(min(max(K, 2 * math.ceil(float(ext3.max()) + 1) + 1), 127))
        t0 = time.perf_counter()
        real = psf_kernel(lens, 0.0, ys, pitch, K, model="real_rays", center=centre, wavelength=lens.wavelength,
                          dtype=torch.float64)
        t_real = (time.perf_counter() - t0) / len(angles)
        m_real = _second_moment(real)
        curves[name] = {"angle": angles}
        for model in CHEAP:
            t0 = time.perf_counter()
            k = psf_kernel(lens3, 0.0, ys, pitch, K, model=model, center=centre, wavelength=lens.wavelength,
                           dtype=torch.float64)
            t_m = (time.perf_counter() - t0) / len(angles)
            corr = correlation(k, real)
            dm = (_second_moment(k) - m_real) / m_real
            curves[name][model] = corr.tolist()
            for a, c, d in zip(angles, corr.tolist(), dm.tolist(), strict=True):
                rows.append([name, f"{a:.1f}", model, f"{c:.3f}", f"{100 * d:+.0f} %", f"{1e3 * t_m:.2f}",
                             f"{1e3 * t_real:.1f}", f"{1e3 * pitch:.2f}", K])
    return rows, curves


def plot(curves: dict[str, dict[str, list[float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), sharey=True)
    for ax, (name, c) in zip(axes, curves.items(), strict=True):
        for model in CHEAP:
            ax.plot(c["angle"], c[model], marker="o", label=model)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("field angle (deg)")
        ax.axhline(0.9, color="grey", lw=0.5, ls="--")
    axes[0].set_ylabel("Eq. 29 correlation vs real rays")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=110)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 fields, 2 defocus values")
    ap.add_argument("--no-write", action="store_true", help="print only (no docs/benchmarks.md, no figure)")
    args = ap.parse_args(argv)
    rows, curves = evaluate(args.quick)
    headers = ["lens", "field (deg)", "model", "corr (Eq. 29)", "Δμ2", "ms/kernel", "real ms/kernel",
               "pitch (µm)", "K"]
    table = markdown_table(headers, rows)
    worst: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for r in rows:
        worst.setdefault((str(r[0]), str(r[2])), []).append((float(str(r[3])), abs(float(str(r[4]).split()[0]))))
    verdict = []
    for (lens, model), v in worst.items():
        c_min, c_max, d_max = min(c for c, _ in v), max(c for c, _ in v), max(d for _, d in v)
        ok = c_min >= 0.9 and d_max <= 20
        verdict.append(f"- {lens} / {model}: correlation {c_min:.3f}–{c_max:.3f}, second moment off by up to "
                       f"{d_max:.0f} % — " + ("third order is enough" if ok else
                                               "third order is NOT enough (use real_rays)"))
    text = "\n".join([
        "## Third-order kernels against exact real rays (`scripts/validate_models.py`)",
        "",
        "Kernels of `prescription.to_lens()` (the paper's model) against `model=\"real_rays\"` of the same "
        "prescription, primary wavelength, all centred on the real chief ray (the cheap models' centroid errors "
        "count). "
        "`Δμ2`: relative error of the kernel's second moment. " + ("(`--quick`)" if args.quick else ""),
        "",
        table,
        "",
        *verdict,
        "",
        f"Figure: `docs/figures/validate_models.png`. {env_line()}",
    ])
    print(text)
    if not args.no_write:
        write_section("validate_models", text)
        plot(curves)
    return text


if __name__ == "__main__":
    main()
