"""The noise level of an image: the MAD of its finest diagonal Haar band (Donoho & Johnstone 1994)."""
from __future__ import annotations

import torch
from torch import Tensor

from .._checks import compute_dtype, to_bchw

__all__ = ["estimate_noise_sigma"]


def estimate_noise_sigma(y: Tensor) -> Tensor:
    r"""Estimate the standard deviation of additive white noise in ``y``, per sample.

    The median absolute deviation of the finest diagonal Haar wavelet coefficients
    (Donoho & Johnstone 1994): :math:`\hat\sigma = \mathrm{median}(|d|)/0.6745` with
    :math:`d = (x_{00} - x_{01} - x_{10} + x_{11})/2` over disjoint 2x2 blocks, pooled over
    channels. Smooth (blurred) content barely enters the diagonal band, so this is a good
    estimate for blurred images; for Poisson data it gives the median noise level.

    Parameters
    ----------
    y : Tensor
        HW, CHW or BCHW image of at least 2x2 pixels.

    Returns
    -------
    Tensor
        Shape (B,) (a 0-d tensor for HW/CHW input), dtype of ``y``.

    Raises
    ------
    ValueError
        ``y`` smaller than 2x2, empty, or holding NaN/inf.
    """
    Y, _ = to_bchw(y, "y")
    if Y.shape[-1] < 2 or Y.shape[-2] < 2:
        raise ValueError(f"y must be at least 2x2 pixels to estimate its noise, got {tuple(Y.shape[-2:])}")
    if Y.shape[0] == 0 or Y.shape[1] == 0:
        raise ValueError(f"y must have at least one sample and one channel, got shape {tuple(y.shape)}")
    if not bool(torch.isfinite(Y).all()):  # a NaN would silently become the median (or not)
        raise ValueError(f"y must be finite to estimate its noise: it has {int((~torch.isfinite(Y)).sum())} "
                         "NaN/inf value(s)")
    h, w = (Y.shape[-2] // 2) * 2, (Y.shape[-1] // 2) * 2
    Z = Y[..., :h, :w].to(compute_dtype(Y.dtype))
    d = (Z[..., 0::2, 0::2] - Z[..., 0::2, 1::2] - Z[..., 1::2, 0::2] + Z[..., 1::2, 1::2]) / 2
    sigma = d.flatten(1).abs().median(dim=1).values / 0.6745
    sigma = sigma.to(Y.dtype)
    return sigma if y.ndim == 4 else sigma[0]
