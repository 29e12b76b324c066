"""Vignetting factors of a lens file (Zemax ``VDX VDY VCX VCY VAN``) applied to a traced pupil.

A lens file may describe its vignetting by factors per field instead of (or besides) apertures
that clip: OpticStudio's vignetted pupil of a field is the image of the unit pupil under

    P′x = VDX + Px (1 − VCX),   P′y = VDY + Py (1 − VCY)

rotated by VAN about the pupil's centre (OpticStudio manual, "Vignetting factors";
:class:`svblur.lenses.FieldPoint`). Zemax squeezes its ray grid into that ellipse; a pupil
sampled uniformly over the unit disc and restricted to the ellipse gives the same ray density,
so :func:`apply_vignetting` keeps svblur's pupil and drops (reason 2, "vignetted") the rays
outside the ellipse, renormalising the weights and adding the dropped weight to ``lost``. The
kernels are then those of the file's vignetted pupil, and its relative illumination follows.

Between the file's fields the factors are interpolated linearly in the radial field (the
fraction of the maximum field, as :class:`FieldPoint` stores it), and for a rotationally
symmetric lens whose fields lie on one radius the decentre and the ellipse turn with the field's
azimuth (the pupil's own x, y are the file's sagittal and tangential axes at the file's azimuth).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .prescription import FieldPoint, Prescription
from .raytrace import RayTrace

__all__ = ["vignetting_factors", "vignetted_pupil_mask", "field_fraction", "apply_vignetting"]


def _points(p: Prescription) -> tuple[FieldPoint, ...] | None:
    pts = p.field_points
    if not pts or not any((fp.vdx, fp.vdy, fp.vcx, fp.vcy, fp.van) != (0.0,) * 5 for fp in pts):
        return None
    return pts


def vignetting_factors(p: Prescription, hx: Tensor, hy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The factors (vdx, vdy, vcx, vcy, van) at the relative fields ``(hx, hy)`` (broadcast shapes).

    The file's fields are sorted by radius ``|h|`` and the factors interpolated linearly in it
    (held constant beyond the last field). When the fields lie on one radius from the axis (the
    usual file of a symmetric lens: all on +y), the decentre (vdx, vdy) and the angle turn with
    the field's azimuth relative to that radius.

    Raises
    ------
    ValueError
        ``p`` has no vignetting factors.
    """
    pts = _points(p)
    if pts is None:
        raise ValueError("the prescription has no vignetting factors (field_points with VDX..VAN)")
    hx, hy = torch.broadcast_tensors(torch.as_tensor(hx, dtype=torch.float64), torch.as_tensor(hy, dtype=torch.float64))
    order = sorted(pts, key=lambda fp: math.hypot(fp.hx, fp.hy))
    radii = torch.tensor([math.hypot(fp.hx, fp.hy) for fp in order], dtype=torch.float64)
    table = torch.tensor([[fp.vdx, fp.vdy, fp.vcx, fp.vcy, fp.van] for fp in order], dtype=torch.float64)
    r = torch.hypot(hx, hy)
    if len(order) == 1:
        vals = table[0].expand(r.shape + (5,))
    else:
        j = torch.searchsorted(radii.contiguous(), r.clamp(radii[0], radii[-1]).contiguous(), right=True)
        j = j.clamp(1, len(order) - 1)
        r0, r1 = radii[j - 1], radii[j]
        t = torch.where(r1 > r0, (r.clamp(radii[0], radii[-1]) - r0) / torch.where(r1 > r0, r1 - r0, 1.0), 0.0)
        vals = table[j - 1] + t.unsqueeze(-1) * (table[j] - table[j - 1])
    vdx, vdy, vcx, vcy, van = vals.unbind(-1)
    # the azimuth of the file's radius (the fields off the axis); None when they are not on one radius
    off = [(fp.hx, fp.hy) for fp in order if math.hypot(fp.hx, fp.hy) > 0]
    azimuths = {round(math.atan2(y, x), 9) for x, y in off}
    if p.rotationally_symmetric and len(azimuths) == 1:
        turn = torch.atan2(hy, hx) - azimuths.pop()
        turn = torch.where(r > 0, turn, torch.zeros_like(turn))
        c, s = torch.cos(turn), torch.sin(turn)
        vdx, vdy = c * vdx - s * vdy, s * vdx + c * vdy
        van = van + torch.rad2deg(turn)
    return vdx, vdy, vcx, vcy, van


def vignetted_pupil_mask(
    px: Tensor, py: Tensor, factors: tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
) -> Tensor:
    """Whether the normalised pupil points ``(px, py) [R]`` lie in the vignetted pupil of each field.

    ``factors`` (:func:`vignetting_factors`) have the field shape ``[...]``; the result is
    ``[..., R]``: P lies in the ellipse when its preimage ((P − VD) rotated by −VAN, divided by
    (1 − VC)) lies in the unit disc.
    """
    vdx, vdy, vcx, vcy, van = (f.unsqueeze(-1) for f in factors)
    a = torch.deg2rad(van)
    ux, uy = px - vdx, py - vdy
    c, s = torch.cos(a), torch.sin(a)
    qx, qy = c * ux + s * uy, -s * ux + c * uy
    return (qx / (1.0 - vcx)) ** 2 + (qy / (1.0 - vcy)) ** 2 <= 1.0 + 1e-12


def field_fraction(p: Prescription, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """The relative field (hx, hy) of points whose paraxial chief ray meets the prescription's image
    plane at ``(x, y)`` mm: heights over the maximum field's (an object- or image-height field), or
    the field angle over the maximum angle (an angle field; the paraxial height goes as tan θ)."""
    px = p.paraxial()
    y_max = float(px.chief.y_image.abs())
    if not y_max > 0:
        raise ValueError("the prescription has no field (field_angle or field_height) to normalise the field by")
    x, y = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
    if p.field_angle is None:
        return x / y_max, y / y_max
    theta_max = math.radians(float(p.field_angle))
    r = torch.hypot(x, y)
    theta = torch.atan(r / y_max * math.tan(theta_max))
    scale = torch.where(r > 0, theta / theta_max / torch.where(r > 0, r, 1.0), 1.0 / y_max)
    return x * scale, y * scale


def apply_vignetting(lens: object, trace: RayTrace) -> RayTrace:
    """``trace`` (of :func:`svblur.lenses.trace_rays`) with the lens file's vignetting factors applied.

    The rays outside each field's vignetted pupil are dropped (``valid`` False, reason 2), the
    weights renormalised over the rest, and ``lost`` counts them. A no-op (``trace`` itself) for
    anything but a :class:`Prescription` with vignetting factors. The field of each traced point is
    its paraxial chief ray's sensor point (``trace.paraxial_x, paraxial_y``), so the prescription's
    image plane must be its sensor (as :func:`svblur.psf.real_rays.real_ray_kernel` traces it).
    """
    if not isinstance(lens, Prescription) or lens.batch_shape != torch.Size([]) or _points(lens) is None:
        return trace
    hx, hy = field_fraction(lens, trace.paraxial_x, trace.paraxial_y)
    inside = vignetted_pupil_mask(trace.pupil_x, trace.pupil_y, vignetting_factors(lens, hx, hy))  # [*b, R]
    inside = inside.unsqueeze(-2)  # over the wavelengths
    valid = trace.valid & inside
    # the weights before normalisation: the arrived rays' weights are proportional to them
    w = torch.where(valid, trace.weight, torch.zeros_like(trace.weight))
    kept = w.sum(-1, keepdim=True)
    weight = w / torch.where(kept > 0, kept, torch.ones_like(kept))
    lost = 1.0 - (1.0 - trace.lost) * kept[..., 0]
    reason = torch.where(trace.valid & ~inside, torch.full_like(trace.reason, 2), trace.reason)
    zero = torch.zeros_like(trace.x)
    return trace._replace(valid=valid, weight=weight, lost=lost, reason=reason,
                          x=torch.where(valid, trace.x, zero), y=torch.where(valid, trace.y, zero))
