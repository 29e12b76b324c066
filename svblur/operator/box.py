"""A field-varying blur restricted to the nodes that reach a box (exact): what a depth layer runs.

(Moved from ``svblur/depth/_box_blur.py``, issue 17: it reads the operator's private engine, so
it lives with it; ``svblur.depth`` calls it through this public module.)

The operator (``docs/operator.md``) is ``y = Σ_n k_n ⊛ (w_n ⊙ x)`` over the node windows w_n,
computed by overlap-add of windowed pair patches (:mod:`svblur.operator._overlap_add`).
A depth layer's content (its light and its coverage) vanishes outside its box, so every
node whose window misses the box contributes exactly zero: the forward here transforms only
the pair patches of the nodes whose windows meet the box (the others would be FFTs of zeros),
and gives the whole-image result exactly. The adjoint ``x̂ = Σ_n w_n ⊙ (k_n ⋆ v)`` is computed
for the same nodes, which is every node that touches a pixel of the box: exact on the box,
and returned there only (zero elsewhere), as the compositor reads it only there.

This is the field-varying counterpart of the crop an invariant layer blur runs on. It uses
the operator's private engine (its plans, pair gathers and spectrum products) unchanged and
applies to the zero boundary, bilinear windows and both methods (FFT, direct) with shared
(not per-sample, not per-channel) kernels; for anything else :func:`box_apply` returns
``None`` and the caller uses the whole operator.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from . import _overlap_add as _oa
from .blur import SpatiallyVaryingBlur, _chunk_budget, _spectra, make_plan
from .heap import settle_heap

__all__ = ["box_apply"]

Box = tuple[int, int, int, int]


def _node_range(a: _oa.AxisPlan, lo: int, hi: int) -> tuple[int, int] | None:
    """Nodes ``[n0, n1)`` whose window (the union of their pairs' non-zero weights) meets the
    image pixels ``[lo, hi)`` (zero boundary: the domain is the image); ``None`` when none does."""
    on = a.weight > 0  # [P, L]
    first = torch.where(on.any(1), on.float().argmax(1), torch.full((on.shape[0],), a.length))
    last = on.shape[1] - on.flip(1).float().argmax(1)
    start = a.pair_start + first  # first non-zero pixel of each pair
    stop = a.pair_start + last
    meets = (start < hi) & (stop > lo) & on.any(1)
    nodes = torch.nonzero(meets.view(a.n_nodes, a.m).any(1)).flatten()
    if nodes.numel() == 0:
        return None
    return int(nodes[0]), int(nodes[-1]) + 1


def _forward(x: Tensor, spec: Tensor, p: _oa.DevicePlan, c: int, ys: tuple[int, int], xs: tuple[int, int],
             rows_per_chunk: int | None) -> Tensor:
    """:func:`_oa.fft_forward` over the nodes ``ys × xs`` only (``x``: ``[C, H, W]``, batch 1;
    ``spec`` in the engine's transposed layout): the segment rows those nodes' pairs land in and
    their column pairs (pairs of other nodes in those segment rows are zero patches)."""
    seg_range = (ys[0], ys[1] + p.ay.m - 1)
    return _oa.fft_forward(x, spec[:, :, :, xs[0] : xs[1]], p, 1, c, rows_per_chunk, seg_range, xs)


def _adjoint(y: Tensor, cspec: Tensor, p: _oa.DevicePlan, c: int, ys: tuple[int, int], xs: tuple[int, int],
             rows_per_chunk: int | None) -> Tensor:
    """:func:`_oa.fft_adjoint` over the nodes ``ys × xs`` only (exact on the pixels they cover)."""
    seg_range = (ys[0], ys[1] + p.ay.m - 1)
    return _oa.fft_adjoint(y, cspec[:, :, :, xs[0] : xs[1]], p, 1, c, rows_per_chunk, seg_range, xs)


def _direct_forward(x: Tensor, kr: Tensor, p: _oa.DevicePlan, c: int, ys: tuple[int, int],
                    xs: tuple[int, int]) -> Tensor:
    """:func:`_oa.direct_forward` over the nodes ``ys × xs`` only."""
    n, h, _ = x.shape
    ay, ax = p.ay, p.ax
    my, mx, ly, lx = ay.m, ax.m, ay.length, ax.length
    py0, py1, px0, px1 = ys[0] * my, ys[1] * my, xs[0] * mx, xs[1] * mx
    xd = F_nn.pad(x, (0, lx))
    r = xd.index_select(-2, p.gather_y[py0 * ly : py1 * ly]).view(n, py1 - py0, ly, -1) * p.weight_y[py0:py1]
    pairs = r.new_empty(n, py1 - py0, px1 - px0, ly, lx)
    for jj, j in enumerate(range(px0, px1)):
        s = p.start_x[j]
        pairs[:, :, jj] = r[..., s : s + lx] * p.weight_x[j]
    del r
    inp, weight, groups = _oa._grouped(pairs, kr[:, :, ys[0] : ys[1], xs[0] : xs[1]], 1, c, p)
    z = F_nn.conv_transpose2d(inp, weight, groups=groups)
    z = z.view(n, py1 - py0, px1 - px0, *z.shape[-2:])
    return _oa.overlap_add(z, p.pair_out_y[py0 * ay.n_out : py1 * ay.n_out], p.start_x[px0:px1], ax, h)


def _direct_adjoint(y: Tensor, kr: Tensor, p: _oa.DevicePlan, c: int, ys: tuple[int, int],
                    xs: tuple[int, int]) -> Tensor:
    """:func:`_oa.direct_adjoint` over the nodes ``ys × xs`` only (exact on the pixels they cover)."""
    n = y.shape[0]
    ay, ax = p.ay, p.ax
    my, mx, ly, lx = ay.m, ax.m, ay.length, ax.length
    py0, py1, px0, px1 = ys[0] * my, ys[1] * my, xs[0] * mx, xs[1] * mx
    z = _oa.overlap_add_adjoint(y, p.pair_out_y[py0 * ay.n_out : py1 * ay.n_out], p.start_x[px0:px1], ax,
                                py1 - py0, ax.n_out)
    inp, weight, groups = _oa._grouped(z, kr[:, :, ys[0] : ys[1], xs[0] : xs[1]], 1, c, p)
    pairs = F_nn.conv2d(inp, weight, groups=groups).view(n, py1 - py0, px1 - px0, ly, lx)
    cols = pairs.new_zeros(n, py1 - py0, ly, ax.n_dom + lx)
    for jj, j in enumerate(range(px0, px1)):
        s = p.start_x[j]
        cols[..., s : s + lx] += pairs[:, :, jj] * p.weight_x[j]
    cols = (cols * p.weight_y[py0:py1]).view(n, (py1 - py0) * ly, -1)
    xd = cols.new_zeros(n, ay.n_image, cols.shape[-1]).index_add_(-2, p.gather_y[py0 * ly : py1 * ly], cols)
    return xd[..., : ax.n_image]


def box_apply(op: SpatiallyVaryingBlur, v: Tensor, box: Box, adjoint: bool = False) -> Tensor | None:
    """A(v) for ``v`` vanishing outside ``box`` (exact everywhere), or Aᵀ(v) on ``box`` (zero
    elsewhere), computed over the nodes whose windows meet the box; ``None`` when the operator's
    plan is not one this handles (then use ``op`` itself).

    ``v``: BCHW in the compute dtype. Same results as ``op(v)`` / ``op.adjoint(v)`` (on the box)
    to rounding: the skipped pair patches are exactly zero.
    """
    if not isinstance(op, SpatiallyVaryingBlur) or op.boundary != "zero" or op.window != "bilinear":
        return None
    k6 = op._k6()
    B, C, H, W = v.shape
    if k6.shape[0] != 1 or k6.shape[1] != 1 or k6.requires_grad:
        return None
    cache = op._cache()
    plan, kr, ay, ax = make_plan(k6, (B, C, H, W), op.boundary, op.window, op.overlap, op.method, op._info, True,
                                 op.tiling, adjoint)
    if plan.path != "overlap-add" or ay is None or ax is None:
        return None
    r0, r1, c0, c1 = box
    ys, xs = _node_range(ay, r0, r1), _node_range(ax, c0, c1)
    if ys is None or xs is None:
        return v.new_zeros(v.shape)
    if ys == (0, ay.n_nodes) and xs == (0, ax.n_nodes):
        return None  # the box meets every node: the whole operator is as cheap
    if v.device.type == "cpu":
        settle_heap()  # as the whole operator does (svblur/operator/heap.py)
    kr = kr.to(device=v.device, dtype=v.dtype)
    p = _oa.device_plan(ay, ax, v.dtype, v.device)
    if plan.method == "direct":
        direct = _direct_adjoint if adjoint else _direct_forward
        out = torch.stack([direct(v[b].contiguous(), kr, p, C, ys, xs) for b in range(B)])
        return _on_box(out, box) if adjoint else out
    spec = _spectra(kr, ay, ax, adjoint, cache, True)
    elem = torch.finfo(v.dtype).bits // 8
    row_bytes = C * ay.m * (xs[1] - xs[0]) * ax.m * ay.n_out * ax.n_out * elem
    budget = _chunk_budget(C * H * W * elem, v.device)
    rows_per_chunk = max(1, int(budget // max(row_bytes, 1)))
    outs = []
    for b in range(B):
        xb = v[b].contiguous()
        if adjoint:
            outs.append(_adjoint(xb, spec, p, C, ys, xs, rows_per_chunk))
        else:
            outs.append(_forward(xb, spec, p, C, ys, xs, rows_per_chunk))
    out = torch.stack(outs)
    return _on_box(out, box) if adjoint else out


def _on_box(out: Tensor, box: Box) -> Tensor:
    """``out`` on ``box``, zero elsewhere (the adjoint is exact on the box only)."""
    r0, r1, c0, c1 = box
    masked = torch.zeros_like(out)
    masked[..., r0:r1, c0:c1] = out[..., r0:r1, c0:c1]
    return masked
