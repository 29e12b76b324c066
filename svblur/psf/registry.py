"""The catalogue of PSF models: one registered :class:`PSFModel` per model name (issue 17).

Every family that takes ``model=`` reads this catalogue: :func:`svblur.psf.psf_kernel`,
:class:`svblur.PSFField`, :func:`svblur.suggest_field_settings`, :class:`svblur.RenderOptions`,
:class:`svblur.RandomLensBlur`/:class:`svblur.LensBlur`, :func:`svblur.fit_lens`,
:class:`svblur.DepthBlur`/:func:`svblur.depth_blur` and ``svblur-simulate``. A name valid in one
is valid in all that accept that kind of optics, and :func:`get_model` refuses an invalid one with
the list of the valid names *for that optics*.

A model states

* which kinds of optics it accepts (:attr:`PSFModel.compute`: one batch kernel function per
  optics kind; a ``"lens"`` model also accepts a prescription through its third-order
  ``prescription.to_lens()`` unless :attr:`PSFModel.third_order` is False);
* whether it is a wave model (:attr:`PSFModel.wave`);
* how large a kernel it needs beyond the geometric spot (:attr:`PSFModel.kernel_size`);
* the variance it adds (:attr:`PSFModel.variance`: the pixel box, the Airy floor);
* the ``psf_kernel`` options it reads (:attr:`PSFModel.options`).

Adding a model is one file and one :func:`register_model` call (worked example in
``docs/architecture.md``).
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ..lenses.raytrace import RaySystem

__all__ = [
    "PSFModel", "KernelRequest", "KernelFunction", "OPTICS_KINDS", "register_model", "get_model",
    "model_names", "optics_kind", "is_prescription", "registered_models", "default_model", "DEFAULT_MODELS",
]

#: The kinds of optics a model can accept: the paper's :class:`~svblur.optics.Lens`, and a real
#: lens (:class:`~svblur.lenses.Prescription` or a ray system). Each optics class names its kind
#: in a class attribute ``optics_kind`` (read by :func:`optics_kind`: no import of the class needed).
OPTICS_KINDS: tuple[str, ...] = ("lens", "prescription")


class KernelRequest(NamedTuple):
    """One batched kernel request, as :func:`svblur.psf.psf_kernel` received it (already size-checked)."""

    optics: Any
    x: object
    y: object
    pixel_pitch: object
    size: int
    center: tuple[object, object] | None
    plane: str
    variance_floor: object | None
    wavelength: object | None
    dtype: torch.dtype | None
    supersample: int | None
    q_max: float
    n_radial: int | None
    n_angular: int | None
    wavelength_weights: object | None
    pupil_samples: int | None
    ray_aiming: str


#: A batch kernel function: ``fn(request) -> (kernels batch + (K, K), info)``.
KernelFunction = Callable[[KernelRequest], tuple[Tensor, Any]]


@dataclass(frozen=True)
class PSFModel:
    """One PSF model of the catalogue.

    Attributes
    ----------
    name : str
        The ``model=`` string.
    summary : str
        One line for errors and ``explain()``.
    compute : Mapping[str, KernelFunction]
        One batch kernel function per optics kind it accepts natively (``"lens"``,
        ``"prescription"``). Empty for a model chosen per lens by the field (``"auto"``).
    wave : bool
        A wave-optics model (its kernels need room for the Airy rings, see ``kernel_size``).
    variance : tuple of str
        The variance the kernel adds to the geometric spot: ``"pixel_box"`` (1/12 px², the pixel
        integration), ``"airy_floor"`` (the diffraction core (0.42 λ N)², replaced by
        ``variance_floor=``).
    options : tuple of str
        The :func:`~svblur.psf.psf_kernel` keywords the model reads (the others are ignored on a
        Lens, refused on a prescription).
    kernel_size : callable, optional
        ``kernel_size(lens, pixel_pitch, wavelength, geometric_k) -> K`` for models whose kernel
        is larger than the geometric spot (the wave models); None: the geometric K is enough.
    third_order : bool
        A ``"lens"`` model that also runs on a prescription through ``prescription.to_lens()``.
    fittable : bool
        Differentiable in the lens coefficients with a kernel-space fit (``fit_lens``).
    per_lens_choice : bool
        Chosen per lens by the field, not a kernel function (``"auto"``).
    """

    name: str
    summary: str
    compute: Mapping[str, KernelFunction] = field(default_factory=dict)
    wave: bool = False
    variance: tuple[str, ...] = ()
    options: tuple[str, ...] = ()
    kernel_size: Callable[..., int] | None = None
    third_order: bool = True
    fittable: bool = False
    per_lens_choice: bool = False

    def accepts(self, kind: str) -> bool:
        """Does this model take optics of ``kind``?"""
        if self.per_lens_choice:
            return kind == "lens"
        return kind in self.compute or (kind == "prescription" and self.third_order and "lens" in self.compute)

    def kernel_function(self, kind: str) -> tuple[KernelFunction, bool]:
        """``(function, via_to_lens)``: the batch kernel function for ``kind``, and whether the
        optics must first become ``optics.to_lens()`` (a third-order model on a prescription)."""
        if kind in self.compute:
            return self.compute[kind], False
        if self.accepts(kind):
            return self.compute["lens"], True
        raise ValueError(f"model {self.name!r} does not accept {kind} optics")


_REGISTRY: dict[str, PSFModel] = {}

#: The model a family uses when none is given, per optics kind: the same in psf_kernel, PSFField,
#: DepthBlur and svblur-simulate (a prescription is a real lens: its own rays).
DEFAULT_MODELS: dict[str, str] = {"lens": "gaussian", "prescription": "real_rays"}


def default_model(kind: str | None) -> str:
    """The default model name for optics of ``kind`` (:data:`DEFAULT_MODELS`; ``"gaussian"`` otherwise)."""
    return DEFAULT_MODELS.get(kind or "lens", "gaussian")


def register_model(model: PSFModel, *, replace: bool = False) -> PSFModel:
    """Add ``model`` to the catalogue (``replace=True`` to redefine a name); returns it.

    Raises
    ------
    TypeError
        ``model`` is not a :class:`PSFModel`.
    ValueError
        The name is taken (and ``replace`` is False), or a compute key is not an optics kind.
    """
    if not isinstance(model, PSFModel):
        raise TypeError(f"model must be a svblur.psf.registry.PSFModel, got {type(model).__name__}")
    bad = sorted(set(model.compute) - set(OPTICS_KINDS))
    if bad:
        raise ValueError(f"PSFModel {model.name!r}: compute keys must be optics kinds {OPTICS_KINDS}, got {bad}")
    if model.name in _REGISTRY and not replace:
        raise ValueError(f"a PSF model named {model.name!r} is already registered (pass replace=True)")
    _REGISTRY[model.name] = model
    _NAMES.clear()
    return model


def registered_models() -> dict[str, PSFModel]:
    """A copy of the catalogue, name -> :class:`PSFModel`, in registration order."""
    return dict(_REGISTRY)


def model_names(
    optics: str | None = None, *, wave: bool | None = None, fittable: bool | None = None,
    per_lens_choice: bool = True,
) -> tuple[str, ...]:
    """The registered model names, optionally only those that accept ``optics`` (a kind of
    :data:`OPTICS_KINDS`), are (not) wave models, are fittable, or (with ``per_lens_choice=False``)
    are not ``"auto"``."""
    key = (optics, wave, fittable, per_lens_choice, tuple(_REGISTRY))
    hit = _NAMES.get(key)
    if hit is not None:
        return hit
    if optics is not None and optics not in OPTICS_KINDS:
        raise ValueError(f"optics must be one of {OPTICS_KINDS}, got {optics!r}")
    hit = _NAMES[key] = tuple(
        m.name for m in _REGISTRY.values()
        if (optics is None or m.accepts(optics))
        and (wave is None or m.wave == wave)
        and (fittable is None or m.fittable == fittable)
        and (per_lens_choice or not m.per_lens_choice)
    )
    return hit


#: model_names' answers per catalogue state (psf_kernel asks on every call); cleared on registration.
_NAMES: dict[tuple, tuple[str, ...]] = {}


def get_model(
    name: object, optics: str | None = None, *, allowed: tuple[str, ...] | None = None, parameter: str = "model",
) -> PSFModel:
    """The registered model ``name`` for optics of kind ``optics``.

    ``allowed`` narrows the names a caller takes (for example the fittable ones); the error then
    lists those that also accept the optics.

    Raises
    ------
    TypeError
        ``name`` is not a string.
    ValueError
        An unknown name, or one that does not accept this optics: the message lists the valid
        names for it.
    """
    names = model_names(optics)
    if allowed is not None:
        names = tuple(n for n in names if n in allowed)
    if not isinstance(name, str):
        raise TypeError(f"{parameter} must be a string, one of {names}, got {type(name).__name__}")
    if name not in names:
        what = f" for {optics} optics" if optics is not None else ""
        raise ValueError(f"{parameter} must be one of {names}{what}, got {name!r}")
    return _REGISTRY[name]


def optics_kind(optics: object) -> str | None:
    """The kind of ``optics`` (``"lens"``, ``"prescription"``), read from its class attribute
    ``optics_kind`` (a :class:`~svblur.lenses.raytrace.RaySystem`, a NamedTuple, is a
    ``"prescription"``); None for anything else."""
    kind = getattr(type(optics), "optics_kind", None)
    if isinstance(kind, str):
        return kind
    return "prescription" if isinstance(optics, RaySystem) else None


def is_prescription(optics: object) -> bool:
    """A real lens (a :class:`svblur.Prescription` or a ray system): what the real-ray models accept."""
    return optics_kind(optics) == "prescription"
