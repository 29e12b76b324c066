"""The exit pupil of the paper's :class:`~svblur.optics.Lens`: the Hopkins third-order wavefront.

Its gradient is the model's ray map (docs/model.md §2.2, docs/diffraction.md); see
:mod:`svblur.psf.diffraction` for the formula and its Seidel coefficients.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import Number, as_float64, check_choice, check_finite, check_positive_int
from .._quadrature import gauss_legendre
from ..optics.lens import Lens
from ._czt import pupil_coordinates
from .pupil_transform import Pupil

__all__ = ["lens_pupil", "lens_wavefront"]


def _check_lens(lens: object) -> Lens:
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    return lens



# ----------------------------------------------------------------------------- pupil of a Lens
def _disk_amplitude(u: Tensor) -> Tensor:
    """Grey-edge disk: the fraction of each cell inside |u| ≤ 1 (signed-distance ramp, one cell wide)."""
    du = 2.0 / u.numel()
    r = torch.sqrt(u[None, :] ** 2 + u[:, None] ** 2)
    return ((1.0 - r) / du + 0.5).clamp(0.0, 1.0)


def _slope_and_paraxial(lens: Lens, xt: Tensor, yt: Tensor, plane: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """θ = M x*/Z1 and the paraxial sensor point, as in :func:`svblur.trace.ray_map`."""
    M = lens.pupil_magnification
    if plane == "focused":
        return M * xt / lens.z1, M * yt / lens.z1, lens.ratio * xt, lens.ratio * yt
    return M * xt / lens.z2, M * yt / lens.z2, xt, yt


def lens_wavefront(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    ux: Tensor,
    uy: Tensor,
    *,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
) -> Tensor:
    """The wavefront W (mm) of a :class:`Lens` at normalised exit-pupil points ``(ux, uy)``.

    ``W(u) = W_Seidel(Ru, θ) + (MR)²|u|²(1/Z1 − 1/Z2)/2 + MR u·(c − x_par)/Z2`` with
    ``W_Seidel(ρ, θ) = −B|ρ|⁴/4 + F|ρ|²(ρ·θ) − C(ρ·θ)² − D|θ|²|ρ|²/2 + E|θ|²(ρ·θ)`` (whose
    −∇_ρ is the Born & Wolf ray error Δ, docs/model.md §2.1–2.2), θ = M x*/Z1, x_par the
    paraxial sensor point and c the kernel centre (default x_par). Its ray error
    ``−∇_u W / (MR/Z2)`` is the model's ray map minus c (docs/diffraction.md).

    Shapes: the field batch ``broadcast(lens.batch_shape, x, y, center)`` plus the trailing
    dimensions of ``ux``/``uy`` (which broadcast with each other). Differentiable in all inputs.
    """
    c, shape = _wavefront_coefficients(_check_lens(lens), x, y, center, plane)
    nd = torch.broadcast_shapes(ux.shape, uy.shape)
    basis = _monomial_basis(ux.to(torch.float64).expand(nd), uy.to(torch.float64).expand(nd))
    return (c.reshape(-1, 9) @ basis.reshape(-1, 9).T).reshape(shape + nd)


def _monomial_basis(ux: Tensor, uy: Tensor) -> Tensor:
    """The nine pupil monomials of :func:`lens_wavefront` at the points (ux, uy): ``[..., 9]``."""
    uu = ux * ux + uy * uy
    return torch.stack((uu * uu, uu, uu * ux, uu * uy, ux * ux, ux * uy, uy * uy, ux, uy), -1)


_GRID_BASES: dict[tuple[int, torch.device], tuple[Tensor, Tensor, Tensor]] = {}


def _grid_basis(n: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """The cell centres u ``[n]``, the monomials on the n×n grid ``[n·n, 9]`` and the grey-edge disk
    ``[n, n]`` (:func:`_disk_amplitude`), built once per n and device (issue 23: they do not depend on
    the lens). Shared read-only: callers only read them (or expand them)."""
    key = (n, torch.device(device))
    hit = _GRID_BASES.get(key)
    if hit is None:
        u = pupil_coordinates(n, device=device)
        if len(_GRID_BASES) >= 16:
            _GRID_BASES.pop(next(iter(_GRID_BASES)))
        hit = (u, _monomial_basis(u[None, :].expand(n, n), u[:, None].expand(n, n)).reshape(-1, 9), _disk_amplitude(u))
        _GRID_BASES[key] = hit
    return hit


#: The points of the geometric reach (an interior quadrature of 6 × 24 and 48 rim points of the unit
#: pupil) and the u-gradients of the nine monomials there, by device: ``(∂/∂u_x, ∂/∂u_y)`` ``[120, 9]``.
_REACH_BASES: dict[torch.device, tuple[Tensor, Tensor]] = {}


def _reach_basis(device: torch.device) -> tuple[Tensor, Tensor]:
    """The monomial gradients at the reach points (:func:`_ray_reach`), built once per device."""
    key = torch.device(device)
    hit = _REACH_BASES.get(key)
    if hit is None:
        # svblur.trace.pupil_quadrature(1, 6, 24)'s nodes (from the shared rule: no numpy.polynomial import)
        xi, _ = gauss_legendre(6)
        r01 = torch.as_tensor((xi + 1.0) / 2.0, dtype=torch.float64, device=device)
        ang = (torch.arange(24, dtype=torch.float64, device=device)[None, :] + 0.5) * (2.0 * math.pi / 24)
        px, py = (r01[:, None] * torch.cos(ang)).reshape(-1), (r01[:, None] * torch.sin(ang)).reshape(-1)
        phi = torch.arange(48, dtype=torch.float64, device=device) * (2 * math.pi / 48)
        ux, uy = torch.cat((px, torch.cos(phi))), torch.cat((py, torch.sin(phi)))
        uu, zero, one_ = ux * ux + uy * uy, torch.zeros_like(ux), torch.ones_like(ux)
        # the nine monomials of _monomial_basis: |u|⁴, |u|², |u|²u_x, |u|²u_y, u_x², u_x u_y, u_y², u_x, u_y
        gx = torch.stack((4 * uu * ux, 2 * ux, uu + 2 * ux * ux, 2 * ux * uy, 2 * ux, uy, zero, one_, zero), -1)
        gy = torch.stack((4 * uu * uy, 2 * uy, 2 * ux * uy, uu + 2 * uy * uy, zero, ux, 2 * uy, zero, one_), -1)
        hit = (gx, gy)
        _REACH_BASES[key] = hit
    return hit


def _wavefront_coefficients(lens: Lens, x: Number | Tensor, y: Number | Tensor,
                            center: tuple[Number | Tensor, Number | Tensor] | None,
                            plane: str) -> tuple[Tensor, torch.Size]:
    """The coefficients ``shape + (9,)`` of :func:`lens_wavefront` on the monomials of :func:`_monomial_basis`."""
    check_choice("plane", plane, ("focused", "sensor"))
    dev = lens.device
    xt = check_finite("x", as_float64("x", x, device=dev))
    yt = check_finite("y", as_float64("y", y, device=dev))
    thx, thy, parx, pary = _slope_and_paraxial(lens, xt, yt, plane)
    if center is None:
        cx, cy = parx, pary
    else:
        if not isinstance(center, (tuple, list)) or len(center) != 2:
            raise TypeError(f"center must be a pair (cx, cy) in mm, got {center!r}")
        cx = check_finite("center[0]", as_float64("center[0]", center[0], device=dev))
        cy = check_finite("center[1]", as_float64("center[1]", center[1], device=dev))
    return _coefficients(lens, xt, yt, cx, cy, parx, pary, thx, thy)


def _coefficients(lens: Lens, xt: Tensor, yt: Tensor, cx: Tensor | None, cy: Tensor | None, *par_slope: Tensor,
                  plane: str = "focused") -> tuple[Tensor, torch.Size]:
    """:func:`_wavefront_coefficients` of checked float64 field points and centre (None: the paraxial
    point); ``par_slope`` = (parx, pary, thx, thy) when the caller has them, else from ``plane``."""
    if not par_slope:
        fast = _scalar_coefficients(lens, xt, yt, cx, cy, plane)
        if fast is not None:
            return fast, torch.Size(())
    if par_slope:
        parx, pary, thx, thy = par_slope
    else:
        thx, thy, parx, pary = _slope_and_paraxial(lens, xt, yt, plane)
    if cx is None or cy is None:
        cx, cy = parx, pary
    f = lens.fields()
    R, M, Z2 = f["aperture_radius"], f["pupil_magnification"], f["z2"]
    tt = thx * thx + thy * thy
    R2, R3 = R * R, R * R * R
    tilt = M * R / Z2
    dcx, dcy = cx - parx, cy - pary
    coef = [
        -f["B"] * R2 * R2 / 4,                                                  # |u|⁴
        -f["D"] * R2 * tt / 2 + (M * R) ** 2 / 2 * (1.0 / f["z1"] - 1.0 / Z2),  # |u|²: W220 and W020
        f["F"] * R3 * thx, f["F"] * R3 * thy,                                   # |u|²(u·θ): W131
        -f["C"] * R2 * thx * thx, -2 * f["C"] * R2 * thx * thy, -f["C"] * R2 * thy * thy,  # (u·θ)²: W222
        f["E"] * R * tt * thx + tilt * dcx, f["E"] * R * tt * thy + tilt * dcy,  # u: W311 and the tilt
    ]
    shape = torch.broadcast_shapes(*(c.shape for c in coef))
    return torch.stack([t.expand(shape) for t in coef], -1), shape


def _scalar_coefficients(lens: Lens, xt: Tensor, yt: Tensor, cx: Tensor | None, cy: Tensor | None,
                         plane: str) -> Tensor | None:
    """:func:`_coefficients` of one unbatched lens and field point without a graph, in Python floats.

    The same float64 operations in the same order as the tensor path (IEEE double either way, so the
    same bits), read with one ``tolist`` and returned as one tensor ``[9]``: a single kernel otherwise
    pays some forty scalar tensor operations for nine numbers (issue 23). None when anything is batched
    or records a graph (the tensor path then keeps the gradients).
    """
    ts = [getattr(lens, name) for name in _FAST_FIELDS] + [xt, yt] + ([] if cx is None or cy is None else [cx, cy])
    if any(t.ndim != 0 or t.requires_grad or t.dtype != torch.float64 for t in ts):
        return None
    vals = torch.stack(ts).tolist()
    B, C, D, E, F, R, M, z1, Z2, x, y = vals[:11]
    try:
        if plane == "focused":  # _slope_and_paraxial
            thx, thy, ratio = M * x / z1, M * y / z1, Z2 / z1
            parx, pary = ratio * x, ratio * y
        else:
            thx, thy, parx, pary = M * x / Z2, M * y / Z2, x, y
        cxv, cyv = (parx, pary) if len(vals) == 11 else (vals[11], vals[12])
        tt = thx * thx + thy * thy
        R2, R3 = R * R, R * R * R
        tilt = M * R / Z2
        dcx, dcy = cxv - parx, cyv - pary
        coef = [
            -B * R2 * R2 / 4,
            -D * R2 * tt / 2 + (M * R) ** 2 / 2 * (1.0 / z1 - 1.0 / Z2),
            F * R3 * thx, F * R3 * thy,
            -C * R2 * thx * thx, -2 * C * R2 * thx * thy, -C * R2 * thy * thy,
            E * R * tt * thx + tilt * dcx, E * R * tt * thy + tilt * dcy,
        ]
    except ZeroDivisionError:  # torch gives ±inf there: let the tensor path say so
        return None
    return torch.tensor(coef, dtype=torch.float64, device=lens.device)


#: The lens fields :func:`_scalar_coefficients` reads, in its order.
_FAST_FIELDS = ("B", "C", "D", "E", "F", "aperture_radius", "pupil_magnification", "z1", "z2")


def lens_pupil(
    lens: Lens,
    x: Number | Tensor,
    y: Number | Tensor,
    pupil_samples: int,
    *,
    center: tuple[Number | Tensor, Number | Tensor] | None = None,
    plane: str = "focused",
    reach: Tensor | None = None,
) -> Pupil:
    """The sampled exit pupil of a :class:`Lens` at field points: grey disk and :func:`lens_wavefront`.

    Returns a :class:`Pupil` of batch shape ``broadcast(lens.batch_shape, x, y, center)`` on an
    n×n grid of cell centres (n = ``pupil_samples``), with the farthest geometric ray as ``reach``
    (computed unless given: it does not depend on n, so a resampled pupil takes its probe's).
    """
    lens = _check_lens(lens)
    n = check_positive_int("pupil_samples", pupil_samples, minimum=2)
    coef, batch = _wavefront_coefficients(lens, x, y, center, plane)
    scale = (lens.pupil_magnification * lens.aperture_radius / lens.z2).expand(batch)
    if reach is None:
        reach = _ray_reach(coef, scale)
    return _grid_pupil(coef, batch, scale, reach, n, lens.device)


#: The nine monomials of :func:`_monomial_basis` as polynomials Σ C[b, a] u_x^a u_y^b of degree ≤ 4 in
#: each coordinate: row k of this [9, 25] table is monomial k's C, flattened (b major).
_POWER_TERMS = (((4, 0, 1.0), (2, 2, 2.0), (0, 4, 1.0)), ((2, 0, 1.0), (0, 2, 1.0)), ((3, 0, 1.0), (1, 2, 1.0)),
                ((2, 1, 1.0), (0, 3, 1.0)), ((2, 0, 1.0),), ((1, 1, 1.0),), ((0, 2, 1.0),), ((1, 0, 1.0),),
                ((0, 1, 1.0),))
_POWER_BASES: dict[tuple[int, torch.device], tuple[Tensor, Tensor]] = {}


def _power_basis(n: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """The powers u⁰…u⁴ of the n cell centres ``[n, 5]`` and the monomials' power coefficients ``[9, 25]``
    (:data:`_POWER_TERMS`), built once per n and device."""
    key = (n, torch.device(device))
    hit = _POWER_BASES.get(key)
    if hit is None:
        u = _grid_basis(n, device)[0]
        powers = torch.stack([torch.ones_like(u), u, u * u, u * u * u, (u * u) * (u * u)], -1)
        terms = torch.zeros(9, 5, 5, dtype=u.dtype)  # filled on the CPU (25 element writes), then moved
        for k, monomial in enumerate(_POWER_TERMS):
            for a, b, value in monomial:
                terms[k, b, a] = value
        terms = terms.to(u.device)
        if len(_POWER_BASES) >= 16:
            _POWER_BASES.pop(next(iter(_POWER_BASES)))
        hit = (powers, terms.reshape(9, 25))
        _POWER_BASES[key] = hit
    return hit


def _grid_pupil(coef: Tensor, batch: torch.Size, scale: Tensor, reach: Tensor, n: int, device: torch.device) -> Pupil:
    """The :class:`Pupil` on the n×n grid from the wavefront coefficients ``batch + (9,)``; the grey disk
    cached. A batch takes one product on the cached monomials ``[n², 9]``. One kernel's wavefront, a
    polynomial of degree ≤ 4 in u_x and in u_y on a tensor grid, is W = V Cᵀ Vᵀ with V the powers of the
    cell centres ``[n, 5]`` and C its 5×5 power coefficients: two thin products instead of reading the
    [n², 9] table for one row of coefficients (a memory-bound product: 0.28 → 0.16 ms at n = 216, issue
    23; in a batch the one product is the faster). Equal to :func:`lens_wavefront` on the grid to
    rounding (tested)."""
    u, basis, disk = _grid_basis(n, device)
    flat = coef.reshape(-1, 9)
    if flat.shape[0] == 1:
        powers, terms = _power_basis(n, device)
        ct = (flat @ terms).reshape(5, 5)  # [b, a]
        w = torch.mm(torch.mm(powers, ct), powers.T).reshape(batch + (n, n))  # lens_wavefront on the grid
    else:
        w = (flat @ basis.T).reshape(batch + (n, n))
    cover = disk.expand(batch + (n, n))
    return Pupil(cover, torch.ones((), dtype=torch.float64, device=device).expand(cover.shape), w, u, scale, reach)


def _ray_reach(coef: Tensor, scale: Tensor) -> Tensor:
    """Farthest geometric ray from the kernel centre (mm), over an interior quadrature and the rim.

    The ray error from the centre is the wavefront's gradient, ``−∇_u W / s`` with s = MR/Z2
    (docs/diffraction.md §1; it equals :func:`svblur.trace.ray_map` minus the centre to 3e-15
    relative), so the reach is two small products on the cached monomial gradients (issue 23: no
    ray map and no quadrature rebuilt per call)."""
    with torch.no_grad():
        gx, gy = _reach_basis(coef.device)
        c = coef.detach()
        s = scale.detach()[..., None]
        dx, dy = (c @ gx.T) / s, (c @ gy.T) / s
        return torch.sqrt(dx * dx + dy * dy).amax(-1)
