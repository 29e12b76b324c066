"""Bivariate monomials and their derivatives: the polynomial maps the real-ray tracer fits (the stop →
entrance-pupil map of ray aiming) and the real-pupil wave model fits (the OPD over the pupil), one home."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["monomial_values", "monomials"]


def monomials(u: Tensor, v: Tensor, degree: int) -> tuple[Tensor, Tensor, Tensor]:
    """u^i v^j for i + j ≤ ``degree`` (ordered by total degree, then by j) ``[..., T]``, T = (d+1)(d+2)/2,
    and their u- and v-derivatives (same shape)."""
    cols, du, dv = [], [], []
    zero = torch.zeros_like(u)
    for d in range(degree + 1):
        for j in range(d + 1):
            i = d - j
            cols.append(u**i * v**j)
            du.append(i * u ** (i - 1) * v**j if i > 0 else zero)
            dv.append(j * u**i * v ** (j - 1) if j > 0 else zero)
    return torch.stack(cols, -1), torch.stack(du, -1), torch.stack(dv, -1)


def monomial_values(u: Tensor, v: Tensor, degree: int) -> Tensor:
    """The values of :func:`monomials` alone ``[..., T]`` (same order), from the power tables
    [1, u, …, u^d] and [1, v, …, v^d] by repeated products: a handful of tensor operations instead of
    several per term (issue 23: a fit per call); equal to them to the rounding of the products."""
    pu, pv = [torch.ones_like(u)], [torch.ones_like(v)]
    for _ in range(degree):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    ii = [d - j for d in range(degree + 1) for j in range(d + 1)]
    jj = [j for d in range(degree + 1) for j in range(d + 1)]
    return torch.stack(pu, -1)[..., ii] * torch.stack(pv, -1)[..., jj]
