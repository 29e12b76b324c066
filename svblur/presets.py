"""The paper's two optical systems as ready-made lenses, with sensors to image them on.

The geometry comes from the paper's Tables 1 and 2 through :meth:`svblur.Lens.from_thick_lens`
(``docs/model.md`` §3). The paper publishes no Seidel coefficients, so the coefficients here
are **estimates** (``docs/model.md`` §7): magnitudes from third-order thin-lens theory (camera)
or from what a well-corrected MWIR design allows (telescope), signs in the seed convention.
Each function's docstring lists every assumption.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

from torch import Tensor

from ._checks import Number, check_choice
from .lenses import Prescription, Surface
from .optics.lens import Lens

__all__ = [
    "Sensor", "SENSORS", "PRESETS", "ir_telescope", "single_lens_camera",
    "PRESCRIPTIONS", "cooke_triplet", "double_gauss", "achromat", "plano_convex", "table2_singlet",
]


@dataclass(frozen=True)
class Sensor:
    """A pixel grid on the sensor plane.

    Attributes
    ----------
    pixel_pitch : float
        Pixel pitch p in mm (square pixels).
    image_size : tuple of int
        (H, W) in pixels; the optical axis is at the image centre.
    wavelength : float
        Design wavelength λ in mm (sets the diffraction floor (0.42 λ N)²).
    """

    pixel_pitch: float
    image_size: tuple[int, int]
    wavelength: float

    def __post_init__(self) -> None:
        if not (isinstance(self.pixel_pitch, (int, float)) and self.pixel_pitch > 0):
            raise ValueError(f"pixel_pitch must be a number > 0 (mm), got {self.pixel_pitch!r}")
        if not (isinstance(self.wavelength, (int, float)) and self.wavelength > 0):
            raise ValueError(f"wavelength must be a number > 0 (mm), got {self.wavelength!r}")
        size = tuple(self.image_size)
        if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
            raise ValueError(f"image_size must be (H, W) positive ints, got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)

    @property
    def half_diagonal(self) -> float:
        """Distance (mm) from the image centre to a corner."""
        h, w = self.image_size
        return 0.5 * self.pixel_pitch * (h * h + w * w) ** 0.5

    def pixel_pitch_for(self, image_size: tuple[int, int]) -> float:
        """Pixel pitch (mm) that maps a picture of ``image_size`` onto this sensor.

        The picture spans the sensor height, ``p' = p·H_sensor/H``, unless its corners would
        then lie beyond the sensor's corners (a wider aspect ratio): then it spans the sensor
        diagonal, ``p' = p·D_sensor/D``. Either way the picture sees at most the field of view
        the lens was designed for.
        """
        h, w = (int(v) for v in image_size)
        if h < 1 or w < 1:
            raise ValueError(f"image_size must be (H, W) positive ints, got {image_size!r}")
        hs, ws = self.image_size
        by_height = hs / h
        by_diagonal = ((hs * hs + ws * ws) / (h * h + w * w)) ** 0.5
        return self.pixel_pitch * min(by_height, by_diagonal)


# Table 1 (IR telescope) and Table 2 (single-lens camera), lengths in mm (Z_Obj converted).
_TABLE1 = dict(t_lens=24.1078, z_enter=136.2007, z_exit=38.2355, z_obj=100.0e3, z_img=58.0355, r_ap=31.0)
_TABLE2 = dict(t_lens=0.7157, z_enter=1.5079, z_exit=1.0767, z_obj=10.0e3, z_img=3.0834, r_ap=0.94)


def _aperture(r_ap: float, aperture_reading: str) -> float:
    check_choice("aperture_reading", aperture_reading, ("radius", "diameter"))
    return r_ap if aperture_reading == "radius" else r_ap / 2.0


def ir_telescope(defocus: Number | Tensor = 0.0, *, aperture_reading: str = "radius") -> Lens:
    """The four-lens MWIR telescope of Table 1 (λ = 4 µm), well corrected.

    Parameters
    ----------
    defocus : float or Tensor
        Sensor displacement (mm) from the table's Z_Img, away from the lens. The paper's
        defocused case is ``defocus=0.2``.
    aperture_reading : {"radius", "diameter"}
        How R_Ap = 31 mm is read. ``"radius"`` (default, F/0.94 as printed) or ``"diameter"``
        (F/1.87, closer to a typical cooled MWIR lens).

    Returns
    -------
    Lens
        Geometry (``docs/model.md`` §3, pupil distances as printed): f = 58.030 mm from the
        pupil imaging law, M = −0.34111, Z1 = 19.828 mm (object at 100 m), Z2 = 19.800 mm +
        ``defocus`` (the "focused" sensor sits 28 µm inside the Gaussian focus).

    Notes
    -----
    Assumed coefficients (estimates within the §7 bounds for a well-corrected design;
    the paper gives none):

    ==== ============= ==================================================
    B    −4e-9 mm⁻³    marginal transverse spherical f·B·R³ ≈ 6.9 µm
    F    +3e-7 mm⁻²    tangential coma 3F R² f θ ≈ 5 µm at θ = 0.1
    C    −1.5e-4 mm⁻¹  astigmatic blur 2C R θ² f ≈ 5.4 µm at θ = 0.1
    D    −2.0e-4 mm⁻¹  sagittal field curvature, same sign as C (undercorrected)
    E    +0.5          distortion −E θ² = −0.5 % at θ = 0.1 (barrel)
    ==== ============= ==================================================

    With :data:`SENSORS` ``["ir_telescope"]`` (640×512 × 15 µm, θ up to 0.105): in focus the
    geometric PSF has σ ≈ 5 µm (0.35 px) on axis and ≈ 3 µm at the corner, below a pixel and
    the 4.6 µm Airy radius; at ``defocus=0.2`` it is nearly a uniform disk of radius ≈ 92 µm,
    σ ≈ 3.2 px on axis to 3.5 px at the corner, symmetric and without visible coma, as the
    paper describes. Distortion and coma move the corner centroid by ≈ 1.9 px.
    """
    T = _TABLE1
    return Lens.from_thick_lens(
        T["t_lens"], T["z_enter"], T["z_exit"], T["z_obj"], T["z_img"],
        _aperture(T["r_ap"], aperture_reading),
        B=-4.0e-9, C=-1.5e-4, D=-2.0e-4, E=0.5, F=3.0e-7,
        pupil_reading="as_printed", defocus=defocus,
    )


def single_lens_camera(defocus: Number | Tensor = 0.0, *, aperture_reading: str = "diameter") -> Lens:
    """The single spherical lens of Table 2 (phone camera, λ = 587 nm), strongly aberrated.

    Parameters
    ----------
    defocus : float or Tensor
        Sensor displacement (mm) from the table's Z_Img, away from the lens. The table's sensor
        lies 84 µm beyond the Gaussian focus; ``defocus ≈ −0.084`` puts it at the paraxial
        focus, where the on-axis blur is smallest.
    aperture_reading : {"diameter", "radius"}
        How R_Ap = 0.94 mm is read. Default ``"diameter"``: R = 0.47 mm, F/3.2 — a typical
        single-element phone lens. ``"radius"`` (as printed) gives F/1.6, unusually fast for
        a singlet, and blur 4–8× larger (``docs/model.md`` §3, §7).

    Returns
    -------
    Lens
        Geometry with the *flipped* pupil reading of ``docs/model.md`` §3 (the printed signs
        give f = −3.0 mm): entrance pupil 0.792 mm in front of the front principal plane, exit
        pupil virtual 1.077 mm in front of the rear one, f = +2.998 mm, M = −1.359 (only M²
        matters), Z1 = 4.076 mm (object at 10 m), Z2 = 4.160 mm + ``defocus``.

    Notes
    -----
    Assumed coefficients (thin-lens third-order estimates of §7 for n = 1.5, minimum-
    spherical shape; signs in the seed convention):

    ==== ================ ================================================================
    B    −0.0397 mm⁻³     −[(n/(n−1))² − n/(n+2)]/(8f³): undercorrected spherical aberration
    F    +8e-3 mm⁻²       1/(4(n+2)f²), coma of the best shape (larger with a displaced stop)
    C    −0.167 mm⁻¹      −1/(2f): astigmatism, tangential surface curving toward the lens
    D    −0.278 mm⁻¹      −(1 + 1/n)/(2f): sagittal field curvature
    E    +0.3             a few tenths, since the stop is displaced from the lens (barrel)
    ==== ================ ================================================================

    With :data:`SENSORS` ``["single_lens_camera"]`` (480×640 × 1.4 µm, 10.2° at the corner)
    and the default diameter reading, σ grows from about 8 px on axis to about 18 px at the
    corner at ``defocus=0``, and from about 3 px to about 13 px at ``defocus=-0.084``.
    The third-order model is extrapolated beyond the paper's 10° field.
    """
    T = _TABLE2
    return Lens.from_thick_lens(
        T["t_lens"], T["z_enter"], T["z_exit"], T["z_obj"], T["z_img"],
        _aperture(T["r_ap"], aperture_reading),
        B=-0.0397, C=-0.167, D=-0.278, E=0.3, F=8.0e-3,
        pupil_reading="flipped", defocus=defocus,
    )


#: Sensors for the presets. ``ir_telescope``: the 640×512 × 15 µm MWIR detector assumed in
#: ``docs/model.md`` §7 (stored as (H, W) = (512, 640)); ``single_lens_camera``: 480×640 at
#: 1.4 µm, which puts the paper's 10° field at the image corner.
SENSORS: dict[str, Sensor] = {
    "ir_telescope": Sensor(pixel_pitch=0.015, image_size=(512, 640), wavelength=4.0e-3),
    "single_lens_camera": Sensor(pixel_pitch=1.4e-3, image_size=(480, 640), wavelength=587e-6),
}

#: Preset constructors by name (each takes ``defocus=`` in mm).
PRESETS: dict[str, Callable[..., Lens]] = {
    "ir_telescope": ir_telescope,
    "single_lens_camera": single_lens_camera,
}


# ----------------------------------------------------------------------------- real lenses
# Prescriptions (svblur.lenses) read from the lens files shipped in svblur/lenses/files/.
def _lens_file(name: str) -> Prescription:
    with resources.as_file(resources.files("svblur.lenses").joinpath("files").joinpath(name)) as path:
        return Prescription.from_zemax(path)


def cooke_triplet() -> Prescription:
    """Cooke triplet f/5, efl 50.02 mm, 40° full field, SK16/F2/SK16 (the Zemax sample lens;
    ``svblur/lenses/files/cooke_triplet.zmx``, UTF-16). The sensor sits where the file puts it,
    0.23 mm inside the paraxial focus."""
    return _lens_file("cooke_triplet.zmx")


def double_gauss() -> Prescription:
    """Double Gauss f/3, efl 99.50 mm, 28° full field, SK2/SK16/F5 (the Zemax sample lens;
    ``svblur/lenses/files/double_gauss.zmx``, UTF-8)."""
    return _lens_file("double_gauss.zmx")


def achromat() -> Prescription:
    """Cemented achromatic doublet, efl 100.07 mm, N-BK7/SF5, Ø25.4 mm, EPD 12.7 mm, ±3° field
    (Thorlabs AC254-100-A catalog prescription; ``svblur/lenses/files/achromat_AC254-100.zmx``)."""
    return _lens_file("achromat_AC254-100.zmx")


def plano_convex() -> Prescription:
    """Plano-convex N-BK7 singlet, efl 49.83 mm, EPD 10 mm, ±5° field (Thorlabs LA1131;
    ``svblur/lenses/files/plano_convex_LA1131.zmx``)."""
    return _lens_file("plano_convex_LA1131.zmx")


# Table 2 singlet: plano-convex N-BK7 lens behind a front stop, solved (Newton on the three
# table numbers) so that its thick-lens data (svblur.lenses.seidel.thick_lens_data) are the table's.
_TABLE2_R1 = 1.5494223432677725
_TABLE2_T = 2.1005683286014483
_TABLE2_STOP_GAP = 0.7922


def table2_singlet(aperture_reading: str = "diameter") -> Prescription:
    """A real singlet whose thick-lens data reproduce the paper's Table 2.

    A flat aperture stop 0.7922 mm in front of a plano-convex N-BK7 lens (R1 = 1.54942 mm,
    centre thickness 2.10057 mm, flat back), object 10 m in front of the front principal
    plane, sensor 3.0834 mm behind the rear principal plane, 10° field. Its
    :func:`svblur.lenses.seidel.thick_lens_data` give T_Lens = 0.7157, Z_Enter = 1.5079,
    Z_Exit = 1.0767, Z_Img = 3.0834 mm and Z_Obj = 10 m to 1e-9 mm (all measured from the rear
    principal plane toward the object: the paper's "flipped" reading, ``docs/model.md`` §3),
    so f = 2.998 mm. ``aperture_reading`` as in :func:`single_lens_camera`: the stop's
    semi-diameter is R_Ap/2 = 0.47 mm (``"diameter"``, F/3.2) or 0.94 mm (``"radius"``).
    """
    sd = 0.47 if check_choice("aperture_reading", aperture_reading, ("radius", "diameter")) == "diameter" else 0.94
    surfaces = [
        Surface(math.inf, _TABLE2_STOP_GAP, stop=True, semi_diameter=sd),
        Surface(_TABLE2_R1, _TABLE2_T, "N-BK7"),
        Surface(math.inf, None),
    ]
    probe = Prescription(surfaces, object_distance=10.0e3 - _TABLE2_STOP_GAP, field_angle=10.0)
    px = probe.paraxial()
    last = float(px.rear_principal_z) + _TABLE2["z_img"] - float(px.surface_z[-1])
    return probe.replace(surfaces=surfaces[:-1] + [Surface(math.inf, last)])


#: Real-lens preset constructors by name (each returns a svblur.Prescription).
PRESCRIPTIONS: dict[str, Callable[..., Prescription]] = {
    "cooke_triplet": cooke_triplet,
    "double_gauss": double_gauss,
    "achromat": achromat,
    "plano_convex": plano_convex,
    "table2_singlet": table2_singlet,
}
