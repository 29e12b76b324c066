#!/usr/bin/env python
"""What RandomSensor's default Gaussian shot noise changes: its distance to the exact Poisson–Gaussian law.

For each shipped camera profile at ISO 100, 800 and 6400 and a pixel of 1, 5 and 25 expected
electrons, the exact distribution of its raw code under both models
(:func:`svblur.sensor.noise.dn_distribution`: a Poisson count plus Gaussian read noise, or one Gaussian
N(ē, ē + σ_r²)), and between them the total-variation distance ``½ Σ |p − q|`` (the largest difference
in the probability of any set of codes) and the Kullback–Leibler divergence ``KL(exact ‖ Gaussian)``
(nats). Prints a markdown table (docs/sensor.md quotes it). No timing: the numbers are exact.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from svblur.sensor import CAMERAS, Sensor, camera_sensor  # noqa: E402
from svblur.sensor.noise import dn_distribution  # noqa: E402

MEANS = (1.0, 5.0, 25.0)


def distances(sensor: Sensor, mean: float, iso: float | None) -> tuple[float, float]:
    """(total variation, KL(exact ‖ Gaussian)) between the two laws of one pixel's code."""
    _, p = dn_distribution(sensor, mean, iso)
    _, q = dn_distribution(sensor, mean, iso, shot_noise="gaussian")
    tv = 0.5 * float((p - q).abs().sum())
    keep = p > 0
    kl = float((p[keep] * (p[keep] / q[keep].clamp_min(1e-300)).log()).sum())
    return tv, kl


def main() -> int:
    head = "| camera | ISO | gain (e⁻/DN) | read noise (e⁻) | " + " | ".join(f"TV at {m:g} e⁻" for m in MEANS) + \
        " | " + " | ".join(f"KL at {m:g} e⁻" for m in MEANS) + " |"
    print(head)
    print("|" + "---|" * (4 + 2 * len(MEANS)))
    rows = [(name, camera_sensor(name), iso) for name in CAMERAS for iso in (100, 800, 6400)]
    rows.append(("no read noise, 1 e⁻/DN", Sensor(1.0, 0.0, 1e5, 0, 16), None))
    for name, s, iso in rows:
        d = [distances(s, m, iso) for m in MEANS]
        print(f"| {name} | {iso or s.base_iso:g} | {s.gain_at(iso):.3g} | {s.read_noise_electrons(iso):.2g} | "
              + " | ".join(f"{tv:.3f}" for tv, _ in d) + " | " + " | ".join(f"{kl:.1e}" for _, kl in d) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
