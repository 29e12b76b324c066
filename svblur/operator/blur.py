"""The spatially varying blur operator: overlap-add forward, its exact adjoint, fast paths.

The model (fixed, independent of any lens):

* a field of node kernels ``k[i, j]`` (``[..., gy, gx, K, K]``); node ``(i, j)`` sits at pixel
  row ``(i + 0.5)·H/gy − 0.5`` and column ``(j + 0.5)·W/gx − 0.5``;
* every source pixel ``s`` has the PSF ``h_s`` = bilinear interpolation of the node kernels
  at ``s`` (constant beyond the outermost nodes);
* every source pixel spreads into the output with its own PSF ("scatter", what a lens does,
  because the PSF is indexed by the ideal image point)::

      y[t] = Σ_s h_s[t − s] · x[s]

  Kernel index ``(K//2, K//2)`` is offset zero: a kernel whose mass sits one column right of
  centre moves the image one pixel right.

Since ``h_s = Σ_n w_n(s) k_n`` with ``w_n`` the bilinear (hat) windows, the sum splits into
``y = Σ_n k_n ⊛ (w_n ⊙ x)``: overlap-add with bilinear windows on the *input* patches computes
the model **exactly**, not approximately (``tests/test_operator.py`` checks it against a
pixel-by-pixel implementation of the formula to 1e-12). The other order, windows on the
output ("gather", ``y[t] = Σ_s h_t[t − s] x[s]``), is a different operator and is not what
svblur computes. See ``docs/operator.md``.
"""
from __future__ import annotations

import contextlib
import functools
import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import (
    FINITE_SKIP_HINT,
    check_choice,
    check_finite_pixels,
    check_pair,
    compute_dtype,
    require_finite_float,
    shape4,
    to_bchw,
)
from . import _overlap_add as _oa
from .eager import eager_under_compile
from .heap import settle_heap

__all__ = [
    "SpatiallyVaryingBlur",
    "BlurPlan",
    "spatially_varying_blur",
    "spatially_varying_blur_adjoint",
    "FieldInfo",
    "analyse_kernels",
    "METHODS",
    "set_engine_threads",
]

BOUNDARIES = _oa.BOUNDARIES
WINDOWS = _oa.WINDOWS
METHODS = ("auto", "fft", "direct")
# ``tiling=``: one tiling for both axes, or ``"rows/columns"`` (the windows are separable, so each
# axis may be tiled on its own: the engine takes any pair counts ``m_y``, ``m_x``)
TILING_CHOICES = ("auto",) + _oa.TILINGS + tuple(f"{a}/{b}" for a in _oa.TILINGS for b in _oa.TILINGS if a != b)


def axis_tilings(tiling: str) -> tuple[str, str]:
    """The (rows, columns) tilings of a plan's ``tiling`` (``"interval"``, ``"node"`` or
    ``"rows/columns"``)."""
    ty, _, tx = tiling.partition("/")
    return ty, tx or ty


def _tiling_name(ty: str, tx: str) -> str:
    return ty if ty == tx else f"{ty}/{tx}"


def _tiling_candidates(tiling: str, ry: int, rx: int, mixed: bool = True) -> list[tuple[str, str]]:
    """The (rows, columns) tilings to estimate: the forced one, or every pair (``mixed``: also one tiling
    per axis; an axis with one node has one plan whatever its tiling: it takes the other axis' name, so
    no plan is estimated twice)."""
    if tiling != "auto":
        return [axis_tilings(tiling)]
    out: list[tuple[str, str]] = []
    for ty in _oa.TILINGS:
        for tx in _oa.TILINGS:
            if ty != tx and not mixed:
                continue
            cand = (tx if ry == 1 else ty, ty if rx == 1 else tx)
            if ry == 1 and rx == 1:
                cand = ("interval", "interval")
            if cand not in out:
                out.append(cand)
    return out

# Cost model constants, seconds per unit, fitted to single-thread CPU times on a 2-core x86
# (AMD EPYC, MKL FFT) with torch 2.13 (minimum thread CPU time of batched 1-D transforms along
# the last axis, lengths 80 and 160: real r2c/c2r 44 ns + 0.115 ns·n·log2(n) per row, complex
# 17.5 ns + 0.22 ns·n·log2(n) per row). Only their ratios matter for the choice; the absolute
# values make explain()'s estimates readable. The engine splits every 2-D transform by axes
# (real along the columns, complex along the rows, see _overlap_add.fft_forward), and its
# adjoint runs the same transforms transposed, so forward and adjoint cost the same.
# (Until 0.2 the model counted whole 2-D transforms, c2r ~1.6x dearer than r2c, and the adjoint
# of the interval tiling was dearer than its forward.)
_SEC_PER_REAL_ROW = 44e-9  # per row of a real 1-D transform (r2c or c2r) along the last axis
_SEC_PER_REAL_NLOGN = 0.115e-9  # per n·log2(n) of that row
_SEC_PER_COMPLEX_ROW = 17.5e-9  # per row of a complex 1-D transform along the last axis
_SEC_PER_COMPLEX_NLOGN = 0.22e-9  # per n·log2(n) of that row
_SEC_PER_R2C = 0.15e-9  # per n·log2(n) of a real-to-complex 2-D FFT of n points (node spectra)
_SEC_PER_MAC_DIRECT = 0.06e-9  # per multiply-add of the depthwise (transposed) convolution
_SEC_PER_ELEMENT = 1.0e-9  # per element touched by gathers, spectrum products, overlap-add
# per contiguous run of the FFT path's memory passes (a pair's column run, a transposed pair row, a tile row):
# fitted with the per-element cost on the four passes' measured times (13 cases of 512²-2048², grids 4-16,
# K 15-63, tilings interval and interval/node; one thread): 0.44 ns per element and 5.3 ns per run, i.e.
# 12 ns against the model's 1 ns per element. Narrow runs cost more per element (512², grid 16: 32-48 wide).
_SEC_PER_RUN = 12e-9
_SEC_PER_ELEMENT_DIRECT = 2.0e-9  # the same on the direct path (patch layouts for conv)
# The terms above are the model's *base* (fitted at 512²-2048²): the edge plans and the per-axis tilings are
# decided on it, unchanged. The method's choice weighs calls (_method_seconds) with what small images add:
# a fit over 224 timed fft/direct pairs (64²-512², grids 2-16, K 5-31, 1 and 3 channels, 4 x 3 per-sample
# batches; one thread, medians) gave an FFT call 0.54x the base's transforms and passes plus ~98 µs per
# engine call and ~50 µs per (row pair, column pair) offset of its tiling (each a series of torch calls:
# 100-290 of them per call, ~1.3 µs each), and a direct call ~193 µs (230 µs: 96²-128², grid 2, K 9 then
# right) plus 0.031 ns per multiply-add (more for patches past 64 KiB) and 0.43 ns per element (the base's
# 0.06 / 2.0 ns are 2-4x high below 512²).
_FFT_BASE_SCALE = 0.54
_SEC_PER_CALL_FFT = 98e-6
_SEC_PER_OFFSET_FFT = 50e-6  # per m_y·m_x (the interval tiling's 2 x 2 pair offsets: 4)
_SEC_PER_CALL_DIRECT = 230e-6
_SEC_PER_MAC_DIRECT_CALL = 0.031e-9
_SEC_PER_ELEMENT_DIRECT_CALL = 0.43e-9
_DIRECT_PATCH_ELEMENTS = 16384  # Ly·Lx: 64 KiB in float32
_DIRECT_LARGE_PATCH_SLOPE = 1.0  # per doubling of a patch past _DIRECT_PATCH_ELEMENTS (fitted)
# Node spectra computed on a call (per-sample kernels, or a functional call) by the split transforms of
# _oa.kernel_spectra (kernels more than a quarter of the FFT size): per n·log2(n) of its K1 real rows of
# length Fx and Fx//2 + 1 complex rows of length Fy: ~0.3 ns. Measured inside calls (chunks of a few
# samples, as _apply computes them; one thread) for 8-32 x 3 per-sample batches, g 4-8, K 31, FFT sizes
# 54-96: 0.6-1.3x this estimate (a module counted none of it; the 2-D n·log n term above is kept for the
# DFT-matrix route of small kernels).
_SEC_PER_SPECTRUM_NLOGN = 0.3e-9
# Samples (or segment rows of one sample) are processed in chunks whose pair buffers take about
# this many bytes: the working set stays in cache and the peak memory is a small multiple of the
# image (measured with the 0.2 engine: 4 MiB chunks ~25% faster than 16 MiB ones; with the split
# transforms 8 MiB chunks 0-7% faster than 4 MiB ones at 512²-2048², grid 8, and 3-7% for
# 32 x 3 x 256² per-sample batches: fewer chunks, fewer small torch calls).
_CHUNK_BYTES = 8 * 2**20
# Floor on the segment rows per chunk (chunks are runs of segment rows: every pair and segment is
# transformed once whatever the chunking; 1: cache locality wins).
_MIN_ROWS_INTERVAL = 1


# The outermost segment rows/columns run apart (``_oa.edge_plan``) only where that saves at least
# this many estimated seconds per image and axis (the extra engine calls cost ~0.5 ms): 512², grid 8
# (0.67-0.76 ms estimated) measured 0.90-0.99x the time with them, grid 16 (0.5 ms) 1.0-1.07x.
_EDGE_MIN_SECONDS = 0.6e-3

# Per-axis tilings ("interval/node") are cost-model candidates only where a call is estimated at least this
# many seconds per image (make_plan).
_MIXED_MIN_SECONDS = 2.0e-3

# On a GPU big batches win and there is no small cache to fit: chunks only bound the memory.
_CHUNK_BYTES_GPU = 1 * 2**30


def _chunk_budget(sample_bytes: int, device: torch.device | None = None) -> int:
    """Bytes of pair buffers per chunk (``sample_bytes``: one sample's image, for policies
    that scale with it; the current one does not)."""
    if device is not None and device.type != "cpu":
        return _CHUNK_BYTES_GPU
    return _CHUNK_BYTES


# ----------------------------------------------------------------------------- validation
def _as_kernels6(kernels: object) -> Tensor:
    """Validate ``kernels`` and view it as ``[kb, kc, gy, gx, K1, K2]``."""
    if not isinstance(kernels, Tensor):
        raise TypeError(f"kernels must be a torch.Tensor, got {type(kernels).__name__}")
    if not kernels.is_floating_point():
        raise TypeError(f"kernels must be a floating-point tensor, got dtype {kernels.dtype}")
    if kernels.ndim not in (4, 5, 6):
        raise ValueError(
            "kernels must have shape [gy, gx, K, K], [C, gy, gx, K, K] or [B, C, gy, gx, K, K], "
            f"got {tuple(kernels.shape)} ({kernels.ndim} dims)"
        )
    if any(s == 0 for s in kernels.shape):
        raise ValueError(f"kernels must not have an empty dimension, got shape {tuple(kernels.shape)}")
    if not torch.isfinite(kernels.detach()).all():
        raise ValueError("kernels must be finite, got NaN or inf entries")
    while kernels.ndim < 6:
        kernels = kernels.unsqueeze(0)
    return kernels


def _check_batch(k6: Tensor, b: int, c: int) -> None:
    kb, kc = k6.shape[:2]
    if kc not in (1, c):
        allowed = "1 channel" if c == 1 else f"1 or {c} channels"
        raise ValueError(
            f"kernels have {kc} channels (shape {tuple(k6.shape)} as [B, C, gy, gx, K, K]) but x has "
            f"C={c}; expected kernels with {allowed}"
        )
    if kb not in (1, b):
        raise ValueError(
            f"kernels have batch size {kb} (shape {tuple(k6.shape)} as [B, C, gy, gx, K, K]) but x has "
            f"B={b}; expected kernels with batch size 1 or {b}"
        )


# ----------------------------------------------------------------------------- field analysis
@dataclass(frozen=True)
class FieldInfo:
    """What the kernels allow: identity, or which grid axes actually vary."""

    identity: bool
    vary_y: bool
    vary_x: bool


def analyse_kernels(k6: Tensor) -> FieldInfo:
    """Exact (bitwise) tests for the fast paths; cheap, O(size of the kernels)."""
    k = k6.detach()
    k1, k2 = k.shape[-2:]
    delta = torch.zeros(k1, k2, dtype=k.dtype, device=k.device)
    delta[k1 // 2, k2 // 2] = 1
    identity = bool((k == delta).all())
    vary_y = bool((k != k[:, :, :1]).any())
    vary_x = bool((k != k[:, :, :, :1]).any())
    return FieldInfo(identity, vary_y, vary_x)


def _reduce(k6: Tensor, info: FieldInfo) -> Tensor:
    """Drop grid axes along which the field is constant (the windows sum to one)."""
    if not info.vary_y:
        k6 = k6[:, :, :1]
    if not info.vary_x:
        k6 = k6[:, :, :, :1]
    return k6


# ----------------------------------------------------------------------------- cost model
@dataclass(frozen=True)
class BlurPlan:
    """The path, method and tiling chosen for one input shape, with the estimated cost."""

    shape: tuple[int, int, int, int]
    path: str  # "identity" | "invariant" | "overlap-add"
    method: str  # "none" | "fft" | "direct"
    reason: str
    tiling: str = ""
    grid: tuple[int, int] = (1, 1)
    kernel_size: tuple[int, int] = (1, 1)
    segments: tuple[int, int] = (0, 0)
    pairs: tuple[int, int] = (0, 0)
    patch: tuple[int, int] = (0, 0)
    transform: tuple[int, int] = (0, 0)
    est_seconds: float = 0.0
    est_alternatives: dict = field(default_factory=dict)
    est_peak_bytes: int = 0
    # FFT lengths of the outermost segment rows and columns where they run apart (0: they do not)
    edge_transform: tuple[int, int] = (0, 0)


def _fft_nlogn(ny: int, nx: int) -> float:
    n = ny * nx
    return n * math.log2(max(n, 2))


def _estimate(
    ay: _oa.AxisPlan, ax: _oa.AxisPlan, method: str, nimg: int, nspec: int, ksize: tuple[int,
                                                                                         int], adjoint: bool = False
) -> tuple[float, int]:
    """Estimated seconds and peak working elements of one call (forward, or adjoint).

    FFT (:func:`_oa.fft_forward`; the adjoint runs the same transforms transposed): real
    transforms of length ``Fx`` over ``Ty·Px·Ly`` pair rows and ``Ty·Tx·Fy`` segment rows, complex
    ones of length ``Fy`` over ``(Py·Px + Ty·Tx)·(Fx//2 + 1)`` rows, ``nspec`` node-spectrum
    transforms when they are not cached, plus the memory passes (column-windowed patches, their
    row-windowed transposed half spectra, the products, the inverse's transposes, the overlap-add).
    Direct: ``P·Ly·Lx·K²`` multiply-adds plus the patch layouts.
    """
    sec, peak, _parts = _estimate_parts(ay, ax, method, nimg, nspec, ksize)
    return sec, peak


def _estimate_parts(
    ay: _oa.AxisPlan, ax: _oa.AxisPlan, method: str, nimg: int, nspec: int, ksize: tuple[int, int]
) -> tuple[float, int, tuple[float, float]]:
    """:func:`_estimate`'s seconds and peak with the two parts :func:`_method_seconds` reweighs: (transforms
    and passes, or multiply-adds) and (node spectra, or patch-layout elements), in base seconds."""
    py, ly = ay.weight.shape
    px, lx = ax.weight.shape
    ty, tx = ay.n_segments, ax.n_segments
    gathered = py * px * ly * lx
    if method == "fft":
        ny, nx = ay.n_out, ax.n_out
        hx = nx // 2 + 1
        real_rows = ty * px * ly + ty * tx * ny
        complex_rows = (py * px + ty * tx) * hx
        sec = nimg * (real_rows * (_SEC_PER_REAL_ROW + _SEC_PER_REAL_NLOGN * nx * math.log2(max(nx, 2)))
                      + complex_rows * (_SEC_PER_COMPLEX_ROW + _SEC_PER_COMPLEX_NLOGN * ny * math.log2(max(ny, 2))))
        spectra = nspec * ay.n_nodes * ax.n_nodes * _fft_nlogn(ny, nx) * _SEC_PER_R2C
        passes = ty * px * ly * lx + py * px * hx * (ly + ny) + ty * tx * (hx * ny + ny * nx)
        # each pass is torch elementwise kernels over contiguous runs (a pair's column run, a transposed
        # pair row, a tile row): a cost per run beside the one per element (narrow runs cost more)
        runs = ty * px * ly + py * px * hx + ty * tx * ny
        sec += nimg * (_SEC_PER_ELEMENT * passes + _SEC_PER_RUN * runs)
        spec_elems = py * px * ny * hx * 2
        peak = nimg * (ty * px * ly * nx + 2 * spec_elems)
        return sec + spectra, peak, (sec, spectra)
    my, mx = ay.n_out, ax.n_out
    macs = nimg * gathered * ksize[0] * ksize[1]
    elems = nimg * (gathered + py * px * my * mx)
    peak = nimg * (gathered + py * px * my * mx)
    return _SEC_PER_MAC_DIRECT * macs + _SEC_PER_ELEMENT_DIRECT * elems, peak, (macs, elems)


def _spectra_seconds(ay: _oa.AxisPlan, ax: _oa.AxisPlan, nspec: int, ksize: tuple[int, int]) -> float:
    """Estimated seconds of ``nspec`` node-spectrum sets computed on a call (:func:`_oa.kernel_spectra`)."""
    ny, nx = ay.n_out, ax.n_out
    per_node = _fft_nlogn(ny, nx) * _SEC_PER_R2C  # the DFT-matrix route of small kernels
    if 4 * ksize[0] > ny or 4 * ksize[1] > nx:  # the split transforms
        per_node = (ksize[0] * nx * math.log2(max(nx, 2)) + (nx // 2 + 1) * ny * math.log2(max(ny, 2))) \
            * _SEC_PER_SPECTRUM_NLOGN
    return nspec * ay.n_nodes * ax.n_nodes * per_node


def _method_seconds(ay: _oa.AxisPlan, ax: _oa.AxisPlan, method: str, nimg: int, nspec: int,
                    ksize: tuple[int, int], calls: int = 1) -> float:
    """Estimated seconds of one call for the choice between fft and direct: the base model reweighed for
    what small images add (the constants' notes), with the node spectra computed on the call
    (``nspec`` sets; per-sample kernels on every call) and ``calls`` engine calls (chunks of samples)."""
    _sec, _peak, (a, b) = _estimate_parts(ay, ax, method, nimg, 0, ksize)
    if method == "fft":
        return (_FFT_BASE_SCALE * a + _spectra_seconds(ay, ax, nspec, ksize)
                + calls * (_SEC_PER_CALL_FFT + _SEC_PER_OFFSET_FFT * ay.m * ax.m))
    # patches past the cache cost more per multiply-add (the grid-2 node plans' 192²-384² patches)
    patch = ay.length * ax.length
    large = _DIRECT_LARGE_PATCH_SLOPE * max(0.0, math.log2(patch / _DIRECT_PATCH_ELEMENTS))
    return _SEC_PER_CALL_DIRECT * calls + _SEC_PER_MAC_DIRECT_CALL * (1 + large) * a + _SEC_PER_ELEMENT_DIRECT_CALL * b


def _engine_calls(b: int, c: int, ay: _oa.AxisPlan, ax: _oa.AxisPlan, elem: int,
                  device: torch.device | None) -> int:
    """Engine calls of an FFT call: :func:`_apply`'s chunks of samples (its row chunks are one call's loop)."""
    per_bytes = c * ay.n_pairs * ax.n_pairs * ay.n_out * ax.n_out * elem
    step = max(1, int(_chunk_budget(c * ay.n_image * ax.n_image * elem, device) // max(per_bytes, 1)))
    return -(-b // step)


def make_plan(
    k6: Tensor,
    shape: tuple[int, int, int, int],
    boundary: str,
    window: str,
    overlap: float,
    method: str,
    info: FieldInfo | None = None,
    spectra_cached: bool = False,
    tiling: str = "auto",
    adjoint: bool = False,
) -> tuple[BlurPlan, Tensor, _oa.AxisPlan | None, _oa.AxisPlan | None]:
    """Choose path, method and tiling for input ``shape``; returns the plan, the (possibly
    reduced) kernels and the two axis plans."""
    b, c, h, w = shape
    grad_k = k6.requires_grad and torch.is_grad_enabled()
    if info is None:
        info = analyse_kernels(k6)
    kb, kc, gy, gx, k1, k2 = k6.shape
    if info.identity and not grad_k:
        plan = BlurPlan(shape, "identity", "none", "every node kernel is a delta at offset 0: y = x, no work",
                        grid=(gy, gx), kernel_size=(k1, k2))
        return plan, k6, None, None
    kr = k6 if grad_k else _reduce(k6, info)
    ry, rx = kr.shape[2:4]
    if ry == 1 and rx == 1:
        path = "invariant"
        reason = ("the kernels do not vary across the field: one convolution" if (gy, gx) != (1, 1)
                  else "a single node kernel: one convolution")
    else:
        path = "overlap-add"
        along = "rows and columns" if ry > 1 and rx > 1 else ("rows" if ry > 1 else "columns")
        reason = f"the field varies along {along}"
        if (ry, rx) != (gy, gx):
            reason += f" only; grid reduced from {gy}x{gx} to {ry}x{rx}"
    if grad_k and (gy, gx) != (1, 1):
        reason += " (kernels require grad: no data-dependent shortcut)"
    nimg = b * c
    nspec = 0 if spectra_cached else kb * kc
    candidates = {}
    methods = ("fft", "direct") if method == "auto" else (method,)

    def estimate(m: str, ty: str, tx: str) -> None:
        ay = _oa.axis_plan(h, ry, k1, boundary, window, overlap, ty, m == "fft")
        ax = _oa.axis_plan(w, rx, k2, boundary, window, overlap, tx, m == "fft")
        candidates[(m, _tiling_name(ty, tx))] = (*_estimate(ay, ax, m, nimg, nspec, (k1, k2), adjoint), ay, ax)

    for m in methods:
        for ty, tx in _tiling_candidates(tiling, ry, rx, mixed=False):
            estimate(m, ty, tx)
    # One tiling per axis competes only for shared node spectra that are cached, and where a call costs at
    # least _MIXED_MIN_SECONDS per image. A node-tiled axis has longer spectra, which per-sample kernels pay
    # on every call (then by the padded rfft2 at ~3x the base's 2-D n·log n): interval/node measured 6-11 % slower
    # for 4-32 x 3 x 256² per-sample batches, g 4-8, K 15-31 (and so a batch keeps the plan of each sample's
    # own operator). Below the threshold the choice saves microseconds (128²: none measured).
    best = min(v[0] for v in candidates.values()) / max(nimg, 1)
    if tiling == "auto" and nspec == 0 and kb == 1 and best >= _MIXED_MIN_SECONDS:
        for m in methods:
            for ty, tx in _tiling_candidates(tiling, ry, rx):
                if (m, _tiling_name(ty, tx)) not in candidates:
                    estimate(m, ty, tx)
    # The tiling of each method by the base model; the method by the call model (_method_seconds: small
    # images' per-call costs, and node spectra that per-sample kernels pay on every call, cached or not).
    # (The base alone chose before; with oa15's per-run cost it picked direct at 96²-128², grid 2, K 9 where
    # the FFT is 1.3x faster, and fft at 128², grids 3-4, K 9 where direct is 1.5-1.7x faster.)
    call_spec = kb * kc if kb > 1 else nspec
    elem = 4 if k6.dtype != torch.float64 else 8
    best_of: dict[str, tuple] = {}
    for key, val in candidates.items():
        if key[0] not in best_of or val[0] < best_of[key[0]][1][0]:
            best_of[key[0]] = (key, val)
    call_sec = {}
    for mm, (_key, val) in best_of.items():
        ay_, ax_ = val[2], val[3]
        calls = _engine_calls(b, c, ay_, ax_, elem, k6.device) if mm == "fft" else 1
        call_sec[mm] = _method_seconds(ay_, ax_, mm, nimg, call_spec, (k1, k2), calls)
    if path == "invariant" or k6.device.type != "cpu":
        # one convolution (the call model is fitted on the overlap-add engine), or a GPU (fitted on the CPU's
        # per-call costs): the base model chooses, with the spectra computed on the call
        call_sec = {mm: _estimate(val[2], val[3], mm, nimg, call_spec, (k1, k2), adjoint)[0]
                    for mm, (_key, val) in best_of.items()}
    m = min(call_sec, key=lambda mm: call_sec[mm])
    (m, chosen_tiling), (sec, peak, ay, ax) = best_of[m]
    # peak bytes: the image-sized buffers plus the chunked working buffers (see _apply)
    work: float = peak * elem
    if m == "fft":
        per_row = work / max(nimg, 1) / max(ay.n_nodes, 1)
        min_rows = _MIN_ROWS_INTERVAL if ay.m > 1 else 1
        work = min(work, 3 * max(_chunk_budget(c * h * w * elem, k6.device), min_rows * per_row))
    # bytes: ~5 image-sized buffers (the input, its padded copy, the output accumulator, its cropped
    # copy and a transient; measured peak RSS within 10 % at 3 x 2000² and 3 x 4000²) + the chunks
    peak = int(5 * nimg * h * w * elem + work)
    # the estimates explain() reports: the call model's for each method's tiling, and for its other tilings
    # that figure times their base ratio to it (the base model orders a method's tilings)
    alternatives = {f"{mm}/{tt}": call_sec[mm] * v[0] / max(best_of[mm][1][0], 1e-300)
                    for (mm, tt), v in candidates.items()}
    why = "forced by method=" + repr(method) if method != "auto" else "cheapest in the cost model"
    ty, tx = axis_tilings(chosen_tiling)
    ae = _oa.edge_plan(h, ry, k1, boundary, window, overlap, ty) if m == "fft" else None
    aex = _oa.edge_plan(w, rx, k2, boundary, window, overlap, tx) if m == "fft" else None
    # the edge parts' extra engine calls pay off only where they save enough time per image
    # (measured neutral to 7 % slower at 512², grid 16, ~0.5 ms estimated saving; faster from 512², grid 8,
    # 0.6 ms and more: 512²/8/31 0.90x, 512²/8/63 0.93-0.97x, 512²/8/15 0.97-0.99x the time without)
    if ae is not None and _oa.edge_share(ay, ae) * sec / max(nimg, 1) < _EDGE_MIN_SECONDS:
        ae = None
    if aex is not None and _oa.edge_share(ax, aex) * sec / max(nimg, 1) < _EDGE_MIN_SECONDS:
        aex = None
    plan = BlurPlan(
        shape, path, m, f"{reason}; {m} ({why})", chosen_tiling, (ry, rx), (k1, k2),
        (ay.n_segments, ax.n_segments), (ay.weight.shape[0], ax.weight.shape[0]),
        (ay.length, ax.length), (ay.n_out, ax.n_out), call_sec[m], alternatives, peak,
        (0 if ae is None else ae.n_out, 0 if aex is None else aex.n_out),
    )
    return plan, kr, ay, ax


def format_plan(plan: BlurPlan, k6_shape: tuple[int, ...], boundary: str, window: str, elem: int = 4) -> str:
    b, c, h, w = plan.shape
    lines = [
        f"SpatiallyVaryingBlur on x of shape (B, C, H, W) = {plan.shape}, kernels {list(k6_shape)} "
        f"[B, C, gy, gx, K, K], boundary={boundary!r}, window={window!r}",
        f"  path: {plan.path}: {plan.reason}",
    ]
    if plan.path == "identity":
        lines.append("  estimated cost: 0 (returns x)")
        return "\n".join(lines)
    kind = "FFT size" if plan.method == "fft" else "conv output"
    lines.append(
        f"  method: {plan.method}, tiling {plan.tiling!r}: grid {plan.grid[0]}x{plan.grid[1]}, "
        f"{plan.segments[0]}x{plan.segments[1]} segments, {plan.pairs[0]}x{plan.pairs[1]} windowed patches "
        f"of at most {plan.patch[0]}x{plan.patch[1]} px, {kind} {plan.transform[0]}x{plan.transform[1]}"
        + (f" (outermost segment rows/columns: {plan.edge_transform[0] or '-'}/{plan.edge_transform[1] or '-'})"
           if any(plan.edge_transform) else "")
    )
    alts = ", ".join(f"{k} {v * 1e3:.3g} ms" for k, v in sorted(plan.est_alternatives.items(), key=lambda kv: kv[1]))
    lines.append(f"  estimated cost (single-thread constants fitted on a 2-core x86 CPU): "
                 f"{plan.est_seconds * 1e3:.3g} ms; candidates: {alts}")
    image_bytes = b * c * h * w * elem
    lines.append(
        f"  estimated peak memory (input, output and chunked work buffers): "
        f"{plan.est_peak_bytes / 2**20:.3g} MiB ({plan.est_peak_bytes / max(image_bytes, 1):.2g}x the image)"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- threads
# The engine is a few hundred short steps per call. With several intra-op threads each step is a
# parallel region that waits for its slowest thread: beside a busy process (a data loader, a
# second job) a thread is often descheduled and the call collapses (measured at 1024², grid 8,
# K 31, 2 threads beside one spinning process: 8-15x the 2-thread FFT floor, against 1.5x with
# one engine thread; docs/benchmarks.md). So by default the CPU engine runs on one thread; run
# one operator per core (DataLoader workers already use one thread each) for throughput.
_engine_thread_limit: int | None = 1


def set_engine_threads(n: int | None) -> None:
    """Intra-op threads the CPU engine of :class:`SpatiallyVaryingBlur` may use (default 1).

    ``None`` follows ``torch.get_num_threads()``. More than one thread helps only on an idle
    machine (see ``docs/operator.md``, "Threads"); the setting is process-wide, as torch's.
    """
    global _engine_thread_limit
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"set_engine_threads: n must be an int >= 1 or None, got {n!r}")
    _engine_thread_limit = n


@contextlib.contextmanager
def _engine_threads(device: torch.device) -> Iterator[None]:
    """Cap torch's intra-op threads at the engine limit for one call (CPU only), then restore."""
    prev = torch.get_num_threads()
    limit = _engine_thread_limit
    if device.type != "cpu" or limit is None or prev <= limit:
        yield
        return
    torch.set_num_threads(limit)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


# ----------------------------------------------------------------------------- core
def _check_finite_input(xb: Tensor, name: str) -> None:
    """NaN/inf pixels -> ValueError (:func:`svblur._checks.check_finite_pixels`; one seam the solvers'
    tests count calls through)."""
    check_finite_pixels(name, xb, FINITE_SKIP_HINT)


def _full_precision(fn: Any) -> Any:
    """Run ``fn`` with autocast disabled: the operator computes in ``compute_dtype`` (float32 or
    float64) also under ``torch.autocast`` (bf16 autocast would otherwise run the FFTs' and
    convolutions' inputs in bf16)."""

    @functools.wraps(fn)
    def wrapper(x: Any, *args: Any, **kwargs: Any) -> Any:
        # a meta tensor has no autocast state: to_bchw refuses it by name
        dev = x.device.type if isinstance(x, Tensor) and not x.is_meta else "cpu"
        if not torch.is_autocast_enabled(dev):  # the common case: no context to enter per call
            return fn(x, *args, **kwargs)
        with torch.autocast(device_type=dev, enabled=False):
            return fn(x, *args, **kwargs)

    return wrapper


@_full_precision
def _apply(
    x: Tensor,
    k6: Tensor,
    boundary: str,
    window: str,
    overlap: float,
    method: str,
    adjoint: bool,
    info: FieldInfo | None = None,
    spectra: dict | None = None,
    tiling: str = "auto",
    check_finite: bool = True,
) -> tuple[Tensor, BlurPlan]:
    xb, restore = to_bchw(x, "y" if adjoint else "x")
    b, c, h, w = xb.shape
    if xb.numel() == 0:  # an empty batch, channel or axis: an empty output (as kornia does)
        return x, BlurPlan((b, c, h, w), "identity", "none", "empty input: nothing to blur")
    _check_batch(k6, b, c)
    if check_finite:
        _check_finite_input(xb, "y" if adjoint else "x")
    out_dtype = xb.dtype
    cdtype = compute_dtype(out_dtype)
    key_cached = spectra is not None
    grad_k = k6.requires_grad and torch.is_grad_enabled()
    plan_key = ("plan", b, c, h, w, adjoint, grad_k, boundary, window, overlap, method, tiling)
    hit = spectra.get(plan_key) if spectra is not None else None
    if hit is None:
        hit = make_plan(k6, (b, c, h, w), boundary, window, overlap, method, info, key_cached, tiling, adjoint)
        if spectra is not None:  # the module's cache: cleared whenever its kernels change
            spectra[plan_key] = hit
    plan, kr, ay, ax = hit
    if plan.path == "identity" or ay is None or ax is None:
        return x, plan
    if xb.device.type == "cpu":
        settle_heap()  # once per process: the engine's buffers are reused, not faulted in per call
    xf = xb.to(cdtype)
    kr = kr.to(device=xb.device, dtype=cdtype)
    p = _oa.device_plan(ay, ax, cdtype, xb.device)
    per_sample = kr.shape[0] > 1
    use_fft = plan.method == "fft"
    spec = None
    if use_fft and not per_sample:
        spec = _spectra(kr, ay, ax, adjoint, spectra, True)
    # the outermost segment rows and columns at their own, smaller FFT sizes (``_oa.edge_plan``)
    edges = _edge_parts(plan, kr, ay, ax, boundary, window, overlap, cdtype, xb.device) if use_fft else []
    edge_spec = [None if per_sample else _spectra(ke, ae_y, ae_x, adjoint, spectra, True)
                 for _pe, ke, ae_y, ae_x, _sr in edges]
    # Work on chunks of samples whose pair buffers fit in cache: the FFT path is memory-bound
    # and this keeps its working set (and the peak memory) a small multiple of one chunk.
    elem = torch.finfo(cdtype).bits // 8
    per_bytes = c * ay.n_pairs * ax.n_pairs * ay.n_out * ax.n_out * elem
    budget = _chunk_budget(c * h * w * elem, xb.device)
    step = max(1, int(budget // max(per_bytes, 1)))
    # one sample over budget: process its segment rows in chunks instead
    row_bytes = per_bytes // max(ay.n_nodes, 1)
    min_rows = _MIN_ROWS_INTERVAL if ay.m > 1 else 1
    rows_per_chunk = None if per_bytes <= budget else max(min_rows, int(budget // max(row_bytes, 1)))
    outs = []
    # The forward's work buffers, shared by its chunks (their zero padding written once per call, not per
    # chunk: 4 % of a 32 x 3 x 256² per-sample batch). Per-sample spectra stay computed chunk by chunk, hot
    # in cache for the engine: computed for 9 samples at once they cost 3-7 % more in the whole call (and
    # one output written by every chunk in place of the concatenation 2-4 % more: a cold 25 MB zeroed).
    keep: dict = {}
    with _engine_threads(xb.device):
        for b0 in range(0, b, step):
            b1 = min(b, b0 + step)
            if b1 - b0 != step:
                keep.clear()  # a last, smaller chunk: its own buffers, not beside the others
            xs = xf[b0:b1].reshape((b1 - b0) * c, h, w)
            ks = kr[b0:b1] if per_sample else kr
            if use_fft:
                sp = spec if spec is not None else _spectra(ks, ay, ax, adjoint, None, True)
                if not edges:
                    if adjoint:
                        outs.append(_oa.fft_adjoint(xs, sp, p, b1 - b0, c, rows_per_chunk))
                    else:
                        outs.append(_oa.fft_forward(xs, sp, p, b1 - b0, c, rows_per_chunk, keep=keep))
                    continue
                # the operator is a sum over segment rows and columns: the inner ones with the main
                # plan, the outermost ones with theirs (the adjoint accumulates on the padded
                # domain of the main plan, the widest)
                inner_y = (1, ay.n_segments - 1) if plan.edge_transform[0] else None
                inner_x = bool(plan.edge_transform[1])
                if adjoint:
                    acc = _oa.fft_adjoint(xs, sp, p, b1 - b0, c, rows_per_chunk, seg_range=inner_y,
                                          col_inner=inner_x, raw=True)
                else:
                    acc = _oa.fft_forward(xs, sp, p, b1 - b0, c, rows_per_chunk, seg_range=inner_y,
                                          col_inner=inner_x, keep=keep)
                for (pe, ke, ae_y, ae_x, seg_range), se in zip(edges, edge_spec, strict=True):
                    if se is None:
                        se = _spectra(ke[b0:b1], ae_y, ae_x, adjoint, None, True)
                    if adjoint:
                        acc = _oa.fft_adjoint(xs, se, pe, b1 - b0, c, rows_per_chunk, seg_range=seg_range, acc=acc,
                                              raw=True)
                    else:
                        acc = _oa.fft_forward(xs, se, pe, b1 - b0, c, rows_per_chunk, seg_range=seg_range, out=acc,
                                              keep=keep)
                if adjoint:
                    acc = _oa.unpad_columns(acc, p)
                outs.append(acc)
            else:
                direct = _oa.direct_adjoint if adjoint else _oa.direct_forward
                outs.append(direct(xs, ks, p, b1 - b0, c))
    out = outs[0] if len(outs) == 1 else torch.cat(outs)
    out = out.reshape(b, c, h, w).to(out_dtype)
    if not xb.is_contiguous() and xb.is_contiguous(memory_format=torch.channels_last):
        out = out.contiguous(memory_format=torch.channels_last)  # keep the caller's memory format
    return restore(out), plan


def _edge_parts(plan: BlurPlan, kr: Tensor, ay: _oa.AxisPlan, ax: _oa.AxisPlan, boundary: str, window: str,
                overlap: float, dtype: torch.dtype, device: torch.device) -> list:
    """The engine calls for the outermost segment rows and columns (``plan.edge_transform``):
    ``(device plan, their node kernels, row plan, column plan, segment rows)`` each. The rows
    ``{0, Ty − 1}`` run over every column with the main column plan (so the corners are theirs),
    the columns ``{0, Tx − 1}`` over the inner rows with the main row plan; the main plan then
    takes the inner rows and columns."""
    parts: list[tuple[_oa.DevicePlan, Tensor, _oa.AxisPlan, _oa.AxisPlan, tuple[int, int] | None]] = []
    k1, k2 = kr.shape[-2:]
    ty, tx = axis_tilings(plan.tiling)
    if plan.edge_transform[0]:
        ae = _oa.edge_plan(plan.shape[2], ay.n_nodes, k1, boundary, window, overlap, ty)
        if ae is not None:
            parts.append((_oa.device_plan(ae, ax, dtype, device), kr[:, :, [0, -1]], ae, ax, None))
    if plan.edge_transform[1]:
        ae = _oa.edge_plan(plan.shape[3], ax.n_nodes, k2, boundary, window, overlap, tx)
        if ae is not None:
            rows = (1, ay.n_segments - 1) if plan.edge_transform[0] else None
            parts.append((_oa.device_plan(ay, ae, dtype, device), kr[:, :, :, [0, -1]], ay, ae, rows))
    return parts


def _spectra(kr: Tensor, ay: _oa.AxisPlan, ax: _oa.AxisPlan, adjoint: bool, cache: dict | None,
             transposed: bool = False) -> Tensor:
    """Node kernel spectra at the plan's FFT size (conjugated for the adjoint), cached when
    ``cache`` is given and the kernels need no gradient; ``transposed``: the engine's layout
    ``[..., Fx//2 + 1, Fy]`` (:func:`_oa.fft_forward`), else ``[..., Fy, Fx//2 + 1]``."""
    key = (ay.n_out, ax.n_out, kr.dtype, str(kr.device), tuple(kr.shape), adjoint, transposed)
    store = cache if cache is not None and not kr.requires_grad else None
    spec = None if store is None else store.get(key)
    if spec is None:
        if transposed:  # the engine's spectra (normalised for its unscaled inverse transforms)
            spec = _oa.engine_spectra(kr, ay.n_out, ax.n_out, adjoint)
        else:
            spec = _oa.kernel_spectra(kr, ay.n_out, ax.n_out, transposed)
            if adjoint:
                spec = spec.conj().resolve_conj()
        if store is not None:
            store[key] = spec
    return spec


def _check_options(boundary: str, window: str, method: str, overlap: float, tiling: str = "auto") -> float:
    check_choice("tiling", tiling, TILING_CHOICES)
    check_choice("boundary", boundary, BOUNDARIES)
    check_choice("window", window, WINDOWS)
    check_choice("method", method, METHODS)
    overlap = require_finite_float("overlap", overlap)
    if not 0.0 < overlap <= 1.0:
        raise ValueError(f"overlap must lie in (0, 1] (fraction of the node spacing), got {overlap}")
    return overlap


def spatially_varying_blur(
    x: Tensor,
    kernels: Tensor,
    boundary: str = "zero",
    window: str = "bilinear",
    method: str = "auto",
    *,
    overlap: float = 0.25,
    tiling: str = "auto",
) -> Tensor:
    """Apply the spatially varying blur ``y[t] = Σ_s h_s[t − s] x[s]`` (scatter).

    Parameters
    ----------
    x : Tensor
        ``(B, C, H, W)``, ``(C, H, W)`` or ``(H, W)`` float image; the output has the same shape
        and dtype, on the same device.
    kernels : Tensor
        Node kernels ``[gy, gx, K, K]``, per channel ``[C, gy, gx, K, K]`` or per sample
        ``[B, C, gy, gx, K, K]`` (size-1 B and C broadcast). Any K (odd or even, rows and
        columns may differ); index ``(K//2, K//2)`` is offset zero. Differentiable.
    boundary : {"zero", "reflect", "replicate", "circular"}
        How the scene continues beyond the image (torch's ``F.pad`` names; ``reflect``
        mirrors about the edge pixel and is applied periodically when K exceeds the image).
    window : {"bilinear", "cosine", "none"}
        ``"bilinear"`` computes the model exactly. ``"cosine"`` (raised-cosine transitions of
        width ``overlap`` × node spacing) and ``"none"`` (nearest node, piecewise-constant
        tiles) interpolate the kernels differently: a cheaper approximation.
    method : {"auto", "fft", "direct"}
        Convolution engine; ``"auto"`` takes the cheaper in the cost model
        (:meth:`SpatiallyVaryingBlur.explain` shows it).
    overlap : float
        Transition width of the ``"cosine"`` window, in (0, 1].
    tiling : {"auto", "interval", "node", "interval/node", "node/interval"}
        How patches are cut (see ``docs/operator.md``): one tiling for both axes, or
        ``"rows/columns"``; ``"auto"`` follows the cost model. Any choice gives the same result
        to rounding.

    Returns
    -------
    Tensor
        The blurred image, same shape, dtype and device as ``x``.

    Raises
    ------
    TypeError
        ``x`` or ``kernels`` is not a floating-point tensor.
    ValueError
        Bad kernel shape, kernel channels or batch not 1 or equal to ``x``'s, non-finite
        kernels, unknown ``boundary``/``window``/``method``, ``overlap`` out of range.

    Notes
    -----
    With ``h_s = Σ_n w_n(s) k_n`` (bilinear node weights), ``y = crop(Σ_n k_n ⊛ (w_n ⊙
    pad(x)))`` exactly: the operator pads by the boundary mode (so that every pixel that can
    reach the image contributes), scatters every padded pixel with its interpolated PSF
    (windows continue constant beyond the outermost nodes) and crops.
    """
    overlap = _check_options(boundary, window, method, overlap, tiling)
    k6 = _as_kernels6(kernels)
    return _apply(x, k6, boundary, window, overlap, method, adjoint=False, tiling=tiling)[0]


def spatially_varying_blur_adjoint(
    y: Tensor,
    kernels: Tensor,
    boundary: str = "zero",
    window: str = "bilinear",
    method: str = "auto",
    *,
    overlap: float = 0.25,
    tiling: str = "auto",
) -> Tensor:
    """Exact transpose of :func:`spatially_varying_blur` (same arguments):
    ``x̂[s] = Σ_t h_s[t − s] y[t]`` for the zero boundary, and in general
    ``padᵀ ∘ scatterᵀ ∘ cropᵀ``: every image pixel collects, with its own PSF, the output
    values it spread into, and values landing on padded pixels are folded back onto the
    image pixels the boundary mode copied them from."""
    overlap = _check_options(boundary, window, method, overlap, tiling)
    k6 = _as_kernels6(kernels)
    return _apply(y, k6, boundary, window, overlap, method, adjoint=True, tiling=tiling)[0]


class SpatiallyVaryingBlur(nn.Module):
    """Spatially varying blur by overlap-add of windowed patches, with its exact adjoint.

    ``y[t] = Σ_s h_s[t − s] · x[s]`` where ``h_s`` is the bilinear interpolation of the node
    kernels at source pixel ``s`` (node ``(i, j)`` at row ``(i + 0.5)·H/gy − 0.5``, column
    ``(j + 0.5)·W/gx − 0.5``, constant beyond the outermost nodes). Every source pixel spreads
    with its own PSF ("scatter", what a lens does); with bilinear windows on the input patches
    the overlap-add ``y = Σ_n k_n ⊛ (w_n ⊙ x)`` is this model **exactly**.

    Parameters
    ----------
    kernels : Tensor
        ``[gy, gx, K, K]``, ``[C, gy, gx, K, K]`` or ``[B, C, gy, gx, K, K]``; registered as the
        buffer ``kernels`` (``.to()`` moves it). Each call casts it to the input's dtype and
        device (cached per dtype/device together with its FFT).
    boundary, window, method, overlap
        As in :func:`spatially_varying_blur`.
    check_finite : bool, keyword-only
        Refuse inputs with NaN/inf (``ValueError``, default); ``False`` skips the check.
    image_size : (H, W), optional, keyword-only
        The image size the kernels' field was built for (:meth:`PSFField.operator` passes it):
        inputs of another size are refused instead of having the grid stretched over them.

    Notes
    -----
    Fast paths (taken automatically, reported by :meth:`explain` and ``last_plan``): all node
    kernels deltas at offset 0 → identity (returns ``x`` itself, no work); kernels equal across
    the grid → one convolution (FFT or direct); equal along one grid axis → that axis drops
    out. The engine (``"fft"`` or ``"direct"``) and tiling come from a cost model. When the
    kernels require grad, only the identity/invariant shortcuts are skipped (their gradient
    w.r.t. individual node kernels would differ).

    Examples
    --------
    >>> k = torch.zeros(2, 2, 3, 3); k[..., 1, 1] = 1.0
    >>> op = SpatiallyVaryingBlur(k, boundary="reflect")
    >>> x = torch.rand(1, 3, 16, 20)
    >>> torch.equal(op(x), x)
    True
    """

    def __init__(
        self,
        kernels: Tensor,
        boundary: str = "zero",
        window: str = "bilinear",
        method: str = "auto",
        *,
        overlap: float = 0.25,
        tiling: str = "auto",
        check_finite: bool = True,
        image_size: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        self.overlap = _check_options(boundary, window, method, overlap, tiling)
        if not isinstance(check_finite, bool):
            raise TypeError(f"check_finite must be a bool, got {type(check_finite).__name__}")
        self.check_finite = check_finite
        self.image_size = None if image_size is None else check_pair("image_size", image_size)
        self.tiling = tiling
        self.boundary = boundary
        self.window = window
        self.method = method
        k6 = _as_kernels6(kernels)
        self._kernel_ndim = kernels.ndim
        self.kernels: Tensor
        self.register_buffer("kernels", kernels)
        self._info = analyse_kernels(k6)
        self._spectra: dict = {}
        # the kernels just analysed: the first call's _cache() does not analyse them again
        self._spectra_key: tuple | None = self._kernel_key()
        self.last_plan: BlurPlan | None = None

    def _k6(self) -> Tensor:
        k = self.kernels
        while k.ndim < 6:
            k = k.unsqueeze(0)
        return k

    def _kernel_key(self) -> tuple:
        """What identifies the kernels' contents for the caches (an in-place change bumps ``_version``)."""
        k = self.kernels
        return (k.data_ptr(), k._version, k.dtype, str(k.device))

    def _cache(self) -> dict:
        key = self._kernel_key()
        if key != self._spectra_key:
            self._spectra = {}
            self._spectra_key = key
            self._info = analyse_kernels(self._k6())
        return self._spectra

    def _check_size(self, t: Tensor) -> None:
        if self.image_size is not None and tuple(t.shape[-2:]) != self.image_size:
            raise ValueError(f"x must have spatial size image_size {self.image_size} (the field these kernels were "
                             f"built for), got {tuple(t.shape[-2:])}")

    @eager_under_compile
    def forward(self, x: Tensor, *, check_finite: bool | None = None) -> Tensor:
        """Blur ``x`` (``(B, C, H, W)``, ``(C, H, W)`` or ``(H, W)``); same shape and dtype.

        ``check_finite`` overrides the operator's setting for this call (the solvers validate
        their data once and skip the per-iteration pass)."""
        if isinstance(x, Tensor):
            self._check_size(x)
        cache = self._cache()
        out, self.last_plan = _apply(x, self._k6(), self.boundary, self.window, self.overlap, self.method,
                                     adjoint=False, info=self._info, spectra=cache, tiling=self.tiling,
                                     check_finite=self.check_finite if check_finite is None else check_finite)
        return out

    @eager_under_compile
    def adjoint(self, y: Tensor, *, check_finite: bool | None = None) -> Tensor:
        """Exact transpose of :meth:`forward` for the same boundary, window and method
        (``check_finite`` as for :meth:`forward`)."""
        if isinstance(y, Tensor):
            self._check_size(y)
        cache = self._cache()
        out, self.last_plan = _apply(y, self._k6(), self.boundary, self.window, self.overlap, self.method,
                                     adjoint=True, info=self._info, spectra=cache, tiling=self.tiling,
                                     check_finite=self.check_finite if check_finite is None else check_finite)
        return out

    def to_deepinv(self) -> Any:
        """This operator as a ``deepinv.physics.LinearPhysics`` (A = forward, A_adjoint = adjoint).

        deepinv's solvers, ``adjointness_test`` and ``compute_norm`` then run on it.

        Raises
        ------
        ImportError
            deepinv is not installed (it is the optional ``bench`` extra).
        """
        try:
            from deepinv.physics import LinearPhysics  # optional dependency: imported only when asked for
        except ImportError as err:
            raise ImportError("to_deepinv() needs deepinv (pip install deepinv, or the 'bench' extra)") from err
        return LinearPhysics(A=self.forward, A_adjoint=self.adjoint)

    # deepinv-style names, kept for callers of earlier versions
    def A(self, x: Tensor) -> Tensor:  # noqa: N802 - deepinv's name
        """Deprecated: ``op(x)``, or ``op.to_deepinv().A(x)`` for deepinv."""
        warnings.warn("SpatiallyVaryingBlur.A is deprecated: call op(x), or use op.to_deepinv() with deepinv",
                      DeprecationWarning, stacklevel=2)
        return self.forward(x)

    def A_adjoint(self, y: Tensor) -> Tensor:  # noqa: N802 - deepinv's name
        """Deprecated: ``op.adjoint(y)``, or ``op.to_deepinv().A_adjoint(y)`` for deepinv."""
        warnings.warn("SpatiallyVaryingBlur.A_adjoint is deprecated: call op.adjoint(y), or use op.to_deepinv()",
                      DeprecationWarning, stacklevel=2)
        return self.adjoint(y)

    def plan(self, shape: tuple[int, ...] | torch.Size, adjoint: bool = False) -> BlurPlan:
        """The :class:`BlurPlan` (path, method, tiling, estimated cost) of the forward (or the
        adjoint) for an input shape."""
        b, c, h, w = shape4(shape)
        k6 = self._k6()
        _check_batch(k6, b, c)
        self._cache()
        return make_plan(k6, (b, c, h, w), self.boundary, self.window, self.overlap, self.method,
                         self._info, spectra_cached=True, tiling=self.tiling, adjoint=adjoint)[0]

    def chosen_method(self, shape: tuple[int, ...] | torch.Size) -> str:
        """``"identity"``, ``"invariant-fft"``, ``"overlap-add-direct"``, ... for an input shape."""
        p = self.plan(shape)
        return p.path if p.path == "identity" else f"{p.path}-{p.method}"

    def explain(self, shape: tuple[int, ...] | torch.Size) -> str:
        """Which path and method run for an input ``shape``, why, and the estimated cost."""
        elem = torch.finfo(self.kernels.dtype).bits // 8
        text = format_plan(self.plan(shape), tuple(self._k6().shape), self.boundary, self.window, elem)
        adj = self.plan(shape, adjoint=True)
        if adj.path != "identity":
            why = ("; the forward's transforms and passes transposed, so it costs what the forward does"
                   if adj.method == "fft" else "")
            text += (f"\n  adjoint (exact transpose): {adj.method}, tiling {adj.tiling!r}, "
                     f"estimated {adj.est_seconds * 1e3:.3g} ms{why}")
        return text

    def extra_repr(self) -> str:
        return (f"kernels={list(self.kernels.shape)}, boundary={self.boundary!r}, window={self.window!r}, "
                f"method={self.method!r}")
