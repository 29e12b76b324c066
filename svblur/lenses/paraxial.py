"""First-order (paraxial) optics of a prescription by a y–nu trace.

Conventions: those of :mod:`svblur.lenses.prescription` (positions from the first vertex
along +z, slopes positive rising toward +z). At surface i (curvature c_i, index n before,
n' after) and across the gap t_i to the next surface (Welford, *Aberrations of Optical
Systems*, §2.4; Smith, *Modern Optical Engineering*, §3.2)::

    n'u' = n u − y c (n' − n) − y φ        (refraction; φ = 1/f of an ideal thin lens, else 0)
    y_{i+1} = y_i + t_i u'                  (transfer)

The trace is linear in the starting (y_1, u_0); the marginal and chief rays are combinations
of the two unit rays A = (y_1 = 1, u_0 = 0) and B = (y_1 = 0, u_0 = 1). Everything works on
float64 tensors with a batch shape ``[*b]`` and is differentiable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, overload

import torch
from torch import Tensor

__all__ = ["Paraxial", "Pupil", "ParaxialRay", "trace_yu", "ynu_trace", "image_distance_from_last", "paraxial_data"]


@dataclass(frozen=True)
class Pupil:
    """A paraxial pupil: ``z`` its position from the first vertex (mm), ``radius`` (mm)."""

    z: Tensor
    radius: Tensor


@dataclass(frozen=True)
class ParaxialRay:
    """A paraxial ray: heights ``y [*b, N]`` at each vertex, slopes ``u [*b, N+1]``
    (``u[..., 0]`` in object space, ``u[..., i+1]`` after surface i), ``y_image [*b]`` the
    height on the Gaussian image plane and ``y_sensor [*b]`` on the sensor plane."""

    y: Tensor
    u: Tensor
    y_image: Tensor
    y_sensor: Tensor


@dataclass(frozen=True)
class Paraxial:
    """First-order data of a prescription (float64 tensors of shape ``[*b]`` unless noted).

    Attributes
    ----------
    efl : Tensor
        Effective focal length 1/Φ, Φ = −n'u'_k/y_1 for a ray parallel in object space.
    bfd : Tensor
        Back focal distance: last vertex to the rear focal point.
    ffd : Tensor
        Front focal distance: front focal point to the first vertex (> 0 when in front).
    image_distance : Tensor
        Last vertex to the Gaussian (paraxial) image of the object.
    image_z, sensor_z : Tensor
        Gaussian image plane and sensor plane positions from the first vertex.
    front_focal_z, rear_focal_z, front_principal_z, rear_principal_z : Tensor
        Cardinal points from the first vertex.
    entrance_pupil, exit_pupil : Pupil
        Paraxial images of the stop in object and image space (``z`` from the first vertex).
    pupil_magnification : Tensor
        m_p = n_0 ū_0 / (n_k ū_k) (chief-ray slopes); exit-pupil radius = |m_p| · EP radius.
    f_number : Tensor
        Image-space F-number efl / EPD (infinite conjugate).
    working_f_number : Tensor
        1/(2 n_k |u_k|) of the marginal ray (paraxial working F-number).
    object_na : Tensor
        n_0 |u_0| of the marginal ray (0 for an object at infinity).
    magnification : Tensor
        Lateral magnification n_0 u_0 / (n_k u_k) (0 for an object at infinity).
    marginal, chief : ParaxialRay
        From the axial object point through the EP edge, and from the field point through the
        EP centre with ideal image height ``field_height`` (with no field set: the chief ray of
        object-space slope 1).
    lagrange : Tensor
        H = n (ū y − u ȳ), the Lagrange invariant (object space).
    lagrange_per_surface : Tensor [*b, N]
        H evaluated after every surface (equal to ``lagrange`` up to rounding).
    field_height : Tensor or None
        Ideal image height of the chief ray on the Gaussian image plane.
    field_angle : Tensor or None
        Object-space chief-ray angle atan(ū_0) in degrees.
    surface_z : Tensor [*b, N]
        Vertex positions.
    index : Tensor [*b, N+1]
        The indices used (one wavelength).
    """

    efl: Tensor
    bfd: Tensor
    ffd: Tensor
    image_distance: Tensor
    image_z: Tensor
    sensor_z: Tensor
    front_focal_z: Tensor
    rear_focal_z: Tensor
    front_principal_z: Tensor
    rear_principal_z: Tensor
    entrance_pupil: Pupil
    exit_pupil: Pupil
    pupil_magnification: Tensor
    f_number: Tensor
    working_f_number: Tensor
    object_na: Tensor
    magnification: Tensor
    marginal: ParaxialRay
    chief: ParaxialRay
    lagrange: Tensor
    lagrange_per_surface: Tensor
    field_height: Tensor | None
    field_angle: Tensor | None
    surface_z: Tensor
    index: Tensor

    @property
    def power(self) -> Tensor:
        """Φ = 1/efl (mm⁻¹)."""
        return 1.0 / self.efl


@overload
def ynu_trace(
    y: Tensor, nu: Tensor, curvature: Tensor, thickness: Tensor, index: Tensor, upto: int | None = None,
    power: Tensor | None = None,
) -> tuple[Tensor, Tensor]: ...


@overload
def ynu_trace(
    y: float, nu: float, curvature: Sequence[float], thickness: Sequence[float], index: Sequence[float],
    upto: int | None = None, power: Sequence[float] | None = None,
) -> tuple[float, float]: ...


def ynu_trace(
    y: Any, nu: Any, curvature: Any, thickness: Any, index: Any, upto: int | None = None, power: Any = None,
) -> tuple[Any, Any]:
    """The paraxial y–nu trace (Welford eq. 2.11), the one implementation of svblur: refraction
    nu′ = nu − y c (n′ − n) − y φ (φ = 1/f of an ideal thin lens, ``power [..., N]``, else 0),
    transfer y ← y + t·(nu′/n′), from the first vertex plane.

    Returns ``(y, nu)`` at surface ``upto`` (before refracting it) or, with ``upto=None``, after
    the last surface at its vertex plane. :func:`trace_yu` keeps every surface's values; the real
    tracer (:mod:`svblur.lenses.raytrace`) uses this one for its pupils and focus. The surface data
    may also be sequences of Python floats (one unbatched lens without gradients: the same
    arithmetic in the same order, a few µs instead of a tensor operation per term, issue 23).
    """
    if isinstance(curvature, Tensor):
        last = curvature.shape[-1] if upto is None else upto
        c, nn, tt = curvature.unbind(-1), index.unbind(-1), thickness.unbind(-1)
        pw = None if power is None else power.unbind(-1)
    else:
        last = len(curvature) if upto is None else upto
        c, nn, tt, pw = curvature, index, thickness, power
    for i in range(last):
        nu = nu - y * c[i] * (nn[i + 1] - nn[i])
        if pw is not None:
            nu = nu - y * pw[i]
        if i < last - 1 or upto is not None:
            y = y + tt[i] * (nu / nn[i + 1])
    return y, nu


def trace_yu(
    y1: Tensor, u0: Tensor, curvature: Tensor, thickness: Tensor, index: Tensor, ideal_power: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Paraxial y–nu trace (module docstring; each step is :func:`ynu_trace`'s), every surface kept.

    Parameters
    ----------
    y1, u0 : Tensor [*b]
        Height at the first vertex and slope in object space.
    curvature : Tensor [*b, N]
    thickness : Tensor [*b, N-1] or [*b, N]
        Gaps after surfaces 0..N-2 (a last one is not used).
    index : Tensor [*b, N+1]
    ideal_power : Tensor [*b, N], optional
        φ = 1/f of the ideal thin lenses (0 elsewhere).

    Returns
    -------
    y : Tensor [*b, N]
        Heights at the vertices.
    u : Tensor [*b, N+1]
        Slopes in object space and after each surface.
    """
    n_surf = curvature.shape[-1]
    ys, us = [y1], [u0]
    y, nu = y1, index[..., 0] * u0
    for i in range(n_surf):  # one surface of ynu_trace at a time, keeping each height and slope
        y, nu = ynu_trace(y, nu, curvature[..., i : i + 1], thickness[..., i : i + 1], index[..., i : i + 2],
                          upto=1 if i + 1 < n_surf else None,
                          power=None if ideal_power is None else ideal_power[..., i : i + 1])
        us.append(nu / index[..., i + 1])
        if i + 1 < n_surf:
            ys.append(y)
    return torch.stack(ys, -1), torch.stack(us, -1)


def _axial_start(object_distance: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(y1, u0) of a ray from the axial object point (a parallel ray at infinity), the mask of
    infinite objects and a finite stand-in distance (0 at infinity)."""
    at_inf = torch.isinf(object_distance)
    d = torch.where(at_inf, torch.zeros_like(object_distance), object_distance)
    y1 = torch.where(at_inf, torch.ones_like(d), d)
    u0 = torch.where(at_inf, torch.zeros_like(d), torch.ones_like(d))
    return y1, u0, at_inf, d


def image_distance_from_last(
    curvature: Tensor, thickness: Tensor, index: Tensor, object_distance: Tensor, *, ideal_power: Tensor | None = None
) -> Tensor:
    """Distance from the last vertex to the Gaussian image of the object (mm, ``[*b]``).

    l' = −y_k/u_k of a ray from the axial object point. Raises ``ValueError`` for an afocal
    lens (u_k = 0: the image is at infinity).
    """
    y1, u0, _, _ = _axial_start(object_distance)
    y, u = trace_yu(y1, u0, curvature, thickness, index, ideal_power)
    uk = u[..., -1]
    if bool((uk == 0).any()):
        raise ValueError("the lens forms its image at infinity (afocal for this object); give the last thickness")
    return -y[..., -1] / uk


def paraxial_data(
    curvature: Tensor,
    thickness: Tensor,
    index: Tensor,
    stop: int,
    object_distance: Tensor,
    *,
    entrance_pupil_diameter: float | Tensor | None = None,
    f_number: float | Tensor | None = None,
    stop_semi_diameter: float | Tensor | None = None,
    field_angle: float | Tensor | None = None,
    field_height: float | Tensor | None = None,
    ideal_power: Tensor | None = None,
) -> Paraxial:
    """All first-order data (:class:`Paraxial`) of a system given as tensors.

    Parameters
    ----------
    curvature, thickness : Tensor [*b, N]
        As :class:`svblur.lenses.prescription.SurfaceTensors` (last thickness: to the sensor).
    index : Tensor [*b, N+1]
        At one wavelength.
    stop : int
        Stop surface index.
    object_distance : Tensor [*b]
    entrance_pupil_diameter, f_number, stop_semi_diameter
        The aperture: the first given of EPD, F-number (efl/EPD), or the stop's semi-diameter
        imaged into object space.
    field_angle (degrees), field_height (mm)
        The maximum field (at most one).
    ideal_power : Tensor [*b, N], optional
        φ = 1/f of the ideal thin lenses (0 elsewhere).

    Raises
    ------
    ValueError
        Afocal system, entrance pupil at infinity, no aperture.

    A paraxial ray whose angle would exceed the critical angle is *not* an error: first-order
    optics is linear and its data stay exact; whether real rays survive is the real-ray
    tracer's question (:func:`svblur.lenses.raytrace.trace_rays` reports total internal
    reflection per ray).
    """
    dev = curvature.device
    b = curvature.shape[:-1]
    n0, nk = index[..., 0], index[..., -1]
    head = thickness[..., :-1]
    one, zero = torch.ones(b, dtype=torch.float64, device=dev), torch.zeros(b, dtype=torch.float64, device=dev)
    yA, uA = trace_yu(one, zero, curvature, head, index, ideal_power)
    yB, uB = trace_yu(zero, one, curvature, head, index, ideal_power)
    if bool((uA[..., -1] == 0).any()):
        raise ValueError("the lens is afocal (zero power): no focal length or image plane")
    power = -nk * uA[..., -1]
    efl = 1.0 / power
    z_vertex = torch.cat([zero[..., None], torch.cumsum(head, -1)], -1)
    z_last = z_vertex[..., -1]
    bfd = -yA[..., -1] / uA[..., -1]
    rear_focal_z = z_last + bfd
    # a ray leaving parallel: alpha*A + beta*B with alpha*uA_k + beta*uB_k = 0; crosses the axis in object space at z_F
    front_focal_z = uB[..., -1] / uA[..., -1]
    front_principal_z = front_focal_z + n0 * efl
    rear_principal_z = rear_focal_z - nk * efl
    # entrance pupil: the chief ray (y1 = a, u0 = b) has zero height at the stop
    ya_s, yb_s = yA[..., stop], yB[..., stop]
    if bool((ya_s == 0).any()):
        raise ValueError(
            f"the entrance pupil is at infinity (object-space telecentric: the stop, surface {stop + 1}, sits at "
            "the rear focal point of the lens in front of it); not supported"
        )
    z_ep = yb_s / ya_s
    if entrance_pupil_diameter is not None:
        R = torch.as_tensor(entrance_pupil_diameter, dtype=torch.float64, device=dev) / 2.0 * one
    elif f_number is not None:
        R = efl / (2.0 * torch.as_tensor(f_number, dtype=torch.float64, device=dev))
        if bool((R <= 0).any()):
            raise ValueError(
                "f_number sets the aperture only for a lens of positive focal length; give entrance_pupil_diameter"
            )
    elif stop_semi_diameter is not None:
        R = torch.as_tensor(stop_semi_diameter, dtype=torch.float64, device=dev) / ya_s.abs()
    else:
        raise ValueError("no aperture: give entrance_pupil_diameter or f_number, or a semi_diameter on the stop")
    # axial ray, marginal ray and image plane
    ay1, au0, at_inf, d = _axial_start(object_distance)
    if bool(((z_ep + d == 0) & ~at_inf).any()):
        raise ValueError("the entrance pupil lies in the object plane: no marginal ray")
    m_u0 = torch.where(at_inf, zero, R / torch.where(at_inf, one, z_ep + d))
    m_y1 = torch.where(at_inf, R, m_u0 * d)
    ym = m_y1[..., None] * yA + m_u0[..., None] * yB
    um = m_y1[..., None] * uA + m_u0[..., None] * uB
    if bool((um[..., -1] == 0).any()):
        raise ValueError("the lens forms its image at infinity for this object (afocal); no image plane")
    image_distance = -ym[..., -1] / um[..., -1]
    image_z = z_last + image_distance
    sensor_z = z_last + thickness[..., -1]
    # unit chief ray (object-space slope 1 through the EP centre) and its image height
    yc = -z_ep[..., None] * yA + yB
    uc = -z_ep[..., None] * uA + uB
    h_unit = yc[..., -1] + uc[..., -1] * image_distance
    if field_angle is not None:
        scale = torch.tan(torch.deg2rad(torch.as_tensor(field_angle, dtype=torch.float64, device=dev))) * one
    elif field_height is not None:
        if bool((h_unit == 0).any()):
            raise ValueError("the chief ray has zero image height (magnification 0): field_height cannot set the field")
        scale = torch.as_tensor(field_height, dtype=torch.float64, device=dev) / h_unit
    else:
        scale = one
    yc, uc = scale[..., None] * yc, scale[..., None] * uc
    field_defined = field_angle is not None or field_height is not None
    uck = uc[..., -1]
    with torch.no_grad():
        telecentric = bool((uck == 0).any())
    if telecentric:
        z_xp = torch.where(
            uck == 0, torch.full_like(uck, math.inf), z_last - yc[..., -1] / torch.where(uck == 0, one, uck)
        )
    else:
        z_xp = z_last - yc[..., -1] / uck
    m_p = (n0 * uc[..., 0]) / (nk * uck)
    lag_obj = n0 * (uc[..., 0] * ym[..., 0] - um[..., 0] * yc[..., 0])
    lag_surf = index[..., 1:] * (uc[..., 1:] * ym - um[..., 1:] * yc)
    fh = (scale * h_unit) if field_defined else None
    fa = torch.rad2deg(torch.atan(uc[..., 0])) if field_defined else None

    def ray(y: Tensor, u: Tensor) -> ParaxialRay:
        return ParaxialRay(y, u, y[..., -1] + u[..., -1] * image_distance, y[..., -1] + u[..., -1] * thickness[..., -1])

    return Paraxial(
        efl=efl,
        bfd=bfd,
        ffd=-front_focal_z,
        image_distance=image_distance,
        image_z=image_z,
        sensor_z=sensor_z,
        front_focal_z=front_focal_z,
        rear_focal_z=rear_focal_z,
        front_principal_z=front_principal_z,
        rear_principal_z=rear_principal_z,
        entrance_pupil=Pupil(z_ep, R),
        exit_pupil=Pupil(z_xp, (m_p * R).abs()),
        pupil_magnification=m_p,
        f_number=efl / (2.0 * R),
        working_f_number=1.0 / (2.0 * (nk * um[..., -1]).abs()),
        object_na=(n0 * um[..., 0]).abs(),
        magnification=torch.where(at_inf, zero, (n0 * um[..., 0]) / (nk * um[..., -1])),
        marginal=ray(ym, um),
        chief=ray(yc, uc),
        lagrange=lag_obj,
        lagrange_per_surface=lag_surf,
        field_height=fh,
        field_angle=fa,
        surface_z=z_vertex,
        index=index,
    )
