r"""Standard normal draws for the sensor's noise: torch's ``randn``, or a 16-bit inverse-CDF table.

A capture needs one standard normal per pixel (shot and read noise as one Gaussian), millions per
batch. On a CPU ``torch.randn`` costs about as much as ``torch.rand``: one call of the Mersenne
twister per value (of which it keeps 24 bits), ~4 ns. ``"inverse_cdf"`` takes the generator's
64-bit integers instead (``Tensor.random_`` over the full int64 range, the generator's cheapest
way to make random bits: ~1 ns per 16 bits), reads each 16-bit field ``k`` as the uniform cell
``u = (k + ½)/2¹⁶`` and looks up the normal's quantile there,

.. math::

    z_k = c\,\Phi^{-1}\!\big((k + \tfrac12)/2^{16}\big), \qquad k = 0, \dots, 2^{16} - 1,

with :math:`c = 1.00001` making the table's variance exactly 1 (the cells' midpoints miss a little
of each tail). The draw is a normal quantised to :math:`2^{16}` equally likely values: its CDF is
within :math:`2^{-16}` of :math:`\Phi` everywhere (indistinguishable from a normal in fewer than
~10⁹ draws), its mean is 0 and its variance 1 exactly, its excess kurtosis −7.5e-4,
:math:`|z| \le 4.32` (a normal exceeds that with probability 1.5e-5), and neighbouring values are
4e-5 apart in the body. In a capture
the normal is scaled by a pixel's noise (a few DN to a few hundred) and rounded to a DN, so the
quantisation is far below the output's. (Box–Muller from the same 16-bit fields was tried: its
logarithm, cosine and sine cost as much as ``randn``'s own draw on a CPU.)

Both generators take every draw from the ``torch.Generator`` they are given; they are different
streams, so a replay names its generator.
"""
from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from .._checks import check_choice

__all__ = ["NORMAL_GENERATORS", "normal_quantile_table", "standard_normal", "standard_normal_"]

#: ``normals=`` values: ``"inverse_cdf"`` (16-bit uniforms through the normal's quantile table) and
#: ``"randn"`` (``torch.randn``).
NORMAL_GENERATORS: tuple[str, ...] = ("inverse_cdf", "randn")

#: Table size: one entry per 16-bit field.
_CELLS: int = 1 << 16


@functools.lru_cache(maxsize=8)
def normal_quantile_table(dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> Tensor:
    """The ``2¹⁶`` quantiles ``c·Φ⁻¹((k + ½)/2¹⁶)`` of the standard normal, scaled to unit variance."""
    u = (torch.arange(_CELLS, dtype=torch.float64) + 0.5) / _CELLS
    z = math.sqrt(2.0) * torch.erfinv(2.0 * u - 1.0)
    z = z / z.square().mean().sqrt()  # the mean is 0 by symmetry; the variance becomes exactly 1
    return z.to(dtype=dtype, device=device)


def standard_normal_(out: Tensor, *, generator: torch.Generator | None = None, method: str = "inverse_cdf",
                     words: Tensor | None = None, index: Tensor | None = None) -> Tensor:
    """Fill contiguous ``out`` with independent standard normals from ``generator`` by ``method``.

    ``"inverse_cdf"`` draws ``ceil(n/4)`` 64-bit integers (one ``random_`` call) and maps their
    16-bit fields, in memory order, through :func:`normal_quantile_table`. ``words`` (int64, at least
    ``ceil(n/4)``) and ``index`` (int32, at least ``n``): optional scratch buffers, for a caller that
    draws chunk after chunk (the values do not depend on them).
    """
    check_choice("normals", method, NORMAL_GENERATORS)
    if method == "randn":
        return torch.randn(out.shape, generator=generator, dtype=out.dtype, device=out.device, out=out)
    n = out.numel()
    nw = (n + 3) // 4
    if words is None:
        words = torch.empty(nw, dtype=torch.int64, device=out.device)
    words = words.view(-1)[:nw]
    words.random_(-(2**63), None, generator=generator)
    if index is None:
        index = words.view(torch.uint16)[:n].to(torch.int32)
    else:
        index = index.view(-1)[:n]
        index.copy_(words.view(torch.uint16)[:n])
    table = normal_quantile_table(out.dtype, out.device)
    torch.index_select(table, 0, index, out=out.view(-1))
    return out


def standard_normal(shape: tuple[int, ...] | torch.Size, *, generator: torch.Generator | None = None,
                    dtype: torch.dtype = torch.float32, device: torch.device | str | None = None,
                    method: str = "inverse_cdf") -> Tensor:
    """``shape`` independent standard normals from ``generator`` by ``method`` (:data:`NORMAL_GENERATORS`)."""
    return standard_normal_(torch.empty(shape, dtype=dtype, device=device), generator=generator, method=method)
