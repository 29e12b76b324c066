"""Sensor spectral responses: which wavelengths, with which weights, make each colour channel.

A channel's PSF is the response-weighted sum of monochromatic PSFs,
``h_c = Σ_λ w_{c,λ} h_λ / Σ_λ w_{c,λ}`` (incoherent light, an equal-energy source). The
integral over λ is replaced by ``n`` equal-mass quantile nodes of each response: the response
is cut into ``n`` bins of equal area and each bin is represented by its centroid wavelength with
weight 1/n (a midpoint rule in the cumulative response, exact for responses that are linear
inside each bin).

Where the default RGB curves come from
--------------------------------------
``rgb_response()`` uses the CIE 1931 2° colour-matching functions x̄, ȳ, z̄ (CIE 15:2004) in the
analytic multi-lobe Gaussian fit of Wyman, Sloan & Shirley, "Simple Analytic Approximations to
the CIE XYZ Color Matching Functions", JCGT 2(2):1–11 (2013), their Eq. 2 (coefficients below),
turned into linear-sRGB channel responses with the XYZ→sRGB matrix of IEC 61966-2-1:1999 and
their negative lobes clipped to 0. This is an idealised colour camera (the "standard observer"
camera), not any particular sensor: a real CMOS sensor's curves (with its IR-cut filter) should
be given with :func:`response_from_table` from the maker's data sheet.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from .._checks import check_positive_int, require_finite_float

__all__ = ["SpectralResponse", "cie1931_xyz", "rgb_response", "response_from_table", "XYZ_TO_LINEAR_SRGB"]

#: Wyman–Sloan–Shirley (2013) Eq. 2: per lobe (amplitude, μ nm, σ below μ, σ above μ).
_WSS_LOBES: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    "x": ((1.056, 599.8, 37.9, 31.0), (0.362, 442.0, 16.0, 26.7), (-0.065, 501.1, 20.4, 26.2)),
    "y": ((0.821, 568.8, 46.9, 40.5), (0.286, 530.9, 16.3, 31.1)),
    "z": ((1.217, 437.0, 11.8, 36.0), (0.681, 459.0, 26.0, 13.8)),
}

#: IEC 61966-2-1 (sRGB, D65) XYZ -> linear RGB.
XYZ_TO_LINEAR_SRGB = (
    (3.2406, -1.5372, -0.4986),
    (-0.9689, 1.8758, 0.0415),
    (0.0557, -0.2040, 1.0570),
)


class SpectralResponse(NamedTuple):
    """Per-channel wavelength nodes and weights.

    names : channel names; wavelengths : ``[C, n]`` (mm); weights : ``[C, n]`` (each row sums to 1).
    """

    names: tuple[str, ...]
    wavelengths: Tensor
    weights: Tensor

    @property
    def n_channels(self) -> int:
        return len(self.names)


def cie1931_xyz(wavelength: Tensor) -> Tensor:
    """x̄, ȳ, z̄ ``[..., 3]`` at ``wavelength`` (mm), Wyman–Sloan–Shirley fit (``g`` a two-sided Gaussian:
    ``a·exp(−½((λ−μ)/σ)²)``, σ = σ₁ below μ, σ₂ above)."""
    lam = torch.as_tensor(wavelength, dtype=torch.float64) * 1e6  # nm
    out = []
    for key in ("x", "y", "z"):
        v = torch.zeros_like(lam)
        for a, mu, s1, s2 in _WSS_LOBES[key]:
            s = torch.where(lam < mu, torch.full_like(lam, s1), torch.full_like(lam, s2))
            v = v + a * torch.exp(-0.5 * ((lam - mu) / s) ** 2)
        out.append(v)
    return torch.stack(out, -1)


def _quantile_nodes(lam_nm: np.ndarray, curve: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` equal-mass bins of a sampled non-negative curve; each bin's centroid wavelength, weight 1/n."""
    curve = np.clip(curve, 0.0, None)
    seg = 0.5 * (curve[1:] + curve[:-1]) * np.diff(lam_nm)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    total = cum[-1]
    if not total > 0:
        raise ValueError("a spectral response must be positive somewhere in its wavelength range")
    edges = np.interp(np.linspace(0.0, total, n + 1), cum, lam_nm)
    fine = np.linspace(lam_nm[0], lam_nm[-1], 4001)
    fc = np.interp(fine, lam_nm, curve)
    nodes = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (fine >= lo) & (fine <= hi)
        w = fc[m]
        nodes.append(float((fine[m] * w).sum() / w.sum()) if w.sum() > 0 else 0.5 * (lo + hi))
    return np.asarray(nodes), np.full(n, 1.0 / n)


def response_from_table(
    wavelengths_nm: Sequence[float] | np.ndarray, responses: Sequence[Sequence[float]] | np.ndarray,
    n_per_channel: int = 5,
    names: Sequence[str] | None = None,
) -> SpectralResponse:
    """Wavelength nodes from tabulated responses (e.g. a sensor data sheet).

    Parameters
    ----------
    wavelengths_nm : ``[L]`` increasing wavelengths (nm)
    responses : ``[C, L]`` non-negative relative responses
    n_per_channel : nodes per channel (≥ 1)
    names : channel names (default "c0", "c1", ...)

    Raises
    ------
    ValueError
        Shapes that disagree, wavelengths not increasing, negative or all-zero responses.
    """
    n = check_positive_int("n_per_channel", n_per_channel)
    lam = np.asarray(wavelengths_nm, dtype=np.float64)
    r = np.atleast_2d(np.asarray(responses, dtype=np.float64))
    if lam.ndim != 1 or r.shape[-1] != lam.shape[0] or lam.shape[0] < 2:
        raise ValueError(f"responses {r.shape} must be [C, L] with L = len(wavelengths_nm) = {lam.shape[0]} >= 2")
    if not np.all(np.diff(lam) > 0):
        raise ValueError("wavelengths_nm must be strictly increasing")
    if np.any(r < 0) or not np.all(np.isfinite(r)):
        raise ValueError("responses must be finite and non-negative")
    names_t = tuple(names) if names is not None else tuple(f"c{i}" for i in range(r.shape[0]))
    if len(names_t) != r.shape[0]:
        raise ValueError(f"names has {len(names_t)} entries for {r.shape[0]} channels")
    wl, ww = zip(*(_quantile_nodes(lam, row, n) for row in r), strict=True)
    wl_mm = torch.as_tensor(np.stack(wl) * 1e-6, dtype=torch.float64)
    return SpectralResponse(names_t, wl_mm, torch.as_tensor(np.stack(ww), dtype=torch.float64))


def rgb_response(n_per_channel: int = 5, *, lo_nm: float = 400.0, hi_nm: float = 700.0) -> SpectralResponse:
    """The default RGB camera: CIE 1931 CMFs (WSS fit) -> linear sRGB, negatives clipped (module notes).

    ``n_per_channel`` ≥ 3 nodes per channel over ``[lo_nm, hi_nm]`` (the visible band a typical
    IR-cut filter passes). Raises ValueError for fewer than 3 nodes or an empty band.
    """
    n = check_positive_int("n_per_channel", n_per_channel, minimum=3)
    lo_nm = require_finite_float("lo_nm", lo_nm, positive=True)
    hi_nm = require_finite_float("hi_nm", hi_nm, positive=True)
    if not (0 < lo_nm < hi_nm):
        raise ValueError(f"need 0 < lo_nm < hi_nm, got {lo_nm}, {hi_nm}")
    lam = np.linspace(lo_nm, hi_nm, 601)
    xyz = cie1931_xyz(torch.as_tensor(lam * 1e-6)).numpy()
    rgb = xyz @ np.asarray(XYZ_TO_LINEAR_SRGB).T
    return response_from_table(lam, np.clip(rgb, 0.0, None).T, n, names=("R", "G", "B"))
