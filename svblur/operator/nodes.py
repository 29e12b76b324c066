"""The operator's node model: where the nodes sit, how node values are interpolated, boundary names.

One home for the rules every part of svblur shares with :class:`~svblur.operator.SpatiallyVaryingBlur`
(the PSF field places its kernels with :func:`node_positions`, its settings criterion
interpolates node moments with :func:`bilinear_weights`, exactly as the operator does).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["BOUNDARIES", "WINDOWS", "node_positions", "bilinear_weights"]

#: Boundary modes: how the scene continues beyond the image (torch's ``F.pad`` names).
BOUNDARIES: tuple[str, ...] = ("zero", "reflect", "replicate", "circular")
#: Operator windows: the exact bilinear model and two cheaper approximations.
WINDOWS: tuple[str, ...] = ("bilinear", "cosine", "none")


def node_positions(n_pixels: int, n_nodes: int) -> Tensor:
    """Pixel coordinate of node ``i`` along an axis: ``(i + 0.5)·n_pixels/n_nodes − 0.5`` (float64 ``[n_nodes]``).

    The nodes sit at the centres of ``n_nodes`` equal cells covering the ``n_pixels`` pixels.

    Examples
    --------
    >>> node_positions(8, 2).tolist()
    [1.5, 5.5]
    """
    return (torch.arange(n_nodes, dtype=torch.float64) + 0.5) * (n_pixels / n_nodes) - 0.5


def bilinear_weights(u: Tensor, nodes: Tensor) -> Tensor:
    """Hat-function weights of every node at coordinates ``u``: ``[g, len(u)]``, columns summing to 1.

    Linear interpolation between neighbouring (equally spaced) nodes, constant beyond the
    outermost ones: the interpolation of node kernels that defines the operator's model.
    """
    u = u.to(torch.float64).reshape(-1)
    g = nodes.numel()
    w = torch.zeros(g, u.numel(), dtype=torch.float64)
    if g == 1:
        w[0] = 1.0
        return w
    r = nodes.to(torch.float64)
    t = ((u - r[0]) / (r[1] - r[0])).clamp(0.0, g - 1.0)  # position between nodes, clamped to [0, g-1]
    lo = t.floor().clamp(max=g - 2).long()
    frac = t - lo
    idx = torch.arange(u.numel())
    w[lo, idx] = 1.0 - frac
    w[lo + 1, idx] += frac
    return w
