"""Bivariate monomials and their derivatives: the polynomial maps the real-ray tracer fits (the stop →
entrance-pupil map of ray aiming) and the real-pupil wave model fits (the OPD over the pupil), one home."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["monomials"]

_ORDERS: dict[int, tuple[Tensor, Tensor]] = {}


def _order(degree: int) -> tuple[Tensor, Tensor]:
    """The exponents (i, j) of the T monomials u^i v^j, by total degree, then by j (built once per degree)."""
    if degree not in _ORDERS:
        ij = [(d - j, j) for d in range(degree + 1) for j in range(d + 1)]
        _ORDERS[degree] = (torch.tensor([a for a, _ in ij]), torch.tensor([b for _, b in ij]))
    return _ORDERS[degree]


def monomials(u: Tensor, v: Tensor, degree: int) -> tuple[Tensor, Tensor, Tensor]:
    """u^i v^j for i + j ≤ ``degree`` (ordered by total degree, then by j) ``[..., T]``, T = (d+1)(d+2)/2,
    and their u- and v-derivatives (same shape).

    The powers u^0 … u^d (and v's) are formed once by repeated products and the T terms gathered
    from them: a dozen tensor operations whatever the degree (issue 23), not three per term."""
    ii, jj = _order(degree)
    ii, jj = ii.to(u.device), jj.to(u.device)
    shape = torch.broadcast_shapes(u.shape, v.shape)
    u, v = u.expand(shape), v.expand(shape)
    pu, pv = [torch.ones_like(u)], [torch.ones_like(v)]
    for _ in range(degree):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    up, vp = torch.stack(pu, -1), torch.stack(pv, -1)  # [..., d+1]: u^k
    k = torch.arange(1, degree + 1, dtype=u.dtype, device=u.device)
    zero = torch.zeros_like(up[..., :1])
    dup = torch.cat((zero, up[..., :-1] * k), -1)  # k u^(k−1)
    dvp = torch.cat((zero, vp[..., :-1] * k), -1)
    ui, vj = up[..., ii], vp[..., jj]
    return ui * vj, dup[..., ii] * vj, ui * dvp[..., jj]
