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
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchtools import env_line, markdown_table, sync, write_section  # noqa: E402
from real_rays_bench import real_rays_section  # noqa: E402  (RAYS' section, scripts/real_rays_bench.py)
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


# --------------------------------------------------------------------------- diffraction (DIFFRACTION helper)
def diffraction_section(small: bool, repeats: int) -> str:
    """Wave-optics kernels: one 31×31 kernel on one core, batching, and an 8×8 field against the operator.

    * a 31×31 ``model="diffraction"`` kernel of the Table 2 camera at 128 pupil samples (the issue's
      budget: ≤ 20 ms on one core), and at the sampling rules' own choice, for Q = λN/p of 0.5, 1, 2;
      the rays and gaussian kernels of the same point beside it;
    * 64 nodes × 3 wavelengths in one batched call against a Python loop over them;
    * an 8×8 ``PSFField(model="diffraction")`` (symmetry on) at 1024² against two operator forwards
      of the same image (the issue's budget: ≤ 2 forwards).
    """
    from svblur import PSFField
    from svblur.psf.diffraction import diffraction_kernel

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        lens = presets.single_lens_camera(defocus=-0.084)
        lam = 550e-6
        lam_n = lam * float(lens.f_number)
        rows = []
        for q in (0.5, 1.0, 2.0):
            p = lam_n / q
            _, info = diffraction_kernel(lens, 0.3, 0.2, p, 31, wavelength=lam, return_info=True)
            fns = {
                "n=128": lambda p=p: diffraction_kernel(lens, 0.3, 0.2, p, 31, wavelength=lam, pupil_samples=128,
                                                        dtype=torch.float32),
                "auto": lambda p=p: diffraction_kernel(lens, 0.3, 0.2, p, 31, wavelength=lam, dtype=torch.float32),
                "rays": lambda p=p: psf_kernel(lens, 0.3, 0.2, p, 31, model="rays", dtype=torch.float32),
                "gaussian": lambda p=p: psf_kernel(lens, 0.3, 0.2, p, 31, dtype=torch.float32),
            }
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t = interleaved(fns, max(repeats, 5))
            rows.append([f"Q = {q:g}", 1e3 * t["n=128"], f"{1e3 * t['auto']:.3g} (n={info.pupil_samples}, "
                         f"s={info.supersample})", 1e3 * t["rays"], 1e3 * t["gaussian"]])
        t1 = markdown_table(["31×31 kernel, 1 core, float32", "diffraction n=128 (ms)", "diffraction, rules' n (ms)",
                             "rays (ms)", "gaussian (ms)"], rows)
        # batched over nodes and wavelengths against a loop
        nodes = 16 if small else 64
        xs = torch.linspace(-0.3, 0.3, nodes, dtype=torch.float64)
        lams = torch.tensor([450e-6, 550e-6, 650e-6], dtype=torch.float64)[:, None]
        p = lam_n
        kw = dict(pupil_samples=96, supersample=4, dtype=torch.float32)

        def loop() -> list:
            return [diffraction_kernel(lens, float(xv), 0.1, p, 31, wavelength=float(lv), **kw)
                    for lv in lams[:, 0] for xv in xs]

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tb = interleaved({"batched": lambda: diffraction_kernel(lens, xs, 0.1, p, 31, wavelength=lams, **kw),
                              "loop": loop}, max(1, repeats // 2))
        # 8×8 field at 1024² against the operator forward
        size = 256 if small else 1024
        pitch = 640 * 1.4e-3 / size
        img = torch.rand(1, 1, size, size, generator=torch.Generator().manual_seed(0))
        build = []
        for _ in range(max(1, repeats // 2)):
            t0 = time.perf_counter()
            field = PSFField(lens, (size, size), pitch, grid=(8, 8), kernel_size=31, model="diffraction",
                             wavelength=lam)
            build.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        full = PSFField(lens, (size, size), pitch, grid=(8, 8), kernel_size=31, model="diffraction", wavelength=lam,
                        symmetry="none")
        t_full = time.perf_counter() - t0
        op = field.operator()
        op(img)
        fwd = interleaved({"forward": lambda: op(img)}, max(3, repeats))["forward"]
        tb_build = statistics.median(build)
        t_pr, npts_pr = _prescription_pupil_timing(small, repeats)
    finally:
        torch.set_num_threads(threads)
    text = (
        f"### Diffraction kernels (model=\"diffraction\"), one core\n\n{env_line()} (set to 1 thread). Interleaved "
        "medians; Table 2 camera lens (`single_lens_camera(defocus=-0.084)`) at field (0.3, 0.2) mm, λ = 550 nm, "
        "pixel pitch λN/Q.\n\n" + t1 + "\n\n"
        f"Batched: {nodes} nodes × 3 wavelengths in one call {tb['batched']:.3g} s, a Python loop over the same "
        f"{3 * nodes} kernels {tb['loop']:.3g} s ({tb['loop'] / tb['batched']:.2f}× slower; n = 96, s = 4 forced).\n\n"
        f"8×8 field at {size}², K = 31, Q = {lam_n / pitch:.2f}: built in {tb_build:.3g} s "
        f"({field.n_kernels_computed} kernels computed, symmetry {field.symmetry_used}); one operator forward "
        f"{fwd:.3g} s; build = {tb_build / fwd:.2f} forwards (budget ≤ 2). Without the symmetry (all "
        f"{full.n_kernels_computed} node kernels): {t_full:.3g} s = {t_full / fwd:.2f} forwards.\n\n"
        f"Prescription (Cooke triplet, its 3 wavelengths, {npts_pr} field points, K = 31, 4 µm pixels): the real "
        f"pupils from one batched trace {t_pr['batched']:.3g} s, traced cell by cell per field point and "
        f"wavelength (`exact=True`, the reference) {t_pr['exact']:.3g} s ({t_pr['exact'] / t_pr['batched']:.2f}× "
        "slower)."
    )
    return text


def _prescription_pupil_timing(small: bool, repeats: int) -> tuple[dict, int]:
    """Real-pupil kernels of the Cooke triplet: the batched trace against the cell-by-cell reference."""
    from svblur.psf.diffraction import pupil_kernel
    from svblur.psf.real_pupil import prescription_pupils

    pr = presets.cooke_triplet()
    npts = 2 if small else 4
    ys = torch.linspace(0.0, 15.0, npts, dtype=torch.float64)

    def kernels(exact: bool) -> torch.Tensor:
        build, probe, lam, ww, _ = prescription_pupils(pr, torch.zeros_like(ys), ys, exact=exact)
        lam_e = lam.expand(ww.shape)[..., None]
        return pupil_kernel(probe, lam_e, torch.ones_like(lam_e), torch.tensor(0.004, dtype=torch.float64), 31,
                            resample=build)[0]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return interleaved({"batched": lambda: kernels(False), "exact": lambda: kernels(True)},
                           max(1, repeats // 2)), npts


# --------------------------------------------------------------------------- what one kernel costs (issue 23)
#: Issue 23's targets (ms, one thread, 31×31): per kernel in a batch, and single call minus its share.
_COST_TARGETS = {"Lens gaussian": (None, 2.0), "Lens diffraction": (None, None), "Cooke real_rays": (5.0, None),
                 "Cooke diffraction": (20.0, None)}


def _cost_run(tree: Path, repeats: int, cases: list[str] | None = None) -> dict:
    import json
    import os
    import subprocess

    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(Path(__file__).with_name("_kernel_cost_worker.py")), str(repeats)]
                         + ([",".join(cases)] if cases else []),
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def kernel_cost_section(parents: list[str] | str | None, rounds: int = 2, repeats: int = 5,
                        cases: list[str] | None = None) -> str:
    """Per model and optics: one 31×31 kernel alone, and per kernel in a batch, for this tree and
    (side by side, alternating subprocesses) each parent tree (``label=path`` or a path); the thread's
    CPU time, medians."""
    if isinstance(parents, str):
        parents = [parents]
    trees = {"this": Path(__file__).resolve().parents[1]}
    for spec in parents or []:
        label, _, path = spec.rpartition("=")
        path_t = Path(path).resolve()
        trees[label or path_t.name] = path_t
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(rounds):
        for k, t in trees.items():
            runs[k].append(_cost_run(t, repeats, cases))
    med = {k: {case: {f: statistics.median(r[case][f] for r in v) for f in ("single", "batch")}
               for case in v[0]} for k, v in runs.items()}
    others = [k for k in trees if k != "this"]
    rows = []
    for case, cur in med["this"].items():
        n = runs["this"][0][case]["n"]
        per = 1e3 * cur["batch"] / n
        single = 1e3 * cur["single"]
        row = [case, n, per, single, single - per]
        for k in others:
            par = med[k][case]
            row += [1e3 * par["batch"] / n, 1e3 * par["single"]]
        tb, ts = _COST_TARGETS.get(case, (None, None))
        met = [(f"batch ≤ {tb:g}", per <= tb) if tb else None, (f"single ≤ {ts:g}", single <= ts) if ts else None,
               ("single ≤ share + 2", single - per <= 2.0)]
        row.append("; ".join(f"{t}: {'met' if ok else 'NOT met'}" for t, ok in (m for m in met if m)))
        rows.append(row)
    head = ["kernel", "batch", "per kernel in the batch (ms)", "one call alone (ms)", "alone − share (ms)"]
    for k in others:
        head += [f"{k}: per kernel (ms)", f"{k}: alone (ms)"]
    head.append("issue 23 target")
    samp = runs["this"][0].get("Cooke diffraction", {}).get("sampling", "")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        "### What one 31×31 kernel costs, per model and optics (issue 23)\n\n"
        f"{env_line()} (1 thread in each worker), load average {load:.1f} at the end. CPU time of the thread "
        f"(`time.process_time`), medians of {repeats} calls or more (0.3 s of CPU time) after a warm-up, {rounds} "
        "alternating rounds of "
        "subprocesses per tree" + (" (" + ", ".join(f"`{k}` = {trees[k].name}" for k in others) + ")" if others
                                   else "") + ". Lens = `single_lens_camera(defocus="
        "-0.084)` at 4 µm pixels; Cooke = `cooke_triplet()` with its 3 wavelengths (real rays on the 1024² sensor's "
        f"pitch, diffraction at 4 µm pixels, {samp}). Batches: field points along the diagonal. *New point*: a fresh "
        "random field point every call (16 for the batch), so no kept aim of its own; *new lens*: a fresh scaled copy "
        "of the triplet every call (its ray system, paraxial data and aim built anew).\n\n"
        + markdown_table(head, rows)
    )


def _contenders(lens, xx, yy, pitch, K, wavelength, kw) -> dict:
    """The kernel builders timed side by side, bound to one lens and grid of field points."""
    return {
        "adaptive": lambda: psf_kernel(lens, xx, yy, pitch, K, **kw),
        "s=8 full": lambda: _full_s8(lens, xx, yy, pitch, K, wavelength, torch.float32),
        "point": lambda: _point_sampled(lens, xx, yy, pitch, K, wavelength),
        "skew_normal": lambda: psf_kernel(lens, xx, yy, pitch, K, model="skew_normal", **kw),
    }


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="4×32 grid instead of 32×256")
    ap.add_argument("--diffraction-only", action="store_true", help="only the diffraction section")
    ap.add_argument("--real-rays-only", action="store_true", help="only the real-ray field section")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kernel-cost", action="store_true", help="only the per-model kernel cost table (issue 23)")
    ap.add_argument("--parent", action="append", default=None,
                    help="a checkout of the code before (e.g. a git worktree) to time beside, as PATH or LABEL=PATH; "
                         "may be given more than once")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    ap.add_argument("--cases", default=None,
                    help="--kernel-cost: comma-separated rows of _kernel_cost_worker.py to time (default all)")
    args = ap.parse_args(argv)
    if args.kernel_cost:
        text = kernel_cost_section(args.parent, rounds=2 if args.small else 3, repeats=max(3, args.repeats),
                                   cases=args.cases.split(",") if args.cases else None)
        print(text)
        if not args.no_write and not args.cases:  # the section holds every row
            write_section("bench_psf_kernel_cost", text)
        return text
    if args.real_rays_only:
        text = real_rays_section(args.small, args.repeats)
        print(text)
        if not args.no_write and not args.small:
            write_section("bench_psf_kernel_real_rays", text)
        return text
    if args.diffraction_only:
        text = diffraction_section(args.small, args.repeats)
        print(text)
        if not args.no_write and not args.small:
            write_section("bench_psf_kernel_diffraction", text)
        return text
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
        fns = _contenders(lens, xx, yy, s.pixel_pitch, K, s.wavelength, kw)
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
    dtext = diffraction_section(args.small, args.repeats)
    print(dtext)
    if not args.no_write and not args.small:
        write_section("bench_psf_kernel_diffraction", dtext)
    rtext = real_rays_section(args.small, args.repeats)
    print(rtext)
    if not args.no_write and not args.small:
        write_section("bench_psf_kernel_real_rays", rtext)
    return text + "\n\n" + dtext + "\n\n" + rtext


if __name__ == "__main__":
    main()
