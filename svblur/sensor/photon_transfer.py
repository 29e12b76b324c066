r"""Photon transfer: a sensor's gain and read noise from pairs of flat fields (EMVA 1288 §6).

Each pair of flat fields at one exposure level gives the mean :math:`\mu` (DN above black) and the
temporal variance :math:`\sigma^2 = \operatorname{var}(a - b)/2` (the difference cancels the fixed
pattern). The line :math:`\sigma^2 - \tfrac1{12} = \mu / g + \sigma_0^2` over the levels gives the
gain :math:`g = 1/\text{slope}` (e⁻/DN; weighted least squares, weights :math:`1/\sigma^2`) and the
read noise :math:`\sigma_r = g\sigma_0` (e⁻, everything after the photodiode, input-referred).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from .noise import Sensor

__all__ = ["PhotonTransfer", "photon_transfer", "flat_field_pairs"]


class PhotonTransfer(NamedTuple):
    """Result of :func:`photon_transfer`: ``gain`` (e⁻/DN), ``read_noise`` (e⁻), and the
    per-level ``mean`` (DN above black) and ``variance`` (DN²) it was fitted to."""

    gain: float
    read_noise: float
    mean: Tensor
    variance: Tensor


def flat_field_pairs(sensor: Sensor, levels: Sequence[float], *, iso: float | None = None, size: int = 128,
                     generator: torch.Generator | None = None, normals: str = "randn") -> tuple[Tensor, Tensor]:
    """Two captures of uniform fields at each level of expected electrons: ``[L, 2, 1, size, size]``
    raw DN (float64), and the levels ``[L]``; ``normals``: the capture's normal generator."""
    lv = torch.as_tensor(list(levels), dtype=torch.float64)
    e = lv.reshape(-1, 1, 1, 1, 1).expand(-1, 2, 1, size, size).reshape(-1, 1, size, size)
    raw = sensor.capture(e.contiguous(), iso=iso, generator=generator, normals=normals)
    return raw.reshape(lv.numel(), 2, 1, size, size), lv


def photon_transfer(pairs: Tensor, black_level: float, *, quantization: bool = True) -> PhotonTransfer:
    """Fit gain and read noise to flat-field pairs ``[L, 2, ...]`` (raw DN), L >= 2 levels.

    Raises
    ------
    ValueError
        Fewer than two levels, or a pair dimension other than 2; a slope <= 0 (no signal).
    """
    if pairs.ndim < 3 or pairs.shape[1] != 2 or pairs.shape[0] < 2:
        raise ValueError(f"pairs must have shape [L >= 2, 2, ...], got {tuple(pairs.shape)}")
    p = pairs.to(torch.float64).flatten(2)
    mean = p.mean(dim=(1, 2)) - black_level
    var = (p[:, 0] - p[:, 1]).var(dim=1) / 2 - (1 / 12 if quantization else 0.0)
    # weighted least squares: a variance estimate's error is proportional to the variance, so each
    # level is weighted by 1/variance (otherwise the bright levels decide the intercept alone)
    w = 1.0 / var.abs().clamp_min(1e-12)
    a = torch.stack((mean, torch.ones_like(mean)), dim=1) * w[:, None]
    slope, intercept = torch.linalg.lstsq(a, (var * w)[:, None]).solution[:, 0].tolist()
    if slope <= 0:
        raise ValueError("the variance does not grow with the signal: not a photon-transfer series")
    gain = 1.0 / slope
    return PhotonTransfer(gain, gain * math.sqrt(max(intercept, 0.0)), mean, var)
