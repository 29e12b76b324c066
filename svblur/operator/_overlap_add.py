"""Private engine of :mod:`svblur.operator`: tiling plans and the overlap-add kernels.

The operator (see ``docs/operator.md``) is

    y = crop( Σ_n  k_n ⊛ (w_n ⊙ pad(x)) )

where ``pad`` extends the scene by the boundary mode, ``w_n`` is the (separable) window of
node ``n`` evaluated on the padded domain, ``⊛`` is full linear convolution ("scatter") and
``crop`` keeps the image. Everything here is written so that each step is a linear map whose
exact transpose is also written out, which gives the adjoint to rounding error.

A 1-D *plan* describes one axis: the padded domain is covered by *segments* (contiguous runs
of pixels); each node ``n`` has ``m`` *pairs* (segment, window restricted to the segment).
Two tilings are used:

* ``"interval"``: segments are the runs between consecutive nodes, each node has ``m = 2``
  pairs (its left and right interval). Short FFTs (length ``L + K - 1`` with ``L = H/g``),
  the pair spectra are summed per segment before one inverse FFT per segment.
* ``"node"``: one segment per node, its whole window support (``m = 1``). Longer FFTs, no
  summation. Best when ``K`` is large compared with the node spacing, and for narrow
  windows (``"cosine"`` with small overlap, ``"none"``).

The padding is folded into the gather indices (a padded pixel is read from the image pixel
the boundary mode maps it to), so ``pad`` costs nothing and its transpose is the same
``index_add`` that undoes the gather.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .nodes import BOUNDARIES, WINDOWS, bilinear_weights, node_positions

__all__ = [
    "BOUNDARIES", "WINDOWS", "TILINGS", "AxisPlan", "DevicePlan", "axis_plan", "device_plan", "window_weights",
    "pad_index", "gather_pairs", "gather_pairs_adjoint", "overlap_add", "overlap_add_adjoint", "kernel_spectra",
    "fft_forward", "fft_adjoint", "direct_forward", "direct_adjoint", "RunGroup", "run_groups",
]

TILINGS = ("interval", "node")


# ----------------------------------------------------------------------------- 1-D geometry
def window_weights(u: Tensor, nodes: Tensor, window: str, overlap: float) -> Tensor:
    """Window of every node at pixel coordinates ``u`` (float64), shape ``[g, len(u)]``.

    The windows form a partition of unity. ``"bilinear"``: hat functions between neighbouring
    nodes, constant beyond the outermost nodes (this is the linear interpolation of the node
    kernels that defines the model). ``"cosine"``: each node owns the pixels nearer to it than
    to any other node; around each midpoint a raised-cosine transition of width
    ``overlap × spacing`` blends the two neighbours. ``"none"``: nearest node (``overlap=0``).
    """
    g = nodes.numel()
    if window == "bilinear" or g == 1:
        return bilinear_weights(u, nodes)
    w = torch.zeros(g, u.numel(), dtype=torch.float64)
    r = nodes.to(torch.float64)
    width = overlap if window == "cosine" else 0.0
    spacing = float(r[1] - r[0])
    half = 0.5 * width * spacing
    # weight of node i+1 relative to node i across the midpoint m_i (a step when half = 0)
    for i in range(g - 1):
        mid = 0.5 * float(r[i] + r[i + 1])
        if half > 0:
            s = ((u - (mid - half)) / (2 * half)).clamp(0.0, 1.0)
            right = 0.5 - 0.5 * torch.cos(math.pi * s)
        else:
            right = (u >= mid).to(torch.float64)
        # nodes 0..i lose `right`, nodes i+1.. gain it: the cumulative form of a partition of unity
        if i == 0:
            w[0] = 1.0 - right
            prev_right = right
        else:
            w[i] = prev_right - right
            prev_right = right
    w[g - 1] = prev_right
    return w.clamp_min(0.0)


def pad_index(n: int, before: int, after: int, boundary: str) -> Tensor:
    """Image index read by each pixel of the padded domain ``[-before, n + after)`` (int64).

    ``reflect`` mirrors about the edge pixels without repeating them (torch/numpy "reflect"),
    periodically, so any pad width works; ``replicate`` clamps; ``circular`` wraps. ``zero``
    is never padded (callers use ``before = after = 0``).
    """
    u = torch.arange(-before, n + after)
    if boundary == "replicate":
        return u.clamp(0, n - 1)
    if boundary == "circular":
        return u.remainder(n)
    if boundary == "reflect":
        if n == 1:
            return torch.zeros_like(u)
        period = 2 * (n - 1)
        v = u.remainder(period)
        return torch.where(v >= n, period - v, v)
    if before or after:
        raise ValueError("the zero boundary is handled without padding")
    return u


def _good_size(n: int) -> int:
    """Smallest 2^a·3^b·5^c ≥ n (sizes pocketFFT and cuFFT handle fastest)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < 2 * n:
        p35 = p5
        while p35 < 2 * n:
            v = p35
            while v < n:
                v *= 2
            best = min(best, v)
            p35 *= 3
        p5 *= 5
    return best


@dataclass(frozen=True)
class AxisPlan:
    """How one axis is tiled. All tensors are CPU; :func:`device_plan` moves them.

    The padded domain has ``n_dom`` pixels; domain pixel ``d`` reads image pixel ``src[d]``
    (``src`` runs on for ``length`` slack pixels that only ever meet zero weights). Pairs are
    node-major: pair ``p`` belongs to node ``p // m`` and to segment ``pair_segment[p]``, reads
    the domain run ``[pair_start[p], pair_start[p] + length)`` and weighs it by ``weight[p]``
    (zero beyond its segment). A segment's (full) convolution output sample ``j`` lands on full
    output index ``seg_start + j``; image row ``t`` is full output index ``t + shift``.
    """

    n_image: int
    n_nodes: int
    m: int
    length: int  # L: longest segment
    n_out: int  # samples of a segment's output (FFT length, or L + K - 1 for direct)
    n_segments: int
    n_dom: int
    shift: int
    src: Tensor  # [n_dom + length]
    weight: Tensor  # [P, L]
    pair_start: Tensor  # [P]
    pair_segment: Tensor  # [P]
    seg_start: Tensor  # [T]
    pad_before: int = 0  # domain pixels before the image (K - 1 - K//2; 0 for the zero boundary)

    @property
    def n_pairs(self) -> int:
        return self.weight.shape[0]

    @property
    def out_size(self) -> int:
        """Length of the full-output buffer that every segment output fits in."""
        return int(self.seg_start.max()) + self.n_out if self.seg_start.numel() else self.n_out


@lru_cache(maxsize=256)
def axis_plan(
    n_image: int, n_nodes: int, ksize: int, boundary: str, window: str, overlap: float, tiling: str, use_fft: bool
) -> AxisPlan:
    """Build the 1-D plan (see module docstring). Cached: it depends only on sizes.

    Built on the CPU whatever torch's default device (``torch.set_default_device``), as the
    cache key holds no device; :func:`device_plan` moves it.
    """
    with torch.device("cpu"):
        return _build_axis_plan(n_image, n_nodes, ksize, boundary, window, overlap, tiling, use_fft)


def _build_axis_plan(
    n_image: int, n_nodes: int, ksize: int, boundary: str, window: str, overlap: float, tiling: str, use_fft: bool
) -> AxisPlan:
    if boundary == "zero":
        before = after = 0
    else:
        # a target pixel t receives from sources t - (K-1-K//2) ... t + K//2
        before, after = ksize - 1 - ksize // 2, ksize // 2
    n_dom = n_image + before + after
    u = torch.arange(n_dom, dtype=torch.float64) - before  # image coordinate of domain pixels
    nodes = node_positions(n_image, n_nodes)
    w_all = window_weights(u, nodes, window, overlap)  # [g, n_dom]

    segs: list[tuple[int, int]] = []
    pairs: list[tuple[int, int]] = []  # (node, segment)
    if tiling == "interval" and n_nodes > 1:
        # segment t holds the domain pixels with nodes[t-1] < u <= nodes[t]
        bounds = [0]
        for r in nodes.tolist():
            bounds.append(int(torch.searchsorted(u, torch.tensor(r, dtype=torch.float64), right=True)))
        bounds.append(n_dom)
        segs = [(bounds[t], bounds[t + 1]) for t in range(n_nodes + 1)]
        for n in range(n_nodes):
            pairs += [(n, n), (n, n + 1)]
        m = 2
    else:
        for n in range(n_nodes):
            nz = torch.nonzero(w_all[n] > 0).flatten()
            lo, hi = (int(nz[0]), int(nz[-1]) + 1) if nz.numel() else (0, 0)
            segs.append((lo, hi))
            pairs.append((n, n))
        m = 1
    length = max(1, max(hi - lo for lo, hi in segs))
    n_full = length + ksize - 1
    n_out = _good_size(n_full) if use_fft else n_full

    src = pad_index(n_image, before, after, boundary)
    src = torch.cat([src, torch.zeros(length, dtype=torch.long)])
    weight = torch.zeros(len(pairs), length, dtype=torch.float64)
    for p, (n, s) in enumerate(pairs):
        lo, hi = segs[s]
        weight[p, : hi - lo] = w_all[n, lo:hi]
    seg_start = torch.tensor([lo for lo, _ in segs], dtype=torch.long)
    pair_segment = torch.tensor([s for _, s in pairs], dtype=torch.long)
    return AxisPlan(
        n_image, n_nodes, m, length, n_out, len(segs), n_dom, before + ksize // 2,
        src, weight, seg_start[pair_segment], pair_segment, seg_start, before,
    )


_EDGE_GAIN = 0.8  # edge_plan: the most n·log2(n) of the edge rows' FFT against the main plan's
_EDGE_MIN_SHARE = 0.04  # edge_plan: the least share of the axis' transform work it must save


@lru_cache(maxsize=256)
def edge_plan(
    n_image: int, n_nodes: int, ksize: int, boundary: str, window: str, overlap: float, tiling: str
) -> AxisPlan | None:
    """The outermost segments of the FFT plan :func:`axis_plan` as a plan of their own, with the
    (shorter) length and FFT size they need, or ``None`` where that size is not smaller.

    Either outermost segment holds one pair (node 0's first, node ``g − 1``'s last) and is shorter
    than the others (half a node spacing plus the boundary pad, against a full one), yet the main
    plan transforms it at the common FFT size. The forward and the adjoint are sums over segment
    rows, so the engine runs the other segment rows with the main plan (``seg_range``) and these
    two with this one (nodes ``0`` and ``1`` here are the main plan's ``0`` and ``g − 1``): at
    1024², grid 8, K 31 the two edge rows transform ``96`` rows instead of ``160``.
    """
    main = axis_plan(n_image, n_nodes, ksize, boundary, window, overlap, tiling, True)
    if main.n_segments < 3:
        return None
    with torch.device("cpu"):
        seg_len = [int((main.pair_segment == t).nonzero().numel()) for t in (0, main.n_segments - 1)]
        if seg_len != [1, 1]:
            return None
        pairs = [0, main.n_pairs - 1]
        # length: the last nonzero window sample of either pair (every weight beyond it is zero)
        nz = [int(torch.nonzero(main.weight[q] != 0).max()) + 1 if bool((main.weight[q] != 0).any()) else 1
              for q in pairs]
        length = max(nz)
        n_out = _good_size(length + ksize - 1)
        # worth a second series of engine calls only where it saves a clear share of the transforms:
        # measured 7 % slower overall at 512², grid 16, K 63 (node tiling, 120 against 128 rows) and
        # 5 % slower at 512², grid 16, K 31 (48 against 64 rows, 2 of 17 segment rows)
        ratio = n_out * math.log2(n_out) / (main.n_out * math.log2(main.n_out))
        if ratio > _EDGE_GAIN or 2 * (1 - ratio) / main.n_segments < _EDGE_MIN_SHARE:
            return None
        weight = main.weight[pairs, :length].clone()
        pair_start = main.pair_start[pairs].clone()
        seg_start = main.seg_start[[0, main.n_segments - 1]].clone()
        return AxisPlan(
            n_image, 2, 1, length, n_out, 2, main.n_dom, main.shift, main.src, weight, pair_start,
            torch.tensor([0, 1], dtype=torch.long), seg_start, main.pad_before,
        )


def edge_share(main: AxisPlan, edge: AxisPlan) -> float:
    """Share of an axis' transform work that :func:`edge_plan` saves (``n log n`` model)."""
    ratio = edge.n_out * math.log2(edge.n_out) / (main.n_out * math.log2(main.n_out))
    return 2 * (1 - ratio) / main.n_segments


# ----------------------------------------------------------------------------- plan on device
def _runs(starts: Tensor, length: int) -> Tensor:
    return (starts[:, None] + torch.arange(length)).reshape(-1)


def _crop_rows(starts: Tensor, n_out: int, shift: int, n_image: int) -> Tensor:
    """Image row of every output sample (flat ``[len(starts) * n_out]``), ``n_image`` = dropped."""
    rows = _runs(starts, n_out) - shift
    return torch.where((rows >= 0) & (rows < n_image), rows, torch.full_like(rows, n_image))


@dataclass
class DevicePlan:
    """An axis-plan pair with its index and weight tensors on one device and dtype.

    Rows are gathered/scattered with ``index_select``/``index_add_`` over flat row indices
    (contiguous row copies); columns as runs, by slicing in a short Python loop over the
    pairs (``index_select`` along the last dimension is several times slower on CPU).
    """

    ay: AxisPlan
    ax: AxisPlan
    gather_y: Tensor  # [Py * Ly] image row read by each pair row (boundary padding folded in)
    weight_y: Tensor  # [Py, Ly, 1]
    src_x: Tensor | None  # [n_dom_x + Lx] image column of each domain column (None: identity)
    start_x: tuple[int, ...]  # domain column of each x pair's first column
    weight_x: Tensor  # [Px, Lx]
    out_y: Tensor  # [Ty * n_out_y] image row of each segment output row (n_image = dropped)
    out_start_x: tuple[int, ...]  # full-output column of each x segment's first output column
    pair_out_y: Tensor  # the same for pairs (direct path: every pair is overlap-added alone)
    seg_gather_y: Tensor | None = None  # [Ty * Ly] image row of each segment row (built on first use)
    row_blocks: dict = field(default_factory=dict)  # (t0, t1) -> _row_block's answer


_DEVICE_PLANS: dict = {}


def device_plan(ay: AxisPlan, ax: AxisPlan, dtype: torch.dtype, device: torch.device) -> DevicePlan:
    key = (id(ay), id(ax), dtype, str(device))
    hit = _DEVICE_PLANS.get(key)
    if hit is not None and hit.ay is ay and hit.ax is ax:
        return hit
    if len(_DEVICE_PLANS) > 64:
        _DEVICE_PLANS.clear()
    zero_x = ax.n_dom == ax.n_image  # zero boundary: the domain is the image
    plan = DevicePlan(
        ay,
        ax,
        ay.src[_runs(ay.pair_start, ay.length)].to(device),
        ay.weight.to(device=device, dtype=dtype)[:, :, None],
        None if zero_x else ax.src.to(device),
        tuple(int(v) for v in ax.pair_start),
        ax.weight.to(device=device, dtype=dtype),
        _crop_rows(ay.seg_start, ay.n_out, ay.shift, ay.n_image).to(device),
        tuple(int(v) for v in ax.seg_start),
        _crop_rows(ay.pair_start, ay.n_out, ay.shift, ay.n_image).to(device),
    )
    _DEVICE_PLANS[key] = plan
    return plan


# ----------------------------------------------------------------------------- gather / scatter
def _pad_columns(x: Tensor, p: DevicePlan) -> Tensor:
    """The column-padded image ``[..., n_dom + Lx]``: the boundary mode's pads gathered (a few
    columns each side), the image copied, the slack zero (``index_select`` along the last
    dimension over the whole width is several times slower on CPU)."""
    if p.src_x is None:
        return F.pad(x, (0, p.ax.length))  # slack for the last run
    ax = p.ax
    before = ax.pad_before
    after0, n_dom = before + ax.n_image, ax.n_dom
    out = x.new_empty(*x.shape[:-1], n_dom + ax.length)
    out[..., before:after0] = x
    if before:
        out[..., :before] = x.index_select(-1, p.src_x[:before])
    if n_dom > after0:
        out[..., after0:n_dom] = x.index_select(-1, p.src_x[after0:n_dom])
    out[..., n_dom:] = 0
    return out


def _unpad_columns(xd: Tensor, p: DevicePlan) -> Tensor:
    """Transpose of :func:`_pad_columns`: the pads folded back onto the columns they were read
    from (the slack only ever holds zero-weighted values and is dropped)."""
    if p.src_x is None:
        return xd[..., : p.ax.n_image].contiguous()
    ax = p.ax
    before = ax.pad_before
    after0, n_dom = before + ax.n_image, ax.n_dom
    out = xd[..., before:after0].contiguous()
    if before:
        out.index_add_(-1, p.src_x[:before], xd[..., :before])
    if n_dom > after0:
        out.index_add_(-1, p.src_x[after0:n_dom], xd[..., after0:n_dom])
    return out


def _gather_rows(xd: Tensor, rows: Tensor, weight_y: Tensor, p: DevicePlan, pad_to: tuple[int, int] | None) -> Tensor:
    """Windowed pair patches of the pair rows ``rows`` (flat image rows, ``Pc * Ly``) from the
    column-padded image ``xd`` -> ``[N, Pc, Px, Ly, Lx]`` (or zero-padded to ``pad_to``)."""
    n = xd.shape[0]
    pc, ly = weight_y.shape[:2]
    px, lx = p.ax.weight.shape
    r = xd.index_select(-2, rows).view(n, pc, ly, -1) * weight_y
    if pad_to is None:
        buf = r.new_empty(n, pc, px, ly, lx)
    else:
        buf = r.new_zeros(n, pc, px, *pad_to)
    for j, s in enumerate(p.start_x):
        buf[:, :, j, :ly, :lx] = r[..., s : s + lx] * p.weight_x[j]
    return buf


def gather_pairs(x: Tensor, p: DevicePlan, pad_to: tuple[int, int] | None = None) -> Tensor:
    """``[N, H, W]`` image -> ``[N, Py, Px, Ly, Lx]`` windowed pair patches.

    With ``pad_to = (My, Mx)`` the patches are written into a zero buffer
    ``[N, Py, Px, My, Mx]`` (the FFT's zero padding, without a second copy).
    """
    return _gather_rows(_pad_columns(x, p), p.gather_y, p.weight_y, p, pad_to)


def gather_pairs_adjoint(z: Tensor, p: DevicePlan) -> Tensor:
    """Transpose of :func:`gather_pairs`: ``[N, Py, Px, >=Ly, >=Lx]`` -> ``[N, H, W]``."""
    n = z.shape[0]
    py, ly = p.ay.weight.shape
    px, lx = p.ax.weight.shape
    cols = z.new_zeros(n, py, ly, p.ax.n_dom + lx)
    for j, s in enumerate(p.start_x):
        cols[..., s : s + lx] += z[:, :, j, :ly, :lx] * p.weight_x[j]
    cols = (cols * p.weight_y).view(n, py * ly, -1)
    xd = cols.new_zeros(n, p.ay.n_image, cols.shape[-1]).index_add_(-2, p.gather_y, cols)
    return _unpad_columns(xd, p)


def overlap_add(z: Tensor, out_y: Tensor, starts_x: tuple[int, ...], ax: AxisPlan, h: int) -> Tensor:
    """``[N, Ty, Tx, My, Mx]`` segment outputs -> ``[N, h, w]`` summed at their positions."""
    n, ty, tx, my, mx = z.shape
    size = max(max(starts_x) + mx, ax.shift + ax.n_image)
    cols = z.new_zeros(n, ty, my, size)
    for j, s in enumerate(starts_x):
        cols[..., s : s + mx] += z[:, :, j]
    cols = cols[..., ax.shift : ax.shift + ax.n_image].reshape(n, ty * my, ax.n_image)  # crop columns
    out = cols.new_zeros(n, h + 1, ax.n_image).index_add_(-2, out_y, cols)
    return out[:, :h]


def overlap_add_adjoint(y: Tensor, out_y: Tensor, starts_x: tuple[int, ...], ax: AxisPlan, ty: int, mx: int) -> Tensor:
    """Transpose of :func:`overlap_add`: ``[N, h, w]`` -> ``[N, Ty, Tx, My, Mx]`` (contiguous)."""
    n = y.shape[0]
    size = max(max(starts_x) + mx, ax.shift + ax.n_image)
    # transpose of the row crop (dummy row n_image reads zero) and of the column crop
    yp = F.pad(y, (ax.shift, size - ax.shift - ax.n_image, 0, 1))
    rows = yp.index_select(-2, out_y).view(n, ty, -1, size)
    z = rows.new_empty(n, ty, len(starts_x), rows.shape[2], mx)
    for j, s in enumerate(starts_x):
        z[:, :, j] = rows[..., s : s + mx]
    return z


# ----------------------------------------------------------------------------- FFT path
def kernel_spectra(kernels: Tensor, n_out_y: int, n_out_x: int, transposed: bool = False) -> Tensor:
    """``[kb, kc, gy, gx, K1, K2]`` -> rfft2 zero-padded to ``(n_out_y, n_out_x)``, shape
    ``[..., Fy, Fx//2 + 1]`` (``transposed``: ``[..., Fx//2 + 1, Fy]``, contiguous, the layout
    of :func:`fft_forward`).

    A kernel much smaller than the transform is mostly zero padding: its DFT is then two small
    matrix products (``W_y · k · W_xᵀ``, the DFT matrices restricted to the kernel's support),
    measured 1.5× faster than the padded ``rfft2`` for per-sample 13×13 kernels at 80² (the
    augmentation case, where the spectra are computed on every call) and never padded to the
    transform size in memory.
    """
    k1, k2 = kernels.shape[-2:]
    # (CPU and CUDA only: complex matrix products are not supported on every backend)
    if 4 * k1 > n_out_y or 4 * k2 > n_out_x or kernels.device.type not in ("cpu", "cuda"):
        if transposed and kernels.device.type in ("cpu", "cuda"):
            # the engine's layout split by axes: the real transform along the columns over the K1
            # rows with data only (not over Fy rows, Fy − K1 of them zero), then the complex one along
            # the contiguous rows, as PolarBlur's: 1.5-1.8x faster (per-sample [32, 3, 4, 4, 31, 31] at
            # 96²: 91 -> 61 ms, one thread); the padded rfft2's values bit for bit at two threads, to
            # rounding at one (its strided pass rounds differently: <= 2.5e-16 relative in float64, tested)
            rows = torch.fft.rfft(kernels, n=n_out_x, dim=-1)  # [..., K1, Fx//2 + 1]
            return torch.fft.fft(rows.transpose(-1, -2), n=n_out_y, dim=-1)
        spec = torch.fft.rfft2(kernels, s=(n_out_y, n_out_x))
        return spec.transpose(-1, -2).contiguous() if transposed else spec
    cos_x, sin_x = _dft_matrix(n_out_x, k2, True, kernels.dtype, kernels.device)  # [K2, Fx] each
    wy = _dft_matrix(n_out_y, k1, False, kernels.dtype, kernels.device)  # complex [Fy, K1]
    rows = torch.complex(kernels @ cos_x, kernels @ sin_x)  # [..., K1, Fx]: the row transforms
    if transposed:  # (W_y · R)ᵀ = Rᵀ · W_yᵀ, computed in that layout
        return rows.transpose(-1, -2) @ wy.transpose(0, 1)
    return wy @ rows


def engine_spectra(kernels: Tensor, n_out_y: int, n_out_x: int, conjugate: bool = False) -> Tensor:
    """The node spectra :func:`fft_forward` and :func:`fft_adjoint` take: :func:`kernel_spectra` in the
    transposed layout ``[..., Fx//2 + 1, Fy]``, conjugated for the adjoint (circular correlation), and
    scaled by ``1/(Fy·Fx)``, the normalisation of the inverse transforms, which then run unscaled
    (``norm="forward"``: torch's scaled inverse costs an extra pass, 3-25 % of the inverse measured)."""
    spec = kernel_spectra(kernels * (1.0 / (n_out_y * n_out_x)), n_out_y, n_out_x, True)
    return spec.conj().resolve_conj() if conjugate else spec


@lru_cache(maxsize=64)
def _dft_matrix(n: int, k: int, half: bool, dtype: torch.dtype, device: torch.device) -> Any:
    """The first ``k`` columns of the ``n``-point DFT matrix ``exp(−2πi f u / n)``: for the
    row transform (``half``) the real and imaginary parts of its transpose ``[k, n//2 + 1]``,
    otherwise the complex ``[n, k]`` matrix (computed in float64, cast to ``dtype``)."""
    # normal tensors even under inference_mode (a cached inference tensor would break autograd later)
    with torch.device("cpu"), torch.inference_mode(False):
        f = torch.arange(n // 2 + 1 if half else n, dtype=torch.float64)[:, None]
        u = torch.arange(k, dtype=torch.float64)[None, :]
        phase = (-2 * math.pi / n) * torch.remainder(f * u, n)
        if half:
            return (torch.cos(phase).T.contiguous().to(device=device, dtype=dtype),
                    torch.sin(phase).T.contiguous().to(device=device, dtype=dtype))
        cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        return torch.polar(torch.ones_like(phase), phase).to(device=device, dtype=cdtype)


def _spectrum_product(f: Tensor, spec: Tensor, my: int, mx: int, b: int, c: int) -> Tensor:
    """Pair spectra ``[N, gy·my, gx·mx, Fy, Fx]`` times their node spectra ``[kb, kc, gy, gx,
    Fy, Fx]``, summed per segment -> ``[N, gy + my − 1, gx + mx − 1, Fy, Fx]``.

    Pairs are node-major and pair ``(n, δ)`` belongs to segment ``n + δ`` (interval tiling,
    ``m = 2``) or ``n`` (node tiling, ``m = 1``): the sum is ``m_y · m_x`` shifted slice adds.
    """
    gy, gx = spec.shape[2:4]
    fv = f.view(b, c, gy, my, gx, mx, *f.shape[-2:])
    if my == 1 and mx == 1:
        return (fv[:, :, :, 0, :, 0] * spec).view(b * c, gy, gx, *f.shape[-2:])
    out = f.new_zeros(b, c, gy + my - 1, gx + mx - 1, *f.shape[-2:])
    for dy in range(my):
        for dx in range(mx):
            out[:, :, dy : dy + gy, dx : dx + gx].addcmul_(fv[:, :, :, dy, :, dx], spec)
    return out.view(b * c, *out.shape[2:])


def _spectrum_product_adjoint(seg: Tensor, cs: Tensor, my: int, mx: int, b: int, c: int) -> Tensor:
    """Transpose of :func:`_spectrum_product`: segment spectra -> pair spectra.

    ``cs`` is the *conjugate* of the node spectra (materialised: a lazily conjugated view
    makes the product several times slower).
    """
    gy, gx = cs.shape[2:4]
    sv = seg.view(b, c, *seg.shape[1:])
    if my == 1 and mx == 1:
        return (sv * cs).view(b * c, gy, gx, *seg.shape[-2:])
    out = seg.new_empty(b, c, gy, my, gx, mx, *seg.shape[-2:])
    for dy in range(my):
        for dx in range(mx):
            out[:, :, :, dy, :, dx] = sv[:, :, dy : dy + gy, dx : dx + gx] * cs
    return out.view(b * c, gy * my, gx * mx, *seg.shape[-2:])


def _row_chunks(n_nodes: int, rows_per_chunk: int | None) -> list[tuple[int, int]]:
    step = n_nodes if not rows_per_chunk else max(1, min(n_nodes, rows_per_chunk))
    return [(n0, min(n_nodes, n0 + step)) for n0 in range(0, n_nodes, step)]


def _segment_pairs(ay: AxisPlan, t0: int, t1: int) -> tuple[int, int, list[tuple[int, int, int, int]]]:
    """The row pairs that land in segment rows ``[t0, t1)``.

    Pair ``(n, δ)`` (index ``n·m + δ``) lies in segment ``n + δ``, so the pairs of a run of
    segments are the contiguous index range ``[p0, p1)``; per offset ``δ`` they are every
    ``m``-th of it. Returns ``p0, p1`` and, per ``δ``, ``(first pair − p0, first node, count,
    first segment − t0)``.
    """
    groups = []
    p0, p1 = ay.n_pairs, 0
    for d in range(ay.m):
        lo, hi = max(0, t0 - d), min(ay.n_nodes, t1 - d)
        if hi > lo:
            groups.append((lo * ay.m + d, lo, hi - lo, lo + d - t0))
            p0, p1 = min(p0, lo * ay.m + d), max(p1, (hi - 1) * ay.m + d + 1)
    return p0, p1, [(q - p0, lo, cnt, s) for q, lo, cnt, s in groups]


@lru_cache(maxsize=1024)
def _segment_pair_runs(n_nodes: int, m: int, t0: int, t1: int) -> tuple[tuple[int, int, int, int], ...]:
    """The pairs of segment rows ``[t0, t1)`` by runs of segments: ``(first segment − t0, count,
    first pair − p0, pairs per segment)``, where each of the ``count`` segments holds ``pairs per
    segment`` consecutive pairs and the runs follow each other (pair ``(n, δ)``, index ``n·m + δ``,
    lies in segment ``n + δ``, so an interior segment ``s`` holds the pairs ``s·m − m + 1 … s·m``
    of ``m`` nodes; the outermost segments fewer)."""
    p0 = min(max(0, t0 - d) * m + d for d in range(m) if min(n_nodes, t1 - d) > max(0, t0 - d))
    runs: list[list[int]] = []
    for t in range(t0, t1):
        pairs = [n * m + (t - n) for n in range(max(0, t - m + 1), min(n_nodes, t + 1))]
        if not pairs:
            continue
        first, mm = pairs[0] - p0, len(pairs)
        last = runs[-1] if runs else None
        if last is not None and last[3] == mm and last[0] + last[1] == t - t0 and last[2] + last[1] * mm == first:
            last[1] += 1
        else:
            runs.append([t - t0, 1, first, mm])
    return tuple((a, b, c, d) for a, b, c, d in runs)


def _segment_product(f: Tensor, spec: Tensor, groups: list[tuple[int, int, int, int]], m_y: int, m_x: int,
                     n_seg: int, b: int, c: int, work: dict | None = None, col_inner: bool = False) -> Tensor:
    """Pair spectra ``[N, Pc, gx·m_x, Fy, Fx]`` (the pairs of a run of ``n_seg`` segment rows,
    :func:`_segment_pairs`) times their node spectra, summed per segment tile ->
    ``[N, n_seg, gx + m_x − 1, Fy, Fx]``: the forward's Fourier-domain overlap-add.

    ``col_inner``: only the inner column segments (all but the outermost two, which
    :func:`edge_plan` handles): their ``m_x`` pairs each, segment-major (segment ``s`` holds the
    pairs of nodes ``s − m_x + 1 … s``), ``[N, Pc, (Tx − 2)·m_x, …]`` -> ``[N, n_seg, Tx − 2, …]``."""
    if col_inner:
        return _inner_product(f, spec, groups, m_y, m_x, n_seg, b, c, work)
    gx = spec.shape[3]
    pc = f.shape[1]
    fv = f.view(b, c, pc, gx, m_x, *f.shape[-2:])
    grad = torch.is_grad_enabled() and (f.requires_grad or spec.requires_grad)
    shape = (b, c, n_seg, gx + m_x - 1, *f.shape[-2:])
    out = f.new_zeros(shape) if grad else _work(work, "seg", f, shape)
    for i, (q, node, cnt, s) in enumerate(groups):
        fq = fv[:, :, q : q + (cnt - 1) * m_y + 1 : m_y]
        sq = spec[:, :, node : node + cnt]
        for dx in range(m_x):
            if i == 0 and dx == 0 and not grad:
                # the first product is written, not added: only what it does not cover is zeroed
                out[:, :, :s].zero_()
                out[:, :, s + cnt :].zero_()
                out[:, :, s : s + cnt, gx:].zero_()
                torch.mul(fq[:, :, :, :, 0], sq, out=out[:, :, s : s + cnt, :gx])
            else:
                out[:, :, s : s + cnt, dx : dx + gx].addcmul_(fq[:, :, :, :, dx], sq)
    return out.view(b * c, *out.shape[2:])


def _inner_product(f: Tensor, spec: Tensor, groups: list[tuple[int, int, int, int]], m_y: int, m_x: int,
                   n_seg: int, b: int, c: int, work: dict | None) -> Tensor:
    """:func:`_segment_product` over the inner column segments (``col_inner``)."""
    nt = spec.shape[3] + m_x - 3  # inner column segments
    pc = f.shape[1]
    fv = f.view(b, c, pc, nt, m_x, *f.shape[-2:])
    grad = torch.is_grad_enabled() and (f.requires_grad or spec.requires_grad)
    shape = (b, c, n_seg, nt, *f.shape[-2:])
    out = f.new_zeros(shape) if grad else _work(work, "seg", f, shape)
    for i, (q, node, cnt, s) in enumerate(groups):
        fq = fv[:, :, q : q + (cnt - 1) * m_y + 1 : m_y]
        for d in range(m_x):
            sq = spec[:, :, node : node + cnt, d + 2 - m_x : d + 2 - m_x + nt]
            if i == 0 and d == 0 and not grad:
                out[:, :, :s].zero_()
                out[:, :, s + cnt :].zero_()
                torch.mul(fq[:, :, :, :, 0], sq, out=out[:, :, s : s + cnt])
            else:
                out[:, :, s : s + cnt].addcmul_(fq[:, :, :, :, d], sq)
    return out.view(b * c, *out.shape[2:])


def _segment_product_adjoint(seg: Tensor, cspec: Tensor, groups: list[tuple[int, int, int, int]], m_y: int,
                             m_x: int, pc: int, b: int, c: int, work: dict | None = None,
                             col_inner: bool = False) -> Tensor:
    """Transpose of :func:`_segment_product` (``cspec``: the conjugate node spectra):
    segment tile spectra ``[N, n_seg, Tx, Fy, Fx]`` -> pair spectra ``[N, Pc, Px, Fy, Fx]``
    (``col_inner``: the inner column segments' pairs, segment-major)."""
    if col_inner:
        nt = cspec.shape[3] + m_x - 3
        sv = seg.view(b, c, *seg.shape[1:])
        grad = torch.is_grad_enabled() and (seg.requires_grad or cspec.requires_grad)
        shape = (b, c, pc, nt, m_x, *seg.shape[-2:])
        out = seg.new_empty(shape) if grad else _work(work, "pairs", seg, shape)
        for q, node, cnt, s in groups:
            oq = out[:, :, q : q + (cnt - 1) * m_y + 1 : m_y]
            for d in range(m_x):
                cq = cspec[:, :, node : node + cnt, d + 2 - m_x : d + 2 - m_x + nt]
                if grad:
                    oq[:, :, :, :, d] = sv[:, :, s : s + cnt] * cq
                else:
                    torch.mul(sv[:, :, s : s + cnt], cq, out=oq[:, :, :, :, d])
        return out.view(b * c, pc, nt * m_x, *seg.shape[-2:])
    gx = cspec.shape[3]
    sv = seg.view(b, c, *seg.shape[1:])
    grad = torch.is_grad_enabled() and (seg.requires_grad or cspec.requires_grad)
    shape = (b, c, pc, gx, m_x, *seg.shape[-2:])
    out = seg.new_empty(shape) if grad else _work(work, "pairs", seg, shape)
    for q, node, cnt, s in groups:
        oq = out[:, :, q : q + (cnt - 1) * m_y + 1 : m_y]
        cq = cspec[:, :, node : node + cnt]
        for dx in range(m_x):
            if grad:  # out= is not differentiable
                oq[:, :, :, :, dx] = sv[:, :, s : s + cnt, dx : dx + gx] * cq
            else:
                torch.mul(sv[:, :, s : s + cnt, dx : dx + gx], cq, out=oq[:, :, :, :, dx])
    return out.view(b * c, pc, gx * m_x, *seg.shape[-2:])


def _fill_pairs(xd: Tensor, rows: Tensor, weight_y: Tensor, p: DevicePlan, buf: Tensor) -> Tensor:
    """Write the windowed pair patches of the pair rows ``rows`` into ``buf[..., :Ly, :Lx]`` of a
    zero-padded buffer ``[N, Pc, Px, Fy, Fx]`` (its padding is never written: it stays zero, so
    the buffer is reused across chunks)."""
    n = xd.shape[0]
    pc, ly = weight_y.shape[:2]
    lx = p.ax.length
    r = xd.index_select(-2, rows).view(n, pc, ly, -1)
    r.mul_(weight_y)
    if torch.is_grad_enabled() and r.requires_grad:  # out= is not differentiable
        for j, s in enumerate(p.start_x):
            buf[:, :, j, :ly, :lx] = r[..., s : s + lx] * p.weight_x[j]
        return buf
    for j, s in enumerate(p.start_x):
        torch.mul(r[..., s : s + lx], p.weight_x[j], out=buf[:, :, j, :ly, :lx])
    return buf


def _work(work: dict | None, name: str, like: Tensor, shape: tuple[int, ...]) -> Tensor:
    """An uninitialised buffer ``shape`` like ``like``, kept in ``work`` for the next chunk of the
    same call (fewer fresh multi-MiB allocations: each can cost page faults, see docs/operator.md)."""
    if work is None:
        return like.new_empty(shape)
    buf = work.get((name, shape))
    if buf is None:
        buf = work[(name, shape)] = like.new_empty(shape)
    return buf


def _unaliased_length(n: int, itemsize: int) -> int:
    """The row length (``>= n`` elements of ``itemsize`` bytes) of a buffer whose rows are read by
    columns (a transposing copy): ``n + 4`` where ``n`` elements span an even number of 64-byte
    cache lines, else ``n``. Rows of such a byte length start on a fraction of the cache sets, and
    a transposition reading them evicts its own lines: torch's transposing copy of ``[6, 271, 512]``
    complex64 measured 7x slower than of ``[6, 271, 516]`` (1.6 vs 0.22 ms), of 288-element rows 2x
    (one thread, AMD EPYC). Segment lengths ``n/g`` of power-of-two images are such lengths."""
    return n + 4 if (n * itemsize) % 128 == 0 else n


def _segment_chunks(n_segments: int, rows_per_chunk: int | None) -> list[tuple[int, int]]:
    return _row_chunks(n_segments, rows_per_chunk)


# ----------------------------------------------------------------------------- column runs in groups
@dataclass(frozen=True)
class RunGroup:
    """Items ``first + i·item_step + r`` (``i < count``, ``r < rep``: ``rep`` consecutive items
    share one run) whose runs of ``width`` columns start at ``start + i·step``."""

    first: int
    rep: int
    count: int
    item_step: int
    start: int
    step: int
    width: int

    @property
    def items(self) -> slice:
        return slice(self.first, self.first + (self.count - 1) * self.item_step + self.rep)

    def runs(self, t: Tensor) -> Tensor:
        """``t[..., columns]`` -> the runs ``[..., count, width]`` (a view)."""
        return t[..., self.start : self.start + (self.count - 1) * self.step + self.width].unfold(
            -1, self.width, max(self.step, 1))


@lru_cache(maxsize=256)
def run_groups(starts: tuple[int, ...], length: int, limit: int, disjoint: bool) -> tuple[RunGroup, ...]:
    """Group items (pairs or tiles) whose runs of ``length`` columns (clipped at ``limit``) start
    at equal steps, so that one strided view covers a group: a short loop over the groups replaces
    one torch call per item (2–3 groups where the image size is a multiple of the grid, whatever
    the grid). Consecutive items with one start (the interval tiling's two pairs of a segment)
    share a run. With ``disjoint`` (for writes) a group's runs do not overlap (``step ≥ width``):
    overlapping runs are split by residue into interleaved groups."""
    out: list[RunGroup] = []
    n, i = len(starts), 0

    def rep_at(j: int) -> int:
        r = 1
        while j + r < n and starts[j + r] == starts[j]:
            r += 1
        return r

    def extend(i: int) -> tuple[int, int, int, int, int]:
        rep = rep_at(i)
        width = min(length, limit - starts[i])
        count, step, j = 1, 0, i + rep
        while j < n and rep_at(j) == rep and min(length, limit - starts[j]) == width:
            d = starts[j] - starts[j - rep]
            if d <= 0 or (step and d != step):
                break
            step, count, j = d, count + 1, j + rep
        return rep, width, count, step, j

    while i < n:
        rep, width, count, step, j = extend(i)
        if count == 2 and j < n and extend(i + rep)[2] > 2:  # an edge item before a regular run
            count, step, j = 1, 0, i + rep
        if disjoint and count > 1 and step < width:
            q = -(-width // step)
            for r0 in range(min(q, count)):
                out.append(RunGroup(i + r0 * rep, rep, -(-(count - r0) // q), q * rep, starts[i] + r0 * step,
                                    q * step, width))
        else:
            out.append(RunGroup(i, rep, count, rep, starts[i], step, width))
        i = j
    return tuple(out)


@dataclass(frozen=True)
class ClippedRuns:
    """Items ``first + i·item_step`` (``i < count``) whose runs, clipped to a target axis, are the
    samples ``[src, src + width)`` of each item, landing at target ``dst + i·step``."""

    first: int
    count: int
    item_step: int
    dst: int
    step: int
    src: int
    width: int

    @property
    def items(self) -> slice:
        return slice(self.first, self.first + (self.count - 1) * self.item_step + 1, self.item_step)

    def runs(self, t: Tensor) -> Tensor:
        """``t[..., target]`` -> the runs ``[..., count, width]`` (a view)."""
        return t[..., self.dst : self.dst + (self.count - 1) * self.step + self.width].unfold(
            -1, self.width, max(self.step, 1))

    def row_runs(self, t: Tensor) -> Tensor:
        """``t`` ``[N, rows, W]`` -> the row runs ``[N, count, width, W]`` (a view)."""
        return t[:, self.dst : self.dst + (self.count - 1) * self.step + self.width].unfold(
            1, self.width, max(self.step, 1)).transpose(-1, -2)


@lru_cache(maxsize=256)
def clipped_run_groups(starts: tuple[int, ...], length: int, offset: int, limit: int,
                       disjoint: bool) -> tuple[ClippedRuns, ...]:
    """Group items (segment tiles) whose runs of ``length`` samples start at ``starts`` (full-
    output coordinates; target sample ``u`` is full-output sample ``u + offset``) and are clipped
    to the target ``[0, limit)``, so that one strided view covers a group: items with the same
    clipped part at equal steps. Items entirely outside the target are left out. With
    ``disjoint`` (for writes) a group's runs do not overlap: overlapping runs are split by residue
    into interleaved groups (as :func:`run_groups`). This is the forward's crop and overlap-add
    in one pass (no full-output buffer)."""
    clip = []
    for s0 in starts:
        a = s0 - offset
        d0, d1 = max(0, a), min(limit, a + length)
        clip.append((d0, d0 - a, d1 - d0) if d1 > d0 else None)
    n = len(starts)

    def extend(i: int) -> tuple[int, int, int]:
        d0, off, wid = clip[i]  # type: ignore[misc]
        count, step, j = 1, 0, i + 1
        while j < n and clip[j] is not None and clip[j][1:] == (off, wid):  # type: ignore[index]
            d = clip[j][0] - clip[j - 1][0]  # type: ignore[index]
            if d <= 0 or (step and d != step):
                break
            step, count, j = d, count + 1, j + 1
        return count, step, j

    out: list[ClippedRuns] = []
    i = 0
    while i < n:
        if clip[i] is None:
            i += 1
            continue
        d0, off, wid = clip[i]  # type: ignore[misc]
        count, step, j = extend(i)
        if count == 2 and j < n and clip[i + 1] is not None and extend(i + 1)[0] > 2:
            count, step, j = 1, 0, i + 1  # an edge item before a regular run
        if disjoint and count > 1 and step < wid:
            q = -(-wid // step)
            for r0 in range(min(q, count)):
                out.append(ClippedRuns(i + r0, -(-(count - r0) // q), q, d0 + r0 * step, q * step, off, wid))
        else:
            out.append(ClippedRuns(i, count, 1, d0, step, off, wid))
        i = j
    return tuple(out)


def _row_block(p: DevicePlan, t0: int, t1: int) -> tuple[int, int, int] | None:
    """Where the rows of segment rows ``[t0, t1)`` are a strided block of the image: ``(first
    image row, step between segments, rows per segment v)``, i.e. segment ``t0 + i`` reads image
    rows ``first + i·step + j`` for ``j < v`` and only zero-weighted rows beyond ``v`` (``v < Ly``
    only for a single segment: the slack past a zero-boundary image). ``None``: gather by index
    (boundary padding, irregular starts). A view then replaces the row gather's copy."""
    key = (t0, t1)
    if key in p.row_blocks:
        return p.row_blocks[key]
    ay = p.ay
    ly, h = ay.length, ay.n_image
    rows = _segment_rows(p).view(ay.n_segments, ly)[t0:t1].cpu()
    starts = rows[:, 0]
    ok = rows - starts[:, None] == torch.arange(ly)
    v = int(ok.all(0).to(torch.int8).cumprod(0).sum())  # rows before the first break
    ans: tuple[int, int, int] | None = None
    if v == ly or (t1 - t0 == 1 and v > 0):
        step = int(starts[1] - starts[0]) if t1 - t0 > 1 else ly
        regular = step > 0 and bool((starts - starts[0] == step * torch.arange(t1 - t0)).all())
        if v < ly:  # the rows past the break must be unused: every pair of the segment weighs them 0
            seg_pairs = (ay.pair_segment == t0).nonzero().flatten()
            regular = regular and bool((ay.weight[seg_pairs, v:] == 0).all())
        if regular and int(starts[-1]) + v <= h and int(starts[0]) >= 0:
            ans = (int(starts[0]), step, v)
    p.row_blocks[key] = ans
    return ans


def _fill_rows(xd: Tensor, rows: Tensor, p: DevicePlan, buf: Tensor, grad: bool, start_x: tuple[int, ...],
               weight_x: Tensor, block: tuple[int, int, int] | None = None) -> Tensor:
    """Column-windowed patches of the segment rows ``rows`` (flat image rows, ``Ts * Ly``) of the
    column-padded image ``xd``, written into ``buf[..., :Lx]`` of a buffer ``[N, Ts, Px, Ly, Fx]``
    zero-padded along the columns (the padding is never written, so the buffer is reused). A run
    past the (unpadded, zero-boundary) image meets zero weights only: it is clipped. With
    ``block`` (:func:`_row_block`) the rows are read through a strided view, not gathered."""
    n = xd.shape[0]
    ts, lx = buf.shape[1], p.ax.length
    ly, width = buf.shape[3], xd.shape[-1]
    if block is None:
        r = xd.index_select(-2, rows).view(n, ts, ly, width)
    else:
        first, step, v = block
        r = xd[:, first : first + (ts - 1) * step + v].unfold(-2, v, step).transpose(-1, -2)  # [N, Ts, v, W]
        if v < ly:
            buf[:, :, :, v:, :lx] = 0
            buf = buf[:, :, :, :v]
    for grp in run_groups(start_x, lx, width, False):
        e, sl = grp.width, grp.items
        src = grp.runs(r).movedim(-2, 2).unsqueeze(3)  # [N, Ts, count, 1, Ly, e]
        w = weight_x[sl, :e].reshape(grp.count, grp.rep, 1, e)
        dst = buf[:, :, sl, :, :e].unflatten(2, (grp.count, grp.rep))
        if grad:  # out= is not differentiable
            dst[...] = src * w
        else:
            torch.mul(src, w, out=dst)
        if e < lx:
            buf[:, :, sl, :, e:lx] = 0
    return buf


def _row_weight(p: DevicePlan, first: int, cnt: int, step: int) -> Tensor:
    """Row windows of the pairs ``first, first + step, …`` (``cnt`` of them), ``[cnt, 1, 1, Ly]``."""
    w = p.weight_y[first : first + (cnt - 1) * step + 1 : step]  # [cnt, Ly, 1]
    return w.reshape(cnt, 1, 1, w.shape[1])


def _columns(p: DevicePlan, col_nodes: tuple[int, int] | None,
             col_inner: bool = False) -> tuple[tuple[int, ...], Tensor, tuple[int, ...]]:
    """Column pair starts and windows and tile starts of the column nodes ``[b0, b1)`` (all:
    ``None``): the pairs of those nodes and the tiles they land in."""
    if col_inner:  # all but the outermost column segments and their pairs (one each)
        return p.start_x[1:-1], p.weight_x[1:-1], p.out_start_x[1:-1]
    if col_nodes is None:
        return p.start_x, p.weight_x, p.out_start_x
    b0, b1 = col_nodes
    m = p.ax.m
    return p.start_x[b0 * m : b1 * m], p.weight_x[b0 * m : b1 * m], p.out_start_x[b0 : b1 + m - 1]


def _chunks_in(seg_range: tuple[int, int] | None, n_segments: int, rows_per_chunk: int | None) -> list[tuple[int, int]]:
    s0, s1 = seg_range if seg_range is not None else (0, n_segments)
    return [(a + s0, b + s0) for a, b in _segment_chunks(s1 - s0, rows_per_chunk)]


def fft_forward(x: Tensor, spec: Tensor, p: DevicePlan, b: int, c: int, rows_per_chunk: int | None = None,
                seg_range: tuple[int, int] | None = None, col_nodes: tuple[int, int] | None = None,
                out: Tensor | None = None, col_inner: bool = False, keep: dict | None = None) -> Tensor:
    """``[B*C, H, W]`` -> ``[B*C, H, W]`` (added to ``out`` when given); ``spec``: the node
    spectra from :func:`kernel_spectra`
    with ``transposed=True`` (``[kb, kc, gy, gx, Fx//2 + 1, Fy]``).

    Each windowed pair patch is zero-padded to the FFT size ``>= L + K - 1`` (so the circular
    convolution is the linear one), multiplied by its node's spectrum, summed per segment in
    the Fourier domain (one inverse FFT per segment) and overlap-added. The loop runs over
    ``rows_per_chunk`` *segment* rows at a time (bounded memory, cache-sized buffers): the
    pairs of a segment row all live in that chunk, so every pair is transformed once and every
    segment inverse-transformed once.

    ``seg_range`` (segment rows ``[t0, t1)``) and ``col_nodes`` (column nodes ``[b0, b1)``, with
    ``spec`` sliced to them) restrict the work to the pairs that land there: exact for an image
    that vanishes outside the windows of the nodes they cover (:mod:`svblur.operator.box`).

    ``keep`` (a dict the caller holds over its calls, e.g. its chunks of samples) keeps the work
    buffers between calls: their zero padding is then written once, not once per call.

    The 2-D transform is split by axes because the windows are separable: a row window is a
    scalar per row, so it commutes with the transform along the rows (the columns' axis). The
    real transform along the columns therefore runs once per (segment row, column pair) on the
    ``Ly`` rows that hold data, not once per (row pair, column pair) on all ``Fy`` rows (half the
    count at ``m_y = 2``); the row windows are applied to its half spectra while they are
    transposed into the layout of the complex transform along the rows, which then runs along
    the contiguous last axis (torch's CPU FFT along a non-last axis is ~2× slower). Products and
    segment sums happen in that transposed layout, the inverse undoes the two steps.
    """
    n, h, _ = x.shape
    ay, ax = p.ay, p.ax
    ly, ny, nx = ay.length, ay.n_out, ax.n_out
    hx = nx // 2 + 1
    grad = torch.is_grad_enabled() and (x.requires_grad or spec.requires_grad)
    xd = x if p.src_x is None else _pad_columns(x, p)  # (zero boundary: runs are clipped to the image)
    seg_rows = _segment_rows(p)
    start_x, weight_x, out_start_x = _columns(p, col_nodes, col_inner)
    px = len(start_x)
    tile_groups = clipped_run_groups(out_start_x, nx, ax.shift, ax.n_image, True)
    if out is None:
        out = x.new_zeros(n, h, ax.n_image)
    # buffers by shape: a padding zeroed for one plan is the padding of another with the same key
    key = (n, px, ly, ax.length, nx, ny, x.dtype, str(x.device))
    store: dict = {} if keep is None or grad else keep.setdefault(("fft_forward",) + key, {})
    bufs: dict[int, Tensor] = store.setdefault("bufs", {})
    tbufs: dict[int, Tensor] = store.setdefault("tbufs", {})
    work: dict = store.setdefault("work", {})
    for t0, t1 in _chunks_in(seg_range, ay.n_segments, rows_per_chunk):
        p0, p1, groups = _segment_pairs(ay, t0, t1)
        pc, ts = p1 - p0, t1 - t0
        buf = bufs.get(ts)
        if buf is None or grad:
            # only the zero padding is zeroed: the patches overwrite the rest in every chunk
            buf = bufs[ts] = (x.new_zeros if grad else x.new_empty)(n, ts, px, ly, nx)
            if not grad:
                buf[..., ax.length :].zero_()
        _fill_rows(xd, seg_rows[t0 * ly : t1 * ly], p, buf, grad, start_x, weight_x, _row_block(p, t0, t1))
        fx = torch.fft.rfft(buf, dim=-1)  # [N, Ts, Px, Ly, hx]: the columns' real transform
        tb = tbufs.get(pc)
        if tb is None or grad:
            tb = tbufs[pc] = (fx.new_zeros if grad else fx.new_empty)(n, pc, px, hx, ny)
            if not grad:
                tb[..., ly:].zero_()
        fxt = fx.transpose(-1, -2)  # [N, Ts, Px, hx, Ly]
        for s, cnt, q, mm in _segment_pair_runs(ay.n_nodes, ay.m, t0, t1):
            # the mm pairs of each of cnt segments are consecutive: one product writes them all,
            # reading each segment's half spectra once (complex times real: a real view with its
            # size-2 last axis is 4x slower)
            wy = p.weight_y[p0 + q : p0 + q + cnt * mm].view(cnt, mm, 1, 1, ly)
            src = fxt[:, s : s + cnt].unsqueeze(2)  # [N, cnt, 1, Px, hx, Ly]
            dst = tb[:, q : q + cnt * mm].unflatten(1, (cnt, mm))[..., :ly]
            if grad:
                dst[...] = src * wy
            else:
                torch.mul(src, wy, out=dst)
        del fx, fxt
        f = torch.fft.fft(tb, dim=-1)  # [N, Pc, Px, hx, Fy]: the rows' complex transform
        seg = _segment_product(f, spec, groups, ay.m, ax.m, ts, b, c, work, col_inner)
        del f
        zt = torch.fft.ifft(seg, dim=-1, norm="forward")  # [N, Ts, Tx, hx, Fy]
        del seg
        z = torch.fft.irfft(zt.transpose(-1, -2), n=nx, dim=-1, norm="forward")  # [N, Ts, Tx, Fy, Fx]
        del zt
        _add_tiles(out, z, ay, tile_groups, t0, t1)
        del z
    return out


def _tile_row_groups(ay: AxisPlan, t0: int, t1: int, disjoint: bool) -> tuple[ClippedRuns, ...]:
    """The segment rows ``[t0, t1)`` (items ``0 … t1 − t0 − 1``) as row-run groups of the image
    (:func:`clipped_run_groups` along the rows)."""
    starts = tuple(int(v) for v in ay.seg_start[t0:t1])
    return clipped_run_groups(starts, ay.n_out, ay.shift, ay.n_image, disjoint)


def _add_tiles(out: Tensor, z: Tensor, ay: AxisPlan, groups: tuple[ClippedRuns, ...], t0: int, t1: int) -> None:
    """The forward's crop and overlap-add in one pass: segment tiles ``z`` ``[N, Ts, Tx, Fy, Fx]``
    of segment rows ``[t0, t1)`` added to the image where they reach it, one strided view per
    (group of segment rows, group of tile columns) (transpose of :func:`_take_tiles`)."""
    for gy in _tile_row_groups(ay, t0, t1, True):
        rows = gy.row_runs(out)  # [N, cy, wy, W]
        for gx in groups:
            zz = z[:, gy.items, gx.items, gy.src : gy.src + gy.width, gx.src : gx.src + gx.width]
            gx.runs(rows).add_(zz.transpose(2, 3))  # runs: [N, cy, wy, cx, wx]


def _take_tiles(y: Tensor, z: Tensor, ay: AxisPlan, groups: tuple[ClippedRuns, ...], t0: int, t1: int) -> Tensor:
    """Transpose of :func:`_add_tiles`: the tiles ``z`` ``[N, Ts, Tx, Fy, Fx]`` (any contents on
    entry) of segment rows ``[t0, t1)`` read from ``y`` where they reach the image, zero
    elsewhere."""
    ny, nx = z.shape[-2:]
    ts, tx = z.shape[1:3]
    row_groups = _tile_row_groups(ay, t0, t1, False)
    cov_y, cov_x = [False] * ts, [False] * tx
    for gy in row_groups:
        zy = z[:, gy.items]
        if gy.src:
            zy[..., : gy.src, :] = 0
        if gy.src + gy.width < ny:
            zy[..., gy.src + gy.width :, :] = 0
        for i in range(gy.first, gy.items.stop, gy.item_step):
            cov_y[i] = True
    for gx in groups:
        zx = z[:, :, gx.items]
        if gx.src:
            zx[..., : gx.src] = 0
        if gx.src + gx.width < nx:
            zx[..., gx.src + gx.width :] = 0
        for j in range(gx.first, gx.items.stop, gx.item_step):
            cov_x[j] = True
    for i, done in enumerate(cov_y):
        if not done:
            z[:, i] = 0
    for j, done in enumerate(cov_x):
        if not done:
            z[:, :, j] = 0
    for gy in row_groups:
        rows = gy.row_runs(y)  # [N, cy, wy, W]
        for gx in groups:
            z[:, gy.items, gx.items, gy.src : gy.src + gy.width, gx.src : gx.src + gx.width] = (
                gx.runs(rows).transpose(2, 3))
    return z


def fft_adjoint(y: Tensor, cspec: Tensor, p: DevicePlan, b: int, c: int, rows_per_chunk: int | None = None,
                seg_range: tuple[int, int] | None = None, col_nodes: tuple[int, int] | None = None,
                col_inner: bool = False, acc: Tensor | None = None, raw: bool = False) -> Tensor:
    """Transpose of :func:`fft_forward` (``acc``: a ``raw`` result of an earlier call, added to,
    which must be at least as wide; ``raw``: the result on the column-padded domain, before
    :func:`unpad_columns`): ``cspec`` is the conjugate of its node spectra (same
    transposed layout: circular correlation), and every step is replaced by its transpose, in
    reverse order (chunks of segment rows, as in the forward: each segment transformed once).

    The pairs' inverse transforms are split as the forward's: the complex inverse along the rows
    per pair, then the row windows and the sum over the pairs of one segment row (which read the
    same image rows), then one real inverse along the columns per (segment row, column pair) on
    its ``Ly`` rows only, before the column windows scatter them. The summed rows are kept at an
    unaliased length (:func:`_unaliased_length`) for that inverse's transposing input copy.
    """
    n = y.shape[0]
    ay, ax = p.ay, p.ax
    ly, ny, nx = ay.length, ay.n_out, ax.n_out
    lx = ax.length
    grad = torch.is_grad_enabled() and (y.requires_grad or cspec.requires_grad)
    start_x, weight_x, out_start_x = _columns(p, col_nodes, col_inner)
    px = len(start_x)
    tile_groups = clipped_run_groups(out_start_x, nx, ax.shift, ax.n_image, False)
    work: dict = {}
    zero_x = p.src_x is None  # zero boundary: the columns are the image's, runs are clipped to it
    width = ax.n_image if zero_x else ax.n_dom + lx
    if acc is None:
        xd = y.new_zeros(n, ay.n_image, width)
    else:
        xd, width = acc, acc.shape[-1]
    seg_rows = _segment_rows(p)
    for t0, t1 in _chunks_in(seg_range, ay.n_segments, rows_per_chunk):
        p0, p1, groups = _segment_pairs(ay, t0, t1)
        pc, ts = p1 - p0, t1 - t0
        shape = (n, ts, len(out_start_x), ny, nx)
        z = _take_tiles(y, y.new_empty(shape) if grad else _work(work, "tiles", y, shape), ay, tile_groups, t0, t1)
        f = torch.fft.rfft(z, dim=-1)  # [N, Ts, Tx, Fy, hx]
        del z
        # (a transposing copy first: torch's c2c reading the strided view measured 1.3-1.7x the copy and
        # a contiguous transform alone, no faster in the engine)
        f = torch.fft.fft(f.transpose(-1, -2).contiguous(), dim=-1)  # [N, Ts, Tx, hx, Fy]
        f = _segment_product_adjoint(f, cspec, groups, ay.m, ax.m, pc, b, c, work, col_inner)  # [N,Pc,Px,hx,Fy]
        g = torch.fft.ifft(f, dim=-1, norm="forward")[..., :ly]  # [N, Pc, Px, hx, Ly]
        del f
        # the row windows summed over each segment's pairs in the transposed layout (contiguous
        # reads and writes), transposed back by the real inverse's own input copy, which reads the
        # rows by columns: rows of an unaliased length (that copy 7x faster at Ly = 512, complex64)
        row = _unaliased_length(ly, g.element_size())
        acc = _work(None if grad else work, "acc", g, (n, ts, px, g.shape[-2], row))[..., :ly]  # [N,Ts,Px,hx,Ly]
        parts = []
        for s, cnt, q, mm in _segment_pair_runs(ay.n_nodes, ay.m, t0, t1):
            wy = p.weight_y[p0 + q : p0 + q + cnt * mm].view(cnt, mm, 1, 1, ly)
            src = g[:, q : q + cnt * mm].unflatten(1, (cnt, mm))  # [N, cnt, mm, Px, hx, Ly]
            if grad:
                parts.append((src * wy).sum(2))
                continue
            dst = acc[:, s : s + cnt]
            torch.mul(src[:, :, 0], wy[:, 0], out=dst)
            for d in range(1, mm):
                dst.addcmul_(src[:, :, d], wy[:, d])
        if grad:
            acc = torch.cat(parts, 1)
        del g
        gx = torch.fft.irfft(acc.transpose(-1, -2), n=nx, dim=-1, norm="forward")  # [N, Ts, Px, Ly, Fx]
        del acc
        block = _row_block(p, t0, t1)
        if block is not None and block[1] >= block[2]:
            # the transpose of _fill_rows' strided view: the column windows scatter the runs straight
            # into the segment rows of the result (disjoint row runs: no row buffer, no second add)
            first, step, v = block
            rows = xd[:, first : first + (ts - 1) * step + v].unfold(-2, v, step).transpose(-1, -2)  # [N,Ts,v,W]
            _scatter_runs(rows, gx[:, :, :, :v] if v < ly else gx, start_x, weight_x, lx, width)
            del gx
            continue
        cols = gx.new_zeros(n, ts, ly, width)
        _scatter_runs(cols, gx, start_x, weight_x, lx, width)
        del gx
        if block is None:
            xd.index_add_(-2, seg_rows[t0 * ly : t1 * ly], cols.view(n, ts * ly, -1))
        else:  # overlapping row runs (step < v): one add per segment row
            first, step, v = block
            for i in range(ts):
                xd[:, first + i * step : first + i * step + v] += cols[:, i, :v]
    return xd if zero_x or raw else _unpad_columns(xd, p)


def _scatter_runs(cols: Tensor, gx: Tensor, start_x: tuple[int, ...], weight_x: Tensor, lx: int, width: int) -> None:
    """Transpose of :func:`_fill_rows`' column windows: the column pairs' runs ``gx``
    ``[N, Ts, Px, v, >= Lx]`` weighted by their windows and added to ``cols`` ``[N, Ts, v, width]``
    (one strided view per group of pairs, :func:`run_groups`; the pairs that share a run one at a time)."""
    for grp in run_groups(start_x, lx, width, True):
        e = grp.width
        for r in range(grp.rep):
            sl = slice(grp.first + r, grp.items.stop, grp.item_step)
            w = weight_x[sl, :e][:, None]  # [count, 1, e]
            grp.runs(cols).addcmul_(gx[:, :, sl, :, :e].movedim(2, -2), w.movedim(0, -2))


def unpad_columns(xd: Tensor, p: DevicePlan) -> Tensor:
    """The image from a ``raw`` :func:`fft_adjoint` result (the boundary pads folded back)."""
    return xd if p.src_x is None else _unpad_columns(xd, p)


def _segment_rows(p: DevicePlan) -> Tensor:
    """Image row read by each row of every row segment (``[Ty * Ly]``): the rows of any pair in
    the segment (the interval tiling's two pairs of a segment read the same rows)."""
    if p.seg_gather_y is None:
        ay = p.ay
        first = torch.zeros(ay.n_segments, dtype=torch.long)
        for pidx in reversed(range(ay.n_pairs)):
            first[int(ay.pair_segment[pidx])] = pidx
        idx = (first[:, None] * ay.length + torch.arange(ay.length)).reshape(-1).to(p.gather_y.device)
        p.seg_gather_y = p.gather_y[idx]
    return p.seg_gather_y


# ----------------------------------------------------------------------------- direct path
def _pair_kernels(kernels: Tensor, p: DevicePlan) -> Tensor:
    """``[kb, kc, gy, gx, K, K]`` -> ``[kb, kc, Py, Px, K, K]`` (node kernel of every pair)."""
    kb, kc, gy, gx, k1, k2 = kernels.shape
    kk = kernels.view(kb, kc, gy, 1, gx, 1, k1, k2)
    kk = kk.expand(kb, kc, gy, p.ay.m, gx, p.ax.m, k1, k2)
    return kk.reshape(kb, kc, gy * p.ay.m, gx * p.ax.m, k1, k2)


def _grouped(pairs: Tensor, kernels: Tensor, b: int, c: int, p: DevicePlan) -> tuple[Tensor, Tensor, int]:
    """Lay out pair patches and kernels for one grouped (depthwise) convolution."""
    kb = kernels.shape[0]
    pk = _pair_kernels(kernels, p)
    npair = pk.shape[2] * pk.shape[3]
    k1, k2 = pk.shape[-2:]
    if kb == 1:
        # kernels shared over the batch: batch stays the conv batch, (C, pairs) are the groups
        weight = pk.expand(1, c, *pk.shape[2:]).reshape(c * npair, 1, k1, k2)
        inp = pairs.reshape(b, c * npair, *pairs.shape[-2:])
    else:
        weight = pk.expand(b, c, *pk.shape[2:]).reshape(b * c * npair, 1, k1, k2)
        inp = pairs.reshape(1, b * c * npair, *pairs.shape[-2:])
    return inp, weight, inp.shape[1]


def direct_forward(x: Tensor, kernels: Tensor, p: DevicePlan, b: int, c: int) -> Tensor:
    nb = x.shape[0]
    pairs = gather_pairs(x, p)  # [N, Py, Px, Ly, Lx]
    inp, weight, groups = _grouped(pairs, kernels, b, c, p)
    # conv_transpose2d is the scatter: out[i + k] += in[i] · w[k] (a true convolution)
    z = F.conv_transpose2d(inp, weight, groups=groups)
    z = z.view(nb, *pairs.shape[1:3], *z.shape[-2:])
    return overlap_add(z, p.pair_out_y, p.start_x, p.ax, p.ay.n_image)


def direct_adjoint(y: Tensor, kernels: Tensor, p: DevicePlan, b: int, c: int) -> Tensor:
    nb = y.shape[0]
    py, px = p.ay.n_pairs, p.ax.n_pairs
    z = overlap_add_adjoint(y, p.pair_out_y, p.start_x, p.ax, py, p.ax.n_out)  # [N, Py, Px, My, Mx]
    inp, weight, groups = _grouped(z, kernels, b, c, p)
    # conv2d is the correlation, the transpose of the scatter above
    pairs = F.conv2d(inp, weight, groups=groups)
    return gather_pairs_adjoint(pairs.view(nb, py, px, *pairs.shape[-2:]), p)
