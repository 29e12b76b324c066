"""The polar operator (``PolarBlur``, issue 21): forward and adjoint beside the code before and beside
the Cartesian operator of a field with the same node count.

Per case (image ``N²``, kernel side ``K``, ``n_r`` rings from the axis to the corner, sectors per ring
by :func:`svblur.field.polar.ring_sectors` with at most 16, the ``radial`` rule, the ``boundary``)
one process times, in CPU time of its one torch thread (``time.process_time``; the machine may be
shared, so the ratios are what to read), interleaved over ``--repeats`` rounds, medians:

- ``fwd``/``adj``: this checkout's ``PolarBlur`` forward and adjoint of a 1-image, 1-channel float32
  image (random positive kernels: the cost does not depend on their values);
- ``parent fwd``/``parent adj``: the same with ``--parent DIR``'s ``svblur/`` (imported as the package
  ``svblur_parent``, as ``scripts/bench_operator.py`` does), and the largest relative difference of
  the two outputs (``max |new − old| / max |old|``, float32);
- ``cart fwd``/``cart adj``: ``SpatiallyVaryingBlur`` of a ``g × g`` grid, ``g = round(√n_terms)``
  (the same kernel count), same image and ``K``.

Default grid: the headline case (1024², K 31, 10 rings, cubic, zero: the ``bench_first_build``
polar field's layout) and each factor changed alone (512²/2048², K 15/63, 6 rings, linear, reflect);
``--full``: every combination (72 cases).

    python scripts/bench_polar_operator.py --parent ../base71 [--full] [--no-write]
"""
from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _benchtools import env_line, markdown_table, write_section  # noqa: E402
from svblur import SpatiallyVaryingBlur  # noqa: E402
from svblur.field.polar import ring_sectors  # noqa: E402
from svblur.operator.polar import PolarBlur, polar_layout  # noqa: E402

HEADLINE = (1024, 31, 10, "cubic", "zero")
OTHER = {0: (512, 2048), 1: (15, 63), 2: (6,), 3: ("linear",), 4: ("reflect",)}
FULL = ((512, 1024, 2048), (15, 31, 63), (6, 10), ("linear", "cubic"), ("zero", "reflect"))


def load_parent_polar(root: str):
    """``root/svblur`` imported as the package ``svblur_parent``; returns its ``(PolarBlur, polar_layout)``."""
    from bench_operator import load_parent  # noqa: PLC0415 - the same loader as the operator benchmark

    load_parent(root)
    from svblur_parent.operator.polar import PolarBlur as ParentBlur  # noqa: PLC0415
    from svblur_parent.operator.polar import polar_layout as parent_layout  # noqa: PLC0415
    return ParentBlur, parent_layout


def cases(full: bool) -> list[tuple]:
    if full:
        return list(itertools.product(*FULL))
    out = [HEADLINE]
    for i, values in OTHER.items():
        for v in values:
            c = list(HEADLINE)
            c[i] = v
            out.append(tuple(c))
    return out


def layout_args(n: int, n_rings: int) -> tuple[list[float], tuple[int, ...]]:
    """Ring radii from the axis to the corner of an ``n × n`` image and their sector counts (≤ 16)."""
    radii = torch.linspace(0.0, math.sqrt(2.0) * (n - 1) / 2, n_rings, dtype=torch.float64)
    return radii.tolist(), ring_sectors(radii, 16)


def interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median CPU time (s) of each function, the functions run in turn in every round (one warm-up)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.process_time()
            fn()
            times[name].append(time.process_time() - t0)
    return {name: statistics.median(v) for name, v in times.items()}


def rel_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parent", default=None, help="checkout whose svblur/ is timed beside (e.g. ../base71)")
    ap.add_argument("--full", action="store_true", help="every combination of the grid (72 cases)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--case", action="append", default=None,
                    help="only this case, N/K/rings/radial/boundary (e.g. 2048/31/10/cubic/zero); repeatable")
    ap.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = ap.parse_args()
    torch.set_num_threads(1)
    parent = load_parent_polar(args.parent) if args.parent else None
    gen = torch.Generator().manual_seed(0)
    rows = []
    todo = cases(args.full) if args.case is None else [
        (int(n), int(kk), int(r), rad, bd) for n, kk, r, rad, bd in (c.split("/") for c in args.case)]
    for n, K, n_rings, radial, boundary in todo:
        radii, sectors = layout_args(n, n_rings)
        lay = polar_layout(radii, sectors, radial)
        k = torch.rand(lay.n_terms, K, K, generator=gen)
        k = k / k.sum((-1, -2), keepdim=True)
        x = torch.rand(1, 1, n, n, generator=gen)
        op = PolarBlur(k, lay, (n, n), boundary=boundary)
        g = max(1, round(math.sqrt(lay.n_terms)))
        cart = SpatiallyVaryingBlur(torch.rand(g, g, K, K, generator=gen) / (K * K), boundary=boundary)
        fns = {"fwd": lambda op=op, x=x: op(x), "adj": lambda op=op, x=x: op.adjoint(x),
               "cfwd": lambda cart=cart, x=x: cart(x), "cadj": lambda cart=cart, x=x: cart.adjoint(x)}
        diff = ""
        if parent is not None:
            pop = parent[0](k, parent[1](radii, sectors, radial), (n, n), boundary=boundary)
            fns["pfwd"], fns["padj"] = (lambda pop=pop, x=x: pop(x)), (lambda pop=pop, x=x: pop.adjoint(x))
            diff = f"{max(rel_diff(op(x), pop(x)), rel_diff(op.adjoint(x), pop.adjoint(x))):.1e}"
        t = interleaved(fns, args.repeats)
        row = [f"{n}²", K, f"{n_rings} ({lay.n_terms})", radial, boundary, f"{op._plan.tile}/{op._plan.fft}",
               t["fwd"] * 1e3, t["adj"] * 1e3]
        if parent is not None:
            row += [t["pfwd"] * 1e3, t["padj"] * 1e3, t["pfwd"] / t["fwd"], t["padj"] / t["adj"], diff]
        row += [g, t["cfwd"] * 1e3, t["cadj"] * 1e3, t["fwd"] / t["cfwd"]]
        rows.append(row)
        print(" | ".join(str(v) if not isinstance(v, float) else f"{v:.3g}" for v in row), flush=True)
    head = ["image", "K", "rings (terms)", "radial", "boundary", "tile/FFT", "fwd ms", "adj ms"]
    if parent is not None:
        head += ["parent fwd ms", "parent adj ms", "fwd speed-up", "adj speed-up", "max rel diff"]
    head += ["cart grid", "cart fwd ms", "cart adj ms", "polar/cart fwd"]
    md = "\n".join([
        "## Polar operator (`scripts/bench_polar_operator.py`)", "",
        f"{env_line()}. CPU time of one thread, median of {args.repeats} interleaved rounds, float32, one "
        "image; *parent* = `" + str(args.parent) + "`; *cart*: `SpatiallyVaryingBlur` of a `g × g` grid "
        "with about the polar field's kernel count; *max rel diff*: of the forward and adjoint outputs, "
        "this checkout against the parent.", "", markdown_table(head, rows)])
    print(md)
    if not args.no_write:
        print("wrote", write_section("polar_operator", md))


if __name__ == "__main__":
    main()
