"""Closed-form PSF centroid and central moments of the Seidel ray model (corrected Eq. 4–20).

The PSF of the ray model (``docs/model.md`` §2.2) is the push-forward of the uniform
entrance-pupil disk through

    sensor = (Z2/Z1) x* + (1 − Z2/Z1) M ρ + (Z2/M) Δ(ρ, θ),   θ = M x*/Z1.

Its second and third central moments are the polynomials of Eq. 4–10 in the ideal point x*,
with the basis of Eq. 7 and Eq. 10 corrected (S6 term ``3x⁵ − 3xy⁴`` / ``3y⁵ − 3x⁴y``), and
the constants S1…S10 of Eq. 11–20 corrected (S6 sign, S7 factor, S8–S10 terms), written in
the ratio form r = Z2/Z1, t = 1 − r, w = 1/Z1 so they stay finite at Z1 = ±inf. The centroid,
which the paper omits, is (Z2/Z1) x* [1 − F R² − E M²|x*|²/Z1²].

``plane="sensor"`` takes the paraxial sensor point u = r·x* instead of x*. The same
polynomials are then evaluated in the field slope θ = M u/Z2 with constants K_k = S_k (Z1/M)^n
(n = the degree of the term), which contain no 1/Z1 at all: finite for every Z1 ≠ 0,
including ±inf, where x* itself is infinite.

Every formula here was checked against the ray tracer of :mod:`svblur.trace` to ≤ 1e-9
relative (``tests/test_moments.py``).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import broadcast_shapes, check_choice, finite_float64, records_graph
from .lens import Lens

__all__ = ["PSFMoments", "SeidelConstants", "seidel_constants", "psf_moments", "field_slope"]


class PSFMoments(NamedTuple):
    """Centroid and central moments of the unit-mass PSF on the sensor (mm, mm², mm³; float64)."""

    mean_x: Tensor
    mean_y: Tensor
    mu20: Tensor
    mu11: Tensor
    mu02: Tensor
    mu30: Tensor
    mu21: Tensor
    mu12: Tensor
    mu03: Tensor

    @property
    def mean(self) -> Tensor:
        """``[..., 2]`` centroid (x, y)."""
        return torch.stack((self.mean_x, self.mean_y), dim=-1)

    @property
    def cov(self) -> Tensor:
        """``[..., 2, 2]`` covariance."""
        row0 = torch.stack((self.mu20, self.mu11), dim=-1)
        row1 = torch.stack((self.mu11, self.mu02), dim=-1)
        return torch.stack((row0, row1), dim=-2)

    @property
    def third(self) -> Tensor:
        """``[..., 4]`` third central moments (mu30, mu21, mu12, mu03)."""
        return torch.stack((self.mu30, self.mu21, self.mu12, self.mu03), dim=-1)


class SeidelConstants(NamedTuple):
    """The ten constants S1…S10 of Eq. 11–20 (corrected), broadcast to the lens batch shape."""

    S1: Tensor
    S2: Tensor
    S3: Tensor
    S4: Tensor
    S5: Tensor
    S6: Tensor
    S7: Tensor
    S8: Tensor
    S9: Tensor
    S10: Tensor


def seidel_constants(lens: Lens) -> SeidelConstants:
    """S1…S10 (corrected Eq. 11–20) in the ratio form of ``docs/model.md`` §4.

    With r = Z2/Z1, t = 1 − r, w = 1/Z1 (all finite at Z1 = ±inf)::

        S1  = t²M²R²/4 + B t Z2 R⁴/3 + B² Z2² R⁶/(8M²)
        S2  = (F² + 2BC)/3 · r²R⁴ + C r t w M² R²
        S3  = (F² + 2BD)/6 · r²R⁴ + (D/2) r t w M² R²
        S4  = (C² + CD) M² r² w² R²
        S5  = (DM/2)² r² w² R²
        G   = F M² R⁴ r³ w²
        S6  = −(2C+D)² G/6                                   (Eq. 16: sign corrected)
        S7  = −(C+D)(2C+D) G/3                               (Eq. 17: 1/6 → 1/3)
        S8  = −(2C+D) F M² R⁴ t r² w − 7B(2C+D) F R⁶ r³/8 − F³R⁶r³/4        (Eq. 18 term 1)
        S9  = −(C+D) F M² R⁴ t r² w/3 − B(6C+7D) F R⁶ r³/24 − F³R⁶r³/12     (Eq. 19 terms 1, 3)
        S10 = −F M² R⁴ t² r/6 − 7BF R⁶ t r Z2/24 − B²F R⁸ r Z2²/(8M²)       (Eq. 20 term 2)
    """
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    terms = _seidel_terms(lens.B, lens.C, lens.D, lens.F, lens.aperture_radius, lens.pupil_magnification, lens.z2,
                          lens.ratio, lens.inv_z1)
    shape = lens.batch_shape
    return SeidelConstants(*(s.expand(shape) for s in terms))


def _seidel_terms(B: Any, C: Any, D: Any, F: Any, R: Any, M: Any, Z2: Any, r: Any, w: Any) -> tuple[Any, ...]:
    """S1…S10 of :func:`seidel_constants` from the lens values (tensors, or plain floats for one lens)."""
    t = 1.0 - r
    M2, R2 = M * M, R * R
    R4 = R2 * R2
    R6 = R4 * R2
    S1 = t * t * M2 * R2 / 4 + B * t * Z2 * R4 / 3 + B * B * Z2 * Z2 * R6 / (8 * M2)
    S2 = (F * F + 2 * B * C) / 3 * r * r * R4 + C * r * t * w * M2 * R2
    S3 = (F * F + 2 * B * D) / 6 * r * r * R4 + (D / 2) * r * t * w * M2 * R2
    S4 = (C * C + C * D) * M2 * r * r * w * w * R2
    S5 = (D * M / 2) ** 2 * r * r * w * w * R2
    G = F * M2 * R4 * r**3 * w * w
    S6 = -((2 * C + D) ** 2) * G / 6
    S7 = -(C + D) * (2 * C + D) * G / 3
    S8 = (-(2 * C + D) * F * M2 * R4 * t * r * r * w
          - 7 * B * (2 * C + D) * F * R6 * r**3 / 8 - F**3 * R6 * r**3 / 4)
    S9 = (-(C + D) * F * M2 * R4 * t * r * r * w / 3
          - B * (6 * C + 7 * D) * F * R6 * r**3 / 24 - F**3 * R6 * r**3 / 12)
    S10 = (-F * M2 * R4 * t * t * r / 6 - 7 * B * F * R6 * t * r * Z2 / 24
           - B * B * F * R6 * R2 * r * Z2 * Z2 / (8 * M2))
    return S1, S2, S3, S4, S5, S6, S7, S8, S9, S10


def _slope_constants(lens: Lens) -> SeidelConstants:
    """K_k = S_k (Z1/M)^n_k: the constants of the same polynomials in θ = M x*/Z1.

    Written with a = Z2/M and t = 1 − Z2/Z1 only, so no 1/Z1 appears (finite at Z1 = ±inf).
    """
    terms = _slope_terms(lens.B, lens.C, lens.D, lens.F, lens.aperture_radius, lens.pupil_magnification, lens.z2,
                         lens.ratio)
    shape = lens.batch_shape
    return SeidelConstants(*(k.expand(shape) for k in terms))


def _slope_terms(B: Any, C: Any, D: Any, F: Any, R: Any, M: Any, Z2: Any, r: Any) -> tuple[Any, ...]:
    """K1…K10 of :func:`_slope_constants` from the lens values (tensors, or plain floats for one lens)."""
    t = 1.0 - r
    a = Z2 / M
    M2, R2 = M * M, R * R
    R4 = R2 * R2
    R6 = R4 * R2
    a2, a3 = a * a, a * a * a
    K1 = t * t * M2 * R2 / 4 + B * t * Z2 * R4 / 3 + B * B * Z2 * Z2 * R6 / (8 * M2)
    K2 = (F * F + 2 * B * C) / 3 * a2 * R4 + C * Z2 * t * R2
    K3 = (F * F + 2 * B * D) / 6 * a2 * R4 + (D / 2) * Z2 * t * R2
    K4 = (C * C + C * D) * a2 * R2
    K5 = (D / 2) ** 2 * a2 * R2
    G = F * R4 * a3
    K6 = -((2 * C + D) ** 2) * G / 6
    K7 = -(C + D) * (2 * C + D) * G / 3
    K8 = (-(2 * C + D) * F * R4 * t * Z2 * Z2 / M
          - 7 * B * (2 * C + D) * F * R6 * a3 / 8 - F**3 * R6 * a3 / 4)
    K9 = (-(C + D) * F * R4 * t * Z2 * Z2 / (3 * M)
          - B * (6 * C + 7 * D) * F * R6 * a3 / 24 - F**3 * R6 * a3 / 12)
    K10 = (-F * M * R4 * t * t * Z2 / 6 - 7 * B * F * R6 * t * Z2 * Z2 / (24 * M)
           - B * B * F * R6 * R2 * Z2**3 / (8 * M2 * M))
    return K1, K2, K3, K4, K5, K6, K7, K8, K9, K10


def _moment_polynomials(S: Any, x: Any, y: Any) -> tuple[Any, ...]:
    """Eq. 4–10 with the corrected basis of Eq. 7 and Eq. 10 (``docs/model.md`` §4); tensors or plain floats."""
    S1, S2, S3, S4, S5, S6, S7, S8, S9, S10 = S
    x2, y2 = x * x, y * y
    x3, y3 = x2 * x, y2 * y
    x4, y4 = x2 * x2, y2 * y2
    x5, y5 = x4 * x, y4 * y
    mu20, mu11, mu02 = _second_moment_polynomials(S, x, y, (x2, y2, x3, y3, x4, y4))
    mu30 = S6 * (3 * x5 - 3 * x * y4) + S7 * (3 * x3 * y2 + 3 * x * y4) + S8 * x3 + 3 * S9 * x * y2 + 3 * S10 * x
    mu21 = (S6 * (5 * x4 * y + 4 * x2 * y3 - y5) + S7 * (y5 - 2 * x4 * y - x2 * y3)
            + S8 * x2 * y + S9 * (y3 - 2 * x2 * y) + S10 * y)
    mu12 = (S6 * (5 * x * y4 + 4 * x3 * y2 - x5) + S7 * (x5 - 2 * x * y4 - x3 * y2)
            + S8 * x * y2 + S9 * (x3 - 2 * x * y2) + S10 * x)
    mu03 = S6 * (3 * y5 - 3 * x4 * y) + S7 * (3 * x2 * y3 + 3 * x4 * y) + S8 * y3 + 3 * S9 * x2 * y + 3 * S10 * y
    return mu20, mu11, mu02, mu30, mu21, mu12, mu03


def _second_moment_polynomials(S: Any, x: Any, y: Any, powers: tuple[Any, ...] | None = None) -> tuple[Any, Any, Any]:
    """mu20, mu11, mu02 of :func:`_moment_polynomials` alone (the same expressions, so the same bits);
    ``powers``: ``x², y², x³, y³, x⁴, y⁴`` when the caller has them."""
    S1, S2, S3, S4, S5 = S[:5]
    if powers is None:
        x2, y2 = x * x, y * y
        powers = (x2, y2, x2 * x, y2 * y, x2 * x2, y2 * y2)
    x2, y2, x3, y3, x4, y4 = powers
    rr = x2 + y2
    mu20 = S1 + S2 * x2 + S3 * rr + S4 * (x4 + x2 * y2) + S5 * rr * rr
    mu11 = S2 * x * y + S4 * (x3 * y + x * y3)
    mu02 = S1 + S2 * y2 + S3 * rr + S4 * (y4 + x2 * y2) + S5 * rr * rr
    return mu20, mu11, mu02


def field_coordinates(lens: Lens, x: object, y: object) -> tuple[Tensor, Tensor]:
    """The checked field point of :func:`psf_moments`: ``x``, ``y`` as finite float64 tensors on
    ``lens.device`` that broadcast with ``lens.batch_shape`` (what :func:`checked_psf_moments` takes).

    Raises
    ------
    TypeError
        ``lens`` is not a :class:`Lens` or x/y are not real.
    ValueError
        Non-finite x/y, or shapes that do not broadcast.
    """
    if not isinstance(lens, Lens):
        raise TypeError(f"lens must be a svblur.Lens, got {type(lens).__name__}")
    xt = finite_float64("x", x, device=lens.device)
    yt = finite_float64("y", y, device=lens.device)
    try:
        broadcast_shapes(xt.shape, yt.shape, lens.batch_shape)
    except RuntimeError as err:
        raise ValueError(
            f"x {tuple(xt.shape)}, y {tuple(yt.shape)} and lens batch_shape {tuple(lens.batch_shape)} "
            "must broadcast"
        ) from err
    return xt, yt




def field_slope(lens: Lens, x: object, y: object, *, plane: str = "focused") -> tuple[Tensor, Tensor]:
    """The object-space field slope θ = M x*/Z1 (= M u/Z2 for the sensor point u), float64."""
    check_choice("plane", plane, ("focused", "sensor"))
    xt, yt = field_coordinates(lens, x, y)
    k = lens.pupil_magnification * (lens.inv_z1 if plane == "focused" else 1.0 / lens.z2)
    return k * xt, k * yt


def _one_lens(lens: Lens, xt: Tensor, yt: Tensor) -> tuple[float, ...] | None:
    """One lens at one field point, on the CPU, with no gradient: its values as plain floats
    (B, C, D, E, F, R, M, Z1, Z2), so that the moments cost float arithmetic instead of a hundred
    scalar tensor operations (issue 23); None otherwise."""
    if lens.batch_shape or xt.ndim or yt.ndim or xt.device.type != "cpu":
        return None
    vals = (lens.B, lens.C, lens.D, lens.E, lens.F, lens.aperture_radius, lens.pupil_magnification, lens.z1, lens.z2)
    if records_graph(xt, yt, *vals):
        return None
    if any(v.ndim or v.device.type != "cpu" for v in vals):
        return None
    return tuple(float(v) for v in vals)


def _scalar_moments(vals: tuple[float, ...], x: float, y: float, plane: str) -> PSFMoments:
    """:func:`psf_moments` of one lens at one point in float64 arithmetic (the same formulas)."""
    B, C, D, E, F, R, M, Z1, Z2 = vals
    r, w = Z2 / Z1, 1.0 / Z1  # 0 at Z1 = ±inf, as Lens.ratio and Lens.inv_z1
    if plane == "focused":
        S: tuple[float, ...] = _seidel_terms(B, C, D, F, R, M, Z2, r, w)
        px, py = x, y
        theta2 = M * M * w * w * (x * x + y * y)
        ux, uy = r * x, r * y
    else:
        S = _slope_terms(B, C, D, F, R, M, Z2, r)
        k = M / Z2
        px, py = k * x, k * y
        theta2 = px * px + py * py
        ux, uy = x, y
    shrink = 1.0 - F * R * R - E * theta2
    out = (ux * shrink, uy * shrink) + _moment_polynomials(S, px, py)
    return PSFMoments(*torch.tensor(out, dtype=torch.float64).unbind())


def psf_moments(lens: Lens, x: object, y: object, *, plane: str = "focused") -> PSFMoments:
    """Centroid and second/third central moments of the PSF at a field point (closed form).

    Parameters
    ----------
    lens : Lens
        The lens (any batch shape).
    x, y : float or Tensor
        The field point in mm. ``plane="focused"``: the ideal image point x* on the focused-
        image plane (the paper's convention). ``plane="sensor"``: the paraxial sensor point
        u = (Z2/Z1) x*, finite at Z1 = ±inf (used by :class:`svblur.PSFField`).
    plane : {"focused", "sensor"}

    Returns
    -------
    PSFMoments
        float64 tensors of shape ``broadcast(lens.batch_shape, x.shape, y.shape)``, on the
        sensor, in mm: ``mean_x, mean_y`` (the centroid; not in the paper) and the central
        moments mu20 … mu03 (corrected Eq. 4–20, ``docs/model.md`` §4).

    Raises
    ------
    TypeError
        ``lens`` is not a :class:`Lens` or x/y are not real.
    ValueError
        Non-finite x/y, shapes that do not broadcast, or an unknown ``plane``.

    Notes
    -----
    Differentiable w.r.t. every lens field and x, y. The centroid is
    ``(Z2/M) θ [1 − F R² − E|θ|²]`` with θ = M x*/Z1: coma and distortion move it, B, C, D
    and defocus do not.
    """
    check_choice("plane", plane, ("focused", "sensor"))
    xt, yt = field_coordinates(lens, x, y)
    return checked_psf_moments(lens, xt, yt, plane)


def checked_psf_moments(lens: Lens, xt: Tensor, yt: Tensor, plane: str) -> PSFMoments:
    """:func:`psf_moments` of a field point already checked by :func:`field_coordinates` (and a
    checked ``plane``): a caller that needs the checked point too converts it once (issue 23)."""
    one = _one_lens(lens, xt, yt)
    if one is not None:
        try:
            return _scalar_moments(one, float(xt), float(yt), plane)
        except (ZeroDivisionError, OverflowError):
            pass  # a degenerate value: the tensor path gives its inf/nan as before
    S, px, py, mean_x, mean_y = _centroid_and_basis(lens, xt, yt, plane)
    mus = _moment_polynomials(S, px, py)
    shape = broadcast_shapes(lens.batch_shape, xt.shape, yt.shape)
    return PSFMoments(*(m.expand(shape) for m in (mean_x, mean_y) + mus))


def _centroid_and_basis(lens: Lens, xt: Tensor, yt: Tensor, plane: str) -> tuple[Any, Tensor, Tensor, Tensor, Tensor]:
    """The constants and coordinates of the moment polynomials, and the centroid, of :func:`checked_psf_moments`."""
    M, Z2, R = lens.pupil_magnification, lens.z2, lens.aperture_radius
    if plane == "focused":
        S = seidel_constants(lens)
        px, py = xt, yt
        w = lens.inv_z1
        theta2 = M * M * w * w * (xt * xt + yt * yt)
        r = lens.ratio
        ux, uy = r * xt, r * yt  # paraxial sensor point
    else:
        S = _slope_constants(lens)
        k = M / Z2
        px, py = k * xt, k * yt  # theta
        theta2 = px * px + py * py
        ux, uy = xt, yt
    shrink = 1.0 - lens.F * R * R - lens.E * theta2
    return S, px, py, ux * shrink, uy * shrink


def centroid_and_covariance(lens: Lens, xt: Tensor, yt: Tensor, plane: str) -> tuple[Tensor, ...]:
    """``mean_x, mean_y, mu20, mu11, mu02`` of :func:`checked_psf_moments` (the same bits, not
    expanded to the broadcast shape), without the third moments: what the field settings need
    (``svblur.field.settings``; the third-order polynomials are half the cost)."""
    S, px, py, mean_x, mean_y = _centroid_and_basis(lens, xt, yt, plane)
    return (mean_x, mean_y) + _second_moment_polynomials(S, px, py)
