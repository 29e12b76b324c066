"""Numerical ray tracer of the Seidel ray model: the reference the closed forms are held to.

Rays start uniformly on the entrance-pupil disk |ρ| ≤ R and land on the sensor at
(``docs/model.md`` §2.2, the seed convention)::

    sensor = (Z2/Z1) x* + (1 − Z2/Z1) M ρ + (Z2/M) Δ(ρ, θ),      θ = M x*/Z1,
    Δ(u, h) = B|u|²u − F(2(u·h)u + |u|²h) + 2C(u·h)h + D|h|²u − E|h|²h   (Born & Wolf, §2.1).

This module evaluates that map directly and never uses the closed-form moments.

Two pupil samplings:

* ``"quadrature"`` (default): Gauss–Legendre in the radius with the weight r dr, times uniform
  angles. With ``n_radial ≥ 6`` and ``n_angular ≥ 10`` it integrates every polynomial of degree
  ≤ 9 in ρ exactly (the third moments of a cubic map), so spot moments equal the model's to
  rounding.
* ``"monte_carlo"``: ``n_rays`` uniform pupil points drawn with a ``torch.Generator``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import check_choice, check_generator, check_positive_int
from .._quadrature import gauss_legendre
from .lens import Lens
from .moments import PSFMoments, field_coordinates

__all__ = ["RaySpots", "trace_spots", "spot_moments", "pupil_quadrature", "ray_map"]


class RaySpots(NamedTuple):
    """Ray arrival points on the sensor (mm) and their weights (sum to 1 over the last dim)."""

    x: Tensor
    y: Tensor
    weight: Tensor


def pupil_quadrature(
    aperture_radius: Tensor, n_radial: int, n_angular: int, *, stagger: bool = False
) -> tuple[Tensor, Tensor, Tensor]:
    """Pupil nodes ``(px, py, weight)`` of shape ``R.shape + (n_radial·n_angular,)``.

    Gauss–Legendre nodes on [0, 1] for ∫ f(r) r dr (the factor r in the weights), scaled by R,
    times ``n_angular`` equally spaced angles offset by half a step. Exact for polynomials in
    (ρx, ρy) of total degree ≤ min(2·n_radial − 2, n_angular − 1). ``stagger=True`` rotates
    every other ring by a further half step (still exact: each ring stays equally spaced),
    which avoids radial spokes when the rays are rasterised. Both offsets keep the node set
    symmetric under x → −x and y → −y for even ``n_angular``, and under x ↔ y when
    ``n_angular`` is a multiple of 4, so traced kernels at mirrored field points are exact
    mirror images (which :class:`svblur.PSFField` relies on to compute one octant).
    """
    xi, wi = gauss_legendre(n_radial)  # the shared rule (no numpy.polynomial import on a first call)
    r01 = torch.as_tensor((xi + 1.0) / 2.0, dtype=torch.float64, device=aperture_radius.device)
    w01 = torch.as_tensor(wi, dtype=torch.float64, device=aperture_radius.device) * r01
    w01 = w01 / w01.sum()
    dev = aperture_radius.device
    k = torch.arange(n_angular, dtype=torch.float64, device=dev)[None, :] + 0.5
    if stagger:
        k = k + 0.5 * (torch.arange(n_radial, device=dev)[:, None] % 2).to(torch.float64)
    phi = k * (2.0 * math.pi / n_angular)  # [1 or n_radial, n_angular]
    ux = (r01[:, None] * torch.cos(phi)).reshape(-1)
    uy = (r01[:, None] * torch.sin(phi)).reshape(-1)
    weight = (w01[:, None] / n_angular).expand(n_radial, n_angular).reshape(-1)
    R = aperture_radius[..., None]
    return R * ux, R * uy, weight.expand(R.shape[:-1] + weight.shape)


def ray_map(
    lens: Lens, x: Tensor, y: Tensor, px: Tensor, py: Tensor, *, plane: str = "focused",
    relative: bool = False,
) -> tuple[Tensor, Tensor]:
    """Sensor arrival of the ray through entrance-pupil point (px, py) from field point (x, y).

    ``x, y`` broadcast with ``lens.batch_shape``; a trailing ray dimension is added to them
    and to the lens fields, against which ``px, py`` (shape ``[..., N]``) broadcast.
    ``plane`` says whether (x, y) is x* on the focused plane or the paraxial sensor point.
    ``relative=True`` returns the arrival minus the paraxial sensor point (Z2/Z1) x*, which
    keeps full relative precision for a tiny spot far off axis.
    """
    f = {n: t[..., None] for n, t in lens.fields().items()}
    M, Z1, Z2 = f["pupil_magnification"], f["z1"], f["z2"]
    xs, ys = x[..., None], y[..., None]
    if plane == "focused":
        thx, thy = M * xs / Z1, M * ys / Z1
        paraxial_x, paraxial_y = (Z2 / Z1) * xs, (Z2 / Z1) * ys
    else:
        thx, thy = M * xs / Z2, M * ys / Z2
        paraxial_x, paraxial_y = xs, ys
    # Born & Wolf primary ray aberration, vector form, u = rho, h = theta.
    uu = px * px + py * py
    uh = px * thx + py * thy
    hh = thx * thx + thy * thy
    B, C, D, E, F = f["B"], f["C"], f["D"], f["E"], f["F"]
    dx = B * uu * px - F * (2 * uh * px + uu * thx) + 2 * C * uh * thx + D * hh * px - E * hh * thx
    dy = B * uu * py - F * (2 * uh * py + uu * thy) + 2 * C * uh * thy + D * hh * py - E * hh * thy
    t = 1.0 - Z2 / Z1
    sx = t * M * px + (Z2 / M) * dx
    sy = t * M * py + (Z2 / M) * dy
    if relative:
        return sx, sy
    return paraxial_x + sx, paraxial_y + sy


def trace_spots(
    lens: Lens,
    x: object,
    y: object,
    *,
    plane: str = "focused",
    method: str = "quadrature",
    n_radial: int = 12,
    n_angular: int = 24,
    n_rays: int = 65536,
    generator: torch.Generator | None = None,
    relative: bool = False,
) -> RaySpots:
    """Trace rays from the pupil to the sensor for each field point.

    Parameters
    ----------
    lens : Lens
    x, y : float or Tensor
        Field point (mm): x* on the focused-image plane (``plane="focused"``) or the paraxial
        sensor point (``plane="sensor"``).
    plane : {"focused", "sensor"}
    method : {"quadrature", "monte_carlo"}
        Deterministic pupil quadrature (exact for the moments up to third order with the
        defaults), or uniform random pupil points.
    n_radial, n_angular : int
        Quadrature size (``n_radial·n_angular`` rays).
    n_rays : int
        Number of Monte Carlo rays.
    generator : torch.Generator, optional
        Source of the Monte Carlo draws (must live on the lens's device).
    relative : bool
        Return arrival points relative to the paraxial sensor point (Z2/Z1)·x* instead of
        absolute ones (same spot, better rounding far off axis).

    Returns
    -------
    RaySpots
        ``x, y, weight`` of shape ``broadcast(lens.batch_shape, x, y) + (N,)``, float64, mm.
    """
    check_choice("plane", plane, ("focused", "sensor"))
    check_choice("method", method, ("quadrature", "monte_carlo"))
    xt, yt = field_coordinates(lens, x, y)
    shape = torch.broadcast_shapes(lens.batch_shape, xt.shape, yt.shape)
    R = lens.aperture_radius.expand(shape)
    if method == "quadrature":
        nr = check_positive_int("n_radial", n_radial)
        na = check_positive_int("n_angular", n_angular)
        px, py, weight = pupil_quadrature(R, nr, na)
    else:
        n = check_positive_int("n_rays", n_rays)
        check_generator("generator", generator)
        u = torch.rand(shape + (n,), generator=generator, dtype=torch.float64, device=R.device)
        v = torch.rand(shape + (n,), generator=generator, dtype=torch.float64, device=R.device)
        rad = R[..., None] * torch.sqrt(u)
        phi = 2.0 * math.pi * v
        px, py = rad * torch.cos(phi), rad * torch.sin(phi)
        weight = torch.full(shape + (n,), 1.0 / n, dtype=torch.float64, device=R.device)
    sx, sy = ray_map(lens, xt, yt, px, py, plane=plane, relative=relative)
    full = shape + (px.shape[-1],)
    return RaySpots(sx.expand(full), sy.expand(full), weight.expand(full))


def spot_moments(spots: RaySpots) -> PSFMoments:
    """Weighted centroid and second/third central moments of a spot diagram (mm units)."""
    if not isinstance(spots, tuple) or len(spots) != 3:
        raise TypeError("spots must be a RaySpots(x, y, weight)")
    x, y, w = spots
    w = w / w.sum(dim=-1, keepdim=True)
    mx = (w * x).sum(-1)
    my = (w * y).sum(-1)
    dx = x - mx[..., None]
    dy = y - my[..., None]

    def m(a: Tensor) -> Tensor:
        return (w * a).sum(-1)

    return PSFMoments(
        mx, my,
        m(dx * dx), m(dx * dy), m(dy * dy),
        m(dx * dx * dx), m(dx * dx * dy), m(dx * dy * dy), m(dy * dy * dy),
    )
