"""DepthBlur and depth_blur: defocus from a depth map, with occlusion, only where the scene calls for it.

``DepthBlur(optics, image_size, pixel_pitch, focus_distance)`` focuses the optics at
``focus_distance`` (the sensor goes to the paraxial image of that distance and stays there),
and ``blur(image, depth)`` images a scene whose object distance per pixel is ``depth`` (mm,
``inf`` allowed):

1. the layers: disparity-uniform, anchored at the focal plane, with a step set by the PSF
   tolerance (:mod:`svblur.depth.layers`); only the layers the scene occupies are built;
2. per layer the PSF field of the lens for that object distance
   (:class:`~svblur.field.PSFField`, cached per layer) and its operator; a layer whose whole PSF
   stays below ``negligible_px`` of RMS radius is the identity (no work);
3. the layered occlusion model, streamed back to front (:mod:`svblur.depth.composite`).

For a fixed depth map the model is linear in the image: :meth:`DepthBlur.operator` returns it
as an operator with an exact ``adjoint`` (so ``svblur.deconvolve`` works with depth).
"""
from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import (
    KernelExceedsImageWarning,
    check_choice,
    check_device,
    check_finite_pixels,
    check_float_dtype,
    check_pair,
    check_positive_int,
    compute_dtype,
    kernel_exceeds_image,
    renamed_argument,
    require_finite_float,
    to_bchw,
    user_stacklevel,
)
from .._constants import AIRY_SIGMA_PER_LAMBDA_N, DEFAULT_WAVELENGTH
from ..field import PSFField
from ..operator import BOUNDARIES, SpatiallyVaryingBlur
from ..operator.box import box_apply
from ..optics import Lens, psf_moments
from ..psf import PIXEL_INTEGRATION_FLOOR
from ..psf.registry import default_model, get_model
from .composite import HIDDEN_MODES, CompositeLayer, composite_adjoint, composite_forward
from .focus import FocusableOptics, as_focusable
from .layers import (
    LayerPlan,
    disparity,
    layer_coverage,
    layer_hidden,
    layer_opacity,
    layer_position,
    layer_share,
    occupied_layers,
    plan_layers,
    probe_offsets,
)
from .warp import warp_depth, warp_image, warp_image_adjoint

__all__ = ["DepthBlur", "DepthOperator", "depth_blur", "check_depth", "auto_focus_distance"]

#: Largest distortion displacement (px, at the farthest corner) below which the scene is not
#: remapped: a bilinear remap adds up to 0.25 px² of variance, more than such a shift matters.
NEGLIGIBLE_SHIFT_PX = 0.1
_MAX_CACHED_FIELDS = 64


def check_depth(depth: object, image_shape: tuple[int, int, int, int], min_distance: float) -> Tensor:
    """Validate a depth map against a BCHW image shape; return it as ``(B or 1, 1, H, W)``.

    Raises
    ------
    TypeError
        Not a floating-point tensor.
    ValueError
        Wrong shape (message gives expected and actual), NaN, or a distance <= ``min_distance``
        (the focal length: nearer objects form no real image; negative and zero distances too).
    """
    if not isinstance(depth, Tensor):
        raise TypeError(f"depth must be a torch.Tensor of object distances (mm), got {type(depth).__name__}")
    if not depth.is_floating_point():
        raise TypeError(f"depth must be a floating-point tensor (mm), got dtype {depth.dtype}")
    B, _, H, W = image_shape
    d = depth
    if d.ndim == 2:
        d = d[None, None]
    elif d.ndim == 3:
        d = d[:, None] if d.shape[0] != 1 or B != 1 else d[None]
    if d.ndim != 4 or d.shape[1] != 1 or tuple(d.shape[-2:]) != (H, W) or d.shape[0] not in (1, B):
        shapes = f"({B}, 1, {H}, {W}), (1, 1, {H}, {W})" if B != 1 else f"(1, 1, {H}, {W})"
        raise ValueError(f"depth must have shape {shapes} or ({H}, {W}) to match the image, got {tuple(depth.shape)}")
    if bool(torch.isnan(d).any()):
        raise ValueError(f"depth must not contain NaN ({int(torch.isnan(d).sum())} NaN pixels)")
    low = float(d.min())
    if low <= min_distance:
        raise ValueError(
            f"depth must be > {min_distance:.6g} mm (the focal length; nearer objects form no real image, and "
            f"distances must be positive) or inf, got a minimum of {low:.6g} mm"
        )
    return d


def auto_focus_distance(depth: Tensor, fraction: float = 0.5) -> list[float]:
    """Per sample: the median depth of the centre window (the middle ``fraction`` of each side)."""
    H, W = depth.shape[-2:]
    h0, w0 = int(H * (1 - fraction) / 2), int(W * (1 - fraction) / 2)
    h1, w1 = max(h0 + 1, H - h0), max(w0 + 1, W - w0)
    win = depth[:, 0, h0:h1, w0:w1].reshape(depth.shape[0], -1).to(torch.float64)
    return [float(torch.quantile(w, 0.5, interpolation="lower")) for w in win]


class _CountingBlur:
    """A layer operator that counts its calls (the work the tests and explain() report)."""

    def __init__(self, op: Any, local: tuple[int, Any] | None = None) -> None:
        self.op = op
        self.calls = 0
        #: whether a field-varying blur may run over the nodes that reach the content's box only
        self.boxed = True
        #: (radius, operator for any image size), set for one invariant kernel with the zero
        #: boundary: the compositor may then apply the blur to a crop (exactly)
        self.local = None if local is None else (local[0], _CountingCrop(self, local[1]))

    def __call__(self, x: Tensor) -> Tensor:
        self.calls += 1
        return self.op(x)

    def adjoint(self, y: Tensor) -> Tensor:
        self.calls += 1
        return self.op.adjoint(y)

    def box_apply(self, v: Tensor, box: tuple[int, int, int, int], adjoint: bool = False) -> Tensor | None:
        """A(v) (or Aᵀ(v) on the box) over the field nodes that reach ``box`` (exact), or ``None``
        where the whole operator is needed (:func:`svblur.operator.box.box_apply`)."""
        if not self.boxed:
            return None
        out = box_apply(self.op, v, box, adjoint)
        if out is not None:
            self.calls += 1
        return out


class _CountingCrop:
    """The crop operator of a :class:`_CountingBlur`, counted as its parent's calls."""

    def __init__(self, parent: _CountingBlur, op: Any) -> None:
        self.parent = parent
        self.op = op

    def __call__(self, x: Tensor) -> Tensor:
        self.parent.calls += 1
        return self.op(x)

    def adjoint(self, y: Tensor) -> Tensor:
        self.parent.calls += 1
        return self.op.adjoint(y)


class _Scene:
    """The layers of one focus setting and one depth map (a batch of samples sharing a focus)."""

    def __init__(self, owner: DepthBlur, depth: Tensor, focus_distance: float) -> None:
        self.owner = owner
        self.focus_distance = focus_distance
        self.optics = owner._focused(focus_distance)
        u_f = 0.0 if math.isinf(focus_distance) else 1.0 / focus_distance
        finite = depth[torch.isfinite(depth)]
        # the distortion is applied once for the whole scene, at its median distance (exact for a flat
        # scene; the third-order distortion of a ThickLens does not change with distance at all)
        self.warp_distance = float(finite.median()) if finite.numel() else math.inf
        self.warp_field, self._warp_note = owner._warp_field(self.optics, self.warp_distance)  # None: no distortion
        self.depth = warp_depth(depth, self.warp_field)
        u = disparity(self.depth)
        u_min, u_max = float(u.min()), float(u.max())
        d_min = self.optics.min_object_distance
        u_limit = 1.0 / d_min if d_min > 0 else math.inf

        def occupied(grid: LayerPlan) -> tuple[int, ...]:
            return occupied_layers(layer_position(u, grid))

        self.plan = plan_layers(u_min, u_max, u_f, self._rms_function(), owner.tolerance, u_limit=u_limit,
                                occupied=occupied, max_layers=owner.max_layers)
        self.tau = layer_position(u, self.plan)
        t = self.tau.reshape(-1, *self.tau.shape[-2:])
        self._extremes = (t.amin(dim=(0, 2)), t.amax(dim=(0, 2)), t.amin(dim=(0, 1)), t.amax(dim=(0, 1)))
        self._tau_in: dict[torch.dtype, Tensor] = {}
        self.fields: list[PSFField | None] = []
        self.blurs: list[_CountingBlur | None] = []
        for uk in self.plan.disparities:
            field, op = owner._layer(self.optics, uk)
            self.fields.append(field)
            self.blurs.append(None if op is None or field is None else _CountingBlur(op, owner._local(field, op)))
        self.radii = [0 if f is None else f.kernel_size // 2 for f in self.fields]

    def _rms_function(self) -> Callable[[Tensor], Tensor]:
        optics, owner = self.optics, self.owner
        sx, sy = owner._probes

        def rms_of(u: Tensor) -> Tensor:
            lens = optics.lens_at((1.0 / u)[:, None])
            m = psf_moments(lens, sx * owner.pixel_pitch, sy * owner.pixel_pitch, plane="sensor")
            return torch.sqrt((m.mu20 + m.mu02).clamp_min(0)).detach() / owner.pixel_pitch

        return rms_of

    def layer_at(self, i: int, dtype: torch.dtype) -> CompositeLayer:
        tau = self._tau_in.get(dtype)
        if tau is None:  # layer positions in the compute dtype, once per scene and dtype
            tau = self._tau_in[dtype] = self.tau.to(dtype)
        k = self.plan.indices[i]
        share_box = self._boxes(k)[1]
        alpha = torch.zeros_like(tau)
        if share_box is not None:  # α vanishes outside the share's support (k − 1 < τ < k + 1)
            r0, r1, c0, c1 = share_box
            alpha[..., r0:r1, c0:c1] = layer_opacity(tau[..., r0:r1, c0:c1], k)
        return CompositeLayer(
            self.blurs[i], alpha,
            lambda r, c: layer_share(tau[..., r, c], k), lambda r, c: layer_hidden(tau[..., r, c], k),
            boxes=lambda: self._boxes(k),
        )

    def _boxes(self, k: int) -> tuple[tuple[int, int, int, int] | None, tuple[int, int, int, int] | None]:
        """Bounding boxes of layer k's hidden pixels (τ >= k + 1, exact) and of its share's support
        (k − 1 < τ < k + 1; a row or column qualifies when its τ range overlaps), from the
        per-row and per-column extremes of τ: O(H + W) per layer."""
        rmin, rmax, cmin, cmax = self._extremes

        def box(rows: Tensor, cols: Tensor) -> tuple[int, int, int, int] | None:
            r, c = rows.nonzero(), cols.nonzero()
            if r.numel() == 0 or c.numel() == 0:
                return None
            return int(r[0]), int(r[-1]) + 1, int(c[0]), int(c[-1]) + 1

        hidden = box(rmax >= k + 1, cmax >= k + 1)
        share = box((rmin < k + 1) & (rmax > k - 1), (cmin < k + 1) & (cmax > k - 1))
        return hidden, share

    def forward(self, x: Tensor) -> Tensor:
        xw = warp_image(x, self.warp_field, self.owner.boundary)
        return composite_forward(xw, self.plan.n_layers, lambda i: self.layer_at(i, x.dtype), self.radii,
                                 self.owner.hidden)

    def adjoint(self, y: Tensor) -> Tensor:
        xh = composite_adjoint(y, self.plan.n_layers, lambda i: self.layer_at(i, y.dtype), self.radii,
                               self.owner.hidden)
        return warp_image_adjoint(xh, self.warp_field, self.owner.boundary)

    def explain(self) -> str:
        p = self.plan
        lines = [
            f"focus at {self.focus_distance:.6g} mm (sensor at {self.optics.sensor_distance():.6g} mm); "
            f"{p.n_layers} layer(s): {p.reason}",
        ]
        n_pix = self.tau.numel()
        for i, (k, d) in enumerate(zip(p.indices, p.depths(), strict=True)):
            _, share, _ = layer_coverage(self.tau, k, torch.float64)
            frac = float((share > 0).sum()) / n_pix
            field, blur = self.fields[i], self.blurs[i]
            if field is None or blur is None:
                cost = f"identity (PSF RMS radius < {self.owner.negligible_px:g} px: no work)"
            else:
                plan = blur.op.plan((1, 1, *self.owner.image_size))
                what = "its light" if i == 0 else "its light and its coverage (C + 1 channels, one call)"
                if blur.local is not None:
                    what += ", on its box grown by K/2"
                elif blur.boxed:
                    what += ", over the field nodes that reach its box"
                cost = (f"{field.grid[0]}x{field.grid[1]} grid, K={field.kernel_size}, {plan.path}-{plan.method}, "
                        f"est. {plan.est_seconds * 1e3:.3g} ms per channel; blurs {what}")
            rho = p.rms_px[i] if i < len(p.rms_px) else float("nan")
            lines.append(f"  layer {k:+d}: depth {d:.6g} mm, RMS radius up to {rho:.3g} px, covers "
                         f"{100 * frac:.3g} % of pixels; {cost}")
        lines.append("  distortion: " + self._warp_note)
        hidden = ("inpainted from each layer's neighbourhood" if self.owner.hidden == "inpaint"
                  else "not extended (hidden='none')")
        lines.append(f"  hidden content: {hidden}")
        return "\n".join(lines)


class DepthOperator:
    """The depth blur for one fixed depth map: a linear operator with its exact adjoint.

    ``op(x)`` blurs an image (BCHW/CHW/HW with the depth map's size), ``op.adjoint(y)`` is the
    transpose (so ``svblur.deconvolve(y, op)`` deconvolves with a known depth map), and
    ``op.explain()`` lists the layers and their cost. Built by :meth:`DepthBlur.operator`.
    """

    def __init__(self, owner: DepthBlur, depth: Tensor, focus: list[float]) -> None:
        self.owner = owner
        self.batch = depth.shape[0]
        if len(set(focus)) <= 1:
            self.parts = [(slice(0, None), _Scene(owner, depth, focus[0]))]
        else:  # per-sample focus ("auto" on a batch): one scene per sample
            self.parts = [(slice(b, b + 1), _Scene(owner, depth[b : b + 1], f)) for b, f in enumerate(focus)]

    @property
    def plans(self) -> list[LayerPlan]:
        return [s.plan for _, s in self.parts]

    @property
    def n_layers(self) -> int:
        """Layers of the (first) scene."""
        return self.parts[0][1].plan.n_layers

    @property
    def n_operators(self) -> int:
        """Layers that cost an operator (the others are identities), over all parts."""
        return sum(sum(b is not None for b in s.blurs) for _, s in self.parts)

    @property
    def operator_calls(self) -> int:
        return sum(sum(b.calls for b in s.blurs if b is not None) for _, s in self.parts)

    def _run(self, x: Tensor, adjoint: bool) -> Tensor:
        xb, restore = to_bchw(x, "y" if adjoint else "x")
        self.owner._check_image(xb)
        if self.batch not in (1, xb.shape[0]):
            raise ValueError(f"the depth map has batch {self.batch} but the image has batch {xb.shape[0]}")
        finite = torch.isfinite(xb)  # once here: the layer blurs run without their own checks
        if not bool(finite.all()):
            name = "y" if adjoint else "x"
            raise ValueError(f"{name} must be finite: it has {int((~finite).sum())} NaN/inf value(s) of {xb.numel()}")
        cdtype = compute_dtype(xb.dtype)
        xc = xb.to(cdtype)
        outs = []
        for sl, scene in self.parts:
            part = xc[sl] if len(self.parts) > 1 else xc
            outs.append(scene.adjoint(part) if adjoint else scene.forward(part))
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        return restore(out.to(xb.dtype))

    def __call__(self, x: Tensor) -> Tensor:
        return self._run(x, adjoint=False)

    def forward(self, x: Tensor) -> Tensor:
        return self._run(x, adjoint=False)

    def adjoint(self, y: Tensor) -> Tensor:
        return self._run(y, adjoint=True)

    def A(self, x: Tensor) -> Tensor:  # noqa: N802 - deepinv's name
        return self._run(x, adjoint=False)

    def A_adjoint(self, y: Tensor) -> Tensor:  # noqa: N802 - deepinv's name
        return self._run(y, adjoint=True)

    def explain(self) -> str:
        H, W = self.owner.image_size
        head = f"DepthBlur on {H}x{W} images: {self.owner.optics.describe()}"
        body = [s.explain() if len(self.parts) == 1 else f"sample {sl.start}: " + s.explain() for sl, s in self.parts]
        return "\n".join([head] + body)


class DepthBlur(nn.Module):
    """Depth-aware defocus with occlusion: ``blur(image, depth)``.

    Parameters
    ----------
    lens : ThickLens or Prescription
        Optics that know how their image moves with object distance
        (:func:`svblur.depth.focus.as_focusable`). A bare :class:`~svblur.optics.Lens` is refused
        (it has no focal length): wrap it in :class:`~svblur.depth.ThickLens`. Named ``lens`` as
        in ``psf_kernel``, ``PSFField`` and ``fit_lens``; ``optics=`` is its deprecated name.
    image_size : (H, W) or int
    pixel_pitch : float
        mm.
    focus_distance : float or "auto"
        Object distance (mm, from the front principal plane; ``inf`` allowed) the sensor is
        focused on: the sensor sits at its paraxial image, Z2 = Z1(focus_distance).
        ``"auto"``: per sample, the median depth of the centre window (middle half of each side).
    tolerance : float
        Largest RMS-radius difference (px) between adjacent layers' PSFs (default 0.25).
    negligible_px : float, optional
        A layer whose PSF (geometric RMS radius with the diffraction floor, plus the coma shift
        of its centroid) stays below this everywhere is applied as the identity; default
        ``tolerance``. 0 disables the shortcut.
    hidden : {"inpaint", "none"}
        Hidden content behind nearer layers: inpainted from each layer's neighbourhood
        (default), or left out.
    model : str, optional
        PSF model of the layer fields: any model of the catalogue (:mod:`svblur.psf.registry`)
        that accepts the optics; default that of :class:`~svblur.PSFField` for this optics
        (``"gaussian"`` for a ThickLens, ``"real_rays"`` for a prescription). A real-lens model
        (``"real_rays"``, ``"diffraction"`` on a prescription) builds each layer's field from
        ``optics.at_object_distance(d)`` itself, so a flat scene at distance d is exactly
        ``PSFField(optics.at_object_distance(d), ...)``; third-order models use ``lens_at(d)``
        (the same kernels, without the real-ray accuracy probe).
    boundary : {"zero", "reflect", "replicate", "circular"}
        Operator boundary of every layer.
    max_layers : int
        Upper bound on the layers of one scene (a coarser step beyond it, stated in explain()).
    dtype, device
        Of the layer fields' kernels.
    **field_kwargs
        Passed to every layer's :class:`~svblur.field.PSFField` (``grid``, ``kernel_size``,
        ``distortion``, ``variance_floor``, ``wavelength``, ``photometry="relative"``: each layer's
        kernels carry the relative illumination, docs/sensor.md, ...).

    Raises
    ------
    TypeError, ValueError
        Bad optics (a bare Lens), a focus distance inside the focal length (no real image) or
        NaN, a non-positive tolerance, bad image size or pitch; at call time a depth map of the
        wrong shape, NaN or too near (see :func:`check_depth`).

    Warns
    -----
    KernelExceedsImageWarning
        Once per instance, when a layer's kernel is larger than the image with
        ``boundary="zero"`` (the light spread past the edge is lost): use ``boundary="reflect"``.

    Notes
    -----
    The model, its adjoint and its limits are in ``docs/depth.md``. Layer fields are cached by
    (sensor position, layer disparity), so calls with similar scenes reuse them.
    """

    def __init__(
        self,
        lens: Any = None,
        image_size: tuple[int, int] | int | None = None,
        pixel_pitch: float | None = None,
        focus_distance: float | str | None = None,
        *,
        tolerance: float = 0.25,
        negligible_px: float | None = None,
        hidden: str = "inpaint",
        model: str | None = None,
        boundary: str = "zero",
        max_layers: int = 64,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        **field_kwargs: Any,
    ) -> None:
        super().__init__()
        lens = renamed_argument("lens", lens, "optics", field_kwargs.pop("optics", None), stacklevel=3)
        missing = [n for n, v in (("image_size", image_size), ("pixel_pitch", pixel_pitch),
                                  ("focus_distance", focus_distance)) if v is None]
        if missing:
            raise TypeError(f"DepthBlur() missing required argument(s) {missing}")
        assert image_size is not None and pixel_pitch is not None and focus_distance is not None
        self.optics: FocusableOptics = as_focusable(lens)
        self.image_size = check_pair("image_size", image_size)
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        self.tolerance = require_finite_float("tolerance", tolerance, positive=True)
        self.negligible_px = self.tolerance if negligible_px is None else require_finite_float(
            "negligible_px", negligible_px)
        if self.negligible_px < 0:
            raise ValueError(f"negligible_px must be >= 0, got {self.negligible_px}")
        self.hidden = check_choice("hidden", hidden, HIDDEN_MODES)
        kind = getattr(self.optics, "optics_kind", "lens")
        self.model = get_model(default_model(kind) if model is None else model, kind).name
        #: a real-lens model: layer fields of the optics itself, not of its third-order Lens
        self._real = kind in get_model(self.model).compute and kind != "lens"
        self.boundary = check_choice("boundary", boundary, BOUNDARIES)
        self.max_layers = check_positive_int("max_layers", max_layers, minimum=2)
        self.dtype = check_float_dtype("dtype", dtype)
        self.device = check_device("device", device)
        self.field_kwargs = dict(field_kwargs)
        if focus_distance == "auto":
            self.focus_distance: float | str = "auto"
        else:
            self.focus_distance = self._check_focus(focus_distance)
        self._probes = probe_offsets(self.image_size)
        self._fields: OrderedDict[tuple[float, float], tuple[PSFField | None, nn.Module | None]] = OrderedDict()
        self.fields_built = 0
        self._warned_kernel_size = False

    # -- building blocks ---------------------------------------------------------------------------
    def _check_focus(self, focus_distance: object) -> float:
        if isinstance(focus_distance, str):
            raise ValueError(f"focus_distance must be a distance in mm or 'auto', got {focus_distance!r}")
        if isinstance(focus_distance, bool) or not isinstance(focus_distance, (int, float, Tensor)):
            raise TypeError(f"focus_distance must be a distance in mm or 'auto', got {type(focus_distance).__name__}")
        self.optics.focus(float(focus_distance))  # validates: inside the focal length, NaN, negative
        return float(focus_distance)

    def _focused(self, focus_distance: float) -> FocusableOptics:
        return self.optics.focus(focus_distance)

    def _check_image(self, xb: Tensor) -> None:
        if tuple(xb.shape[-2:]) != self.image_size:
            raise ValueError(f"image must have spatial size image_size {self.image_size}, got {tuple(xb.shape[-2:])}")

    def _floor_mm2(self, lens: Lens) -> Tensor:
        if "variance_floor" in self.field_kwargs:
            return torch.as_tensor(float(self.field_kwargs["variance_floor"]), dtype=torch.float64)
        lam = self.field_kwargs.get("wavelength", DEFAULT_WAVELENGTH)
        return (AIRY_SIGMA_PER_LAMBDA_N * float(lam) * lens.f_number) ** 2

    def _is_negligible(self, lens: Lens) -> bool:
        """Whole PSF below ``negligible_px`` at every probe: √(ρ² + 2·floor) plus the coma shift."""
        if self.negligible_px <= 0 or self._real:  # real lenses: no third-order shortcut for the real PSF
            return False
        if self.field_kwargs.get("photometry", "unit") == "relative":  # the darkening is not negligible
            from ..photometry.apply import GREY_LEVEL_SKIP, corner_falloff

            if corner_falloff(lens, self.image_size, self.pixel_pitch) >= GREY_LEVEL_SKIP:
                return False
        p = self.pixel_pitch
        sx, sy = self._probes
        m = psf_moments(lens, sx * p, sy * p, plane="sensor")
        floor_px2 = self._floor_mm2(lens) / p**2 + PIXEL_INTEGRATION_FLOOR
        rho = torch.sqrt((m.mu20 + m.mu02).clamp_min(0) / p**2 + 2 * floor_px2)
        k = float(lens.E * lens.pupil_magnification**2 / lens.z2**2) * (p**2)
        r2 = sx**2 + sy**2
        keep_distortion = self.field_kwargs.get("distortion", "warp") == "kernel"
        ex = sx * (1 - (0.0 if keep_distortion else k) * r2)
        ey = sy * (1 - (0.0 if keep_distortion else k) * r2)
        shift = torch.sqrt((m.mean_x / p - ex) ** 2 + (m.mean_y / p - ey) ** 2)
        return bool(((rho + shift).detach().amax()) < self.negligible_px)

    def _layer(self, optics: FocusableOptics, u: float) -> tuple[PSFField | None, nn.Module | None]:
        """(field, operator) of the layer at disparity ``u`` for focused ``optics``, cached; both
        ``None`` for a negligible (identity) layer."""
        key = (optics.sensor_distance(), u)
        hit = self._fields.get(key)
        if hit is not None:
            self._fields.move_to_end(key)
            return hit
        distance = math.inf if u == 0 else 1.0 / u
        lens = optics.lens_at(distance)
        entry: tuple[PSFField | None, nn.Module | None] = (None, None)
        if not self._is_negligible(lens):
            layer_optics = optics.at_object_distance(distance) if self._real else lens
            field = PSFField(layer_optics, self.image_size, self.pixel_pitch, model=self.model, dtype=self.dtype,
                             device=self.device, **self.field_kwargs)
            with warnings.catch_warnings():  # one warning per DepthBlur, not one per layer (issue 22)
                warnings.simplefilter("ignore", KernelExceedsImageWarning)
                entry = (field, field.operator(boundary=self.boundary))
            too_large = kernel_exceeds_image(field.kernel_size, self.image_size, self.boundary)
            if too_large is not None and not self._warned_kernel_size:
                self._warned_kernel_size = True
                warnings.warn(f"a depth layer's {too_large}", KernelExceedsImageWarning, stacklevel=user_stacklevel())
            self.fields_built += 1
        self._fields[key] = entry
        if len(self._fields) > _MAX_CACHED_FIELDS:
            self._fields.popitem(last=False)
        return entry

    def _local(self, field: PSFField, op: nn.Module) -> tuple[int, SpatiallyVaryingBlur] | None:
        """(K, a blur of that one kernel for any image size) when the layer's field is one
        invariant kernel (node kernels equal to 10 ulp of their dtype: a field-independent PSF
        computed at each node) and the boundary is zero (the blur can then run on a crop,
        exactly); else ``None``."""
        if self.boundary != "zero":
            return None
        k = field.kernels
        tol = 10 * torch.finfo(k.dtype).eps * float(k.abs().max())
        if float((k - k[..., :1, :1, :, :]).abs().max()) > tol:
            return None
        return field.kernel_size, SpatiallyVaryingBlur(k[..., :1, :1, :, :].contiguous(), boundary="zero",
                                                       check_finite=False)  # the input is checked once per call

    def _warp_field(self, optics: FocusableOptics, distance: float) -> tuple[PSFField | None, str]:
        """A 1x1 field of the focused optics at ``distance`` that carries the distortion warp of the
        whole scene (the real chief ray's for a real-lens model), or ``None``; and what explain() says."""
        if self.field_kwargs.get("distortion", "warp") != "warp":
            return None, "inside the kernels (distortion='kernel')"
        kwargs = {k: v for k, v in self.field_kwargs.items() if k in ("axis", "distortion")}
        if self._real:
            kwargs.update({k: v for k, v in self.field_kwargs.items() if k == "ray_aiming"})
            field = PSFField(optics.at_object_distance(distance), self.image_size, self.pixel_pitch, grid=(1, 1),
                             kernel_size=3, model=self.model, dtype=self.dtype, device=self.device, **kwargs)
        else:
            lens = optics.lens_at(distance)
            if bool((lens.E == 0).all()):
                return None, "none (E = 0)"
            field = PSFField(lens, self.image_size, self.pixel_pitch, grid=(1, 1), kernel_size=3, dtype=self.dtype,
                             device=self.device, **kwargs)
        H, W = self.image_size
        (ar, ac), corner = field.axis, 0.0
        for r in (0, H - 1):
            for c in (0, W - 1):
                corner = max(corner, math.hypot(r - ar, c - ac))
        shift = field.max_distortion * corner
        if shift < NEGLIGIBLE_SHIFT_PX:  # a sub-0.1-px remap would blur (bilinear) more than it moves
            return None, f"not applied: it moves the corners by {shift:.2g} px < {NEGLIGIBLE_SHIFT_PX} px"
        return field, (f"applied once to the scene (image bilinear, depth nearest), the same for all layers: "
                       f"{shift:.3g} px at the corners")

    # -- public ------------------------------------------------------------------------------------
    def operator(self, depth: Tensor, batch_size: int | None = None) -> DepthOperator:
        """The depth blur for a fixed ``depth`` map (B1HW or HW, mm) as a linear operator with an exact adjoint."""
        B = depth.shape[0] if isinstance(depth, Tensor) and depth.ndim == 4 else 1
        d = check_depth(depth, (batch_size or B, 1, *self.image_size), self.optics.min_object_distance)
        if self.focus_distance == "auto":
            focus = auto_focus_distance(d)
            for f in focus:
                self._check_focus(f)
        else:
            focus = [float(self.focus_distance)]
        return DepthOperator(self, d, focus)

    def forward(self, image: Tensor, depth: Tensor) -> Tensor:
        """Blur ``image`` (BCHW, CHW or HW; returned in kind) of a scene at object distances ``depth`` (mm)."""
        xb, _ = to_bchw(image, "image")
        self._check_image(xb)
        check_finite_pixels("image", xb)  # by its name here (the operator calls its input x)
        return self.operator(depth, batch_size=xb.shape[0])(image)

    def explain(self, depth: Tensor) -> str:
        """The layers this depth map needs, why, and what each costs."""
        return self.operator(depth).explain()

    def extra_repr(self) -> str:
        return (f"image_size={self.image_size}, pixel_pitch={self.pixel_pitch}, focus_distance={self.focus_distance}, "
                f"tolerance={self.tolerance}, hidden={self.hidden!r}, model={self.model!r}")


def depth_blur(
    image: Tensor,
    depth: Tensor,
    lens: Any = None,
    pixel_pitch: float | None = None,
    focus_distance: float | str | None = None,
    **kwargs: Any,
) -> Tensor:
    """Functional form of :class:`DepthBlur`: ``DepthBlur(lens, image.shape[-2:], ...)(image, depth)``.

    ``kwargs`` are :class:`DepthBlur`'s keyword arguments (``optics=`` is the deprecated name of ``lens``).
    """
    xb, _ = to_bchw(image, "image")
    lens = renamed_argument("lens", lens, "optics", kwargs.pop("optics", None), stacklevel=3)
    module = DepthBlur(lens, (int(xb.shape[-2]), int(xb.shape[-1])), pixel_pitch, focus_distance, **kwargs)
    return module(image, depth)
