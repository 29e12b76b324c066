"""Bivariate monomials and their derivatives: the polynomial maps the real-ray tracer fits (the stop →
entrance-pupil map of ray aiming) and the real-pupil wave model fits (the OPD over the pupil), one home."""
from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

__all__ = ["monomial_exponents", "monomial_values", "monomial_values_numpy", "monomials"]


@functools.cache
def monomial_exponents(degree: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The exponents ``(i, j)`` of each monomial u^i v^j for i + j ≤ ``degree``, in the order of
    :func:`monomials` and :func:`monomial_values` (by total degree, then by j)."""
    return (tuple(d - j for d in range(degree + 1) for j in range(d + 1)),
            tuple(j for d in range(degree + 1) for j in range(d + 1)))


def monomials(u: Tensor, v: Tensor, degree: int) -> tuple[Tensor, Tensor, Tensor]:
    """u^i v^j for i + j ≤ ``degree`` (ordered by total degree, then by j) ``[..., T]``, T = (d+1)(d+2)/2,
    and their u- and v-derivatives ``i·u^(i−1)·v^j`` and ``j·u^i·v^(j−1)`` (same shape; 0 where the
    exponent is 0).

    Each power ``u**i``, ``v**j`` is formed once (torch's ``pow``, whose rounding is its own) and
    every term is one product of two of them, left to right as written above: the values of the
    term-by-term products to the bit, in ~15 tensor operations instead of ~330 (a new pupil's and the
    aiming control set's monomials are on a first real-ray build's path, issue 21 item 3).
    """
    ii, jj = monomial_exponents(degree)
    pu = torch.stack([u**i for i in range(degree + 1)], -1)  # [..., d + 1]
    pv = torch.stack([v**j for j in range(degree + 1)], -1)
    i_t = torch.tensor(ii, device=u.device)
    j_t = torch.tensor(jj, device=u.device)
    values = pu[..., i_t] * pv[..., j_t]
    ci = i_t.to(pu.dtype)
    cj = j_t.to(pv.dtype)
    du = torch.where(i_t > 0, ci * pu[..., (i_t - 1).clamp_min(0)] * pv[..., j_t], 0.0)
    dv = torch.where(j_t > 0, cj * pu[..., i_t] * pv[..., (j_t - 1).clamp_min(0)], 0.0)
    return values, du, dv


def monomial_values(u: Tensor, v: Tensor, degree: int) -> Tensor:
    """The values of :func:`monomials` alone ``[..., T]`` (same order), from the power tables
    [1, u, …, u^d] and [1, v, …, v^d] by repeated products: a handful of tensor operations instead of
    several per term (issue 23: a fit per call); equal to them to the rounding of the products."""
    pu, pv = [torch.ones_like(u)], [torch.ones_like(v)]
    for _ in range(degree):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    ii, jj = monomial_exponents(degree)
    return torch.stack(pu, -1)[..., list(ii)] * torch.stack(pv, -1)[..., list(jj)]


def monomial_values_numpy(u: np.ndarray, v: np.ndarray, degree: int) -> np.ndarray:
    """:func:`monomial_values` on numpy arrays ``[..., T]`` (contiguous): the same power tables by
    repeated products and the same product per term, so the same values to the bit; for the no-grad
    fits that run on numpy (a prescription's wave kernel: its table extension and coarse-ray fit)."""
    pu, pv = [np.ones_like(u)], [np.ones_like(v)]
    for _ in range(degree):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    ii, jj = monomial_exponents(degree)
    return np.stack([pu[i] * pv[j] for i, j in zip(ii, jj, strict=True)], -1)  # one product per term
