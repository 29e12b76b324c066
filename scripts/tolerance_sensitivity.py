"""Closed-form first-order sensitivities of a nominal design against the exact traces and a Monte-Carlo (issue 19).

For the Cooke triplet and the double Gauss under ``Tolerances.standard`` (±0.02 mm decentre, ±1' tilt,
±0.05 mm thickness, ±2 fringes, ±5e-4 n_d, ±0.5 V_d; normal, ±2σ):

1. Each operand's closed form (``svblur.lenses.tolerances.first_order_sensitivities``: the focus shift
   ∂bfd/∂value of the surface operands, the image shift of the on-axis beam per mm of element decentre
   and per degree of element tilt) against the exact traces at ±h (central differences): the refocused
   paraxial image distance, and the on-axis ray's intercept traced through the perturbed copy by the
   general (real-ray) tracer.
2. The spreads they predict, root-sum-square over the budget (first order: independent errors add in
   quadrature, σ_k of each distribution), against Monte-Carlo copies: the compensator travel (how far
   refocusing moves the sensor; symmetric operands, ``Tolerances.apply_batch``) and the image shift of
   the on-axis beam (decentres and tilts, the sensor at the nominal focus).

Run: ``python scripts/tolerance_sensitivity.py [--draws N]``; writes its section of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from _benchtools import env_line, markdown_table, write_section  # noqa: E402
from svblur import presets  # noqa: E402
from svblur.lenses.general_trace import GeneralRays, general_system, trace_general_rays  # noqa: E402
from svblur.lenses.tolerances import Tolerance, Tolerances, first_order_sensitivities  # noqa: E402

F64 = torch.float64
STEPS = {"TTHI": 1e-4, "TRAD": 1e-3, "TFRN": 1e-2, "TIND": 1e-5, "TABB": 1e-3, "TEDX": 1e-4, "TEDY": 1e-4,
         "TETX": 1e-4, "TETY": 1e-4}
ELEMENT = ("TEDX", "TEDY", "TETX", "TETY")


def axial_hit(p) -> torch.Tensor:
    """Where the on-axis ray of an object at infinity meets the image plane (x, y), mm."""
    ray = GeneralRays(torch.tensor([[0.0, 0.0, -1.0]], dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64),
                      torch.zeros(1, dtype=F64), torch.zeros(1, dtype=torch.int8))
    return trace_general_rays(general_system(p), ray).position[0, :2]


def sigma(t: Tolerance) -> float:
    if t.distribution == "uniform":
        return (t.high - t.low) / math.sqrt(12.0)
    return (t.high - t.low) / (2.0 * t.n_sigma)  # normal (the truncated one is a little narrower)


def check_rows(name: str, p, budget: Tolerances) -> list[list[object]]:
    """Per kind of closed form: the worst relative error against the exact trace, and where."""
    sens = first_order_sensitivities(p, budget)
    worst: dict[str, list] = {}  # kind -> [error, label, count, largest sensitivity]
    for t, f, g in zip(budget.items, sens.focus.tolist(), sens.image_shift, strict=True):
        one, h = Tolerances([t], refocus=t.operand not in ELEMENT), STEPS[t.operand]
        if t.operand in ELEMENT:
            kind = "image shift (TEDX/TEDY per mm, TETX/TETY per degree)"
            exact = (axial_hit(one.apply(p, [h])) - axial_hit(one.apply(p, [-h]))) / (2 * h)
            size, err = float(g.abs().max()), float((g - exact).abs().max() / exact.abs().max())
        else:
            kind = "focus ∂bfd (TTHI TRAD TFRN TIND TABB)"
            exact_f = (float(one.apply(p, [h]).image_distance) - float(one.apply(p, [-h]).image_distance)) / (2 * h)
            size = abs(f)
            # V_d at the d line moves nothing: compare absolutely there
            err = abs(f - exact_f) / abs(exact_f) if abs(exact_f) > 1e-9 else abs(f - exact_f)
        w = worst.setdefault(kind, [-1.0, "", 0, 0.0])
        if err > w[0]:
            w[0], w[1] = err, t.label
        w[2] += 1
        w[3] = max(w[3], size)
    return [[name, kind, n, f"{e:.1e}", lab, f"{big:.3g}"] for kind, (e, lab, n, big) in worst.items()]


def montecarlo_rows(name: str, p, budget: Tolerances, draws: int, g: torch.Generator) -> list[list[object]]:
    sens = first_order_sensitivities(p, budget)
    sig = torch.tensor([sigma(t) for t in budget.items], dtype=F64)
    element = torch.tensor([t.operand in ELEMENT for t in budget.items])
    rows = []
    # compensator travel: symmetric operands only, one batched copy
    sym = Tolerances([t for t in budget.items if t.operand not in ELEMENT])
    f = sens.focus[~element]
    pred_f = float(torch.sqrt(((f * sig[~element]) ** 2).sum()))
    values = sym.draw(g, n=draws)
    travel = sym.apply_batch(p, values).image_distance - p.image_distance
    rows.append([name, "compensator travel σ (µm)", len(sym.items), draws, pred_f * 1e3, float(travel.std()) * 1e3,
                 f"{float(travel.std()) / pred_f:.3f} ± {1 / math.sqrt(2 * draws):.3f}"])
    # the same draws through the closed form (linear model): what the exact copies add beyond first order
    lin = (values * f).sum(-1)
    rows.append([name, "  residual exact − linear, rms (µm)", len(sym.items), draws, 0.0,
                 float((travel - lin).pow(2).mean().sqrt()) * 1e3, "—"])
    # image shift of the on-axis beam: decentres and tilts, the sensor at the nominal focus
    el = Tolerances([t for t in budget.items if t.operand in ELEMENT], refocus=False)
    gsh = sens.image_shift[element]
    pred = torch.sqrt(((gsh * sig[element, None]) ** 2).sum(0))
    n_el = max(draws // 2, 20)  # one real-ray trace per copy
    vals = el.draw(g, n=n_el)
    nominal = axial_hit(p)
    hits = torch.stack([axial_hit(el.apply(p, vals[i])) - nominal for i in range(n_el)])
    for axis, k in (("x", 0), ("y", 1)):
        rows.append([name, f"image shift σ_{axis} (µm)", len(el.items), n_el, float(pred[k]) * 1e3,
                     float(hits[:, k].std()) * 1e3, f"{float(hits[:, k].std() / pred[k]):.3f} ± "
                     f"{1 / math.sqrt(2 * n_el):.3f}"])
    lin_hits = vals @ gsh
    rows.append([name, "  residual exact − linear, rms (µm)", len(el.items), n_el, 0.0,
                 float((hits - lin_hits).pow(2).sum(-1).mean().sqrt()) * 1e3, "—"])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    checks, mc = [], []
    g = torch.Generator().manual_seed(0)
    for name in ("cooke_triplet", "double_gauss"):
        p = getattr(presets, name)().refocus(0.0)
        budget = Tolerances.standard(p)
        checks += check_rows(name, p, budget)
        mc += montecarlo_rows(name, p, budget, args.draws, g)
    t1 = markdown_table(["lens", "closed form", "operands", "worst rel. error vs the exact trace", "worst operand",
                         "largest sensitivity (mm per unit)"], checks)
    t2 = markdown_table(["lens", "quantity", "operands", "draws", "closed form (RSS)", "Monte-Carlo",
                         "Monte-Carlo / closed form (± its sampling σ)"], mc)
    text = ("## Tolerance sensitivities: closed forms vs exact traces and Monte-Carlo "
            f"(scripts/tolerance_sensitivity.py)\n\n{env_line()}; machine load {os.getloadavg()[0]:.1f}.\n\n"
            "Each operand of `Tolerances.standard` "
            "(first-order closed forms of `first_order_sensitivities`) against the exact traces at ±h (central "
            f"differences; h = {STEPS['TTHI']:g} mm, {STEPS['TETX']:g}°, ...):\n\n{t1}\n\nThe spreads they predict "
            "(root-sum-square of sensitivity × σ over the budget) against Monte-Carlo copies of the same budget:"
            f"\n\n{t2}\n")
    print(text)
    if not args.no_write:
        write_section("tolerance_sensitivity", text)


if __name__ == "__main__":
    main()
