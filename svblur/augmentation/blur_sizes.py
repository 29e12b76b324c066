"""Person-friendly lens-blur parameters: conversion to Seidel coefficients, and random draws.

Two small, separately testable pieces used by :mod:`svblur.augmentation` and
:mod:`svblur.simulate`:

* :func:`blur_sizes_to_lens` / :func:`lens_blur_sizes`: blur sizes in pixels at the image
  corner (defocus, spherical aberration, coma, astigmatism, field curvature), distortion in
  percent at the corner and the aperture (f-number) <-> a :class:`~svblur.optics.Lens` in the
  seed convention of ``model.md`` §2.2.
* :class:`LensParameterSampler`: draws those parameters per sample from ranges or
  distributions with a ``torch.Generator`` (kept apart from the code that applies them).

Definition of a "blur size" (the same for every effect, so sizes add up intuitively): twice the
standard deviation of the PSF along its widest direction, ``2 sqrt(lambda_max(Sigma))``, in
pixels, for that effect alone, evaluated at the corner pixel of the image. For a uniform disk
(pure defocus or pure field curvature) this is exactly the disk radius.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .._checks import as_float64, broadcast_shapes, check_instance, check_range, require_finite_float
from ..optics.lens import Lens

#: The six effects a person sets, in the order they are drawn.
EFFECTS: tuple[str, ...] = ("defocus", "spherical", "coma", "astigmatism", "field_curvature", "distortion")
#: Units of each parameter (for messages, sidecars and docs).
UNITS: dict[str, str] = {
    "defocus": "px",
    "spherical": "px",
    "coma": "px",
    "astigmatism": "px",
    "field_curvature": "px",
    "distortion": "%",
    "f_number": "",
    "sensor_shift": "mm",  # RandomLensBlur with prescriptions (svblur/augmentation/prescriptions.py)
    "aperture_scale": "",
}
#: Hard validity bounds on magnitudes: beyond them the kernels get huge (blur sizes) or the
#: distortion warp leaves its validity range (PSFField allows |E θ²| <= 0.1, i.e. 10 % at the corner).
LIMITS: dict[str, tuple[float, float]] = {
    "defocus": (-64.0, 64.0),
    "spherical": (-64.0, 64.0),
    "coma": (-64.0, 64.0),
    "astigmatism": (-64.0, 64.0),
    "field_curvature": (-64.0, 64.0),
    "distortion": (-10.0, 10.0),
    "f_number": (0.5, 64.0),
    "sensor_shift": (-100.0, 100.0),  # mm; prescriptions.py also keeps the sensor behind the last surface
    "aperture_scale": (0.01, 4.0),
}


@dataclass(frozen=True)
class VirtualCamera:
    """The geometry used to turn pixel blur sizes into a physical :class:`Lens`.

    The blur an effect produces, measured in pixels, depends only on dimensionless
    combinations of the coefficients and this geometry (model.md §4), so these values only
    fix the physical units of the lens that is built; they do not change the blur sizes.

    Parameters
    ----------
    pixel_pitch : float
        Sensor pixel pitch in mm (default 5 µm).
    half_field_angle_deg : float
        Object-space field angle at the image corner, in degrees. Sets the focal length
        ``f = corner_radius / tan(angle)``.
    pupil_magnification : float
        Entrance-to-exit pupil magnification ``M`` (Eq. 1); only ``M**2`` matters.
    wavelength : float or None
        Wavelength in mm for the diffraction floor of the kernels (``None``: no floor, pure
        geometric optics).
    """

    pixel_pitch: float = 0.005
    half_field_angle_deg: float = 20.0
    pupil_magnification: float = 1.0
    wavelength: float | None = None

    def __post_init__(self) -> None:
        require_finite_float("camera.pixel_pitch", self.pixel_pitch, positive=True)
        a = require_finite_float("camera.half_field_angle_deg", self.half_field_angle_deg, positive=True)
        if not a < 80.0:
            raise ValueError(f"camera.half_field_angle_deg must lie in (0, 80), got {a}")
        m = require_finite_float("camera.pupil_magnification", self.pupil_magnification)
        if m == 0.0:
            raise ValueError("camera.pupil_magnification must be non-zero, got 0.0")
        if self.wavelength is not None:
            require_finite_float("camera.wavelength", self.wavelength, positive=True)

    def to_dict(self) -> dict[str, Any]:
        return {
            "pixel_pitch": self.pixel_pitch,
            "half_field_angle_deg": self.half_field_angle_deg,
            "pupil_magnification": self.pupil_magnification,
            "wavelength": self.wavelength,
        }


def corner_radius_px(image_size: tuple[int, int]) -> float:
    """Distance in pixels from the image centre (the optical axis) to the corner pixel centre."""
    h, w = image_size
    return math.hypot((h - 1) / 2.0, (w - 1) / 2.0)


def _corner_radius_mm(image_size: tuple[int, int], pixel_pitch: float) -> float:
    rc = corner_radius_px(image_size)
    # A 1x1 image has no corner away from the axis; use half a pixel so the formulas stay finite.
    return max(rc, 0.5) * pixel_pitch


def blur_sizes_to_lens(
    image_size: tuple[int, int],
    *,
    defocus: float | Tensor = 0.0,
    spherical: float | Tensor = 0.0,
    coma: float | Tensor = 0.0,
    astigmatism: float | Tensor = 0.0,
    field_curvature: float | Tensor = 0.0,
    distortion: float | Tensor = 0.0,
    f_number: float | Tensor = 2.8,
    reference_f_number: float | Tensor | None = None,
    camera: VirtualCamera | None = None,
):
    """Build a :class:`~svblur.optics.Lens` whose blur at the image corner has the given sizes.

    Every argument may be a float or a tensor (all broadcast together to the lens batch
    shape); the conversion is differentiable with respect to tensor arguments.

    Parameters
    ----------
    image_size : (int, int)
        ``(H, W)`` of the image; the corner is the corner pixel, the axis the image centre.
    defocus : float or Tensor
        Defocus blur radius in pixels (the radius of the uniform defocus disk). Positive: the
        sensor lies behind the focus (``z2 > z1``); negative: in front of it.
    spherical : float or Tensor
        Spherical-aberration blur size in px (in focus; constant over the field). Positive
        means under-corrected (``B < 0``, the usual sign for a positive lens, model.md §7).
    coma : float or Tensor
        Coma blur size at the corner in px. Positive: the comet tail points away from the
        axis (``F < 0`` in the seed convention).
    astigmatism : float or Tensor
        Astigmatic (line) blur size at the corner in px, ``C`` alone. Positive: ``C < 0``.
    field_curvature : float or Tensor
        Field-curvature blur radius at the corner in px (a disk, ``D`` alone). Positive:
        ``D < 0`` (the focal surface curves toward the lens, model.md §7).
    distortion : float or Tensor
        Radial distortion at the corner in percent of the image height. Positive: pincushion
        (points move outward), negative: barrel.
    f_number : float or Tensor
        Working f-number ``N = f / (2 R)`` of the aperture actually used.
    reference_f_number : float or Tensor or None
        If given, the sizes above are those at this f-number and the aperture ``f_number``
        rescales them as a real lens stopped up or down does: defocus, astigmatism and field
        curvature scale as ``R``, coma as ``R**2``, spherical aberration as ``R**3``.
        ``None``: the sizes are those at ``f_number``.
    camera : VirtualCamera, optional
        The geometry (pixel pitch, field angle, pupil magnification).

    Returns
    -------
    Lens
        Seed-convention coefficients, with batch shape the broadcast shape of the arguments.

    Notes
    -----
    With the corner sensor point at radius ``s`` (mm), pixel pitch ``p``, pupil magnification
    ``M``, aperture radius ``R``, ``z2 = r z1`` and each effect alone (model.md §4, corrected
    S1-S5 and the centroid formula; the paper's Eq. 11-15 are exact, its first moments are
    missing):

    * defocus ``b_d``: the spot is the pupil disk scaled by ``(1 - r) M``, radius
      ``|1 - r| M R`` (S1 = t²M²R²/4), so ``r = 1 + b_d p / (M R)``;
    * spherical ``b_s``: ``S1 = B² z2² R⁶ / (8 M²)``, so ``B = -√2 M b_s p / (z2 R³)``;
    * coma ``b_c``: the covariance at ``s`` has eigenvalues ``F²R⁴s²/2`` (radial) and
      ``F²R⁴s²/6``, so ``F = -b_c p / (√2 R² s)``;
    * astigmatism ``b_a``: ``mu20 = C² M² R² s⁴ / z2²`` (a line), so
      ``C = -b_a p z2 / (2 M R s²)``;
    * field curvature ``b_f``: ``mu20 = mu02 = D² M² R² s⁴ / (4 z2²)`` (a disk of radius
      ``2 sigma``), so ``D = -b_f p z2 / (M R s²)``;
    * distortion ``d`` %: the centroid moves by the fraction ``-E M² s² / z2²`` (model.md §4),
      so ``E = -(d / 100) z2² / (M² s²)``.

    When effects are combined the model adds their cross terms (for example astigmatism with
    defocus, S2 = ... + C r t w M² R²); the sizes are then the per-effect sizes, not the size
    of the total blur.
    """
    cam = VirtualCamera() if camera is None else check_instance("camera", camera, VirtualCamera,
                                                                 "a svblur.VirtualCamera or None")
    h, w = _check_image_size(image_size)
    p = cam.pixel_pitch
    m = abs(cam.pupil_magnification)
    s = _corner_radius_mm((h, w), p)
    focal = s / math.tan(math.radians(cam.half_field_angle_deg))
    z1 = m * focal  # object at infinity: z1 / M = f (model.md §2.2)

    values = {
        "defocus": defocus,
        "spherical": spherical,
        "coma": coma,
        "astigmatism": astigmatism,
        "field_curvature": field_curvature,
        "distortion": distortion,
    }
    t = {}
    for name, v in values.items():
        lo, hi = LIMITS[name]
        t[name] = check_range(name, as_float64(name, v), low=lo, high=hi)
    lo, hi = LIMITS["f_number"]
    n_use = check_range("f_number", as_float64("f_number", f_number), low=lo, high=hi)
    if reference_f_number is None:
        n_ref = n_use
    else:
        n_ref = check_range("reference_f_number", as_float64("reference_f_number", reference_f_number), low=lo, high=hi)
    device = _common_device(list(t.values()) + [n_use, n_ref])
    t = {k: v.to(device) for k, v in t.items()}
    n_use, n_ref = n_use.to(device), n_ref.to(device)

    r_ref = focal / (2.0 * n_ref)  # aperture radius at which the sizes are specified
    r_use = focal / (2.0 * n_use)
    ratio = 1.0 + t["defocus"] * p / (m * r_ref)
    if bool((ratio <= 0).any()):
        raise ValueError(
            f"defocus must exceed -M R / p = {-(m * r_ref / p).max().item():.3g} px for this camera "
            f"(the sensor would lie at or before the exit pupil), got {t['defocus'].min().item():.3g}"
        )
    z2 = ratio * z1
    coeff_b = -math.sqrt(2.0) * m * t["spherical"] * p / (z2 * r_ref**3)
    coeff_f = -t["coma"] * p / (math.sqrt(2.0) * r_ref**2 * s)
    coeff_c = -t["astigmatism"] * p * z2 / (2.0 * m * r_ref * s**2)
    coeff_d = -t["field_curvature"] * p * z2 / (m * r_ref * s**2)
    coeff_e = -(t["distortion"] / 100.0) * z2**2 / (m**2 * s**2)
    z1_t = torch.full_like(z2, z1)
    shape = broadcast_shapes(*(v.shape for v in (coeff_b, coeff_c, coeff_d, coeff_e, coeff_f, r_use, z2)))

    def full(v: Tensor) -> Tensor:
        return v.expand(shape) if v.shape != shape else v

    return Lens(
        B=full(coeff_b),
        C=full(coeff_c),
        D=full(coeff_d),
        E=full(coeff_e),
        F=full(coeff_f),
        aperture_radius=full(r_use * torch.ones_like(z2)),
        pupil_magnification=full(torch.full_like(z2, cam.pupil_magnification)),
        z1=full(z1_t),
        z2=full(z2),
    )


def lens_blur_sizes(lens, image_size: tuple[int, int], pixel_pitch: float) -> dict[str, Tensor]:
    """The inverse of :func:`blur_sizes_to_lens`: each effect's size at the image corner.

    Works for any lens (a preset, a fitted lens), not only ones built from sizes: it reports
    what each Seidel term alone contributes at the corner pixel, in pixels (distortion in
    percent), by the formulas in the Notes of :func:`blur_sizes_to_lens`. The f-number is
    ``|z1 / M| / (2 R)`` (infinite when ``z1`` is).

    Returns
    -------
    dict
        ``defocus, spherical, coma, astigmatism, field_curvature, distortion, f_number``,
        float64 tensors of the lens batch shape.
    """
    check_instance("lens", lens, Lens, "a svblur.Lens")
    h, w = _check_image_size(image_size)
    p = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    s = _corner_radius_mm((h, w), p)
    m = lens.pupil_magnification.abs()
    rad = lens.aperture_radius
    z1 = lens.z1
    ratio = lens.ratio
    z2 = lens.z2
    out = {
        "defocus": (ratio - 1.0) * m * rad / p,
        "spherical": -lens.B * z2 * rad**3 / (math.sqrt(2.0) * m * p),
        "coma": -math.sqrt(2.0) * lens.F * rad**2 * s / p,
        "astigmatism": -2.0 * lens.C * m * rad * s**2 / (z2 * p),
        "field_curvature": -lens.D * m * rad * s**2 / (z2 * p),
        "distortion": -100.0 * lens.E * m**2 * s**2 / z2**2,
        "f_number": (z1 / m).abs() / (2.0 * rad),
    }
    shape = lens.batch_shape
    return {k: v.expand(shape) if v.shape != shape else v for k, v in out.items()}


def _check_image_size(image_size: object) -> tuple[int, int]:
    if (
        not isinstance(image_size, (tuple, list, torch.Size))
        or len(image_size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in image_size)
    ):
        raise ValueError(f"image_size must be a pair of positive ints (H, W), got {image_size!r}")
    return int(image_size[0]), int(image_size[1])


def _common_device(tensors: Sequence[Tensor]) -> torch.device:
    for t in tensors:
        if t.device.type != "cpu":
            return t.device
    return torch.device("cpu")


# ----------------------------------------------------------------------------------------
# Random parameter draws
# ----------------------------------------------------------------------------------------

SpecLike = Any  # float | (lo, hi) | Mapping | Callable[[int, Generator | None], Tensor]
_KINDS = ("constant", "uniform", "loguniform", "normal", "choice", "callable")


@dataclass(frozen=True)
class EffectDistribution:
    """How one parameter is drawn. Build it with :meth:`parse` from a person-friendly spec.

    Specs accepted by :meth:`parse`:

    * a number ``v``: always ``v``;
    * a pair ``(lo, hi)``: uniform on ``[lo, hi]``;
    * a mapping with exactly one of ``uniform=(lo, hi)``, ``loguniform=(lo, hi)`` (``0 < lo``),
      ``normal=(mean, std)`` (clipped to the parameter's limits), ``choice=[v1, v2, ...]``,
      ``value=v``, and optionally ``p`` (the probability the effect is present at all; absent
      samples get exactly 0) and ``random_sign`` (``True``: the sign is flipped with
      probability 1/2, e.g. for defocus on both sides of the focus);
    * a callable ``f(n, generator) -> Tensor[n]``.
    """

    name: str
    kind: str
    args: tuple[float, ...] = ()
    p: float = 1.0
    random_sign: bool = False
    fn: Callable[[int, torch.Generator | None], Tensor] | None = field(default=None, compare=False)

    @classmethod
    def parse(cls, name: str, spec: SpecLike) -> EffectDistribution:
        lo_lim, hi_lim = LIMITS[name]
        if isinstance(spec, EffectDistribution):
            return spec
        if callable(spec) and not isinstance(spec, (Mapping, Sequence)):
            return cls(name, "callable", fn=spec)
        if isinstance(spec, (int, float)) and not isinstance(spec, bool):
            v = require_finite_float(name, spec)
            _check_in_limits(name, (v,), lo_lim, hi_lim)
            return cls(name, "constant", (v,))
        if isinstance(spec, (tuple, list)):
            if len(spec) != 2:
                raise ValueError(f"{name}: a range must be a pair (low, high), got {spec!r}")
            lo, hi = (require_finite_float(f"{name}[{i}]", v) for i, v in enumerate(spec))
            return cls._range(name, "uniform", lo, hi)
        if isinstance(spec, Mapping):
            known = {"uniform", "loguniform", "normal", "choice", "value", "p", "random_sign"}
            unknown = set(spec) - known
            if unknown:
                raise ValueError(f"{name}: unknown key(s) {sorted(unknown)}; allowed: {sorted(known)}")
            kinds = [k for k in ("uniform", "loguniform", "normal", "choice", "value") if k in spec]
            if len(kinds) != 1:
                raise ValueError(
                    f"{name}: give exactly one of uniform/loguniform/normal/choice/value, got {sorted(spec)}"
                )
            p = require_finite_float(f"{name}.p", spec.get("p", 1.0))
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}.p must lie in [0, 1], got {p}")
            sign = spec.get("random_sign", False)
            if not isinstance(sign, bool):
                raise TypeError(f"{name}.random_sign must be a bool, got {type(sign).__name__}")
            kind = kinds[0]
            val = spec[kind]
            if kind == "value":
                base = cls.parse(name, require_finite_float(name, val))
            elif kind == "choice":
                if not isinstance(val, (tuple, list)) or len(val) == 0:
                    raise ValueError(f"{name}.choice must be a non-empty list of numbers, got {val!r}")
                vals = tuple(require_finite_float(f"{name}.choice[{i}]", v) for i, v in enumerate(val))
                _check_in_limits(name, vals, lo_lim, hi_lim)
                base = cls(name, "choice", vals)
            else:
                if not isinstance(val, (tuple, list)) or len(val) != 2:
                    raise ValueError(f"{name}.{kind} must be a pair of numbers, got {val!r}")
                a, b = (require_finite_float(f"{name}.{kind}[{i}]", v) for i, v in enumerate(val))
                if kind == "normal":
                    if b < 0:
                        raise ValueError(f"{name}.normal std must be >= 0, got {b}")
                    _check_in_limits(name, (a,), lo_lim, hi_lim)
                    base = cls(name, "normal", (a, b))
                else:
                    base = cls._range(name, kind, a, b)
            if sign:
                _check_in_limits(name, tuple(-v for v in base.args if base.kind != "normal"), lo_lim, hi_lim)
            return cls(name, base.kind, base.args, p, sign)
        raise TypeError(
            f"{name} must be a number, a (low, high) pair, a mapping or a callable, got {type(spec).__name__}"
        )

    @classmethod
    def _range(cls, name: str, kind: str, lo: float, hi: float) -> EffectDistribution:
        if lo > hi:
            raise ValueError(f"{name}: range low must be <= high, got ({lo}, {hi})")
        if kind == "loguniform" and lo <= 0:
            raise ValueError(f"{name}.loguniform needs 0 < low, got ({lo}, {hi})")
        _check_in_limits(name, (lo, hi), *LIMITS[name])
        if lo == hi:
            return cls(name, "constant", (lo,))
        return cls(name, kind, (lo, hi))

    @property
    def always_zero(self) -> bool:
        """True when every draw is exactly 0: the effect is disabled and costs nothing."""
        if self.p == 0.0:
            return True
        return self.kind in ("constant", "choice") and all(v == 0.0 for v in self.args)

    def max_abs(self) -> float:
        """An upper bound of ``|value|`` (for the worst-case plan); callables: the limit."""
        lo, hi = LIMITS[self.name]
        if self.always_zero:
            return 0.0
        if self.kind in ("constant", "choice", "uniform", "loguniform"):
            return max(abs(v) for v in self.args)
        if self.kind == "normal":
            mean, std = self.args
            return min(abs(mean) + 4.0 * std, max(abs(lo), abs(hi)))
        return max(abs(lo), abs(hi))

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``n`` values (float64, CPU unless the generator lives elsewhere)."""
        device = generator.device if generator is not None else torch.device("cpu")

        def uniform01(m: int) -> Tensor:
            return torch.rand(m, generator=generator, device=device, dtype=torch.float64)

        if self.kind == "constant":
            out = torch.full((n,), self.args[0], device=device, dtype=torch.float64)
        elif self.kind == "uniform":
            lo, hi = self.args
            out = lo + (hi - lo) * uniform01(n)
        elif self.kind == "loguniform":
            lo, hi = self.args
            out = torch.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * uniform01(n))
        elif self.kind == "normal":
            mean, std = self.args
            lo, hi = LIMITS[self.name]
            out = (mean + std * torch.randn(n, generator=generator, device=device, dtype=torch.float64)).clamp(lo, hi)
        elif self.kind == "choice":
            idx = torch.randint(len(self.args), (n,), generator=generator, device=device)
            out = torch.tensor(self.args, dtype=torch.float64, device=device)[idx]
        else:
            assert self.fn is not None
            out = self.fn(n, generator)
            if not isinstance(out, Tensor) or out.shape != (n,):
                raise ValueError(
                    f"{self.name}: the callable must return a tensor of shape ({n},), got "
                    f"{getattr(out, 'shape', type(out).__name__)}"
                )
            out = check_range(self.name, out.to(torch.float64), low=LIMITS[self.name][0], high=LIMITS[self.name][1])
        if self.random_sign:
            flip = uniform01(n) < 0.5
            out = torch.where(flip, -out, out)
        if self.p < 1.0:
            present = uniform01(n) < self.p
            out = torch.where(present, out, torch.zeros_like(out))
        return out

    def describe(self) -> str:
        unit = UNITS[self.name]
        if self.always_zero:
            return "off"
        if self.kind == "constant":
            s = f"{self.args[0]:g}{unit}"
        elif self.kind in ("uniform", "loguniform"):
            s = f"{self.kind}[{self.args[0]:g}, {self.args[1]:g}]{unit}"
        elif self.kind == "normal":
            s = f"normal({self.args[0]:g}, {self.args[1]:g}){unit}"
        elif self.kind == "choice":
            s = f"choice{list(self.args)}{unit}"
        else:
            s = "callable"
        if self.random_sign:
            s = "±" + s
        if self.p < 1.0:
            s += f" with p={self.p:g}"
        return s


def _check_in_limits(name: str, values: Sequence[float], lo: float, hi: float) -> None:
    for v in values:
        if not lo <= v <= hi:
            raise ValueError(f"{name} must lie in [{lo:g}, {hi:g}] {UNITS[name]}, got {v:g}")


class LensParameterSampler:
    """Draws person-friendly lens parameters per sample (kept apart from applying them).

    Parameters
    ----------
    defocus, spherical, coma, astigmatism, field_curvature : spec
        Blur sizes in pixels at the image corner (see :func:`blur_sizes_to_lens` for the
        definitions and signs; :class:`EffectDistribution` for the accepted specs).
    distortion : spec
        Distortion at the corner in percent.
    f_number : spec
        Working f-number.

    Calling the sampler returns a dict of float64 tensors of shape ``(batch_size,)``, one per
    parameter, drawn in a fixed order with ``generator`` (``None``: torch's default CPU
    generator, so ``torch.manual_seed`` makes draws reproducible).
    """

    names: tuple[str, ...] = EFFECTS + ("f_number",)

    def __init__(
        self,
        defocus: SpecLike = 0.0,
        spherical: SpecLike = 0.0,
        coma: SpecLike = 0.0,
        astigmatism: SpecLike = 0.0,
        field_curvature: SpecLike = 0.0,
        distortion: SpecLike = 0.0,
        f_number: SpecLike = 2.8,
    ) -> None:
        specs = dict(
            defocus=defocus,
            spherical=spherical,
            coma=coma,
            astigmatism=astigmatism,
            field_curvature=field_curvature,
            distortion=distortion,
            f_number=f_number,
        )
        self.distributions: dict[str, EffectDistribution] = {
            k: EffectDistribution.parse(k, v) for k, v in specs.items()
        }
        fn = self.distributions["f_number"]
        if fn.always_zero or (fn.kind != "callable" and fn.p < 1.0):
            raise ValueError("f_number must always be drawn (> 0); it cannot be off or have p < 1")

    def __call__(
        self, batch_size: int, *, generator: torch.Generator | None = None, same_on_batch: bool = False
    ) -> dict[str, Tensor]:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 0:
            raise ValueError(f"batch_size must be an int >= 0, got {batch_size!r}")
        n = 1 if same_on_batch and batch_size > 0 else batch_size
        out = {}
        for name in self.names:
            v = self.distributions[name].sample(n, generator).cpu()
            out[name] = v.expand(batch_size).clone() if n != batch_size else v
        return out

    @property
    def active_effects(self) -> tuple[str, ...]:
        """Effects that can be non-zero (disabled ones cost nothing downstream)."""
        return tuple(k for k in EFFECTS if not self.distributions[k].always_zero)

    def worst_case(self) -> dict[str, float]:
        """The largest magnitude each parameter can take (for plans and cost estimates)."""
        out = {k: self.distributions[k].max_abs() for k in EFFECTS}
        fn = self.distributions["f_number"]
        if fn.kind in ("constant", "choice", "uniform", "loguniform"):
            out["f_number"] = min(fn.args)
        else:
            out["f_number"] = LIMITS["f_number"][0]
        return out

    def describe(self) -> dict[str, str]:
        return {k: d.describe() for k, d in self.distributions.items()}

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v}" for k, v in self.describe().items())
        return f"LensParameterSampler({inner})"
