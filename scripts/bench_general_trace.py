"""The general tracer against the symmetric one, and a tolerance Monte-Carlo (issue 19).

1. Cost: the same rays through the same symmetric lens by ``trace_through`` (the symmetric fast
   path) and by ``trace_general_rays``, side by side in one run.
2. Monte-Carlo over ``Tolerances.standard`` (±0.02 mm decentre, ±1' tilt, ±0.05 mm thickness,
   ±2 fringes, ±5e-4 n_d, ±0.5 V_d; normal, ±2σ; refocused along the real axis) on the Cooke
   triplet and the double Gauss: per manufactured copy, the RMS spot radius at the four image
   corners (field angles ±θ/√2 in x and y, θ the lens's field) on its sensor, the corner-to-corner
   difference (max − min over the corners, over the nominal corner RMS), and the tilt of the
   best-focus surface through the corners (arcmin): each corner's best focus along z is the
   least-squares one of its rays, dz* = −Σ (p − p̄)·(u − ū)/Σ |u − ū|², u the ray slopes.

3. ``--field``: the cost of a non-symmetric PSF field against a symmetric one of the same size
   (``PSFField(model="real_rays")``, same image, grid and K, the Cooke triplet's three wavelengths):
   the symmetric lens by its fast path (octant symmetry) and by ``tracer="general"`` (every node
   traced), a y-decentred copy (mirror symmetry about the y–z plane: half the nodes) and an x- and
   y-decentred one (every node), in interleaved rounds; its own section of docs/benchmarks.md.

Run: ``python scripts/bench_general_trace.py [--draws N] [--field]``; writes its section of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import functools
import math
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from _benchtools import env_line, markdown_table, timeit, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.lenses import raytrace as rt  # noqa: E402
from svblur.lenses.general_trace import GeneralRays, general_system, trace_general, trace_general_rays  # noqa: E402
from svblur.lenses.tolerances import Tolerances  # noqa: E402


def cost_rows(n_rays: int) -> list[list[object]]:
    rows = []
    g = torch.Generator().manual_seed(0)
    for name in ("cooke_triplet", "double_gauss"):
        p = getattr(presets, name)()
        sysm = rt.ray_system(p)
        gs = general_system(p)
        r = float(p.paraxial().entrance_pupil.radius)
        x = (torch.rand(n_rays, generator=g, dtype=torch.float64) - 0.5) * r
        y = (torch.rand(n_rays, generator=g, dtype=torch.float64) - 0.5) * r
        z = torch.full_like(x, -3.0)
        L = (torch.rand(n_rays, generator=g, dtype=torch.float64) - 0.5) * 0.1
        M = torch.zeros_like(L)
        N = torch.sqrt(1 - L * L)
        zero = torch.zeros_like(x)
        sym_rays = rt._Rays(x, y, z, L, M, N, zero, torch.zeros(x.shape, dtype=torch.int8))
        gen_rays = GeneralRays(torch.stack((x, y, z), -1), torch.stack((L, M, N), -1), zero,
                               torch.zeros(x.shape, dtype=torch.int8))
        idx = sysm.index[..., :1, :]

        sym = functools.partial(rt.trace_through, sym_rays, sysm, idx, 0, sysm.n_surfaces, nd=1)
        gen = functools.partial(trace_general_rays, gs, gen_rays, to_image=False)
        # interleaved pairs (the machine is shared and noisy): the median of the per-pair ratios
        ts_all, tg_all, ratios = [], [], []
        for _ in range(15):
            ts, _ = timeit(sym, repeats=1, warmup=0)
            tg, _ = timeit(gen, repeats=1, warmup=0)
            ts_all.append(ts)
            tg_all.append(tg)
            ratios.append(tg / ts)
        rows.append([name, n_rays, statistics.median(ts_all) * 1e3, statistics.median(tg_all) * 1e3,
                     statistics.median(ratios)])
    return rows


def _corner_stats(p: object, theta: float) -> tuple[list[float], float]:
    """RMS spot radius at the four corners (mm) and the best-focus tilt through them (arcmin)."""
    corners = [(theta, theta), (-theta, theta), (theta, -theta), (-theta, -theta)]
    fx = torch.tensor([c[0] for c in corners], dtype=torch.float64)
    fy = torch.tensor([c[1] for c in corners], dtype=torch.float64)
    tr = trace_general(p, (fx, fy), n_radial=4, n_angular=8)  # type: ignore[arg-type]
    rms, dz, cx, cy = [], [], [], []
    for k in range(4):
        v = tr.valid[k]
        x, y = tr.x[k][v], tr.y[k][v]
        d = tr.direction[k][v]
        u, w = d[:, 0] / d[:, 2], d[:, 1] / d[:, 2]
        ex, ey, eu, ew = x - x.mean(), y - y.mean(), u - u.mean(), w - w.mean()
        rms.append(float(torch.sqrt((ex * ex + ey * ey).mean())))
        dz.append(float(-(ex * eu + ey * ew).sum() / (eu * eu + ew * ew).sum()))
        cx.append(float(x.mean()))
        cy.append(float(y.mean()))
    # plane dz = a + b x + c y through the four corners (least squares)
    A = torch.tensor([[1.0, a, b] for a, b in zip(cx, cy, strict=True)], dtype=torch.float64)
    coef = torch.linalg.lstsq(A, torch.tensor(dz, dtype=torch.float64).unsqueeze(-1)).solution[:, 0]
    tilt = math.degrees(math.atan(math.hypot(float(coef[1]), float(coef[2])))) * 60
    return rms, tilt


def montecarlo_rows(draws: int) -> list[list[object]]:
    rows = []
    for name in ("cooke_triplet", "double_gauss"):
        p = getattr(presets, name)()
        theta = float(torch.as_tensor(p.field_angle)) / math.sqrt(2) if p.field_angle is not None else 10.0
        nominal, tilt0 = _corner_stats(p, theta)
        ref = sum(nominal) / 4
        budget = Tolerances.standard(p)
        g = torch.Generator().manual_seed(0)
        diffs, tilts = [], []
        for _ in range(draws):
            q = budget.sample(p, g)
            rms, tilt = _corner_stats(q, theta)
            diffs.append((max(rms) - min(rms)) / ref)
            tilts.append(tilt)
        dt = torch.tensor(diffs)
        tt = torch.tensor(tilts)
        rows.append([name, len(budget.items), draws, ref * 1e3, float((max(nominal) - min(nominal)) / ref),
                     float(dt.median()), float(dt.quantile(0.9)), tilt0, float(tt.median()), float(tt.quantile(0.9))])
    return rows


def field_rows(rounds: int, image_size: tuple[int, int], pixel_pitch: float, grid: tuple[int, int],
               kernel_size: int) -> list[list[object]]:
    """Median build time of each field kind over interleaved rounds, and its ratio to the symmetric field."""
    from svblur import PSFField
    from svblur.lenses.tolerances import Tolerance

    p = presets.cooke_triplet()
    dy = Tolerances([Tolerance("TEDY", 0, 1, 0.02, 0.02, "uniform")], refocus=False).apply(p, [0.02])
    dxy = Tolerances([Tolerance("TEDX", 0, 1, 0.02, 0.02, "uniform"), Tolerance("TEDY", 0, 1, 0.02, 0.02, "uniform")],
                     refocus=False).apply(p, [0.02, 0.02])
    cases = [("symmetric lens, symmetric fast path", p, {}), ("symmetric lens, tracer='general'", p,
             {"tracer": "general"}), ("y-decentred copy (mirror x)", dy, {}), ("x- and y-decentred copy", dxy, {})]
    times: dict[str, list[float]] = {c[0]: [] for c in cases}
    built: dict[str, object] = {}
    for _ in range(rounds):
        for name, lens, kw in cases:
            t0 = time.perf_counter()
            built[name] = PSFField(lens, image_size, pixel_pitch, grid=grid, kernel_size=kernel_size, **kw)
            times[name].append(time.perf_counter() - t0)
    base = times[cases[0][0]]
    rows = []
    for name, _, _ in cases:
        f = built[name]
        ratios = [t / b for t, b in zip(times[name], base, strict=True)]
        rows.append([name, f.n_kernels_computed, statistics.median(times[name]) * 1e3,  # type: ignore[attr-defined]
                     statistics.median(ratios),
                     statistics.median(times[name]) * 1e3 / f.n_kernels_computed])  # type: ignore[attr-defined]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--cost-only", action="store_true", help="print the cost table only (writes nothing)")
    ap.add_argument("--field", action="store_true", help="the non-symmetric field's cost (its own section)")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.field:
        size, pitch, grid, K = (240, 320), 0.05, (6, 8), 15
        load0 = os.getloadavg()[0]
        table = markdown_table(["field", "kernels traced", "build ms (median)", "/ symmetric (median of rounds)",
                                "ms per traced kernel"], field_rows(args.rounds, size, pitch, grid, K))
        text = (f"## A non-symmetric PSF field against a symmetric one (scripts/bench_general_trace.py --field)\n\n"
                f"{env_line()}; machine load {load0:.1f} before, {os.getloadavg()[0]:.1f} after. "
                f"`PSFField(p, {size}, {pitch}, grid={grid}, kernel_size={K})`, model real_rays, the Cooke "
                f"triplet's three wavelengths, decentres 0.02 mm; {args.rounds} interleaved rounds. The build "
                "includes the chief-ray map and the 2-D warp table.\n\n" + table + "\n")
        print(text)
        if not args.no_write:
            write_section("bench_general_field", text)
        return
    cost = markdown_table(["lens", "rays", "symmetric ms", "general ms", "general / symmetric (median of 15 pairs)"],
                          cost_rows(args.rays))
    if args.cost_only:
        print(cost)
        return
    mc = markdown_table(
        ["lens", "operands", "draws", "nominal corner RMS µm", "nominal corner diff", "corner diff median",
         "corner diff p90", "nominal focus tilt '", "focus tilt median '", "focus tilt p90 '"],
        montecarlo_rows(args.draws),
    )
    text = (f"## General tracer and tolerance Monte-Carlo (scripts/bench_general_trace.py)\n\n{env_line()}; "
            f"machine load {os.getloadavg()[0]:.1f}.\n\nThe same rays, one wavelength, all surfaces:\n\n{cost}\n\n"
            "A standard tolerance budget (`Tolerances.standard`: ±0.02 mm, ±1', ±0.05 mm, ±2 fringes, "
            "±5e-4, ±0.5; normal ±2σ; refocused along the real axis); corner difference = (max − min) RMS spot "
            "over the four corners / nominal mean corner RMS; focus tilt = the best-focus plane through the "
            f"corners:\n\n{mc}\n")
    print(text)
    if not args.no_write:
        write_section("bench_general_trace", text)


if __name__ == "__main__":
    main()
