"""Lens-aberration blur for training pipelines: ``RandomLensBlur`` and ``LensBlur``.

* :class:`RandomLensBlur` is a kornia intensity augmentation (it works inside
  :class:`kornia.augmentation.AugmentationSequential`). The blur leaves masks, boxes and
  keypoints untouched; the distortion (a geometric effect) moves them the way it moves the
  image: masks are remapped with nearest-neighbour sampling, keypoints and boxes go through the
  same distortion map (a box becomes the box enclosing its distorted outline). Each sample
  gets its own lens, drawn from person-friendly parameters (blur sizes
  in pixels at the image corner, distortion in percent, the f-number), converted to Seidel
  coefficients by :func:`blur_sizes_to_lens` (formulas in its docstring and in
  ``docs/augmentation.md``). Raw :class:`~svblur.optics.Lens` objects and preset names are
  accepted too.
* :class:`LensBlur` applies one known lens (or one set of blur sizes) to every input.

Both simulate only what the input calls for (see :func:`plan_lens_blur`): a zero coefficient
costs nothing; the skew-normal model is used only where coma (F) makes the PSF skewed
(``model="geometric"``, the default; every third moment carries a factor F, model.md §0); a PSF below a pixel
everywhere is the identity (the sample is not touched); a field that does not vary across the
image is one FFT convolution; distortion is a geometric warp (bilinear ``grid_sample``, what
kornia's ``remap`` wraps) applied only where E ≠ 0. ``explain()`` says what will be computed.

The whole batch is blurred by one batched operator call with per-sample PSF fields
(:class:`~svblur.field.PSFField` kernels ``[n, 1, gy, gx, K, K]`` and
:class:`~svblur.operator.SpatiallyVaryingBlur`): no Python loop over samples.
"""
from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F_nn
from kornia.augmentation import IntensityAugmentationBase2D
from kornia.geometry.boxes import Boxes
from kornia.geometry.keypoints import Keypoints
from torch import Tensor, nn

from .. import presets
from .._checks import (
    check_choice,
    check_generator,
    check_has_data,
    check_instance,
    require_finite_float,
    shape4,
    to_bchw,
    user_stacklevel,
)
from ..field import (  # the distortion map D and D⁻¹ (px)
    distort,
    distortion_coefficient,
    render_prescription,  # LensBlur(prescription): real rays (RAYS)
    undistort,
)
from ..operator.eager import eager_under_compile
from ..optics.lens import Lens
from ..psf.registry import default_model, get_model, is_prescription
from ._render import (  # noqa: F401 - the renderer; its public names are re-exported
    LensBlurPlan,
    _MetaShape,
    _render,
    active_effects,
    lens_blur,
    plan_lens_blur,
)
from .blur_sizes import (  # noqa: F401 - lens_blur_sizes is re-exported
    EFFECTS,
    EffectDistribution,
    LensParameterSampler,
    VirtualCamera,
    blur_sizes_to_lens,
    lens_blur_sizes,
)
from .options import BOUNDARIES, DEFAULT_RENDER_OPTIONS, FAST_RENDER_OPTIONS, MODELS, RenderOptions  # noqa: F401
from .prescriptions import (  # RandomLensBlur(lenses=prescriptions): real lenses
    PrescriptionPool,
    check_layer_arguments,
    is_prescription_pool,
    pop_prescription_model,
    resolve_tolerances,
)

__all__ = [
    "RandomLensBlur",
    "LensBlur",
    "LensBlurPlan",
    "LensParameterSampler",
    "EffectDistribution",
    "VirtualCamera",
    "blur_sizes_to_lens",
    "lens_blur_sizes",
    "lens_blur",
    "plan_lens_blur",
    "seed_worker",
    "EFFECTS",
    "RenderOptions",
    "DEFAULT_RENDER_OPTIONS",
    "FAST_RENDER_OPTIONS",
]


# ----------------------------------------------------------------------------------------
# lens sources: Lens objects, presets, blur sizes
# ----------------------------------------------------------------------------------------
def _preset_lens(name: str) -> tuple[Lens, float]:
    check_choice("lens", name, sorted(presets.PRESETS))
    lens = presets.PRESETS[name]()
    return lens, float(presets.SENSORS[name].pixel_pitch)


def _resolve_lens_pool(lenses: Any, pixel_pitch: float | None) -> tuple[Lens, float]:
    """A pool of lenses (Lens, preset name, or a sequence of them) as a Lens [N] on one pitch."""
    items = list(lenses) if isinstance(lenses, (list, tuple)) else [lenses]
    if not items:
        raise ValueError("lenses must not be empty")
    resolved: list[tuple[Lens, float | None]] = []
    for i, item in enumerate(items):
        if isinstance(item, str):
            lens, pitch = _preset_lens(item)
            resolved.append((lens, pitch if pixel_pitch is None else None))
        elif isinstance(item, Lens):
            if item.ndim > 1:
                raise ValueError(f"lenses[{i}] must have batch shape () or (N,), got {tuple(item.batch_shape)}")
            resolved.append((item, None))
        else:
            raise TypeError(f"lenses[{i}] must be a svblur.Lens or a preset name, got {type(item).__name__}")
    if pixel_pitch is None:
        pitches = [p for _, p in resolved if p is not None]
        if len(pitches) != len(resolved):
            raise ValueError("pixel_pitch (mm) is required for raw Lens objects (presets carry their own)")
        common = float(pitches[0])
    else:
        common = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    flat = []
    for lens, own_pitch in resolved:
        lens = lens.detach()
        if own_pitch is not None:
            lens = lens.scaled(common / own_pitch)  # every length x k: the same blur in px at the common pitch
        if lens.ndim == 0:
            flat.append(lens.broadcast())
        else:
            flat.extend(lens[j] for j in range(lens.batch_shape[0]))
    return Lens.stack([item.broadcast() for item in flat]), common


def _apply_defocus_px(lens: Lens, defocus_px: Tensor, pixel_pitch: float) -> Lens:
    """Move the sensor of ``lens`` so that the defocus disk radius changes by ``defocus_px``.

    The defocus disk radius is ``(r − 1) M R / p`` (signed, :func:`lens_blur_sizes`), so the new
    sensor distance is ``z2' = z2 + defocus_px · p · z1 / (M R)`` (finite z1 only).
    """
    if not bool((defocus_px != 0).any()):
        return lens
    if not bool(torch.isfinite(lens.z1).all()):
        raise ValueError("a defocus offset needs a lens with finite z1 (the lens is focused at the front focal point)")
    m = lens.pupil_magnification.abs()
    z2 = lens.z2 + defocus_px.to(lens.z2.device) * pixel_pitch * lens.z1 / (m * lens.aperture_radius)
    if bool((z2 <= 0).any()):
        raise ValueError(f"defocus offset {defocus_px.min().item():.3g} px puts the sensor behind the exit pupil")
    return lens.replace(z2=z2)


# ----------------------------------------------------------------------------------------
# LensBlur: one fixed lens
# ----------------------------------------------------------------------------------------
class LensBlur(nn.Module):
    """Blur every input with one known lens (a fixed-lens ``nn.Module``).

    Parameters
    ----------
    lens : Lens, str or mapping
        * a :class:`~svblur.optics.Lens` (batch shape ``()``, ``(C,)`` per channel, or per
          sample ``(B,)``/``(B, 1)``/``(B, C)``); needs ``pixel_pitch``;
        * a preset name (``svblur.presets.PRESETS``), using its sensor's pixel pitch unless
          ``pixel_pitch`` is given;
        * a :class:`svblur.Prescription` (a real lens; needs ``pixel_pitch``): blurred by its
          real-ray field (``svblur.PSFField(prescription)``, docs/real_rays.md), real distortion
          included; ``channels="rgb"`` (or a ``SpectralResponse``) gives per-channel colour.
          ``model=`` is read from the catalogue as for ``PSFField``: ``"real_rays"`` (default) or
          ``"diffraction"`` (the real exit pupil) trace the lens, a third-order model runs on its
          ``to_lens()`` through the batched renderer;
        * a mapping of blur sizes (keys of :func:`blur_sizes_to_lens`: ``defocus``,
          ``spherical``, ``coma``, ``astigmatism``, ``field_curvature`` in px at the corner,
          ``distortion`` in %, ``f_number``, ``reference_f_number``): the lens is built for each
          input size so that the corner of *that* image sees these sizes.
    pixel_pitch : float, optional
        mm. For blur sizes it defaults to ``camera.pixel_pitch``.
    camera : VirtualCamera, optional
        Geometry for blur sizes.
    options : RenderOptions or mapping, optional
        Render options (default :data:`DEFAULT_RENDER_OPTIONS`: accuracy first).
    tolerances : svblur.Tolerances or "standard", optional
        With a Prescription: one manufactured copy drawn now (with ``generator``) and kept as this
        layer's lens (``tolerance_errors`` records its errors, ``nominal_prescription`` the design).
    generator : torch.Generator, optional
        The draw of ``tolerances``.
    **overrides
        Any :class:`RenderOptions` field (``model``, ``boundary``, ``grid``, ``kernel_size``,
        ``tolerance``, ``max_grid``, ``max_kernel_size``, ``n_sigma``, ``identity_radius``,
        ``window``, ``psf_kwargs``, ``exact_corners``, ``check_finite``), as for :func:`lens_blur`.

    Attributes
    ----------
    options : RenderOptions
    last_plan : LensBlurPlan or None
        What the last call computed (grid, kernel size, a capped kernel, the operator path).

    Notes
    -----
    The PSF field and operator are cached per input size, dtype and device when the lens does
    not require grad. Lens tensors that require grad are differentiated through
    (``torch.autograd.gradcheck`` holds in float64). The forward is excluded from
    ``torch.compile`` graphs (``torch.compiler.disable``): a compiled training step runs it
    eagerly, at eager speed.
    """

    def __init__(
        self,
        lens: Lens | str | Mapping[str, Any],
        pixel_pitch: float | None = None,
        *,
        camera: VirtualCamera | None = None,
        options: RenderOptions | Mapping[str, Any] | None = None,
        tolerances: Any = None,
        generator: torch.Generator | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        check_generator("generator", generator)
        self.channels = overrides.pop("channels", None)  # a Prescription's colour channels (docs/real_rays.md)
        self.tolerance_errors: list[dict[str, Any]] | None = None
        self.nominal_prescription: Any = None
        if tolerances is not None:  # one manufactured copy, drawn now: this layer's fixed lens
            if not is_prescription(lens):
                raise ValueError("tolerances= needs lens to be a svblur.Prescription")
            chosen = get_model(overrides.get("model", default_model("prescription")), "prescription")
            path = chosen.name if "prescription" in chosen.compute else "to_lens"
            budget = resolve_tolerances(tolerances, [lens], path)[0]  # type: ignore
            if budget is not None:
                values = budget.draw(generator)[0]
                self.tolerance_errors = budget.errors(values)
                self.nominal_prescription = lens
                lens = budget.apply(lens, values)  # type: ignore[arg-type,assignment]
        self.prescription: Any = None
        self.prescription_model: str | None = None
        if is_prescription(lens):  # the catalogue: a real-lens model traces it, a third-order one uses to_lens()
            model = get_model(overrides.get("model", default_model("prescription")), "prescription")
            if "prescription" in model.compute:
                overrides.pop("model", None)
                self.prescription_model = model.name
            else:
                lens = lens.to_lens()  # type: ignore[union-attr]  # a Prescription (is_prescription)
        self.options = RenderOptions.resolve(options, DEFAULT_RENDER_OPTIONS, **overrides)
        self.camera = VirtualCamera() if camera is None else check_instance("camera", camera, VirtualCamera,
                                                                              "a svblur.VirtualCamera or None")
        self._cache: dict = {}
        self.blur_sizes: dict[str, Any] | None = None
        self.lens: Lens | None = None
        self.last_plan: LensBlurPlan | None = None
        if isinstance(lens, str):
            lens_, pitch = _preset_lens(lens)
            self.lens = lens_
            self.pixel_pitch = pitch if pixel_pitch is None else require_finite_float("pixel_pitch", pixel_pitch,
                                                                                       positive=True)
        elif is_prescription(lens):  # a real lens with a real-lens model: its field (svblur.PSFField)
            if pixel_pitch is None:
                raise ValueError("pixel_pitch (mm) is required with a Prescription")
            self.prescription = lens
            self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        elif isinstance(lens, Lens):
            if pixel_pitch is None:
                raise ValueError("pixel_pitch (mm) is required with a Lens")
            self.lens = lens
            self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        elif isinstance(lens, Mapping):
            allowed = set(EFFECTS) | {"f_number", "reference_f_number"}
            unknown = set(lens) - allowed
            if unknown:
                raise ValueError(f"blur sizes: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
            self.blur_sizes = dict(lens)
            blur_sizes_to_lens((8, 8), camera=self.camera, **self.blur_sizes)  # validate now
            if pixel_pitch is not None:
                self.camera = VirtualCamera(require_finite_float("pixel_pitch", pixel_pitch, positive=True),
                                            self.camera.half_field_angle_deg, self.camera.pupil_magnification,
                                            self.camera.wavelength)
            self.pixel_pitch = self.camera.pixel_pitch
        else:
            raise TypeError(f"lens must be a Lens, a preset name or a mapping of blur sizes, got {type(lens).__name__}")
        if self.channels is not None and self.prescription is None:
            raise ValueError("channels= (spectral responses) needs a svblur.Prescription lens")
        if self.camera.wavelength is not None:
            self.options = self.options.with_psf_kwargs(wavelength=self.camera.wavelength)

    def lens_for(self, image_size: Sequence[int]) -> Lens:
        """The lens used for an input of spatial size ``image_size``."""
        if self.blur_sizes is not None:
            return blur_sizes_to_lens((int(image_size[0]), int(image_size[1])), camera=self.camera, **self.blur_sizes)
        assert self.lens is not None
        return self.lens

    @eager_under_compile
    def forward(self, x: Tensor) -> Tensor:
        xb, restore = to_bchw(x)
        if xb.numel() == 0:
            return x  # an empty batch, channel or axis: an empty output, as kornia does
        if self.prescription is not None:  # real rays: warp + blur by the lens's PSFField (cached per size)
            blurred, _ = render_prescription(xb, self.prescription, self.pixel_pitch, channels=self.channels,
                                             boundary=self.options.boundary, cache=self._cache,
                                             model=self.prescription_model or "real_rays")
            return restore(blurred)
        out, self.last_plan = _render(xb, self.lens_for(xb.shape[-2:]), self.pixel_pitch, self.options,
                                      cache=self._cache)
        assert out is not None  # not planning: an image comes back
        return restore(out)

    def __getstate__(self) -> dict:
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_cache"] = {}  # closures over fields do not pickle; rebuilt on first use
        return state

    def plan(self, x_or_shape: Tensor | Sequence[int]) -> LensBlurPlan:
        """What a call on this input (a tensor or a shape) computes; no image work is done."""
        shape = shape4(x_or_shape.shape if isinstance(x_or_shape, Tensor) else x_or_shape)
        dummy = _MetaShape(torch.empty(shape, device="meta"))
        return _render(dummy, self.lens_for(shape[2:]), self.pixel_pitch, self.options, plan_only=True)[1]

    def explain(self, x_or_shape: Tensor | Sequence[int]) -> str:
        """What this layer computes for an input (tensor or shape): effects, grid, kernel, cost."""
        return self.plan(x_or_shape).explain()

    def extra_repr(self) -> str:
        src = f"blur_sizes={self.blur_sizes}" if self.blur_sizes is not None else f"lens={self.lens!r}"
        return (f"{src}, pixel_pitch={self.pixel_pitch:g}, model={self.options.model!r}, "
                f"boundary={self.options.boundary!r}")


# ----------------------------------------------------------------------------------------
# RandomLensBlur: the kornia augmentation
# ----------------------------------------------------------------------------------------
_DEFAULT = object()


class RandomLensBlur(IntensityAugmentationBase2D):
    r"""Random, per-sample lens-aberration blur (a kornia intensity augmentation).

    Each sample draws its own lens from person-friendly parameters, converted to Seidel
    coefficients by :func:`blur_sizes_to_lens`; the whole batch is blurred by one batched
    operator call.

    Targets in :class:`kornia.augmentation.AugmentationSequential` (``data_keys``): the blur
    leaves masks, boxes and keypoints untouched. The distortion (E ≠ 0) is geometric and moves
    them with the image, through the same map ``D(s) = s(1 − k|s|²)`` (px from the image
    centre, :func:`svblur.field.distortion_coefficient`): masks are remapped with
    nearest-neighbour sampling (labels stay labels; zeros outside), keypoints are mapped
    pointwise, a box becomes the axis-aligned box enclosing its distorted outline.

    Parameters
    ----------
    defocus : spec, default ``(-2.0, 2.0)``
        Defocus blur radius in px (signed: + sensor behind the focus).
    spherical : spec, default ``0.0``
        Spherical-aberration blur size in px.
    coma : spec, default ``(0.0, 1.0)``
        Coma blur size at the corner in px (+ tail away from the axis).
    astigmatism : spec, default ``(0.0, 1.5)``
        Astigmatic blur size at the corner in px.
    field_curvature : spec, default ``(0.0, 1.5)``
        Field-curvature blur radius at the corner in px.
    distortion : spec, default ``0.0``
        Distortion at the corner in % (+ pincushion, − barrel).
    f_number : spec, default ``2.8``
        Working f-number (affects the blur only with ``reference_f_number``, or through the
        diffraction floor when ``camera.wavelength`` is set).
    reference_f_number : float, optional
        The f-number at which the sizes above are given; each sample's ``f_number`` then
        rescales them as a lens stopped up or down does (:func:`blur_sizes_to_lens`).
    lenses : Lens, str or sequence, optional
        Instead of drawn sizes: a pool of lenses (Lens objects, preset names, or a Lens with
        batch shape ``(N,)``) from which each sample picks one uniformly; ``defocus`` then
        adds a defocus offset in px to the picked lens (the other sizes must be 0).
        Lenses with different pixel pitches are rescaled to ``pixel_pitch``
        (default: the first preset's).
    pixel_pitch : float, optional
        mm; with ``lenses``, the common pitch; with sizes, overrides ``camera.pixel_pitch``.
    sensor_shift, aperture_scale : spec, optional
        Only with ``lenses`` = a :class:`svblur.Prescription` or a list of them (a real lens; needs
        ``pixel_pitch``): the per-sample sensor shift in mm (+ away from the lens, from where the
        prescription puts the sensor; default 0) and the factor on the entrance-pupil diameter (and
        the stop's semi-diameter; default 1); the px sizes above must then be 0 or unset. The
        params are ``prescription_index``, ``sensor_shift``, ``aperture_scale``. ``model=`` is read
        from the catalogue as for ``PSFField(prescription)``: a real-lens model (``"real_rays"``,
        ``"diffraction"``: the real exit pupil) renders each sample by its own field; a third-order
        one (and the default ``"geometric"``, or ``"auto"``) runs on ``Prescription.to_lens()``
        through the batched renderer (``svblur/augmentation/prescriptions.py``, ``docs/augmentation.md``).
    channels : "rgb" or SpectralResponse, optional
        With prescriptions: per-channel kernels (lateral and axial colour) for images with that
        many channels.
    ray_aiming : {"real", "paraxial"}, optional
        With prescriptions and a real-lens model (default ``"real"``).
    tolerances : svblur.Tolerances, "standard" or a list of them, optional
        With prescriptions: a manufactured copy per sample (:meth:`svblur.Tolerances.apply` of errors drawn
        with this layer's generator, before the sensor shift and aperture); the errors are in the params
        (``tolerance_operand``/``_first``/``_last``/``_value``, ``[B, M]``; ``layer.prescription_pool.
        drawn_errors(params)`` names them), so ``params=`` replays the same copies. ``explain()`` states
        what a new copy costs (``docs/augmentation.md``, "Manufactured copies"). Decentres and tilts
        (a non-symmetric copy) need ``model="real_rays"``.
    camera : VirtualCamera, optional
        Geometry for the sizes (pixel pitch, field angle, wavelength).
    options : RenderOptions or mapping, optional
        Render options; default :data:`FAST_RENDER_OPTIONS` (``tolerance=0.25``,
        ``max_grid=4``, ``psf_kwargs={"supersample": 4}``: this layer runs every training step,
        speed first; see ``docs/augmentation.md`` for what ``max_grid`` does at the corners).
    **overrides
        Any :class:`RenderOptions` field (``model``, ``boundary``, ``grid``, ``kernel_size``,
        ``tolerance``, ``max_grid``, ``max_kernel_size``, ``n_sigma``, ``identity_radius``,
        ``window``, ``psf_kwargs``, ``exact_corners``, ``check_finite``), as for :func:`lens_blur`.
    generator : torch.Generator, optional
        Source of every random draw (the ``p`` gate and the parameters). ``None``: torch's
        default CPU generator (reproducible under ``torch.manual_seed``).
    p : float
        Probability of blurring each sample (default 0.5, like kornia's blurs).
    same_on_batch : bool
        One draw (gate and lens) shared by the whole batch.
    keepdim : bool
        Return the input's rank (kornia semantics).

    Spec for each parameter: a number (fixed), a pair ``(low, high)`` (uniform), a mapping
    (``{"uniform": (lo, hi)}``, ``{"loguniform": ...}``, ``{"normal": (mean, std)}``,
    ``{"choice": [...]}`` with optional ``"p"`` (probability the effect is present) and
    ``"random_sign"``), or a callable ``f(n, generator) -> Tensor[n]``. See
    :class:`EffectDistribution`.

    Notes
    -----
    The drawn parameters are in ``self._params`` (kornia convention) as float64 tensors
    ``[B]`` named after the arguments (``lens_index`` and ``defocus`` with ``lenses``), plus
    ``batch_prob``; ``aug(x, params=aug._params)`` replays a call bit-identically.

    DataLoader workers: with ``generator=None`` each worker's torch RNG is seeded differently by
    the DataLoader, so draws differ between workers. With a ``generator``, every worker starts
    from a copy of the same generator state; reseed it per worker, e.g.
    ``DataLoader(..., worker_init_fn=svblur.augmentation.seed_worker)`` (which reseeds every
    RandomLensBlur reachable from the worker's dataset with the worker's seed) or
    ``aug.reseed(torch.utils.data.get_worker_info().seed)``. A layer with a ``generator`` that
    runs in a worker without having been reseeded there warns once (every worker would
    otherwise draw the same lenses).

    ``torch.compile``: the forward is excluded from the graph (``torch.compiler.disable``), so
    a compiled training step runs this layer eagerly at eager speed, with no graph breaks
    inside it.

    Examples
    --------
    >>> aug = RandomLensBlur(defocus=(0.0, 2.0), p=1.0, generator=torch.Generator().manual_seed(0))
    >>> x = torch.rand(4, 3, 64, 64)
    >>> y = aug(x)
    >>> torch.equal(aug(x, params=aug._params), y)
    True
    >>> aug.last_plan.n_blurred
    4

    Distortion moves the targets with the image:

    >>> import kornia.augmentation as K
    >>> warp = RandomLensBlur(defocus=0.0, coma=0.0, astigmatism=0.0, field_curvature=0.0, distortion=-5.0, p=1.0)
    >>> pipe = K.AugmentationSequential(warp, data_keys=["input", "keypoints"])
    >>> _, kp = pipe(x[:1], torch.tensor([[[0.0, 0.0], [31.5, 31.5]]]))
    >>> [round(v, 2) for v in kp[0, 0].tolist()], [round(v, 2) for v in kp[0, 1].tolist()]
    ([1.58, 1.58], [31.5, 31.5])
    """

    def __init__(
        self,
        defocus: Any = _DEFAULT,  # (-2.0, 2.0) px; unset so that prescriptions can refuse a px defocus
        spherical: Any = 0.0,
        coma: Any = _DEFAULT,
        astigmatism: Any = _DEFAULT,
        field_curvature: Any = _DEFAULT,
        distortion: Any = 0.0,
        f_number: Any = 2.8,
        *,
        reference_f_number: float | None = None,
        lenses: Any = None,
        pixel_pitch: float | None = None,
        sensor_shift: Any = None,
        aperture_scale: Any = None,
        channels: Any = None,
        ray_aiming: str | None = None,
        tolerances: Any = None,
        camera: VirtualCamera | None = None,
        options: RenderOptions | Mapping[str, Any] | None = None,
        generator: torch.Generator | None = None,
        p: float = 0.5,
        same_on_batch: bool = False,
        keepdim: bool = False,
        **overrides: Any,
    ) -> None:
        real_lenses = is_prescription_pool(lenses)  # prescriptions: svblur/augmentation/prescriptions.py
        check_layer_arguments(real_lenses, _DEFAULT, defocus=defocus, spherical=spherical, coma=coma,
                              astigmatism=astigmatism, field_curvature=field_curvature, distortion=distortion,
                              sensor_shift=sensor_shift, aperture_scale=aperture_scale, channels=channels,
                              ray_aiming=ray_aiming, tolerances=tolerances)
        prescription_model = pop_prescription_model(lenses, overrides)  # the catalogue, as PSFField(prescription)
        defocus = (-2.0, 2.0) if defocus is _DEFAULT else defocus
        opts = RenderOptions.resolve(options, FAST_RENDER_OPTIONS, **overrides)
        if real_lenses and prescription_model is None:  # options= names the model: the same catalogue meaning
            prescription_model = pop_prescription_model(lenses, {"model": opts.model})
        p = require_finite_float("p", p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        super().__init__(p=p, same_on_batch=same_on_batch, keepdim=keepdim)
        self.generator = check_generator("generator", generator)
        self._reseeded_in: int | None = None  # the process that last reseeded the generator
        self._warned_unseeded = False
        self.options = opts
        self.camera = VirtualCamera() if camera is None else check_instance("camera", camera, VirtualCamera,
                                                                              "a svblur.VirtualCamera or None")
        self.lens_pool: Lens | None
        self.prescription_pool: PrescriptionPool | None = None
        if real_lenses:
            self.lens_pool = None
            self.prescription_pool = PrescriptionPool(
                lenses, pixel_pitch, sensor_shift=0.0 if sensor_shift is None else sensor_shift,
                aperture_scale=1.0 if aperture_scale is None else aperture_scale, model=prescription_model or "to_lens",
                channels=channels, ray_aiming="real" if ray_aiming is None else ray_aiming, tolerances=tolerances)
            self.pixel_pitch = self.prescription_pool.pixel_pitch
            self.sampler = LensParameterSampler(defocus=0.0)
        elif lenses is not None:
            for name, v in (("coma", coma), ("astigmatism", astigmatism), ("field_curvature", field_curvature)):
                if v is not _DEFAULT and not EffectDistribution.parse(name, v).always_zero:
                    raise ValueError(f"with lenses=, {name} must be 0 (only a defocus offset can be drawn)")
            for name, v in (("spherical", spherical), ("distortion", distortion)):
                if not EffectDistribution.parse(name, v).always_zero:
                    raise ValueError(f"with lenses=, {name} must be 0 (only a defocus offset can be drawn)")
            self.lens_pool, self.pixel_pitch = _resolve_lens_pool(lenses, pixel_pitch)
            self.sampler = LensParameterSampler(defocus=defocus)
        else:
            self.lens_pool = None
            self.sampler = LensParameterSampler(
                defocus=defocus,
                spherical=spherical,
                coma=(0.0, 1.0) if coma is _DEFAULT else coma,
                astigmatism=(0.0, 1.5) if astigmatism is _DEFAULT else astigmatism,
                field_curvature=(0.0, 1.5) if field_curvature is _DEFAULT else field_curvature,
                distortion=distortion,
                f_number=f_number,
            )
            if pixel_pitch is not None:
                self.camera = VirtualCamera(require_finite_float("pixel_pitch", pixel_pitch, positive=True),
                                            self.camera.half_field_angle_deg, self.camera.pupil_magnification,
                                            self.camera.wavelength)
            self.pixel_pitch = self.camera.pixel_pitch
        self.reference_f_number = (
            None if reference_f_number is None else require_finite_float("reference_f_number", reference_f_number,
                                                                         positive=True)
        )
        if self.camera.wavelength is not None:
            self.options = self.options.with_psf_kwargs(wavelength=self.camera.wavelength)
        self.last_plan: LensBlurPlan | None = None

    # -- randomness --------------------------------------------------------------------------
    def reseed(self, seed: int) -> None:
        """Reseed this layer's generator (or torch's default one when ``generator=None``)."""
        if self.generator is not None:
            self.generator.manual_seed(int(seed))
            self._reseeded_in = os.getpid()
        else:
            torch.manual_seed(int(seed))

    def _warn_if_unseeded_worker(self) -> None:
        """Warn once when a ``generator=`` layer draws in a DataLoader worker it was not reseeded in."""
        if self.generator is None or self._warned_unseeded or self._reseeded_in == os.getpid():
            return
        if torch.utils.data.get_worker_info() is None:
            return
        self._warned_unseeded = True
        warnings.warn(
            "RandomLensBlur with generator= runs in a DataLoader worker that did not reseed it: every worker starts "
            "from the same generator state and draws the same lenses. Pass worker_init_fn=svblur.augmentation."
            "seed_worker to the DataLoader (it finds layers held by the dataset, not inside lambdas or closures), "
            "or call aug.reseed(torch.utils.data.get_worker_info().seed) in your worker_init_fn.",
            RuntimeWarning, stacklevel=user_stacklevel(),
        )

    def _draw_gate(self, b: int) -> Tensor:
        g = self.generator
        if self.p_batch == 1:
            batch = torch.ones(1)
        elif self.p_batch == 0:
            batch = torch.zeros(1)
        else:
            batch = (torch.rand(1, generator=g, device=g.device if g else "cpu").cpu() < self.p_batch).float()
        if self.p == 1:
            elem = torch.ones(b)
        elif self.p == 0:
            elem = torch.zeros(b)
        elif self.same_on_batch:
            elem = (torch.rand(1, generator=g, device=g.device if g else "cpu").cpu() < self.p).float().expand(b)
        else:
            elem = (torch.rand(b, generator=g, device=g.device if g else "cpu").cpu() < self.p).float()
        return (batch * elem).to(self.dtype if self.dtype.is_floating_point else torch.float32)

    def generate_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        b = int(batch_shape[0])
        if self.prescription_pool is not None:
            return self.prescription_pool.draw(b, self.generator, self.same_on_batch)
        params = self.sampler(b, generator=self.generator, same_on_batch=self.same_on_batch)
        if self.lens_pool is not None:
            n = self.lens_pool.batch_shape[0]
            g = self.generator
            m = 1 if self.same_on_batch and b > 0 else b
            idx = torch.randint(n, (m,), generator=g, device=g.device if g else "cpu").cpu()
            params = {"lens_index": idx.expand(b).clone() if m != b else idx, "defocus": params["defocus"]}
        return params

    def forward_parameters(self, batch_shape: tuple[int, ...]) -> dict[str, Tensor]:
        self._warn_if_unseeded_worker()
        gate = self._draw_gate(int(batch_shape[0]))
        params = self.generate_parameters(batch_shape)
        params["batch_prob"] = gate
        params["forward_input_shape"] = torch.tensor(tuple(batch_shape), dtype=torch.long)
        return params

    # -- lens from parameters ----------------------------------------------------------------
    def lens_from_params(self, params: Mapping[str, Tensor], image_size: tuple[int, int]) -> Lens:
        """The per-sample lens ``[B]`` these parameters describe for an image of ``image_size``.

        With prescriptions: their ``to_lens()`` lenses at the primary wavelength (what the targets' distortion
        follows; the colour channels are in ``self.prescription_pool.lenses``).
        """
        if self.prescription_pool is not None:
            n = int(params["prescription_index"].numel()) if "prescription_index" in params else 0
            return self.prescription_pool.lenses(params, n, colour=False)[0]
        if self.lens_pool is not None:
            if "lens_index" not in params:
                raise ValueError("params must contain 'lens_index' (this layer draws from a lens pool)")
            idx = params["lens_index"].detach().cpu().long()
            lens = self.lens_pool[idx]
            return _apply_defocus_px(lens, params.get("defocus", torch.zeros(idx.numel())).detach().cpu().double(),
                                     self.pixel_pitch)
        missing = [k for k in LensParameterSampler.names if k not in params]
        if missing:
            raise ValueError(f"params is missing {missing}; expected keys {list(LensParameterSampler.names)}")
        kw = {k: params[k].to(torch.float64) for k in EFFECTS}
        return blur_sizes_to_lens(
            (int(image_size[0]), int(image_size[1])), f_number=params["f_number"].to(torch.float64),
            reference_f_number=self.reference_f_number, camera=self.camera, **kw,
        )

    def _check_params_batch(self, params: Mapping[str, Tensor], b: int) -> None:
        if self.prescription_pool is not None:
            self.prescription_pool.check_params(params, b)
            return
        names = ("lens_index",) if self.lens_pool is not None else LensParameterSampler.names
        for name in names:
            v = params.get(name)
            if isinstance(v, Tensor) and v.ndim >= 1 and v.shape[0] != b:
                raise ValueError(f"params were drawn for a batch of {v.shape[0]} ({name!r} has shape "
                                 f"{tuple(v.shape)}) but the input has batch size {b}: draw new parameters "
                                 "(call without params=) or pass the params of a batch of the same size")

    @eager_under_compile
    def forward(self, input: Tensor, params: dict[str, Tensor] | None = None, **kwargs: Any) -> Tensor:
        """Blur ``input`` (kornia semantics: BCHW out unless ``keepdim``); replay with ``params``."""
        if isinstance(input, Tensor) and input.numel() == 0:
            return input  # an empty batch, channel or axis: an empty output, as kornia does
        if isinstance(input, Tensor):
            check_has_data("input", input)
        return super().forward(input, params=params, **kwargs)

    def apply_transform(
        self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any], transform: Tensor | None = None
    ) -> Tensor:
        b = input.shape[0]
        self._check_params_batch(params, b)
        image_size = (int(input.shape[-2]), int(input.shape[-1]))
        gate = params.get("batch_prob")
        apply = None if gate is None or (self.p == 1.0 and self.p_batch == 1.0) else (gate.detach().cpu() > 0.5)
        if self.prescription_pool is not None:  # real lenses: to_lens (batched) or real-ray fields
            blurred, self.last_plan = self.prescription_pool.render(input, params, self.options, apply,
                                                                    self.same_on_batch)
            return blurred
        lens = self.lens_from_params(params, image_size)
        if self.same_on_batch and b > 1:
            lens = lens[0]  # one shared field, broadcast by the operator
        out, plan = _render(input, lens, self.pixel_pitch, self.options, apply=apply)
        self.last_plan = plan
        assert out is not None  # not planning: an image comes back
        return out

    # -- targets: the distortion moves them, the blur does not -------------------------------
    def _distortion_k(self, params: Mapping[str, Tensor], image_size: tuple[int, int], b: int) -> Tensor | None:
        """Per-sample distortion coefficient ``k`` [B] (px⁻², float64), or None when no sample is distorted."""
        if self.lens_pool is None and "distortion" in params and not bool((params["distortion"] != 0).any()):
            return None
        self._check_params_batch(params, b)
        lens = self.lens_from_params(params, image_size)
        if not bool((lens.E.detach() != 0).any()):
            return None
        k = distortion_coefficient(lens.detach(), self.pixel_pitch).reshape(-1)
        return torch.broadcast_to(k, (b,)) if k.numel() == 1 else k

    def _image_size(self, params: Mapping[str, Tensor]) -> tuple[int, int]:
        shape = params.get("forward_input_shape")
        if shape is None:
            raise ValueError("params must contain 'forward_input_shape' (the image shape the lenses were drawn for)")
        return int(shape[-2]), int(shape[-1])

    def _map_points(self, pts: Tensor, k: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Points ``[B, ..., 2]`` (x = column, y = row, px) through ``D``: where the distortion moves them."""
        h, w = image_size
        ar, ac = (h - 1) / 2.0, (w - 1) / 2.0
        p64 = pts.to(torch.float64)
        kk = k.to(p64.device).reshape((-1,) + (1,) * (pts.ndim - 2))
        qx, qy = distort(kk, p64[..., 0] - ac, p64[..., 1] - ar)
        return torch.stack([qx + ac, qy + ar], dim=-1).to(pts.dtype)

    def apply_transform_mask(
        self, input: Tensor, params: dict[str, Tensor], flags: dict[str, Any], transform: Tensor | None = None
    ) -> Tensor:
        """Masks follow the distortion (nearest-neighbour remap, zeros outside); the blur leaves them."""
        if self.prescription_pool is not None and self.prescription_pool.traces:
            return self.prescription_pool.remap_mask(input, params, self.options)  # the real chief ray's distortion
        b, c, h, w = input.shape
        k = self._distortion_k(params, (h, w), b)
        if k is None:
            return input
        rows = torch.arange(h, dtype=torch.float64, device=input.device) - (h - 1) / 2.0
        cols = torch.arange(w, dtype=torch.float64, device=input.device) - (w - 1) / 2.0
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        sx, sy = undistort(k.to(input.device).reshape(b, 1, 1), qx, qy)  # output pixel q takes the mask at D⁻¹(q)
        gx = 2 * (sx + (w - 1) / 2.0) / (w - 1) - 1 if w > 1 else torch.zeros_like(sx)
        gy = 2 * (sy + (h - 1) / 2.0) / (h - 1) - 1 if h > 1 else torch.zeros_like(sy)
        src = input if input.is_floating_point() else input.to(torch.float32)
        grid = torch.stack([gx, gy], dim=-1).to(src.dtype)
        out = F_nn.grid_sample(src, grid, mode="nearest", padding_mode="zeros", align_corners=True)
        return out.to(input.dtype)

    def apply_transform_keypoint(
        self, input: Keypoints, params: dict[str, Tensor], flags: dict[str, Any], transform: Tensor | None = None
    ) -> Keypoints:
        """Keypoints ``(x, y)`` go where the distortion moves them: ``D(s)``; the blur leaves them."""
        data = input.data
        if self.prescription_pool is not None and self.prescription_pool.traces:
            moved = input.clone()  # the real chief ray's distortion
            moved._data = self.prescription_pool.map_points(data, params, self._image_size(params), self.options)
            return moved
        k = self._distortion_k(params, self._image_size(params), data.shape[0])
        if k is None:
            return input
        out = input.clone()
        out._data = self._map_points(data, k, self._image_size(params))
        return out

    def apply_transform_box(
        self, input: Boxes, params: dict[str, Tensor], flags: dict[str, Any], transform: Tensor | None = None
    ) -> Boxes:
        """A box becomes the axis-aligned box enclosing its distorted outline (16 points per edge)."""
        data = input.data  # [B, N, 4, 2] corner points (x, y)
        size = self._image_size(params)
        if self.prescription_pool is not None and self.prescription_pool.traces:
            boxed = input.clone()  # the real chief ray's distortion
            boxed._data = self.prescription_pool.map_boxes(data, params, size, self.options)
            return boxed
        k = self._distortion_k(params, size, data.shape[0])
        if k is None:
            return input
        t = torch.linspace(0.0, 1.0, 17, dtype=data.dtype, device=data.device)[:-1].reshape(-1, 1)
        corners = data.unsqueeze(-2)  # [..., 4, 1, 2]
        nxt = torch.roll(data, -1, dims=-2).unsqueeze(-2)
        outline = (corners + (nxt - corners) * t).flatten(-3, -2)  # [..., 64, 2]
        moved = self._map_points(outline, k, size)
        lo, hi = moved.amin(-2), moved.amax(-2)
        x0, y0, x1, y1 = lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]
        box = torch.stack([torch.stack([x0, y0], -1), torch.stack([x1, y0], -1), torch.stack([x1, y1], -1),
                           torch.stack([x0, y1], -1)], dim=-2)
        out = input.clone()
        out._data = box.to(data.dtype)
        return out

    # -- reporting ---------------------------------------------------------------------------
    def plan(self, x_or_shape: Tensor | Sequence[int], params: Mapping[str, Tensor] | None = None) -> LensBlurPlan:
        """What a call on this input computes: for ``params`` if given, else the worst case.

        The worst case puts every effect at the largest magnitude its spec allows, on every
        sample (so it bounds the grid and kernel size of any draw).
        """
        shape = shape4(x_or_shape.shape if isinstance(x_or_shape, Tensor) else x_or_shape)
        b = shape[0]
        if self.prescription_pool is not None:  # the to_lens path's plan (real rays: see the fields' explain())
            pool_params = self.prescription_pool.worst_case(b) if params is None else params
            gate = pool_params.get("batch_prob")
            return self.prescription_pool.plan(shape, pool_params, self.options,
                                               None if gate is None else (gate.detach().cpu() > 0.5),
                                               self.same_on_batch)
        if params is None:
            if self.lens_pool is not None:
                worst_defocus = self.sampler.worst_case()["defocus"]
                n = self.lens_pool.batch_shape[0]
                idx = torch.arange(b) % n
                params = {"lens_index": idx, "defocus": torch.full((b,), worst_defocus, dtype=torch.float64)}
            else:
                worst = self.sampler.worst_case()
                params = {k: torch.full((b,), float(v), dtype=torch.float64) for k, v in worst.items()}
        lens = self.lens_from_params(params, shape[2:])
        gate = params.get("batch_prob")
        apply = None if gate is None else (gate.detach().cpu() > 0.5)
        if self.same_on_batch and b > 1:
            lens = lens[0]
        dummy = _MetaShape(torch.empty(shape, device="meta"))
        return _render(dummy, lens, self.pixel_pitch, self.options, apply=apply, plan_only=True)[1]

    def explain(self, x_or_shape: Tensor | Sequence[int], params: Mapping[str, Tensor] | None = None) -> str:
        """Say what a call computes for this input (worst case over the ranges, or ``params``)."""
        if self.prescription_pool is not None:
            return self.prescription_pool.explain(shape4(x_or_shape.shape if isinstance(x_or_shape, Tensor)
                                                         else x_or_shape), params, self.options, self.same_on_batch,
                                                  f"RandomLensBlur(p={self.p}, same_on_batch={self.same_on_batch})")
        head = [f"RandomLensBlur(p={self.p}, same_on_batch={self.same_on_batch}): draws "
                + (f"a lens from a pool of {self.lens_pool.batch_shape[0]}, defocus offset "
                   f"{self.sampler.distributions['defocus'].describe()}" if self.lens_pool is not None else
                   ", ".join(f"{k} {v}" for k, v in self.sampler.describe().items()))]
        head.append("worst case over the ranges:" if params is None else "for the given parameters:")
        return "\n".join(head) + "\n" + self.plan(x_or_shape, params).explain()

    def __repr__(self) -> str:
        src = (f"lenses={self.lens_pool.batch_shape[0]}" if self.lens_pool is not None else
               ", ".join(f"{k}={v}" for k, v in self.sampler.describe().items()))
        model = self.options.model
        if self.prescription_pool is not None:
            src = self.prescription_pool.describe()
            model = self.prescription_pool.model if self.prescription_pool.traces else model
        return (f"RandomLensBlur({src}, model={model!r}, boundary={self.options.boundary!r}, "
                f"p={self.p}, same_on_batch={self.same_on_batch}, keepdim={self.keepdim})")


def seed_worker(worker_id: int) -> None:
    """``DataLoader(worker_init_fn=seed_worker)``: give every worker its own lens draws.

    Reseeds the generator of every :class:`RandomLensBlur` reachable from the worker's dataset
    (its attributes, and modules inside them) with the worker's seed (``base_seed +
    worker_id``, different per worker and per epoch), offset by the layer's index.
    """
    info = torch.utils.data.get_worker_info()
    if info is None:
        return
    found = []
    seen: set[int] = set()

    def visit(obj: Any, depth: int) -> None:
        if id(obj) in seen or depth > 3:
            return
        seen.add(id(obj))
        if isinstance(obj, RandomLensBlur):
            found.append(obj)
        if isinstance(obj, nn.Module):
            for m in obj.modules():
                if isinstance(m, RandomLensBlur) and id(m) not in seen:
                    seen.add(id(m))
                    found.append(m)
            return
        if isinstance(obj, (list, tuple)):
            for v in obj:
                visit(v, depth + 1)
        elif isinstance(obj, dict):
            for v in obj.values():
                visit(v, depth + 1)
        elif hasattr(obj, "__dict__"):
            for v in vars(obj).values():
                visit(v, depth + 1)

    visit(info.dataset, 0)
    for i, aug in enumerate(found):
        if aug.generator is not None:
            aug.reseed((info.seed + 7919 * i) % 2**63)
