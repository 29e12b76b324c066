"""Colour filter arrays: the Bayer mosaic and its demosaicing (bilinear, Malvar–He–Cutler).

A CFA is named by its 2×2 tile read row by row: ``"RGGB"`` has red at (row 0, col 0), green at
(0, 1) and (1, 0), blue at (1, 1). All four Bayer orders are supported (:data:`CFA_PATTERNS`).
Pixel (row, col) of the image has the colour of tile entry ``(row % 2, col % 2)``: the tile is
anchored at the top-left pixel, as in a raw file whose crop starts on an even row and column.

Demosaicing is implemented here in torch (shifted sums; Malvar's by one small convolution), not taken
from a library:
kornia's ``raw_to_rgb`` offers bilinear only, colour-demosaicing is numpy (no batches, no GPU, no
gradients). The tests compare both methods with colour-demosaicing where it is installed.
"""
from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import check_choice, check_finite_pixels, compute_dtype, to_bchw

__all__ = ["CFA_PATTERNS", "DEMOSAIC_METHODS", "cfa_channel_map", "mosaic", "demosaic"]

#: The four Bayer orders (2×2 tile, row by row).
CFA_PATTERNS: tuple[str, ...] = ("RGGB", "BGGR", "GRBG", "GBRG")
#: ``demosaic`` methods.
DEMOSAIC_METHODS: tuple[str, ...] = ("bilinear", "malvar")
_CHANNEL = {"R": 0, "G": 1, "B": 2}


def _check_cfa(cfa: object) -> str:
    if isinstance(cfa, str):
        cfa = cfa.upper()
    return check_choice("cfa", cfa, CFA_PATTERNS)


def cfa_channel_map(cfa: str, height: int, width: int, device: torch.device | str | None = None) -> Tensor:
    """The colour index (0 R, 1 G, 2 B) of every pixel, ``[height, width]`` int64."""
    tile = torch.tensor([_CHANNEL[c] for c in _check_cfa(cfa)], device=device).reshape(2, 2)
    rows = torch.arange(height, device=device) % 2
    cols = torch.arange(width, device=device) % 2
    return tile[rows[:, None], cols[None, :]]


def mosaic(rgb: Tensor, cfa: str = "RGGB", *, check_finite: bool = True) -> Tensor:
    """Sample one colour per pixel: ``[B, 3, H, W]`` (CHW in kind) -> ``[B, 1, H, W]``.

    Parameters
    ----------
    rgb : Tensor
        A 3-channel image (R, G, B), CHW or BCHW, floating point.
    cfa : str
        One of :data:`CFA_PATTERNS`.
    check_finite : bool, keyword-only
        Refuse NaN/inf in ``rgb`` (default; the sensor's own calls, on checked data, skip it).

    Notes
    -----
    Computed as ``Σ_c rgb[:, c]·[pixel has colour c]`` (three contiguous multiply-adds, exact for
    finite values and ~3x faster on a CPU than strided copies): an infinite value in a channel that
    a pixel does not sample would make that pixel NaN, hence the check.

    Raises
    ------
    ValueError
        Unknown ``cfa``; ``rgb`` without exactly 3 channels; NaN/inf in ``rgb``.
    TypeError
        ``rgb`` not a floating-point tensor.
    """
    cfa = _check_cfa(cfa)
    x, restore = to_bchw(rgb, "rgb")
    if x.shape[1] != 3:
        raise ValueError(f"rgb must have 3 channels (R, G, B), got {x.shape[1]} (shape {tuple(rgb.shape)})")
    if check_finite:
        check_finite_pixels("rgb", x)
    # three contiguous multiply-adds by the colour's 0/1 map (exact: x·1 + y·0 + z·0 = x for finite
    # values) are ~3x faster on a CPU than four strided copies
    onehot = (cfa_channel_map(cfa, x.shape[-2], x.shape[-1], x.device)
              == torch.arange(3, device=x.device).reshape(3, 1, 1)).to(x.dtype)
    out = torch.mul(x[:, 0], onehot[0]).addcmul_(x[:, 1], onehot[1]).addcmul_(x[:, 2], onehot[2]).unsqueeze(1)
    return restore(out)


RowWeights = tuple[tuple[int, Tensor], ...]


def _mosaic_row_weights(cfa: str, width: int, scale: Tensor) -> tuple[RowWeights, RowWeights]:
    """Per row phase (0, 1): the two colours ``(channel, weights [B, 1, W])`` a Bayer tile's row holds,
    with the one-row 0/1 map of that colour times the per-sample ``scale`` ``[B, 1, 1, 1]``."""
    tile = [_CHANNEL[c] for c in cfa]
    cols = torch.arange(width, device=scale.device) % 2
    s = scale.reshape(-1, 1, 1)
    rows = tuple(tuple((tile[2 * r + j], (cols == j).to(scale.dtype) * s) for j in range(2)) for r in range(2))
    return rows[0], rows[1]


def _mosaic_scaled_into(rgb: Tensor, rows: tuple[RowWeights, RowWeights], out: Tensor) -> None:
    """``out ← scale·mosaic(rgb)`` for an even height, row phase by row phase (weights from
    :func:`_mosaic_row_weights`): one multiply and one multiply-add of the row's two channels (the
    third channel is not read). ``rgb`` ``[B, 3, H, W]``, ``out`` ``[B, 1, H, W]``."""
    b, _, h, w = rgb.shape
    dst_all = out.reshape(b, h // 2, 2, w)
    for r, ((c0, w0), (c1, w1)) in enumerate(rows):
        dst = dst_all[:, :, r]
        torch.mul(rgb[:, c0, r::2], w0, out=dst)
        dst.addcmul_(rgb[:, c1, r::2], w1)


def _mosaic_planes_into(rgb: Tensor, cfa: str, scale: Tensor, out: Tensor) -> None:
    """``out[:, 2r + s] ← scale·rgb[:, colour(r, s), r::2, s::2]``: the mosaic as its four CFA phase
    planes (each ``[B, H/2, W/2]``, contiguous), scaled per sample (``scale`` ``[B, 1, 1, 1]``).
    ``rgb`` ``[B, 3, H, W]`` with H and W even; ``out`` ``[B, 4, H/2, W/2]``."""
    tile = [_CHANNEL[c] for c in cfa]
    if _pairs_as_words(rgb):
        # each pair of columns as one 64-bit word (little-endian: the even column in the low half): the
        # even plane is the word cast to int32 (it keeps the low 32 bits), the odd one the word shifted
        # down by 32 and cast; contiguous, vectorised passes instead of stride-2 reads (~0.8x the time),
        # then one multiply of the contiguous planes: the same single rounding, so the same values
        words = rgb.view(torch.int64)
        for p in range(4):
            r, c = divmod(p, 2)
            src, dst = words[:, tile[p], r::2], out[:, p].view(torch.int32)
            if c == 0:
                dst.copy_(src)
            else:
                torch.bitwise_right_shift(src, 32, out=dst)
        out.mul_(scale.reshape(-1, 1, 1, 1))
        return
    s = scale.reshape(-1, 1, 1)
    for p in range(4):
        r, c = divmod(p, 2)
        torch.mul(rgb[:, tile[p], r::2, c::2], s, out=out[:, p])


def _pairs_as_words(rgb: Tensor) -> bool:
    """Whether ``rgb``'s column pairs can be read as 64-bit words: float32 on a little-endian machine,
    rows contiguous, even strides and storage offset (each pair 8-byte aligned)."""
    return (rgb.dtype == torch.float32 and sys.byteorder == "little" and rgb.stride(-1) == 1
            and rgb.shape[-1] % 2 == 0 and rgb.storage_offset() % 2 == 0
            and all(st % 2 == 0 for st in rgb.stride()[:-1]))


def _pair_mean_into(src: Tensor, dim: int, forward: bool, out: Tensor) -> None:
    """The mean of neighbouring entries of a CFA phase plane along ``dim`` (-1: columns, -2: rows):
    ``(src[i] + src[i+1])/2`` (``forward``; the last entry ``src[-1]``) or ``(src[i-1] + src[i])/2``
    (the first ``src[0]``). The mosaic's mirrored border (pixel -1 is pixel 1, of the same colour) is a
    repeated border on a phase plane. ``torch.lerp(a, b, 0.5)``: one pass, no scaling pass after."""
    n = src.shape[dim]
    a, b = src.narrow(dim, 0, n - 1), src.narrow(dim, 1, n - 1)
    edge = n - 1 if forward else 0
    torch.lerp(a, b, 0.5, out=out.narrow(dim, 0 if forward else 1, n - 1))
    out.narrow(dim, edge, 1).copy_(src.narrow(dim, edge, 1))


def _bilinear_planes_into(planes: Tensor, cfa: str, work: Tensor, out: Tensor) -> None:
    """The bilinear demosaic of :func:`_bilinear` computed on the four CFA phase planes.

    ``planes`` ``[B, 4, H/2, W/2]`` (phase ``(r, s)`` at index ``2r + s``, as
    :func:`_mosaic_planes_into` writes them), ``work`` ``[B, 6, H/2, W/2]`` scratch, ``out``
    ``[B, 3, H, W]`` (float32 or float64, H and W even). See :class:`_PlanesDemosaic`.
    """
    _PlanesDemosaic(planes, cfa, work, out).run(0, planes.shape[0])


class _OutRows(NamedTuple):
    """A view of the whole batch's output, taken per chunk as ``view[start:start + count]``."""

    view: Tensor


class _PlanesDemosaic:
    """The bilinear demosaic on the CFA phase planes as a fixed list of torch calls on views made once.

    Every interpolated value is a mean of 2 or of 2 means of 2 (``torch.lerp(a, b, 0.5)``, one pass; the
    mosaic's mirrored border, pixel -1 being pixel 1 of the same colour, is a repeated border on a phase
    plane). In any Bayer order a plane's mean along its row is the missing colour at the other column
    phase of that row, forward for the planes of column phase 0, backward for the others (one pass for
    two planes). Red (blue) on its own rows is its samples and their row means, written into the output
    as complex numbers (real: even column, imaginary: odd; one contiguous pass: writes to every other
    column cost ~2x more on a CPU); on the other rows it is the mean of the output rows above and below,
    read and written as whole rows (the diagonal phase is the column mean of the row means). Green at the
    red and blue phases is the mean of its row and column means, and both its rows are written as complex
    numbers. Equal to :func:`_bilinear` up to float rounding (``lerp`` rounds ``(a + b)/2`` its own way).

    ``planes``, ``work`` (``[B0, 6, H/2, W/2]``): a chunk's buffers, of which :meth:`run` uses the first
    ``count`` samples; ``out``: the output ``[N, 3, H, W]``, of which :meth:`run` writes samples
    ``start:start + count``. The views are made here once: their dispatch (~2 µs each, ~60 per chunk)
    would otherwise be a third of the demosaic's cost at 256².
    """

    def __init__(self, planes: Tensor, cfa: str, work: Tensor, out: Tensor) -> None:
        self.size = planes.shape[0]
        self.steps: list[tuple[Callable[..., object], tuple[object, ...], dict[str, object]]] = []
        tile = [_CHANNEL[c] for c in cfa]
        # work slots 0-1: the row means of planes 0 and 2 (forward), 2-3 of planes 1 and 3 (backward)
        self._pair_mean(planes[:, 0::2], -1, True, work[:, 0:2])
        self._pair_mean(planes[:, 1::2], -1, False, work[:, 2:4])
        row_mean = {0: 0, 2: 1, 1: 2, 3: 3}  # plane -> the slot of its row mean
        complex_dtype = torch.complex64 if out.dtype == torch.float32 else torch.complex128
        for c in (0, 2):  # red and blue: one sample per 2x2 tile, at phase (rc, sc)
            pc = tile.index(c)
            rc, sc = divmod(pc, 2)
            own, mean = planes[:, pc], work[:, row_mean[pc]]
            self.steps.append((torch.complex, (own, mean) if sc == 0 else (mean, own),
                               {"out": _OutRows(out[:, c, rc::2].view(complex_dtype))}))
            self._pair_mean(_OutRows(out[:, c, rc::2]), -2, rc == 0, _OutRows(out[:, c, 1 - rc::2]))
        g_rows: list[Tensor] = []
        slot = 4
        for p in range(4):  # green at the red and blue phases: the mean of its 2 row and 2 column neighbours
            if tile[p] == 1:
                g_rows.append(planes[:, p])
                continue
            r, s = divmod(p, 2)
            col = work[:, slot]
            slot += 1
            self._pair_mean(planes[:, 2 * (1 - r) + s], -2, r == 1, col)
            a = work[:, row_mean[2 * r + 1 - s]]
            self.steps.append((torch.lerp, (a, col, 0.5), {"out": a}))
            g_rows.append(a)
        for r in range(2):
            self.steps.append((torch.complex, (g_rows[2 * r], g_rows[2 * r + 1]),
                               {"out": _OutRows(out[:, 1, r::2].view(complex_dtype))}))

    def _pair_mean(self, src: Tensor | _OutRows, dim: int, forward: bool, dst: Tensor | _OutRows) -> None:
        """The steps of :func:`_pair_mean_into` (``src``, ``dst``: chunk buffers or output rows)."""
        def views(t: Tensor | _OutRows, start: int, length: int) -> Tensor | _OutRows:
            return _OutRows(t.view.narrow(dim, start, length)) if isinstance(t, _OutRows) else t.narrow(dim, start,
                                                                                                      length)
        n = (src.view if isinstance(src, _OutRows) else src).shape[dim]
        edge = n - 1 if forward else 0
        self.steps.append((torch.lerp, (views(src, 0, n - 1), views(src, 1, n - 1), 0.5),
                           {"out": views(dst, 0 if forward else 1, n - 1)}))
        self.steps.append((Tensor.copy_, (views(dst, edge, 1), views(src, edge, 1)), {}))

    def run(self, start: int, count: int) -> None:
        """The demosaic of the chunk's first ``count`` samples into output samples ``start:start + count``."""
        whole = count == self.size

        def take(v: object) -> object:
            if isinstance(v, _OutRows):
                return v.view[start:start + count]
            if isinstance(v, Tensor) and not whole:
                return v[:count]
            return v

        for fn, args, kwargs in self.steps:
            fn(*(take(a) for a in args), **{k: take(v) for k, v in kwargs.items()})


def _odd_column_weights(width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[W]``: 0 at even columns, 1 at odd ones (the weight of ``torch.lerp`` that picks a row's odd
    columns from its second operand: ``a + 0·(b − a) = a`` and ``b − (b − a)·0 = b`` exactly, as torch
    evaluates a weight below and above ½)."""
    return (torch.arange(width, device=device) % 2).to(dtype)


def _mosaic_rows_into(rgb: Tensor, cfa: str, scale: Tensor, out: Tensor) -> None:
    """``out ← scale·mosaic(rgb)`` in the image's own layout, ``out`` ``[B, H, W]`` (H >= 2), by
    ``torch.lerp`` with 0/1 weights (exact selection) on whole rows (contiguous, vectorised: a
    stride-2 read costs ~3x the time per value), then one multiply by the per-sample ``scale``
    ``[B, 1, 1, 1]``. ``rgb`` ``[B, 3, H, W]``, contiguous for the one-pass form below. An infinite
    value in a channel a pixel does not sample makes that pixel NaN.

    With red on the even rows (RGGB, GRBG) and an even height, one ``lerp`` over the whole mosaic: green
    where it is sampled, else the red-and-blue view ``rgb[:, 0]`` on the even rows and ``rgb[:, 2]`` on
    the odd ones (one strided view: the blue channel is a fixed ``2HW + W`` elements past the red one's
    row above), the output written contiguously. Otherwise one ``lerp`` per row phase of its two colours.
    """
    tile = [_CHANNEL[c] for c in cfa]
    b, _, h, w = rgb.shape
    if tile.index(0) < 2 and h % 2 == 0 and rgb.is_contiguous():
        red_blue = rgb.as_strided((b, h // 2, 2, w), (3 * h * w, 2 * w, 2 * h * w + w, 1), rgb.storage_offset())
        torch.lerp(rgb[:, 1].view(b, h // 2, 2, w), red_blue, _red_blue_weights(cfa, w, rgb.dtype, rgb.device),
                   out=out.view(b, h // 2, 2, w))
    else:
        odd = _odd_column_weights(w, rgb.dtype, rgb.device)
        for r in range(2):
            torch.lerp(rgb[:, tile[2 * r], r::2], rgb[:, tile[2 * r + 1], r::2], odd, out=out[:, r::2])
    out.mul_(scale.reshape(-1, 1, 1))


@functools.lru_cache(maxsize=8)
def _red_blue_weights(cfa: str, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[2, W]``: 1 where a pixel of row phase (0, 1) is red or blue, 0 where it is green."""
    tile = [_CHANNEL[c] for c in cfa]
    cols = torch.arange(width, device=device) % 2
    return torch.stack([(cols == 0) if tile[2 * r] != 1 else (cols == 1) for r in range(2)]).to(dtype)


@functools.lru_cache(maxsize=8)
def _green_weights(cfa: str, height: int, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[H, W]``: 1 at the green pixels, 0 at the red and blue ones."""
    return (cfa_channel_map(cfa, height, width, device) == 1).to(dtype)


class _RowsDemosaic:
    """The bilinear demosaic of :func:`_bilinear` at full resolution, for noise version 4 of
    :class:`~svblur.RandomSensor`: two neighbour means of the mosaic, every output row written once.

    On the mosaic ``x`` ``[M, H, W]`` (any H, W >= 2): ``hm`` the mean of each pixel's left and right
    neighbours (in any Bayer order: green at a red or blue pixel, red or blue at a green one), ``vm``
    of its upper and lower ones, each one ``torch.lerp(a, b, 0.5)`` of shifted views, the border
    mirrored (pixel -1 is pixel 1, of the same colour: the first and last columns/rows copy their one
    neighbour). Red (blue) on its own rows alternates between the pixel and ``hm``: one ``lerp`` by
    0/1 column weights (exact selection) writes them; on the other rows it is the mean of the output
    rows above and below (one ``lerp`` of whole output rows, just written: the vertical mean at the
    columns of green pixels, the mean of the four diagonal neighbours at the others). Green is the
    pixel or, at red and blue pixels, the mean of ``hm`` and ``vm`` (the four edge neighbours): one
    ``lerp`` over the whole channel by its 0/1 map. The mosaic in the image's layout needs no column
    interleave (version 3's phase planes write theirs with ``torch.complex``, ~1.6x a vectorised
    pass). Equal to :func:`_bilinear` up to float rounding (``lerp`` rounds ``(a + b)/2`` its own way).

    ``x``, ``hm``, ``vm``: a chunk's buffers ``[M, H, W]`` (``hm`` and ``vm`` free for this: e.g. the
    noise's spent normals and scratch), of which :meth:`run` uses the first ``count`` samples;
    ``out``: the output ``[N, 3, H, W]``, of which :meth:`run` writes samples ``start:start + count``.
    The views are made once (their dispatch would be a tenth of the demosaic's cost at 256²).
    """

    def __init__(self, x: Tensor, hm: Tensor, vm: Tensor, cfa: str, out: Tensor) -> None:
        self.size, h, w = x.shape
        self.steps: list[tuple[Callable[..., object], tuple[object, ...], dict[str, object]]] = []
        tile = [_CHANNEL[c] for c in cfa]
        odd = _odd_column_weights(w, x.dtype, x.device)
        self._mean(x, -1, hm)
        for c in (0, 2):
            r, s = divmod(tile.index(c), 2)
            own, other = out[:, c, r::2], out[:, c, 1 - r::2]
            ends = (x[:, r::2], hm[:, r::2]) if s == 0 else (hm[:, r::2], x[:, r::2])
            self.steps.append((torch.lerp, (*ends, odd), {"out": _OutRows(own)}))
            # the other rows: the mean of the own rows above and below (mirrored at the border)
            n_own, n_other = own.shape[1], other.shape[1]
            first = 1 if r == 1 else 0  # with the colour on odd rows, row 0 mirrors row 1
            if first:
                self.steps.append((Tensor.copy_, (_OutRows(other[:, :1]), _OutRows(own[:, :1])), {}))
            self.steps.append((torch.lerp, (_OutRows(own[:, :n_own - 1]), _OutRows(own[:, 1:]), 0.5),
                               {"out": _OutRows(other[:, first:first + n_own - 1])}))
            if first + n_own - 1 < n_other:  # the last row mirrors the one above it
                self.steps.append((Tensor.copy_, (_OutRows(other[:, -1:]), _OutRows(own[:, -1:])), {}))
        self._mean(x, -2, vm)
        self.steps.append((torch.lerp, (hm, vm, 0.5), {"out": hm}))  # green at red and blue: the mean of 4
        green = _green_weights(cfa, h, w, x.dtype, x.device)
        self.steps.append((torch.lerp, (hm, x, green), {"out": _OutRows(out[:, 1])}))

    def _mean(self, src: Tensor, dim: int, dst: Tensor) -> None:
        """``dst`` ← the mean of each entry's two neighbours along ``dim`` of ``src`` (mirrored border)."""
        n = src.shape[dim]
        self.steps.append((torch.lerp, (src.narrow(dim, 0, n - 2), src.narrow(dim, 2, n - 2), 0.5),
                           {"out": dst.narrow(dim, 1, n - 2)}))
        self.steps.append((Tensor.copy_, (dst.narrow(dim, 0, 1), src.narrow(dim, 1, 1)), {}))
        self.steps.append((Tensor.copy_, (dst.narrow(dim, n - 1, 1), src.narrow(dim, n - 2, 1)), {}))

    def run(self, start: int, count: int) -> None:
        """The demosaic of the chunk's first ``count`` samples into output samples ``start:start + count``."""
        whole = count == self.size

        def take(v: object) -> object:
            if isinstance(v, _OutRows):
                return v.view[start:start + count]
            if isinstance(v, Tensor) and not whole and v.ndim >= 3:  # a chunk buffer (the weights: 1-2 dims)
                return v[:count]
            return v

        for fn, args, kwargs in self.steps:
            fn(*(take(a) for a in args), **{k: take(v) for k, v in kwargs.items()})


# Malvar, He & Cutler (2004), "High-quality linear interpolation for demosaicing of Bayer-patterned
# color images", ICASSP: gradient-corrected bilinear interpolation, four 5x5 filters (x 1/8).
_MALVAR_G_AT_RB = [[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1], [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]]
# R at a green pixel of a red row (B at a green pixel of a blue row): horizontal neighbours
_MALVAR_ROW = [[0, 0, 0.5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1], [0, -1, 0, -1, 0], [0, 0, 0.5, 0, 0]]
_MALVAR_DIAG = [[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5], [0, 2, 0, 2, 0], [0, 0, -1.5, 0, 0]]


#: Pixels per chunk of the batch in the bilinear demosaic: a chunk's few
#: full-resolution intermediates stay in the CPU's cache, so each pass reads cache, not memory.
_CACHE_BLOCK_PIXELS: int = 1 << 17


def _bilinear(raw: Tensor, cfa: str, develop: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """Bilinear interpolation from each colour's own neighbours: G at R/B the mean of the 4 edge
    neighbours; R (B) at G the mean of the 2 edge neighbours of that colour; R at B (B at R) the
    mean of the 4 diagonal ones. The border is mirrored (a mirrored pixel has the same colour).

    Computed at full resolution from three neighbour sums (horizontal, vertical, diagonal) and, per
    output colour, a sum of those weighted by per-pixel maps (1 on its own pixels, 1/2 or 1/4 where
    that sum is the rule, 0 elsewhere): contiguous, vectorised passes (strided quarter-plane writes
    cost ~10x more on a CPU), over chunks of the batch that fit the cache. For an even height the
    sum runs per row phase (a red row, a blue row): each colour there takes only its 2 or 3 nonzero
    terms (7 passes, not 11) with one-row weights, in the same order, so the values are the same.

    ``develop``: per-sample ``(black, gain, scale)`` ``[B, 1, 1, 1]``, applied first as
    ``(raw − black)·gain / scale`` (in place, chunk by chunk while it is in the cache; ``raw`` is
    the caller's own buffer).
    """
    b, _, h, w = raw.shape
    if h < 2 or w < 2:
        if develop is not None:
            _develop_(raw, *develop)
        return raw.expand(b, 3, h, w).clone()
    weights = _bilinear_weights(cfa, h, w, raw.dtype, raw.device)
    phases = _bilinear_phase_terms(cfa, w, raw.dtype, raw.device) if h % 2 == 0 else None
    out = raw.new_empty((b, 3, h, w))
    step = max(1, _CACHE_BLOCK_PIXELS // (h * w))
    for i in range(0, b, step):
        chunk = raw[i:i + step]
        if develop is not None:
            _develop_(chunk, *(t if t.shape[0] == 1 else t[i:i + step] for t in develop))
        if phases is not None:
            _bilinear_phases_into(chunk, phases, out[i:i + step])
        else:
            _bilinear_into(chunk, weights, out[i:i + step])
    return out


def _develop_(raw: Tensor, black: Tensor, gain: Tensor, scale: Tensor) -> None:
    """``raw ← (raw − black)·gain / scale`` in place (the order of :meth:`Sensor.develop`'s operations)."""
    raw.sub_(black).mul_(gain).div_(scale)


def _neighbour_sums(raw: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(x, horizontal, vertical, diagonal)`` neighbour sums of ``raw`` ``[B, 1, H, W]``, each ``[B, H, W]``."""
    p = F_nn.pad(raw, (1, 1, 1, 1), mode="reflect")[:, 0]  # reflect keeps the CFA phase
    x = raw[:, 0]
    horiz = p[:, 1:-1, :-2] + p[:, 1:-1, 2:]
    vert_wide = p[:, :-2, :] + p[:, 2:, :]
    vert = vert_wide[:, :, 1:-1]
    diag = vert_wide[:, :, :-2] + vert_wide[:, :, 2:]
    return x, horiz, vert, diag


def _bilinear_into(raw: Tensor, weights: Tensor, out: Tensor) -> None:
    """``out[:, c] = Σ_k weights[c, k] · (x, horizontal, vertical, diagonal neighbour sums)[k]``."""
    sums = _neighbour_sums(raw)
    x = sums[0]
    for c in range(3):
        dst = out[:, c]
        torch.mul(x, weights[c, 0], out=dst)
        for k in (1, 2) if c == 1 else (1, 2, 3):  # G never takes the diagonal sum
            dst.addcmul_(sums[k], weights[c, k])


PhaseTerms = tuple[tuple[tuple[tuple[int, Tensor], ...], ...], ...]


def _bilinear_phases_into(raw: Tensor, phases: PhaseTerms, out: Tensor, offset: Tensor | None = None) -> None:
    """:func:`_bilinear_into` for an even height, per row phase: ``phases[r][c]`` lists the nonzero
    ``(k, one-row weights)`` of colour ``c`` on rows ``r::2``; the first term is a multiply, the others
    multiply-adds, as there (a skipped term adds an exact 0).

    Per-sample weights ``[B, 1, W]`` (:func:`_scaled_phase_terms`) and ``offset`` ``[B, 1, 1, 1]`` give
    ``out = scale·demosaic(raw) + offset`` (the weights of every output pixel sum to one, so an offset
    of the mosaic is one of the output: a develop ``(raw − black)·scale`` is ``offset = −black·scale``)."""
    b, _, h, w = raw.shape
    sums = [s.reshape(b, h // 2, 2, w) for s in _neighbour_sums(raw)]
    dst_all = out.reshape(b, 3, h // 2, 2, w)
    off = None if offset is None else offset.reshape(-1, 1, 1)
    for r in range(2):
        for c in range(3):
            dst = dst_all[:, c, :, r]
            (k0, w0), *rest = phases[r][c]
            if off is None:
                torch.mul(sums[k0][:, :, r], w0, out=dst)
            else:
                torch.addcmul(off, sums[k0][:, :, r], w0, out=dst)
            for k, wk in rest:
                dst.addcmul_(sums[k][:, :, r], wk)


def _scaled_phase_terms(phases: PhaseTerms, scale: Tensor) -> PhaseTerms:
    """The weights of :func:`_bilinear_phase_terms` times a per-sample ``scale`` ``[B, 1, 1, 1]``: ``[B, 1, W]``."""
    s = scale.reshape(-1, 1, 1)
    return tuple(tuple(tuple((k, wk * s) for k, wk in terms) for terms in row) for row in phases)


def _phase_rows(phases: PhaseTerms, start: int, count: int) -> PhaseTerms:
    """Samples ``start:start + count`` of per-sample phase weights."""
    return tuple(tuple(tuple((k, wk[start:start + count]) for k, wk in terms) for terms in row) for row in phases)


@functools.lru_cache(maxsize=8)
def _bilinear_phase_terms(cfa: str, w: int, dtype: torch.dtype, device: torch.device) -> PhaseTerms:
    """Per row phase (0, 1) and colour (R, G, B): the ``(k, weights [W])`` of :func:`_bilinear_weights`
    whose row is not all zero (rows 0 and 1 of the maps; the maps repeat every 2 rows)."""
    wts = _bilinear_weights(cfa, 2, w, dtype, device)
    return tuple(tuple(tuple((k, wts[c, k, r].clone()) for k in range(4) if bool(wts[c, k, r].any()))
                       for c in range(3)) for r in range(2))


@functools.lru_cache(maxsize=8)
def _bilinear_weights(cfa: str, h: int, w: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[3, 4, H, W]``: for R, G, B the weights of (own pixel, horizontal sum, vertical sum, diagonal
    sum) at each pixel (G's diagonal map is zero)."""
    r, g, bl, red_row = _phase(cfa, h, w, device)
    f = [m.to(dtype) for m in (r, g, bl, g & red_row, g & ~red_row)]
    rr, gg, bb, g_red_row, g_blue_row = f
    zero = torch.zeros_like(rr)
    wts = torch.stack([
        torch.stack([rr, 0.5 * g_red_row, 0.5 * g_blue_row, 0.25 * bb]),
        torch.stack([gg, 0.25 * (1 - gg), 0.25 * (1 - gg), zero]),
        torch.stack([bb, 0.5 * g_blue_row, 0.5 * g_red_row, 0.25 * rr]),
    ])
    return wts


def _phase(cfa: str, h: int, w: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Masks ``[H, W]``: red, green, blue pixels, and the rows that hold red pixels."""
    idx = cfa_channel_map(cfa, h, w, device)
    red_row = (idx == 0).any(dim=1, keepdim=True).expand(h, w)
    return idx == 0, idx == 1, idx == 2, red_row


def _malvar(raw: Tensor, cfa: str) -> Tensor:
    b, _, h, w = raw.shape
    if h < 3 or w < 3:  # reflect padding of 2 needs 3 pixels; a tiny image falls back to bilinear
        return _bilinear(raw, cfa)
    row = raw.new_tensor(_MALVAR_ROW)
    k = torch.stack((raw.new_tensor(_MALVAR_G_AT_RB), row, row.T, raw.new_tensor(_MALVAR_DIAG)))[:, None] / 8
    # reflect padding keeps the CFA phase: pixel -1 mirrors pixel 1, of the same colour
    pad = F_nn.pad(raw, (2, 2, 2, 2), mode="reflect")
    f = F_nn.conv2d(pad, k)  # [B, 4, H, W]: G at R/B, row-type, column-type, diagonal
    r, g, bl, red_row = _phase(cfa, h, w, raw.device)
    x = raw[:, 0]
    out_r = torch.where(r, x, torch.where(g & red_row, f[:, 1], torch.where(g, f[:, 2], f[:, 3])))
    out_b = torch.where(bl, x, torch.where(g & ~red_row, f[:, 1], torch.where(g, f[:, 2], f[:, 3])))
    out_g = torch.where(g, x, f[:, 0])
    return torch.stack((out_r, out_g, out_b), dim=1)


def demosaic(raw: Tensor, cfa: str = "RGGB", method: str = "bilinear", *, check_finite: bool = True) -> Tensor:
    """Interpolate the two missing colours of every pixel: ``[B, 1, H, W]`` -> ``[B, 3, H, W]``.

    Parameters
    ----------
    raw : Tensor
        One-channel mosaic (HW, 1HW or B1HW), floating point; linear values (subtract the black
        level first).
    cfa : str
        One of :data:`CFA_PATTERNS`.
    method : {"bilinear", "malvar"}
        ``"bilinear"``: each colour interpolated from its own samples (shifted sums; mirrored
        border). ``"malvar"``: Malvar, He & Cutler (2004),
        gradient-corrected bilinear (5×5 filters; reflect padding, which keeps the CFA phase):
        about 5 dB better on natural images, exact on flat colour.
    check_finite : bool, keyword-only
        Refuse NaN/inf in ``raw`` (default: one would spread to its neighbours' colours; the
        sensor's own calls, on checked data, skip it).

    Returns
    -------
    Tensor
        RGB, ``[B, 3, H, W]`` (HW input -> ``[3, H, W]``; CHW -> CHW); dtype and device follow the
        input (float16/bfloat16 computed in float32).

    Raises
    ------
    ValueError
        Unknown ``cfa`` or ``method``; ``raw`` with more than one channel; NaN/inf in ``raw``.
    TypeError
        ``raw`` not a floating-point tensor.

    Examples
    --------
    >>> import torch
    >>> rgb = torch.tensor([0.2, 0.5, 0.8]).reshape(1, 3, 1, 1).expand(1, 3, 8, 8)
    >>> out = demosaic(mosaic(rgb, "GRBG"), "GRBG", method="malvar")
    >>> bool(torch.allclose(out, rgb, atol=1e-6))
    True
    """
    cfa = _check_cfa(cfa)
    check_choice("method", method, DEMOSAIC_METHODS)
    hw_input = isinstance(raw, Tensor) and raw.ndim == 2
    x, restore = to_bchw(raw, "raw")
    if x.shape[1] != 1:
        raise ValueError(f"raw must have one channel (a CFA mosaic), got {x.shape[1]} (shape {tuple(raw.shape)})")
    if check_finite:
        check_finite_pixels("raw", x)
    dt = x.dtype
    x = x.to(compute_dtype(dt))
    if method == "bilinear":
        out = _bilinear(x, cfa)
    else:
        out = _malvar(x, cfa)
    out = out.to(dt)
    return out[0] if hw_input else restore(out)
