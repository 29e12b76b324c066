"""Shared lens configurations for the optics tests (helper module, not a test file)."""
from __future__ import annotations

import math

import torch

from svblur.optics import Lens
from svblur.optics.moments import PSFMoments

# A Table-2-like geometry (mm): R, M, Z1 and coefficients of the order of docs/model.md §7.
GEOM = dict(aperture_radius=0.9, pupil_magnification=1.36, z1=4.08)
COEFS = dict(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02)

# Field points x* on the focused plane, on and off axis.
FIELD_X = torch.tensor([0.0, 0.35, -0.2, 0.0, 0.5], dtype=torch.float64)
FIELD_Y = torch.tensor([0.0, 0.0, 0.3, -0.45, 0.4], dtype=torch.float64)


def sweep_lenses():
    """(name, lens, plane) triples: each coefficient alone and all together, in focus and
    defocused, Z1 finite, negative and infinite (the last two on the sensor plane)."""
    cases = []
    coef_sets = {f"{k}_only": {k: v} for k, v in COEFS.items()}
    coef_sets["none"] = {}
    coef_sets["all"] = dict(COEFS)
    for cname, coefs in coef_sets.items():
        for fname, z2 in (("focus", GEOM["z1"]), ("inside", 0.93 * GEOM["z1"]), ("beyond", 1.1 * GEOM["z1"])):
            lens = Lens(**coefs, aperture_radius=GEOM["aperture_radius"],
                        pupil_magnification=GEOM["pupil_magnification"], z1=GEOM["z1"], z2=z2)
            cases.append((f"{cname}-{fname}-focused", lens, "focused"))
            cases.append((f"{cname}-{fname}-sensor", lens, "sensor"))
        for zname, z1 in (("z1inf", math.inf), ("z1neg", -6.0)):
            lens = Lens(**coefs, aperture_radius=GEOM["aperture_radius"],
                        pupil_magnification=GEOM["pupil_magnification"], z1=z1, z2=4.1)
            cases.append((f"{cname}-{zname}-sensor", lens, "sensor"))
    return cases


def relative_errors(a: PSFMoments, ref: PSFMoments) -> dict[str, float]:
    """Max error per moment order, relative to the size of that order in ``ref``.

    Order 1 relative to max(|centroid|, σ); order 2 to the largest second moment; order 3 to
    the largest third moment (floored at 1e-4·tr(Σ)^{3/2}, so exactly-zero third moments are
    compared against the PSF's own scale); orders 2 and 3 are floored at (1e-6·scale_1)^n so
    that a delta PSF is compared on the scale of its centroid.
    """
    tr = (ref.mu20 + ref.mu02).abs()
    s1 = torch.maximum(torch.maximum(ref.mean_x.abs(), ref.mean_y.abs()), tr.sqrt()).max()
    # A delta PSF (all moments 0) is compared on the scale of its centroid's rounding.
    eps = 1e-6 * s1
    second = torch.maximum(torch.stack((ref.mu20, ref.mu11, ref.mu02)).abs().max(), eps**2)
    third_ref = torch.stack((ref.mu30, ref.mu21, ref.mu12, ref.mu03)).abs().max()
    s3 = torch.maximum(torch.maximum(third_ref, 1e-4 * tr.max() ** 1.5), eps**3)
    tiny = 1e-300
    e1 = max(float((a.mean_x - ref.mean_x).abs().max()), float((a.mean_y - ref.mean_y).abs().max())) / max(float(s1),
                                                                                                           tiny)
    e2 = max(float((u - v).abs().max()) for u, v in zip(a[2:5], ref[2:5], strict=True)) / max(float(second), tiny)
    e3 = max(float((u - v).abs().max()) for u, v in zip(a[5:], ref[5:], strict=True)) / max(float(s3), tiny)
    return {"mean": e1, "second": e2, "third": e3}


def traced_moments(lens: Lens, x, y, plane: str = "focused", **kw) -> PSFMoments:
    """Tracer moments with the centroid made absolute again (rays traced relative to the
    paraxial point, so the central moments keep full precision far off axis)."""
    from svblur.optics.trace import spot_moments, trace_spots

    m = spot_moments(trace_spots(lens, x, y, plane=plane, relative=True, **kw))
    xt = torch.as_tensor(x, dtype=torch.float64)
    yt = torch.as_tensor(y, dtype=torch.float64)
    k = lens.ratio if plane == "focused" else 1.0
    return m._replace(mean_x=m.mean_x + k * xt, mean_y=m.mean_y + k * yt)
