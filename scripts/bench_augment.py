#!/usr/bin/env python
"""Benchmark: lens-blur augmentation throughput, side by side in one run.

Images per second for batches of 32 RGB images at 256² and 512² (``--quick``: 8 images at
128², for iterating), interleaving:

* ``svblur RandomLensBlur``: per-sample lenses (the layer's default ranges: defocus, coma,
  astigmatism, field curvature), p = 1, one batched call (kernels + operator);
* the same, its two parts timed alone: building the per-sample PSF fields, and the operator;
* the same with ``window="cosine"`` (the operator's cheaper, approximate interpolation);
* ``svblur, invariant field``: per-sample defocus + spherical only (one FFT convolution each);
* kornia ``RandomGaussianBlur`` (kernel 13, σ ∈ [0.1, 2]) and ``RandomMotionBlur``
  (kernel 13, random angle and direction), p = 1;
* the physical floor: one invariant FFT convolution per image with a per-image kernel of the
  same size K as svblur's (rfft2 / product / irfft2 at size H + K − 1);
* ``svblur RandomSensor`` (issue 20), a separate row: per-sample camera profile, ISO and exposure,
  Bayer mosaic, shot + read noise, quantisation, bilinear demosaic (target ≤ 0.2× the floor).
* tolerances (issue 19), two rows side by side: ``RandomLensBlur(lenses=cooke_triplet)`` (a fixed
  prescription, third-order ``to_lens`` path) and the same with ``tolerances=`` a symmetric standard
  budget (a new manufactured copy per sample: ``Tolerances.apply``, refocus and ``to_lens`` each);
  ``--only-tolerances`` times just these two and the floor and writes its own section.
* ``--only-sensor``: the floor (K = 13, the kernel size the lens rows get at both sizes) and the sensor
  rows alone, in the thread's CPU time (on a shared machine the slices other processes take are not
  counted), with the side-by-side checkout of ``--sensor-baseline``; its own section
  (``augmentation-sensor``).

  Bayer mosaic, shot + read noise, quantisation, bilinear demosaic (target ≤ 0.2× the floor): noise
  version 4 (the default: the fused pass on the mosaic in the image's layout, heteroscedastic Gaussian
  shot noise),
  the same with ``shot_noise="auto"`` (exact counts below 25 e⁻), the previous default (noise version 3,
  its stored parameters replayed) and the capture alone with either generator.

Every timing is a median over repeats after warm-up, measured round-robin so that the machine's
load affects all rows alike. The ratio column is time per image relative to the floor. The
table is printed and written to ``docs/benchmarks.md`` (section ``augmentation``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kornia.augmentation as KA  # noqa: E402

from _benchtools import env_line, markdown_table, settle_allocator, sync, write_section  # noqa: E402
from svblur.augmentation import RandomLensBlur  # noqa: E402
from svblur.field import PSFField  # noqa: E402
from svblur.operator._overlap_add import _good_size as good_fft_size  # noqa: E402  (the operator's FFT sizes)
from svblur.operator.blur import SpatiallyVaryingBlur  # noqa: E402
from svblur.optics.lens import LENS_FIELDS  # noqa: E402
from svblur.sensor import RandomSensor, camera_sensor  # noqa: E402


def fft_floor(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """One invariant linear convolution per image by FFT (kernel ``k`` [B, 1, K, K])."""
    h, w = x.shape[-2:]
    kk = k.shape[-1]
    ny, nx = good_fft_size(h + kk - 1), good_fft_size(w + kk - 1)
    spec = torch.fft.rfft2(x, s=(ny, nx)) * torch.fft.rfft2(k, s=(ny, nx))
    y = torch.fft.irfft2(spec, s=(ny, nx))
    c = kk // 2
    return y[..., c : c + h, c : c + w]


def round_robin(fns: dict[str, callable], repeats: int, timer=time.perf_counter) -> dict[str, float]:
    """Median seconds of each function, calling them in turn ``repeats`` times (after a warm-up);
    ``timer``: the clock (``time.thread_time`` for the thread's CPU time)."""
    for fn in fns.values():
        fn()
    sync()
    times: dict[str, list[float]] = {k: [] for k in fns}
    names = list(fns)
    for r in range(repeats):
        # The order rotates per repeat: a function timed right after one that frees large buffers (the
        # floor) pays the heap's trim with fresh page faults; rotating spreads that over all rows.
        for name in names[r % len(names):] + names[: r % len(names)]:
            fn = fns[name]
            t0 = timer()
            fn()
            sync()
            times[name].append(timer() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def load_parent_augment(root: str):
    """``RandomLensBlur`` of another checkout (``root/svblur``, e.g. a ``git worktree`` of the
    parent commit), imported as the package ``svblur_parent``: the regression column."""
    from bench_operator import load_parent  # noqa: PLC0415 - the same loader as the operator benchmark

    load_parent(root)
    from svblur_parent.augmentation import RandomLensBlur as ParentLensBlur  # noqa: PLC0415

    return ParentLensBlur


_SENSOR_BASELINE = r"""
import json, statistics, sys, time, torch
sys.path.insert(0, sys.argv[1])
from svblur.operator._overlap_add import _good_size
from svblur.sensor import RandomSensor
b, size, k, repeats = (int(v) for v in sys.argv[2:6])
gen = torch.Generator().manual_seed(0)
x = torch.rand(b, 3, size, size, generator=gen)
kern = torch.rand(b, 1, k, k, generator=gen)
sensor = RandomSensor(p=1.0, generator=torch.Generator().manual_seed(0))
def floor():
    n = _good_size(size + k - 1)
    return torch.fft.irfft2(torch.fft.rfft2(x, s=(n, n)) * torch.fft.rfft2(kern, s=(n, n)), s=(n, n))
fns = {"floor": floor, "sensor": lambda: sensor(x)}
for f in fns.values():
    f()
t = {n: [] for n in fns}
with torch.no_grad():
    for _ in range(repeats):
        for n, f in fns.items():
            t0 = time.thread_time(); f(); t[n].append(time.thread_time() - t0)
print(json.dumps({n: statistics.median(v) for n, v in t.items()}))
"""


def sensor_baseline(checkout: str, b: int, size: int, k: int, repeats: int) -> float:
    """RandomSensor of another checkout (e.g. a worktree of main) over the floor, timed round-robin in a
    subprocess (one process cannot import two versions of svblur), one thread like this one, in thread
    CPU time (on a shared machine the slices other processes take are not counted)."""
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    res = subprocess.run([sys.executable, "-c", _SENSOR_BASELINE, checkout, str(b), str(size), str(k), str(repeats)],
                         capture_output=True, text=True, check=True, env=env)
    med = json.loads(res.stdout.strip().splitlines()[-1])
    return med["sensor"] / med["floor"]


def tolerance_layers(size: int):
    """The fixed-prescription layer and the same with a new manufactured copy per sample (same seed: the
    same per-sample sensor shifts, ±0.2 mm, so both blur by a few px at 20 µm pixels)."""
    from svblur import Tolerances, presets  # noqa: PLC0415

    lens = presets.cooke_triplet().refocus(0.0)
    budget = Tolerances.standard(lens, decenter=0.0, tilt=0.0)  # symmetric: the to_lens path takes it
    kw = dict(lenses=lens, pixel_pitch=0.02, sensor_shift=(-0.2, 0.2), p=1.0)
    fixed = RandomLensBlur(**kw, generator=torch.Generator().manual_seed(0))
    copies = RandomLensBlur(**kw, tolerances=budget, generator=torch.Generator().manual_seed(0))
    return fixed, copies, len(budget.items)


def lens_seconds(layer, b: int, size: int, repeats: int) -> float:
    """Median seconds of the layer's per-sample lenses alone (draws and to_lens: for copies, apply_batch too)."""
    pool = layer.prescription_pool
    params = layer.forward_parameters((b, 3, size, size))
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        pool.lenses(params, b)
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


FIXED_ROW = "svblur RandomLensBlur(lenses=cooke_triplet), a fixed prescription"
SENSOR_BOUND_ROW = "  bound: the mosaic read, one normal per pixel, the RGB written (no arithmetic)"


def _sensor_traffic_bound(x: torch.Tensor):
    """What any eager implementation of the sensor stage does at least, in RandomSensor's chunks (noise
    version 4): read the mosaic (one ``lerp`` by 0/1 weights and the scale), draw one inverse-CDF normal
    per pixel, write the three output channels (each a contiguous copy of the mosaic: cheaper than any
    demosaic's write). The noise arithmetic and the demosaic's means are left out."""
    from svblur.sensor.augment import _ROWS_BLOCK_PIXELS  # noqa: PLC0415
    from svblur.sensor.mosaic import _mosaic_rows_into  # noqa: PLC0415
    from svblur.sensor.normals import standard_normal_  # noqa: PLC0415

    n, _, h, w = x.shape
    step = max(1, _ROWS_BLOCK_PIXELS // (h * w))
    raw = x.new_empty((min(step, n), h, w))
    normals = torch.empty_like(raw)
    words = torch.empty((raw.numel() + 3) // 4, dtype=torch.int64, device=x.device)
    index = torch.empty(raw.numel(), dtype=torch.int32, device=x.device)
    one = torch.ones(n, 1, 1, 1, dtype=x.dtype, device=x.device)
    gen = torch.Generator(device=x.device).manual_seed(0)

    def run() -> torch.Tensor:
        out = x.new_empty((n, 3, h, w))
        for i in range(0, n, step):
            m = min(step, n - i)
            q = raw[:m]
            _mosaic_rows_into(x[i:i + m], "RGGB", one[i:i + m], q)
            standard_normal_(normals[:m], generator=gen, words=words, index=index)
            for c in range(3):
                out[i:i + m, c].copy_(q)
        return out

    return run
COPIES_ROW = "  the same, tolerances=: a new manufactured copy per sample"


def bench_tolerances(b: int, size: int, repeats: int, device: torch.device) -> tuple[list[list[object]], str]:
    """The two tolerance rows and the floor alone (``--only-tolerances``)."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(b, 3, size, size, generator=gen).to(device)
    fixed, copies, n_ops = tolerance_layers(size)
    copies(x)
    fixed(x)
    k = copies.last_plan.kernel_size
    kern = torch.rand(b, 1, k, k, generator=gen).to(device)
    kern = kern / kern.sum((-1, -2), keepdim=True)
    fns = {"floor: invariant FFT blur per image": lambda: fft_floor(x, kern), FIXED_ROW: lambda: fixed(x),
           COPIES_ROW: lambda: copies(x)}
    with torch.no_grad():
        med = round_robin(fns, repeats)
    floor = med["floor: invariant FFT blur per image"]
    rows = [[f"{size}²", name, b / t, t / b * 1e3, t / floor] for name, t in med.items()]
    return rows, _tolerance_note(size, b, repeats, med, fixed, copies, n_ops)


def _tolerance_note(size: int, b: int, repeats: int, med: dict[str, float], fixed, copies, n_ops: int) -> str:
    lf, lc = [], []
    for _ in range(3):  # alternating: the same load on both
        lf.append(lens_seconds(fixed, b, size, repeats))
        lc.append(lens_seconds(copies, b, size, repeats))
    t_f, t_c = statistics.median(lf), statistics.median(lc)
    return (f"{size}², tolerances ({n_ops} operands, the Cooke triplet at 20 µm pixels, sensor shift ±0.2 mm on "
            f"both): a new copy per sample costs {med[COPIES_ROW] / med[FIXED_ROW]:.2g}× the fixed prescription's "
            f"call; the per-sample lenses alone {t_c * 1e3:.3g} ms vs {t_f * 1e3:.3g} ms per batch of {b} "
            f"({(t_c - t_f) / b * 1e3:.2g} ms more per sample: one Tolerances.apply_batch and refocus per batch, "
            f"then the same batched to_lens); copies' plan grid {copies.last_plan.grid[0]}x"
            f"{copies.last_plan.grid[1]}, K={copies.last_plan.kernel_size}, the fixed one's grid "
            f"{fixed.last_plan.grid[0]}x{fixed.last_plan.grid[1]}, K={fixed.last_plan.kernel_size}")


SENSOR_ROW = "svblur RandomSensor (camera, ISO, exposure per sample; mosaic, noise, demosaic)"
AUTO_ROW = "  RandomSensor(shot_noise='auto'): exact Poisson counts below 25 e⁻"
V3_ROW = "  previous code: noise version 3 (the previous default), replayed"


def sensor_rows(x: torch.Tensor, device: torch.device) -> dict[str, callable]:
    """The sensor rows (issue 20): version 4 in both shot-noise modes, the previous default (version 3,
    the same draw replayed), the traffic bound, and the capture alone with either normal generator."""
    b = x.shape[0]
    sensor = RandomSensor(p=1.0, generator=torch.Generator(device=device).manual_seed(0))
    sensor_auto = RandomSensor(p=1.0, shot_noise="auto", generator=torch.Generator(device=device).manual_seed(0))
    sensor(x)
    v3_params = dict(sensor._params)
    v3_params["noise_version"] = torch.tensor([3])
    camera = camera_sensor("nikon_d850")
    cap_iso = torch.exp(torch.linspace(math.log(100), math.log(6400), b))
    cap_e = x * (0.5 * camera.saturation_electrons(100))
    cap_gen = torch.Generator(device=device).manual_seed(0)
    return {
        SENSOR_ROW: lambda: sensor(x),
        AUTO_ROW: lambda: sensor_auto(x),
        V3_ROW: lambda: sensor(x, params=v3_params),
        SENSOR_BOUND_ROW: _sensor_traffic_bound(x),
        "  part: Sensor.capture (mosaic, noise, quantisation; ISO per sample)":
            lambda: camera.capture(cap_e, iso=cap_iso, generator=cap_gen),
        "  part: Sensor.capture(normals='inverse_cdf')":
            lambda: camera.capture(cap_e, iso=cap_iso, generator=cap_gen, normals="inverse_cdf"),
    }


def bench_sensor(b: int, size: int, repeats: int, device: torch.device,
                 sensor_checkout: str | None) -> tuple[list[list[object]], str]:
    """``--only-sensor``: the floor and the sensor rows, in the thread's CPU time."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(b, 3, size, size, generator=gen).to(device)
    k = 13
    kern = torch.rand(b, 1, k, k, generator=gen).to(device)
    kern = kern / kern.sum((-1, -2), keepdim=True)
    fns = {"floor: invariant FFT blur per image": lambda: fft_floor(x, kern), **sensor_rows(x, device)}
    load0 = os.getloadavg()[0]
    with torch.no_grad():
        med = round_robin(fns, repeats, timer=time.thread_time)
    floor = med["floor: invariant FFT blur per image"]
    rows = [[f"{size}²", name, b / t, t / b * 1e3, t / floor] for name, t in med.items()]
    ratio = med[SENSOR_ROW] / floor
    note = (f"{size}²: RandomSensor {ratio:.2g}× the floor (target 0.2×: {'met' if ratio <= 0.2 else 'missed'}), "
            f"shot_noise='auto' {med[AUTO_ROW] / floor:.2g}×, the previous default (version 3) "
            f"{med[V3_ROW] / floor:.2g}× ({med[V3_ROW] / med[SENSOR_ROW]:.2g}× the time of version 4), the traffic "
            f"bound {med[SENSOR_BOUND_ROW] / floor:.2g}×; machine load {load0:.1f} at the start, "
            f"{os.getloadavg()[0]:.1f} at the end")
    faults = _faults_and_system_time({"floor": fns["floor: invariant FFT blur per image"], "sensor": fns[SENSOR_ROW]})
    if faults:
        note += (f"; of the thread's CPU time, system time (page faults) takes {faults['floor'][1] * 1e3:.3g} ms "
                 f"of the floor's batch ({faults['floor'][0]} minor faults"
                 + (": its FFT buffers are mapped afresh at every call" if faults["floor"][0] > 1000 else "")
                 + f") and {faults['sensor'][1] * 1e3:.2g} ms of the sensor stage's ({faults['sensor'][0]} faults)")
    if sensor_checkout is not None:
        here = str(Path(__file__).resolve().parents[1])
        own, base = [], []
        for _ in range(3):  # alternating fresh processes (same load)
            own.append(sensor_baseline(here, b, size, k, repeats))
            base.append(sensor_baseline(sensor_checkout, b, size, k, repeats))
        note += (f"; side by side with {sensor_checkout!r} (its default RandomSensor, alternating fresh processes, "
                 f"each over its own floor): this checkout {', '.join(f'{r:.2g}×' for r in own)}, that one "
                 f"{', '.join(f'{r:.2g}×' for r in base)}")
    return rows, note


def _faults_and_system_time(fns: dict[str, callable], repeats: int = 3) -> dict[str, tuple[int, float]]:
    """Median minor page faults and system seconds of the calling thread per call of each function (Linux:
    ``getrusage(RUSAGE_THREAD)``; empty elsewhere). The floor's FFTs map their large buffers afresh at every
    call, and the kernel's page faults (zeroing included) are part of its thread CPU time."""
    import resource  # noqa: PLC0415

    if not hasattr(resource, "RUSAGE_THREAD"):
        return {}
    out = {}
    with torch.no_grad():
        for name, fn in fns.items():
            runs = []
            for _ in range(repeats):
                r0 = resource.getrusage(resource.RUSAGE_THREAD)
                fn()
                r1 = resource.getrusage(resource.RUSAGE_THREAD)
                runs.append((r1.ru_minflt - r0.ru_minflt, r1.ru_stime - r0.ru_stime))
            out[name] = (int(statistics.median(r[0] for r in runs)), statistics.median(r[1] for r in runs))
    return out


def bench_size(b: int, size: int, repeats: int, device: torch.device, parent_cls=None,
               sensor_checkout: str | None = None) -> tuple[list[list[object]], str]:
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(b, 3, size, size, generator=gen).to(device)
    aug = RandomLensBlur(p=1.0, generator=torch.Generator().manual_seed(0))
    inv = RandomLensBlur(defocus=(-2.0, 2.0), spherical=(0.0, 1.5), coma=0.0, astigmatism=0.0, field_curvature=0.0,
                         p=1.0, generator=torch.Generator().manual_seed(1))
    aug(x)
    plan = aug.last_plan
    k = plan.kernel_size
    kern = torch.rand(b, 1, k, k, generator=gen).to(device)
    kern = kern / kern.sum((-1, -2), keepdim=True)

    # the two parts of one svblur call, for a fixed draw
    params = aug.forward_parameters((b, 3, size, size))
    lens = aug.lens_from_params(params, (size, size))
    # per-sample lenses [B, 1] (one lens per sample, shared over channels), as the layer builds them
    lens_ps = lens.replace(**{n: torch.broadcast_to(getattr(lens, n), (b,)).reshape(b, 1) for n in LENS_FIELDS})

    def build_field():
        # the layer's planning step: the field settings and the per-sample PSF field (kernels)
        return aug.plan(x.shape, params)

    fplan = build_field()
    fld = PSFField(lens_ps, (size, size), aug.pixel_pitch, fplan.grid, fplan.kernel_size, fplan.model,
                   distortion="warp", dtype=x.dtype, device=device,
                   **dict(aug.options.psf_kwargs))
    op = SpatiallyVaryingBlur(fld.kernels, boundary=aug.options.boundary)
    cosine = RandomLensBlur(p=1.0, window="cosine", generator=torch.Generator().manual_seed(0))
    gauss = KA.RandomGaussianBlur((13, 13), (0.1, 2.0), p=1.0)
    motion = KA.RandomMotionBlur(13, (-90.0, 90.0), (-1.0, 1.0), p=1.0)
    fixed, copies, n_ops = tolerance_layers(size)

    fns = {
        "floor: invariant FFT blur per image": lambda: fft_floor(x, kern),
        "svblur RandomLensBlur (per-sample lenses)": lambda: aug(x),
        "  part: per-sample PSF fields (settings + kernels)": build_field,
        "  part: operator (overlap-add)": lambda: op(x),
        "svblur RandomLensBlur, window='cosine' (cheaper approximation)": lambda: cosine(x),
        "svblur, invariant field (defocus + spherical)": lambda: inv(x),
        "kornia RandomGaussianBlur (K=13)": lambda: gauss(x),
        "kornia RandomMotionBlur (K=13)": lambda: motion(x),
        FIXED_ROW: lambda: fixed(x),
        COPIES_ROW: lambda: copies(x),
        # the sensor rows: the previous default is the same draw's parameters replayed with version 3; the
        # capture alone (mosaic, noise, quantisation, clipping) on expected electrons, ISO per sample
        **sensor_rows(x, device),
    }
    if parent_cls is not None:  # the same draw (same seed) through the parent commit's code
        paug = parent_cls(p=1.0, generator=torch.Generator().manual_seed(0))
        fns["parent commit: RandomLensBlur (per-sample lenses)"] = lambda: paug(x)
    with torch.no_grad():
        med = round_robin(fns, repeats)
    base_ratios: list[float] = []
    own_ratios: list[float] = []
    if sensor_checkout is not None:  # both checkouts in fresh subprocesses, alternating (same load)
        here = str(Path(__file__).resolve().parents[1])
        for _ in range(3):
            own_ratios.append(sensor_baseline(here, b, size, k, repeats))
            base_ratios.append(sensor_baseline(sensor_checkout, b, size, k, repeats))
    floor = med["floor: invariant FFT blur per image"]
    rows = []
    for name, t in med.items():
        rows.append([f"{size}²", name, b / t, t / b * 1e3, t / floor])
    total = med["svblur RandomLensBlur (per-sample lenses)"] / floor
    part_f = med["  part: per-sample PSF fields (settings + kernels)"] / floor
    part_o = med["  part: operator (overlap-add)"] / floor
    verdict = "meets" if total <= 3.0 else "misses"
    sensor_ratio = med[SENSOR_ROW] / floor
    capture_ratio = med["  part: Sensor.capture (mosaic, noise, quantisation; ISO per sample)"] / floor
    v1_ratio = med[V3_ROW] / floor
    auto_ratio = med[AUTO_ROW] / floor
    bound_ratio = med[SENSOR_BOUND_ROW] / floor
    fast_capture_ratio = med["  part: Sensor.capture(normals='inverse_cdf')"] / floor
    note = (f"{size}²: svblur chose grid {plan.grid[0]}x{plan.grid[1]}, K={k}, model {plan.model}, operator "
            f"{plan.path}/{plan.method} (tiling {op.plan(x.shape).tiling!r}); the invariant layer ran "
            f"{inv.last_plan.path if inv.last_plan else '?'}. Per-sample lenses cost {total:.2g}× the floor "
            f"({verdict} the 3× target): the operator alone {part_o:.2g}×, building the {b} per-sample PSF fields "
            f"{part_f:.2g}×."
            + (f" The parent commit's code: {med['parent commit: RandomLensBlur (per-sample lenses)'] / floor:.2g}×."
               if parent_cls is not None else "")
            + f" The sensor stage (RandomSensor, demosaic included) costs {sensor_ratio:.2g}× the floor "
            f"(with shot_noise='auto' {auto_ratio:.2g}×; its bound, the mosaic read, the normals and the RGB write "
            f"alone, {bound_ratio:.2g}×; the previous default, noise version 3, measured beside it: "
            f"{v1_ratio:.2g}×, so {v1_ratio / sensor_ratio:.2g}× faster), "
            f"its capture (mosaic, noise, quantisation) {capture_ratio:.2g}× with torch.randn, "
            f"{fast_capture_ratio:.2g}× with the inverse-CDF normals (target 0.2×: "
            f"{'met' if sensor_ratio <= 0.2 else 'met by the capture' if fast_capture_ratio <= 0.2 else 'missed'})")
    if base_ratios:
        note += (f"; machine load {os.getloadavg()[0]:.1f}; side by side with {sensor_checkout!r} (its default "
                 f"RandomSensor; alternating fresh processes, each over its floor): this "
                 f"checkout {', '.join(f'{r:.2g}×' for r in own_ratios)}, that one "
                 f"{', '.join(f'{r:.2g}×' for r in base_ratios)}")
    note += ". " + _tolerance_note(size, b, repeats, med, fixed, copies, n_ops) + "."
    return rows, note


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 images at 128² only (for iterating)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--no-write", action="store_true", help="print only; do not update docs/benchmarks.md")
    ap.add_argument("--parent", default=None, help="checkout whose RandomLensBlur is timed as a regression row")
    ap.add_argument("--sensor-baseline", metavar="CHECKOUT", default=None,
                    help="also time RandomSensor of another checkout (e.g. a git worktree of main), CPU only")
    ap.add_argument("--only-sensor", action="store_true",
                    help="time only the floor and the sensor rows (thread CPU time); writes augmentation-sensor")
    ap.add_argument("--only-tolerances", action="store_true",
                    help="time only the tolerance rows (and the floor); writes the section augmentation-tolerances")
    args = ap.parse_args(argv)
    # time every row in the allocator state of a running training loop, not a young process's
    settle_allocator(torch.device(args.device))
    if args.only_tolerances:
        return _main_tolerances(args)
    if args.only_sensor:
        return _main_sensor(args)
    parent_cls = load_parent_augment(args.parent) if args.parent else None
    device = torch.device(args.device)
    configs = [(8, 128)] if args.quick else [(32, 256), (32, 512)]
    rows, notes = [], []
    for b, size in configs:
        r, n = bench_size(b, size, args.repeats, device, parent_cls, args.sensor_baseline)
        rows += r
        notes.append(n)
    table = markdown_table(["size", f"what (batch of {configs[0][0]} RGB)", "images/s", "ms/image",
                            "× floor"], rows)
    text = "\n".join([
        "## Augmentation throughput (scripts/bench_augment.py)",
        "",
        env_line() + f"; medians of {args.repeats} round-robin repeats; '× floor' = time per image relative to one "
        "invariant FFT blur per image with the same kernel size. Target: svblur per-sample lenses ≤ 3× the floor "
        "at 256², batch 32 (issue 21; it was ≤ 4×). glibc's allocator settled first (a > 32 MiB-class tensor "
        "freed, as in any running training loop: `_benchtools.settle_allocator`).",
        "",
        table,
        "",
        *[f"- {n}" for n in notes],
    ])
    print(text)
    if not args.no_write and not args.quick:
        # the GPU figures get their own section (scripts/gpu_check.sh), next to the CPU ones
        write_section("augmentation" if device.type == "cpu" else f"augmentation-{device.type}", text)
    return 0


def _main_sensor(args: argparse.Namespace) -> int:
    device = torch.device(args.device)
    configs = [(8, 128)] if args.quick else [(32, 256), (32, 512)]
    rows, notes = [], []
    for b, size in configs:
        r, n = bench_sensor(b, size, args.repeats, device, args.sensor_baseline)
        rows += r
        notes.append(n)
    table = markdown_table(["size", f"what (batch of {configs[0][0]} RGB)", "images/s", "ms/image", "× floor"], rows)
    text = "\n".join([
        "## The sensor stage (scripts/bench_augment.py --only-sensor)", "",
        env_line() + f"; medians of {args.repeats} round-robin repeats of the thread's CPU time; '× floor' = time "
        "per image relative to one invariant FFT blur per image (K = 13). Target (issue 20): RandomSensor ≤ 0.2× "
        "the floor at 256², batch 32.", "",
        table, "", *[f"- {n}." for n in notes]])
    print(text)
    if not args.no_write and not args.quick:
        write_section("augmentation-sensor" if device.type == "cpu" else f"augmentation-sensor-{device.type}", text)
    return 0


def _main_tolerances(args: argparse.Namespace) -> int:
    device = torch.device(args.device)
    configs = [(8, 128)] if args.quick else [(32, 256), (32, 512)]
    rows, notes = [], []
    for b, size in configs:
        r, n = bench_tolerances(b, size, args.repeats, device)
        rows += r
        notes.append(n)
    table = markdown_table(["size", f"what (batch of {configs[0][0]} RGB)", "images/s", "ms/image", "× floor"], rows)
    text = "\n".join([
        "## Augmentation with manufactured copies (scripts/bench_augment.py --only-tolerances)", "",
        env_line() + f"; machine load {os.getloadavg()[0]:.1f}; medians of {args.repeats} round-robin repeats.", "",
        table, "", *[f"- {n}." for n in notes]])
    print(text)
    if not args.no_write and not args.quick:
        write_section("augmentation-tolerances" if device.type == "cpu" else f"augmentation-tolerances-{device.type}",
                      text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
