"""Benchmark: svblur's non-blind solvers on the spatially varying blur of a preset lens.

Run (deepinv lives in its own venv; without it its column is skipped and the table says so):

    PYTHONPATH=. ../bench-venv/bin/python scripts/bench_deconv.py --quick   # 256², ~8 min on 2 shared cores
    PYTHONPATH=. ../bench-venv/bin/python scripts/bench_deconv.py           # 512², several times longer
    .venv/bin/python scripts/bench_deconv.py --quick                           # no deepinv column

Setup (all in float32, on the CPU unless CUDA is present):
- Lens: ``svblur.presets.single_lens_camera(defocus=-0.05)``; the image spans the sensor's
  field of view (pixel pitch 3.5 µm at 256², 1.75 µm at 512²), so the blur grows from the
  centre (spherical aberration) to the corners (coma, astigmatism, field curvature).
- Data: ``PSFField(grid=16)`` Gaussian-model kernels (kernel size from
  ``suggest_field_settings``), ``SpatiallyVaryingBlur`` with a zero boundary; the distortion
  warp is left out (restorers undo the blur only). Noise: Gaussian σ = 0.01 (all three
  images), σ = 0.03 and Poisson at 1000 photons for white (camera).
- Restorers with the SAME operator: svblur TV (FISTA), CG (gradient penalty), RL; deepinv PGD
  with its TVPrior on a deepinv ``LinearPhysics`` wrapping the same operator (same 1/‖A‖²
  step, same number of outer iterations; its TV prox capped at 20 inner iterations: its
  default, 1000, is far slower). With the centre PSF only: scikit-image
  ``richardson_lucy``, ``wiener``, ``unsupervised_wiener``.
- Tuning: each restorer gets a grid of 3 values of its one parameter around a common rule,
  chosen by PSNR on camera, then used unchanged on astronaut and coffee.
  ``unsupervised_wiener`` estimates its own parameters (one run).
- Fig. 12 of the paper: the σ = 0.01 camera data restored by TV with fields of grid 1×1, 2×2,
  4×4, 8×8 and the data's own 16×16 field (the per-pixel stand-in: node spacing 16 px at 256²,
  32 px at 512², where the bilinear interpolation of the moments is within the
  ``suggest_field_settings`` tolerance); cost per operator application and PSNR.
- Times: wall clock of one solve, the operator norm (computed once per operator, passed to
  both svblur TV and deepinv) excluded; all in one process, interleaved by image.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import svblur  # noqa: E402
from _benchtools import env_line, markdown_table, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.deconvolution import conjugate_gradient, richardson_lucy, total_variation  # noqa: E402
from svblur.operator import operator_norm  # noqa: E402

try:
    import deepinv  # noqa: F401
    from deepinv.optim import PGD
    from deepinv.optim.data_fidelity import L2
    from deepinv.optim.prior import TVPrior

    HAVE_DEEPINV = True
except Exception:  # noqa: BLE001 - any import failure means: skip the column
    HAVE_DEEPINV = False

from skimage import color, data, transform  # noqa: E402
from skimage.metrics import peak_signal_noise_ratio, structural_similarity  # noqa: E402
from skimage.restoration import richardson_lucy as sk_rl  # noqa: E402
from skimage.restoration import unsupervised_wiener, wiener  # noqa: E402

N_ITER = 30  # outer iterations of TV (svblur and deepinv alike) and CG's cap
RL_ITERS = (15, 40, 100)  # svblur RL (one run, iterates kept)
SK_RL_ITERS = (2, 5, 15)  # skimage RL with the centre PSF gets worse after a few iterations
TIMING_ITERS = (6, 10, 30)  # svblur TV iteration counts timed against deepinv's 30
TIMING_REPEATS = 3
FAST_ITER = 10  # "svblur TV, fast": FISTA stopped at a third of the iterations, same weight


def load_images(size: int) -> dict[str, np.ndarray]:
    cof = color.rgb2gray(data.coffee())
    h, w = cof.shape
    cof = cof[:, (w - h) // 2 : (w - h) // 2 + h]
    imgs = {"camera": data.camera() / 255.0, "astronaut": color.rgb2gray(data.astronaut()), "coffee": cof}
    return {k: transform.resize(v, (size, size), anti_aliasing=True).astype(np.float32) for k, v in imgs.items()}


def metrics(x: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    x = np.clip(x, 0, 1).astype(np.float64)
    return peak_signal_noise_ratio(ref, x, data_range=1.0), structural_similarity(ref, x, data_range=1.0)


def t2n(t: torch.Tensor) -> np.ndarray:
    return t.detach().reshape(t.shape[-2:]).cpu().numpy()


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


class Bench:
    """The benchmark's problem (lens, fields, operators, data) and its stages, one method each."""

    def __init__(self, size: int, quick: bool) -> None:
        self.size, self.quick = size, quick
        self.pitch = 3.5e-3 * 256 / size
        lens = presets.single_lens_camera(defocus=-0.05)
        self.K = svblur.suggest_field_settings(lens, (size, size), self.pitch).kernel_size
        fields = {g: svblur.PSFField(lens, (size, size), self.pitch, grid=g, kernel_size=self.K)
                  for g in (1, 2, 4, 8, 16)}
        self.ops = {g: f.operator() for g, f in fields.items()}
        self.op = self.ops[16]
        self.shape = (1, 1, size, size)
        self.gen = torch.Generator().manual_seed(0)
        self.op_norm = {g: 1.02 * operator_norm(o, self.shape, n_iter=30, tol=1e-4, generator=self.gen)
                        for g, o in self.ops.items()}
        self.L = self.op_norm[16]
        self.centre_psf = fields[1].kernels.reshape(self.K, self.K).double().numpy()
        self.images = load_images(size)
        self.t_start = time.perf_counter()
        self.cases: list[tuple[str, str]] = ([("gauss 0.01", n) for n in self.images]
                                             + [("gauss 0.03", "camera"), ("poisson 1000", "camera")])
        self.data_y = self.make_data()
        self.results: dict[tuple[str, str, str], tuple[float, float, float, object]] = {}
        self.tuned: dict[tuple[str, str], object] = {}
        self.timing: dict[str, list[float]] = {}
        self.psnr_of: dict[str, float] = {}

    # ---- data ------------------------------------------------------------------------------
    def make_data(self) -> dict[tuple[str, str], torch.Tensor]:
        data_y = {}
        for noise, name in self.cases:
            x = torch.from_numpy(self.images[name])[None, None]
            clean = self.op(x)
            if noise.startswith("gauss"):
                s = float(noise.split()[1])
                data_y[(noise, name)] = clean + s * torch.randn(clean.shape, generator=self.gen)
            else:
                peak = float(noise.split()[1])
                data_y[(noise, name)] = torch.poisson(clean.clamp_min(0) * peak, generator=self.gen) / peak
        return data_y

    @staticmethod
    def sigma_of(noise: str, y: torch.Tensor) -> float:
        if noise.startswith("gauss"):
            return float(noise.split()[1])
        return float(svblur.deconvolution.estimate_noise_sigma(y))

    # ---- restorers: run(y, value, sigma) -> image --------------------------------------------
    def tv_run(self, y, lam, s, o=None, norm=None):
        o = self.op if o is None else o
        return total_variation(y, o, weight=lam, n_iter=N_ITER, tol=0.0, op_norm=self.L if norm is None else norm).image

    def tv_fast_run(self, y, lam, s):
        return total_variation(y, self.op, weight=lam, n_iter=FAST_ITER, tol=0.0, op_norm=self.L).image

    def cg_run(self, y, lam, s):
        return conjugate_gradient(y, self.op, weight=lam, penalty="gradient", n_iter=N_ITER, tol=1e-4).image

    def rl_grid_run(self, y, values):
        """One RL run of max(values) iterations; the iterates at each value of the grid
        (RL's parameter is its iteration count), each with the time it took to get there."""
        snaps, t0 = {}, time.perf_counter()

        def keep(k, xk, info):
            if k + 1 in values:
                snaps[k + 1] = (xk.clone(), time.perf_counter() - t0)

        richardson_lucy(y.clamp_min(0), self.op, n_iter=max(values), tol=0.0, callback=keep)
        return snaps

    def rl_run(self, y, n, s):
        return richardson_lucy(y.clamp_min(0), self.op, n_iter=n, tol=0.0).image

    def sk_rl_run(self, y, n, s):
        return torch.from_numpy(sk_rl(t2n(y).astype(np.float64).clip(0), self.centre_psf, num_iter=n, clip=False))

    def sk_wiener_run(self, y, b, s):
        return torch.from_numpy(wiener(t2n(y).astype(np.float64), self.centre_psf, b, clip=False))

    def sk_uwiener_run(self, y, _, s):
        return torch.from_numpy(unsupervised_wiener(t2n(y).astype(np.float64), self.centre_psf, clip=False,
                                                    rng=0)[0])

    def dinv_run(self, y, lam, s):
        physics = self.op.to_deepinv()
        model = PGD(data_fidelity=L2(), prior=TVPrior(n_it_max=20), lambda_reg=lam, stepsize=1.0 / self.L**2,
                    max_iter=N_ITER, early_stop=False)
        with torch.no_grad():
            return model(y, physics)

    def restorers(self) -> dict:
        """name -> (grid of parameter values from sigma, run, parameter name)."""
        out = {
            "svblur TV (FISTA)": (lambda s: [0.04 * s, 0.1 * s, 0.25 * s], self.tv_run, "weight"),
            "svblur TV (FISTA, fast)": (None, self.tv_fast_run, "weight"),
            "svblur CG (gradient)": (lambda s: [10 * s * s, 30 * s * s, 100 * s * s], self.cg_run, "weight"),
            "svblur RL": (lambda s: list(RL_ITERS), self.rl_run, "n_iter"),
            "skimage RL (centre PSF)": (lambda s: list(SK_RL_ITERS), self.sk_rl_run, "num_iter"),
            "skimage wiener (centre PSF)": (lambda s: [100 * s * s, 300 * s * s, 1000 * s * s], self.sk_wiener_run,
                                            "balance"),
            "skimage unsup. wiener (centre PSF)": (lambda s: [None], self.sk_uwiener_run, "-"),
        }
        if HAVE_DEEPINV:
            out["deepinv PGD-TV"] = (lambda s: [0.04 * s, 0.1 * s, 0.25 * s], self.dinv_run, "lambda")
        return out

    # ---- stages ------------------------------------------------------------------------------
    def tune_and_run(self, restorers: dict) -> None:
        """Each restorer on each case: its parameter grid on camera, the tuned value elsewhere."""
        for noise in ("gauss 0.01", "gauss 0.03", "poisson 1000"):
            names = [n for (nz, n) in self.cases if nz == noise]
            for rname, (grid_fn, run, pname) in restorers.items():
                if rname in ("deepinv PGD-TV", "svblur TV (FISTA, fast)") and noise != "gauss 0.01":
                    continue  # the target compares at sigma = 0.01 only; saves time
                for name in names:  # camera first: it tunes
                    best = self.best_of(noise, name, rname, grid_fn, run)
                    if name == "camera":
                        self.tuned[(rname, noise)] = best[3]
                    self.results[(noise, name, rname)] = best
                    print(f"{noise:13s} {name:9s} {rname:36s} {pname}={best[3]!s:.8} PSNR {best[0]:.2f} "
                          f"SSIM {best[1]:.3f} {best[2]:.2f}s  [{time.perf_counter() - self.t_start:.0f}s]", flush=True)

    def best_of(self, noise: str, name: str, rname: str, grid_fn, run) -> tuple[float, float, float, object]:
        y = self.data_y[(noise, name)]
        s = self.sigma_of(noise, y)
        if grid_fn is None:  # reuses the weight tuned for full TV: no grid of its own
            values = [self.tuned[("svblur TV (FISTA)", noise)]]
        else:
            values = grid_fn(s) if name == "camera" else [self.tuned[(rname, noise)]]
        if run == self.rl_run:
            outs = self.rl_grid_run(y, values)
        else:
            outs = {v: timed(lambda v=v: run(y, v, s)) for v in values}
        best = None
        for v, (img, dt) in outs.items():
            p, q = metrics(t2n(torch.as_tensor(img)), self.images[name])
            if best is None or p > best[0]:
                best = (p, q, dt, v)
        assert best is not None
        return best

    def side_by_side(self) -> None:
        """svblur TV at a few iteration counts and deepinv PGD-TV, interleaved (one of each per round)."""
        y = self.data_y[("gauss 0.01", "camera")]
        lam_tv = self.tuned[("svblur TV (FISTA)", "gauss 0.01")]
        contenders = {f"svblur TV, {k} it": (lambda k=k: total_variation(y, self.op, weight=lam_tv, n_iter=k, tol=0.0,
                                                                         op_norm=self.L).image)
                      for k in TIMING_ITERS}
        if HAVE_DEEPINV:
            lam_d = self.tuned[("deepinv PGD-TV", "gauss 0.01")]
            contenders[f"deepinv PGD-TV, {N_ITER} it"] = lambda: self.dinv_run(y, lam_d, 0.01)
        for _ in range(TIMING_REPEATS):
            for cname, fn in contenders.items():
                img, dt = timed(fn)
                self.timing.setdefault(cname, []).append(dt)
                self.psnr_of[cname] = metrics(t2n(torch.as_tensor(img)), self.images["camera"])[0]
        print("timing", {k: [round(t, 2) for t in v] for k, v in self.timing.items()}, flush=True)

    def tables(self, restorers: dict) -> list[str]:
        out = [f"### Non-blind deconvolution ({self.size}², {'quick' if self.quick else 'full'} run)", "",
               env_line(), "",
               f"single_lens_camera(defocus=-0.05), pixel pitch {self.pitch * 1000:.3g} µm (full field of view), "
               f"Gaussian-model field 16×16, kernel {self.K} px, zero boundary. PSNR/SSIM on the whole image "
               f"(clipped to [0, 1]); time = one solve ({N_ITER} outer iterations for TV/PGD/CG cap); "
               "parameters tuned on camera by a 3-value grid and reused on the other images. "
               + ("" if HAVE_DEEPINV else "**deepinv not installed: its column is skipped.**"), ""]
        for noise in ("gauss 0.01", "gauss 0.03", "poisson 1000"):
            names = [n for (nz, n) in self.cases if nz == noise]
            hdr = ["restorer", "param"] + [f"{n} PSNR / SSIM" for n in names] + ["time (s, median)"]
            rows = []
            for rname in restorers:
                if (noise, names[0], rname) not in self.results:
                    continue
                r = [self.results[(noise, n, rname)] for n in names]
                rows.append([rname, f"{restorers[rname][2]}={r[0][3]!s:.8}"] + [f"{a[0]:.2f} / {a[1]:.3f}" for a in r]
                            + [float(np.median([a[2] for a in r]))])
            blurred = [metrics(t2n(self.data_y[(noise, n)]), self.images[n]) for n in names]
            rows.append(["(blurred data)", "-"] + [f"{a[0]:.2f} / {a[1]:.3f}" for a in blurred] + ["-"])
            out += [f"**{noise}**", "", markdown_table(hdr, rows), ""]
        return out + self.target_lines(restorers) + [""]

    def mean(self, rname: str, i: int) -> float:
        return float(np.mean([self.results[("gauss 0.01", n, rname)][i] for n in self.images]))

    def target_lines(self, restorers: dict) -> list[str]:
        """The targets at σ = 0.01: gain over the best centre-PSF restorer; PSNR and time against deepinv."""
        mean = self.mean
        centre = max((r for r in restorers if "centre PSF" in r), key=lambda r: mean(r, 0))
        ours = max((r for r in restorers if r.startswith("svblur")), key=lambda r: mean(r, 0))
        lines = [f"Target at σ = 0.01 (mean over the 3 images): best svblur = {ours} {mean(ours, 0):.2f} dB; "
                 f"best centre-PSF = {centre} {mean(centre, 0):.2f} dB; "
                 f"gain **{mean(ours, 0) - mean(centre, 0):+.2f} dB** (target +1.5)."]
        if not HAVE_DEEPINV:
            return lines
        dname = f"deepinv PGD-TV, {N_ITER} it"
        t_d = float(np.median(self.timing[dname]))
        trows = [[c, f"{self.psnr_of[c]:.2f}", float(np.median(v)), float(np.median(v)) / t_d]
                 for c, v in self.timing.items()]
        lines += ["", f"Side by side (camera, σ = 0.01, tuned weights, {TIMING_REPEATS} interleaved repeats, median):",
                  "", markdown_table(["solver", "PSNR (dB)", "time (s)", "time / deepinv"], trows), ""]
        ok = [c for c in self.timing
              if c != dname and self.psnr_of[c] >= self.psnr_of[dname] and np.median(self.timing[c]) <= t_d / 3]
        lines.append("Target (PSNR ≥ deepinv PGD-TV's at ≤ 1/3 of its time): "
                     + (f"**met** by {', '.join(ok)}." if ok else "**missed** (see the table)."))
        lines.append(f"Mean over the 3 images at σ = 0.01: svblur TV {N_ITER} it "
                     f"{mean('svblur TV (FISTA)', 0):.2f} dB, {FAST_ITER} it {mean('svblur TV (FISTA, fast)', 0):.2f} "
                     f"dB, deepinv PGD-TV {N_ITER} it {mean('deepinv PGD-TV', 0):.2f} dB.")
        return lines

    def fig12(self) -> list[str]:
        """Paper Fig. 12: the σ = 0.01 camera data restored with fields of 1 to 16×16 nodes."""
        y = self.data_y[("gauss 0.01", "camera")]
        lam = self.tuned[("svblur TV (FISTA)", "gauss 0.01")]
        rows = []
        x1 = torch.randn(self.shape, generator=self.gen)
        for g, o in self.ops.items():
            o(x1)
            _, t_op = timed(lambda o=o: (o(x1), o.adjoint(x1)))
            img, dt = timed(lambda o=o, g=g: self.tv_run(y, lam, 0.01, o=o, norm=self.op_norm[g]))
            p, q = metrics(t2n(img), self.images["camera"])
            rows.append([f"{g}×{g}" + (" (data model)" if g == 16 else ""), o.chosen_method(self.shape), 1000 * t_op,
                         dt, f"{p:.2f}", f"{q:.3f}"])
            print("fig12", rows[-1], flush=True)
        return ["**Paper Fig. 12: restoring with fields of 1, 4, 16, 64 regions and the fine (per-pixel stand-in) "
                "16×16 field** (camera, σ = 0.01, svblur TV at the tuned weight)", "",
                markdown_table(["field grid", "operator path", "A + Aᵀ (ms)", "solve (s)", "PSNR", "SSIM"], rows), "",
                f"Total benchmark time {time.perf_counter() - self.t_start:.0f} s."]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="256² instead of 512²")
    ap.add_argument("--size", type=int, default=None, help="override the image size (smoke tests)")
    ap.add_argument("--no-write", action="store_true", help="print only, do not update docs/benchmarks.md")
    args = ap.parse_args()
    torch.manual_seed(0)
    size = args.size or (256 if args.quick else 512)
    bench = Bench(size, args.quick)
    print(env_line())
    print(f"{size}², kernel {bench.K}, data field 16x16, deepinv {'yes' if HAVE_DEEPINV else 'NOT installed'}")
    restorers = bench.restorers()
    bench.tune_and_run(restorers)
    bench.side_by_side()
    md = "\n".join(bench.tables(restorers) + bench.fig12())
    print(md)
    if not args.no_write:
        # the quick and the full run keep separate sections, so both can stand in the file
        write_section("deconvolution" if size == 256 else f"deconvolution-{size}", md)


if __name__ == "__main__":
    main()
