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

Wave optics (section "accuracy_diffraction", docs/figures/accuracy_vs_time_diffraction.png):
kernel by kernel where diffraction matters (the paper's two systems at focus), the
``diffraction`` model at its rules' sampling and at a coarse pupil, and its cheap alternatives
``rays_airy`` (geometric ⊛ diffraction-limited) and ``diffraction_limited`` (Airy only), beside
the geometric models, against a refined diffraction kernel; plus the measurement behind
``PSFField(model="auto")``'s rule (geometric against wave kernels over Q and defocus).

    python scripts/accuracy_vs_time.py            # full run (~5-8 min on 2 cores)
    python scripts/accuracy_vs_time.py --quick    # small sizes, a smoke run (~1 min)
    python scripts/accuracy_vs_time.py --diffraction-only [--quick]   # the wave-optics part only
    python scripts/accuracy_vs_time.py --polar-only [--quick]   # polar vs Cartesian fields, real-ray lenses

Polar (section "accuracy_polar", docs/figures/accuracy_vs_time_polar.png): the polar field
(``svblur.field.polar.PolarPSFField``: kernels along one radius, rotated) against the Cartesian grid
on the Cooke triplet (full 20° field) and the double Gauss (14°), error against kernel evaluations
and time, against every source pixel blurred by its own real-ray kernel.
"""
from __future__ import annotations

import argparse
import os
import sys
import textwrap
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
from svblur.field.reference import (  # noqa: E402
    REFERENCE_PUPIL,
    per_pixel_real_ray_blur,
    per_pixel_real_ray_kernels,
    per_pixel_reference_points,
)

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
    for ax, (rows, info) in zip(axes[0], results, strict=True):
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


# ---------------------------------------------------------------------------------------------
# wave optics: the diffraction model and its cheap alternatives, kernel by kernel
# ---------------------------------------------------------------------------------------------
WAVE_FIGURE = ROOT / "docs" / "figures" / "accuracy_vs_time_diffraction.png"


def _corr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Eq. 29 of the paper per kernel: the correlation coefficient over the K×K support."""
    a = a - a.mean((-2, -1), keepdim=True)
    b = b - b.mean((-2, -1), keepdim=True)
    return (a * b).sum((-2, -1)) / (a.norm(dim=(-2, -1)) * b.norm(dim=(-2, -1)))


def wave_scenes(quick: bool) -> list[dict]:
    """Kernel-level scenes where diffraction matters: the paper's two systems at focus, on their pixels."""
    cam, tel = presets.SENSORS["single_lens_camera"], presets.SENSORS["ir_telescope"]
    n_pts = 3 if quick else 6

    def diag(sensor, pitch):
        h, w = sensor.image_size
        t = torch.linspace(0, 1, n_pts, dtype=torch.float64)
        return t * (w - 1) / 2 * pitch, t * (h - 1) / 2 * pitch

    out = []
    for name, lens, sensor, pitch, lam, note in (
        ("camera", presets.single_lens_camera(defocus=-0.084), cam, cam.pixel_pitch, 550e-6,
         "Table 2 singlet at paraxial focus, 1.4 µm pixels, 550 nm"),
        ("telescope", presets.ir_telescope(), tel, tel.pixel_pitch, tel.wavelength,
         "Table 1 MWIR telescope as printed (in focus), 15 µm pixels, 4 µm"),
    ):
        x, y = diag(sensor, pitch)
        out.append(dict(name=name, lens=lens, x=x, y=y, pitch=pitch, lam=lam, note=note))
    return out


def run_wave_scene(sc: dict, quick: bool, repeats: int) -> list[dict]:
    import warnings

    from svblur import psf_kernel
    from svblur.psf.diffraction import diffraction_kernel

    lens, x, y, p, lam = sc["lens"], sc["x"], sc["y"], sc["pitch"], sc["lam"]
    _, info = diffraction_kernel(lens, x, y, p, 3, wavelength=lam, return_info=True, plane="sensor")
    k_size = 31
    _, info = diffraction_kernel(lens, x, y, p, k_size, wavelength=lam, return_info=True, plane="sensor")
    n0, s0 = info.pupil_samples, info.supersample
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = diffraction_kernel(lens, x, y, p, k_size, wavelength=lam, plane="sensor", dtype=torch.float64,
                                 pupil_samples=2 * n0, supersample=s0 + 2)
    cands = {
        f"diffraction (rules: n={n0}, s={s0})": dict(model="diffraction"),
        "diffraction n=48": dict(model="diffraction", pupil_samples=48),
        "rays_airy": dict(model="rays_airy"),
        "diffraction_limited": dict(model="diffraction_limited"),
        "rays": dict(model="rays"),
        "skew_normal": dict(model="skew_normal"),
        "gaussian": dict(model="gaussian"),
    }
    rows = []
    for label_, kw in cands.items():
        def fn(kw=kw):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return psf_kernel(lens, x, y, p, k_size, plane="sensor", wavelength=lam, dtype=torch.float32, **kw)

        t = timeit(fn, repeats=repeats, warmup=1)[0] / x.numel()
        k = fn().double()
        err = ((k - ref).norm(dim=(-2, -1)) / ref.norm(dim=(-2, -1)))
        rows.append(dict(scene=sc["name"], label=label_, model=kw["model"], t_ms=t * 1e3, err_max=float(err.max()),
                         err_mean=float(err.mean()), corr_min=float(_corr(k, ref).min())))
        print(f"   {sc['name']:<10} {label_:<36} {t * 1e3:8.2f} ms/kernel  rel L2 mean {float(err.mean()):.3g} max "
              f"{float(err.max()):.3g}  Eq.29 min {rows[-1]['corr_min']:.4f}")
    return rows


def rule_sweep(quick: bool) -> list[list[object]]:
    """The auto rule's measurement: geometric kernels against the wave kernel over Q and defocus."""
    import warnings

    from svblur import Lens, psf_kernel
    from svblur.psf.diffraction import diffraction_criterion
    from svblur.psf.spectrum import rgb_response

    lam = 550e-6
    green = rgb_response(5)
    wl, ww = green.wavelengths[1], green.weights[1]
    rows = []
    qs = (0.5, 2.0) if quick else (0.25, 0.5, 1.0, 2.0)
    ws = (0.0, 2.0, 16.0) if quick else (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
    for q in qs:
        p = lam * 5.0 / q
        for w in ws:
            # F/5, W040 = 0.25 wave, W020 = w waves (1/Z1 − 1/Z2 = 2 W020/R²)
            lens = Lens(B=-4 * 0.25 * lam, aperture_radius=1.0, z1=10.0, z2=1 / (1 / 10.0 - 2 * w * lam))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                kd = psf_kernel(lens, 0.0, 0.0, p, 41, model="diffraction", wavelength=lam, dtype=torch.float64)
                kdg = psf_kernel(lens, 0.0, 0.0, p, 41, model="diffraction", wavelength=wl, wavelength_weights=ww,
                                 dtype=torch.float64)
                kr = psf_kernel(lens, 0.0, 0.0, p, 41, model="rays", dtype=torch.float64)
                ka = psf_kernel(lens, 0.0, 0.0, p, 41, model="rays_airy", wavelength=lam, dtype=torch.float64)
            c = diffraction_criterion(lens, 0.0, 0.0, p, lam)

            def e(a: torch.Tensor, b: torch.Tensor) -> float:
                return float((a - b).norm() / b.norm())

            rows.append([q, w, float(c.airy_to_spot), float(c.airy_to_pixel),
                         "diffraction" if bool(c.use_diffraction) else "geometric",
                         e(kr, kd), e(ka, kd), e(kr, kdg)])
    return rows


def plot_wave(rows: list[dict], scenes_: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes_), figsize=(6.0 * len(scenes_), 4.4), squeeze=False)
    markers = {"diffraction": "*", "rays_airy": "D", "diffraction_limited": "P", "rays": "^", "skew_normal": "s",
               "gaussian": "o"}
    for ax, sc in zip(axes[0], scenes_, strict=True):
        rs = [r for r in rows if r["scene"] == sc["name"]]
        for r in rs:
            ax.scatter(r["t_ms"], r["err_mean"], marker=markers[r["model"]], s=60, zorder=3)
            ax.annotate(r["label"], (r["t_ms"], r["err_mean"]), fontsize=6, xytext=(3, 2), textcoords="offset points")
        front = pareto(rs, tkey="t_ms", ekey="err_mean")
        ax.plot([r["t_ms"] for r in front], [r["err_mean"] for r in front], "k--", lw=1, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time per 31×31 kernel (ms, float32, batched over the field points)")
        ax.set_ylabel("relative L2 error vs refined diffraction kernel")
        ax.set_title(sc["note"], fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("svblur: wave-optics accuracy against time", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run_wave(quick: bool, repeats: int, write: bool) -> str:
    t0 = time.perf_counter()
    scs = wave_scenes(quick)
    rows: list[dict] = []
    for sc in scs:
        print(f"\n== wave optics, {sc['name']}: {sc['note']}")
        rows += run_wave_scene(sc, quick, max(1, repeats // 2))
    rule = rule_sweep(quick)
    table = markdown_table(["scene", "kernel", "ms per kernel", "rel L2 mean", "rel L2 max", "Eq. 29 min", "Pareto"],
                           [[r["scene"], r["label"], r["t_ms"], r["err_mean"], r["err_max"], r["corr_min"],
                             "*" if any(r is f for f in pareto([q for q in rows if q["scene"] == r["scene"]],
                                                                 tkey="t_ms", ekey="err_mean")) else ""]
                            for r in rows])
    rtable = markdown_table(["Q = λN/p", "W020 (waves)", "Airy / RMS spot", "Airy / pixel", "auto chooses",
                             "rays vs wave (mono)", "rays_airy vs wave (mono)", "rays vs wave (green channel)"], rule)
    md = "\n".join([
        "## Wave optics: accuracy against time (`scripts/accuracy_vs_time.py`)",
        "",
        f"{env_line()}; run time {time.perf_counter() - t0:.0f} s.",
        "",
        "Kernels (31×31, float32) at field points from the axis to the sensor corner; reference: the "
        "`diffraction` kernel with twice the rules' pupil samples and two more sub-samples per pixel (float64). "
        "Time per kernel, one batched call over the field points, median of repeats. 'rel L2' is ‖k − k_ref‖/‖k_ref‖.",
        "",
        table,
        "",
        "![wave-optics accuracy vs time](figures/accuracy_vs_time_diffraction.png)",
        "",
        "The auto rule (`PSFField(model=\"auto\")`, `diffraction_criterion`), measured on an F/5 lens with "
        "W040 = 0.25 wave and W020 defocus, on axis: relative L2 distance of the geometric kernels to the wave kernel, "
        "monochromatic (550 nm) and for the green channel of `rgb_response(5)`.",
        "",
        rtable,
    ])
    print("\n" + table + "\n\n" + rtable)
    if write:
        write_section("accuracy_diffraction", md)
        plot_wave(rows, scs, WAVE_FIGURE)
        print(f"wrote docs/benchmarks.md (section 'accuracy_diffraction') and {WAVE_FIGURE.relative_to(ROOT)}")
    return md


# ---------------------------------------------------------------------------------------------
# the polar field against the Cartesian grid, on real-ray lenses (issue 21)
# ---------------------------------------------------------------------------------------------
POLAR_FIGURE = ROOT / "docs" / "figures" / "accuracy_vs_time_polar.png"
POLAR_TARGET = 1e-2


def polar_scenes(size: int) -> list[dict]:
    """The Cooke triplet over its full 20° field and the double Gauss at 14°, the image's corner at the
    full field, both with the aperture opened 2x (``shift_and_stop(lens, 0, 2)``): as designed, their
    spots are < 0.1 px at a pitch where a per-pixel reference over the whole field is affordable."""
    from svblur.augmentation.prescriptions import shift_and_stop
    from svblur.lenses.raytrace import field_from_angle

    out = []
    for name, maker, angle in (("Cooke triplet", presets.cooke_triplet, 20.0), ("double Gauss", presets.double_gauss,
                                                                                  14.0)):
        lens = maker()
        full = float(field_from_angle(lens, angle)[1])
        pitch = full / (2 ** 0.5 * (size - 1) / 2)
        out.append(dict(name=name, lens=shift_and_stop(lens, 0.0, 2.0), pitch=pitch, angle=angle, model="real_rays",
                        note=f"{name}, aperture x2, {size}² image whose corner is the {angle:g}° field "
                             f"({pitch * 1000:.0f} µm pixels), real rays, its spectrum"))
    # the paper's Table 2 camera at its paraxial focus, the sensor's full height on the image: a strongly
    # varying, comatic Seidel field, Gaussian kernels against the per-pixel Gaussian model (cheap)
    cam = presets.SENSORS["single_lens_camera"]
    pitch = cam.pixel_pitch * cam.image_size[0] / size
    out.append(dict(name="Seidel camera", lens=presets.single_lens_camera(defocus=-0.084), pitch=pitch, angle=None,
                    model="gaussian", note=f"single_lens_camera(defocus=-0.084), {size}² image over the sensor's "
                                           f"height ({pitch * 1000:.1f} µm pixels), Gaussian kernels"))
    return out


#: Traced pupil of the per-pixel real-ray reference (``svblur.field.REFERENCE_PUPIL``, 97 x 192: Gauss-Legendre
#: radii x angles, splatted as traced), per scene where its measured image-level noise (reference_noise) was
#: more than a third of the errors it judges: the double Gauss's 97 x 192 reference has 1.9e-4 (interior), its
#: 193 x 384 one about a quarter of that. ``SVBLUR_POLAR_REFERENCE_RAYS=NRxNA`` overrides. The default
#: ``real_ray_kernel`` (an interpolated ray map) differs from such kernels by 0.7-2.5e-3, a floor that the
#: Cartesian field (same kernels, errors correlated with the reference's) and the polar field would share.
REFERENCE_RAYS = REFERENCE_PUPIL
SCENE_REFERENCE_RAYS = {"double Gauss": (193, 384)}


def reference_rays(name: str) -> tuple[int, int]:
    env = os.environ.get("SVBLUR_POLAR_REFERENCE_RAYS")
    if env:
        nr, na = (int(v) for v in env.lower().split("x"))
        return nr, na
    return SCENE_REFERENCE_RAYS.get(name, REFERENCE_RAYS)


def noise_pupils(rays: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """The two coarser pupils of the noise estimate: both counts halved once and twice (97 x 192 -> 49 x 96,
    25 x 48; 193 x 384 -> 97 x 192, 49 x 96), angles kept a multiple of 4 (the octant symmetry)."""
    def half(q: tuple[int, int]) -> tuple[int, int]:
        return (q[0] + 1) // 2, max(4, q[1] // 8 * 4)
    return half(half(rays)), half(rays)


def _trace_points(args: tuple) -> torch.Tensor:
    """One worker's share of the octant: each point traced alone, as a one-pixel image with the axis off it."""
    lens, pitch, K, rays, points = args
    torch.set_num_threads(1)
    return torch.stack([per_pixel_real_ray_kernels(lens, 1, pitch, K, axis=(-v, -u), n_radial=rays[0],
                                                   n_angular=rays[1], symmetry="none")[0][0] for u, v in points])


def per_pixel_real_ray_reference(lens, x: torch.Tensor, pitch: float, K: int, rays: tuple[int, int] = REFERENCE_RAYS,
                                 workers: int = 1) -> tuple[torch.Tensor, int]:
    """Every source pixel blurred by its own real-ray kernel (``svblur.field.per_pixel_real_ray_blur``: zero
    boundary, distortion inside the kernels, one dense trace per pixel of the octant of the centred image,
    mirrored and transposed to the rest); returns the image and the number of traced kernels. ``workers`` > 1
    splits the octant's points over forked processes (the same kernels, to rounding)."""
    H, W = x.shape[-2:]
    if workers <= 1:
        kern = per_pixel_real_ray_kernels(lens, (H, W), pitch, K, n_radial=rays[0], n_angular=rays[1])
    else:
        import multiprocessing as mp

        uu, vv, index, transpose, flip = per_pixel_reference_points((H, W))
        pts = list(zip(uu.tolist(), vv.tolist(), strict=True))
        with mp.get_context("fork").Pool(workers) as pool:
            parts = pool.map(_trace_points, [(lens, pitch, K, rays, pts[w::workers]) for w in range(workers)])
        k = torch.empty((len(pts), K, K), dtype=torch.float64)
        for w, part in enumerate(parts):
            k[w::workers] = part
        kern = (k, index, transpose, flip)
    return per_pixel_real_ray_blur(lens, x, pitch, K, kernels=kern), kern[0].shape[0]


def reference_noise(lens, x: torch.Tensor, pitch: float, K: int, ref: torch.Tensor, margin: int,
                    cache: Path | None, rays: tuple[int, int] = REFERENCE_RAYS, workers: int = 1) -> dict:
    """The reference's own ray noise at the image level: the same per-pixel reference at the two coarser pupils
    of noise_pupils(rays) differs from it by d_c and d_m (relative L2, interior and whole image). With the
    error falling by r = d_c / d_m per doubling of both ray counts (measured here, not assumed), the
    reference's own error is about d_m / (r - 1) (e_m = r e_ref and d_m >= e_m - e_ref)."""
    out: dict = {}
    levels = noise_pupils(rays)
    for q in levels:
        path = None if cache is None else cache.with_name(cache.stem + f"_noise{q[0]}x{q[1]}.pt")
        if path is not None and path.exists():
            coarse = torch.load(path)
        else:
            coarse, _ = per_pixel_real_ray_reference(lens, x, pitch, K, q, workers)
            if path is not None:
                torch.save(coarse.clone(), path)
        out[q] = (rel_err(coarse, ref, margin), rel_err(coarse, ref))
    (a_in, a_full), (b_in, b_full) = out[levels[0]], out[levels[1]]
    est = []
    for a, b in ((a_in, b_in), (a_full, b_full)):
        r = a / b if b > 0 else float("inf")
        est.append((r, b / (r - 1) if r > 1 else float("inf")))
    return dict(d_coarse=(a_in, a_full), d_mid=(b_in, b_full), rate=(est[0][0], est[1][0]),
                noise=(est[0][1], est[1][1]), pupils=levels, rays=rays)


#: The converged polar reference (``SVBLUR_POLAR_REFERENCE=rings``): ring spacing, sector cap and ring pupil.
RING_REFERENCE = dict(spacing_px=0.7, sectors=256, rays=(129, 256))


def ring_reference_blur(lens, x: torch.Tensor, pitch: float, K: int) -> tuple[torch.Tensor, int]:
    """The blur of a converged polar field: rings every 0.7 px from the axis to the corner, up to 256 sectors,
    each ring traced through a 129 x 256 Gauss-Legendre pupil (rays rotated exactly, splatted as traced),
    Keys' cubic over radius, float64, K the reference's window. Its radial error is that of the cubic rule at
    0.7 px (Delta^3: ~1e-6 from the 1.2e-3 kernel error at 7.5 px), its azimuthal error that of 256 sectors
    (~5e-6 from 3e-4 at 32); checked against per-pixel traced kernels (docs/field.md). ~100 traces instead of
    the octant's ~1200 (the per-pixel reference did not finish on the shared machine at 96^2 in 40 min)."""
    from svblur.field.polar import PolarPSFField, corner_radius

    H, W = x.shape[-2:]
    R = corner_radius((H, W), ((H - 1) / 2, (W - 1) / 2))
    n = int(np.ceil(R / RING_REFERENCE["spacing_px"])) + 1
    f = PolarPSFField(lens, (H, W), pitch, n_radii=n, sectors=RING_REFERENCE["sectors"], kernel_size=K,
                      model="real_rays", distortion="kernel", dtype=torch.float64,
                      n_radial=RING_REFERENCE["rays"][0], n_angular=RING_REFERENCE["rays"][1])
    return f.operator(boundary="zero")(x.to(torch.float64)), n


def settled_allocator() -> None:
    """Raise glibc's mmap threshold to its 32 MiB ceiling (and trim only beyond 1 GiB) for the polar part: with
    the 128 KiB pinned for the RSS sampler (top of this file), every few-MiB buffer of a ray trace is mmapped
    and faulted in afresh, and a dense per-pixel trace costs 5x its CPU time (1.6-1.8 s instead of 0.3 s
    per double Gauss kernel, measured; sys time). A training loop's settled allocator is in this state."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: nothing pinned, nothing to undo
        return
    libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
    libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD


def _cpu_time(fn) -> float:
    """CPU seconds of one call (one torch thread: robust to the other processes of a shared machine)."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def _what(r: dict) -> str:
    """A setting's label (also what polar_rows_from_log parses back)."""
    if r["layout"] == "cartesian":
        return f"cartesian grid {r['n']}x{r['n']}"
    return f"polar {r['radial']} {r['n']} radii, <= {r['sectors']} sectors ({r['terms']} terms)"


def _series(r: dict) -> str:
    """The plotted series of a row: the Cartesian grid, the default polar field, its variants."""
    if r["layout"] == "cartesian":
        return "cartesian"
    if (r["radial"], r["sectors"]) == ("cubic", 32):
        return "polar"
    return f"polar {r['radial']}, <= {r['sectors']} sectors"


def run_polar_scene(sc: dict, size: int, quick: bool, repeats: int, cache_dir: str | None = None,
                    reference_only: bool = False, workers: int = 1) -> tuple[list[dict], dict]:
    from svblur.field.polar import PolarPSFField

    lens, p, model = sc["lens"], sc["pitch"], sc["model"]
    x64 = test_image(size)
    margin = max(2, size // 8)
    base = PSFField(lens, (size, size), p, grid=1, model=model, distortion="kernel")
    K = base.kernel_size
    t0 = time.perf_counter()
    kind = os.environ.get("SVBLUR_POLAR_REFERENCE", "pixels")  # "pixels" (per-pixel kernels) or "rings"
    rays = reference_rays(sc["name"])
    tag = (f"traced{rays[0]}x{rays[1]}" if kind == "pixels" else
           f"rings{RING_REFERENCE['spacing_px']}px_{RING_REFERENCE['rays'][0]}x{RING_REFERENCE['rays'][1]}")
    cache = (None if cache_dir is None
             else Path(cache_dir) / f"ref_{sc['name'].replace(' ', '_')}_{size}_K{K + 4}_{tag}.pt")
    if cache is not None and cache.exists():  # the reference costs minutes: reruns may reuse it
        ref, n_ref = torch.load(cache), -1
    elif model == "gaussian":
        ref, n_ref = per_pixel_blur(lens, x64, p, K + 4, model="gaussian"), size * size
    else:
        ref, n_ref = (per_pixel_real_ray_reference(lens, x64, p, K + 4, rays, workers) if kind == "pixels" else
                      ring_reference_blur(lens, x64, p, K + 4))
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            torch.save(ref.clone(), cache)
    t_ref = time.perf_counter() - t0
    ref_what = f"{rays[0]}x{rays[1]} rays, " if model != "gaussian" and kind == "pixels" else ""
    print(f"\n== polar vs Cartesian: {sc['name']}: {sc['note']}\n   K={K}; per-pixel {model} reference: "
          f"{ref_what}{n_ref} kernels (real rays: an octant; -1: from the cache), {t_ref:.1f} s", flush=True)
    noise = None
    if model != "gaussian" and kind == "pixels":
        t0 = time.perf_counter()
        noise = reference_noise(lens, x64, p, K + 4, ref, margin, cache, rays, workers)
        (c0, c1), (m0, m1) = noise["pupils"]
        print(f"   reference noise: pupil {c0}x{c1} differs by "
              f"{noise['d_coarse'][0]:.2e} / {noise['d_coarse'][1]:.2e} (interior / whole image), "
              f"{m0}x{m1} by {noise['d_mid'][0]:.2e} / {noise['d_mid'][1]:.2e}; "
              f"rate {noise['rate'][0]:.1f} / {noise['rate'][1]:.1f} per doubling; estimated noise of "
              f"{rays[0]}x{rays[1]} {noise['noise'][0]:.1e} / {noise['noise'][1]:.1e} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if reference_only:
        return [], dict(scene=sc, K=K, n_ref=n_ref, t_ref=t_ref, margin=margin, noise=noise)
    x = x64.float()
    grids = (2, 4, 8, 12) if quick else (2, 3, 4, 6, 8, 12, 16)
    # polar: the default field (cubic over radius, up to 32 sectors) at every count; fewer sectors (a cheaper
    # operator: the time front) and the hats over radius (what the cubic rule buys) at a few counts
    polar = [("cubic", 32, n) for n in ((2, 3, 5) if quick else (2, 3, 4, 5, 6, 8, 10, 16, 21))]
    polar += [("cubic", 8, n) for n in ((3,) if quick else (3, 4, 6, 10))]
    polar += [("linear", 32, n) for n in ((3,) if quick else (3, 6, 10))]
    if model == "gaussian" and not quick:  # cheap kernels: the denser settings too
        grids = grids + (24, 32)
    settings = [("cartesian", g, None, "") for g in grids] + [("polar", n, sec, rule) for rule, sec, n in polar]
    rows = []
    for layout, n, sec, rule in settings:
        def build(layout=layout, n=n, sec=sec, rule=rule):
            if layout == "cartesian":
                return PSFField(lens, (size, size), p, grid=n, kernel_size=K, model=model, distortion="kernel")
            return PolarPSFField(lens, (size, size), p, n_radii=n, sectors=sec, kernel_size=K, model=model,
                                 distortion="kernel", radial=rule)

        build()  # warm-up: the first build of a process pays its one-time costs (bench_first_build.py)
        t_build = min(_cpu_time(build) for _ in range(2))  # CPU time of the one thread: the machine is shared
        field = build()
        op = field.operator(boundary="zero")

        def fwd(op=op):
            with torch.no_grad():
                return op(x)

        y = fwd()
        t_fwd = float(np.median([_cpu_time(fwd) for _ in range(max(3, repeats))]))
        terms = field.layout.n_terms if layout == "polar" else n * n
        row = dict(layout=layout, n=n, sectors=sec, radial=rule, terms=terms, n_kern=field.n_kernels_computed,
                   t_build=t_build * 1e3, t_fwd=t_fwd * 1e3, t_total=(t_build + t_fwd) * 1e3,
                   err=rel_err(y, ref, margin), err_full=rel_err(y, ref))
        rows.append(row)
        print(f"   {_what(row):<44} kernels {row['n_kern']:>3}  build {row['t_build']:8.1f} ms  fwd "
              f"{row['t_fwd']:7.1f} ms  err {row['err']:.3e}  (full image {row['err_full']:.3e})", flush=True)
    return rows, dict(scene=sc, K=K, n_ref=n_ref, t_ref=t_ref, margin=margin, noise=noise)


def _kernels_to_reach(rows: list[dict], series: str, err: float, key: str) -> int | None:
    ok = [r["n_kern"] for r in rows if _series(r) == series and r[key] <= err]
    return min(ok) if ok else None


def polar_summary(rows: list[dict]) -> tuple[str, dict]:
    """The issue's measure over the interior, then over the whole image (with the corners): the fewest
    kernel evaluations reaching POLAR_TARGET, the error ratio at each count of the Cartesian grid (the
    default polar field at that count, or at the nearest count below it), and the ratio at equal or
    lower time (build + one forward, any polar setting)."""
    parts, out = [], {}
    cart = [r for r in rows if r["layout"] == "cartesian"]
    pol = [r for r in rows if _series(r) == "polar"]
    for key, where in (("err", "interior"), ("err_full", "whole image")):
        need = {lay: _kernels_to_reach(rows, lay, POLAR_TARGET, key) for lay in ("cartesian", "polar")}
        out[key] = {"need": need, "ratio_at_count": {}, "ratio_at_time": {}}
        if need["cartesian"] is not None and need["polar"] is not None:
            parts.append(f"{where} error {POLAR_TARGET:g}: Cartesian {need['cartesian']} kernel evaluations, polar "
                         f"{need['polar']}")
        else:
            missing = " and ".join(k for k, v in need.items() if v is None)
            parts.append(f"{where} error {POLAR_TARGET:g}: not reached by {missing}")
        ratios = []
        for c in sorted({r["n_kern"] for r in cart}):
            ec = min(r[key] for r in cart if r["n_kern"] == c)
            cand = [q for q in pol if q["n_kern"] <= c]
            if not cand:
                ratios.append(f"{c}: polar needs >= {min(q['n_kern'] for q in pol)}")
                continue
            best = min(cand, key=lambda q: q[key])
            out[key]["ratio_at_count"][c] = ec / best[key]
            at = "" if best["n_kern"] == c else f" with {best['n_kern']}"
            ratios.append(f"{c}: {ec / best[key]:.2g}{at}")
        parts.append(f"{where}, Cartesian error / polar error at the same kernel count (count: ratio): "
                     + ", ".join(ratios))
        tr = []
        for r in cart:
            cand = [q for q in rows if q["layout"] == "polar" and q["t_total"] <= r["t_total"]]
            if cand:
                best = min(cand, key=lambda q: q[key])
                out[key]["ratio_at_time"][r["n"]] = r[key] / best[key]
                tr.append(f"{r['n']}x{r['n']} ({r['t_total']:.0f} ms): {r[key] / best[key]:.2g}")
            else:
                tr.append(f"{r['n']}x{r['n']} ({r['t_total']:.0f} ms): no polar setting as fast")
        parts.append(f"{where}, Cartesian error / best polar error at equal or lower time: " + ", ".join(tr))
    return "; ".join(parts), out


def polar_rows_from_log(paths: str) -> list[tuple[list[dict], dict]]:
    """Rows of previous runs, parsed from their printed logs (comma-separated paths, to redraw the table and the
    plot): a scene met again in a later log adds its rows and its reference-noise line to the first one's."""
    import re

    results: list[tuple[list[dict], dict]] = []
    by_name: dict[str, tuple[list[dict], dict]] = {}
    pat = re.compile(r"(cartesian|polar)\s+(?:grid (\d+)x\d+|(?:(linear|cubic) )?(\d+) radii, <= (\d+) sectors "
                     r"\((\d+) terms\))\s+kernels\s+(\d+)\s+build\s+([\d.]+) ms\s+fwd\s+([\d.]+) ms\s+"
                     r"err ([\d.e+-]+)\s+\(full image ([\d.e+-]+)\)")
    noise_pat = re.compile(r"reference noise: pupil (\d+)x(\d+) differs by ([\d.e+-]+) / ([\d.e+-]+) \(interior / "
                           r"whole image\), (\d+)x(\d+) by ([\d.e+-]+) / ([\d.e+-]+); rate ([\d.inf]+) / ([\d.inf]+) "
                           r"per doubling; estimated noise of (\d+)x(\d+) ([\d.e+-]+|inf) / ([\d.e+-]+|inf)")
    for path in paths.split(","):
        cur = None
        for line in Path(path).read_text().splitlines():
            if line.startswith("== polar vs Cartesian: "):
                note = line[len("== polar vs Cartesian: "):]
                name, _, rest = note.partition(": ")
                if not rest:  # older logs: the name is the note's first item
                    name, rest = note.split(",")[0], note
                if name not in by_name:
                    by_name[name] = ([], dict(scene=dict(name=name, note=rest), K="?", noise=None, logs=[]))
                    results.append(by_name[name])
                cur = by_name[name]
                cur[1]["logs"].append(path)
            elif cur is None:
                continue
            elif line.strip().startswith("K="):
                cur[1]["K"] = line.strip().split(";")[0][2:]
            elif (mn := noise_pat.search(line)) is not None:
                v = [float(g) for g in mn.groups()]
                cur[1]["noise"] = dict(d_coarse=(v[2], v[3]), d_mid=(v[6], v[7]), rate=(v[8], v[9]),
                                       noise=(v[12], v[13]), pupils=((int(v[0]), int(v[1])), (int(v[4]), int(v[5]))),
                                       rays=(int(v[10]), int(v[11])))
            elif (m := pat.search(line)) is not None:
                lay = m.group(1)
                n = int(m.group(2) or m.group(4))
                terms = n * n if lay == "cartesian" else int(m.group(6))
                tb, tf = float(m.group(8)), float(m.group(9))
                cur[0].append(dict(
                    layout=lay, n=n, sectors=None if lay == "cartesian" else int(m.group(5)),
                    radial="" if lay == "cartesian" else (m.group(3) or "linear"), terms=terms,
                    n_kern=int(m.group(7)), t_build=tb, t_fwd=tf, t_total=tb + tf, err=float(m.group(10)),
                    err_full=float(m.group(11))))
    return [r for r in results if r[0]] if any(r[0] for r in results) else results


def noise_note(rows: list[dict], noise: dict | None) -> str:
    """The reference's own noise (reference_noise) and the rows whose error it does not resolve (< 3x it)."""
    if noise is None:
        return ""
    (ni, nf), (di, df) = noise["noise"], noise["d_mid"]
    low = [_what(r) + f" ({r['err']:.2g})" for r in rows if r["err"] < 3 * ni]
    low += [_what(r) + f" (whole image {r['err_full']:.2g})" for r in rows if r["err_full"] < 3 * nf]
    p0, p1 = noise["pupils"][1], noise["rays"]
    return (f" Reference noise: the same reference with a {p0[0]} x {p0[1]} pupil differs by {di:.1e} (interior) / "
            f"{df:.1e} (whole image), the error falling {noise['rate'][0]:.1f}x / {noise['rate'][1]:.1f}x per "
            f"doubling of the pupil, so the {p1[0]} x {p1[1]} reference's own error is about {ni:.1e} / {nf:.1e} "
            + ("(every error in the table is at least 3x that)." if not low else
               f"(errors within 3x of it, not resolved: {'; '.join(low)})."))


def plot_polar(results: list[tuple[list[dict], dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(results), figsize=(6.0 * len(results), 8.4), squeeze=False)
    palette = [("^", "tab:red"), ("s", "tab:orange"), ("v", "tab:purple"), ("D", "tab:green")]
    for col, (rows, info) in enumerate(results):
        names = ["cartesian"] + sorted({_series(r) for r in rows} - {"cartesian"}, key=lambda v: (v != "polar", v))
        style = {"cartesian": ("o", "tab:blue")}
        style.update({nm: palette[i % len(palette)] for i, nm in enumerate(names[1:])})
        for row_i, (tkey, xlabel) in enumerate((("n_kern", "kernel evaluations (per channel)"),
                                                ("t_total", "CPU time: field build + one forward (ms)"))):
            ax = axes[row_i][col]
            for nm in names:
                mk, colr = style[nm]
                rs = [r for r in rows if _series(r) == nm]
                for ekey, face, ls, what in (("err", colr, "--", "interior"), ("err_full", "none", ":", "whole image")):
                    if nm not in ("cartesian", "polar") and ekey == "err_full":
                        continue  # the variants: interior only (the measure), to keep the plot readable
                    ax.scatter([r[tkey] for r in rs], [r[ekey] for r in rs], marker=mk, facecolors=face,
                               edgecolors=colr, s=36, label=f"{nm}, {what}", zorder=3)
                    front = pareto(rs, tkey=tkey, ekey=ekey)
                    ax.plot([r[tkey] for r in front], [r[ekey] for r in front], ls, color=colr, lw=1)
            ax.axhline(POLAR_TARGET, color="gray", lw=0.8, ls=":")
            if info.get("noise") is not None:  # what the reference itself resolves (interior)
                ax.axhline(info["noise"]["noise"][0], color="k", lw=0.8, ls="-.", label="reference noise, interior")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("rel. L2 error vs the per-pixel reference")
            ax.set_title(textwrap.fill(info["scene"]["note"], 70), fontsize=8)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=6)
    fig.suptitle("svblur: polar field (rotated ring kernels) against the Cartesian grid; dashed: the Pareto fronts",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run_polar(quick: bool, repeats: int, write: bool, size: int | None = None, cache_dir: str | None = None,
              from_log: str | None = None, reference_only: bool = False, workers: int = 1) -> str:
    t0 = time.perf_counter()
    settled_allocator()
    size = size or (64 if quick else 128)
    load_note = f"machine load {os.getloadavg()[0]:.1f} at the start" if from_log is None else "see the log's load"
    if from_log is not None:
        results = polar_rows_from_log(from_log)
    else:
        only = os.environ.get("SVBLUR_POLAR_SCENES")  # e.g. "Cooke triplet": rerun one lens
        results = [run_polar_scene(sc, size, quick, max(1, repeats // 2), cache_dir, reference_only, workers)
                   for sc in polar_scenes(size) if only is None or sc["name"] in only.split(",")]
        if reference_only:
            return ""
    table_rows, lines = [], []
    for rows, info in results:
        text, _ = polar_summary(rows)
        lines.append(f"- **{info['scene']['name']}** ({info['scene']['note']}, K={info['K']}): {text}."
                     + noise_note(rows, info.get("noise")))
        for r in rows:
            what = f"{r['n']}x{r['n']}" if r["layout"] == "cartesian" else f"{r['n']} radii, <= {r['sectors']} sectors"
            table_rows.append([info["scene"]["name"], r["layout"] + (f" ({r['radial']})" if r["radial"] else ""),
                               what, r["terms"], r["n_kern"], r["t_build"], r["t_fwd"], r["err"], r["err_full"]])
    table = markdown_table(["lens", "layout", "nodes", "operator terms", "kernel evaluations", "build CPU ms",
                            "forward CPU ms", "interior error", "whole-image error"], table_rows)
    run_note = (f"run time {time.perf_counter() - t0:.0f} s" if from_log is None else
                f"table redrawn from the logs of the runs ({from_log})")
    run_note += os.environ.get("SVBLUR_POLAR_NOTE", "")  # what a combined table should say about its runs
    kind = os.environ.get("SVBLUR_POLAR_REFERENCE", "pixels")
    ref_note = (
        "Real-ray reference (`SVBLUR_POLAR_REFERENCE=rings`): a converged polar field, rings every "
        f"{RING_REFERENCE['spacing_px']} px, up to {RING_REFERENCE['sectors']} sectors, each ring traced through a "
        f"{RING_REFERENCE['rays'][0]} x {RING_REFERENCE['rays'][1]} pupil, float64, K + 4, distortion inside the "
        "kernels, zero boundary (its own error, against per-pixel traced kernels: docs/field.md). "
        if kind == "rings" else
        "Real-ray reference (`svblur.field.per_pixel_real_ray_blur`): every source pixel blurred by its own "
        "real-ray kernel (distortion inside the kernel, zero boundary, K + 4), traced from that pixel through a "
        "dense Gauss-Legendre pupil (" + ", ".join(
            f"{info['scene']['name']} {info['noise']['rays'][0]} x {info['noise']['rays'][1]}"
            for _, info in results if info.get("noise")) + ") and splatted as traced (not `real_ray_kernel`, "
        "whose ray-map noise the Cartesian grid shares); one trace per pixel of the octant of the centred image, "
        "mirrored and transposed to the rest (exact). Independent of both layouts: no node grid, ray map or "
        "rotation. Its own noise: the same reference at two coarser pupils (each lens's line below). ")
    md = "\n".join([
        "## Polar field against the Cartesian grid on real-ray lenses (`scripts/accuracy_vs_time.py`)",
        "",
        f"{env_line()}; {f'{size}² images' if from_log is None else 'image sizes per lens below'}, {run_note}.",
        "",
        ref_note,
        "For the Seidel camera every source pixel blurred by its own Gaussian kernel (`per_pixel_blur`). "
        "Both layouts: `model=\"real_rays\"` (Seidel camera: `\"gaussian\"`), "
        "`distortion=\"kernel\"`, the same K, float32. Cartesian: `PSFField(grid=g)` (kernel evaluations = the "
        "octant of the grid). Polar: `PSFField(layout=\"polar\", n_radii=n, sectors=32)` (the default: Keys' cubic "
        "interpolation over radius; kernel evaluations = n, one real-ray trace per ring whose rays are rotated to "
        "every sector before they are splatted), and two variants: at most 8 sectors (fewer operator terms) and "
        "`radial=\"linear\"` (the hats over radius). Errors: relative L2 over the interior (1/8 of the side left "
        "out: the issue's measure) and over the whole image (with the corners, where the PSF rotates fastest and "
        "the Cartesian grid holds its outermost kernels constant over half a cell). Times: CPU time of the one "
        f"torch thread (build: the faster of two after a warm-up build; forward: median), {load_note}.",
        "",
        *lines,
        "",
        table,
        "",
        "![polar vs cartesian](figures/accuracy_vs_time_polar.png)",
    ])
    print("\n" + "\n".join(lines))
    if write:
        write_section("accuracy_polar", md)
        plot_polar(results, POLAR_FIGURE)
        print(f"wrote docs/benchmarks.md (section 'accuracy_polar') and {POLAR_FIGURE.relative_to(ROOT)}")
    return md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run); writes nothing unless --write")
    ap.add_argument("--size", type=int, default=None, help="crop side in pixels (default 128, quick 48)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true", help="write docs even with --quick")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--diffraction-only", action="store_true", help="only the wave-optics part")
    ap.add_argument("--polar-only", action="store_true", help="only the polar-vs-Cartesian part (real-ray lenses)")
    ap.add_argument("--reference-cache", default=None, help="folder to keep/reuse the per-pixel real-ray references")
    ap.add_argument("--polar-from-log", default=None,
                    help="redraw the polar table/plot from runs' printed logs (comma-separated)")
    ap.add_argument("--reference-workers", type=int, default=1,
                    help="polar part: processes tracing the per-pixel real-ray references (default 1)")
    ap.add_argument("--reference-only", action="store_true",
                    help="polar part: compute (or load) the references and their noise, then stop")
    args = ap.parse_args(argv)
    size = args.size or (48 if args.quick else 128)
    write = (not args.quick or args.write) and not args.no_write
    if args.diffraction_only:
        run_wave(args.quick, args.repeats, write)
        return 0
    if args.polar_only:
        run_polar(args.quick, args.repeats, write, args.size, args.reference_cache, args.polar_from_log,
                  args.reference_only, args.reference_workers)
        return 0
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
    run_wave(args.quick, args.repeats, write)
    run_polar(args.quick, args.repeats, write, cache_dir=args.reference_cache)
    print(f"total {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
