"""Image-domain operators of the TV solvers: forward differences, their negative adjoint, total variation."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["grad", "div", "tv_per_sample"]


def grad(x: Tensor) -> tuple[Tensor, Tensor]:
    """Forward differences with a Neumann boundary (last difference 0): (d/dcol, d/drow)."""
    gx = torch.zeros_like(x)
    gy = torch.zeros_like(x)
    gx[..., :, :-1] = x[..., :, 1:] - x[..., :, :-1]
    gy[..., :-1, :] = x[..., 1:, :] - x[..., :-1, :]
    return gx, gy


def div(px: Tensor, py: Tensor) -> Tensor:
    """Discrete divergence, the negative adjoint of :func:`grad`: <grad x, p> = -<x, div p>."""
    d = torch.zeros_like(px)
    d[..., :, 0] = px[..., :, 0]
    d[..., :, 1:-1] = px[..., :, 1:-1] - px[..., :, :-2]
    d[..., :, -1] = -px[..., :, -2]
    d[..., 0, :] += py[..., 0, :]
    d[..., 1:-1, :] += py[..., 1:-1, :] - py[..., :-2, :]
    d[..., -1, :] -= py[..., -2, :]
    return d


def tv_per_sample(x: Tensor) -> Tensor:
    """Isotropic total variation :math:`\\sum_i \\|(\\nabla x)_i\\|_2`, per sample (B,)."""
    gx, gy = grad(x)
    return torch.sqrt(gx * gx + gy * gy).flatten(1).sum(dim=1)
