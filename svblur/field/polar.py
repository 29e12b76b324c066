"""The polar PSF field: kernels along one radius, rotated to every azimuth (rotationally symmetric optics).

For a lens that is rotationally symmetric about its axis (the paper's :class:`~svblur.Lens`, whose
Seidel model is, and a centred :class:`~svblur.Prescription`) the PSF at the sensor point of
radius ρ and azimuth φ is the PSF at ``(ρ, 0)`` rotated by φ. A Cartesian grid ignores that: its
bilinear interpolation cross-fades two differently oriented comatic or astigmatic kernels into a
blurred average, so it must be dense where the PSF rotates fastest (the corners of a wide field),
and every node is a kernel evaluation (an octant of them with the mirror symmetry).

:class:`PolarPSFField` evaluates kernels only at ``n_r`` ring radii ``r_i`` on the +x axis
(``(r_i, 0)`` px from the axis: ``n_r`` kernel evaluations per channel), and rotates each to the
``n_i`` sector azimuths ``φ_ij = 2πj/n_i`` of its ring (:func:`rotate_kernels`, cheap: no optics).
:class:`~svblur.operator.polar.PolarBlur` interpolates them over radius (hats over the ring
radii) and azimuth (periodic hats over the sectors), an exact operator with an exact adjoint.
The radial interpolation only mixes kernels of the same orientation; the azimuthal one mixes
kernels rotated by 2π/n_i, whose error falls as (2π/n_i)² and costs no kernel evaluation.

Rotation of a kernel (:func:`rotate_kernels`)
---------------------------------------------
Each pixel's value is a mass at its centre offset ``d`` (px, x = column, y = row, y down); it moves
to ``R(φ)d`` and is spread onto the 3 × 3 pixels around the nearest one with the tensor product
of the 1-D quadratic weights ``((t² − t)/2, 1 − t², (t² + t)/2)`` at the fractional offset ``t``.
Those weights reproduce ``1, t, t²`` exactly, so the rotated kernel keeps the sum exactly and its
first and second moments about the kernel centre are exactly ``R m`` and ``R M Rᵀ`` (the pixel
box's ``I/12`` is isotropic, so it rotates into itself). The price: small negative lobes (at most
1/8 of a pixel's mass) next to sharp edges. Mass that would land outside the ``K × K`` window is
put on the nearest border pixel (the sum is kept; ``rotation_clipped`` reports the fraction);
quarter turns are exact permutations.

Rings and sectors (:func:`suggest_polar_settings`)
--------------------------------------------------
Radii equally spaced from 0 (the axis) to the farthest corner. At the axis ring one sector
(a symmetric lens's on-axis PSF is symmetric); ring ``i`` gets ``n_i = min(sectors, max(4,
⌈2π r_i/Δ⌉))`` sectors, ``Δ`` the ring spacing (cells about square, the inner rings no finer than
their kernels' anisotropy needs), rounded up to a multiple of 4 so quarter turns are exact.
The settings rule probes the PSF moments along the radius: the ring spacing keeps the radially
interpolated spot variance within ``tolerance`` and the centroid within 0.25 px (as the real-ray
grid rule, :func:`svblur.field.suggest_real_ray_settings`), and the sector count keeps the
azimuthal error of the covariance, ``(a + |m|²)·Δφ²/4`` (``a`` the covariance anisotropy
``λ₁ − λ₂``, ``m`` the centroid offset), within ``tolerance`` of the variance.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import check_choice, check_pair, records_graph, require_finite_float
from ..operator.polar import PolarBlur, PolarLayout, polar_layout
from ..psf.real_rays import is_prescription
from ._geometry import default_axis

__all__ = [
    "PolarPSFField", "PolarSettings", "rotate_kernels", "rotated_spot_kernels", "rotation_clipped", "ring_sectors",
    "ring_pupil_size",
    "suggest_polar_settings",
    "is_rotationally_symmetric", "LAYOUTS", "resolve_layout",
]

#: ``PSFField(layout=...)`` choices: the Cartesian node grid, the polar field, or the choice by the optics.
LAYOUTS = ("auto", "cartesian", "polar")
_RTOL = 1e-6  # pseudo-inverse cut of the normalised moment system
_MAX_TILT = 0.05  # largest change ‖k' − k‖₁/‖k‖₁ the moment match may make (else: the sum only)
#: ``1/max|t(2t − 1)(t − 1)|·6``: Keys' cubic (a = −½) misses a cubic f by ``t(2t − 1)(t − 1)·Δ³ f‴/6``
#: between rings, at most ``Δ³|f‴|/62.4`` (``suggest_polar_settings``).
_KEYS_CUBIC_BOUND = 62.35
#: Traced pupil angles per px of RMS spot radius of the polar field's rings (``ring_pupil_size``): four
#: times the ray map's 16 (:func:`svblur.psf.real_rays.coarse_map_size`), because the ring rays are
#: splatted as traced (no interpolated map) and a ring kernel stands for a whole annulus of pixels.
RING_ANGLES_PER_PX = 64
#: Bounds of the ring pupil's angle count (radii: half of it, plus one).
RING_ANGLES_MIN, RING_ANGLES_MAX = 64, 256


# ---------------------------------------------------------------------------------------------
# rotation of kernels
# ---------------------------------------------------------------------------------------------
def _moment_basis(K: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[6, K, K]``: 1, x, y, x², xy, y² at the pixel offsets from the kernel centre (x = column)."""
    d = torch.arange(K, dtype=dtype, device=device) - K // 2
    y, x = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y])


def _raw_moments(k: Tensor, basis: Tensor) -> Tensor:
    """``[..., 6]``: Σk, Σxk, Σyk, Σx²k, Σxyk, Σy²k."""
    return k.flatten(-2) @ basis.flatten(-2).T


def _rotated_targets(mom: Tensor, angles: Tensor) -> Tensor:
    """Raw moments ``[..., n, 6]`` of the kernels with moments ``mom [..., 6]`` rotated by ``angles [n]``:
    the sum, ``R m`` and ``R M Rᵀ``."""
    c, s = torch.cos(angles).to(mom.dtype), torch.sin(angles).to(mom.dtype)
    m0, mx, my, xx, xy, yy = (mom[..., None, i] for i in range(6))
    rx, ry = c * mx - s * my, s * mx + c * my
    rxx = c * c * xx - 2 * c * s * xy + s * s * yy
    ryy = s * s * xx + 2 * c * s * xy + c * c * yy
    rxy = c * s * (xx - yy) + (c * c - s * s) * xy
    return torch.stack([m0.expand_as(rx), rx, ry, rxx, rxy, ryy], -1)


def rotate_kernels(kernels: Tensor, angles: Tensor | float, *, supersample: int = 1) -> Tensor:
    """Kernels rotated about their centre by ``angles`` (rad; module notes).

    ``kernels [..., sK, sK]``: with ``supersample=s`` the kernels are sampled ``s`` times finer than
    the output pixels (fine pixel ``f`` at offset ``(f − (sK − 1)/2)/s`` px from the centre); they are
    rotated on that fine grid and summed over ``s × s`` blocks into ``[..., n, K, K]`` kernels
    (``[..., K, K]`` for a scalar angle). A positive angle turns +x (columns) toward +y (rows,
    downward): the kernel of the sensor point ``(ρ, 0)`` becomes that of ``(ρ cos φ, ρ sin φ)``.
    Bicubic resampling, then the moment match: the sum and the moments about the centre up to second
    order are exactly those of the (block-summed) input rotated (``R m``, ``R M Rᵀ``), wherever the
    kernel's own moment system determines them (a kernel inside one pixel keeps what the resampling
    gives). Differentiable (autograd flows to the kernels).
    """
    if not isinstance(kernels, Tensor) or not kernels.is_floating_point() or kernels.ndim < 2:
        raise TypeError("kernels must be a floating torch.Tensor [..., K, K]")
    if not isinstance(supersample, int) or supersample < 1:
        raise ValueError(f"supersample must be an int >= 1, got {supersample!r}")
    s = supersample
    Kf = kernels.shape[-1]
    if kernels.shape[-2] != Kf:
        raise ValueError(f"kernels must be square to rotate, got {tuple(kernels.shape[-2:])}")
    if Kf % s:
        raise ValueError(f"kernel side {Kf} must be a multiple of supersample {s}")
    K = Kf // s
    a = torch.as_tensor(angles, dtype=torch.float64)
    scalar = a.ndim == 0
    a = a.reshape(-1)
    if not bool(torch.isfinite(a).all()):
        raise ValueError("angles must be finite (rad)")
    n = a.numel()
    lead = kernels.shape[:-2]
    dev, dt = kernels.device, kernels.dtype
    work = torch.float64  # the moment system reaches fourth-order moments: float64 (the kernels are small)
    # the rotation centre: the output kernel's centre pixel K//2, i.e. fine coordinate s·(K//2) + (s − 1)/2
    centre = s * (K // 2) + (s - 1) / 2
    d = torch.arange(Kf, dtype=torch.float64) - centre
    ty, tx = torch.meshgrid(d, d, indexing="ij")
    c, sn = torch.cos(a)[:, None, None], torch.sin(a)[:, None, None]
    sx, sy = c * tx + sn * ty + centre, -sn * tx + c * ty + centre  # R(−φ)p, fine index coordinates
    half = (Kf - 1) / 2 if Kf > 1 else 1.0
    grid = torch.stack([(sx - (Kf - 1) / 2) / half, (sy - (Kf - 1) / 2) / half], -1).to(dev, work)
    src = kernels.to(work).reshape(-1, 1, Kf, Kf)
    m = src.shape[0]
    g = grid[None].expand(m, n, Kf, Kf, 2).reshape(m * n, Kf, Kf, 2)
    samp = F_nn.grid_sample(src.repeat_interleave(n, 0), g, mode="bicubic", padding_mode="zeros",
                            align_corners=True)
    if s > 1:  # integrate the fine pixels over each output pixel
        samp = F_nn.avg_pool2d(samp, s) * (s * s)
        src = F_nn.avg_pool2d(src, s) * (s * s)
    samp = samp.reshape(m, n, K, K)
    # moment match: k' = k_s·(1 + Σ_a c_a b_a), c from the 6 x 6 system of the moments up to fourth order
    basis = _moment_basis(K, work, dev)
    target = _rotated_targets(_raw_moments(src[:, 0], basis), a.to(dev, work))  # [m, n, 6]
    have = _raw_moments(samp, basis)
    pairs = (basis[:, None] * basis[None, :]).reshape(36, K * K)
    gram = (samp.flatten(-2) @ pairs.T).reshape(m, n, 6, 6)  # moments up to fourth order
    scale = gram.diagonal(dim1=-2, dim2=-1).abs().clamp_min(1e-300).sqrt()
    gn = gram / (scale[..., :, None] * scale[..., None, :])
    coef = (torch.linalg.pinv(gn, rtol=_RTOL) @ ((target - have) / scale)[..., None])[..., 0] / scale
    poly = (coef[..., :, None, None] * basis).sum(-3)
    # the match is a small tilt of a well-resolved kernel; where it is not (the moment system of a
    # kernel of a few pixels is near singular), keep the resampled shape and match the sum only
    change = (samp * poly).abs().sum((-1, -2)) / samp.abs().sum((-1, -2)).clamp_min(1e-300)
    ok = (change <= _MAX_TILT)[..., None, None]
    renorm = target[..., 0, None, None] / torch.where(have[..., 0] != 0, have[..., 0], 1.0)[..., None, None]
    out = torch.where(ok, samp * (1.0 + poly), samp * renorm)
    out = out.to(dt).reshape(lead + (n, K, K))
    return out[..., 0, :, :] if scalar else out


def rotated_spot_kernels(dx: Tensor, dy: Tensor, weight: Tensor, angles: Tensor, kernel_size: int, *,
                         supersample: int | None = None, mirror_symmetric: bool = False) -> Tensor:
    """Kernels of one spot diagram rotated by ``angles``: the ray offsets turned, then splatted (exact rotation).

    ``dx, dy, weight [N]``: ray offsets (px, x = column, y = row, y down) from the kernel's centre pixel
    and their weights; ``angles [n]`` (rad, + turns +x toward +y). The rays are rotated *before*
    rasterising (:func:`svblur.psf.rays.rasterize_spots`, the one splatting rule), so the kernel of
    angle φ is exactly the kernel of the rotated spot: no resampling, no supersampled kernel. For an
    odd ``kernel_size`` the pixel grid is invariant under quarter turns, so only angles folded into
    ``[0, π/2)`` are splatted (the rest are exact permutations, ``torch.rot90``); with
    ``mirror_symmetric`` (the spot is symmetric about its x axis, as a rotationally symmetric lens's
    spot at ``(r, 0)`` is) only ``[0, π/4]`` (``k(π/2 − ψ) = k(ψ)ᵀ``). Returns ``[n, K, K]``.
    """
    from ..psf.rays import rasterize_spots

    a = torch.as_tensor(angles, dtype=torch.float64).reshape(-1)
    K = int(kernel_size)
    if K % 2 == 0:  # no quarter-turn symmetry of an even window about its centre pixel K//2
        c, sn = torch.cos(a).to(dx.dtype)[:, None], torch.sin(a).to(dx.dtype)[:, None]
        return rasterize_spots(c * dx - sn * dy, sn * dx + c * dy, weight.expand(a.numel(), -1), K,
                               supersample=supersample)
    base, inverse, combo = _fold_angles(a.detach().cpu().numpy(), mirror_symmetric)
    ub = torch.as_tensor(base, dtype=torch.float64)
    c, sn = torch.cos(ub).to(dx.dtype)[:, None], torch.sin(ub).to(dx.dtype)[:, None]
    kb = rasterize_spots(c * dx - sn * dy, sn * dx + c * dy, weight.expand(ub.numel(), -1), K, supersample=supersample)
    # every sector's kernel is a permutation of its base angle's: one gather (:func:`_quarter_turn_index`)
    index = inverse[:, None] * (K * K) + _quarter_turn_index(K)[combo]
    return kb.reshape(-1)[torch.from_numpy(index).to(kb.device)].reshape(a.numel(), K, K)


def _fold_angles(a: np.ndarray, mirror_symmetric: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles ``a [n]`` (rad) as quarter turns of base angles: the distinct base angles in ``[0, π/2)``
    (``[0, π/4]`` with ``mirror_symmetric``: ``k(π/2 − ψ) = k(ψ)ᵀ``), each angle's base (``inverse``) and
    its :func:`_quarter_turn_index` row ``2·turns + fold``. Plain numpy on a few angles (the bookkeeping of
    a polar build is no torch work)."""
    quarter = math.pi / 2
    q = np.floor(a / quarter + 1e-12)
    psi = a - q * quarter  # in [0, π/2)
    fold = (psi > math.pi / 4 + 1e-12) & mirror_symmetric
    key = np.round(np.where(fold, quarter - psi, psi) * 1e9)  # equal angles splatted once
    uniq, inverse = np.unique(key, return_inverse=True)
    turns = q.astype(np.int64) % 4
    return uniq / 1e9, inverse.reshape(-1), 2 * turns + fold


_QUARTER_TURNS: dict[int, np.ndarray] = {}


def _quarter_turn_index(K: int) -> np.ndarray:
    """``[8, K·K]``: for ``2·turns + fold``, the flat pixel of the base kernel each pixel of the sector
    kernel takes: the transpose when folded, then ``turns`` quarter turns ``(x, y) → (−y, x)`` on
    ``[row, col]`` (``new[r, c] = old[K−1−c, r]``). Built once per K and process (a few µs)."""
    hit = _QUARTER_TURNS.get(K)
    if hit is None:
        grid = np.arange(K * K, dtype=np.int64).reshape(K, K)
        rows = []
        for turns in range(4):
            for fold in (False, True):
                g = grid.T if fold else grid
                rows.append((g, g.T[:, ::-1], g[::-1, ::-1], g.T[::-1, :])[turns].reshape(-1))
        hit = _QUARTER_TURNS[K] = np.stack(rows)
    return hit


def rotation_clipped(kernels: Tensor, angles: Tensor) -> float:
    """Largest fraction of a kernel's mass outside the disc that fits its ``K × K`` window in every
    rotation (radius K//2 + ½): the mass a rotation can push out of the window (0 for round kernels)."""
    K = kernels.shape[-1]
    d = torch.arange(K, dtype=torch.float64) - K // 2
    y, x = torch.meshgrid(d, d, indexing="ij")
    outside = (x * x + y * y) > (K // 2 + 0.5) ** 2
    k = kernels.detach().abs().to(torch.float64).cpu().reshape(-1, K, K)
    tot = k.sum((-1, -2)).clamp_min(1e-300)
    return float(((k * outside).sum((-1, -2)) / tot).max()) if k.numel() else 0.0


# ---------------------------------------------------------------------------------------------
# rings, sectors and the settings rule
# ---------------------------------------------------------------------------------------------
def ring_pupil_size(spread_px: float, n_radial: int | None = None, n_angular: int | None = None) -> tuple[int, int]:
    """Gauss–Legendre pupil (radii, angles) traced at each ring of a real-ray polar field.

    ``RING_ANGLES_PER_PX`` angles per px of RMS spot radius, a multiple of 4 in
    [``RING_ANGLES_MIN``, ``RING_ANGLES_MAX``], radii half the angles plus one; a given ``n_radial``
    or ``n_angular`` (the field's PSF keywords) wins. Why so many: the rings' rays are splatted as
    traced, and a splatted quadrature's kernel error falls steeply with the ray count (relative L2
    against 240 × 480 rays on the opened double Gauss of docs/field.md, spots of 1–3 px RMS: 0.4–2.4 %
    at 25 × 48, the ray map's count; 0.05–0.4 % at 97 × 192, this rule's; the interpolated map of
    ``real_ray_kernel`` 0.07–0.25 %). At the ray map's count that noise was the polar field's error
    floor there (2e-3 image error from 6 rings on). A ring costs one trace, so the rays are cheap.
    """
    from ..psf.real_rays import coarse_map_size

    if n_angular is None:
        na = min(max(math.ceil(RING_ANGLES_PER_PX * max(spread_px, 0.0)), RING_ANGLES_MIN), RING_ANGLES_MAX)
        na = 4 * math.ceil(na / 4)
    else:
        na = coarse_map_size(0.0, None, n_angular)[1]
    nr = na // 2 + 1 if n_radial is None else coarse_map_size(0.0, n_radial, na)[0]
    return nr, na


def ring_sectors(radii: Tensor, max_sectors: int) -> tuple[int, ...]:
    """Sector count per ring: 1 at the axis, else ``min(max_sectors, max(4, ⌈2π r_i/Δ⌉))`` rounded up
    to a multiple of 4 (``Δ`` the mean ring spacing)."""
    r = radii.to(torch.float64)
    n_r = r.numel()
    spacing = float(r[-1] - r[0]) / max(n_r - 1, 1) if n_r > 1 else 1.0
    cap = max(4, 4 * math.ceil(max_sectors / 4))
    out = []
    for v in r.tolist():
        if v <= 1e-9:
            out.append(1)
            continue
        n = max(4, math.ceil(2 * math.pi * v / max(spacing, 1e-9)))
        out.append(min(cap, 4 * math.ceil(n / 4)))
    return tuple(out)


def corner_radius(image_size: tuple[int, int], axis: tuple[float, float]) -> float:
    """Distance (px) from the axis to the farthest pixel-centre corner of the image."""
    H, W = image_size
    return max(math.hypot(r - axis[0], c - axis[1]) for r in (0, H - 1) for c in (0, W - 1))


@dataclass(frozen=True)
class PolarSettings:
    """What :func:`suggest_polar_settings` chose: ``n_radii``, ``max_sectors``, ``kernel_size`` and why."""

    n_radii: int
    max_sectors: int
    kernel_size: int
    reason: str


def _probe_moments(lens: Any, radii_px: Tensor, pixel_pitch: float, model: str) -> tuple[np.ndarray, ...]:
    """Centroid offset |m| (px), variance v = tr Σ + 1/6 (px²) and anisotropy a = λ₁ − λ₂ at ``(r, 0)``."""
    p = pixel_pitch
    x = radii_px.to(torch.float64) * p
    zero = torch.zeros_like(x)
    if is_prescription(lens) and model in ("real_rays", "diffraction"):
        from ..lenses.raytrace import trace_rays

        with torch.no_grad():
            tr = trace_rays(lens, x, zero, plane="sensor", ray_aiming="real", n_radial=8, n_angular=16)
        w = tr.weight * tr.wavelength_weights[:, None]
        tot = w.sum((-1, -2)).clamp_min(1e-300)
        X, Y = (tr.x - x[:, None, None]) / p, tr.y / p
        mx, my = (w * X).sum((-1, -2)) / tot, (w * Y).sum((-1, -2)) / tot
        dx, dy = X - mx[:, None, None], Y - my[:, None, None]
        sxx, syy = (w * dx * dx).sum((-1, -2)) / tot, (w * dy * dy).sum((-1, -2)) / tot
        sxy = (w * dx * dy).sum((-1, -2)) / tot
    else:
        from ..optics.moments import psf_moments

        base = lens.to_lens() if is_prescription(lens) else lens
        mo = psf_moments(base, x, zero, plane="sensor")
        mx, my = mo.mean_x / p - radii_px.to(torch.float64), mo.mean_y / p
        sxx, syy, sxy = mo.mu20 / p**2, mo.mu02 / p**2, mo.mu11 / p**2
    v = (sxx + syy + 1.0 / 6).numpy()
    a = torch.sqrt((sxx - syy) ** 2 + 4 * sxy**2).numpy()
    m = torch.sqrt(mx**2 + my**2).numpy()
    return m, v, a


def suggest_polar_settings(
    lens: Any, image_size: tuple[int, int] | int, pixel_pitch: float, *, axis: tuple[float, float] | None = None,
    model: str = "gaussian", kernel_size: int | None = None, tolerance: float = 0.1, n_probes: int = 17,
    max_radii: int = 64, max_sectors: int = 64,
) -> PolarSettings:
    """Ring count and sector cap from the PSF moments probed along the radius (module notes).

    Ring spacing Δ: ``(Δ²/8)|∂²v/∂ρ²| ≤ tolerance·v`` and ``(Δ²/8)|∂²|m|/∂ρ²| ≤ 0.25 px``; sectors:
    ``(a + |m|²)(2π/n)²/4 ≤ tolerance·v`` at every probe. ``kernel_size`` is kept (the caller's
    Cartesian rule gives it); only the count of rings and sectors is chosen here.

    The ring bound is that of the hats over radius, the one the Cartesian rule uses, also for the
    default cubic rule, so that ``layout="auto"`` compares the layouts under one criterion. The
    cubic rule's own bound on the moments, ``(Δ³/62.35)|∂³v/∂ρ³|`` (Keys' a = −½ misses a cubic by
    ``t(2t − 1)(t − 1)Δ³f‴/6``), is stated in the reason but not used: the moments are smoother in ρ
    than the kernels. On the opened double Gauss of docs/field.md (96², K = 19) it allows 3 rings,
    interior image error 9.2e-3, above the 2.6e-3 of the 6×6 grid the Cartesian rule suggests; the
    hats' bound gives 5 rings, 1.4e-3.
    """
    size = check_pair("image_size", image_size)
    ax = default_axis(size) if axis is None else (float(axis[0]), float(axis[1]))
    R = corner_radius(size, ax)
    r = torch.linspace(0.0, R, n_probes, dtype=torch.float64)
    m, v, a = _probe_moments(lens, r, float(pixel_pitch), model)
    dr = float(r[1] - r[0]) if n_probes > 1 else 1.0
    d2v = np.abs(np.diff(v, 2)) / dr**2
    d2m = np.abs(np.diff(m, 2)) / dr**2
    lim_v = np.sqrt(8 * tolerance * v[1:-1] / np.maximum(d2v, 1e-300))
    lim_m = np.sqrt(8 * 0.25 / np.maximum(d2m, 1e-300))
    delta = float(min(lim_v.min(), lim_m.min(), R))
    n_r = int(min(max_radii, max(2, math.ceil(R / max(delta, 1e-9)) + 1)))
    # the count the cubic rule's own bound on the moments would allow (docstring): stated, not used
    n_cubic = n_r
    if n_probes > 3:
        d3v = np.abs(np.diff(v, 3)) / dr**3
        d3m = np.abs(np.diff(m, 3)) / dr**3
        lim3 = min(float(np.min(np.cbrt(_KEYS_CUBIC_BOUND * tolerance * v[1:-2] / np.maximum(d3v, 1e-300)))),
                   float(np.min(np.cbrt(_KEYS_CUBIC_BOUND * 0.25 / np.maximum(d3m, 1e-300)))), R)
        n_cubic = int(min(max_radii, max(2, math.ceil(R / max(lim3, 1e-9)) + 1)))
    dphi = np.sqrt(4 * tolerance * v / np.maximum(a + m * m, 1e-300))
    n_phi = int(min(max_sectors, max(4, math.ceil(2 * math.pi / max(float(dphi.min()), 1e-9)))))
    n_phi = 4 * math.ceil(n_phi / 4)
    reason = (f"{n_r} rings (spacing {R / max(n_r - 1, 1):.1f} px ≤ {delta:.1f} px keeps the spot variance of the hats "
              f"over radius within {100 * tolerance:g} % and the centroid within 0.25 px: the Cartesian grid's bound, "
              f"kept for the cubic rule, whose moment bound alone would allow {n_cubic}), up to {n_phi} sectors "
              f"per ring (the azimuthal error (a + |m|²)Δφ²/4 of the covariance within {100 * tolerance:g} % of the "
              f"variance; {n_probes} probes along the radius)")
    return PolarSettings(n_r, n_phi, -1 if kernel_size is None else int(kernel_size), reason)


def is_rotationally_symmetric(lens: Any, axis_centred: bool = True) -> tuple[bool, str]:
    """Whether the polar field's premise holds: a rotationally symmetric lens (a :class:`~svblur.Lens`,
    or a :class:`~svblur.Prescription`, which is centred by construction) with a known axis."""
    if is_prescription(lens):
        if len(getattr(lens, "batch_shape", ())) != 0:
            return False, "a batched prescription (one polar field per lens)"
        if not getattr(lens, "rotationally_symmetric", True):
            return False, "a non-symmetric prescription (frames, mirrors, shapes or apertures): no rotation to use"
        return True, "a prescription of centred surfaces: rotationally symmetric about its axis"
    from ..optics.lens import Lens

    if isinstance(lens, Lens):
        return True, "the Seidel model is rotationally symmetric about its axis"
    return False, f"{type(lens).__name__} is not a svblur lens"


def _octant_count(grid: tuple[int, int]) -> int:
    """Kernels a centred Cartesian grid evaluates with the mirror (+ transpose) symmetry."""
    gy, gx = grid
    ny, nx = -(-gy // 2), -(-gx // 2)
    return ny * (ny + 1) // 2 if gy == gx else ny * nx


def resolve_layout(lens: Any, image_size: tuple[int, int] | int, pixel_pitch: float, layout: str, *,
                   axis: tuple[float, float] | None = None, grid: object = None, model: str | None = None,
                   distortion: str = "warp", tolerance: float = 0.1) -> tuple[str, str]:
    """``"cartesian"`` or ``"polar"`` for ``PSFField(..., layout=layout)``, and why.

    ``"auto"`` takes the polar field for rotationally symmetric optics when no grid is given and its
    suggested ring count (:func:`suggest_polar_settings` at ``tolerance``) is at most half the kernel
    evaluations of the suggested Cartesian grid (its octant); otherwise the Cartesian grid
    (docs/field.md, "The polar field": the polar field's rotation error, ≈ 0.3-1 % per kernel, sets
    its floor, so a small Cartesian grid that already meets the settings is kept).
    """
    layout = check_choice("layout", layout, LAYOUTS)
    if layout != "auto":
        return layout, "given by the caller"
    ok, why = is_rotationally_symmetric(lens)
    if not ok:
        return "cartesian", f"the optics are not rotationally symmetric ({why})"
    if grid is not None:
        return "cartesian", "a grid was given"
    size = check_pair("image_size", image_size)
    if is_prescription(lens):
        from .settings import suggest_real_ray_settings

        g = suggest_real_ray_settings(lens, size, pixel_pitch, axis=axis, distortion=distortion).grid
        model = model or "real_rays"
    else:
        from .settings import suggest_field_settings

        base_model = model if model in ("gaussian", "skew_normal", "rays") else "gaussian"
        g = suggest_field_settings(lens, size, pixel_pitch, model=base_model, axis=axis, distortion=distortion).grid
        model = model or "gaussian"
    n_cart = _octant_count(g)
    pol = suggest_polar_settings(lens, size, pixel_pitch, axis=axis, model=model, tolerance=tolerance)
    if 2 * pol.n_radii <= n_cart:
        return "polar", (f"polar: {pol.n_radii} ring kernels against {n_cart} for the suggested {g[0]}x{g[1]} "
                         f"Cartesian grid; the optics are rotationally symmetric ({why})")
    return "cartesian", (f"cartesian: the suggested {g[0]}x{g[1]} grid evaluates {n_cart} kernels, the polar field "
                         f"would need {pol.n_radii} rings (polar only at half the evaluations or fewer)")


def psf_field_layout(lens: Any, args: tuple, kwargs: dict) -> tuple[str, str]:
    """The layout ``PSFField(lens, *args, **kwargs)`` asks for (its ``layout=`` keyword), resolved."""
    names = ("image_size", "pixel_pitch", "grid", "kernel_size", "model")
    bound = dict(zip(names, args, strict=False))
    bound.update({k: v for k, v in kwargs.items() if k in names})
    return resolve_layout(lens, bound["image_size"], float(bound["pixel_pitch"]), kwargs.get("layout", "cartesian"),
                          axis=kwargs.get("axis"), grid=bound.get("grid"), model=bound.get("model"),
                          distortion=kwargs.get("distortion", "warp"))


def polar_from_psf_field_args(lens: Any, args: tuple, kwargs: dict, reason: str) -> PolarPSFField:
    """``PSFField(lens, image_size, pixel_pitch, grid, kernel_size, model, ..., layout="polar")`` as a polar field."""
    names = ("image_size", "pixel_pitch", "grid", "kernel_size", "model")
    bound = dict(zip(names, args, strict=False))
    kw = dict(kwargs)
    kw.pop("layout", None)
    kw.pop("symmetry", None)  # the polar field has its own (rotational) reduction
    bound.update({k: kw.pop(k) for k in list(kw) if k in names})
    if bound.get("grid") is not None:
        raise ValueError("grid: layout='polar' places rings and sectors, not a grid; pass n_radii= and sectors= "
                         "(or leave both out for the suggestion)")
    bound.pop("grid", None)
    field = PolarPSFField(lens, bound.pop("image_size"), bound.pop("pixel_pitch"), **bound, **kw)
    field.layout_reason = reason
    return field


def _mirrored_ring_trace(lens: Any, sysm: Any, x: Tensor, y: Tensor, ray_aiming: str, quad: tuple[int, int]
                         ) -> tuple[Any, Tensor, Tensor, Tensor]:
    """Real rays of the ring points ``(x, 0)`` (mm, sensor plane) through the ``quad`` Gauss–Legendre pupil
    (:func:`svblur.lenses.raytrace.pupil_grid`), of which only the half ``py ≥ 0`` is traced: the spot of a
    rotationally symmetric lens at ``(x, 0)`` is mirror-symmetric about the x axis, so the rays of
    ``py > 0`` are mirrored (``y → −y``; the grid's angles are symmetric for an angle count that is a
    multiple of 4) and the weights renormalised per wavelength. Aiming tolerance and vignetting factors as
    :func:`svblur.psf.real_rays.real_ray_kernel`'s rays. Returns the half trace (its ``lost``,
    ``wavelength_weights``) and the full spot's ``x, y, weight`` ``[m, W, R]``."""
    from .._constants import AIM_TOLERANCE
    from ..lenses.raytrace import pupil_grid, trace_rays
    from ..lenses.vignetting import apply_vignetting

    px, py, pw = pupil_grid(*quad)
    eps = 1e-12
    keep = py >= -eps
    px, py, pw = px[keep], py[keep], pw[keep]
    # spots only (as real_ray_kernel's rays): the spots, weights and losses of the full trace, without the
    # reference sphere and OPD that a spot kernel does not read
    tr = apply_vignetting(lens, trace_rays(sysm, x, y, plane="sensor", ray_aiming=ray_aiming,
                                           pupil=(px, py, pw), aim_tolerance=AIM_TOLERANCE,
                                           reference_sphere=False))
    upper = py > eps  # mirrored; the rays on the axis (py = 0) count once
    rx = torch.cat([tr.x, tr.x[..., upper]], -1)
    ry = torch.cat([tr.y, -tr.y[..., upper]], -1)
    rw = torch.cat([tr.weight, tr.weight[..., upper]], -1)
    tot = rw.sum(-1, keepdim=True)
    tot = torch.where(tot > 0, tot, torch.ones_like(tot))
    return tr, rx, ry, (rw / tot if records_graph(rw) else rw.div_(tot))


_RING_BASE: list[type] = []


def _ring_base_class() -> type:
    """A :class:`svblur.PSFField` whose one node evaluates no real-ray kernel (zeros): the polar field's base
    for real rays, which keeps the kernel size rule, the channels and the warp, while the ring trace
    (:meth:`PolarPSFField._real_spot_terms`) includes the axis: one trace per field, not two."""
    if not _RING_BASE:
        from .field import PSFField

        class _RingBase(PSFField):
            def _compute_real(self, qx: Tensor, qy: Tensor, spectra: list[Any]) -> tuple[Tensor, float]:
                K = self.kernel_size
                shape = (len(spectra),) if self.channels is not None else ()
                return torch.zeros(shape + (qx.numel(), K, K), dtype=self.dtype), 0.0

        _RING_BASE.append(_RingBase)
    return _RING_BASE[0]


# ---------------------------------------------------------------------------------------------
# the field
# ---------------------------------------------------------------------------------------------
class PolarPSFField:
    """Kernels at ``n_r`` radii along +x, rotated to the sectors of their ring (module notes).

    Parameters
    ----------
    lens : Lens or Prescription
        Rotationally symmetric optics (any :class:`~svblur.Lens` batch shape; one prescription).
    image_size : (H, W) or int
    pixel_pitch : float
        Pixel pitch (mm).
    n_radii : int, optional
        Number of rings, equally spaced from the axis (r = 0) to the farthest image corner;
        suggested (:func:`suggest_polar_settings`) when not given. At least 2.
    sectors : int or sequence of int, optional
        The sector cap of :func:`ring_sectors` (int), or one count per ring; suggested when not given.
    kernel_size : int, optional
        K; suggested by the Cartesian rule (:class:`svblur.PSFField`'s) when not given.
    model : str, optional
        As for :class:`svblur.PSFField` (default ``"gaussian"`` for a Lens, ``"real_rays"`` for a prescription).
    axis, distortion, dtype, device, **kwargs
        As for :class:`svblur.PSFField` (``channels=``, ``ray_aiming=`` for a prescription; PSF keywords).
    tolerance : float
        Of the settings rule (when ``n_radii`` or ``sectors`` is not given).
    rotation_supersample : int, optional
        For the models whose kernels are images (Gaussian, skew-normal, Seidel rays, diffraction): the
        ring kernels are evaluated this many times finer than the pixels and rotated on that grid
        (:func:`rotate_kernels`): a pixel-integrated kernel of a few pixels cannot be rotated without
        its sub-pixel shape. Default 4 for the closed-form models (cheap) and for K ≤ 16, else 2 (a
        kernel s times finer costs about s² as much; measured in docs/field.md). Not used by a
        prescription's ``real_rays`` kernels: their rays are rotated before they are splatted
        (:func:`rotated_spot_kernels`, exact, one trace per ring).
    radii : sequence of float, optional
        The ring radii (px from the axis, ascending, ≥ 0) instead of ``n_radii`` equally spaced ones;
        the kernels are constant beyond the first and last rings.
    radius_power : float
        Ring ``i`` of ``n_radii`` at ``R (i/(n_radii − 1))^radius_power`` (``R`` the farthest corner).
    radial : {"cubic", "linear"}
        The interpolation over radius (:mod:`svblur.operator.polar`): Keys' cubic convolution (default:
        2.5-4× lower error than the hats at 4-6 rings on the real-ray lenses of docs/field.md, up to
        eight terms per pixel, small negative weights) or the hat functions (four terms, non-negative).

    Attributes
    ----------
    ring_kernels : Tensor ``batch + (n_r, K, K)``: the kernels evaluated at ``(r_i, 0)``.
    kernels : Tensor ``batch + (n_terms, K, K)``: the rotated term kernels the operator uses.
    layout : :class:`~svblur.operator.polar.PolarLayout`
    radii : Tensor ``[n_r]`` (px); n_kernels_computed : int (kernel evaluations per channel)
    rotation_clipped : float (fraction of mass the rotation put on the window border, at most)
    """

    def __init__(
        self,
        lens: Any,
        image_size: tuple[int, int] | int,
        pixel_pitch: float,
        n_radii: int | None = None,
        sectors: int | tuple[int, ...] | list[int] | None = None,
        kernel_size: int | None = None,
        model: str | None = None,
        *,
        axis: tuple[float, float] | None = None,
        distortion: str = "warp",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        tolerance: float = 0.1,
        rotation_supersample: int | None = None,
        radii: Tensor | list[float] | None = None,
        radius_power: float = 1.0,
        radial: str = "cubic",
        **kwargs: Any,
    ) -> None:
        from .field import PSFField  # one field class builds the kernels and the warp

        t0 = time.perf_counter()
        ok, why = is_rotationally_symmetric(lens)
        if not ok:
            raise ValueError(f"lens: a polar field needs rotationally symmetric optics, got {why}")
        self.image_size = check_pair("image_size", image_size)
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        tolerance = require_finite_float("tolerance", tolerance, positive=True)
        prescription = is_prescription(lens)
        if model is None:
            model = "real_rays" if prescription else "gaussian"
        if n_radii is not None and (not isinstance(n_radii, int) or isinstance(n_radii, bool) or n_radii < 2):
            raise ValueError(f"n_radii must be an int >= 2 (rings from the axis to the corner), got {n_radii!r}")
        if sectors is not None and not isinstance(sectors, int) and not isinstance(sectors, (tuple, list)):
            raise TypeError(f"sectors must be an int, a sequence of ints or None, got {type(sectors).__name__}")
        if isinstance(sectors, int) and sectors < 1:
            raise ValueError(f"sectors must be >= 1, got {sectors}")
        self._channels_response = kwargs.get("channels")
        # the base field: one node (grid 1x1) gives the kernel size rule, the kernel machinery and the warp
        # (for real rays it evaluates no kernel: the ring trace below includes the axis)
        base_cls = _ring_base_class() if prescription and model == "real_rays" else PSFField
        self._base = base_cls(lens, self.image_size, self.pixel_pitch, grid=(1, 1), kernel_size=kernel_size,
                              model=model, axis=axis, distortion=distortion, dtype=dtype, device=device,
                              symmetry="none", **kwargs)
        b = self._base
        self.lens, self.model, self.axis, self.distortion = b.lens, b.model, b.axis, b.distortion
        self.dtype, self.kernel_size = dtype, b.kernel_size
        self.channels = getattr(b, "channels", None)
        R = corner_radius(self.image_size, self.axis)
        self.settings: PolarSettings | None = None
        if (n_radii is None and radii is None) or sectors is None:
            self.settings = suggest_polar_settings(lens, self.image_size, self.pixel_pitch, axis=self.axis,
                                                   model=self.model, kernel_size=self.kernel_size,
                                                   tolerance=tolerance)
        n_r = n_radii if n_radii is not None else (0 if radii is not None else self.settings.n_radii)  # type: ignore[union-attr]
        cap = sectors if sectors is not None else self.settings.max_sectors  # type: ignore[union-attr]
        if radii is not None:  # any ascending radii (polar_layout checks them); constant beyond the end rings
            self.radii = torch.as_tensor(radii, dtype=torch.float64).reshape(-1).clone()
            if self.radii.numel() < 1 or not bool(torch.isfinite(self.radii).all()) or float(self.radii.min()) < 0:
                raise ValueError(f"radii must be finite radii >= 0 px (the farthest corner is at {R:.2f} px), "
                                 f"got {self.radii.tolist()}")
            n_r = self.radii.numel()
        else:
            self.radii = R * (torch.linspace(0.0, 1.0, n_r, dtype=torch.float64) ** radius_power)
        per_ring = ring_sectors(self.radii, cap) if isinstance(cap, int) else tuple(int(s) for s in cap)
        self.layout: PolarLayout = polar_layout(self.radii, per_ring, radial=radial)

        # kernels along +x, sampled `rotation_supersample` times finer so that the rotation resolves them;
        # ring 0 (r = 0, one sector: the on-axis PSF of a symmetric lens needs no rotation) is the base node
        if rotation_supersample is None:  # a fine kernel costs ~s² as much: 4 where cheap or small, else 2
            rotation_supersample = 4 if self.model in ("gaussian", "skew_normal") or self.kernel_size <= 16 else 2
        if not isinstance(rotation_supersample, int) or isinstance(rotation_supersample, bool):
            raise TypeError(f"rotation_supersample must be an int, got {type(rotation_supersample).__name__}")
        self.rotation_supersample = rotation_supersample
        if self.rotation_supersample < 1:
            raise ValueError(f"rotation_supersample must be an int >= 1, got {rotation_supersample!r}")
        # real-ray kernels are splatted points: rotating the rays is exact and needs no finer kernel; a
        # Gaussian kernel is its mean and covariance: rotating those (R m, R Σ Rᵀ) is exact too
        self._spot_rotation = bool(b._real) and self.model == "real_rays"
        choice = getattr(b, "model_choice", None)
        resolved = ("diffraction" if choice.model == "mixed" else choice.model) if choice is not None else b.model
        self._moment_rotation = not b._real and resolved == "gaussian"
        base_traced = not (self._spot_rotation and isinstance(b, _ring_base_class()))
        centred = base_traced and b._centred and float(self.radii[0]) == 0.0
        angles = self.layout.angles()
        rings = self.layout.ring_of_term()
        first = 1 if centred else 0
        parts, ring_parts = [], []
        if centred:  # ring 0 is the axis (one sector): the base node's kernel
            k0 = b.kernels[..., 0, :, :, :]  # batch + (1, K, K)
            parts.append(k0)
            ring_parts.append(k0)
        self.rotation = "spots" if self._spot_rotation else "moments" if self._moment_rotation else "resampled"
        if self._spot_rotation or self._moment_rotation:  # exact rotations: rays, or Gaussian moments
            make = self._real_spot_terms if self._spot_rotation else self._gaussian_terms
            terms, ring0 = make(self.radii[first:], angles, rings, first)
            parts.append(terms)
            ring_parts.append(ring0)
        else:
            fine = self._evaluate_fine(self.radii[first:])
            sub = self.rotation_supersample
            for i in range(first, n_r):
                f_i = fine[..., i - first, :, :]
                parts.append(rotate_kernels(f_i, angles[rings == i], supersample=sub))
                ring_parts.append((F_nn.avg_pool2d(f_i.reshape(-1, 1, sub * self.kernel_size,
                                                               sub * self.kernel_size), sub) * sub * sub
                                   ).reshape(f_i.shape[:-2] + (1, self.kernel_size, self.kernel_size)))
        out_dev = b.kernels.device
        self.kernels = torch.cat([t.to(out_dev, self.dtype) for t in parts], dim=-3)
        self.ring_kernels = torch.cat([t.to(out_dev, self.dtype) for t in ring_parts], dim=-3)
        # the base node is ring 0 on a centred axis, else one evaluation more (none for real rays: not traced)
        self.n_kernels_computed = n_r if centred or not base_traced else n_r + 1
        # exact spot rotation keeps every ray that lands in the window; resampling can push mass out
        self.rotation_clipped = (0.0 if self._spot_rotation or self._moment_rotation
                                 else rotation_clipped(self.ring_kernels, angles))
        self.layout_reason = "PolarPSFField"
        self.build_time_s = time.perf_counter() - t0
        self._operators: dict[str, PolarBlur] = {}

    def _real_spot_terms(self, radii: Tensor, angles: Tensor, rings: Tensor, first: int) -> tuple[Tensor, Tensor]:
        """Term kernels ``batch + (n_terms − first, K, K)`` of the rings at ``radii`` and their unrotated ring
        kernels ``batch + (m, K, K)``: one real-ray trace at ``(r_i, 0)`` per ring (all rings and each channel's
        spectrum in one call), the ray offsets rotated to every sector of the ring and splatted
        (:func:`rotated_spot_kernels`). Pupil: Gauss–Legendre radii × angles, :func:`ring_pupil_size` of the
        widest spot (64 angles per px of RMS radius, 33 × 64 to 129 × 256; traced once at the smallest, again
        if the widest spot asks for more), splatted as traced: no interpolated ray map, so the count is what
        keeps the ray noise below the interpolation error (docs/field.md, "The polar field")."""
        from ..lenses.raytrace import ray_system
        from ..psf.real_rays import check_lost_light
        from .real_rays import resolve_channels

        b = self._base
        p, K = self.pixel_pitch, self.kernel_size
        _, spectra = resolve_channels(self._channels_response)
        qx = radii.to(torch.float64)
        sx, sy = b.source_points(qx, torch.zeros_like(qx))
        given = {k: b.psf_kwargs[k] for k in ("n_radial", "n_angular") if k in b.psf_kwargs}
        supersample = b.psf_kwargs.get("supersample")
        terms_c, ring_c = [], []
        for spec in spectra:
            if spec is None:  # the lens's own spectrum
                sysm = ray_system(self.lens)
            else:  # one channel: its wavelengths and weights (resolve_channels validated them)
                wl, ww = (torch.as_tensor(t, dtype=torch.float64).reshape(-1) for t in spec)
                sysm = ray_system(self.lens, wl)._replace(wavelength_weights=ww / ww.sum())
            quad = ring_pupil_size(0.0, given.get("n_radial"), given.get("n_angular"))
            for _ in range(2):  # the minimum pupil first; again with more rays if the widest spot asks for them
                tr, rx, ry, rw = _mirrored_ring_trace(self.lens, sysm, sx * p, sy * p, b.ray_aiming, quad)
                if records_graph(rx, ry, rw):
                    w = rw * tr.wavelength_weights[..., None]  # [m, W, R]
                    dx = (rx - qx[:, None, None] * p) / p
                    dy = ry / p
                else:  # the same operations over the trace's own arrays (a first build faults in fewer pages)
                    w = rw.mul_(tr.wavelength_weights[..., None])
                    dx = rx.sub_(qx[:, None, None] * p).div_(p)
                    dy = ry.div_(p)
                tot = w.sum((-1, -2)).clamp_min(1e-300)
                with torch.no_grad():  # a number for the pupil's size; its squares and sums in place (the
                    # same values: a first build faults in each [m, W, R] temporary's pages, issue 21 item 3)
                    mx, my = (w * dx).sum((-1, -2)) / tot, (w * dy).sum((-1, -2)) / tot
                    sq = (dx - mx[:, None, None]).pow_(2)
                    sq.add_((dy - my[:, None, None]).pow_(2)).mul_(w)
                    var = sq.sum((-1, -2)) / tot
                    del sq
                spread = float(var.clamp_min(0).sqrt().max()) if var.numel() else 0.0
                need = ring_pupil_size(spread, given.get("n_radial"), given.get("n_angular"))
                if need[0] <= quad[0] and need[1] <= quad[1]:
                    break
                quad = need
            lost = (tr.lost * tr.wavelength_weights).sum(-1)
            check_lost_light(ray_system(self.lens), sx * p, sy * p, lost.detach(), plane="sensor",
                             ray_aiming=b.ray_aiming, what="real_rays")
            dxf, dyf, wf = dx.flatten(-2), dy.flatten(-2), w.flatten(-2)
            per_ring = []
            for i in range(radii.numel()):
                per_ring.append(rotated_spot_kernels(dxf[i], dyf[i], wf[i], angles[rings == i + first], K,
                                                     supersample=supersample, mirror_symmetric=True))
            terms_c.append(torch.cat(per_ring, 0))
            ring_c.append(torch.stack([t[0] for t in per_ring], 0))  # sector 0 is the angle 0
        terms = torch.stack(terms_c, 0) if b.channels is not None else terms_c[0]
        ring = torch.stack(ring_c, 0) if b.channels is not None else ring_c[0]
        return terms, ring

    def _gaussian_terms(self, radii: Tensor, angles: Tensor, rings: Tensor, first: int) -> tuple[Tensor, Tensor]:
        """Gaussian term kernels ``batch + (n_terms − first, K, K)`` and ring kernels ``batch + (m, K, K)``: the
        model's centroid offset and floored covariance (px) at ``(r_i, 0)`` (one ``psf_kernel`` call for all
        rings), rotated exactly (``R m``, ``R Σ Rᵀ``) and rendered by :func:`svblur.psf.gaussian_kernel` (the
        renderer ``psf_kernel`` uses): each sector kernel is the kernel at its rotated point, no resampling."""
        from ..psf.gaussian import gaussian_kernel
        from ..psf.kernel import psf_kernel

        b = self._base
        p, K = self.pixel_pitch, self.kernel_size
        dev = b.device if b.device is not None else b.lens.E.device
        qx = radii.to(torch.float64).to(dev)
        qy = torch.zeros_like(qx)
        lens_e, sxp, syp = self._lens_source_px(qx, qy, dev)
        shape = torch.broadcast_shapes(sxp.shape, qx.shape)
        center = (torch.broadcast_to(qx * p, shape), torch.broadcast_to(qy * p, shape))
        ring, info = psf_kernel(lens_e, sxp * p, syp * p, p, K, model="gaussian", center=center, plane="sensor",
                                dtype=torch.float64, return_info=True, **b.psf_kwargs)
        lead = tuple(b.lens.batch_shape)
        assert info.mean_px is not None and info.cov_px is not None  # the Gaussian model reports both
        mean = torch.broadcast_to(info.mean_px, lead + (qx.numel(), 2))
        cov = torch.broadcast_to(info.cov_px, lead + (qx.numel(), 2, 2))
        ring = torch.broadcast_to(ring, lead + (qx.numel(), K, K))
        ring_of = (rings[rings >= first] - first).to(dev)
        a = angles[rings >= first].to(dev)
        c, sn = torch.cos(a), torch.sin(a)
        rot = torch.stack([torch.stack([c, -sn], -1), torch.stack([sn, c], -1)], -2)  # [n, 2, 2]
        m_t = (rot @ mean[..., ring_of, :, None])[..., 0]
        cov_t = rot @ cov[..., ring_of, :, :] @ rot.transpose(-1, -2)
        terms = gaussian_kernel(m_t, 0.5 * (cov_t + cov_t.transpose(-1, -2)), K,
                                supersample=b.psf_kwargs.get("supersample"))
        return terms, ring

    def _lens_source_px(self, qx: Tensor, qy: Tensor, dev: torch.device) -> tuple[Any, Tensor, Tensor]:
        """The base field's lens with a trailing node axis, and the source points (px) whose image is
        ``(qx, qy)``: the Seidel cubic map's inverse when the field warps, else the points themselves."""
        from ._geometry import undistort

        b = self._base
        lens_e = b.lens.reshape(tuple(b.lens.batch_shape) + (1,))
        if b.distortion == "warp" and not b._warp_is_identity:
            k_e = b.distortion_coefficient.to(dev).reshape(tuple(b.lens.batch_shape) + (1,))
            sxp, syp = undistort(k_e, qx, qy)
            return lens_e, sxp, syp
        return lens_e, qx, qy

    def _evaluate_fine(self, radii: Tensor) -> Tensor:
        """Kernels ``batch + (m, sK, sK)`` at ``(r, 0)`` (px from the axis), at pitch ``p/s``, the centre of
        output pixel K//2 on the chief ray's point (docs: :func:`rotate_kernels`, ``supersample``)."""
        b = self._base
        p, s, K = self.pixel_pitch, self.rotation_supersample, self.kernel_size
        qx = radii.to(torch.float64)
        qy = torch.zeros_like(qx)
        shift = p / (2 * s) if s % 2 == 0 else 0.0  # an even s puts the output pixel centre between fine pixels
        if qx.numel() == 0:
            return torch.zeros(tuple(b.kernels.shape[:-4]) + (0, s * K, s * K), dtype=self.dtype)
        if b._real:  # a prescription with a real-lens model: traced through the real lens
            from ..psf.real_pupil import prescription_diffraction_kernel
            from ..psf.real_rays import real_ray_kernel
            from .real_rays import resolve_channels

            _, spectra = resolve_channels(self._channels_response)
            sx, sy = b.source_points(qx, qy)
            kw = {k: v for k, v in b.psf_kwargs.items() if k in ("n_radial", "n_angular")}
            fn = prescription_diffraction_kernel if self.model == "diffraction" else real_ray_kernel
            if fn is real_ray_kernel:
                kw["supersample"] = max(1, 4 // s)  # the splat's sub-pixel grid, already s times finer
            out = [fn(self.lens, sx * p, sy * p, p / s, s * K, center=(qx * p + shift, qy * p + shift),
                      plane="sensor", ray_aiming=b.ray_aiming, spectrum=spec, dtype=torch.float64, **kw)
                   for spec in spectra]
            kern = torch.stack(out, 0) if b.channels is not None else out[0]
            return kern if b.device is None else kern.to(b.device)
        from ..psf.kernel import psf_kernel

        dev = b.device if b.device is not None else b.lens.E.device
        qx, qy = qx.to(dev), qy.to(dev)
        lens_e, sxp, syp = self._lens_source_px(qx, qy, dev)
        shape = torch.broadcast_shapes(sxp.shape, qx.shape)
        center = (torch.broadcast_to(qx * p + shift, shape), torch.broadcast_to(qy * p + shift, shape))
        model = b.model
        choice = getattr(b, "model_choice", None)
        if choice is not None:
            model = "diffraction" if choice.model == "mixed" else choice.model
        kern = psf_kernel(lens_e, sxp * p, syp * p, p / s, s * K, model=model, center=center, plane="sensor",
                          dtype=torch.float64, **b.psf_kwargs)
        return torch.broadcast_to(kern, tuple(b.lens.batch_shape) + (qx.numel(), s * K, s * K))

    # -- operator -------------------------------------------------------------------------------
    def warp(self, x: Tensor, boundary: str = "zero") -> Tensor:
        """The distortion remap of the base field (:meth:`svblur.PSFField.warp`)."""
        return self._base.warp(x, boundary=boundary)

    def operator(self, boundary: str = "zero", **kw: Any) -> PolarBlur:
        """The blur as a :class:`~svblur.operator.polar.PolarBlur` over the rotated kernels."""
        return PolarBlur(self.kernels, self.layout, self.image_size, axis=self.axis, boundary=boundary, **kw)

    def apply(self, x: Tensor, boundary: str = "zero", **operator_kwargs: Any) -> Tensor:
        """Warp (distortion) then blur: the image the lens forms of scene ``x``."""
        check_choice("boundary", boundary, ("zero", "reflect", "replicate", "circular"))
        key = repr((boundary, sorted(operator_kwargs.items())))
        op = self._operators.get(key)
        if op is None:
            op = self._operators[key] = self.operator(boundary=boundary, **operator_kwargs)
        return op(self.warp(x, boundary=boundary))

    def explain(self) -> str:
        H, W = self.image_size
        lines = [
            f"PolarPSFField: {self.model} kernels at {len(self.layout.radii)} radii (0 to "
            f"{self.layout.radii[-1]:.1f} px from the axis), rotated to {self.layout.n_terms} sector kernels "
            f"(sectors per ring {list(self.layout.sectors)}), K={self.kernel_size}, for a {H}x{W} image at pixel "
            f"pitch {self.pixel_pitch * 1000:.4g} µm",
            f"  optical axis at pixel (row {self.axis[0]:.1f}, col {self.axis[1]:.1f})",
            f"  layout: {self.layout_reason}",
            f"  settings: {self.settings.reason if self.settings is not None else 'rings and sectors given'}",
            f"  {self.layout.radial} interpolation over radius; sector kernels by "
            + {"spots": "rotating the traced rays before splatting (exact)",
               "moments": "rotating the Gaussian's mean and covariance (exact)",
               "resampled": f"resampling {self.rotation_supersample}x finer kernels (rotation puts at most "
                            f"{self.rotation_clipped:.2g} of a kernel's mass on the window border)"}[self.rotation],
            f"  {self.n_kernels_computed} kernel evaluations per channel; built in {self.build_time_s * 1000:.1f} ms",
        ]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"PolarPSFField(model={self.model!r}, image_size={self.image_size}, radii={len(self.layout.radii)}, "
                f"terms={self.layout.n_terms}, kernel_size={self.kernel_size})")
