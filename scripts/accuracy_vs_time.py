"""What accuracy costs: svblur's field/operator settings against the per-pixel lens model.

For each preset scene the reference is the model itself, pixel by pixel, with no grid and no
kernel window: every source pixel of the image traces its own rays through the lens and
splats them where they land (``svblur.field.traced_blur``: the ``rays`` model, the most
faithful one). Per-model per-pixel references (``svblur.field.per_pixel_blur``: every source
pixel with its own Gaussian / skew-normal kernel) separate the error of the PSF *model* from
the error of the *field* (grid, kernel size, window, dtype).

svblur settings vary one at a time around the suggested ones (``suggest_field_settings``):
grid density, kernel size, window (bilinear = the exact model of the operator, cosine tapers,
none = piecewise constant), PSF model (gaussian / skew_normal / rays), dtype, and where the
distortion goes (warp / kernel). For each: the field build time, the forward time (median of
repeats), the peak memory above the input (RSS sampled every 0.5 ms, glibc mmap threshold
pinned so freed buffers return to the OS) and the relative L2 error against both references.

Writes the table to docs/benchmarks.md (section "accuracy"), the plot of error against time
with each scene's Pareto front to docs/figures/accuracy_vs_time.png, and prints the
recommended settings.

    python scripts/accuracy_vs_time.py            # full run (~5-8 min on 2 cores)
    python scripts/accuracy_vs_time.py --quick    # small sizes, a smoke run (~1 min)
"""
from __future__ import annotations

import argparse
import os
import textwrap
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

# Pin glibc's mmap threshold before torch allocates anything, so large freed buffers go back to
# the OS and the RSS sampler sees each setting's own peak (a re-exec is the only portable way).
if os.environ.get("MALLOC_MMAP_THRESHOLD_") is None and __name__ == "__main__":
    os.environ["MALLOC_MMAP_THRESHOLD_"] = "131072"
    os.execv(sys.executable, [sys.executable] + sys.argv)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _benchtools import ROOT, env_line, markdown_table, timeit, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.field import PSFField, per_pixel_blur, suggest_field_settings, traced_blur  # noqa: E402

FIGURE = ROOT / "docs" / "figures" / "accuracy_vs_time.png"


# ---------------------------------------------------------------------------------------------
@dataclass
class Scene:
    name: str
    preset: str
    defocus: float
    pixel_pitch: float
    size: int
    axis: tuple[float, float]
    note: str


def scenes(size: int) -> list[Scene]:
    """Two crop-sized sensor regions that reach from near the axis to the field corner."""
    cam = presets.SENSORS["single_lens_camera"]
    tel = presets.SENSORS["ir_telescope"]
    # camera: the 480x640 sensor binned 2x (2.8 µm pixels, 240x320); the crop's top-left corner
    # sits just off the axis and its bottom-right corner is the sensor's corner.
    ch, cw = cam.image_size[0] // 2, cam.image_size[1] // 2
    cam_axis = ((ch - 1) / 2 - (ch - size), (cw - 1) / 2 - (cw - size))
    th, tw = tel.image_size
    tel_axis = ((th - 1) / 2 - (th - size), (tw - 1) / 2 - (tw - size))
    return [
        Scene("camera", "single_lens_camera", -0.084, 2 * cam.pixel_pitch, size, cam_axis,
              f"single_lens_camera(defocus=-0.084) (paraxial focus), 2x-binned 2.8 µm pixels, the {size}² "
              "corner region of the 240x320 sensor"),
        Scene("telescope", "ir_telescope", 0.2, tel.pixel_pitch, size, tel_axis,
              f"ir_telescope(defocus=0.2) (the paper's defocused case), 15 µm pixels, the {size}² corner "
              "region of the 512x640 sensor"),
    ]


def test_image(size: int) -> torch.Tensor:
    """skimage's camera picture, area-downsampled to size² (float64 [1, 1, H, W] in [0, 1])."""
    import skimage.data
    from skimage.transform import resize

    img = skimage.data.camera().astype(np.float64) / 255.0
    img = resize(img, (size, size), anti_aliasing=True, order=1)
    return torch.from_numpy(img)[None, None]


# ---------------------------------------------------------------------------------------------
def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_memory(fn) -> tuple[object, float]:
    """Run ``fn``; return its result and the peak RSS above the starting RSS (MiB)."""
    base = _rss()
    peak = [base]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _rss())
            time.sleep(0.0005)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        out = fn()
    finally:
        stop.set()
        th.join()
    peak[0] = max(peak[0], _rss())
    return out, (peak[0] - base) / 2**20


def rel_err(a: torch.Tensor, b: torch.Tensor, margin: int = 0) -> float:
    """Relative L2 error of ``a`` against ``b``, over the pixels at least ``margin`` from the edges."""
    if margin:
        a, b = a[..., margin:-margin, margin:-margin], b[..., margin:-margin, margin:-margin]
    return float((a.double() - b.double()).norm() / b.double().norm())


# ---------------------------------------------------------------------------------------------
def settings_for(scene: Scene, g0: tuple[int, int], k0: int, quick: bool) -> list[dict]:
    """One-at-a-time variations around the suggested grid g0 and kernel size k0."""
    odd = lambda v: max(3, int(v) // 2 * 2 + 1)  # noqa: E731
    base = dict(model="gaussian", grid=g0, K=k0, window="bilinear", dtype="float32", distortion="warp")
    grids = sorted({1, 2, 4, 8, g0[0], min(32, 2 * g0[0])} if not quick else {1, 4, g0[0]})
    out = [dict(base, grid=(g, g)) for g in grids]
    out += [dict(base, K=odd(k0 * f)) for f in ((0.5, 0.75) if not quick else (0.5,))]
    out += [dict(base, window=w) for w in ("cosine", "none")]
    out += [dict(base, dtype="float64"), dict(base, distortion="kernel")]
    for model in ("skew_normal", "rays"):
        mg = sorted({4, g0[0]} if not quick else {g0[0]})
        out += [dict(base, model=model, grid=(g, g)) for g in mg]
    # the traced model with a coarse pupil quadrature (psf_kernel's default follows the spot size)
    out += [dict(base, model="rays", grid=g0, rays=(8, 32))]
    # de-duplicate (g0 may equal a sweep value)
    seen, uniq = set(), []
    for s in out:
        key = tuple(sorted((k, str(v)) for k, v in s.items()))
        if key not in seen:
            seen.add(key)
            uniq.append(s)
    return uniq


def run_scene(scene: Scene, quick: bool, repeats: int) -> tuple[list[dict], dict]:
    lens = presets.PRESETS[scene.preset](defocus=scene.defocus)
    H = W = scene.size
    margin = max(2, scene.size // 8)
    x64 = test_image(scene.size)
    sug = suggest_field_settings(lens, (H, W), scene.pixel_pitch, axis=scene.axis)
    sug_rays = suggest_field_settings(lens, (H, W), scene.pixel_pitch, axis=scene.axis, model="rays")
    k_ref = max(sug.kernel_size, sug_rays.kernel_size) + 10  # references: wider than any setting
    info = {"scene": scene, "suggested": sug, "margin": margin}
    print(f"\n== {scene.name}: {scene.note}")
    print(f"   suggested: {sug.reason}")

    nr, na = (8, 32) if quick else (16, 64)
    t0 = time.perf_counter()
    truth = traced_blur(lens, x64, scene.pixel_pitch, axis=scene.axis, n_radial=nr, n_angular=na)
    info["t_truth"] = time.perf_counter() - t0
    # the reference's own error: against a 2x denser quadrature on the same image
    dense = traced_blur(lens, x64, scene.pixel_pitch, axis=scene.axis, n_radial=2 * nr, n_angular=2 * na)
    info["truth_floor"] = rel_err(truth, dense, margin)
    truth = dense
    refs = {"rays": truth}
    for model in ("gaussian", "skew_normal"):
        t0 = time.perf_counter()
        refs[model] = per_pixel_blur(lens, x64, scene.pixel_pitch, k_ref, model=model, axis=scene.axis)
        info[f"t_{model}"] = time.perf_counter() - t0
    print(f"   references: rays traced per pixel ({2 * nr}x{2 * na} rays, own error {info['truth_floor']:.2e} vs "
          f"{nr}x{na}), per-pixel gaussian/skew_normal kernels K={k_ref}; "
          f"model error gaussian {rel_err(refs['gaussian'], truth, margin):.3g}, skew_normal "
          f"{rel_err(refs['skew_normal'], truth, margin):.3g} (interior, {margin} px margin)")
    info["model_err"] = {m: rel_err(refs[m], truth, margin) for m in ("gaussian", "skew_normal")}

    rows = []
    for st in settings_for(scene, sug.grid, sug.kernel_size, quick):
        dtype = getattr(torch, st["dtype"])
        x = x64.to(dtype)

        quad = dict(n_radial=st["rays"][0], n_angular=st["rays"][1]) if "rays" in st else {}

        def build(st=st, dtype=dtype, quad=quad):
            return PSFField(lens, (H, W), scene.pixel_pitch, grid=st["grid"], kernel_size=st["K"],
                            model=st["model"], axis=scene.axis, distortion=st["distortion"], dtype=dtype, **quad)

        t0 = time.perf_counter()
        field = build()
        t_build = time.perf_counter() - t0
        if st["model"] == "gaussian" and not quick:  # cheap builds: take a median
            t_build = timeit(build, repeats=3, warmup=0)[0]
        op = field.operator(boundary="zero", window=st["window"])

        def fwd(field=field, op=op, x=x):
            with torch.no_grad():
                return op(field.warp(x))

        y, mem = peak_memory(fwd)
        t_fwd = timeit(fwd, repeats=repeats, warmup=1)[0]
        row = dict(st, t_build=t_build * 1e3, t_fwd=t_fwd * 1e3, t_total=(t_build + t_fwd) * 1e3, mem=mem,
                   err=rel_err(y, truth, margin), err_model=rel_err(y, refs[st["model"]], margin),
                   err_full=rel_err(y, truth),
                   path=op.last_plan.method if getattr(op, "last_plan", None) is not None else "?",
                   sym=field.symmetry_used, n_kern=field.n_kernels_computed)
        rows.append(row)
        print(f"   {label(st):<16} grid {st['grid'][0]:>2}x{st['grid'][1]:<2} K {st['K']:>3} {st['window']:<8} "
              f"{st['dtype']:<7} {st['distortion']:<6}  build {row['t_build']:8.1f} ms  fwd {row['t_fwd']:7.1f} ms  "
              f"mem {mem:6.1f} MiB  err {row['err']:.3e}  (vs same-model per-pixel {row['err_model']:.3e}, "
              f"full crop {row['err_full']:.3e})")
    return rows, info


def pareto(rows: list[dict], tkey: str = "t_total", ekey: str = "err") -> list[dict]:
    """Rows not dominated in (time, error): sorted by time, each strictly more accurate."""
    front, best = [], float("inf")
    for r in sorted(rows, key=lambda r: (r[tkey], r[ekey])):
        if r[ekey] < best:
            front.append(r)
            best = r[ekey]
    return front


def recommend(rows: list[dict]) -> tuple[dict, dict, dict]:
    """Accurate: the cheapest setting within 10 % of the best error; fast: within 2x of it;
    gaussian: the cheapest Gaussian-model setting within 10 % of the best Gaussian error (the
    model to rebuild per sample, e.g. in augmentation)."""
    best = min(r["err"] for r in rows)
    front = pareto(rows)
    acc = next(r for r in front if r["err"] <= 1.1 * best)
    fast = next(r for r in front if r["err"] <= 2.0 * best)
    gauss = [r for r in rows if r["model"] == "gaussian"]
    gbest = min(r["err"] for r in gauss)
    cheap = min((r for r in gauss if r["err"] <= 1.1 * gbest), key=lambda r: r["t_total"])
    return acc, fast, cheap


def label(r: dict) -> str:
    return r["model"] + (f" {r['rays'][0]}x{r['rays'][1]}" if "rays" in r else "")


def describe(r: dict) -> str:
    quad = f", n_radial={r['rays'][0]}, n_angular={r['rays'][1]}" if "rays" in r else ""
    return (f"model={r['model']!r}{quad}, grid={r['grid']}, kernel_size={r['K']}, window={r['window']!r}, "
            f"dtype={r['dtype']}, distortion={r['distortion']!r}")


def plot(results: list[tuple[list[dict], dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"gaussian": "o", "skew_normal": "s", "rays": "^"}
    colors = {"bilinear": "tab:blue", "cosine": "tab:orange", "none": "tab:red"}
    fig, axes = plt.subplots(1, len(results), figsize=(6.2 * len(results), 4.6), squeeze=False)
    for ax, (rows, info) in zip(axes[0], results):
        for r in rows:
            face = colors[r["window"]] if r["dtype"] == "float32" else "none"
            ax.scatter(r["t_total"], r["err"], marker=markers[r["model"]], s=42,
                       facecolors=face, edgecolors=colors[r["window"]], zorder=3)
            ax.annotate(f"{r['grid'][0]}/{r['K']}", (r["t_total"], r["err"]), fontsize=6,
                        xytext=(3, 2), textcoords="offset points")
        front = pareto(rows)
        ax.plot([r["t_total"] for r in front], [r["err"] for r in front], "k--", lw=1, zorder=2,
                label="Pareto front")
        for m, v in info["model_err"].items():
            ax.axhline(v, color="gray", lw=0.8, ls=":")
            ax.text(max(r["t_total"] for r in rows), v, f"{m} model error ",
                    fontsize=6, va="bottom" if m == "gaussian" else "top", ha="right", color="gray")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time: field build + one forward (ms)")
        ax.set_ylabel("relative L2 error vs per-pixel ray-traced reference")
        ax.set_title(textwrap.fill(info["scene"].note, 70), fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    handles = [plt.Line2D([], [], marker=mk, ls="", color="k", label=m, markerfacecolor="none")
               for m, mk in markers.items()]
    handles += [plt.Line2D([], [], marker="o", ls="", color=c, label=f"window {w}") for w, c in colors.items()]
    handles += [plt.Line2D([], [], marker="o", ls="", color="k", markerfacecolor="none", label="float64 (hollow)"),
                plt.Line2D([], [], ls="--", color="k", label="Pareto front")]
    axes[0][-1].legend(handles=handles, fontsize=7, loc="upper right")
    fig.suptitle("svblur: accuracy against time (labels: grid/K)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run); writes nothing unless --write")
    ap.add_argument("--size", type=int, default=None, help="crop side in pixels (default 128, quick 48)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true", help="write docs even with --quick")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    size = args.size or (48 if args.quick else 128)
    write = (not args.quick or args.write) and not args.no_write
    t_start = time.perf_counter()
    results = [run_scene(sc, args.quick, args.repeats) for sc in scenes(size)]

    headers = ["scene", "model", "grid", "K", "window", "dtype", "distortion", "build ms", "forward ms",
               "total ms", "peak MiB", "error vs rays ref", "vs same-model per-pixel", "full-crop error", "Pareto"]
    table_rows, rec_lines = [], []
    for rows, info in results:
        front = {id(r) for r in pareto(rows)}
        for r in rows:
            table_rows.append([info["scene"].name, label(r), f"{r['grid'][0]}x{r['grid'][1]}", r["K"], r["window"],
                               r["dtype"], r["distortion"], r["t_build"], r["t_fwd"], r["t_total"], r["mem"],
                               r["err"], r["err_model"], r["err_full"], "*" if id(r) in front else ""])
        acc, fast, cheap = recommend(rows)
        sc = info["scene"]
        rec_lines.append(
            f"- **{sc.name}** ({sc.note}): suggested grid {info['suggested'].grid[0]}x{info['suggested'].grid[1]}, "
            f"K={info['suggested'].kernel_size}. Accurate: {describe(acc)} — error {acc['err']:.3g}, "
            f"{acc['t_total']:.0f} ms. Fast: {describe(fast)} — error {fast['err']:.3g}, {fast['t_total']:.0f} ms. "
            f"Gaussian: {describe(cheap)} — error {cheap['err']:.3g}, {cheap['t_total']:.0f} ms. "
            f"PSF-model error alone (per-pixel): gaussian {info['model_err']['gaussian']:.3g}, skew_normal "
            f"{info['model_err']['skew_normal']:.3g}; the reference at half its quadrature density differs by "
            f"{info['truth_floor']:.1e}."
        )
    table = markdown_table(headers, table_rows)
    elapsed = time.perf_counter() - t_start
    md = "\n".join([
        "## Accuracy against time (`scripts/accuracy_vs_time.py`)",
        "",
        f"{env_line()}; {size}² crops, run time {elapsed:.0f} s.",
        "",
        "Reference: the lens model per pixel, with no grid and no kernel window: every source pixel traces "
        "its own rays (Gauss–Legendre × equal-angle pupil quadrature) and splats them where they land "
        "(`svblur.field.traced_blur`). 'error vs same-model per-pixel' compares with every pixel blurred by its "
        "own kernel of the same PSF model (`per_pixel_blur`), i.e. the error of the field and operator alone. "
        "Errors are relative L2 over the crop's interior (a margin of 1/8 of the side left out; 'full-crop error' "
        "includes it): at a crop edge the zero boundary loses light differently in the two distortion modes, since "
        "with `distortion='warp'` light of scene points that the distortion moves out of the frame is not blurred "
        "back in. Time = field build + one forward "
        "(warp + blur), medians of repeats; peak MiB = RSS above the input during one forward. "
        "Settings vary one at a time around the suggested grid/K (gaussian, bilinear, float32, warp).",
        "",
        table,
        "",
        "Recommended settings:",
        "",
        *rec_lines,
        "",
        "![accuracy vs time](figures/accuracy_vs_time.png)",
    ])
    print("\n" + table + "\n")
    print("Recommended settings:")
    for line in rec_lines:
        print(line)
    if write:
        write_section("accuracy", md)
        plot(results, FIGURE)
        print(f"\nwrote docs/benchmarks.md (section 'accuracy') and {FIGURE.relative_to(ROOT)}")
    print(f"total {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
