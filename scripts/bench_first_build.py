"""First builds against warm ones (issue 21 item 3): real-ray, diffraction and polar fields of a new
lens, and a RandomLensBlur batch with a new prescription per sample, measured in fresh subprocesses,
side by side with the code before (``--parent DIR``).

Per tree and case, one subprocess (nothing cached but the imports) times, CPU time of its one torch
thread (``time.process_time``; the machine is shared, so the ratios are what to read):

- fields (Cooke triplet, 1024², K 31, its 3 wavelengths): **first** = the first build in the process;
  **new** = the median of three builds of new lenses (the triplet scaled by 1.002, 1.003, 1.004: every
  ray changes); **warm** = the median of three rebuilds of the first lens; then one operator forward of
  a 1024² image (median of 3). ``real_rays``: an 8×8 grid (10 kernels) at the full-field pitch;
  ``diffraction``: 4×4 at 4 µm pixels; ``polar``: ``PSFField(layout="polar", n_radii=10, sectors=16)``
  (10 kernel evaluations, real rays).
- ``RandomLensBlur(lenses=cooke_triplet, model="real_rays")``, sensor shift ±0.02 mm and aperture
  ×0.8-1.2 drawn per sample (so every sample is a new prescription and a new field), batch 4 of 256²
  grey images: **first** = the first batch, **warm** = the median of the next three batches (new
  draws each); the "forward" column is one 256² operator forward of the last field.

    python scripts/bench_first_build.py [--parent ../kernelcost-parent] [--repeats 3] [--no-write]

Each column is the median over ``--repeats`` fresh processes per tree (trees alternating process by
process, so that both see the same load); ``first / warm`` and ``new / warm`` are medians of the
per-process ratios (a process's first and warm builds share its load).

``--stages``: instead, the stage table of the first, new-lens and warm builds (``real_rays``,
``diffraction``, ``polar``, ``augment``): the inclusive CPU time and the minor page faults of each named stage
(functions of svblur wrapped in the subprocess; names a tree lacks are skipped), medians over
``--repeats`` fresh processes per tree. ``--settled`` first puts glibc's allocator in the state of a
process that has freed a large tensor (:func:`_benchtools.settle_allocator`), which separates what
a young allocator pays (every block above 128 KiB mapped and faulted in anew) from what only the
first build pays (the build's working set touched for the first time, torch's and numpy's first
calls, the aim of a lens traced for the first time).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchtools import env_line, markdown_table, write_section  # noqa: E402

_WORKER = r'''
import json, math, resource, statistics, sys, time, warnings
import torch
torch.set_num_threads(1)
warnings.simplefilter("ignore")
from svblur import presets
case = sys.argv[1]
lens = presets.cooke_triplet()
cpu = time.process_time

def fwd_time(op, x):
    op(x)
    fw = []
    for _ in range(3):
        t0 = cpu(); op(x); fw.append(cpu() - t0)
    return statistics.median(fw)

if case == "augment":
    from svblur.augmentation import RandomLensBlur
    from svblur.lenses.raytrace import field_from_angle
    H = 256
    full = float(field_from_angle(lens, float(lens.field_angle))[1])
    pitch = full / (math.sqrt(2.0) * (H - 1) / 2)
    aug = RandomLensBlur(lenses=lens, pixel_pitch=pitch, model="real_rays", sensor_shift=(-0.02, 0.02),
                         aperture_scale=(0.8, 1.2), p=1.0, generator=torch.Generator().manual_seed(0))
    x = torch.rand(4, 1, H, H, generator=torch.Generator().manual_seed(1))
    times = []
    for _ in range(4):
        t0 = cpu(); aug(x); times.append(cpu() - t0)
    fld = aug.prescription_pool.last_fields[-1]
    print(json.dumps({"first": times[0], "new": None, "warm": statistics.median(times[1:]),
                      "forward": fwd_time(fld.operator(), x[:1]), "kernels": int(fld.n_kernels_computed)}))
    sys.exit()

from svblur.field import PSFField
from svblur.lenses.raytrace import field_from_angle
H = 1024
if case in ("real_rays", "polar"):
    full = float(field_from_angle(lens, float(lens.field_angle))[1])
    pitch = full / (math.sqrt(2.0) * (H - 1) / 2)
    kw = dict(grid=8, model="real_rays") if case == "real_rays" else dict(layout="polar", n_radii=10, sectors=16)
else:
    pitch, kw = 0.004, dict(grid=4, model="diffraction")
faults = {"first": 0, "new": [], "warm": []}  # minor page faults: fresh memory the build touches
def build(l, kind):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0 = cpu()
    f = PSFField(l, (H, H), pitch, kernel_size=31, **kw)
    t = cpu() - t0
    got = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    if kind == "first":
        faults["first"] = got
    else:
        faults[kind].append(got)
    return t, f
t_first, f = build(lens, "first")
news = [lens.scaled(1.002 + 0.001 * i) for i in range(3)]  # made before the clock starts
t_new = statistics.median(build(l, "new")[0] for l in news)
t_warm = statistics.median(build(lens, "warm")[0] for _ in range(3))
x = torch.rand(1, 1, H, H, generator=torch.Generator().manual_seed(0))
print(json.dumps({"first": t_first, "new": t_new, "warm": t_warm, "forward": fwd_time(f.operator(), x),
                  "kernels": int(f.n_kernels_computed),
                  "faults": [faults["first"], statistics.median(faults["new"]), statistics.median(faults["warm"])]}))
'''

CASES = ("real_rays", "diffraction", "polar", "augment")

# (label, module, attribute[, class]): the stages of a build, outermost first; wrapped where they are
# defined and wherever a module of svblur imported them by name
STAGES = (
    ("build (total)", "", "", ""),
    ("settings (real-ray suggestion)", "svblur.field.settings", "suggest_real_ray_settings", ""),
    ("distortion table (field/real_rays)", "svblur.field.real_rays", "real_distortion_table", ""),
    ("  chief_ray_table (raytrace)", "svblur.lenses.raytrace", "chief_ray_table", ""),
    ("node bookkeeping (place nodes)", "svblur.field.field", "_place_nodes", "PSFField"),
    ("  symmetry plan", "svblur.field.field", "_symmetry_plan", ""),
    ("  rebuild from the octant", "svblur.field.field", "_rebuild", ""),
    ("kernels: real_ray_kernel (psf)", "svblur.psf.real_rays", "real_ray_kernel", ""),
    ("  coarse trace (_trace_map)", "svblur.psf.real_rays", "_trace_map", ""),
    ("  kernels from the map (_traced_kernels)", "svblur.psf.real_rays", "_traced_kernels", ""),
    ("    ray-map upsampling", "svblur.psf.real_rays", "_upsample_ray_map", ""),
    ("polar: ring spots and terms", "svblur.field.polar", "_real_spot_terms", "PolarPSFField"),
    ("  ring trace (half pupil, mirrored)", "svblur.field.polar", "_mirrored_ring_trace", ""),
    ("  rotated spot kernels", "svblur.field.polar", "rotated_spot_kernels", ""),
    ("  ring layout (polar_layout)", "svblur.operator.polar", "polar_layout", ""),
    ("diffraction: kernels (prescription_diffraction_kernel)", "svblur.psf.real_pupil",
     "prescription_diffraction_kernel", ""),
    ("  traces and ray table (_traces)", "svblur.psf.real_pupil", "_traces", ""),
    ("    ray table images (_table_images_numpy)", "svblur.psf.real_pupil", "_table_images_numpy", ""),
    ("    table extension operator (_extension_operator)", "svblur.psf.real_pupil", "_extension_operator", ""),
    ("  inverse-map fit (_fit_numpy)", "svblur.psf.real_pupil", "_fit_numpy", ""),
    ("  pupils and transforms (pupil_kernel)", "svblur.psf.pupil_transform", "pupil_kernel", ""),
    ("    pupils at n (_interpolated_pupil)", "svblur.psf.real_pupil", "_interpolated_pupil", ""),
    ("      table refinement (_refined)", "svblur.psf.real_pupil", "_refined", ""),
    ("    DFT products (matrix_dft)", "svblur.psf._czt", "matrix_dft", ""),
    ("trace_rays (all calls)", "svblur.lenses.raytrace", "trace_rays", ""),
    ("  aim of the field points (_aim_real_mapped)", "svblur.lenses.raytrace", "_aim_real_mapped", ""),
    ("    aim fit of a new lens (_aim_real)", "svblur.lenses.raytrace", "_aim_real", ""),
    ("splat (psf.rays._rasterize, all calls)", "svblur.psf.rays", "_rasterize", ""),
    ("augment: field of a sample", "svblur.augmentation.prescriptions", "real_ray_field", "PrescriptionPool"),
    ("augment: apply (warp + operator)", "svblur.field.field", "apply", "PSFField"),
    ("  warp (distortion remap)", "svblur.field.field", "warp", "PSFField"),
    ("  operator forward", "svblur.operator.blur", "forward", "SpatiallyVaryingBlur"),
)

_STAGE_WORKER = r'''
import importlib, json, math, os, resource, statistics, sys, time, warnings
import torch
torch.set_num_threads(1)
warnings.simplefilter("ignore")
case, stages = sys.argv[1], json.loads(sys.argv[2])
cpu = time.process_time
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
from svblur import presets
from svblur.field import PSFField
from svblur.lenses.raytrace import field_from_angle
import svblur.augmentation, svblur.field.polar, svblur.operator.polar, svblur.psf.rays  # noqa: F401
import svblur.psf._czt, svblur.psf.pupil_transform, svblur.psf.real_pupil  # noqa: F401
acc = {}
def wrap(f, label):
    def w(*a, **k):
        t0, f0 = cpu(), faults()
        try:
            return f(*a, **k)
        finally:
            t, n = acc.get(label, (0.0, 0))
            acc[label] = (t + cpu() - t0, n + faults() - f0)
    return w
for label, mod, attr, cls in stages[1:]:
    try:
        owner = getattr(importlib.import_module(mod), cls) if cls else importlib.import_module(mod)
        f = owner.__dict__[attr] if cls else getattr(owner, attr)
    except (ImportError, AttributeError, KeyError):
        continue  # a tree without this stage
    w = wrap(f, label)
    setattr(owner, attr, w)
    if not cls:  # from-imports of the same function elsewhere in svblur
        for m in list(sys.modules.values()):
            if getattr(m, "__name__", "").startswith("svblur") and getattr(m, attr, None) is f:
                setattr(m, attr, w)
if os.environ.get("SVBLUR_BENCH_SETTLED"):
    sys.path.insert(0, os.environ["SVBLUR_BENCH_SCRIPTS"])
    from _benchtools import settle_allocator
    settle_allocator(torch.device("cpu"))
lens = presets.cooke_triplet()
out = {}
def timed(tag, fn):
    acc.clear()
    t0, f0 = cpu(), faults()
    fn()
    acc[stages[0][0]] = (cpu() - t0, faults() - f0)
    out[tag] = dict(acc)
if case == "augment":
    from svblur.augmentation import RandomLensBlur
    H = 256
    full = float(field_from_angle(lens, float(lens.field_angle))[1])
    aug = RandomLensBlur(lenses=lens, pixel_pitch=full / (math.sqrt(2.0) * (H - 1) / 2), model="real_rays",
                         sensor_shift=(-0.02, 0.02), aperture_scale=(0.8, 1.2), p=1.0,
                         generator=torch.Generator().manual_seed(0))
    x = torch.rand(4, 1, H, H, generator=torch.Generator().manual_seed(1))
    for tag in ("first", "new", "new2", "warm", "warm2"):  # every batch draws new prescriptions
        timed(tag, lambda: aug(x))
else:
    H = 1024
    full = float(field_from_angle(lens, float(lens.field_angle))[1])
    pitch = full / (math.sqrt(2.0) * (H - 1) / 2)
    if case == "diffraction":
        pitch, kw = 0.004, dict(grid=4, model="diffraction")
    else:
        kw = dict(grid=8, model="real_rays") if case == "real_rays" else dict(layout="polar", n_radii=10, sectors=16)
    news = [lens.scaled(1.002 + 0.001 * i) for i in range(2)]
    for tag, l in (("first", lens), ("new", news[0]), ("new2", news[1]), ("warm", lens), ("warm2", lens)):
        timed(tag, lambda: PSFField(l, (H, H), pitch, kernel_size=31, **kw))
print(json.dumps(out))
'''


def _stage_rows(tree: Path, name: str, case: str, repeats: int, settled: bool) -> list[list[object]]:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               SVBLUR_BENCH_SCRIPTS=str(Path(__file__).resolve().parent))
    if settled:
        env["SVBLUR_BENCH_SETTLED"] = "1"
    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", _STAGE_WORKER, case, json.dumps(STAGES)], env=env, cwd=tree,
                             capture_output=True, text=True, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))

    def med(tag: str, label: str, i: int) -> float:
        # new and warm: the lower of the two builds of a run, then the median over runs
        tags = (tag,) if tag == "first" else (tag, tag + "2")
        return statistics.median(min(r[t].get(label, (0.0, 0))[i] for t in tags) for r in runs)

    rows = []
    for label, *_ in STAGES:
        if not any(label in r["first"] for r in runs):
            continue
        f, n, w = (med(t, label, 0) * 1e3 for t in ("first", "new", "warm"))
        pf = "/".join(f"{med(t, label, 1):.0f}" for t in ("first", "new", "warm"))
        rows.append([case, name, label, f, n, w, f - w, pf])
    return rows


def stages_main(trees: dict[str, Path], cases: list[str], repeats: int, settled: bool, write: bool) -> str:
    load0 = os.getloadavg()[0]
    rows: list[list[object]] = []
    for case in cases:
        for name, tree in trees.items():
            rows += _stage_rows(tree, name, case, repeats, settled)
    table = markdown_table(["case", "tree", "stage", "first (ms)", "new lens (ms)", "warm (ms)", "first − warm (ms)",
                            "page faults first/new/warm"], rows)
    text = ("### Where a first build's time goes (issue 21 item 3, `--stages`)\n\n"
            f"{env_line()} (1 thread per subprocess, its CPU time, inclusive per stage; minor page faults); "
            f"machine load {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; medians of {repeats} fresh "
            "processes per tree (new and warm: the lower of two builds per process). Cases as in the section "
            "above; augment: per batch of 4 (every batch draws new prescriptions, so its new = warm = a later batch)."
            + (" Allocator settled first (`settle_allocator`): what is left is what only a first build pays."
               if settled else " Young allocator (as a user's fresh process).") + "\n\n" + table)
    print(text)
    if write:
        write_section("bench_first_build_stages" + ("_settled" if settled else ""), text)
    return text


def _run(tree: Path, case: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    # cwd: ``python -c`` puts the working directory ahead of PYTHONPATH, so from another checkout's root
    # both columns would import that checkout's svblur
    out = subprocess.run([sys.executable, "-c", _WORKER, case], env=env, cwd=tree, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _table_row(case: str, name: str, rs: list[dict]) -> list[object]:
    """One row of the table from the fresh processes ``rs`` of a tree: medians of each column, the
    ratios to warm as medians of the per-process ratios."""
    med = statistics.median
    first, warm, fw = med(r["first"] for r in rs), med(r["warm"] for r in rs), med(r["forward"] for r in rs)
    has_new = rs[0]["new"] is not None
    new = med(r["new"] for r in rs) if has_new else None
    if "faults" in rs[0]:  # a diagnostic, not a column: the first build's fresh pages against the rebuilds'
        f = [med(r["faults"][i] for r in rs) for i in range(3)]
        print(f"{case} / {name}: minor page faults first {f[0]:.0f}, new lens {f[1]:.0f}, warm {f[2]:.0f} "
              f"(medians of {len(rs)} processes)")
    return [case, name, rs[0]["kernels"], first, "" if new is None else new, warm, fw, first / fw,
            "" if new is None else new / fw, warm / fw, med(r["first"] / r["warm"] for r in rs),
            med(r["new"] / r["warm"] for r in rs) if has_new else ""]


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parent", default=None, help="a checkout of the code before, timed beside")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--stages", action="store_true", help="the stage table instead (per case)")
    ap.add_argument("--settled", action="store_true", help="with --stages: settle glibc's allocator first")
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per tree (medians)")
    args = ap.parse_args(argv)
    trees = {"this": Path(__file__).resolve().parents[1]}
    if args.parent:
        trees["parent"] = Path(args.parent).resolve()
    if args.stages:
        return stages_main(trees, args.cases.split(","), args.repeats, args.settled, not args.no_write)
    load0 = os.getloadavg()[0]
    rows = []
    for case in args.cases.split(","):
        runs: dict[str, list[dict]] = {name: [] for name in trees}
        for _ in range(max(args.repeats, 1)):
            for name, tree in trees.items():  # alternating trees, process by process
                try:
                    runs[name].append(_run(tree, case))
                except subprocess.CalledProcessError as err:  # e.g. a parent without the polar field
                    print(f"{case} / {name}: failed ({err.stderr.strip().splitlines()[-1] if err.stderr else err})")
        for name, rs in runs.items():
            if rs:
                rows.append(_table_row(case, name, rs))
    table = markdown_table(["case", "tree", "kernels", "first (s)", "new lens (s)", "warm (s)", "forward (s)",
                            "first / fwd", "new / fwd", "warm / fwd", "first / warm", "new / warm"], rows)
    text = ("### First builds against warm ones (issue 21 item 3)\n\n"
            f"{env_line()} (1 thread per subprocess, its CPU time); medians of {max(args.repeats, 1)} fresh processes "
            f"per tree, trees alternating (first / warm and new / warm: medians of the per-process ratios); "
            f"machine load {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end. "
            "Fields: the Cooke triplet, K = 31, 3 wavelengths, 1024²; "
            "real_rays on an 8×8 grid at the full-field pitch, diffraction on 4×4 at 4 µm pixels, polar = "
            "`layout=\"polar\"` with 10 rings and ≤ 16 sectors (10 kernel evaluations, real rays). first = the first "
            "build in a fresh process, new = a new lens (the triplet scaled by 1.002-1.004, median of 3), warm = "
            "the first lens again (median of 3); forward = one operator forward of the 1024² image (median of 3). "
            "augment = `RandomLensBlur(lenses=cooke_triplet, model=\"real_rays\")` with the sensor shift and the "
            "aperture drawn per sample (a new prescription per sample), batch 4 of 256²: first batch against "
            "the median of the next three (new draws each); its forward is one sample's 256² operator. "
            "Targets: first and new within 1.5× of warm, a new lens's real-ray field ≤ 2 forwards.\n\n" + table)
    print(text)
    if not args.no_write:
        write_section("bench_first_build", text)
    return text


if __name__ == "__main__":
    main()
