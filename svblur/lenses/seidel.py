"""Third-order (Seidel) aberrations of a prescription, and the paper's :class:`~svblur.Lens` from it.

Welford's convention (W. T. Welford, *Aberrations of Optical Systems*, Adam Hilger 1986, ch. 8;
the sums ``rayoptics`` reports). With the paraxial marginal ray (y, u) and chief ray (ȳ, ū)
of :mod:`svblur.lenses.paraxial`, at each surface (curvature c, index n before, n' after)::

    A = n(u + y c),  Ā = n(ū + ȳ c)                 refraction invariants (n i, n ī)
    H = n(ū y − u ȳ)                                  Lagrange invariant
    S_I   = −A² y Δ(u/n)
    S_II  = −A Ā y Δ(u/n)
    S_III = −Ā² y Δ(u/n)
    S_IV  = −H² c Δ(1/n)
    S_V   = (Ā/A)(S_III + S_IV) = −Ā³ y Δ(1/n²) + c Δ(1/n) Ā ȳ (2Ā y − A ȳ)

with Δ(x) = x' − x across the surface (the second S_V form is the same sum without the
division by A, so it stays finite where the marginal ray meets a surface normally).
An aspheric or conic surface adds (Welford §8.6) with its quartic sag departure from the sphere
a₄ = k c³/8 + A4 and δ = 8 a₄ (n' − n)::

    ΔS_I = δ y⁴,  ΔS_II = δ y³ ȳ,  ΔS_III = δ y² ȳ²,  ΔS_IV = 0,  ΔS_V = δ y ȳ³

Chromatic sums (δn = n(λ_short) − n(λ_long) of each medium): C_L = Σ A y Δ(δn/n),
C_T = Σ Ā y Δ(δn/n).

Wavefront (ρ the exit-pupil radius normalised to the marginal ray, H the field normalised
to ``field_height``, all in mm)::

    W = W040 ρ⁴ + W131 H ρ³ cos φ + W222 H² ρ² cos² φ + W220 H² ρ² + W311 H³ ρ cos φ
    W040 = S_I/8, W131 = S_II/2, W222 = S_III/2, W220 = (S_III + S_IV)/4, W311 = S_V/2,
    W020 = C_L/2, W111 = C_T

Transverse aberrations on the Gaussian image plane, ε = (1/(n'u'_k)) ∂W/∂ρ, u'_k the marginal
ray's image-space slope (negative for a converging beam). So a positive S_I (an uncorrected
positive lens) gives a negative marginal transverse spherical aberration: the marginal ray
crosses the axis in front of the paraxial focus and lands below it.

Signs: the chief ray is the paraxial chief ray through the centre of the entrance pupil with a
*positive* ideal image height ``field_height`` (for an object at infinity, a positive
object-space slope tan θ). S_II and S_V change sign with the chief ray (as in any program that
takes the opposite field sign); S_I, S_III, S_IV, C_L do not. Zemax's Seidel table lists the
same S_I..S_V (in lens units) for a positive field; Code V's third-order tables are transverse
(mm) with their own normalisation; Born & Wolf's B..F are angular and fixed by
:meth:`svblur.Lens.from_wavefront` below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .._checks import finite_value
from ..optics.lens import Lens
from .glass import LINE_C, LINE_F

if TYPE_CHECKING:  # pragma: no cover
    from .prescription import Prescription

__all__ = ["Seidel", "seidel", "seidel_sums", "to_lens", "thick_lens_data", "SEIDEL_NAMES"]

#: Column order of ``per_surface`` and ``total``.
SEIDEL_NAMES: tuple[str, ...] = ("S_I", "S_II", "S_III", "S_IV", "S_V")


@dataclass(frozen=True)
class Seidel:
    """Seidel sums of a prescription (float64, batch shape ``[*b]``; lengths in mm).

    Attributes
    ----------
    per_surface : Tensor [*b, N, 5]
        S_I..S_V of each surface (including the aspheric/conic terms).
    total : Tensor [*b, 5]
        Their sums.
    aspheric_per_surface : Tensor [*b, N, 5]
        The conic/aspheric part of ``per_surface`` alone.
    chromatic : Tensor [*b, 2]
        (C_L, C_T) totals; ``chromatic_per_surface [*b, N, 2]`` per surface.
    wavefront : dict of Tensor
        W040, W131, W222, W220, W311 (mm), W220P = S_IV/4 (the Petzval part), W020 = C_L/2,
        W111 = C_T.
    transverse : dict of Tensor
        On the Gaussian image plane (mm), at the pupil edge and ``field_height``:
        ``spherical`` S_I/(2n'u'), ``coma_tangential`` 3S_II/(2n'u'), ``coma_sagittal``
        S_II/(2n'u'), ``astigmatism`` S_III/(n'u'), ``field_curvature_sagittal``
        (S_III+S_IV)/(2n'u'), ``field_curvature_tangential`` (3S_III+S_IV)/(2n'u'),
        ``petzval`` S_IV/(2n'u'), ``distortion`` S_V/(2n'u'), ``axial_colour`` C_L/(n'u'),
        ``lateral_colour`` C_T/(n'u').
    field_height : Tensor
        The chief ray's ideal image height (mm).
    wavelength : float
        The wavelength of the rays (mm).
    chromatic_wavelengths : tuple of float
        (λ_short, λ_long) of δn.
    image_slope : Tensor
        n'u'_k of the marginal ray.
    lagrange : Tensor
        H.
    """

    per_surface: Tensor
    total: Tensor
    aspheric_per_surface: Tensor
    chromatic: Tensor
    chromatic_per_surface: Tensor
    wavefront: dict[str, Tensor]
    transverse: dict[str, Tensor]
    field_height: Tensor
    wavelength: float
    chromatic_wavelengths: tuple[float, float]
    image_slope: Tensor
    lagrange: Tensor

    def __getitem__(self, name: str) -> Tensor:
        """``seidel["S_I"]`` etc.: a column of ``total``."""
        return self.total[..., SEIDEL_NAMES.index(name)]


def seidel_sums(
    curvature: Tensor,
    index: Tensor,
    y: Tensor,
    u: Tensor,
    ybar: Tensor,
    ubar: Tensor,
    lagrange: Tensor,
    quartic: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-surface S_I..S_V (module docstring) from the two paraxial rays.

    Parameters
    ----------
    curvature : Tensor [*b, N]
    index : Tensor [*b, N+1]
    y, ybar : Tensor [*b, N]
        Marginal and chief ray heights.
    u, ubar : Tensor [*b, N+1]
        Their slopes (object space first).
    lagrange : Tensor [*b]
    quartic : Tensor [*b, N], optional
        a₄ = k c³/8 + A4 of each surface.

    Returns
    -------
    per_surface, aspheric_part : Tensor [*b, N, 5]
    """
    n, n1 = index[..., :-1], index[..., 1:]
    c = curvature
    A = n * (u[..., :-1] + y * c)
    Ab = n * (ubar[..., :-1] + ybar * c)
    d_u_n = u[..., 1:] / n1 - u[..., :-1] / n
    d_1_n = 1.0 / n1 - 1.0 / n
    d_1_n2 = 1.0 / n1**2 - 1.0 / n**2
    H = lagrange[..., None]
    s1 = -A * A * y * d_u_n
    s2 = -A * Ab * y * d_u_n
    s3 = -Ab * Ab * y * d_u_n
    s4 = -H * H * c * d_1_n
    s5 = -(Ab**3) * y * d_1_n2 + c * d_1_n * Ab * ybar * (2.0 * Ab * y - A * ybar)
    sph = torch.stack([s1, s2, s3, s4, s5], -1)
    if quartic is None:
        return sph, torch.zeros_like(sph)
    delta = 8.0 * quartic * (n1 - n)
    asp = torch.stack(
        [delta * y**4, delta * y**3 * ybar, delta * y**2 * ybar**2, torch.zeros_like(y), delta * y * ybar**3], -1
    )
    return sph + asp, asp


def _chromatic_pair(p: Prescription, chromatic_wavelengths: tuple[float, float] | None) -> tuple[float, float]:
    if chromatic_wavelengths is not None:
        a, b = (float(v) for v in chromatic_wavelengths)
        if not (math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0 and a != b):
            raise ValueError(
                f"chromatic_wavelengths must be two different wavelengths > 0 (mm), got {chromatic_wavelengths!r}"
            )
        return (min(a, b), max(a, b))
    if len(set(p.wavelengths)) >= 2:
        return (min(p.wavelengths), max(p.wavelengths))
    if 0.38e-3 <= p.wavelength <= 0.78e-3:
        return (LINE_F, LINE_C)
    return (0.95 * p.wavelength, 1.05 * p.wavelength)  # outside the visible: ±5 % about the primary


def seidel(
    prescription: Prescription,
    wavelength: float | None = None,
    field_height: float | Tensor | None = None,
    *,
    chromatic_wavelengths: tuple[float, float] | None = None,
) -> Seidel:
    """Seidel sums S_I..S_V, wavefront and transverse coefficients, C_L and C_T.

    Parameters
    ----------
    prescription : Prescription
    wavelength : float, optional
        Of the paraxial rays (mm); default the primary wavelength.
    field_height : float or Tensor, optional
        Ideal image height (mm) of the chief ray that normalises S_II..S_V; default the
        prescription's maximum field.
    chromatic_wavelengths : (float, float), optional
        The two wavelengths of δn; default the shortest and longest of the prescription's
        wavelengths; with one wavelength, the F and C lines when it is visible (380–780 nm),
        else 0.95 and 1.05 times it.

    Returns
    -------
    Seidel

    Raises
    ------
    ValueError
        No field given and the prescription has none, a zero field height, or any error of
        :meth:`Prescription.paraxial`.
    """
    px = prescription.paraxial(wavelength)
    if field_height is None:
        if px.field_height is None:
            raise ValueError(
                "the prescription has no field (field_angle or field_height); give seidel(field_height=...) in mm"
            )
        scale = torch.ones_like(px.efl)
        fh = px.field_height
    else:
        fh = torch.as_tensor(field_height, dtype=torch.float64) * torch.ones_like(px.efl)
        if not bool(torch.isfinite(fh).all()) or bool((fh == 0).any()):
            raise ValueError(
                f"field_height must be finite and non-zero (mm), got {fh.detach().reshape(-1)[:3].tolist()}"
            )
        scale = fh / px.chief.y_image
    ybar = px.chief.y * scale[..., None]
    ubar = px.chief.u * scale[..., None]
    t = prescription.tensors()
    y, u = px.marginal.y, px.marginal.u
    lagrange = px.index[..., 0] * (ubar[..., 0] * y[..., 0] - u[..., 0] * ybar[..., 0])
    quartic = t.conic * t.curvature**3 / 8.0 + t.aspheric[..., 0]
    per, asp = seidel_sums(t.curvature, px.index, y, u, ybar, ubar, lagrange, quartic)
    if t.ideal_power is not None:
        # an ideal thin lens images perfectly: it adds no aberration (its ray bending is in u, ubar)
        real_surface = (t.ideal_power == 0).to(per.dtype)[..., None]
        per, asp = per * real_surface, asp * real_surface
    # chromatic sums
    pair = _chromatic_pair(prescription, chromatic_wavelengths)
    idx = prescription.tensors(list(pair)).index
    dn = idx[..., 0, :] - idx[..., 1, :]
    n = px.index
    d_dn_n = dn[..., 1:] / n[..., 1:] - dn[..., :-1] / n[..., :-1]
    A = n[..., :-1] * (u[..., :-1] + y * t.curvature)
    Ab = n[..., :-1] * (ubar[..., :-1] + ybar * t.curvature)
    chrom_s = torch.stack([A * y * d_dn_n, Ab * y * d_dn_n], -1)
    if t.ideal_power is not None:
        chrom_s = chrom_s * (t.ideal_power == 0).to(chrom_s.dtype)[..., None]
    total = per.sum(-2)
    chrom = chrom_s.sum(-2)
    S1, S2, S3, S4, S5 = total.unbind(-1)
    CL, CT = chrom.unbind(-1)
    nu = px.index[..., -1] * u[..., -1]
    wavefront = dict(
        W040=S1 / 8, W131=S2 / 2, W222=S3 / 2, W220=(S3 + S4) / 4, W311=S5 / 2, W220P=S4 / 4, W020=CL / 2, W111=CT
    )
    transverse = dict(
        spherical=S1 / (2 * nu),
        coma_tangential=3 * S2 / (2 * nu),
        coma_sagittal=S2 / (2 * nu),
        astigmatism=S3 / nu,
        field_curvature_sagittal=(S3 + S4) / (2 * nu),
        field_curvature_tangential=(3 * S3 + S4) / (2 * nu),
        petzval=S4 / (2 * nu),
        distortion=S5 / (2 * nu),
        axial_colour=CL / nu,
        lateral_colour=CT / nu,
    )
    wl = prescription.wavelength if wavelength is None else float(wavelength)
    return Seidel(per, total, asp, chrom, chrom_s, wavefront, transverse, fh, wl, pair, nu, lagrange)


def to_lens(
    prescription: Prescription,
    wavelength: float | None = None,
    *,
    field_height: float | Tensor | None = None,
    defocus: float | Tensor = 0.0,
) -> Lens:
    """The paper's :class:`svblur.Lens` of a prescription, through its Seidel sums.

    Each quantity of the ray model is read from the paraxial data (``px``) and the Seidel
    sums (``docs/lenses.md`` explains the reading):

    * ``aperture_radius`` R = ``px.entrance_pupil.radius``;
    * ``pupil_magnification`` M = ``px.pupil_magnification`` (n₀ū₀/(n_k ū_k); only M² is used);
    * ``z1`` = ``px.image_z − px.exit_pupil.z`` (exit pupil to the Gaussian image plane);
    * ``z2`` = ``px.sensor_z − px.exit_pupil.z + defocus`` (exit pupil to the sensor);
    * B..F from W040, W131, W222, W220, W311 by :meth:`Lens.from_wavefront` with the field
      height h = ``field_height`` (θ_max = |M| h / Z1 is then the object-space chief slope).

    Parameters
    ----------
    prescription : Prescription
    wavelength : float, optional
        mm; default the primary wavelength.
    field_height : float or Tensor, optional
        The normalising field (mm); default the prescription's maximum field. B..F do not
        depend on it (to third order) except through rounding.
    defocus : float or Tensor
        Sensor displacement added to Z2 (mm, + away from the lens), from the prescription's own
        sensor (its last thickness; the paraxial focus only when that is ``None``). Count from the
        paraxial focus with ``prescription.refocus(0.0).to_lens(defocus=...)``.

    Raises
    ------
    ValueError
        Object or image space not air (the ray model assumes n = 1 there), no field, an
        exit pupil at infinity, or a sensor at the exit pupil (Z2 <= 0).
    """
    defocus = finite_value("defocus", defocus)
    px = prescription.paraxial(wavelength)
    n0, nk = px.index[..., 0], px.index[..., -1]
    if bool((n0 != 1).any()) or bool((nk != 1).any()):
        raise ValueError("to_lens: the paper's ray model assumes air (n = 1) in object and image space")
    if not bool(torch.isfinite(px.exit_pupil.z).all()):
        raise ValueError(
            "to_lens: the exit pupil is at infinity (image-space telecentric); the ray model needs a finite one"
        )
    s = seidel(prescription, wavelength, field_height)
    z1 = px.image_z - px.exit_pupil.z
    z2 = px.sensor_z - px.exit_pupil.z + torch.as_tensor(defocus, dtype=torch.float64)
    w = s.wavefront
    kw: dict[str, Any] = dict(
        aperture_radius=px.entrance_pupil.radius, z1=z1, z2=z2, pupil_magnification=px.pupil_magnification
    )
    theta = (s.field_height / px.chief.y_image) * px.chief.u[..., 0]
    return (
        Lens.from_wavefront(w["W040"], w["W131"], w["W222"], w["W220"], w["W311"], field_slope=theta.abs(), **kw)
        if bool(torch.isinf(z1).any())
        else Lens.from_wavefront(w["W040"], w["W131"], w["W222"], w["W220"], w["W311"], s.field_height.abs(), **kw)
    )


def thick_lens_data(prescription: Prescription, wavelength: float | None = None) -> dict[str, Tensor]:
    """The paper's thick-lens table quantities (Eq. 1–3) of a prescription.

    All measured along the axis from the rear principal plane P' toward the object, so that
    ``Lens.from_thick_lens(**data, pupil_reading="flipped")`` reads them back:

    * ``t_lens`` = z_P' − z_P (principal-plane separation, the "effective thickness");
    * ``z_enter`` = z_P' − z_EP (entrance pupil);
    * ``z_exit`` = z_P' − z_XP (exit pupil);
    * ``z_obj`` = z_P − z_object (object distance from the front principal plane, inf allowed);
    * ``z_img`` = z_sensor − z_P' (sensor distance from the rear principal plane);
    * ``aperture_radius`` = the entrance-pupil radius.

    With these, Eq. 1 gives M = s'/s = −m_p (the opposite sign of the paraxial pupil
    magnification; only M² enters), Eq. 2–3 give the same Z1 and Z2 as :func:`to_lens`, and the
    pupil imaging law gives f = efl. Undefined (Eq. 1 divides by 0) when the entrance pupil
    lies in the front principal plane (e.g. a thin lens with the stop at the lens).
    """
    px = prescription.paraxial(wavelength)
    zP, zP2 = px.front_principal_z, px.rear_principal_z
    od = torch.as_tensor(prescription.object_distance, dtype=torch.float64) * torch.ones_like(zP)
    return dict(
        t_lens=zP2 - zP,
        z_enter=zP2 - px.entrance_pupil.z,
        z_exit=zP2 - px.exit_pupil.z,
        z_obj=torch.where(torch.isinf(od), od, zP + od),
        z_img=px.sensor_z - zP2,
        aperture_radius=px.entrance_pupil.radius,
    )
