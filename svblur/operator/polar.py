"""The polar blur operator: kernels interpolated over radius and azimuth sectors, with an exact adjoint.

A polar field (:class:`svblur.field.polar.PolarPSFField`) gives one kernel per *term* ``k = (i, j)``:
ring ``i`` at radius ``r_i`` (px from the optical axis) and sector ``j`` of the ring's ``n_i``
equally spaced azimuths ``φ_ij = 2πj/n_i``. Source pixel ``s`` at polar coordinates ``(ρ, φ)``
about the axis has the PSF

    h_s = Σ_k w_k(s) h_k,   w_(i,j)(s) = a_i(ρ) · b_ij(φ),

with ``b_ij`` the periodic hat functions over ring ``i``'s sector azimuths (a ring of one sector
has ``b = 1``) and ``a_i`` the radial weights of the layout's ``radial`` rule, both constant beyond
the outermost rings (as the Cartesian operator's windows, docs/operator.md §1):

- ``"linear"``: the hat functions over the ring radii (two rings, so at most four terms per pixel);
- ``"cubic"``: Keys' cubic convolution (a = −½) over the ring index ``u = i + t``, ``t`` the
  fractional position between rings ``i`` and ``i + 1``: weights ``((−t³ + 2t² − t)/2,
  (3t³ − 5t² + 2)/2, (−3t³ + 4t² + t)/2, (t³ − t²)/2)`` on rings ``i − 1 … i + 2`` (clamped to the
  first/last ring at the ends), which reproduce quadratics in ``u``: the radial interpolation error
  falls as Δ³ instead of Δ² (measured on the real-ray lenses of docs/field.md: 2.5-4× lower image
  error at 4-6 rings). Up to eight terms per pixel; the outer weights are negative (at most
  −0.074), so an interpolated kernel may hold small negative values.

The weights sum to one at every pixel. As for the Cartesian operator
(docs/operator.md §2) the interpolation *is* the window, so the scatter

    y = crop( Σ_k h_k ⊛ (w_k ⊙ pad(x)) ),     Aᵀ y = padᵀ( Σ_k w_k ⊙ (h_k ⋆ cropᵀ y) )

is exact: a finite sum of ordinary convolutions of windowed copies of the input. It is computed
tile by tile over only the terms active in a tile: the padded domain is cut into ``T × T`` tiles,
each (tile, active term) pair's windowed patch is transformed (at a fast size ``F ≥ T + K − 1``, so
circular = linear convolution), multiplied by the term's kernel spectrum, the products are summed
per tile in the Fourier domain, one inverse transform per tile follows, and the tiles are
overlap-added. The adjoint runs the same steps transposed (conjugate spectra, the windows after
the correlation), so ``<Ax, y> = <x, Aᵀy>`` holds to rounding. Every step is a torch op, so autograd
reaches the image and the kernels.

How it is fast (the Cartesian engine's means, ``_overlap_add.fft_forward``, where the polar windows
allow them; docs/operator.md, "The polar operator"):

- the 2-D transforms are split by axes: the real transform along the rows runs only on the rows of
  a pair's window that hold a nonzero weight (:class:`_RowJobs`; a quarter of a tile's rows and all
  ``F − T`` padding rows are never transformed), its half spectra are scattered transposed into the
  pair's zero-padded columns, and the complex transform along the columns, the products, the sums
  and the inverse run along the contiguous last axis; the adjoint's inverse keeps only those rows;
- the pairs are ordered by band (tile row), term-major inside a band, so a term's spectrum
  multiplies its run of pairs as one broadcast operand (no per-pair copy of it), and a band's
  tiles are inverse-transformed and overlap-added as soon as they are complete, while in cache
  (the adjoint makes a band's block spectra when its first pair needs them);
- the pairs run in chunks of :data:`CHUNK_BYTES` (L2-sized), with the heap settled once
  (:func:`~svblur.operator.heap.settle_heap`) so the chunks' buffers are reused, not faulted in.

No optics here: the kernels are whatever the field gives (rotated copies of its ring kernels).
Boundary modes as for :class:`~svblur.operator.SpatiallyVaryingBlur` (docs/operator.md §3); the
padding is read through :func:`svblur.operator._overlap_add.pad_index`, the engine's one rule.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._checks import (
    FINITE_SKIP_HINT,
    check_choice,
    check_finite_pixels,
    check_float_pair,
    check_pair,
    check_positive_int,
    to_bchw,
)
from ._overlap_add import pad_index
from .heap import settle_heap
from .nodes import BOUNDARIES

__all__ = ["PolarBlur", "PolarLayout", "polar_layout", "polar_pixel_terms", "TILE_SIZES", "RADIAL_RULES"]

#: Candidate tile sides; the plan takes the one of least estimated FFT work.
TILE_SIZES: tuple[int, ...] = (16, 24, 32, 48, 64, 96, 128)
#: Cost (in the plan's FFT work units) of a (tile, term) pair beyond its transforms and product: its
#: gathers, scatters and sums. Without it the plan took 32² tiles at 512², K 15, where 64² are 1.2-1.25×
#: faster (one thread: 10 rings linear 10.3 → 8.8 ms, cubic 16.0 → 13.2 ms, 6 rings linear 8.6 → 6.9 ms);
#: at 15 000 it changes no other pick of the benchmark grid but 2048², K 15, 6 rings (64² → 128², 80.7 → 79.2 ms).
PAIR_OVERHEAD = 15_000
#: Interpolation rules over radius (module notes): hats over the ring radii, or Keys' cubic convolution.
RADIAL_RULES: tuple[str, ...] = ("linear", "cubic")
#: Largest spectrum chunk (bytes) of (tile, term) pairs one step of the forward/adjoint transforms
#: (``PolarBlur._chunks``): small enough for the C allocator to reuse instead of mapping fresh pages.
CHUNK_BYTES = 1 << 20


@dataclass(frozen=True)
class PolarLayout:
    """Rings and sectors of a polar field: ``radii [n_r]`` (px, ascending, ≥ 0), ``sectors`` per ring,
    ``radial`` the interpolation over radius (:data:`RADIAL_RULES`), ``offsets[i]`` the index of ring
    ``i``'s first term (terms are ring-major, sector-minor)."""

    radii: tuple[float, ...]
    sectors: tuple[int, ...]
    radial: str = "linear"

    @property
    def offsets(self) -> tuple[int, ...]:
        out, acc = [], 0
        for n in self.sectors:
            out.append(acc)
            acc += n
        return tuple(out)

    @property
    def n_terms(self) -> int:
        return sum(self.sectors)

    def angles(self) -> Tensor:
        """Azimuth ``φ_ij = 2πj/n_i`` (rad, float64) of every term, ``[n_terms]``."""
        return torch.cat([torch.arange(n, dtype=torch.float64) * (2 * math.pi / n) for n in self.sectors])

    def ring_of_term(self) -> Tensor:
        return torch.cat([torch.full((n,), i, dtype=torch.long) for i, n in enumerate(self.sectors)])


def polar_layout(radii: Sequence[float] | Tensor, sectors: Sequence[int] | int, radial: str = "linear"
                 ) -> PolarLayout:
    """Validated :class:`PolarLayout`. ``sectors``: one count for every ring, or one per ring (≥ 1);
    ``radial``: ``"linear"`` or ``"cubic"`` (module notes)."""
    radial = check_choice("radial", radial, RADIAL_RULES)
    r = [float(v) for v in (radii.tolist() if isinstance(radii, Tensor) else radii)]
    if len(r) == 0:
        raise ValueError("radii must hold at least one ring radius (px)")
    if not all(math.isfinite(v) and v >= 0 for v in r):
        raise ValueError(f"radii must be finite and >= 0 px, got {r}")
    if any(b <= a for a, b in zip(r, r[1:], strict=False)):
        raise ValueError(f"radii must be strictly increasing, got {r}")
    if isinstance(sectors, int):
        s = [sectors] * len(r)
    else:
        s = [int(v) for v in sectors]
        if len(s) != len(r):
            raise ValueError(f"sectors must be an int or one count per ring ({len(r)}), got {len(s)} counts")
    if any(v < 1 for v in s):
        raise ValueError(f"sectors must be >= 1 per ring, got {s}")
    return PolarLayout(tuple(r), tuple(s), radial)


def polar_pixel_terms(rows: Tensor, cols: Tensor, axis: tuple[float, float], layout: PolarLayout
                      ) -> tuple[Tensor, Tensor]:
    """The terms of each pixel and their weights ``w = a_i(ρ)·b_ij(φ)`` (module notes).

    ``rows``, ``cols``: pixel coordinates (any equal shape, float64). Returns ``ids [..., S]`` (int64)
    and ``weights [..., S]`` (float64, summing to 1 per pixel), ``S`` = 4 for ``layout.radial ==
    "linear"`` and 8 for ``"cubic"`` (two sector slots per ring slot); slots of a ring with one
    sector, beyond the outermost rings or clamped at the ends repeat a term (the weights add up).
    """
    y = rows.to(torch.float64) - axis[0]
    x = cols.to(torch.float64) - axis[1]
    rho = torch.sqrt(x * x + y * y)
    phi = torch.atan2(y, x).remainder(2 * math.pi)
    radii = torch.tensor(layout.radii, dtype=torch.float64)
    n_r = radii.numel()
    if n_r == 1:
        i0 = torch.zeros_like(rho, dtype=torch.long)
        i1, t = i0, torch.zeros_like(rho)
    else:
        i0 = (torch.searchsorted(radii, rho.contiguous(), right=True) - 1).clamp(0, n_r - 2)
        i1 = i0 + 1
        t = ((rho - radii[i0]) / (radii[i1] - radii[i0])).clamp(0.0, 1.0)  # constant beyond the end rings
    sectors = torch.tensor(layout.sectors, dtype=torch.long)
    offsets = torch.tensor(layout.offsets, dtype=torch.long)
    if layout.radial == "cubic" and n_r > 2:
        t2, t3 = t * t, t * t * t
        ring_weights = [((i0 - 1).clamp(0, n_r - 1), (-t3 + 2 * t2 - t) / 2), (i0, (3 * t3 - 5 * t2 + 2) / 2),
                        (i1, (-3 * t3 + 4 * t2 + t) / 2), ((i1 + 1).clamp(0, n_r - 1), (t3 - t2) / 2)]
    else:  # linear (two rings: the cubic rule's clamped nodes reduce to the hats)
        ring_weights = [(i0, 1.0 - t), (i1, t)]
    ids, weights = [], []
    for ring, a in ring_weights:
        n = sectors[ring]
        s = phi * n.to(torch.float64) / (2 * math.pi)
        j0 = s.floor()
        u = s - j0
        j0 = j0.long().remainder(n)
        j1 = (j0 + 1).remainder(n)
        ids += [offsets[ring] + j0, offsets[ring] + j1]
        weights += [a * (1.0 - u), a * u]
    return torch.stack(ids, -1), torch.stack(weights, -1)


def _good_size(n: int) -> int:
    """Smallest 2^a·3^b·5^c ≥ n (the FFT sizes pocketFFT and cuFFT handle fastest)."""
    best = 1 << max(0, (n - 1).bit_length())
    for a5 in range(0, 8):
        for a3 in range(0, 12):
            v = 5**a5 * 3**a3
            if v >= 2 * n:
                break
            while v < n:
                v *= 2
            best = min(best, v)
    return best


@dataclass
class _TilePlan:
    tile: int
    fft: int
    n_ty: int
    n_tx: int
    pair_tile: Tensor  # [P] tile index of each (tile, term) pair (ordered by tile row, term, tile)
    pair_term: Tensor  # [P] term index
    pair_weight: Tensor  # [P, T, T] float64 window of the term on the tile
    before: int
    after: int
    rows_index: Tensor | None  # padded domain -> image rows (None for zero boundary)
    cols_index: Tensor | None
    est_cost: float

    @property
    def n_pairs(self) -> int:
        return int(self.pair_tile.numel())


def _plan(size: tuple[int, int], K: int, axis: tuple[float, float], layout: PolarLayout, boundary: str,
          tile: int | None) -> _TilePlan:
    H, W = size
    before, after = (0, 0) if boundary == "zero" else (K - 1 - K // 2, K // 2)
    Dh, Dw = H + before + after, W + before + after
    rows = torch.arange(-before, H + after, dtype=torch.float64)
    cols = torch.arange(-before, W + after, dtype=torch.float64)
    rr, cc = torch.meshgrid(rows, cols, indexing="ij")
    ids, wts = polar_pixel_terms(rr, cc, axis, layout)  # [Dh, Dw, 4]
    n_terms = layout.n_terms
    best: _TilePlan | None = None
    candidates = [tile] if tile is not None else [t for t in TILE_SIZES if t <= max(Dh, Dw)] or [max(Dh, Dw)]
    for T in candidates:
        n_ty, n_tx = -(-Dh // T), -(-Dw // T)
        tr = torch.arange(Dh) // T
        tc = torch.arange(Dw) // T
        tile_of = (tr[:, None] * n_tx + tc[None, :]).expand(Dh, Dw)
        nz = wts != 0  # the cubic rule's outer weights are negative
        active = torch.zeros(n_ty * n_tx * n_terms, dtype=torch.bool)
        active[(tile_of[..., None] * n_terms + ids)[nz]] = True
        fft = _good_size(T + K - 1)
        n_pairs = int(active.sum())
        n_tiles = n_ty * n_tx
        cost = (n_pairs + n_tiles) * fft * fft * math.log2(fft * fft) + n_pairs * (fft * fft * 4 + PAIR_OVERHEAD)
        if best is not None and cost >= best.est_cost:
            continue
        pair_flat = active.nonzero().squeeze(1)
        lookup = torch.full((n_ty * n_tx * n_terms,), -1, dtype=torch.long)
        lookup[pair_flat] = torch.arange(pair_flat.numel())
        local = ((torch.arange(Dh) % T)[:, None] * T + (torch.arange(Dw) % T)[None, :]).expand(Dh, Dw)
        pair_idx = lookup[tile_of[..., None] * n_terms + ids]  # [Dh, Dw, 4]
        pw = torch.zeros(n_pairs * T * T, dtype=torch.float64)
        flat = (pair_idx * (T * T) + local[..., None])[nz]
        pw.index_add_(0, flat, wts[nz])
        pair_tile, pair_term = pair_flat // n_terms, pair_flat % n_terms
        # by tile row ("band"), term-major inside a band: the pairs of a term in a band are
        # consecutive, so its spectrum multiplies them all as one broadcast operand (no per-pair copy
        # of the spectrum), and a band's tiles are complete (inverse-transformed and overlap-added
        # while in cache) before the next band's pairs start
        band = pair_tile // n_tx
        order = torch.argsort((band * n_terms + pair_term) * (n_ty * n_tx) + pair_tile)
        best = _TilePlan(
            tile=T, fft=fft, n_ty=n_ty, n_tx=n_tx, pair_tile=pair_tile[order], pair_term=pair_term[order],
            pair_weight=pw.reshape(n_pairs, T, T)[order], before=before, after=after,
            rows_index=None if boundary == "zero" else pad_index(H, before, after, boundary),
            cols_index=None if boundary == "zero" else pad_index(W, before, after, boundary),
            est_cost=cost,
        )
    assert best is not None
    return best


@dataclass
class _RowJobs:
    """The rows of the (tile, term) pairs' windowed patches that hold data, pair-major: the forward's
    real transform along the rows runs on these only (a term's window covers three quarters of a
    tile's rows on average at 1024², 10 rings), not on all ``F`` rows of each zero-padded patch.
    Pair ``q``'s rows are ``start[q] … start[q+1] − 1``; row ``j`` reads row ``src[j]`` of the
    tiles (``tile · T + row[j]``), is weighed by ``weight[j]`` and is row ``row[j]`` of pair ``pair[j]``."""

    start: Tensor  # [P + 1] (CPU)
    src: Tensor  # [R]
    pair: Tensor  # [R]
    row: Tensor  # [R]
    weight: Tensor  # [R, T]


@dataclass(frozen=True)
class _Chunk:
    """A run of pairs of one band (tile row ``band``): its term runs ``(term, start, stop)`` (pair
    offsets in the chunk), and whether it is the band's first / last chunk."""

    pairs: slice
    runs: list[tuple[int, int, int]]
    band: int
    first: bool
    last: bool


def _times_term_spectra(f: Tensor, spec: Tensor, runs: list[tuple[int, int, int]], grad: bool) -> Tensor:
    """Pair spectra ``f [B, C, P, F, F//2+1]`` times their terms' spectra ``spec [b, c, n_terms, F, F//2+1]``,
    one broadcast product per term run ``(term, start, stop)`` (in place unless ``grad``: autograd
    needs ``f`` as it was)."""
    if grad:
        return torch.cat([f[:, :, a:b] * spec[:, :, k : k + 1] for k, a, b in runs], 2)
    for k, a, b in runs:
        f[:, :, a:b].mul_(spec[:, :, k : k + 1])
    return f


class PolarBlur(nn.Module):
    """Spatially varying blur whose kernels are interpolated over rings and azimuth sectors (module notes).

    A :class:`~svblur.operator.LinearOperator`: ``op(x)``, ``op.adjoint(y)`` (exact transpose).

    Parameters
    ----------
    kernels : Tensor ``[n_terms, K, K]``, ``[C, n_terms, K, K]`` or ``[B, C, n_terms, K, K]``
        One kernel per term, ring-major and sector-minor (``layout``); kernel entry
        ``(K//2 + dr, K//2 + dc)`` sends a source pixel to the output pixel ``(dr, dc)`` away.
    layout : PolarLayout
        The rings (radii in px from ``axis``) and their sector counts (:func:`polar_layout`).
    image_size : (H, W)
    axis : (row, col), optional
        Pixel position of the optical axis; default the image centre.
    boundary : {"zero", "reflect", "replicate", "circular"}
    tile : int, optional
        Tile side; default the candidate of :data:`TILE_SIZES` with the least estimated FFT work.
    """

    def __init__(self, kernels: Tensor, layout: PolarLayout, image_size: tuple[int, int] | int, *,
                 axis: tuple[float, float] | None = None, boundary: str = "zero", tile: int | None = None) -> None:
        super().__init__()
        if not isinstance(kernels, Tensor) or not kernels.is_floating_point():
            raise TypeError(f"kernels must be a floating torch.Tensor, got {type(kernels).__name__}")
        if kernels.ndim not in (3, 4, 5):
            raise ValueError(f"kernels must be [n_terms, K, K], [C, n_terms, K, K] or [B, C, n_terms, K, K], "
                             f"got shape {tuple(kernels.shape)}")
        if not isinstance(layout, PolarLayout):
            raise TypeError(f"layout must be a PolarLayout (svblur.operator.polar.polar_layout), got "
                            f"{type(layout).__name__}")
        if kernels.shape[-3] != layout.n_terms:
            raise ValueError(f"kernels hold {kernels.shape[-3]} terms but the layout has {layout.n_terms} "
                             f"(sectors {layout.sectors})")
        if not bool(torch.isfinite(kernels).all()):
            raise ValueError("kernels must be finite (NaN/inf found)")
        self.image_size = check_pair("image_size", image_size)
        self.boundary = check_choice("boundary", boundary, BOUNDARIES)
        H, W = self.image_size
        self.axis = ((H - 1) / 2.0, (W - 1) / 2.0) if axis is None else check_float_pair("axis", axis)
        tile = None if tile is None else check_positive_int("tile", tile)
        self.layout = layout
        self.kernels = kernels
        self.kernel_size = (int(kernels.shape[-2]), int(kernels.shape[-1]))
        K = max(self.kernel_size)
        self._plan = _plan(self.image_size, K, self.axis, layout, self.boundary, tile)
        self._spec_cache: dict[tuple[str, torch.dtype, bool, bool], Tensor] = {}
        self._weight_cache: dict[tuple[str, torch.dtype], Tensor] = {}
        self._jobs_cache: dict[tuple[str, torch.dtype], _RowJobs] = {}
        self._runs_cache: dict[tuple, list[_Chunk]] = {}

    # -- pieces ---------------------------------------------------------------------------------
    def _kernels5(self) -> Tensor:
        k = self.kernels
        return k.reshape((1,) * (5 - k.ndim) + tuple(k.shape))

    def _spectrum(self, dtype: torch.dtype, device: torch.device, conj: bool, transposed: bool = False) -> Tensor:
        """``rfft2`` of the term kernels at the tile FFT size, ``[b, c, n_terms, F, F//2+1]`` (cached unless
        grad); ``transposed``: ``[b, c, n_terms, F//2+1, F]`` (contiguous), the layout of the forward's products."""
        key = (str(device), dtype, conj, transposed)
        k5 = self._kernels5()
        cacheable = not k5.requires_grad
        if cacheable and key in self._spec_cache:
            return self._spec_cache[key]
        Fs = self._plan.fft
        spec = torch.fft.rfft2(k5.to(device=device, dtype=dtype), s=(Fs, Fs))
        if conj:
            spec = spec.conj()
        if transposed:
            spec = spec.transpose(-1, -2).contiguous()
        if cacheable:
            self._spec_cache[key] = spec
        return spec

    def _pair_weight(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        """The plan's float64 windows ``[P, T, T]`` in the image's dtype and device (converted once, cached)."""
        key = (str(device), dtype)
        w = self._weight_cache.get(key)
        if w is None:
            w = self._weight_cache[key] = self._plan.pair_weight.to(device, dtype)
        return w

    def _row_jobs(self, dtype: torch.dtype, device: torch.device) -> _RowJobs:
        """The forward's row transforms (:class:`_RowJobs`) in the image's dtype and device (cached)."""
        key = (str(device), dtype)
        got = self._jobs_cache.get(key)
        if got is None:
            p = self._plan
            T = p.tile
            has_data = p.pair_weight.ne(0).any(-1)  # [P, T]
            q, r = has_data.nonzero(as_tuple=True)  # pair-major
            counts = torch.zeros(p.n_pairs + 1, dtype=torch.long)
            counts[1:] = has_data.sum(-1).cumsum(0)
            got = self._jobs_cache[key] = _RowJobs(
                start=counts, src=(p.pair_tile[q] * T + r).to(device), pair=q.to(device), row=r.to(device),
                weight=p.pair_weight[q, r].to(device, dtype))
        return got

    def _max_chunk_rows(self, images: int, complex_dtype: torch.dtype) -> int:
        """The most row transforms (:class:`_RowJobs`) of one chunk of :meth:`_chunks`."""
        start = self._row_jobs(torch.float64, torch.device("cpu")).start
        return max(int(start[sl.stop] - start[sl.start]) for sl in self._chunks(images, complex_dtype))

    def _chunks(self, images: int, complex_dtype: torch.dtype) -> list[slice]:
        """Runs of (tile, term) pairs whose spectra hold at most :data:`CHUNK_BYTES` for ``images`` images,
        each within one band (tile row) of the plan.

        Why chunks: one pass over all pairs makes temporaries of hundreds of MB (1024², K 31: ~600 MB),
        which the C allocator maps fresh and the kernel zero-fills on every call, and every step of
        the loop (window, transform, product, sum) then streams them through main memory. At
        :data:`CHUNK_BYTES` a chunk's few temporaries stay in the core's L2 cache and are reused from
        the heap."""
        return [c.pairs for c in self._chunk_runs(images, complex_dtype)]

    def _chunk_runs(self, images: int, complex_dtype: torch.dtype) -> list[_Chunk]:
        """:meth:`_chunks` as :class:`_Chunk` (with the term runs and the band's first and last chunk)."""
        key = (images, complex_dtype, CHUNK_BYTES)
        got = self._runs_cache.get(key)
        if got is not None:
            return got
        p = self._plan
        per_pair = images * p.fft * (p.fft // 2 + 1) * torch.empty((), dtype=complex_dtype).element_size()
        step = max(1, CHUNK_BYTES // max(per_pair, 1))
        terms = p.pair_term.tolist()
        bands = (p.pair_tile // p.n_tx).tolist()
        out: list[_Chunk] = []
        start = 0
        while start < p.n_pairs:
            band = bands[start]
            stop = start
            while stop < p.n_pairs and bands[stop] == band:
                stop += 1
            for i in range(start, stop, step):
                j = min(i + step, stop)
                runs, a = [], i
                for q in range(i + 1, j + 1):
                    if q == j or terms[q] != terms[a]:
                        runs.append((terms[a], a - i, q - i))
                        a = q
                out.append(_Chunk(slice(i, j), runs, band, i == start, j == stop))
            start = stop
        self._runs_cache[key] = out
        return out

    def _check(self, t: Tensor, name: str, check_finite: bool) -> tuple[Tensor, Callable[[Tensor], Tensor]]:
        if not isinstance(t, Tensor) or not t.is_floating_point():
            raise TypeError(f"{name} must be a floating torch.Tensor, got {type(t).__name__}")
        tb, restore = to_bchw(t, name)
        if check_finite:  # as the Cartesian operator: one NaN would spread over a kernel's support
            check_finite_pixels(name, tb, FINITE_SKIP_HINT)
        if tuple(tb.shape[-2:]) != self.image_size:
            raise ValueError(f"{name} must have spatial size image_size {self.image_size}, got {tuple(tb.shape[-2:])}")
        b, c = self._kernels5().shape[:2]
        if (b not in (1, tb.shape[0])) or (c not in (1, tb.shape[1])):
            raise ValueError(f"kernels batch (B={b}, C={c}) does not broadcast with {name} (B={tb.shape[0]}, "
                             f"C={tb.shape[1]})")
        return tb, restore

    # -- the operator ---------------------------------------------------------------------------
    def forward(self, x: Tensor, *, check_finite: bool = True) -> Tensor:
        """``y = crop(Σ_k h_k ⊛ (w_k ⊙ pad(x)))``; ``x`` HW, CHW or BCHW, returned in kind.

        NaN/inf in ``x`` is a ``ValueError`` unless ``check_finite=False`` (the solvers check their
        data once and skip the per-iteration pass)."""
        xb, restore = self._check(x, "x", check_finite)
        if xb.device.type == "cpu":
            settle_heap()  # as the Cartesian operator: the chunks' buffers are reused, not faulted in per call
        p = self._plan
        B, C, H, W = xb.shape
        T, Fs = p.tile, p.fft
        dtype = xb.dtype
        if p.rows_index is not None and p.cols_index is not None:
            xd = xb.index_select(2, p.rows_index.to(xb.device)).index_select(3, p.cols_index.to(xb.device))
        else:
            xd = xb
        Dh, Dw = xd.shape[-2:]
        xt = F.pad(xd, (0, p.n_tx * T - Dw, 0, p.n_ty * T - Dh))
        tiles = xt.reshape(B, C, p.n_ty, T, p.n_tx, T).permute(0, 1, 2, 4, 3, 5).reshape(B, C, -1, T, T)
        spec = self._spectrum(dtype, xb.device, conj=False, transposed=True)
        grad = torch.is_grad_enabled() and (xb.requires_grad or spec.requires_grad)
        pair_tile = p.pair_tile.to(xb.device)
        jobs = self._row_jobs(dtype, xb.device)
        tile_rows = tiles.flatten(2, 3)  # [B, C, n_tiles * T, T]
        row_buf = None if grad else xb.new_zeros(B, C, self._max_chunk_rows(B * C, spec.dtype), Fs)
        Hc, Wc = (p.n_ty - 1) * T + Fs, (p.n_tx - 1) * T + Fs
        canvas = xb.new_zeros(B, C, Hc, Wc)
        summed = spec.new_zeros(B, C, p.n_tx, Fs // 2 + 1, Fs)  # one band's tiles
        for ch in self._chunk_runs(B * C, spec.dtype):
            sl = ch.pairs
            tile_ids = pair_tile[sl]
            j0, j1 = int(jobs.start[sl.start]), int(jobs.start[sl.stop])
            rows = tile_rows.index_select(2, jobs.src[j0:j1])
            if row_buf is None:  # (grad)
                fr = torch.fft.rfft(rows * jobs.weight[j0:j1], n=Fs, dim=-1)
            else:  # the windowed rows written into a buffer whose zero padding is zeroed once
                padded = row_buf[:, :, : j1 - j0]
                torch.mul(rows, jobs.weight[j0:j1], out=padded[..., :T])
                fr = torch.fft.rfft(padded, dim=-1)  # [B, C, R, F//2+1]: only the rows with data
            # the half spectra transposed into the pairs' zero-padded columns, so that the columns'
            # complex transform (and all that follows) runs along the contiguous last axis
            z = fr.new_zeros(B, C, sl.stop - sl.start, Fs // 2 + 1, Fs)
            z.transpose(-1, -2)[:, :, jobs.pair[j0:j1] - sl.start, jobs.row[j0:j1]] = fr
            f = _times_term_spectra(torch.fft.fft(z, dim=-1), spec, ch.runs, grad)  # [B, C, P, F//2+1, F]
            summed.index_add_(2, tile_ids - ch.band * p.n_tx, f)
            if ch.last:  # the band's tiles are complete: inverse transforms, overlap-add into the canvas
                blocks = torch.fft.irfft(torch.fft.ifft(summed, dim=-1).transpose(-1, -2), n=Fs, dim=-1)
                strip = F.fold(blocks.reshape(B * C, p.n_tx, Fs * Fs).transpose(1, 2), output_size=(Fs, Wc),
                               kernel_size=Fs, stride=T)
                r0 = ch.band * T
                canvas[:, :, r0 : r0 + Fs] += strip.reshape(B, C, Fs, Wc)
                summed = summed.new_zeros(summed.shape) if grad else summed.zero_()
        o = p.before + self.kernel_size[0] // 2
        oc = p.before + self.kernel_size[1] // 2
        return restore(canvas.reshape(B, C, Hc, Wc)[:, :, o : o + H, oc : oc + W])

    def adjoint(self, y: Tensor, *, check_finite: bool = True) -> Tensor:
        """``Aᵀ y = padᵀ(Σ_k w_k ⊙ (h_k ⋆ cropᵀ y))``, the exact transpose of :meth:`forward`
        (``check_finite`` as there)."""
        yb, restore = self._check(y, "y", check_finite)
        if yb.device.type == "cpu":
            settle_heap()
        p = self._plan
        B, C, H, W = yb.shape
        T, Fs = p.tile, p.fft
        dtype = yb.dtype
        Hc, Wc = (p.n_ty - 1) * T + Fs, (p.n_tx - 1) * T + Fs
        o = p.before + self.kernel_size[0] // 2
        oc = p.before + self.kernel_size[1] // 2
        canvas = F.pad(yb, (oc, Wc - oc - W, o, Hc - o - H))
        spec = self._spectrum(dtype, yb.device, conj=True, transposed=True)
        grad = torch.is_grad_enabled() and (yb.requires_grad or spec.requires_grad)
        pair_tile = p.pair_tile.to(yb.device)
        jobs = self._row_jobs(dtype, yb.device)
        tile_rows = canvas.new_zeros(B, C, p.n_ty * p.n_tx * T, T)
        block_spec = canvas  # (set at each band's first chunk)
        for ch in self._chunk_runs(B * C, spec.dtype):
            sl = ch.pairs
            if ch.first:  # the band's block spectra, in the forward's transposed layout [B, C, n_tx, F//2+1, F]
                r0 = ch.band * T
                strip = canvas[:, :, r0 : r0 + Fs].reshape(B * C, 1, Fs, Wc)
                blocks = F.unfold(strip, kernel_size=Fs, stride=T).transpose(1, 2).reshape(B, C, p.n_tx, Fs, Fs)
                block_spec = torch.fft.fft(torch.fft.rfft(blocks, dim=-1).transpose(-1, -2), dim=-1)
            j0, j1 = int(jobs.start[sl.start]), int(jobs.start[sl.stop])
            f = _times_term_spectra(block_spec.index_select(2, pair_tile[sl] - ch.band * p.n_tx), spec, ch.runs,
                                    grad)
            g = torch.fft.ifft(f, dim=-1)  # [B, C, P, F//2+1, F]: the columns' inverse
            # the rows the windows keep, transposed back: the rows' real inverse runs on these only
            g_rows = g.transpose(-1, -2)[:, :, jobs.pair[j0:j1] - sl.start, jobs.row[j0:j1]]  # [B, C, R, F//2+1]
            corr = torch.fft.irfft(g_rows, n=Fs, dim=-1)[..., :T]
            corr = corr * jobs.weight[j0:j1] if grad else corr.mul_(jobs.weight[j0:j1])
            tile_rows.index_add_(2, jobs.src[j0:j1], corr)
        tiles = tile_rows.unflatten(2, (-1, T))
        xt = tiles.reshape(B, C, p.n_ty, p.n_tx, T, T).permute(0, 1, 2, 4, 3, 5).reshape(B, C, p.n_ty * T,
                                                                                       p.n_tx * T)
        Dh, Dw = H + p.before + p.after, W + p.before + p.after
        xd = xt[:, :, :Dh, :Dw]
        if p.rows_index is not None and p.cols_index is not None:
            xr = xd.new_zeros(B, C, Dh, W).index_add_(3, p.cols_index.to(yb.device), xd)
            xd = xr.new_zeros(B, C, H, W).index_add_(2, p.rows_index.to(yb.device), xr)
        return restore(xd)

    # -- reporting ------------------------------------------------------------------------------
    def explain(self) -> str:
        p = self._plan
        n_tiles = p.n_ty * p.n_tx
        return (f"PolarBlur: {len(self.layout.radii)} rings ({self.layout.radial} over radius), "
                f"{self.layout.n_terms} terms (sectors {list(self.layout.sectors)}), K={self.kernel_size[0]}, "
                f"boundary {self.boundary!r}; tiles "
                f"{p.tile}x{p.tile} ({p.n_ty}x{p.n_tx}), FFT {p.fft}², {p.n_pairs} (tile, term) pairs = "
                f"{p.n_pairs / n_tiles:.2f} forward FFTs per tile, one inverse per tile")

    def extra_repr(self) -> str:
        return (f"rings={len(self.layout.radii)}, terms={self.layout.n_terms}, kernel_size={self.kernel_size}, "
                f"image_size={self.image_size}, boundary={self.boundary!r}, tile={self._plan.tile}")
