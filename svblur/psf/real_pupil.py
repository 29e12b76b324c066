"""Wave-optics PSFs of a prescription: the real exit pupil from exact rays, on a grid of directions.

The pupil function of a real lens is sampled where the diffraction integral is uniform: in the
image-space direction cosines (l, m) of the rays converging on the reference sphere, the Debye
integral (Born & Wolf §8.8.1; Goodman §6.1)

    U(o) ∝ ∬ A(l, m) exp(i k W(l, m)) exp(i k n′ (l o_x + m o_y)) dl dm

is a plain Fourier transform, while on the entrance-pupil grid it is not (off axis the map from
entrance-pupil coordinates to (l, m) is nonlinear: 19 % on the Table 2 singlet at 10°). So:

1. a coarse exact trace (:func:`svblur.lenses.raytrace.trace_rays`, either ray aiming; 8 × 32 rays,
   carried in the same trace as step 2's table: one trace per call) gives the real pupil's extent in
   (l, m) around the real chief ray and a least-squares polynomial (degree 5) of the inverse map
   (l, m) → entrance-pupil point p;
2. the uniform n×n grid of directions ``(l, m) = c + a·u`` (c the extent's centre, a its
   half-width; the centre offset only multiplies U by a phase, so the chief-ray tilt is gone
   before the transform) is mapped back to entrance-pupil points p; the rays there are
   interpolated from one batched trace of a shared ``TRACE_SAMPLES``² grid of the entrance pupil
   for every field point and wavelength (its interpolating cubic spline, refined ``UPSAMPLE`` times
   and read bilinearly; ``VIGNETTED_TRACE_SAMPLES`` cells where rays are lost inside the pupil;
   ``exact=True``: each cell traced at its own p, one field point and wavelength at a time, the
   reference);
3. each sample gets the ray's OPD ``W`` (RAYS' sign; its ray error is ε = (1/n′) ∂W/∂(l, m) with
   (l, m) relative to the chief ray, verified in the tests), corrected to the exact grid
   direction with its own ray error (first order: ``W += n′ ε·δ(l, m)``), the
   amplitude ``√(I_p |∂p/∂(l, m)|)`` (energy conservation; I_p the aiming Jacobian, 0 where the
   ray is vignetted or lost) and a grey edge where the grid cell straddles the entrance-pupil rim;
4. :func:`svblur.psf.diffraction.pupil_kernel` transforms it onto the pixels, wavelength by
   wavelength, about the reference sphere's centre (the real chief ray's sensor point) shifted to
   the kernel centre; the spectrum is integrated in intensity, each wavelength weighted by its
   weight times the light the lens passes at it.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple, overload

import numpy as np
import torch
from torch import Tensor

from .._checks import (
    Number,
    as_float64,
    broadcast_shapes,
    check_choice,
    check_memory,
    check_positive_int,
    check_range,
    finite_float64,
    output_dtype,
    pupil_work_bytes,
    records_graph,
)
from .._constants import AIM_TOLERANCE
from ..lenses.polynomials import monomial_values, monomial_values_numpy  # one home, shared with lenses/raytrace.py
from ..lenses.raytrace import RaySystem, pupil_grid, trace_rays
from ._czt import pupil_coordinates
from .pupil_transform import DiffractionInfo, DiffractionSampling, Pupil, pupil_kernel
from .real_rays import _spectral_system  # one home for wavelength= / spectrum= (RAYS' module)

__all__ = [
    "prescription_diffraction_kernel", "prescription_pupils", "FIT_DEGREE", "MAX_TRACED_PUPIL_SAMPLES", "TRACE_SAMPLES",
    "UPSAMPLE", "VIGNETTED_TRACE_SAMPLES", "table_span",
]

#: Degree of the least-squares polynomial of the inverse direction map (l, m) → p.
FIT_DEGREE = 5
#: Most direction-grid cells across the pupil chosen automatically for a prescription (as for a
#: Lens); at most TRACE_SAMPLES² rays are traced per field point and wavelength whatever n is.
MAX_TRACED_PUPIL_SAMPLES = 1024
#: Real aiming: the fitted stop map without Newton refinement (rays off their stop target by more than
#: this many stop radii are retraced refined by trace_rays); as the real-ray kernels. The traced ray's own
#: direction enters the OPD correction, so the aim error moves a sample, not its wavefront.
# AIM_TOLERANCE: svblur/_constants.py (one home, shared with psf/real_rays.py)

#: Cells across the entrance-pupil grid traced once for all field points and wavelengths; every
#: direction grid (any n) is interpolated from it (96 before issue 23, read by torch's bicubic: the
#: spline on 48 cells is more accurate, and a quarter of the rays).
TRACE_SAMPLES = 48
#: Refinement of the table by its interpolating cubic spline before the bilinear read.
UPSAMPLE = 4
#: The table where rays are lost inside the pupil (vignetting, TIR): the validity mask is read bilinearly
#: from the table, so its edge needs the finer cells (as fine as the 96-cell table before issue 23).
VIGNETTED_TRACE_SAMPLES = 104
#: Bytes of refined (fine) table images alive at once.
_FINE_TABLE_BYTES = 1 << 20
#: Direction-grid samples (field points × wavelengths × n²) of one chunk of :func:`_interpolated_pupil`.
_PUPIL_CHUNK_SAMPLES = 1 << 17


def table_span(m: int) -> float:
    """Half-side of an m-cell table's square (the unit pupil's radius is 1): 2.5 cells of smooth
    extension beyond the rim, so that the spline's stencil (2 cells) never leaves the table."""
    return m / (m - 5.0)


_BASES: dict[tuple, Any] = {}


def _grid_basis(gx: Tensor, gy: Tensor, degree: int) -> Tensor:
    """The monomials (the order of :func:`svblur.lenses.polynomials.monomials`) of a fixed grid (the ray
    table's), built once: it does not depend on the lens."""
    key = (degree, gx.numel(), *gx.reshape(-1)[:2].tolist(), *gy.reshape(-1)[-2:].tolist())
    if key not in _BASES:
        _BASES[key] = monomial_values(gx, gy, degree)
    return _BASES[key]


def _poly_tables(n: int, degree: int, dtype: torch.dtype) -> tuple[Tensor, ...]:
    """The n-grid's cell centres u, the power table ``P[k, a] = u_k^a`` and its derivative ``D`` ``[n,
    d+1]``, the (i, j) exponents of the monomials' order, the one-hot map ``S`` ``[T, (d+1)²]`` of the
    monomials onto the coefficient matrix ``C[i, j]`` (``coef @ S`` is C flattened: each entry a coefficient
    times 1) and u in float64 (u of ``dtype``, converted), built once per (n, degree, dtype)."""
    key = ("poly", n, degree, dtype)
    if key not in _BASES:
        u = pupil_coordinates(n, dtype=dtype)
        powers = torch.arange(degree + 1, dtype=dtype)
        P = u[:, None] ** powers  # [n, d+1]
        D = torch.where(powers > 0, powers * u[:, None] ** (powers - 1).clamp_min(0), torch.zeros_like(P))
        ij = [(total - j, j) for total in range(degree + 1) for j in range(total + 1)]
        ii, jj = torch.tensor([a for a, _ in ij]), torch.tensor([b for _, b in ij])
        sel = torch.zeros(len(ij), (degree + 1) ** 2, dtype=dtype)
        sel[torch.arange(len(ij)), ii * (degree + 1) + jj] = 1.0
        _BASES[key] = (u, P, D, ii, jj, sel, u.to(torch.float64))
    return _BASES[key]


def _separable_poly(coef: Tensor, n: int, degree: int) -> tuple[Tensor, Tensor, Tensor]:
    """Σ_t coef_t u_x^i u_y^j (the order of :func:`svblur.lenses.polynomials.monomials`) and its x and y
    derivatives on the n-grid ``u_x = u[col], u_y = u[row]`` (u = :func:`pupil_coordinates` in ``coef``'s
    dtype): ``P Cᵀ Pᵀ`` with
    ``P[k, a] = u_k^a`` and ``C[i, j] = coef_t``, so the n × n grid costs three small matrix products per
    batch instead of n²·T monomials (the tables cached, :func:`_poly_tables`; C from the coefficients by
    one product with the selection table). Three contiguous results: one product ``(P Cᵀ)[Pᵀ | Dᵀ]``
    for the value and the x derivative measured slower downstream (its halves are strided).

    ``coef`` ``[..., T]``; returns three ``[..., n, n]`` (rows y, columns x)."""
    _, P, D, _, _, sel, _ = _poly_tables(n, degree, coef.dtype)
    d1 = degree + 1
    Ct = (coef @ sel).reshape(coef.shape[:-1] + (d1, d1)).transpose(-1, -2)  # [..., j, i]
    PC = P @ Ct
    val = PC @ P.T  # [r, c] = Σ C[i, j] P[r, j] P[c, i]
    dx = PC @ D.T
    dy = (D @ Ct) @ P.T
    return val, dx, dy


def _extension_operator(known: Tensor, gx: Tensor, gy: Tensor, degree: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """For one mask ``known`` ``[m²]``: the fitted cells (every other row and column), the cells to fill
    and the two factors ``[#fitted, T]``, ``[T, #unknown]`` of the linear map from the fitted cells' values
    to the least-squares polynomial's values at the cells to fill (:func:`_extend_smooth`: the coefficients,
    then the monomials there), built once per mask (issue 23:
    the pupils of a lens without vignetting all share the disk's mask, call after call)."""
    known_np = known.cpu().numpy()
    key = ("extend", degree, gx.numel(), known_np.tobytes())
    if key not in _BASES:
        m = math.isqrt(gx.numel())
        sub = np.zeros((m, m), dtype=bool)
        sub[::2, ::2] = True
        idx_sub = np.flatnonzero(sub)
        idx_unknown = np.flatnonzero(~known_np)
        # the monomials of the fitted and the unknown cells alone, on numpy: the products of
        # monomial_values (power tables, then one product per term), so the same values, without the
        # m² × T table and the dozen torch kernels a fresh process runs for the first time (issue 21)
        rows = np.concatenate((idx_sub, idx_unknown))
        u, v = gx.reshape(-1).numpy()[rows], gy.reshape(-1).numpy()[rows]
        basis = torch.from_numpy(monomial_values_numpy(u, v, degree))
        b_sub, b_unknown = basis[:idx_sub.size], basis[idx_sub.size:]
        w = torch.from_numpy(known_np[idx_sub].astype(np.float64))
        gram = (b_sub.T * w) @ b_sub
        gram = gram + 1e-9 * torch.eye(basis.shape[-1], dtype=torch.float64) * gram.diagonal().mean().clamp_min(1e-300)
        # fit = basis[unknown] · G⁻¹ (b_sub · w)ᵀ · values[sub], kept as its two factors (T = 45 terms: far
        # fewer products than the #unknown × #fitted map itself)
        # the ridged Gram matrix is symmetric positive definite: Cholesky (the kernels that the map's fit
        # runs anyway, so a fresh process starts no LU solver for this)
        chol, info = torch.linalg.cholesky_ex(gram)
        rhs = (b_sub * w[:, None]).T
        fit = torch.cholesky_solve(rhs, chol) if not bool(info.any()) else torch.linalg.solve(gram, rhs)  # [T, #fitted]
        if len(_BASES) >= 256:
            _BASES.pop(next(k for k in _BASES if k[0] == "extend"), None)
        _BASES[key] = (torch.from_numpy(idx_sub), torch.from_numpy(idx_unknown), fit.T.contiguous(),
                       b_unknown.T.contiguous())
    return _BASES[key]


def _extend_smooth(values: Tensor, known: Tensor, gx: Tensor, gy: Tensor, degree: int = 8) -> Tensor:
    """``values`` ``[..., C, m²]`` where ``known`` ``[..., m²]``, else a degree-8 least-squares polynomial in
    (gx, gy) fitted on the known cells of every other row and column (a quarter of them: the fit has 45
    terms), so that an interpolation stencil that reaches past the known cells sees smooth values."""
    flat = known.reshape(-1, known.shape[-1])
    # the pupils of a batch usually share their mask (no vignetting): one fit operator for all of them
    # (cached per mask), one matrix product instead of a Gram matrix and a solve per field point and λ
    if bool((flat == flat[:1]).all()):
        idx_sub, idx_unknown, fit_t, basis_t = _extension_operator(flat[0], gx, gy, degree)
        out = values.clone()
        out[..., idx_unknown] = (values[..., idx_sub] @ fit_t) @ basis_t  # [..., C, #unknown]
        return out
    basis = _grid_basis(gx, gy, degree)  # [m², T]
    m = math.isqrt(gx.numel())
    sub = torch.zeros(m, m, dtype=torch.bool)
    sub[::2, ::2] = True
    sub = sub.reshape(-1)
    b_sub = basis[sub]
    w = known[..., sub].to(torch.float64)  # [..., r]
    gram = (b_sub.T * w[..., None, :]) @ b_sub  # [..., T, T]
    gram = gram + 1e-9 * torch.eye(basis.shape[-1], dtype=torch.float64) * gram.diagonal(
        dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)[..., None, None]
    rhs = (values[..., sub] * w[..., None, :]) @ b_sub  # [..., C, T]
    coef = torch.linalg.solve(gram, rhs.transpose(-1, -2))  # [..., T, C]
    fit = (basis @ coef).transpose(-1, -2)  # [..., C, m²]
    return torch.where(known[..., None, :], values, fit)


def _bspline_prefilter(m: int) -> np.ndarray:
    """``[m, m]`` inverse of the cubic B-spline interpolation condition f_i = (c_{i−1} + 4c_i + c_{i+1})/6
    (end rows f = c: the linear extension c_{−1} = 2c_0 − c_1), float64."""
    a = np.diag(np.full(m, 4.0 / 6.0))
    off = np.full(m - 1, 1.0 / 6.0)
    a += np.diag(off, 1) + np.diag(off, -1)
    a[0, :2] = (1.0, 0.0)
    a[-1, -2:] = (0.0, 1.0)
    return np.linalg.inv(a)


def _spline_upsampler(m: int, factor: int, dtype: torch.dtype) -> Tensor:
    """``[factor·m, m]``: the cubic interpolating spline of m cell values (B-spline coefficients by
    :func:`_bspline_prefilter`, extended linearly by two past each end) evaluated at the centres of a
    grid ``factor`` times finer over the same cells, built once per size.

    Built on numpy (float64; issue 21 item 3: a first diffraction field paid ~1.5 ms of torch's first
    calls for this constant, a LAPACK inverse among them): the float32 table the kernels read is the
    one torch's construction gave to the bit (tested over the sizes in use), float64 to ~1e-16."""
    key = ("upsample", m, factor, dtype)
    if key not in _BASES:
        xf = (np.arange(m * factor, dtype=np.float64) + 0.5) / factor - 0.5  # coarse index coordinates
        i0 = np.floor(xf)
        t = xf - i0
        s = 1.0 - t
        t2, t3 = t * t, t * t * t  # (torch's t ** 2, t ** 3: the same products)
        w = np.stack((s * s * s / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6, t3 / 6),
                     -1)  # of coefficients i0-1 .. i0+2
        ev = np.zeros((m * factor, m + 4))  # coefficients -2 .. m+1 (four distinct columns per row)
        ev[np.arange(m * factor)[:, None], i0.astype(np.int64)[:, None] + np.arange(4) + 1] = w
        ext = np.zeros((m + 4, m))  # the linear extension: c_{-k} = (k+1)c_0 − k c_1
        ext[2:-2] = np.eye(m)
        for k, row in ((1, 1), (2, 0)):
            ext[row, 0], ext[row, 1] = k + 1.0, -float(k)
            ext[-1 - row, -1], ext[-1 - row, -2] = k + 1.0, -float(k)
        _BASES[key] = torch.from_numpy(ev @ ext @ _bspline_prefilter(m)).to(dtype)
    return _BASES[key]


def _refined(images: Tensor) -> Tensor:
    """``images`` ``[N, C, m, m]`` refined UPSAMPLE times by their interpolating cubic spline, float32
    ``[N, C, f, f]`` contiguous (f = UPSAMPLE·m): ``U X Uᵀ`` per image, the columns as one large matrix
    product for all images, then the rows as one batched product."""
    nb, nc, m, _ = images.shape
    up = _spline_upsampler(m, UPSAMPLE, torch.float32)
    f = up.shape[0]
    cols = (images.to(torch.float32).reshape(-1, m) @ up.T).reshape(nb * nc, m, f)  # [N·C, m(y), f(x)]
    return torch.matmul(up, cols).reshape(nb, nc, f, f)


def _single_wavelength(system: RaySystem, w: int) -> RaySystem:
    fields = system._asdict()  # (the field "index" shadows tuple.index for attribute access)
    fields.update(index=fields["index"][..., w:w + 1, :], wavelengths=system.wavelengths[w:w + 1],
                  wavelength_weights=torch.ones(1, dtype=torch.float64))
    return RaySystem(**fields)


#: The coarse trace of step 1: Gauss–Legendre rings × equally spaced angles of the unit pupil.
COARSE_RADIAL, COARSE_ANGULAR = 8, 32
#: Pupil weight of a table ray in the one trace that also carries the coarse rays: a power of two so
#: small that the table adds nothing to the coarse rays' sums (their lost fraction is the coarse
#: quadrature's, bit for bit), while the table's relative Jacobians (weight / mean weight) are unchanged.
_TABLE_RAY_WEIGHT = 2.0 ** -600
_GEOMETRY: dict[tuple, tuple[Tensor, ...]] = {}
_INF = torch.tensor(math.inf, dtype=torch.float64)
#: The mirrored half's signs of the six table values (OPD, l, m, ε_x, ε_y, Jacobian): u_x → −u_x.
_MIRROR_SIGN = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, 1.0], dtype=torch.float64)


def _coarse_pattern() -> tuple[Tensor, Tensor, Tensor]:
    """The coarse trace's pupil points and weights (``trace_rays``' default grid at 8 × 32), built once."""
    key = ("coarse",)
    if key not in _GEOMETRY:
        _GEOMETRY[key] = pupil_grid(COARSE_RADIAL, COARSE_ANGULAR)
    return _GEOMETRY[key]  # type: ignore[return-value]


def _table_cells(m: int, half: bool) -> tuple[Tensor, ...]:
    """The m×m table's cell centres (span :func:`table_span`), the unit disk's cells among them, the traced
    ones (the u_x > 0 half when ``half``) and their pupil points, built once per (m, half)."""
    key = ("table", m, half)
    if key not in _GEOMETRY:
        c = pupil_coordinates(m) * table_span(m)
        cgx, cgy = c[None, :].expand(m, m), c[:, None].expand(m, m)
        disk = (cgx * cgx + cgy * cgy) < 1.0
        cols = slice(m // 2, m) if half else slice(0, m)
        sel = disk[:, cols]
        _GEOMETRY[key] = (cgx, cgy, disk, sel, cgx[:, cols][sel], cgy[:, cols][sel],
                          torch.nonzero(sel.reshape(-1)).reshape(-1), (~disk).reshape(-1))
    return _GEOMETRY[key]


def _traced_pupil(m: int | None, half: bool) -> tuple[Tensor, Tensor, Tensor]:
    """The pupil ``(px, py, weight)`` handed to ``trace_rays``, built once per (m, half): the coarse pattern
    followed by the m-cell table's traced cells (weight ``_TABLE_RAY_WEIGHT``; m None: the coarse rays
    alone). The same tensors call after call, so that ``trace_rays`` validates them and builds their aiming
    monomials once (its pupil cache is by identity; issue 23: a single kernel rebuilt them every call)."""
    key = ("traced", m, half)
    if key not in _GEOMETRY:
        cpx, cpy, cpw = _coarse_pattern()
        if m is None:
            _GEOMETRY[key] = (cpx, cpy, cpw)
        else:
            qx, qy = _table_cells(m, half)[4:6]
            _GEOMETRY[key] = (torch.cat((cpx, qx)), torch.cat((cpy, qy)),
                              torch.cat((cpw, torch.full_like(qx, _TABLE_RAY_WEIGHT))))
    return _GEOMETRY[key]  # type: ignore[return-value]


def _fine_pupil(m: int, half: bool) -> tuple[Tensor, Tensor, Tensor]:
    """The m-cell table's traced cells alone with equal weights (what ``trace_rays`` gives a pair of
    coordinates), built once per (m, half) for the same reason as :func:`_traced_pupil`."""
    key = ("fine", m, half)
    if key not in _GEOMETRY:
        qx, qy = _table_cells(m, half)[4:6]
        _GEOMETRY[key] = (qx, qy, torch.full_like(qx, 1.0 / qx.numel()))
    return _GEOMETRY[key]  # type: ignore[return-value]


#: Most field points turned on Python floats (:func:`_turn`) rather than by tensor operations.
_TURN_FLOATS_MAX = 64


def _turn(flat_x: Tensor, flat_y: Tensor, turn: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, bool]:
    """The traced field points and the turn back ``cos, sin`` ``[B]``: R(θ)·(0, r) = (x, y) when ``turn``
    (the field point onto the +y axis), else the field points themselves and the identity; and whether
    the turn is the identity for every point (all on the +y axis).

    A few points are turned on Python floats: the same float64 operations (r = √(x² + y²), y/r, −x/r),
    so the same values as the tensor expressions, without a dozen scalar tensor operations."""
    if not turn:
        return flat_x, flat_y, torch.ones_like(flat_x), torch.zeros_like(flat_x), True
    if flat_x.numel() <= _TURN_FLOATS_MAX:
        xs, ys = flat_x.tolist(), flat_y.tolist()
        rs = [math.sqrt(x * x + y * y) for x, y in zip(xs, ys, strict=True)]
        cl = [y / max(r, 1e-300) if r > 0 else 1.0 for y, r in zip(ys, rs, strict=True)]
        sl = [-x / max(r, 1e-300) if r > 0 else 0.0 for x, r in zip(xs, rs, strict=True)]
        t = torch.tensor([rs, cl, sl], dtype=torch.float64, device=flat_x.device)
        identity = all(c == 1.0 for c in cl) and all(v == 0.0 for v in sl)
        return torch.zeros_like(t[0]), t[0], t[1], t[2], identity
    r = torch.sqrt(flat_x * flat_x + flat_y * flat_y)
    cos = torch.where(r > 0, flat_y / r.clamp_min(1e-300), torch.ones_like(r))
    sin = torch.where(r > 0, -flat_x / r.clamp_min(1e-300), torch.zeros_like(r))
    return torch.zeros_like(r), r, cos, sin, bool((sin == 0).all() & (cos == 1).all())


class _Coarse(NamedTuple):
    """The coarse trace (step 1) in the field point's own frame: per ray ``[*batch, W, R]`` (pupil
    points ``[*batch, 1, R]``; directions stacked ``[*batch, W, 2, R]``), per field point ``[*batch]``
    and per wavelength ``[*batch, W]``. The per-ray and per-wavelength fields are tensors (:func:`_coarse_back`)
    or numpy arrays (:func:`_coarse_back_numpy`; :func:`_coarse_tensors` converts); the paraxial point is a
    tensor either way."""

    x: Any  # Tensor | np.ndarray, as the four below and image_index, lost
    y: Any
    valid: Any
    dlm: Any  # (pupil_l − chief_l, pupil_m − chief_m) stacked on dim −2
    pupil: Any  # the pupil points (x, y) stacked on the last dim: [*batch, 1, R, 2]
    paraxial_x: Tensor
    paraxial_y: Tensor
    image_index: Any
    lost: Any


class _Table(NamedTuple):
    """The ray table of :func:`_table_images`."""

    images: Tensor  # [B·W, 7, m, m]: OPD, l, m, ε_x, ε_y (turned frame), relative Jacobian, validity
    cos: Tensor  # [B] the turn back
    sin: Tensor
    ix: Tensor  # [*batch, W] the chief ray's sensor point in the field point's frame
    iy: Tensor
    image_index: Tensor  # [*batch, W]
    identity: bool  # the turn is the identity for every field point
    all_valid: bool  # every cell of the table is valid (no ray lost inside the pupil)


def _rays(tr: Any, part: slice) -> Any:
    """The per-ray fields of a RayTrace restricted to the rays ``part`` (the rest as they are)."""
    per_ray = ("x", "y", "valid", "weight", "opd", "pupil_l", "pupil_m")
    return tr._replace(**{f: getattr(tr, f)[..., part] for f in per_ray},
                       pupil_x=tr.pupil_x[part], pupil_y=tr.pupil_y[part])


def _coarse_back(tr: Any, cos: Tensor, sin: Tensor, batch: torch.Size, identity: bool) -> _Coarse:
    """The coarse rays of a trace at the turned field points, turned back by R = (cos, sin) ``[B]``: spots,
    directions and pupil points rotate with the field point (the lens is rotationally symmetric).
    ``identity``: every field point is on the +y axis (the turn is the identity)."""
    nb = cos.numel()
    sh = batch + tr.x.shape[-2:]
    per_w = batch + tr.x.shape[-2:-1]
    # both directions relative to the chief ray in one pass: [B, W, 2, R]
    dlm = torch.stack((tr.pupil_l, tr.pupil_m), -2) - torch.stack((tr.chief_l, tr.chief_m), -1)[..., None]
    if identity:
        return _Coarse(tr.x.reshape(sh), tr.y.reshape(sh), tr.valid.reshape(sh), dlm.reshape(batch + dlm.shape[-3:]),
                       _pattern_points().expand(batch + (1, tr.pupil_x.numel(), 2)),
                       tr.paraxial_x.reshape(batch), tr.paraxial_y.reshape(batch),
                       tr.image_index.reshape(per_w), tr.lost.reshape(per_w))
    px, py = tr.pupil_x, tr.pupil_y  # [R]
    pb = batch + (1, px.numel())
    c3, s3 = cos.reshape(nb, 1, 1), sin.reshape(nb, 1, 1)

    def back(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        a3, b3 = a.reshape((nb,) + a.shape[-2:]), b.reshape((nb,) + b.shape[-2:])
        return (c3 * a3 - s3 * b3).reshape(sh), (s3 * a3 + c3 * b3).reshape(sh)

    x, y = back(tr.x, tr.y)
    dl, dm = back(*dlm.unbind(-2))
    pxb = (c3 * px - s3 * py).reshape(pb)
    pyb = (s3 * px + c3 * py).reshape(pb)
    qx, qy = tr.paraxial_x.reshape(-1).expand(nb), tr.paraxial_y.reshape(-1).expand(nb)
    parx = (cos * qx - sin * qy).reshape(batch)
    pary = (sin * qx + cos * qy).reshape(batch)
    return _Coarse(x, y, tr.valid.reshape(sh), torch.stack((dl, dm), -2), torch.stack((pxb, pyb), -1), parx, pary,
                   tr.image_index.reshape(per_w), tr.lost.reshape(per_w))


def _pattern_points() -> Tensor:
    """The coarse pattern's points stacked ``[R, 2]`` (the least squares' right-hand side), built once."""
    key = ("coarse points",)
    if key not in _GEOMETRY:
        cpx, cpy, _ = _coarse_pattern()
        _GEOMETRY[key] = (torch.stack((cpx, cpy), -1),)
    return _GEOMETRY[key][0]


def _coarse_back_numpy(tr: Any, part: slice, cos: Tensor, sin: Tensor, batch: torch.Size, identity: bool) -> _Coarse:
    """:func:`_coarse_back` of the rays ``part`` of a no-grad CPU float64 trace on numpy arrays (issue 23: the
    fit reads them as numpy arrays; two dozen tensor operations fewer per call): the per-ray and
    per-wavelength fields as numpy arrays, the paraxial point ``[*batch]`` as tensors, the same arithmetic
    (elementwise products and sums: the same values bit for bit). :func:`_coarse_tensors` gives the tensor
    version."""
    def rays(t: Tensor) -> np.ndarray:
        return t.numpy()[..., part]

    x, y, valid = rays(tr.x), rays(tr.y), rays(tr.valid)
    sh = batch + x.shape[-2:]
    per_w = batch + x.shape[-2:-1]
    dlm = np.stack((rays(tr.pupil_l), rays(tr.pupil_m)), -2) - np.stack(
        (tr.chief_l.numpy(), tr.chief_m.numpy()), -1)[..., None]  # [B, W, 2, R]
    n_img, lost = tr.image_index.numpy().reshape(per_w), tr.lost.numpy().reshape(per_w)
    if identity:
        pts = _pattern_points().numpy()
        return _Coarse(x.reshape(sh), y.reshape(sh), valid.reshape(sh), dlm.reshape(batch + dlm.shape[-3:]),
                       np.broadcast_to(pts, batch + (1,) + pts.shape), tr.paraxial_x.reshape(batch),
                       tr.paraxial_y.reshape(batch), n_img, lost)
    nb = cos.numel()
    c1, s1 = cos.numpy(), sin.numpy()
    c3, s3 = c1.reshape(nb, 1, 1), s1.reshape(nb, 1, 1)

    def back(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a3, b3 = a.reshape((nb,) + a.shape[-2:]), b.reshape((nb,) + b.shape[-2:])
        return (c3 * a3 - s3 * b3).reshape(sh), (s3 * a3 + c3 * b3).reshape(sh)

    xb, yb = back(x, y)
    dl, dm = back(dlm[..., 0, :], dlm[..., 1, :])
    px, py = tr.pupil_x.numpy()[part], tr.pupil_y.numpy()[part]  # [R]
    pb = batch + (1, px.size)
    pxb = (c3 * px - s3 * py).reshape(pb)
    pyb = (s3 * px + c3 * py).reshape(pb)
    qx = np.broadcast_to(tr.paraxial_x.numpy().reshape(-1), (nb,))
    qy = np.broadcast_to(tr.paraxial_y.numpy().reshape(-1), (nb,))
    parx = torch.from_numpy((c1 * qx - s1 * qy).reshape(batch))
    pary = torch.from_numpy((s1 * qx + c1 * qy).reshape(batch))
    return _Coarse(xb, yb, valid.reshape(sh), np.stack((dl, dm), -2), np.stack((pxb, pyb), -1), parx, pary, n_img,
                   lost)


def _coarse_tensors(coarse: _Coarse) -> _Coarse:
    """The coarse rays as tensors (those of :func:`_coarse_back_numpy` shared, not copied; a read-only
    or strided view copied, so torch gets a writable array and warns nothing)."""
    return coarse._replace(**{f: torch.from_numpy(np.require(getattr(coarse, f), requirements=("C", "W")))
                              for f in ("x", "y", "valid", "dlm", "pupil", "image_index", "lost")
                              if isinstance(getattr(coarse, f), np.ndarray)})


def _traces(system: RaySystem, flat_x: Tensor, flat_y: Tensor, plane: str, ray_aiming: str, batch: torch.Size,
            table: bool) -> tuple[_Coarse, _Table | None]:
    """The coarse rays (step 1) and, with ``table``, the ray table (step 2, :func:`_table_images`) from
    one batched trace for every field point and wavelength (issue 23: one trace per call, not two).

    The lens is rotationally symmetric, so each field point is traced turned onto the +y axis (unless
    the field point carries a gradient): the table's half-grid and the coarse pattern in one pupil, the
    table rays weighted ``_TABLE_RAY_WEIGHT`` so that the coarse rays' lost fraction is theirs alone. The
    table is the coarse one (``TRACE_SAMPLES``) when no ray is lost, else the fine one
    (``VIGNETTED_TRACE_SAMPLES``, traced again on its own)."""
    turn = not (flat_x.requires_grad or flat_y.requires_grad)  # both table sizes are even
    tx, ty, cos, sin, identity = _turn(flat_x, flat_y, turn)
    nc = _coarse_pattern()[0].numel()
    pupil = _traced_pupil(TRACE_SAMPLES if table else None, turn)
    tr = trace_rays(system, tx, ty, plane=plane, ray_aiming=ray_aiming, pupil=pupil,
                    aim_tolerance=AIM_TOLERANCE)  # [B, W, R]
    part = slice(0, nc) if table else slice(None)
    if _numpy_rays(tr):  # the fit reads the coarse rays on numpy (see _fit_numpy): no tensors in between
        coarse = _coarse_back_numpy(tr, part, cos, sin, batch, identity)
    else:
        coarse = _coarse_back(_rays(tr, part) if table else tr, cos, sin, batch, identity)
    if not table or not bool(coarse.valid.any(-1).all()):  # (the caller refuses a point that no ray reaches)
        return coarse, None
    images = None
    if bool(coarse.valid.all()):
        images = _table(tr, slice(nc, None), TRACE_SAMPLES, turn, cos, sin, batch, identity)
    if images is None or not images.all_valid:  # rays lost inside the pupil: the fine table
        tr = trace_rays(system, tx, ty, plane=plane, ray_aiming=ray_aiming,
                        pupil=_fine_pupil(VIGNETTED_TRACE_SAMPLES, turn),
                        aim_tolerance=AIM_TOLERANCE)
        images = _table(tr, slice(None), VIGNETTED_TRACE_SAMPLES, turn, cos, sin, batch, identity)
    return coarse, images


_TABLE_FIELDS = ("valid", "weight", "opd", "pupil_l", "pupil_m", "x", "y", "chief_l", "chief_m", "chief_x", "chief_y",
                 "image_index", "lost", "paraxial_x", "paraxial_y", "pupil_x", "pupil_y")


def _numpy_rays(tr: Any) -> bool:
    """Whether the numpy stages take a trace's rays: CPU float64 fields (validity aside) and no gradient."""
    ts = [getattr(tr, f) for f in _TABLE_FIELDS]
    return all(t.device.type == "cpu" and not t.requires_grad for t in ts) and all(
        t.dtype == torch.float64 for t in ts[1:])


def _table(tr: Any, part: slice, m: int, turn: bool, cos: Tensor, sin: Tensor, batch: torch.Size,
           identity: bool) -> _Table:
    """:func:`_table_images` of the rays ``part`` of a trace: on numpy (:func:`_table_images_numpy`) for CPU
    float64 rays that carry no gradient, else on torch."""
    if _numpy_rays(tr):
        return _table_images_numpy(tr, part, m, turn, cos, sin, batch, identity)
    return _table_images(_rays(tr, part), m, turn, cos, sin, batch, identity)


def _table_images_numpy(tr: Any, part: slice, m: int, turn: bool, cos: Tensor, sin: Tensor, batch: torch.Size,
                        identity: bool) -> _Table:
    """:func:`_table_images` of the rays ``part`` on numpy arrays, the same arithmetic step for step (issue
    23: five dozen torch operations on a single kernel's few thousand values cost more than their work)."""
    cgx, cgy, _, sel, _, _, idx, outside = _table_cells(m, turn)
    nb, nw = cos.numel(), tr.x.shape[-2]

    def rays(t: Tensor) -> np.ndarray:
        return t.numpy()[..., part]

    ok, weight = rays(tr.valid), rays(tr.weight)
    mean = np.where(ok, weight, 0.0).sum(-1, keepdims=True) / np.maximum(ok.sum(-1, keepdims=True), 1)
    rel = np.stack((rays(tr.pupil_l), rays(tr.pupil_m), rays(tr.x), rays(tr.y)), -2) - np.stack(
        (tr.chief_l.numpy(), tr.chief_m.numpy(), tr.chief_x.numpy(), tr.chief_y.numpy()), -1)[..., None]
    per_ray = np.concatenate((rays(tr.opd)[..., None, :], rel, (weight / np.maximum(mean, 1e-300))[..., None, :]),
                             -2)  # [B, W, 6, R]
    nv = per_ray.shape[-2]
    width = sel.shape[-1]
    idx_np = idx.numpy()
    cells = np.zeros((nb, nw, m * width), dtype=bool)
    cells[..., idx_np] = ok.reshape(nb, nw, -1)
    # the images are written into their rows of the one output array (the same values as the zero-filled
    # half, its mirror concatenated, the extension's copy and the validity row concatenated: a first
    # build faults in each of those arrays' pages, issue 21 item 3)
    stack = np.zeros((nb, nw, nv + 1, m, m), dtype=np.float64)
    # the traced cells (the right half when turned): row and column of each flat half-grid index
    stack[..., :nv, idx_np // width, idx_np % width + (m - width)] = np.where(ok[..., None, :], per_ray, 0.0).reshape(
        nb, nw, nv, -1)
    if turn:  # the mirror half (see _table_images)
        np.multiply(stack[..., :nv, :, m - width:][..., ::-1], _MIRROR_SIGN.numpy()[:, None, None],
                    out=stack[..., :nv, :, :width])
        half_cells = cells.reshape(nb, nw, m, width)
        cells = np.concatenate((half_cells[..., ::-1], half_cells), -1).reshape(nb, nw, m * m)
    full = stack.reshape(nb, nw, nv + 1, m * m)[..., :nv, :]  # a view: [B, W, 6, m²]
    flat = cells.reshape(-1, cells.shape[-1])
    if bool((flat == flat[:1]).all()):  # one mask: _extend_smooth's cached operator
        idx_sub, idx_unknown, fit_t, basis_t = _extension_operator(torch.from_numpy(flat[0]), cgx.reshape(-1),
                                                                   cgy.reshape(-1), 8)
        # (the right side is formed whole from gathered copies before it is written)
        full[..., idx_unknown.numpy()] = (full[..., idx_sub.numpy()] @ fit_t.numpy()) @ basis_t.numpy()
    else:
        full[...] = _extend_smooth(torch.from_numpy(np.ascontiguousarray(full)), torch.from_numpy(cells),
                                   cgx.reshape(-1), cgy.reshape(-1)).numpy()
    stack.reshape(nb, nw, nv + 1, m * m)[..., nv, :] = cells | outside.numpy()
    stack = stack.reshape(nb * nw, nv + 1, m, m)
    cxl, cyl = tr.chief_x, tr.chief_y  # [B, W]
    if identity:
        ix, iy = cxl, cyl
    else:
        ix = cos[:, None] * cxl - sin[:, None] * cyl
        iy = sin[:, None] * cxl + cos[:, None] * cyl
    return _Table(torch.from_numpy(stack), cos, sin, ix.reshape(batch + (nw,)), iy.reshape(batch + (nw,)),
                  tr.image_index.reshape(batch + (nw,)), identity, bool((stack[:, -1] == 1).all()))


def _table_images(tr: Any, m: int, turn: bool, cos: Tensor, sin: Tensor, batch: torch.Size,
                  identity: bool = False) -> _Table:
    """Ray values on m² cells of the entrance pupil from their trace, smoothly extended beyond the valid
    rays (degree-8 least squares), as ``[B·W, C, m, m]`` images for the interpolation.

    Turned (``turn``), each field point's pupil is mirror-symmetric in x: half the cells were traced,
    the other half are mirrored (half the rays of the unturned trace). Returns the images ``[B·W, 7, m,
    m]`` (OPD, direction l, m and ray error x, y relative to the chief ray, in the turned frame; relative
    Jacobian; validity), the turn back ``cos, sin`` ``[B]`` (R(θ)·(0, r) = (x, y)), and the chief ray's
    sensor point and image-space index ``[*batch, W]`` in the field point's own frame, and ``identity``
    (the turn is the identity for every field point)."""
    cgx, cgy, disk, sel, _, _, idx, outside = _table_cells(m, turn)
    nb, nw = cos.numel(), tr.x.shape[-2]
    ok = tr.valid
    wsum = torch.where(ok, tr.weight, torch.zeros_like(tr.weight))
    mean = wsum.sum(-1, keepdim=True) / ok.sum(-1, keepdim=True).clamp_min(1)
    # the directions and ray errors relative to the chief ray in one subtraction
    rel = torch.stack((tr.pupil_l, tr.pupil_m, tr.x, tr.y), -2) - torch.stack(
        (tr.chief_l, tr.chief_m, tr.chief_x, tr.chief_y), -1)[..., None]
    per_ray = torch.cat((tr.opd[..., None, :], rel, (tr.weight / mean.clamp_min(1e-300))[..., None, :]),
                        -2)  # [B, W, 6, R]
    nv = per_ray.shape[-2]
    width = sel.shape[-1]
    cells = torch.zeros((nb, nw, m * width), dtype=torch.bool)
    cells[..., idx] = ok.reshape(nb, nw, -1)
    full = torch.zeros((nb, nw, nv, m * width), dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    full[..., idx] = torch.where(ok[..., None, :], per_ray, zero).reshape(nb, nw, nv, -1)
    if turn:  # the mirror half: u_x -> -u_x flips the x components (direction, ray error)
        sign = _MIRROR_SIGN[:, None, None]
        half_img = full.reshape(nb, nw, nv, m, width)
        full = torch.cat((half_img.flip(-1) * sign, half_img), -1).reshape(nb, nw, nv, m * m)
        half_cells = cells.reshape(nb, nw, m, width)
        cells = torch.cat((half_cells.flip(-1), half_cells), -1).reshape(nb, nw, m * m)
    # validity for the interpolation: the rays, and "valid" beyond the rim (the analytic grey edge)
    stack = torch.cat((_extend_smooth(full, cells, cgx.reshape(-1), cgy.reshape(-1)),
                       (cells | outside).to(torch.float64)[..., None, :]), -2).reshape(nb * nw, nv + 1, m, m)
    # the chief ray back in the field point's frame
    cxl, cyl = tr.chief_x, tr.chief_y  # [B, W]
    if identity:  # cos = 1, sin = 0: the products and sums below are exact
        ix, iy = cxl, cyl
    else:
        ix = cos[:, None] * cxl - sin[:, None] * cyl
        iy = sin[:, None] * cxl + cos[:, None] * cyl
    return _Table(stack, cos, sin, ix.reshape(batch + (nw,)), iy.reshape(batch + (nw,)),
                  tr.image_index.reshape(batch + (nw,)), identity, bool((stack[:, -1] == 1).all()))



def _fit(coarse: _Coarse, cx: Tensor, cy: Tensor, wavelength_weights: Tensor) -> tuple[Tensor, ...]:
    """The direction grid's extent and the fitted inverse map u -> p from the coarse rays (module docstring,
    step 1): ``(c_l, c_m, half, scale, coef, reach, ww, lost)`` (extent centre, half-width, pupil scale
    ``[*batch, W]``, map coefficients ``[*batch, W, T, 2]``, geometric reach ``[*batch, W]``, effective
    spectral weights ``[*batch, W]``, lost light ``[*batch]``)."""
    valid = coarse.valid
    dlm = coarse.dlm  # [*batch, W, 2, R]: both extents in one pass
    vm = valid[..., None, :]
    lo = torch.where(vm, dlm, _INF).amin(-1)  # [*batch, W, 2]
    hi = torch.where(vm, dlm, -_INF).amax(-1)
    c_lm = (lo + hi) / 2
    c_l, c_m = c_lm.unbind(-1)
    half = 1.02 * (hi - lo).amax(-1) / 2  # [*batch, W]
    n_img = coarse.image_index  # [*batch, W]
    scale = -n_img * half
    # inverse map u -> p by least squares on the valid coarse rays
    uxy = ((dlm - c_lm[..., None]) / half[..., None, None]).detach()
    basis = monomial_values(uxy[..., 0, :], uxy[..., 1, :], FIT_DEGREE)  # [*batch, W, R, T]
    bv_t = torch.where(valid[..., None], basis, 0.0).transpose(-1, -2)
    gram = bv_t @ basis
    # a relative 1e-10 ridge on the diagonal (the mean of the diagonal times 1e-10 added to it)
    gram.diagonal(dim1=-2, dim2=-1).add_(1e-10 * gram.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True))
    # the Gram matrix is symmetric positive definite (ridged): Cholesky, a quarter cheaper than LU here
    chol, info = torch.linalg.cholesky_ex(gram)
    rhs = bv_t @ coarse.pupil
    coef = (torch.cholesky_solve(rhs, chol) if not bool(info.any())
            else torch.linalg.solve(gram, rhs))  # [*batch, W, T, 2]
    # reach of the geometric rays from the kernel centre, for the sampling plan
    ex, ey = coarse.x - cx[..., None, None], coarse.y - cy[..., None, None]
    reach = torch.where(valid, torch.sqrt(ex * ex + ey * ey), 0.0).amax(-1).detach()
    # the spectrum's weights times the light each wavelength passes
    ww = wavelength_weights * (1.0 - coarse.lost)
    total = ww.sum(-1, keepdim=True)
    lost = 1.0 - total[..., 0]
    ww = ww / total.clamp_min(1e-300)
    return c_l, c_m, half, scale, coef, reach, ww, lost


def _numpy_fit_ok(coarse: _Coarse, cx: Tensor, cy: Tensor, wavelength_weights: Tensor) -> bool:
    """Whether :func:`_fit_numpy` applies: CPU float64 rays and no gradient to carry (issue 23: a single
    kernel's fit is a few dozen operations on arrays of a few hundred values, where torch's per-operation
    cost is most of the time)."""
    ts = tuple(t for t in (coarse.x, coarse.y, coarse.dlm, coarse.pupil, coarse.image_index, coarse.lost, cx, cy,
                           wavelength_weights) if isinstance(t, Tensor))  # (numpy arrays: _coarse_back_numpy's)
    if any(t.device.type != "cpu" or t.dtype != torch.float64 for t in ts):
        return False
    return not any(t.requires_grad for t in ts)


def _np(a: Tensor | np.ndarray) -> np.ndarray:
    return a if isinstance(a, np.ndarray) else a.numpy()


def _fit_numpy(coarse: _Coarse, cx: Tensor, cy: Tensor, wavelength_weights: Tensor) -> tuple[Tensor, ...]:
    """:func:`_fit` on numpy arrays (see :func:`_numpy_fit_ok`): the same arithmetic step for step (the
    Gram matrix's Cholesky solve on torch), so the same values to the rounding of the products."""
    valid = _np(coarse.valid)
    dlm = _np(coarse.dlm)  # [*batch, W, 2, R]
    vm = valid[..., None, :]
    lo = np.where(vm, dlm, np.inf).min(-1)  # [*batch, W, 2]
    hi = np.where(vm, dlm, -np.inf).max(-1)
    c_lm = (lo + hi) / 2
    half = 1.02 * (hi - lo).max(-1) / 2  # [*batch, W]
    scale = -_np(coarse.image_index) * half
    uxy = (dlm - c_lm[..., None]) / half[..., None, None]
    # monomial_values' power tables and products, on numpy: one product per term (cheaper than indexing here)
    basis = monomial_values_numpy(uxy[..., 0, :], uxy[..., 1, :], FIT_DEGREE)  # [*batch, W, R, T]
    bv_t = np.swapaxes(np.where(valid[..., None], basis, 0.0), -1, -2)
    gram = bv_t @ basis
    diag = np.einsum("...ii->...i", gram)  # a writable view of the diagonal
    diag += 1e-10 * diag.mean(-1, keepdims=True)
    rhs = bv_t @ _np(coarse.pupil)
    gram_t, rhs_t = torch.from_numpy(gram), torch.from_numpy(rhs)
    chol, info = torch.linalg.cholesky_ex(gram_t)
    coef = (torch.cholesky_solve(rhs_t, chol) if not bool(info.any())
            else torch.linalg.solve(gram_t, rhs_t))  # [*batch, W, T, 2]
    ex = _np(coarse.x) - cx.numpy()[..., None, None]
    ey = _np(coarse.y) - cy.numpy()[..., None, None]
    reach = np.where(valid, np.sqrt(ex * ex + ey * ey), 0.0).max(-1)
    ww = wavelength_weights.numpy() * (1.0 - _np(coarse.lost))
    total = ww.sum(-1, keepdims=True)
    lost = 1.0 - total[..., 0]
    ww = ww / np.maximum(total, 1e-300)
    t = torch.from_numpy
    return (t(np.ascontiguousarray(c_lm[..., 0])), t(np.ascontiguousarray(c_lm[..., 1])), t(half), t(scale), coef,
            t(reach), t(ww), t(np.asarray(lost)))


def _interpolated_pupil(n: int, table: _Table, coef: Tensor, c_l: Tensor, c_m: Tensor, half: Tensor,
                        scale: Tensor, cx: Tensor, cy: Tensor, reach: Tensor, wd: torch.dtype) -> Pupil:
    """The batched pupil at n (module docstring, steps 2–3) from the ray table of :func:`_table_images`, in
    ``wd``.

    The fitted map gives the entrance-pupil points p of the direction grid, the rays there are
    interpolated from the table (cubic spline; validity bilinear ≥ 1/2) and each sample's OPD is
    moved to the exact grid direction g = c + a·u to first order with ∂W/∂(l, m) = n′ε: with the
    turn R of the table, n′ (Rε)·(g − R d) = n′ ε·(Rᵀg − d), so the grid direction is turned (a row
    plus a column) instead of the interpolated vectors. ``coef`` ``[*batch, W, T, 2]`` the map's
    coefficients; ``c_l, c_m, half, scale`` ``[*batch, W]``; ``cx, cy, reach`` ``[*batch]``.

    The field points are taken in chunks of about ``_PUPIL_CHUNK_SAMPLES`` samples
    (:func:`_interpolated_part`, each writing its rows of the three outputs): every value is that of
    the whole batch at once, bit for bit (elementwise work and per-matrix products), while the
    temporaries are one chunk's, reused by the next: a process's first diffraction field faults in
    its working set page by page (issue 21 item 3).
    """
    batch_w = half.shape  # [*batch, W]
    nb, nw = math.prod(batch_w[:-1]), batch_w[-1]
    u = _poly_tables(n, FIT_DEGREE, wd)[0]
    # in place only where no graph is recorded (autograd takes no out= and keeps the values it saves)
    graph = records_graph(coef, c_l, c_m, half, scale, cx, cy, table.images, table.ix, table.iy)
    if graph:
        pupil = _interpolated_part(n, table.images, table.cos, table.sin, table.identity, table.all_valid, coef, c_l,
                                   c_m, half, scale, table.ix, table.iy, table.image_index, cx, cy, reach, wd, None)
        assert pupil is not None
        return pupil
    out = [torch.empty((nb, nw, n, n), dtype=wd) for _ in range(3)]  # cover, amplitude, OPD
    flat = [t.reshape((nb, nw) + t.shape[len(batch_w):]) for t in (coef, c_l, c_m, half, scale, table.ix, table.iy,
                                                                     table.image_index)]
    fcx, fcy = cx.reshape(nb), cy.reshape(nb)
    per = max(1, _PUPIL_CHUNK_SAMPLES // (nw * n * n))
    for b0 in range(0, nb, per):
        sl = slice(b0, b0 + per)
        fc, fl, fm, fh, fs, fix, fiy, fn1 = (t[sl] for t in flat)
        _interpolated_part(n, table.images[b0 * nw:(b0 + per) * nw], table.cos[sl], table.sin[sl], table.identity,
                           table.all_valid, fc, fl, fm, fh, fs, fix, fiy, fn1, fcx[sl], fcy[sl], reach, wd,
                           (out[0][sl], out[1][sl], out[2][sl]))
    cover, amp, w = (o.reshape(batch_w + (n, n)) for o in out)
    return Pupil(cover, amp, w, u, scale, reach)


def _interpolated_part(n: int, stack: Tensor, cos: Tensor, sin: Tensor, identity: bool, all_valid: bool,
                       coef: Tensor, c_l: Tensor, c_m: Tensor, half: Tensor, scale: Tensor, ix: Tensor, iy: Tensor,
                       n1: Tensor, cx: Tensor, cy: Tensor, reach: Tensor, wd: torch.dtype,
                       out: tuple[Tensor, Tensor, Tensor] | None) -> Pupil | None:
    """:func:`_interpolated_pupil` of ``b`` field points: the table's images ``[b·W, 7, m, m]``, the turn back
    ``cos, sin`` ``[b]``, the map's coefficients ``[b, W, T, 2]``, ``c_l, c_m, half, scale`` and the chief
    ray's ``ix, iy`` and image-space index ``n1`` ``[b, W]``, the kernel centres ``cx, cy`` ``[b]``; the cell
    cover, amplitude and OPD written into ``out`` ``[b, W, n, n]`` each (in place: no graph is recorded).
    ``out`` None: the whole batch ``[*batch, W]`` by out-of-place operations (a graph may be recorded; the
    same values), returned as the :class:`Pupil`."""
    batch_w = half.shape  # [b, W]
    tables = _poly_tables(n, FIT_DEGREE, wd)
    u, u64 = tables[0], tables[-1]
    # both components of the map in one call: [*batch, W, 2, n, n]
    # the [*batch, W, n, n] arrays below are formed in place where the expression allows (the same
    # operations in the same order: the same bits): a first build faults in every page of its working
    # set, and these arrays are most of a diffraction field's (issue 21 item 3)
    val, dx, dy = _separable_poly(coef.transpose(-1, -2).to(wd), n, FIT_DEGREE)
    (px, py), (pxx, pyx), (pxy, pyy) = val.unbind(-3), dx.unbind(-3), dy.unbind(-3)
    if out is None:
        det = (pxx * pyy - pxy * pyx).abs()  # |∂p/∂u|
        rad = torch.sqrt(px * px + py * py)
        cover = ((1.0 - rad) / (torch.sqrt(det) * (2.0 / n)).clamp_min(1e-12) + 0.5).clamp(0.0, 1.0)
    else:  # the same operations in place
        det = torch.mul(pxx, pyy)
        det.sub_(pxy.mul_(pyx)).abs_()
        cover = torch.mul(px, px, out=out[0])
        cover.add_(py * py).sqrt_()  # the radius |p|, then the grey rim cover
        cover.neg_().add_(1.0).div_(torch.sqrt(det).mul_(2.0 / n).clamp_min_(1e-12)).add_(0.5).clamp_(0.0, 1.0)
    del pxx, pxy, pyx, pyy, dx, dy
    # the entrance-pupil points in the turned frame of each field point, in the table's coordinates
    m = stack.shape[-1]
    span = table_span(m)
    if identity:  # every field point on the +y axis: no turn
        where = (torch.stack((px, py), -1) * (1.0 / span))
    else:
        cb = (cos / span).reshape(batch_w[:-1] + (1, 1, 1)).to(wd)
        sb = (sin / span).reshape(batch_w[:-1] + (1, 1, 1)).to(wd)
        if out is None:
            where = torch.stack((cb * px + sb * py, cb * py - sb * px), -1)
        else:  # the two components written into their halves of one array (no stack of two temporaries)
            where = torch.empty(batch_w + (n, n, 2), dtype=wd)
            torch.mul(cb, px, out=where[..., 0]).add_(sb * py)
            torch.mul(cb, py, out=where[..., 1]).sub_(sb * px)
    where = where.reshape(-1, n, n, 2).to(torch.float32)
    del px, py, val
    # float32 interpolation: a relative 6e-8 of the ray values is 1e-6 wave of OPD, and 6e-8 of the
    # unit pupil a 3e-6-cell position error. The table is refined UPSAMPLE times by its interpolating
    # cubic spline (two small matrix products per image; fourth order in the table step), then read
    # bilinearly (second order in the fine step): on a table half as fine, 1.3x more accurate than
    # torch's bicubic was (Keys, a = −0.75: first order, it does not even reproduce a linear ramp).
    # W at the exact grid direction g is W + n′ε·(Rᵀg − d) (above) = W′ + n′ε·Rᵀg with W′ = W − n′ε·d
    # formed on the table: four smooth images to interpolate (W′, ε, Jacobian) instead of six
    opd_t, dl_t, dm_t, ex_t, ey_t, jac_t = stack[:, :-1].unbind(1)
    w_prime = opd_t - n1.reshape(-1, 1, 1) * (ex_t * dl_t + ey_t * dm_t)
    images = torch.stack((w_prime, ex_t, ey_t, jac_t), 1)
    # refined and read in chunks of images, each written into its rows of one output: the fine tables
    # stay within _FINE_TABLE_BYTES (one chunk's, reused by the next)
    per = max(1, _FINE_TABLE_BYTES // (4 * 4 * (UPSAMPLE * m) ** 2))
    nimg = images.shape[0]
    if per >= nimg:
        sm = torch.nn.functional.grid_sample(_refined(images), where, mode="bilinear", padding_mode="border",
                                             align_corners=False)
    else:
        sm = torch.empty((nimg, 4, n, n), dtype=torch.float32)
        for i in range(0, nimg, per):
            sm[i:i + per] = torch.nn.functional.grid_sample(_refined(images[i:i + per]), where[i:i + per],
                                                            mode="bilinear", padding_mode="border",
                                                            align_corners=False)
    sm = sm.to(wd).reshape(batch_w + (4, n, n))
    # the validity mask, unless every cell is valid (no ray lost: nothing to read)
    inside = None if all_valid else torch.nn.functional.grid_sample(
        stack[:, -1:].to(torch.float32), where, mode="bilinear", padding_mode="border",
        align_corners=False).reshape(batch_w + (n, n)) >= 0.5
    w_p, ex, ey, jac = sm.unbind(-3)
    hu = half[..., None] * u64  # [*batch, W, n]: a·u
    gl, gm = c_l[..., None] + hu, c_m[..., None] + hu  # g_x on the columns, g_y on the rows
    # Rᵀg = (cos g_x + sin g_y, −sin g_x + cos g_y), each a row plus a column; n′ folded in
    n1c = n1[..., None]
    if identity:  # cos = 1, sin = 0: Rᵀg = g, a row and a column (the same values: ×1 and +0 are exact)
        gtx = (n1c * gl).to(wd)[..., None, :]
        gty = (n1c * gm).to(wd)[..., :, None]
    else:
        cw = cos.reshape(batch_w[:-1] + (1, 1)).to(torch.float64)
        sw = sin.reshape(batch_w[:-1] + (1, 1)).to(torch.float64)
        gtx = (n1c * cw * gl).to(wd)[..., None, :] + (n1c * sw * gm).to(wd)[..., :, None]
        gty = (n1c * cw * gm).to(wd)[..., :, None] - (n1c * sw * gl).to(wd)[..., None, :]
    # plus the tilt from the sphere centre to the kernel centre (engine: ray error −∇_u W / s): separable too
    tilt_x = ((scale * (cx[..., None] - ix))[..., None] * u64).to(wd)  # [*batch, W, n]
    tilt_y = ((scale * (cy[..., None] - iy))[..., None] * u64).to(wd)
    if out is None:
        w = torch.addcmul(torch.addcmul(w_p + (tilt_x[..., None, :] + tilt_y[..., :, None]), ex, gtx), ey, gty)
        amp = torch.sqrt((jac * det).clamp_min(0.0))
    else:  # the same operations in place
        w = torch.add(tilt_x[..., None, :], tilt_y[..., :, None], out=out[2])
        torch.add(w_p, w, out=w).addcmul_(ex, gtx).addcmul_(ey, gty)
        amp = torch.mul(jac, det, out=out[1]).clamp_min_(0.0).sqrt_()
    del gtx, gty
    ok = (cover > 0) & (amp > 0)
    if inside is not None:
        ok = ok & inside
    if out is None:
        zero = torch.zeros((), dtype=wd)
        return Pupil(torch.where(ok, cover, zero), torch.where(ok, amp, zero), torch.where(ok, w, zero), u, scale,
                     reach)
    # zero outside: torch.where(ok, ·, 0)'s values, written over the outputs
    off = ok.logical_not_()
    for o in (cover, amp, w):
        o.masked_fill_(off, 0.0)
    return None


def prescription_pupils(
    lens: object,
    x: Number | Tensor,
    y: Number | Tensor,
    *,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: Number | Tensor | None = None,
    spectrum: Any = None,
    exact: bool = False,
    work_dtype: torch.dtype = torch.float64,
) -> tuple[Callable[[int], Pupil], Pupil, Tensor, Tensor, Tensor]:
    """The sampled real exit pupils of a prescription at field points (module docstring, steps 1–3).

    ``exact=True`` traces every cell of the n-grid at its own entrance-pupil point, one field point
    and wavelength at a time (the reference the batched default is tested against).

    Returns ``(build, probe, wavelengths, weights, lost)``: ``build(n)`` gives the :class:`Pupil`
    of batch ``[*batch, W]`` on an n×n direction grid; ``probe`` the same at n = 2 (scale and reach
    for the sampling plan); the wavelengths ``[W]`` (mm); the effective spectral weights
    ``[*batch, W]`` (weight × transmitted fraction, normalised); the fraction of the spectrally
    weighted light the lens drops ``[*batch]`` (vignetting, TIR, misses; from the coarse trace).
    ``work_dtype``: the dtype of the batched pupil's arrays (float32 when the kernels are float32: the
    transform runs in float32 then anyway); the rays are traced and fitted in float64 either way.
    """
    check_choice("plane", plane, ("focused", "sensor"))
    check_choice("ray_aiming", ray_aiming, ("real", "paraxial"))
    system = _spectral_system(lens, wavelength, spectrum)
    if len(system.batch_shape) != 0:
        raise ValueError(f"the diffraction model takes one prescription at a time, got a lens batch "
                         f"{tuple(system.batch_shape)} (loop over the lenses)")
    xt = finite_float64("x", x)
    yt = finite_float64("y", y)
    try:
        batch = broadcast_shapes(xt.shape, yt.shape)
    except RuntimeError as err:
        raise ValueError(f"x {tuple(xt.shape)} and y {tuple(yt.shape)} must broadcast") from err
    nw = system.wavelengths.numel()
    flat_x, flat_y = xt.expand(batch).reshape(-1), yt.expand(batch).reshape(-1)
    # one trace: the coarse rays and (unless exact) the ray table; the fitted aim map as the table's
    coarse, table = _traces(system, flat_x, flat_y, plane, ray_aiming, batch, table=not exact)
    if center is None:
        cx, cy = coarse.paraxial_x.expand(batch), coarse.paraxial_y.expand(batch)
    else:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = finite_float64("center[0]", center[0]).expand(batch)
        cy = finite_float64("center[1]", center[1]).expand(batch)
    valid = coarse.valid
    if not bool(valid.any(-1).all()):
        raise ValueError("no ray of the coarse trace reaches the sensor at some field point and wavelength")
    if _numpy_fit_ok(coarse, cx, cy, system.wavelength_weights):
        c_l, c_m, half, scale, coef, reach, ww, lost = _fit_numpy(coarse, cx, cy, system.wavelength_weights)
    else:
        c_l, c_m, half, scale, coef, reach, ww, lost = _fit(_coarse_tensors(coarse), cx, cy,
                                                            system.wavelength_weights)

    def geometry(n: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The fitted map on the n-grid: u, grid (u_x, u_y), entrance-pupil p, |∂p/∂u|, grey rim cover."""
        u = pupil_coordinates(n)
        gx, gy = u[None, :].expand(n, n), u[:, None].expand(n, n)
        (px, py), (pxx, pyx), (pxy, pyy) = (t.unbind(-3) for t in _separable_poly(
            coef.transpose(-1, -2), n, FIT_DEGREE))  # [*batch, W, n, n] each
        det = (pxx * pyy - pxy * pyx).abs()  # |∂p/∂u|
        rad = torch.sqrt(px * px + py * py)
        cover = ((1.0 - rad) / (torch.sqrt(det) * (2.0 / n)).clamp_min(1e-12) + 0.5).clamp(0.0, 1.0)
        return u, gx, gy, px, py, det, cover

    def finish(u: Tensor, gx: Tensor, gy: Tensor, det: Tensor, cover: Tensor, inside: Tensor, opd: Tensor,
               urx: Tensor, ury: Tensor, epx: Tensor, epy: Tensor, jac: Tensor, ix: Tensor, iy: Tensor,
               n1: Tensor) -> Pupil:
        """The pupil from the rays at the grid cells (step 3): OPD at the exact grid direction, amplitude."""
        def e(t: Tensor) -> Tensor:  # [*batch, W] -> [*batch, W, 1, 1]
            return t[..., None, None]

        # W at the exact grid direction: first order with ∂W/∂(l, m) = n′ε (checked in the tests)
        w_rays = opd + e(n1 * half) * (epx * (gx - urx) + epy * (gy - ury))
        # plus the tilt from the sphere centre to the kernel centre (engine: ray error −∇_u W / s)
        w_eng = w_rays + e(scale) * (gx * e(cx[..., None] - ix) + gy * e(cy[..., None] - iy))
        amp = torch.sqrt((jac * det).clamp_min(0.0))
        ok = inside & (cover > 0) & (amp > 0)
        zero = torch.zeros_like(w_eng)
        return Pupil(torch.where(ok, cover, zero), torch.where(ok, amp, zero), torch.where(ok, w_eng, zero), u,
                     scale, reach)

    def ray_values(tr: Any, cl: Tensor, cm: Tensor, hw: Tensor) -> tuple[Tensor, ...]:
        """Per traced ray ``[..., W, R]``: validity, OPD, direction (grid units; extent centre ``cl, cm`` and
        half-width ``hw`` ``[..., W]``), ray error, relative Jacobian; then the chief ray ``[..., W]``."""
        ok = tr.valid
        urx = (tr.pupil_l - tr.chief_l[..., None] - cl[..., None]) / hw[..., None]
        ury = (tr.pupil_m - tr.chief_m[..., None] - cm[..., None]) / hw[..., None]
        epx, epy = tr.x - tr.chief_x[..., None], tr.y - tr.chief_y[..., None]
        wsum = torch.where(ok, tr.weight, torch.zeros_like(tr.weight))
        mean = wsum.sum(-1, keepdim=True) / ok.sum(-1, keepdim=True).clamp_min(1)
        jac = tr.weight / mean.clamp_min(1e-300)
        return ok, tr.opd, urx, ury, epx, epy, jac, tr.chief_x, tr.chief_y, tr.image_index

    def traced(n: int) -> Pupil:
        """Reference (``exact=True``): every cell of the n-grid traced at its own p, field point by field
        point and wavelength by wavelength (n² rays each, a Python loop)."""
        u, gx, gy, px, py, det, cover = geometry(n)
        shape = batch + (nw, n, n)
        vals = [torch.zeros(shape, dtype=torch.float64) for _ in range(7)]  # ok, opd, urx, ury, epx, epy, jac
        chief = [torch.zeros(batch + (nw,), dtype=torch.float64) for _ in range(3)]  # ix, iy, n1
        flat_v = [v.reshape((-1, nw, n * n)) for v in vals]
        flat_c = [c.reshape((-1, nw)) for c in chief]
        fpx, fpy, fcov = px.reshape(flat_v[0].shape), py.reshape(flat_v[0].shape), cover.reshape(flat_v[0].shape)
        fcl, fcm, fh = c_l.reshape(-1, nw), c_m.reshape(-1, nw), half.reshape(-1, nw)
        singles = [_single_wavelength(system, w) for w in range(nw)]
        for b in range(fcov.shape[0]):
            for w in range(nw):
                sel = fcov[b, w] > 0
                if not bool(sel.any()):
                    continue
                qx, qy = fpx[b, w][sel], fpy[b, w][sel]
                r = torch.sqrt(qx * qx + qy * qy).clamp_min(1e-300)
                shrink = torch.where(r > 1 - 1e-12, (1 - 1e-12) / r, torch.ones_like(r))
                tr = trace_rays(singles[w], flat_x[b], flat_y[b], plane=plane, ray_aiming=ray_aiming,
                                pupil=(qx * shrink, qy * shrink), aim_tolerance=AIM_TOLERANCE)
                got = ray_values(tr, fcl[b, w], fcm[b, w], fh[b, w])
                for k in range(7):
                    flat_v[k][b, w, sel] = got[k].reshape(-1).to(torch.float64)
                for k in range(3):
                    flat_c[k][b, w] = got[7 + k].reshape(-1)[0]
        return finish(u, gx, gy, det, cover, vals[0] > 0, *vals[1:], *chief)

    def interpolated(n: int) -> Pupil:
        """The n-grid's rays by interpolation in the entrance pupil (:func:`_interpolated_pupil`)."""
        assert table is not None
        return _interpolated_pupil(n, table, coef, c_l, c_m, half, scale, cx, cy, reach, work_dtype)

    def build(n: int) -> Pupil:
        """The pupil at n (module docstring): interpolated from one batched trace, or traced cell by cell."""
        check_memory(pupil_work_bytes(math.prod(batch), nw, n), f"the pupils ({math.prod(batch)} kernels, {nw} "
                     f"wavelengths, {n}² samples)", "the field points, wavelengths or pupil_samples")  # issue 18
        return traced(n) if exact else interpolated(n)

    one, zero = _probe_values()
    shape = batch + (nw, 2, 2)
    # the scale keeps its graph: the engine reads from it whether gradients are recorded (the plan is frozen then)
    probe = Pupil(one.expand(shape), one.expand(shape), zero.expand(shape), _probe_grid(), scale, reach)
    return build, probe, system.wavelengths, ww, lost.detach()


def _probe_grid() -> Tensor:
    """The probe pupil's two cell centres, built once (not the n = 2 map tables: a fresh process would run a
    dozen float64 kernels for the first time only for these two values, issue 21)."""
    key = ("probe grid",)
    if key not in _GEOMETRY:
        _GEOMETRY[key] = (pupil_coordinates(2),)
    return _GEOMETRY[key][0]


def _probe_values() -> tuple[Tensor, Tensor]:
    """The probe pupil's cell values 1 and 0 (expanded, never written), built once."""
    key = ("probe",)
    if key not in _GEOMETRY:
        _GEOMETRY[key] = (torch.ones((), dtype=torch.float64), torch.zeros((), dtype=torch.float64))
    return _GEOMETRY[key]  # type: ignore[return-value]


@overload
def prescription_diffraction_kernel(
    lens: object,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: Number | Tensor | None = None,
    spectrum: Any = None,
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_TRACED_PUPIL_SAMPLES,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: Literal[False] = False,
) -> Tensor: ...


@overload
def prescription_diffraction_kernel(
    lens: object,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: Number | Tensor | None = None,
    spectrum: Any = None,
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_TRACED_PUPIL_SAMPLES,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: Literal[True],
) -> tuple[Tensor, DiffractionInfo]: ...


def prescription_diffraction_kernel(
    lens: object,
    x: Number | Tensor,
    y: Number | Tensor,
    pixel_pitch: Number | Tensor,
    size: int,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    *,
    plane: str = "focused",
    ray_aiming: str = "real",
    wavelength: Number | Tensor | None = None,
    spectrum: Any = None,
    pupil_samples: int | None = None,
    supersample: int | None = None,
    max_pupil_samples: int = MAX_TRACED_PUPIL_SAMPLES,
    dtype: torch.dtype | None = None,
    sampling: DiffractionSampling | None = None,
    freeze_sampling: bool | None = None,
    return_info: bool = False,
) -> Tensor | tuple[Tensor, DiffractionInfo]:
    """Wave-optics PSF kernels of a prescription from its real exit pupil (module docstring).

    Parameters
    ----------
    lens : Prescription or RaySystem (one lens, no lens batch)
    x, y : float or Tensor
        Field points named by their ideal image point (``plane="focused"``) or the paraxial chief
        ray's sensor point (``plane="sensor"``), as for ``real_ray_kernel``.
    pixel_pitch : float (mm)
    size : int
        Kernel side K; pixel (i, j) covers ``center + ((j − K//2)p, (i − K//2)p)``.
    center : (cx, cy), optional
        Kernel centre (mm); default the paraxial chief ray's sensor point (the kernel then shows
        real distortion and coma as offsets, like ``real_rays``).
    ray_aiming : {"real", "paraxial"}
    wavelength : float, optional
        One wavelength (mm) instead of the prescription's spectrum.
    spectrum : (wavelengths, weights), optional
        A spectrum, e.g. one channel of :func:`svblur.psf.spectrum.rgb_response`.
    pupil_samples, supersample : int, optional
        Force the direction grid n or the sub-pixel factor (default: the sampling rules of
        :func:`svblur.psf.diffraction.pupil_kernel`).
    max_pupil_samples : int
        Cap of the automatic n (default ``MAX_TRACED_PUPIL_SAMPLES``; the trace costs n² rays).
    dtype : torch.dtype, optional
    sampling, freeze_sampling : optional
        Reuse a plan (``info.sampling``), or keep one per problem while the lens changes (default:
        while autograd records a graph), as for :func:`svblur.psf.diffraction.diffraction_kernel`.
    return_info : bool

    Returns
    -------
    Tensor ``batch + (K, K)`` summing to 1 (and the :class:`DiffractionInfo` of the
    per-wavelength transforms, batch ``[*batch, W]``, with ``energy_outside`` of the polychromatic
    kernel in ``notes``).

    Raises
    ------
    TypeError, ValueError
        Bad lens (or a lens batch), pitch, size, plane, ray aiming, wavelength or spectrum.
    """
    size = check_positive_int("size", size)
    dtype = output_dtype(x, dtype)
    p = check_range("pixel_pitch", as_float64("pixel_pitch", pixel_pitch), low=0.0, low_inclusive=False)
    if p.ndim:
        raise ValueError("pixel_pitch must be a scalar for a prescription's diffraction kernels")
    work = torch.float32 if dtype in (torch.float32, torch.float16, torch.bfloat16) else torch.float64
    build, probe, lam, ww, lost = prescription_pupils(lens, x, y, center=center, plane=plane,
                                                      ray_aiming=ray_aiming, wavelength=wavelength, spectrum=spectrum,
                                                      work_dtype=work)
    batch = ww.shape[:-1]
    nw = lam.numel()
    lam_e = lam.expand(batch + (nw,))[..., None]
    kern, info = pupil_kernel(probe, lam_e, torch.ones_like(lam_e), p, size, dtype=dtype,
                              pupil_samples=pupil_samples, supersample=supersample, resample=build,
                              max_pupil_samples=max_pupil_samples, model="diffraction (prescription)",
                              sampling=sampling, freeze_sampling=freeze_sampling)
    # each wavelength's kernel (sum 1) times the energy it keeps inside the kernel and its spectral weight:
    # one small weight per kernel and wavelength, then one pass over the kernels
    kw = ((1.0 - info.energy_outside) * ww).to(kern.dtype)  # [*batch, W]
    poly = (kern * kw[..., None, None]).sum(-3)
    energy = poly.sum((-2, -1), keepdim=True)
    out = poly / energy.clamp_min(1e-300)
    info.lost = lost
    # the notes' two numbers read as one value each (the most lost, 1 − the least energy kept)
    info.notes.append(f"light lost by the lens (vignetting, TIR) up to {float(lost.max() if lost.ndim else lost):.3g}")
    info.notes.append(f"polychromatic energy outside the kernel {1.0 - float(energy.detach().min()):.3g} "
                      f"({nw} wavelengths, ray aiming {ray_aiming})")
    out = out.to(dtype)
    return (out, info) if return_info else out
