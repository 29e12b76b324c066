r"""Relative illumination: the image-plane irradiance of a uniform Lambertian scene, relative to the axis.

One entry point, :func:`relative_illumination`, with one small function per kind of optics:

* **The paper's** :class:`~svblur.optics.Lens` (:func:`lens_relative_illumination`): its exit pupil
  is a disc of radius :math:`a = |M|R` at :math:`z_2` in front of the sensor. The projected solid
  angle of a Lambertian disc seen from a point at distance :math:`s` off its axis (Foote 1915) is

  .. math::

      \Omega_\perp(s) = \frac{\pi}{2}\Big(1 - \frac{z_2^2 + s^2 - a^2}
                       {\sqrt{(z_2^2 + s^2 + a^2)^2 - 4a^2s^2}}\Big),
      \qquad \Omega_\perp(0) = \frac{\pi a^2}{z_2^2 + a^2},

  and the relative illumination is :math:`\Omega_\perp(s)/\Omega_\perp(0)`: the cos⁴ law with the
  pupil's offset and size (it tends to :math:`\cos^4\theta`, :math:`\tan\theta = s/z_2`, as
  :math:`a/z_2 \to 0`).
* **A real lens**, :class:`~svblur.lenses.Prescription` (:func:`prescription_relative_illumination`),
  by the real-ray trace: the irradiance at an image point is :math:`L' \Omega_\perp`, with
  :math:`\Omega_\perp = \iint dL\,dM` the projected solid angle of the real exit pupil seen from
  the image point (obliquity, the pupil's real position, size and shape: pupil aberrations
  included), times the fraction of the beam the apertures pass (mechanical vignetting). The
  pupil's outline is traced from the rim of the real stop (real ray aiming) to the exit-pupil
  reference sphere centred on the real chief ray's sensor point; the direction cosines from each
  outline point to that centre (``RayTrace.pupil_l/m``: geometric directions, so the rays'
  transverse aberrations do not enlarge the area) give :math:`\Omega_\perp` by the shoelace
  sum; the vignetted fraction is the clipped pupil area with a soft edge
  (:func:`vignetted_fraction`: each ray's height on every clipping surface from a trace back
  through the reversed lens, a compact smooth step in its margin to the semi-diameter).
  The beam's own ray directions would be wrong here: an aberrated beam spreads in direction by
  its transverse aberration over the pupil distance, which for a fast singlet at 20° is as large
  as the beam's angular size.

Both are differentiable with respect to the lens parameters (radii, thicknesses, stop size,
semi-diameters, pupil geometry) and the field point, the vignetted fraction included (a count of
the rays that pass, the previous form, is piecewise constant: its gradient is zero; the soft area
converges to the same value, closer to a dense brute-force count at equal sampling, and agrees
with it exactly where nothing clips).
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from .._checks import check_choice, check_positive_int, finite_float64, require_finite_float
from ..lenses import Prescription, RaySystem, trace_rays
from ..lenses.raytrace import ray_system, trace_through
from ..optics.lens import Lens

__all__ = ["relative_illumination", "lens_relative_illumination", "prescription_relative_illumination",
           "relative_illumination_map", "vignetted_fraction", "VIGNETTING_EDGE"]

#: Width of the soft aperture edge of :func:`vignetted_fraction`, in ray spacings on the surface.
VIGNETTING_EDGE: float = 1.5


def lens_relative_illumination(lens: Lens, x: Any, y: Any) -> Tensor:
    """Relative illumination of the paper's lens at sensor points ``(x, y)`` (mm from the axis):
    the projected solid angle of its exit pupil (radius ``|M|·R`` at ``z2``), relative to the axis.

    Broadcasts the lens batch with the points; float64; differentiable in every input.
    """
    xt = finite_float64("x", x, lens.z2.device)
    yt = finite_float64("y", y, lens.z2.device)
    a2 = (lens.pupil_magnification * lens.aperture_radius) ** 2
    z2 = lens.z2 ** 2
    s2 = xt * xt + yt * yt
    # 1 - (z² + s² - a²)/sqrt(...) written as a difference of squares over a sum: no cancellation
    # at a small pupil, where both terms are ~1 (the closed form's usual failure in float)
    root = torch.sqrt((z2 + s2 + a2) ** 2 - 4 * a2 * s2)
    num = root * root - (z2 + s2 - a2) ** 2  # = 4 a² z²
    omega = 0.5 * math.pi * num / (root * (root + z2 + s2 - a2))
    omega0 = math.pi * a2 / (z2 + a2)
    return omega / omega0


def _beam_area(lens: Prescription, x: Tensor, y: Tensor, wavelengths: Any, n_edge: int, plane: str) -> Tensor:
    """Area of the beam in image-space direction cosines (sr, projected), outline from the stop rim."""
    phi = torch.arange(n_edge, dtype=torch.float64) * (2 * math.pi / n_edge)
    tr = trace_rays(lens, x, y, plane=plane, pupil=(torch.cos(phi), torch.sin(phi)), clip=False,
                    wavelengths=wavelengths)
    L, M = tr.pupil_l[..., 0, :], tr.pupil_m[..., 0, :]  # the first (primary) wavelength
    shoelace = L * torch.roll(M, -1, dims=-1) - torch.roll(L, -1, dims=-1) * M
    return 0.5 * shoelace.sum(-1).abs()


def _soft_step(t: Tensor) -> Tensor:
    """0 below −1, 1 above 1, the quintic smoothstep between (twice continuously differentiable,
    symmetric about 0: the area it adds outside an edge is the area it removes inside, to first order)."""
    u = ((t + 1) / 2).clamp(0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10)


def _reversed_system(system: RaySystem) -> RaySystem:
    """The lens seen from the sensor: surfaces in reverse order in the frame ``z′ = z_last − z``
    (sags change sign, so curvature, aspheric and odd terms do; conics and ideal powers do not),
    media reversed, the last vertex at ``z′ = 0``. A ray traced through it from the sensor retraces
    the forward ray (reversibility), meeting every surface where the forward ray met it."""
    flip = lambda t: torch.flip(t, dims=(-1,))  # noqa: E731
    thick = torch.cat((flip(system.thickness[..., :-1]), torch.zeros_like(system.thickness[..., :1])), -1)
    odd = None if system.odd_aspheric is None else -torch.flip(system.odd_aspheric, dims=(0,))
    power = None if system.ideal_power is None else flip(system.ideal_power)
    return system._replace(curvature=-flip(system.curvature), conic=flip(system.conic),
                           aspheric=-torch.flip(system.aspheric, dims=(-2,)), thickness=thick,
                           semi_diameter=flip(system.semi_diameter), index=flip(system.index),
                           stop=system.n_surfaces - 1 - system.stop, ideal_power=power, odd_aspheric=odd)


def vignetted_fraction(lens: Prescription, x: Any, y: Any, *, wavelength: float | None = None, plane: str = "sensor",
                       n_radial: int = 16, n_angular: int = 32, edge: float = VIGNETTING_EDGE) -> Tensor:
    r"""The fraction of the beam from image point ``(x, y)`` that the semi-diameters pass, smoothly.

    The unclipped beam (``n_radial × n_angular`` rays, real aiming, uniform over the entrance
    pupil) is traced to the sensor and back through the reversed lens (:func:`_reversed_system`),
    which gives every ray's height :math:`h_i` on every surface. A ray passes surface :math:`i` of
    semi-diameter :math:`a_i` with the soft weight :math:`\sigma(m_i/\epsilon_i)`,
    :math:`m_i = (a_i^2 - h_i^2)/(2a_i)` (the margin :math:`a_i - h_i` to first order, smooth at
    the axis), :math:`\sigma` the logistic function and :math:`\epsilon_i` = ``edge`` × the beam's
    radius on that surface / ``n_radial`` (a fraction of the ray spacing there). The fraction is
    the pupil-weighted mean of the product over the clipping surfaces (the stop, which defines the
    pupil, is not one of them). Unlike the count of passed rays, which is piecewise constant, it
    is differentiable in radii, thicknesses, stop size, semi-diameters and field; as the sampling
    grows the edge narrows and it converges to the clipped area (a symmetric edge errs by
    :math:`O(\epsilon^2)`, against the count's :math:`O(1/n)`). Float64, the shape of the lens
    batch and the points.
    """
    check_choice("plane", plane, ("sensor", "focused"))
    n_radial = check_positive_int("n_radial", n_radial)
    edge = require_finite_float("edge", edge, positive=True)
    wl = None if wavelength is None else (float(wavelength),)
    system = ray_system(lens, wl)
    tr = trace_rays(system, x, y, plane=plane, n_radial=n_radial, n_angular=n_angular, clip=False)
    w = tr.weight[..., 0, :]  # the primary wavelength; weights sum to 1 over the rays that arrive
    clipping = [i for i in range(system.n_surfaces) if i != system.stop
                and bool(torch.isfinite(system.semi_diameter[..., i]).any())]
    if not clipping:
        return w.sum(-1)
    rev = _reversed_system(system)
    index = torch.flip(system.index[..., :1, :], dims=(-1,))
    start = (-system.thickness[..., -1]).reshape(system.batch_shape + (1, 1))
    sl = slice(0, 1)
    zero = torch.zeros_like(tr.x[..., sl, :])
    # the image-space rays, reversed: (x, y, z′, −L, −M, N) in the flipped frame (trace_through's ray tuple)
    rays: Any = (tr.x[..., sl, :], tr.y[..., sl, :], start + zero, -tr.L[..., sl, :], -tr.M[..., sl, :],
                 tr.N[..., sl, :], zero, tr.reason[..., sl, :])
    soft = torch.ones_like(w)
    for j in range(system.n_surfaces):
        rays = trace_through(rays, rev, index, j, j + 1, clip=False)
        i = system.n_surfaces - 1 - j
        if i not in clipping:
            continue
        hx, hy = rays[0][..., 0, :], rays[1][..., 0, :]
        a_all = system.semi_diameter[..., i].reshape(system.batch_shape + (1,))
        finite = torch.isfinite(a_all)
        a = torch.where(finite, a_all, torch.ones_like(a_all))  # no aperture in some batch entries: no NaN there
        # the beam's radius on this surface (RMS about its centroid: √2 × RMS for a filled disc)
        cx, cy = (w * hx).sum(-1, keepdim=True), (w * hy).sum(-1, keepdim=True)
        radius = torch.sqrt(2 * (w * ((hx - cx) ** 2 + (hy - cy) ** 2)).sum(-1, keepdim=True))
        eps = (edge * radius / n_radial).clamp_min(1e-12)
        margin = (a * a - hx * hx - hy * hy) / (2 * a)
        soft = soft * torch.where(finite, _soft_step(margin / eps), torch.ones_like(margin))
    return (w * soft).sum(-1)


def prescription_relative_illumination(lens: Prescription, x: Any, y: Any, *, wavelength: float | None = None,
                                       plane: str = "sensor", n_edge: int = 64, n_radial: int = 16,
                                       n_angular: int = 32, vignetting: bool = True) -> Tensor:
    """Relative illumination of a real lens at image points ``(x, y)`` (mm), by the real-ray trace.

    Parameters
    ----------
    lens : Prescription
    x, y : float or Tensor
        Image points (mm); ``plane="sensor"``: the paraxial chief ray's point on the sensor (what
        :class:`~svblur.field.PSFField` nodes are), ``"focused"``: the ideal image point.
    wavelength : float, optional
        Wavelength (mm); default the prescription's primary wavelength.
    n_edge : int
        Rays on the stop's rim that outline the beam (>= 8; the polygon's area error is
        ~ (2π/n)²/6 relative: 0.08 % at 64).
    n_radial, n_angular : int
        Pupil sampling for the vignetted fraction (:func:`vignetted_fraction`: within 0.1 % of a
        dense brute-force count at the default 16 × 32 on the tests' clipped singlet).
    vignetting : bool
        Include the rays the semi-diameters clip (default). False: the obliquity and pupil terms only.

    Returns
    -------
    Tensor
        float64, the broadcast shape of the lens batch and the points.
    """
    check_choice("plane", plane, ("sensor", "focused"))
    n_edge = check_positive_int("n_edge", n_edge, minimum=8)
    wl = None if wavelength is None else (require_finite_float("wavelength", wavelength, positive=True),)
    xt, yt = finite_float64("x", x), finite_float64("y", y)
    zero = torch.zeros((), dtype=torch.float64)
    area = _beam_area(lens, xt, yt, wl, n_edge, plane)
    area0 = _beam_area(lens, zero, zero, wl, n_edge, plane)
    ri = area / area0
    if not vignetting:
        return ri
    passed = vignetted_fraction(lens, xt, yt, wavelength=wavelength, plane=plane, n_radial=n_radial,
                                n_angular=n_angular)
    passed0 = vignetted_fraction(lens, zero, zero, wavelength=wavelength, plane=plane, n_radial=n_radial,
                                 n_angular=n_angular)
    return ri * passed / passed0.clamp_min(1e-12)


def relative_illumination(optics: Lens | Prescription, x: Any, y: Any, *, wavelength: float | None = None,
                          **kwargs: Any) -> Tensor:
    """Image-plane irradiance of a uniform Lambertian scene at image points ``(x, y)`` (mm), relative to the axis.

    Parameters
    ----------
    optics : Lens or Prescription
        The paper's lens (its pupil geometry: :func:`lens_relative_illumination`) or a real lens
        (the real-ray trace: :func:`prescription_relative_illumination`).
    x, y : float or Tensor
        Sensor points (mm from the axis; x along the image columns, y along the rows).
    wavelength : float, optional
        Wavelength (mm) of the real-ray trace; the paper's lens does not depend on it.
    **kwargs
        ``plane``, ``n_edge``, ``n_radial``, ``n_angular`` of the real-ray trace.

    Returns
    -------
    Tensor
        Relative illumination (1 on the axis), float64, the broadcast shape of the optics batch
        and the points; differentiable with respect to the lens parameters and the points.

    Raises
    ------
    TypeError
        ``optics`` neither a Lens nor a Prescription; keyword arguments the paper's lens does not take.

    Examples
    --------
    >>> import torch
    >>> from svblur import Lens
    >>> lens = Lens(aperture_radius=0.01, z1=float("inf"), z2=10.0)  # a pinhole: cos^4
    >>> ri = relative_illumination(lens, 10.0 * torch.tan(torch.tensor(0.5)), 0.0)
    >>> abs(float(ri) / float(torch.cos(torch.tensor(0.5, dtype=torch.float64))) ** 4 - 1) < 1e-5
    True
    """
    if isinstance(optics, Lens):
        if kwargs:
            raise TypeError(f"relative_illumination(Lens) takes no {sorted(kwargs)}: those are ray-trace options")
        return lens_relative_illumination(optics, x, y)
    if isinstance(optics, Prescription):
        return prescription_relative_illumination(optics, x, y, wavelength=wavelength, **kwargs)
    raise TypeError(f"optics must be a svblur.Lens or a svblur.Prescription, got {type(optics).__name__}")


def relative_illumination_map(optics: Lens | Prescription, image_size: tuple[int, int], pixel_pitch: float, *,
                              axis: tuple[float, float] | None = None, n_samples: int = 33,
                              wavelength: float | None = None, dtype: torch.dtype = torch.float32,
                              device: torch.device | str | None = None, **kwargs: Any) -> Tensor:
    """Relative illumination at every pixel of an image, ``lens.batch_shape + (H, W)`` (1 on the axis).

    The optics are rotationally symmetric, so :func:`relative_illumination` is evaluated at
    ``n_samples`` radii from the axis to the farthest corner and interpolated linearly in the
    radius (the error is that of a 33-point linear interpolant of a smooth function: below 1e-4
    for the shipped lenses). Pixel (row, col) sits at ``((col − axis_col)·p, (row − axis_row)·p)``
    mm, the axis being the image centre unless ``axis=(row, col)`` (the convention of
    :class:`~svblur.field.PSFField`). A batch of paper's lenses gives one map per lens.
    Differentiable with respect to the optics' parameters.

    Raises
    ------
    ValueError
        ``image_size`` not two positive ints, ``pixel_pitch`` <= 0, ``n_samples`` < 2.
    """
    from .._checks import check_pair

    h, w = check_pair("image_size", image_size)
    p = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    n = check_positive_int("n_samples", n_samples, minimum=2)
    ar, ac = ((h - 1) / 2, (w - 1) / 2) if axis is None else (float(axis[0]), float(axis[1]))
    corners = [math.hypot(r - ar, c - ac) for r in (0, h - 1) for c in (0, w - 1)]
    r_max = max(max(corners), 1e-9) * p
    radii = torch.linspace(0.0, r_max, n, dtype=torch.float64)
    if isinstance(optics, Lens) and optics.ndim:
        optics = optics.reshape(tuple(optics.batch_shape) + (1,))
    ri = relative_illumination(optics, radii, torch.zeros_like(radii), wavelength=wavelength, **kwargs)
    rows = (torch.arange(h, dtype=torch.float64) - ar)[:, None]
    cols = (torch.arange(w, dtype=torch.float64) - ac)[None, :]
    u = (torch.sqrt(rows * rows + cols * cols) * p / r_max * (n - 1)).to(ri.device)
    i0 = u.floor().clamp(max=n - 2).long()
    t = u - i0
    out = ri[..., i0] * (1 - t) + ri[..., i0 + 1] * t
    return out.to(dtype=dtype, device=device)
