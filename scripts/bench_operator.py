"""Benchmark of svblur's spatially varying blur operator (issue 3).

Forward and adjoint at 512², 1024², 2048², grids 4/8/16, K = 15/31/63, against

* the physical floor: one spatially invariant FFT convolution of the same image with one K×K
  kernel (zero boundary, FFT size rounded up to a fast 2^a·3^b·5^c size, kernel spectrum
  precomputed, exactly as svblur caches its node spectra);
* deepinv ``SpaceVaryingBlur`` (product convolution, windows on the input = the scatter
  model; given svblur's exact bilinear windows it computes the same operator) and
  ``TiledSpaceVaryingBlur`` (tiles blended with bump windows, "valid" output), when
  deepinv imports;
* pylops ``NonStationaryConvolve2D`` (per-pixel bilinear interpolation of the filters,
  scatter; it needs integer node positions, so the nodes are rounded), when pylops imports;
* a per-pixel gather with ``F.unfold`` (the PSF of the *output* pixel: the other product-
  convolution order), where its ``H·W·K²`` buffers fit in memory.

Times are medians of interleaved repeats, reported as ratios to the floor measured in the same
run. Peak memory is the increase of the process's peak resident set (``VmHWM`` in
``/proc/self/status``, reset through ``/proc/self/clear_refs`` after ``malloc_trim``) during one
call, relative to the resident set before it. Errors are relative L2 errors against svblur's
float64 overlap-add, which the script first cross-checks against a direct pixel-by-pixel
scatter on a small image.

Regression column: ``--parent DIR`` loads the package of another checkout (``DIR/svblur``, e.g. a
``git worktree`` of the parent commit) under the name ``svblur_parent`` and times its operator in
the same interleaved loop, so that both versions meet the same load.

Thread configurations (``--configs``, default ``1`` and ``2busy``): ``N`` runs with ``N`` torch
threads; ``Nbusy`` also starts one process that keeps a core busy for the whole configuration
(the case of a data loader or a second job beside the training process): the operator's many
short parallel regions then wait on the busy core, which one large FFT does not.

Page faults (``--faults``): each version (this checkout, and ``--parent``'s) runs each case in a fresh
plain process (no allocator settling, one thread) that calls the forward and the adjoint 12 times
and reports the minor page faults per call (``getrusage().ru_minflt`` around each call) and the best
call, over the last 10 calls; section ``operator-faults`` of docs/benchmarks.md.

Run from the repository root::

    .venv/bin/python scripts/bench_operator.py --quick
    PYTHONPATH=. ../bench-venv/bin/python scripts/bench_operator.py --threads 1   # with deepinv
    .venv/bin/python scripts/bench_operator.py --parent ../operator-parent --no-compare

The table in docs/benchmarks.md comes from the last command (full grid, ~10 minutes on the
2-core development machine; one thread, because the machine is shared and two-thread timings
there are dominated by scheduling noise).
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import importlib.util
import math
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _benchtools import env_line, markdown_table, settle_allocator, sync, write_section  # noqa: E402
from svblur.operator import _overlap_add as _oa  # noqa: E402
from svblur.operator.blur import SpatiallyVaryingBlur  # noqa: E402

try:  # optional comparison libraries (the `bench` extra)
    import deepinv  # noqa: F401
    from deepinv.physics import SpaceVaryingBlur, TiledSpaceVaryingBlur
except Exception:  # noqa: BLE001 - any import failure means "not available"
    SpaceVaryingBlur = TiledSpaceVaryingBlur = None
try:
    import pylops
except Exception:  # noqa: BLE001
    pylops = None


# ----------------------------------------------------------------------------- memory
_LIBC = ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None


def _status_kb(field: str) -> int:
    text = Path("/proc/self/status").read_text()
    return int(re.search(field + r":\s+(\d+)", text).group(1))


def peak_memory_mib(fn, device: torch.device | None = None) -> float:
    """Increase of the peak resident set during ``fn()`` (MiB); NaN where /proc is missing.
    On a GPU: the increase of torch's peak allocated device memory."""
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        out = fn()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated()
        del out
        return max(0, peak - base) / 2**20
    if _LIBC is None or not Path("/proc/self/clear_refs").exists():
        return float("nan")
    gc.collect()
    _LIBC.malloc_trim(0)
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    except OSError:
        return float("nan")
    base = _status_kb("VmRSS")
    out = fn()
    peak = _status_kb("VmHWM")
    del out
    return max(0, peak - base) / 1024


# ----------------------------------------------------------------------------- timing
def interleaved(fns: dict, repeats: int, cpu: dict | None = None) -> dict:
    """Median wall seconds of each callable, timed round-robin (the order rotating) after one warm-up each (a GPU is
    synchronised around every call). With ``cpu`` (a dict) it also receives each callable's
    *minimum thread CPU time* (``time.thread_time``): on a shared machine the wall time counts
    the slices another process took, the calling thread's CPU time does not, and its minimum
    over the repeats is the least disturbed run. It is meaningful for single-threaded work only
    (other threads' CPU time is not counted)."""
    for f in fns.values():
        f()
    sync()
    times = {k: [] for k in fns}
    cpus = {k: [] for k in fns}
    order = list(fns)
    for r in range(repeats):
        # the order rotates each repeat: a callable timed right after the floor's large transforms
        # measured ~4 % slower than the same code timed after another (an A/A run at 512², grid 4)
        for k in order[r % len(order):] + order[: r % len(order)]:
            f = fns[k]
            t0, c0 = time.perf_counter(), time.thread_time()
            f()
            sync()
            times[k].append(time.perf_counter() - t0)
            cpus[k].append(time.thread_time() - c0)
    if cpu is not None:
        cpu.update({k: min(v) for k, v in cpus.items()})
    return {k: statistics.median(v) for k, v in times.items()}


def once(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- test field
def gaussian_field(g: int, k: int, gen: torch.Generator) -> torch.Tensor:
    """A smooth, lens-like field ``[g, g, K, K]``: anisotropic Gaussians that widen and stretch
    radially towards the corners, slightly off-centre, normalised to unit sum."""
    c = (torch.arange(g, dtype=torch.float64) + 0.5) / g * 2 - 1  # node centres in [-1, 1]
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    r = torch.sqrt(xx**2 + yy**2) / math.sqrt(2)
    phi = torch.atan2(yy, xx)
    s_max = k / 6.0
    s_rad = s_max * (0.35 + 0.65 * r)
    s_tan = s_max * (0.35 + 0.25 * r)
    jitter = 1 + 0.05 * torch.rand(g, g, generator=gen, dtype=torch.float64)
    off = torch.arange(k, dtype=torch.float64) - k // 2
    oy, ox = torch.meshgrid(off, off, indexing="ij")
    cx = 0.1 * s_max * r * torch.cos(phi)
    cy = 0.1 * s_max * r * torch.sin(phi)
    dx = ox - cx[..., None, None]
    dy = oy - cy[..., None, None]
    cp, sp = torch.cos(phi)[..., None, None], torch.sin(phi)[..., None, None]
    u = dx * cp + dy * sp
    v = -dx * sp + dy * cp
    ker = torch.exp(-0.5 * ((u / (s_rad * jitter)[..., None, None]) ** 2 + (v / s_tan[..., None, None]) ** 2))
    return (ker / ker.sum((-1, -2), keepdim=True)).float()


def bilinear_windows(n: int, g: int) -> torch.Tensor:
    u = torch.arange(n, dtype=torch.float64)
    return _oa.window_weights(u, _oa.node_positions(n, g), "bilinear", 0.25)  # [g, n]


def interpolate_field(k: torch.Tensor, rows: list[float], cols: list[float], h: int, w: int) -> torch.Tensor:
    """Bilinear interpolation of node kernels ``[gy, gx, K, K]`` at pixel positions."""
    gy, gx = k.shape[:2]
    wy = _oa.window_weights(torch.tensor(rows, dtype=torch.float64), _oa.node_positions(h, gy), "bilinear", 0.25)
    wx = _oa.window_weights(torch.tensor(cols, dtype=torch.float64), _oa.node_positions(w, gx), "bilinear", 0.25)
    return torch.einsum("ai,bj,abkl->ijkl", wy, wx, k.double()).to(k.dtype)  # windows are [node, position]


# ----------------------------------------------------------------------------- references
def direct_scatter(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Zero-boundary y[t] = Σ_s h_s[t − s] x[s], vectorised over pixels (small images only)."""
    h, w = x.shape
    gy, gx, kk, _ = k.shape
    wy = bilinear_windows(h, gy).numpy()
    wx = bilinear_windows(w, gx).numpy()
    psf = np.einsum("ar,bc,abij->rcij", wy, wx, k)  # per-source-pixel PSF [H, W, K, K]
    big = np.zeros((h + kk - 1, w + kk - 1))
    for i in range(kk):
        for j in range(kk):
            big[i : i + h, j : j + w] += psf[:, :, i, j] * x
    c = kk // 2
    return big[c : c + h, c : c + w]


def unfold_gather(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Per-pixel gather y[t] = Σ_o h_t[o] x[t − o] with F.unfold (H·W·K² buffers)."""
    _, _, h, w = x.shape
    gy, gx, kk, _ = k.shape
    wy = bilinear_windows(h, gy).to(x.dtype)
    wx = bilinear_windows(w, gx).to(x.dtype)
    # h_t for every output pixel, as [K², H·W]
    field = torch.einsum("ar,bc,abij->ijrc", wy, wx, k.to(x.dtype)).reshape(kk * kk, h * w)
    c = kk // 2
    # a correlation with the flipped kernel is the convolution; pad so offset 0 is index K//2
    patches = F.unfold(F.pad(x, (kk - 1 - c, c, kk - 1 - c, c)), kk)[0]  # [K², H·W]
    return (patches.flip(0) * field).sum(0).view(1, 1, h, w)


def floor_fn(x: torch.Tensor, k0: torch.Tensor):
    h, w = x.shape[-2:]
    kk = k0.shape[-1]
    ny, nx = _oa._good_size(h + kk - 1), _oa._good_size(w + kk - 1)
    spec = torch.fft.rfft2(k0, s=(ny, nx))
    c = kk // 2

    def run():
        return torch.fft.irfft2(torch.fft.rfft2(x, s=(ny, nx)) * spec, s=(ny, nx))[..., c : c + h, c : c + w]

    return run


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm())


# ----------------------------------------------------------------------------- comparisons
def deepinv_svb(x, k, windows_y, windows_x):
    g = k.shape[0] * k.shape[1]
    mult = (windows_y[:, None, :, None] * windows_x[None, :, None, :]).reshape(1, 1, g, *x.shape[-2:]).float()
    op = SpaceVaryingBlur(filters=k.reshape(1, 1, g, *k.shape[-2:]), multipliers=mult, padding="constant", use_fft=True)
    return op


def deepinv_tiled(x, k):
    h, w = x.shape[-2:]
    g = k.shape[0]
    # g tiles that cover the image exactly (deepinv pads otherwise), overlapping by ~a stride
    stride = h // (g + 1)
    patch = h - (g - 1) * stride
    op = TiledSpaceVaryingBlur(patch_size=(patch, patch), stride=(stride, stride), use_fft=True)
    ny, nx = op.get_num_patches((h, w))
    centres = [i * stride + (patch - 1) / 2 for i in range(ny)]
    ccols = [j * stride + (patch - 1) / 2 for j in range(nx)]
    filt = interpolate_field(k, centres, ccols, h, w).reshape(1, 1, ny * nx, *k.shape[-2:])
    return op, filt


def pylops_op(h, w, k):
    gy, gx = k.shape[:2]
    rows = [int(round(v)) for v in _oa.node_positions(h, gy)]
    cols = [int(round(v)) for v in _oa.node_positions(w, gx)]
    return pylops.signalprocessing.NonStationaryConvolve2D(
        dims=(h, w), hs=k.numpy().astype(np.float32), ihx=rows, ihz=cols, engine="numpy", dtype="float32"
    )


# ----------------------------------------------------------------------------- parent / load
def load_parent(root: str):
    """``root/svblur`` imported as the package ``svblur_parent`` (its imports are relative);
    returns its ``SpatiallyVaryingBlur``."""
    pkg = Path(root).resolve() / "svblur"
    spec = importlib.util.spec_from_file_location("svblur_parent", pkg / "__init__.py",
                                                  submodule_search_locations=[str(pkg)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["svblur_parent"] = mod
    spec.loader.exec_module(mod)
    from svblur_parent.operator.blur import SpatiallyVaryingBlur as ParentBlur  # noqa: PLC0415
    return ParentBlur


@contextlib.contextmanager
def busy_process(on: bool):
    """One process spinning on a core for the duration (``on``), killed afterwards."""
    if not on:
        yield
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        proc.kill()
        proc.wait()


def parse_config(text: str) -> tuple[int, bool]:
    busy = text.endswith("busy")
    return int(text[:-4] if busy else text), busy


def comparisons(args, n: int, g: int, kk: int, x: torch.Tensor, k: torch.Tensor, t: dict, ref: torch.Tensor,
                max_bytes: float) -> list:
    """Rows of the comparison table for one case (each library timed once, same image and field)."""
    rows: list = []
    # ---- comparisons (on the same image and field)
    wy, wx = bilinear_windows(n, g), bilinear_windows(n, g)
    if SpaceVaryingBlur is not None and g * g * n * n * 4 * 4 < max_bytes and g <= 8:
        dop = deepinv_svb(x, k, wy, wx)
        tf = once(lambda dop=dop, x=x: dop.A(x))
        ta = once(lambda dop=dop, x=x: dop.A_adjoint(x))
        mem = peak_memory_mib(lambda dop=dop, x=x: dop.A(x))
        rows.append([f"{n}²", g, kk, "deepinv SpaceVaryingBlur (fft)", "scatter, our windows",
                         tf * 1e3, tf / t["floor"], tf / t["fwd"], ta * 1e3, f"{mem:.0f}",
                         f"{rel(dop.A(x), ref):.1e}"])
        print("   ", rows[-1], flush=True)
        del dop
    if TiledSpaceVaryingBlur is not None and g <= 8:
        try:
            top, filt = deepinv_tiled(x, k)
            tf = once(lambda top=top, x=x, filt=filt: top.A(x, filters=filt))
            yv = top.A(x, filters=filt)
            ta = once(lambda top=top, yv=yv, filt=filt: top.A_adjoint(yv, filters=filt))
            mem = peak_memory_mib(lambda top=top, x=x, filt=filt: top.A(x, filters=filt))
            c = kk // 2
            refv = ref[..., c : c + yv.shape[-2], c : c + yv.shape[-1]]
            rows.append([f"{n}²", g, kk, "deepinv TiledSpaceVaryingBlur (fft, bump)",
                             f"tiles at {filt.shape[2]} centres, valid output", tf * 1e3, tf / t["floor"],
                             tf / t["fwd"], ta * 1e3, f"{mem:.0f}", f"{rel(yv, refv):.1e}"])
            print("   ", rows[-1], flush=True)
        except Exception as exc:  # noqa: BLE001 - report, keep benchmarking
            print(f"    deepinv Tiled failed: {exc}")
    if pylops is not None and n * n <= args.pylops_max_pixels and g == 8 and kk <= 31:
        pop = pylops_op(n, n, k)
        xv = x[0, 0].numpy().ravel()
        tf = once(lambda pop=pop, xv=xv: pop @ xv)
        yp = torch.from_numpy((pop @ xv).reshape(n, n))
        ta = once(lambda pop=pop, xv=xv: pop.H @ xv)
        rows.append([f"{n}²", g, kk, "pylops NonStationaryConvolve2D (numpy)",
                         "scatter, nodes rounded to pixels", tf * 1e3, tf / t["floor"], tf / t["fwd"],
                         ta * 1e3, "-", f"{rel(yp, ref[0, 0]):.1e}"])
        print("   ", rows[-1], flush=True)
    if 2 * kk * kk * n * n * 4 < max_bytes:
        tf = once(lambda x=x, k=k: unfold_gather(x, k))
        mem = peak_memory_mib(lambda x=x, k=k: unfold_gather(x, k))
        rows.append([f"{n}²", g, kk, "per-pixel F.unfold", "gather (PSF of the output pixel)",
                         tf * 1e3, tf / t["floor"], tf / t["fwd"], "-", f"{mem:.0f}",
                         f"{rel(unfold_gather(x, k), ref):.1e}"])
        print("   ", rows[-1], flush=True)
    return rows


# ----------------------------------------------------------------------------- structural bound
def transforms_alone(n: int, g: int, k: int, tiling: str, repeats: int = 5) -> tuple[str, float]:
    """Seconds of the four batched 1-D transforms one forward of the exact overlap-add makes at
    ``n² / g / K`` with ``tiling`` (one for both axes, or ``"rows/columns"``): real along the columns
    (length ``Fx``) over ``Ty·Px·Ly`` rows, complex along the rows (length ``Fy``) over
    ``Py·Px·(Fx//2+1)`` pair rows and ``Ty·Tx·(Fx//2+1)`` tile rows, real inverse over ``Ty·Tx·Fy`` rows,
    each timed alone in batches of ~2 M points (the engine's chunks); with its FFT sizes ``"Fy×Fx"``."""
    ty, _, tx = tiling.partition("/")
    ay = _oa.axis_plan(n, g, k, "zero", "bilinear", 0.25, ty, True)
    ax = _oa.axis_plan(n, g, k, "zero", "bilinear", 0.25, tx or ty, True)
    fy, fx = ay.n_out, ax.n_out
    hx = fx // 2 + 1

    def batch(rows: int, kind: str) -> float:
        f = fy if kind == "c2c" else fx
        per = max(1, 2**21 // f)
        if kind == "r2c":
            z = torch.rand(per, f)
            fn = lambda: torch.fft.rfft(z)  # noqa: E731
        elif kind == "c2r":
            z = torch.rand(per, hx, dtype=torch.complex64)
            fn = lambda: torch.fft.irfft(z, n=f)  # noqa: E731
        else:
            z = torch.rand(per, f, dtype=torch.complex64)
            fn = lambda: torch.fft.fft(z)  # noqa: E731
        fn()
        best = min(_thread_seconds(fn) for _ in range(repeats))
        return best * rows / per

    tiles = ay.n_segments * ax.n_segments
    sec = (batch(ay.n_segments * ax.n_pairs * ay.length, "r2c") + batch(ay.n_pairs * ax.n_pairs * hx, "c2c")
           + batch(tiles * hx, "c2c") + batch(tiles * fy, "c2r"))
    return f"{fy}×{fx}", sec


def _thread_seconds(fn) -> float:
    t0 = time.thread_time()
    fn()
    return time.thread_time() - t0


def _floor_transforms(fs: int) -> float:
    xf = torch.rand(1, fs, fs)
    sf = torch.fft.rfft2(xf)
    fwd = min(_thread_seconds(lambda: torch.fft.rfft2(xf)) for _ in range(5))
    return fwd + min(_thread_seconds(lambda: torch.fft.irfft2(sf, s=(fs, fs))) for _ in range(5))


STRUCTURAL_TILINGS = ("interval", "interval/node", "node")


def structural_table(cases: list[tuple[int, int, int]]) -> str:
    """Transforms alone against the floor's (its rfft2 + irfft2) for each tiling (one thread)."""
    rows = []
    for n, g, k in cases:
        fs = _oa._good_size(n + k - 1)
        row = [f"{n}²", g, k, n // g, fs]
        floor_t = _floor_transforms(fs)
        for tiling in STRUCTURAL_TILINGS:
            f, sec = transforms_alone(n, g, k, tiling)
            row += [f, f"{sec / floor_t:.2f}"]
        rows.append(row)
    head = ["size", "grid", "K", "cell L", "floor FFT"]
    for tiling in STRUCTURAL_TILINGS:
        head += [f"{tiling} FFT", "transforms / floor's"]
    return markdown_table(head, rows)


def structural(args) -> None:
    torch.set_num_threads(1)
    cases = [(n, g, k) for n in (args.sizes or [512, 1024]) for g in (args.grids or [8, 16])
             for k in (args.ksizes or [31, 63])]
    print(env_line())
    print(structural_table(cases))



# ----------------------------------------------------------------------------- page faults per call
FAULT_CALLS = 12  # calls per case and direction in the --faults child (the first two are not counted)


def faults_child(root: str | None, cases: list[tuple[int, int, int]]) -> None:
    """In a fresh process (nothing settled): the minor faults of each forward/adjoint call; one line
    ``n g k median_fwd max_fwd best_fwd_ms median_adj max_adj best_adj_ms`` per case."""
    import resource  # noqa: PLC0415 - POSIX only, and only here

    torch.set_num_threads(1)
    cls = load_parent(root) if root else SpatiallyVaryingBlur
    for n, g, kk in cases:
        gen = torch.Generator().manual_seed(0)
        x = torch.rand(1, 1, n, n, generator=gen)
        op = cls(gaussian_field(g, kk, gen))
        out = []
        for fn in (op, op.adjoint):
            flt, sec = [], []
            for _ in range(FAULT_CALLS):
                r0, c0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.thread_time()
                y = fn(x)
                sec.append(time.thread_time() - c0)
                flt.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
                del y
            out += [int(statistics.median(flt[2:])), max(flt[2:]), min(sec[2:]) * 1e3]
        print("FAULTS", n, g, kk, *out, flush=True)


def faults_table(args) -> None:
    """Page faults per call of this checkout and of ``--parent`` (each in its own fresh process)."""
    sizes = args.sizes or ([512, 1024] if args.quick else [512, 1024, 2048])
    grids = args.grids or ([8] if args.quick else [4, 8, 16])
    ksizes = args.ksizes or ([15, 31] if args.quick else [15, 31, 63])
    spec = [f"{n}/{g}/{k}" for n in sizes for g in grids for k in ksizes]
    load0 = os.getloadavg()[0]
    results = {}
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("MALLOC_MMAP_THRESHOLD_", None)
    for case in spec:  # one fresh process per case and version (what a process that runs one size sees)
        for label, root in [("this", None)] + ([("parent", args.parent)] if args.parent else []):
            cmd = [sys.executable, __file__, "--faults-child", case] + (["--parent", root] if root else [])
            text = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
            for line in text.splitlines():
                if line.startswith("FAULTS"):
                    f = line.split()
                    results[(label, int(f[1]), int(f[2]), int(f[3]))] = [float(v) for v in f[4:]]
    rows = []
    for n in sizes:
        for g in grids:
            for k in ksizes:
                r = results[("this", n, g, k)]
                row = [f"{n}²", g, k, f"{r[0]:.0f} / {r[1]:.0f}", f"{r[2]:.1f}", f"{r[3]:.0f} / {r[4]:.0f}",
                       f"{r[5]:.1f}"]
                if args.parent:
                    q = results[("parent", n, g, k)]
                    row += [f"{q[0]:.0f} / {q[1]:.0f}", f"{q[2]:.1f}", f"{q[3]:.0f} / {q[4]:.0f}", f"{q[5]:.1f}"]
                rows.append(row)
                print(" | ".join(str(v) for v in row), flush=True)
    head = ["size", "grid", "K", "fwd faults median / max", "fwd best ms", "adj faults median / max", "adj best ms"]
    if args.parent:
        head += ["parent fwd faults", "parent fwd ms", "parent adj faults", "parent adj ms"]
    md = ["## Page faults per operator call (`scripts/bench_operator.py --faults`)", "",
          f"{env_line()}. Load average (1 min) {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end. "
          f"Each case and version in a fresh plain process (no allocator settling, one thread), {FAULT_CALLS} forward "
          f"then {FAULT_CALLS} adjoint calls per case on one image (the output dropped after each call), "
          "the minor page faults of each call (`getrusage().ru_minflt`), median and max over the last "
          f"{FAULT_CALLS - 2}, and the best call's thread CPU time"
          + (f"; *parent* = `{args.parent}`" if args.parent else "") + ".", "", markdown_table(head, rows)]
    text = "\n".join(md)
    print(text)
    if not args.no_write:
        print(f"wrote section 'operator-faults' of {write_section('operator-faults', text)}")

# ----------------------------------------------------------------------------- main
def cross_check() -> float:
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(70, 83, generator=gen, dtype=torch.float64)
    k = torch.rand(3, 4, 9, 9, generator=gen, dtype=torch.float64)
    ref = direct_scatter(x.numpy(), k.numpy())
    y = SpatiallyVaryingBlur(k)(x)
    return float(np.abs(y.numpy() - ref).max() / np.abs(ref).max())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small subset: 512² and 1024², grid 8, K 15/31")
    ap.add_argument("--sizes", type=int, nargs="*", default=None)
    ap.add_argument("--grids", type=int, nargs="*", default=None)
    ap.add_argument("--ksizes", type=int, nargs="*", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (shorthand for --configs N)")
    ap.add_argument("--configs", nargs="*", default=None,
                    help="thread configurations run one after the other: N or Nbusy (default: 1 2busy)")
    ap.add_argument("--full-later", action="store_true",
                    help="run the whole grid in every configuration (default: grid 8, K 31 after the first)")
    ap.add_argument("--parent", default=None, help="checkout whose svblur/ is timed as a regression column")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (on a GPU: one configuration, no comparisons, "
                    "section 'operator-cuda' of docs/benchmarks.md)")
    ap.add_argument("--max-mem-gb", type=float, default=3.0, help="skip comparisons that need more")
    ap.add_argument("--pylops-max-pixels", type=int, default=512 * 512, help="pylops' numpy engine is per pixel")
    ap.add_argument("--no-compare", action="store_true")
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--structural", action="store_true",
                    help="only the transforms alone against the floor's, per tiling (no operator timing)")
    ap.add_argument("--faults", action="store_true",
                    help="only the page faults per call, each version in a fresh plain process")
    ap.add_argument("--faults-child", nargs="*", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.faults_child is not None:
        faults_child(args.parent, [tuple(int(v) for v in c.split("/")) for c in args.faults_child])
    elif args.faults:
        faults_table(args)
    elif args.structural:
        structural(args)
    else:
        run(args)


def run(args) -> None:
    device = torch.device(args.device)
    on_gpu = device.type != "cpu"
    default_configs = ["1"] if on_gpu else ["1", "2busy"]  # threads only matter on the CPU
    configs = [parse_config(c) for c in (args.configs or ([str(args.threads)] if args.threads else default_configs))]
    if on_gpu:
        args.no_compare = True  # the comparison libraries are timed on the CPU only
    parent_cls = load_parent(args.parent) if args.parent else None
    sizes = args.sizes or ([512, 1024] if args.quick else [512, 1024, 2048])
    grids = args.grids or ([8] if args.quick else [4, 8, 16])
    ksizes = args.ksizes or ([15, 31] if args.quick else [15, 31, 63])
    repeats = 3 if args.quick and args.repeats == 5 else args.repeats
    max_bytes = args.max_mem_gb * 2**30

    torch.set_num_threads(configs[0][0])  # env_line reports the first configuration's threads
    settle_allocator(device)
    env = env_line()
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    check = cross_check()
    print(f"cross-check: float64 overlap-add vs direct pixel-by-pixel scatter (70x83, grid 3x4, K=9): "
          f"max rel. error {check:.1e}")
    print(env)
    have = []
    if SpaceVaryingBlur is not None:
        have.append(f"deepinv {deepinv.__version__}")
    if pylops is not None:
        have.append(f"pylops {pylops.__version__}")

    main_rows, cmp_rows = [], []
    cfg_rows: dict[str, list] = {}
    headline: dict = {}
    worst: dict = {}
    for ci, (threads, busy) in enumerate(configs):
        torch.set_num_threads(threads)
        label = f"{threads} thread{'s' if threads > 1 else ''}" + (", one busy process beside" if busy else "")
        rows_c = cfg_rows.setdefault(label, [])
        gen = torch.Generator().manual_seed(0)
        with busy_process(busy):
            for n in sizes:
                x = torch.rand(1, 1, n, n, generator=gen).to(device)
                img_mib = x.numel() * 4 / 2**20
                for g in grids:
                    for kk in ksizes:
                        k = gaussian_field(g, kk, gen).to(device)
                        if ci > 0 and not args.full_later and (g, kk) != (8, 31):
                            continue  # later configurations: grid 8, K 31 at every size (the old code crawls)
                        op = SpatiallyVaryingBlur(k)
                        plan = op.plan(x.shape)
                        floor = floor_fn(x, k[g // 2, g // 2])
                        fns = {"floor": floor, "fwd": lambda op=op, x=x: op(x),
                               "adj": lambda op=op, x=x: op.adjoint(x)}
                        if parent_cls is not None:
                            pop = parent_cls(k)
                            fns["pfwd"] = lambda pop=pop, x=x: pop(x)
                            fns["padj"] = lambda pop=pop, x=x: pop.adjoint(x)
                        cpu: dict = {}
                        t = interleaved(fns, repeats, cpu)
                        if threads == 1 and not on_gpu:  # one thread: the least disturbed CPU times decide
                            t = cpu
                        r_fwd, r_adj = t["fwd"] / t["floor"], t["adj"] / t["fwd"]
                        row = [f"{n}²", g, kk, f"{plan.method}/{plan.tiling}", t["floor"] * 1e3, t["fwd"] * 1e3, r_fwd,
                               t["adj"] * 1e3, r_adj]
                        if parent_cls is not None:
                            row += [t["pfwd"] / t["floor"], t["padj"] / t["pfwd"], t["pfwd"] / t["fwd"]]
                        rows_c.append(row)
                        print(label, "|", " | ".join(str(v) if not isinstance(v, float) else f"{v:.3g}" for v in row),
                              flush=True)
                        w = worst.setdefault(label, {"fwd": (0.0, ""), "adj": (0.0, "")})
                        where = f"{n}², grid {g}, K {kk}"
                        w["fwd"] = max(w["fwd"], (r_fwd, where))
                        w["adj"] = max(w["adj"], (r_adj, where))
                        if (n, g, kk) == (1024, 8, 31):
                            headline[label] = {"fwd": r_fwd, "adj": r_adj,
                                               "pfwd": t["pfwd"] / t["floor"] if parent_cls is not None else None}
                        if ci > 0:
                            continue
                        # accuracy and memory, once (first configuration)
                        x64 = x.double()
                        op64 = SpatiallyVaryingBlur(k.double())
                        ref = op64(x64)
                        ref_adj = op64.adjoint(x64)
                        err = rel(op(x), ref)
                        err_adj = rel(op.adjoint(x), ref_adj)
                        mem_fwd = peak_memory_mib(lambda op=op, x=x: op(x), device)
                        mem_adj = peak_memory_mib(lambda op=op, x=x: op.adjoint(x), device)
                        mem_floor = peak_memory_mib(floor, device)
                        main_rows.append([f"{n}²", g, kk, f"{mem_fwd:.0f} ({mem_fwd / img_mib:.1f}x)",
                                          f"{mem_adj:.0f} ({mem_adj / img_mib:.1f}x)", f"{mem_floor:.0f}",
                                          f"{err:.1e}", f"{err_adj:.1e}"])

                        if args.no_compare:
                            continue
                        cmp_rows += comparisons(args, n, g, kk, x, k, t, ref, max_bytes)

    head = ["size", "grid", "K", "method/tiling", "floor ms", "fwd ms", "fwd/floor", "adj ms", "adj/fwd"]
    if parent_cls is not None:
        head += ["parent fwd/floor", "parent adj/fwd", "speed-up vs parent"]
    title = ("## Spatially varying blur operator (`scripts/bench_operator.py`)" if not on_gpu else
             f"## Spatially varying blur operator on the GPU (`scripts/bench_operator.py --device {args.device}`)")
    md = [
        title,
        "",
        f"{env} (the first configuration's threads). Load average (1 min) {load_start:.1f} at the start, "
        f"{os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan'):.1f} at the end, on "
        f"{os.cpu_count()} cores. Comparison libraries: "
        f"{', '.join(have) if have else 'none importable (columns skipped)'}.",
        "Cross-check of the float64 reference: overlap-add vs a direct pixel-by-pixel scatter, "
        f"max rel. error {check:.1e}.",
        "",
        "Float32, zero boundary, bilinear windows (the exact model), a smooth lens-like Gaussian field. "
        "*floor* = one spatially invariant FFT convolution of the same image with one K×K kernel "
        "(fast FFT size, kernel spectrum precomputed). Times: with one thread the *minimum thread CPU time* "
        f"of {repeats} interleaved repeats (robust on a shared machine: the slices other processes take are not "
        "counted); with several threads (other threads' CPU time is invisible to the caller) the median wall time"
        + (f"; *parent* = the operator of `{args.parent}` (the parent commit), timed in the same loop" if
           parent_cls is not None else "") + ". Each thread configuration is its own table, all from one run.",
    ]
    for label, rows_c in cfg_rows.items():
        md += ["", f"### {label}", "", markdown_table(head, rows_c)]
        hl = headline.get(label)
        w = worst[label]
        if hl:
            ok_f = "met" if hl["fwd"] <= 3 else f"missed by {hl['fwd'] / 3:.2f}x"
            ok_a = "met" if w["adj"][0] <= 1.1 else f"missed by {w['adj'][0] / 1.1:.2f}x"
            ok_g = "met" if w["fwd"][0] <= 3.5 else f"missed by {w['fwd'][0] / 3.5:.2f}x"
            par = f" (parent: {hl['pfwd']:.2f}×)" if hl["pfwd"] is not None else ""
            md += ["", f"**Targets** ({label}): forward ≤ 3× floor at 1024², grid 8, K 31: {hl['fwd']:.2f}×{par} "
                   f"({ok_f}); ≤ 3.5× over the grid: worst {w['fwd'][0]:.2f}× at {w['fwd'][1]} ({ok_g}); "
                   f"adjoint ≤ 1.1× forward: worst {w['adj'][0]:.2f}× at {w['adj'][1]} ({ok_a})."]
    mhead = ["size", "grid", "K", "fwd peak MiB (x image)", "adj peak MiB", "floor peak MiB", "fwd rel. err",
             "adj rel. err"]
    md += ["", "### Memory and accuracy (first configuration)", "",
           ("Peak memory: increase of the peak RSS during one call (VmHWM reset via /proc/self/clear_refs after "
            "malloc_trim)." if not on_gpu else "Peak memory: increase of torch's peak allocated GPU memory during "
            "one call.") + " Errors: relative L2 against svblur's float64 overlap-add.", "",
           markdown_table(mhead, main_rows)]
    if cmp_rows:
        chead = ["size", "grid", "K", "implementation", "what it computes", "fwd ms", "fwd/floor", "fwd / svblur fwd",
                 "adj ms", "fwd peak MiB", "rel. err vs exact scatter"]
        md += ["", "### Comparison libraries (one run each; same image and field)", "",
               "deepinv `SpaceVaryingBlur` gets svblur's exact bilinear windows as multipliers (`g²` full-size "
               "images, built before the call and not counted in its peak) and zero padding; `TiledSpaceVaryingBlur` "
               "gets `g × g` tiles covering the image (stride `H // (g + 1)`), "
               "each with the field's PSF at its centre, "
               "and is compared on its 'valid' output; pylops' nodes are rounded to integer pixels (its numpy engine, "
               "numba is not installed); the unfold gather uses the PSF of the output pixel. Each runs once "
               "(svblur's times are medians), so their ratios are rougher.", "",
               markdown_table(chead, cmp_rows)]
    text = "\n".join(md)
    print()
    print(text)
    if not args.no_write:
        section = "operator" if not on_gpu else f"operator-{device.type}"
        path = write_section(section, text)
        print(f"\nwrote section {section!r} of {path}")


if __name__ == "__main__":
    main()
