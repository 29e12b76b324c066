"""Worker of ``bench_psf_kernel.py --kernel-cost``: times one tree's kernels, prints JSON (run in a subprocess).

Each case is timed as the thread's CPU time (``time.process_time``, one torch thread), the median
of ``repeats`` after a warm-up call (cheap calls repeated until 0.3 s of CPU time), so that the
other processes of a shared machine change the figures less than wall time would. Imports svblur
from ``sys.path`` (the caller sets PYTHONPATH).
"""
from __future__ import annotations

import json
import math
import statistics
import sys
import time
import warnings

import torch


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    from svblur import presets, psf_kernel
    from svblur.lenses.raytrace import field_from_angle

    lens = presets.single_lens_camera(defocus=-0.084)
    pr = presets.cooke_triplet()
    full = float(field_from_angle(pr, float(pr.field_angle))[1])
    pitch_rr = full / (math.sqrt(2.0) * 1023 / 2)  # the 1024² sensor of the real-ray field benchmark
    f32 = torch.float32
    t16 = torch.linspace(0.0, 1.0, 16, dtype=f32)
    t64 = torch.linspace(0.0, 1.0, 64, dtype=f32)
    rr_x, rr_y = 0.6 * full * t16, 0.5 * full * t16
    df_y = 15.0 * t16

    # a new field point every call (the aim's warm start from the kept ones, no kept aim of its own),
    # and a new lens every call (its ray system, paraxial data and aim built afresh): issue 23
    gen = torch.Generator().manual_seed(23)

    def new_points(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        u = torch.rand(2, n, generator=gen, dtype=torch.float64)
        return 0.7 * full * u[0], 0.6 * full * u[1]

    made = iter([pr.scaled(1.0 + 1e-4 * (i + 1)) for i in range(120)])

    def new_lens():  # built before the timing while they last
        return next(made, None) or pr.scaled(1.0 - 1e-4 * float(torch.rand((), generator=gen)))

    def rr(lens, x, y):
        return psf_kernel(lens, x, y, pitch_rr, 31, model="real_rays", plane="sensor")

    cases = {
        "Lens gaussian": (lambda: psf_kernel(lens, 0.3, 0.2, 0.004, 31),
                          lambda: psf_kernel(lens, 0.3 * t64, 0.2 * t64, 0.004, 31), 64),
        "Lens diffraction": (lambda: psf_kernel(lens, 0.3, 0.2, 0.004, 31, model="diffraction"),
                             lambda: psf_kernel(lens, 0.3 * t64, 0.2 * t64, 0.004, 31, model="diffraction"), 64),
        "Cooke real_rays": (
            lambda: psf_kernel(pr, float(rr_x[9]), float(rr_y[9]), pitch_rr, 31, model="real_rays", plane="sensor"),
            lambda: psf_kernel(pr, rr_x, rr_y, pitch_rr, 31, model="real_rays", plane="sensor"), 16),
        "Cooke real_rays (new point)": (lambda: rr(pr, *(float(t) for t in new_points(1))),
                                       lambda: rr(pr, *new_points(16)), 16),
        "Cooke real_rays (new lens)": (lambda: rr(new_lens(), float(rr_x[9]), float(rr_y[9])),
                                      lambda: rr(new_lens(), rr_x, rr_y), 16),
        "Cooke diffraction": (
            lambda: psf_kernel(pr, 0.0, float(df_y[9]), 0.004, 31, model="diffraction", plane="sensor"),
            lambda: psf_kernel(pr, 0.0 * df_y, df_y, 0.004, 31, model="diffraction", plane="sensor"), 16),
    }
    only = sys.argv[2].split(",") if len(sys.argv) > 2 else list(cases)
    out: dict[str, dict[str, float | str]] = {}
    for name in only:
        single, batch, n = cases[name]
        row: dict[str, float | str] = {"n": n}
        for label, fn in (("single", single), ("batch", batch)):
            fn()
            ts: list[float] = []
            least = repeats if label == "single" or n == 64 else max(2, repeats // 2)
            # cheap calls repeat until 0.3 s of CPU time is spent (at most 300): a median that a busy
            # machine's preemptions do not move
            while len(ts) < least or (sum(ts) < 0.3 and len(ts) < 300):
                t0 = time.process_time()
                fn()
                ts.append(time.process_time() - t0)
            row[label] = statistics.median(ts)
        out[name] = row
    # the sampling the Cooke diffraction batch ran at (the issue asks for it stated)
    if "Cooke diffraction" in only:
        _, info = psf_kernel(pr, 0.0 * df_y, df_y, 0.004, 31, model="diffraction", plane="sensor", return_info=True)
        d = getattr(info, "diffraction", None) or info
        out["Cooke diffraction"]["sampling"] = (f"n = {d.pupil_samples}, s = {d.supersample}, window "
                                                f"{d.window}, Q = {float(d.Q.min()):.2f}-{float(d.Q.max()):.2f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
