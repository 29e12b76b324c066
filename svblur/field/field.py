"""The PSF field: lens PSF kernels sampled at a grid of nodes across the image.

(The settings criterion is :mod:`svblur.field.settings`; the grid-free references
``per_pixel_blur`` and ``traced_blur`` are :mod:`svblur.field.reference`.)

A :class:`PSFField` turns a :class:`~svblur.optics.Lens` and a sensor description (image size,
pixel pitch, optical axis) into the node kernels that
:class:`~svblur.operator.SpatiallyVaryingBlur` interpolates. It chooses nothing silently: the
grid and the kernel size are either given or suggested by :func:`suggest_field_settings`,
which says why (``field.settings.reason`` and ``field.explain()``).

Geometry (docs/architecture.md)
-------------------------------
Node ``(i, j)`` of a ``(gy, gx)`` grid on an ``(H, W)`` image sits at pixel row
``(i + 0.5)·H/gy − 0.5`` and column ``(j + 0.5)·W/gx − 0.5``. Pixel ``(row, col)`` maps to the
paraxial sensor point ``((col − axis_col)·p, (row − axis_row)·p)`` (mm), the optical axis being
the image centre ``((H − 1)/2, (W − 1)/2)`` unless ``axis=(row, col)`` is given. That point is
fed to ``psf_kernel(..., plane="sensor")``; each kernel is centred on its node's paraxial point,
so a kernel's own offset is the PSF's centroid shift (coma, distortion) relative to that point.

Distortion
----------
The centroid of the model (model.md §4, not in the paper) is
``r·x*·[1 − F R² − E M² |x*|²/Z1²]``. Written with the paraxial sensor point ``s = r·x*`` the
distortion part is ``d(s) = −E M² |s|²/Z2² · s``, a radial remap of the whole image that can
reach many pixels at the field edge. Spreading it through the kernels would need large kernels
for a pure displacement, so by default (``distortion="warp"``) the kernels exclude it and
:meth:`PSFField.warp` applies it as a geometric remap (``grid_sample``): the output pixel
``q`` takes the scene at ``s = D⁻¹(q)`` times the area ratio ``1/det ∂D/∂s`` (flux is kept, as
in the per-pixel model), and the node kernel at ``q`` is the PSF of ``s`` rendered about ``q``.
With ``E = 0`` the warp is the identity and does no work. The bilinear remap adds up to
0.25 px² of variance and, with the zero boundary, does not blur back light that the distortion
moves out of the frame (``docs/field.md``).
``distortion="kernel"`` keeps the shift inside the kernels (exact in the blur model, but the
kernels must be large enough to hold it).

Symmetry
--------
The Seidel model is rotationally symmetric about the axis. When the node layout is symmetric
about the axis (the default axis) and ``K`` is odd, the kernel at ``(−x, y)`` is the kernel at
``(x, y)`` with its columns reversed, the one at ``(x, −y)`` has its rows reversed, and on a
square image with a square grid the one at ``(y, x)`` is the transpose of the one at
``(x, y)``. ``symmetry="auto"`` computes only the kernels of one quadrant (one octant when the
transpose applies, about 1/8 of the nodes) and fills the rest by these exact index maps.
A rotation-based reduction (kernels along one radius, rotated by φ) would save nothing more on
a regular grid: almost every octant node has its own radius. It is a different layout, the
polar field (``layout="polar"``: :mod:`svblur.field.polar`, docs/field.md).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F_nn
from torch import Tensor

from .._checks import (
    KernelExceedsImageWarning,
    check_choice,
    check_device,
    check_float_dtype,
    check_kernel_bytes,
    check_kernel_size,
    check_pair,
    kernel_exceeds_image,
    pupil_work_bytes,
    require_finite_float,
    to_bchw,
    user_stacklevel,
    wavelength_count,
)
from ..operator.blur import SpatiallyVaryingBlur
from ..operator.nodes import BOUNDARIES
from ..photometry.apply import check_photometry, illuminate_kernels
from ..psf.diffraction import ModelChoice, choose_model
from ..psf.kernel import psf_kernel
from ..psf.real_rays import correlation, real_ray_kernel
from ..psf.registry import KernelRequest, PSFModel, default_model, get_model, model_names, optics_kind
from ..psf.spectrum import SpectralResponse
from ._geometry import (
    DISTORTIONS,
    centred_offsets,
    check_axis,
    check_grid,
    check_lens,
    check_psf_kwargs,
    check_warp_range,
    distortion_coefficient,
    node_pixel_coordinates,
    undistort,
)
from .general import (
    TRACERS,
    ChiefRayMap,
    GeneralField,
    build_general_field,
    general_explain_lines,
    probe_pixels,
    suggest_general_settings,
    warp_table,
)

# the polar layout at import, not inside the first build (its two modules cost ~5 ms to import, ~22 ms to
# compile where no bytecode is cached: a once-per-process cost that the first polar build used to carry)
from .polar import polar_from_psf_field_args, psf_field_layout
from .real_rays import (
    WARN_CORRELATION,
    corner_radius_px,
    real_distortion_table,
    resolve_channels,
)
from .settings import FieldSettings, illumination_grid, suggest_field_settings, suggest_real_ray_settings

__all__ = ["PSFField", "SYMMETRIES", "RealRayField", "render_prescription"]

SYMMETRIES = ("auto", "none")
_WARP_MODE = "bilinear"


# ---------------------------------------------------------------------------------------------
# symmetry plan: which nodes to compute, and how the others follow from them
# ---------------------------------------------------------------------------------------------
@dataclass
class _SymmetryPlan:
    """Points to evaluate and the exact index maps that rebuild the full ``(gy, gx)`` field."""

    px: Tensor  # [m] x offsets (px from the axis) of the computed nodes
    py: Tensor  # [m]
    kind: str  # "none" | "mirror" | "mirror+transpose"
    mirror: _Mirror | None = None  # the index maps (None for kind "none")


@dataclass
class _Mirror:
    """Rebuilding: computed [.., m, K, K] -> quadrant [.., ny, nx, K, K] -> full [.., gy, gx, K, K]."""

    quad_index: Tensor  # [ny*nx] index into the m computed kernels
    quad_transpose: Tensor  # [ny, nx] bool
    row_index: Tensor  # [gy] quadrant row of each full row
    row_flip: Tensor  # [gy] bool
    col_index: Tensor  # [gx]
    col_flip: Tensor  # [gx] bool
    quad_shape: tuple[int, int]


def _symmetry_plan(off_y: Tensor, off_x: Tensor, centred: bool, kernel_size: int, symmetry: str) -> _SymmetryPlan:
    # index bookkeeping on a few nodes: numpy (a dozen small torch ops cost more than the plan, more so on a
    # process's first build, issue 21); the plan's tensors are made once at the end
    gy, gx = off_y.numel(), off_x.numel()
    oy, ox = off_y.detach().cpu().numpy(), off_x.detach().cpu().numpy()
    t = torch.from_numpy
    if symmetry == "none" or not centred or kernel_size % 2 == 0 or gy * gx == 1:
        full_y, full_x = np.meshgrid(oy, ox, indexing="ij")
        return _SymmetryPlan(px=t(full_x.reshape(-1)), py=t(full_y.reshape(-1)), kind="none")
    hy, hx = gy // 2, gx // 2
    vy, vx = oy[hy:], ox[hx:]  # non-negative offsets, ascending
    ny, nx = vy.size, vx.size
    rows, cols = np.arange(gy), np.arange(gx)
    row_index = t(np.where(rows >= hy, rows, gy - 1 - rows) - hy)
    col_index = t(np.where(cols >= hx, cols, gx - 1 - cols) - hx)
    row_flip, col_flip = t(rows < hy), t(cols < hx)
    if ny == nx and np.array_equal(vy, vx):  # transposable
        a, b = np.triu_indices(ny, 0, nx)  # computed nodes: y = v[a] <= x = v[b]
        lookup = np.full((ny, nx), -1, dtype=np.int64)
        lookup[a, b] = np.arange(a.size)
        aa, bb = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        quad_index = lookup[np.minimum(aa, bb), np.maximum(aa, bb)].reshape(-1)
        return _SymmetryPlan(px=t(vx[b]), py=t(vy[a]), kind="mirror+transpose", mirror=_Mirror(
            t(quad_index), t(aa > bb), row_index, row_flip, col_index, col_flip, (ny, nx)))
    qy, qx = np.meshgrid(vy, vx, indexing="ij")
    return _SymmetryPlan(px=t(qx.reshape(-1)), py=t(qy.reshape(-1)), kind="mirror", mirror=_Mirror(
        t(np.arange(ny * nx)), torch.zeros(ny, nx, dtype=torch.bool), row_index, row_flip, col_index, col_flip,
        (ny, nx)))


def _rebuild(values: Tensor, plan: _SymmetryPlan, grid: tuple[int, int], *, kernels: bool) -> Tensor:
    """Map computed values ``[..., m, (K, K)]`` to the full field ``[..., gy, gx, (K, K)]``.

    With ``kernels=True`` the trailing two dims are kernels and are flipped/transposed as the
    symmetry requires; with ``kernels=False`` values are per-node scalars (e.g. flags).
    """
    gy, gx = grid
    tail = 2 if kernels else 0
    lead = values.shape[: values.ndim - 1 - tail]
    m = plan.mirror
    if m is None:
        return values.reshape(lead + (gy, gx) + values.shape[values.ndim - tail :])
    ny, nx = m.quad_shape
    dev = values.device
    k_dims = values.shape[values.ndim - tail :]
    quad = values.index_select(values.ndim - 1 - tail, m.quad_index.to(dev))
    quad = quad.reshape(lead + (ny, nx) + k_dims)
    if kernels and plan.kind == "mirror+transpose":
        mask = m.quad_transpose.to(dev)[:, :, None, None]
        quad = torch.where(mask, quad.transpose(-1, -2), quad)
    row_dim = quad.ndim - 2 - tail
    full = quad.index_select(row_dim, m.row_index.to(dev)).index_select(row_dim + 1, m.col_index.to(dev))
    if kernels:
        full = torch.where(m.col_flip.to(dev)[None, :, None, None], full.flip(-1), full)
        full = torch.where(m.row_flip.to(dev)[:, None, None, None], full.flip(-2), full)
    return full


# ---------------------------------------------------------------------------------------------
# the field
# ---------------------------------------------------------------------------------------------
class PSFField:
    """Lens PSF kernels at a ``(gy, gx)`` grid of nodes across an ``(H, W)`` image.

    Parameters
    ----------
    lens : Lens or Prescription
        Any optics of the optics protocol (``svblur/optics/protocol.py``). A Lens of any batch
        shape: ``()`` gives kernels ``[gy, gx, K, K]``, ``(C,)`` per-channel ``[C, gy, gx, K, K]``,
        ``(B, C)`` or ``(B, 1)`` per-sample ``[B, C, gy, gx, K, K]``. A single
        :class:`svblur.Prescription` (a real lens, docs/real_rays.md): with a real-lens model
        (``"real_rays"``, ``"diffraction"``) its node kernels are traced through the real lens
        and the warp is the real chief ray's distortion; any other model runs on
        ``prescription.to_lens()`` and reports its accuracy against real rays
        (``probe_correlation``, warns below ``WARN_CORRELATION``).
    image_size : (H, W) or int
    pixel_pitch : float
        Pixel pitch (mm), square pixels.
    grid : (gy, gx) or int, optional
        Node grid; suggested by :func:`suggest_field_settings` when not given.
    kernel_size : int, optional
        K; suggested when not given. Odd K keeps the kernel centre on a pixel (and lets the
        field use the exact mirror symmetry).
    model : str, optional
        A model of the catalogue (:mod:`svblur.psf.registry`) that accepts this optics; default
        ``"gaussian"`` for a Lens, ``"real_rays"`` for a prescription
        (:func:`svblur.psf.registry.default_model`). ``"auto"`` chooses per lens and
        wavelength between ``"rays"`` and ``"diffraction"`` from the Airy radius against the
        geometric spot and the pixel (:func:`svblur.psf.diffraction.choose_model`; ``model_choice``
        and ``explain()`` say why). The wave models take ``wavelength=`` (mm) in ``psf_kwargs``.
    axis : (row, col), optional
        Pixel position of the optical axis; default the image centre ``((H−1)/2, (W−1)/2)``.
    distortion : {"warp", "kernel"}
        Where the distortion (E) shift of the centroid goes (module docstring).
    dtype, device
        Of the kernels (optics runs in float64 inside ``psf_kernel``).
    symmetry : {"auto", "none"}, keyword-only
        ``"auto"`` computes one quadrant/octant of the kernels and fills the rest by exact flips
        and transposes where the layout allows (centred axis, odd K); ``"none"`` computes all.
    layout : {"cartesian", "polar", "auto"}, keyword-only
        ``"polar"`` returns a :class:`svblur.field.polar.PolarPSFField` (kernels along one radius,
        rotated; rotationally symmetric optics); ``"auto"`` picks it when it needs at most half the
        kernel evaluations of the suggested grid (:func:`svblur.field.polar.resolve_layout`), and
        ``explain()`` says which and why. Default ``"cartesian"``.
    channels : SpectralResponse or "rgb", optional, keyword-only
        A prescription with a real-lens model: per-channel kernels ``[C, gy, gx, K, K]``, each the
        response-weighted sum over its wavelengths (lateral colour as channel-dependent centroids,
        one warp at the primary wavelength).
    ray_aiming : {"real", "paraxial"}, keyword-only
        Ray aiming of the real-lens models (see :func:`svblur.trace_rays`).
    tracer : {"auto", "symmetric", "general"}, keyword-only
        A prescription's real-ray tracer: ``"auto"`` uses the symmetric fast path when
        :attr:`~svblur.Prescription.rotationally_symmetric` holds and otherwise the 2-D field of
        :mod:`svblur.field.general` (every node traced by the general tracer, the chief ray's 2-D
        warp, mirror symmetry from the frames); ``"general"`` forces that one; ``"symmetric"``
        refuses a non-symmetric prescription.
    **psf_kwargs
        Passed to ``psf_kernel`` (e.g. ``variance_floor``, ``wavelength``).

    Attributes
    ----------
    kernels : Tensor ``lens.batch_shape + (gy, gx, K, K)``, each kernel sums to 1.
    settings : FieldSettings  (what was chosen and why)
    node_rows, node_cols : Tensor ``[gy]``, ``[gx]`` pixel coordinates of the nodes.
    node_x, node_y : Tensor ``[gy, gx]`` paraxial sensor points (mm) of the nodes.
    clipped : Tensor or None  skew-normal clipping flags ``lens.batch_shape + (gy, gx)``.
    symmetry_used : str  ``"none"``, ``"mirror"`` or ``"mirror+transpose"``.
    n_kernels_computed : int  kernels evaluated per lens (the rest follow by symmetry).
    optics : the optics given; prescription : it when a real lens, else None.
    channels : channel names or None; lost : largest fraction of light lost at a node (real lens);
    probe_correlation : a third-order model on a prescription: its smallest Eq. 29 correlation with
        real rays at the probes, else None; real_distortion : the largest relative real distortion
        inside the image (a real-lens model), else NaN.

    Examples
    --------
    >>> import torch
    >>> from svblur import presets
    >>> lens = presets.single_lens_camera(defocus=-0.084)
    >>> field = PSFField(lens, image_size=(60, 80), pixel_pitch=8 * 1.4e-3)  # the sensor binned 8x
    >>> field.grid, field.kernel_size, tuple(field.kernels.shape)
    ((15, 20), 15, (15, 20, 15, 15))
    >>> y = field.apply(torch.rand(1, 1, 60, 80))  # distortion warp, then the blur
    >>> tuple(y.shape)
    (1, 1, 60, 80)
    """

    kernels: Tensor  # node kernels (set by the build methods)
    layout: str  # "cartesian" or "polar" (docs/field.md, "The polar field")
    layout_reason: str  # why that layout

    def __init__(
        self,
        lens: Any,
        image_size: tuple[int, int] | int,
        pixel_pitch: float,
        grid: tuple[int, int] | int | None = None,
        kernel_size: int | None = None,
        model: str | None = None,
        *,
        axis: tuple[float, float] | None = None,
        distortion: str = "warp",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        symmetry: str = "auto",
        channels: SpectralResponse | str | None = None,
        ray_aiming: str = "real",
        photometry: str = "unit",
        layout: str = "cartesian",
        tracer: str = "auto",
        **psf_kwargs: Any,
    ) -> None:
        t0 = time.perf_counter()
        self.photometry = check_photometry(photometry)
        check_choice("layout", layout, ("cartesian", "polar", "auto"))
        self.tracer = check_choice("tracer", tracer, TRACERS)
        self._polar: Any = None  # layout "polar": the ring field this field delegates to (one class, two layouts)
        self._general: GeneralField | None = None  # a non-symmetric prescription's 2-D field (field/general.py)
        self.layout, self.layout_reason = "cartesian", "the default layout"
        nonsym = optics_kind(lens) == "prescription" and not getattr(lens, "rotationally_symmetric", True)
        if nonsym and layout != "cartesian":  # the ring layout rotates kernels: it needs rotational symmetry
            if layout == "polar":
                raise ValueError("layout='polar' needs a rotationally symmetric system; this prescription is not "
                                 "(frames, mirrors, shapes or apertures): use layout='cartesian'")
            layout, self.layout_reason = "cartesian", "a non-symmetric prescription: no polar layout"
        if layout != "cartesian" and self._build_polar(lens, (image_size, pixel_pitch, grid, kernel_size, model), dict(
                axis=axis, distortion=distortion, dtype=dtype, device=device, symmetry=symmetry, channels=channels,
                ray_aiming=ray_aiming, layout=layout, **psf_kwargs)):
            return
        kind = optics_kind(lens)
        if kind is None:
            raise TypeError(f"lens must be a svblur.Lens or a svblur.Prescription, got {type(lens).__name__}")
        self.optics = lens
        self.prescription: Any = lens if kind == "prescription" else None
        entry = get_model(default_model(kind) if model is None else model, kind)
        self.model = entry.name
        self.image_size = check_pair("image_size", image_size)
        self.pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
        self.distortion = check_choice("distortion", distortion, DISTORTIONS)
        self.symmetry = check_choice("symmetry", symmetry, SYMMETRIES)
        self.axis, self._centred = check_axis(axis, self.image_size)
        self.dtype = check_float_dtype("dtype", dtype)
        self.device = check_device("device", device)
        self.ray_aiming = check_choice("ray_aiming", ray_aiming, ("real", "paraxial"))
        grid = None if grid is None else check_grid(grid, self.image_size)
        kernel_size = None if kernel_size is None else check_kernel_size("kernel_size", kernel_size)
        if kernel_size is not None and kernel_size % 2 == 0:
            warnings.warn(f"kernel_size {kernel_size} is even: the kernel centre falls between pixels and the blurred "
                          "image shifts by half a pixel against the model; use an odd kernel_size",
                          stacklevel=user_stacklevel())
        self.channels: tuple[str, ...] | None = None
        self.lost = 0.0
        self.probe_correlation: float | None = None
        self.real_distortion = float("nan")
        self._probe_report = ""
        self._real = kind == "prescription" and kind in entry.compute  # a real-lens model (docs/real_rays.md)
        self._operators: dict[str, Any] = {}
        self._warp_grid_cache: tuple | None = None
        general = self._real and (tracer == "general" or (tracer == "auto" and nonsym))
        if tracer == "symmetric" and nonsym:
            raise ValueError("tracer='symmetric' needs a rotationally symmetric prescription; this one has frames, "
                             "mirrors, shapes or apertures: use tracer='auto' or 'general'")
        if tracer != "auto" and not self._real:
            raise ValueError(f"tracer={tracer!r} chooses the real-ray tracer of a prescription with a real-lens model; "
                             f"model {self.model!r} on {kind} optics traces no rays")
        if nonsym and not self._real:
            raise ValueError(f"model {self.model!r} needs a rotationally symmetric system (third-order optics); this "
                             "prescription is not (frames, mirrors, shapes or apertures): use model='real_rays'")
        if general:
            self._build_general(grid, kernel_size, channels, psf_kwargs)
        elif self._real:
            self._build_real(grid, kernel_size, channels, psf_kwargs)
        else:
            if channels is not None:
                raise ValueError(f"channels= needs a prescription with a real-lens model {_real_models()}; model "
                                 f"{self.model!r} on {kind} optics runs the third-order optics")
            self.psf_kwargs = check_psf_kwargs(psf_kwargs)
            self.lens = check_lens(lens.to_lens() if kind == "prescription" else lens)
            self._build_seidel(entry, grid, kernel_size)
            if self.prescription is not None:
                self._probe_cheap_model(self.psf_kwargs)
        self._illuminate(self.optics if self._real else self.lens)
        self.build_time_s = time.perf_counter() - t0

    def _illuminate(self, optics: Any) -> None:
        """``photometry="relative"``: each node kernel times the relative illumination at its node
        (svblur/photometry/apply.py); ``self.illumination`` [..., gy, gx], or None when not applied."""
        self.illumination: Tensor | None = None
        if self.photometry == "relative":
            self.kernels, self.illumination = illuminate_kernels(
                self.kernels, optics, self.node_x, self.node_y, self.image_size, self.pixel_pitch,
                None if self._centred else self.axis)

    def _build_seidel(self, entry: PSFModel, grid: tuple[int, int] | None, kernel_size: int | None) -> None:
        """Kernels of the third-order optics ``self.lens`` (any batch shape)."""
        if self.device is not None:
            self.lens = self.lens.to(self.device)
        dev = self.device if self.device is not None else self.lens.E.device

        k = distortion_coefficient(self.lens, self.pixel_pitch)
        self.distortion_coefficient = k
        self.max_distortion = check_warp_range(k, self.image_size, self.axis, self.distortion)
        self._warp_is_identity = self.distortion == "kernel" or bool((self.lens.E == 0).all())

        # model="auto": geometric or diffraction per lens and wavelength (docs/diffraction.md)
        self.model_choice: ModelChoice | None = None
        if self.model == "auto":
            self.model_choice = choose_model(self.lens, self.image_size, self.pixel_pitch, self.axis,
                                             self.psf_kwargs.get("wavelength"))
        geometric = self.model_choice.geometric_model if self.model_choice is not None else self.model
        wave = entry.wave or (self.model_choice is not None and self.model_choice.model != geometric)
        if grid is None or kernel_size is None:
            self.settings = suggest_field_settings(
                self.lens, self.image_size, self.pixel_pitch,
                model=geometric if geometric in model_names("lens", wave=False, per_lens_choice=False) else "gaussian",
                axis=None if self._centred else self.axis, distortion=self.distortion,
                grid=grid, kernel_size=kernel_size,
            )
            self._settings_suggested = True
        else:
            self.settings = FieldSettings(grid, kernel_size, f"grid {grid[0]}x{grid[1]} and kernel_size "
                                          f"{kernel_size} given by the caller.")
            self._settings_suggested = False
        self.grid = self.settings.grid
        self.kernel_size = self.settings.kernel_size
        if self.photometry == "relative" and grid is None:  # nodes for the darkening too (photometry/apply.py)
            self.grid = illumination_grid(self.lens, self.image_size, self.pixel_pitch, self.grid,
                                          None if self._centred else self.axis)
        if wave and kernel_size is None:  # the Airy pattern's rings reach beyond the geometric spot
            sizing = entry.kernel_size or get_model("diffraction").kernel_size
            assert sizing is not None
            self.kernel_size = sizing(self.lens, self.pixel_pitch, self.psf_kwargs.get("wavelength"), self.kernel_size)
        # memory, before any kernel is computed (svblur/_checks.py: MAX_KERNEL_BYTES)
        n_nodes = math.prod(tuple(self.lens.batch_shape)) * self.grid[0] * self.grid[1]
        check_kernel_bytes(n_nodes, self.kernel_size, self.dtype, "grid / kernel_size, or split the lens batch",
                           copies=3, work="pupil arrays", work_bytes=pupil_work_bytes(  # issue 18: the peak
                               n_nodes, wavelength_count(self.psf_kwargs), self.psf_kwargs.get("pupil_samples"))
                           if wave else 0)

        plan = self._place_nodes()
        self.symmetry_used = plan.kind
        self.n_kernels_computed = plan.px.numel()
        kernels, clipped = self._compute(plan.px.to(dev), plan.py.to(dev), k.to(dev))
        self.kernels = _rebuild(kernels, plan, self.grid, kernels=True)
        self.clipped = None if clipped is None else _rebuild(clipped, plan, self.grid, kernels=False)

    def _build_real(self, grid: tuple[int, int] | None, kernel_size: int | None,
                    channels: SpectralResponse | str | None, psf_kwargs: dict[str, Any]) -> None:
        """Kernels of a prescription with a real-lens model (field/real_rays.py, docs/real_rays.md)."""
        lens = self.prescription
        self.psf_kwargs = dict(psf_kwargs)
        self.lens = lens  # warp() reads lens.batch_shape: one warp for every channel
        if len(getattr(lens, "batch_shape", ())) != 0:
            raise ValueError("PSFField of a prescription needs a single (unbatched) prescription")
        self.channels, spectra = resolve_channels(channels)
        p = self.pixel_pitch
        rho_max = corner_radius_px(self.image_size, self.axis)
        self._rho_s, self._rho_q = real_distortion_table(lens, rho_max, p, ray_aiming=self.ray_aiming)
        rel = (self._rho_q[1:] - self._rho_s[1:]) / self._rho_s[1:]
        self.real_distortion = float(np.abs(rel[self._rho_s[1:] <= rho_max]).max()) if rel.size else 0.0
        self.max_distortion = self.real_distortion
        self._warp_is_identity = self.distortion == "kernel" or self.real_distortion < 1e-9
        grid_c, k_c = grid, kernel_size
        if grid_c is None or k_c is None:
            self.settings = suggest_real_ray_settings(
                lens, self.image_size, p, axis=None if self._centred else self.axis, distortion=self.distortion,
                grid=grid_c, kernel_size=k_c, ray_aiming=self.ray_aiming,
                inverse_distortion=self.source_points,
            )
            self._settings_suggested = True
        else:
            self.settings = FieldSettings(grid_c, k_c, f"grid {grid_c[0]}x{grid_c[1]} and kernel_size {k_c} given by "
                                          "the caller.")
            self._settings_suggested = False
        self.grid, self.kernel_size = self.settings.grid, self.settings.kernel_size
        if self.photometry == "relative" and grid_c is None:  # nodes for the darkening too
            self.grid = illumination_grid(lens, self.image_size, p, self.grid, None if self._centred else self.axis)
        n_nodes = self.grid[0] * self.grid[1]  # memory, before any ray is traced (issue 18: the estimated peak)
        n_wl = max(len(lens.wavelengths) if spec is None else int(torch.as_tensor(spec[0]).numel()) for spec in spectra)
        wave_real = self.model == "diffraction"
        check_kernel_bytes(len(spectra) * n_nodes, self.kernel_size, self.dtype, "grid / kernel_size, or use fewer "
                           "channels" + (" or wavelengths" if wave_real else ""), copies=3,
                           work_bytes=pupil_work_bytes(n_nodes, n_wl, self.psf_kwargs.get("pupil_samples"))
                           if wave_real else 0, work=f"pupil arrays at {n_wl} wavelengths")
        plan = self._place_nodes()
        self.symmetry_used = plan.kind
        self.n_kernels_computed = plan.px.numel()
        kern, lost = self._compute_real(plan.px.to(torch.float64), plan.py.to(torch.float64), spectra)
        self.kernels = _rebuild(kern, plan, self.grid, kernels=True)
        if self.device is not None:
            self.kernels = self.kernels.to(self.device)
        self.lost = lost
        self.clipped = None
        self.distortion_coefficient = torch.zeros((), dtype=torch.float64)


    def _build_general(self, grid: tuple[int, int] | None, kernel_size: int | None,
                       channels: SpectralResponse | str | None, psf_kwargs: dict[str, Any]) -> None:
        """Kernels and the 2-D warp of a non-symmetric prescription (field/general.py, docs/real_rays.md)."""
        lens = self.prescription
        self.psf_kwargs = dict(psf_kwargs)
        self.lens = lens
        if len(getattr(lens, "batch_shape", ())) != 0:
            raise ValueError("PSFField of a prescription needs a single (unbatched) prescription")
        if self.model != "real_rays":
            raise ValueError(f"model {self.model!r}: a non-symmetric prescription's field has real-ray kernels only "
                             "(model='real_rays')")
        if self.ray_aiming != "real":
            raise ValueError("ray_aiming='paraxial' needs a rotationally symmetric prescription; the general tracer "
                             "aims every ray at the real stop (ray_aiming='real')")
        if self.photometry != "unit":
            raise ValueError("photometry='relative' is not available for a non-symmetric prescription yet")
        unknown = set(self.psf_kwargs) - {"supersample", "n_radial", "n_angular"}
        if unknown:
            raise TypeError(f"PSFField(model='real_rays') got unexpected keywords {sorted(unknown)}; it takes "
                            "['n_angular', 'n_radial', 'supersample']")
        self.channels, spectra = resolve_channels(channels)
        p = self.pixel_pitch
        chief = ChiefRayMap(lens)
        ax = self.axis
        # the nodes' (grid and K given) or the settings probes' D⁻¹ in the table's batch of chief rays
        if grid is not None and kernel_size is not None:
            self.grid, self.kernel_size = grid, kernel_size
            self._place_nodes()
            extra = torch.stack((self.node_x, self.node_y), -1).reshape(-1, 2) / p
        else:
            extra = torch.stack(probe_pixels(self.image_size, ax), -1).reshape(-1, 2)
        table = warp_table(chief, self.image_size, ax, p, self.distortion, extra)
        if grid is None or kernel_size is None:
            probes = None if table.extra is None else (table.extra, table.extra_launch)
            self.settings = suggest_general_settings(lens, self.image_size, p, axis=ax, distortion=self.distortion,
                                                     grid=grid, kernel_size=kernel_size, chief=chief, table=table,
                                                     probe_solution=probes)
            table.extra = table.extra_launch = None  # those were the probes, not the nodes
            self._settings_suggested = True
        else:
            self.settings = FieldSettings(grid, kernel_size, f"grid {grid[0]}x{grid[1]} and kernel_size {kernel_size} "
                                          "given by the caller.")
            self._settings_suggested = False
        self.grid, self.kernel_size = self.settings.grid, self.settings.kernel_size
        check_kernel_bytes(len(spectra) * self.grid[0] * self.grid[1], self.kernel_size, self.dtype,
                           "grid / kernel_size, or use fewer channels", copies=3)
        self._place_nodes()
        g = build_general_field(
            lens, image_size=self.image_size, pixel_pitch=p, axis=ax, centred=self._centred,
            off_x=self.node_x[0] / p, off_y=self.node_y[:, 0] / p, grid_given=grid, settings=self.settings,
            settings_suggested=self._settings_suggested, spectra=spectra, channels=self.channels is not None,
            distortion=self.distortion, symmetry=self.symmetry, dtype=self.dtype, psf_kwargs=self.psf_kwargs,
            chief=chief, table=table)
        self._general = g
        self.kernels = g.kernels if self.device is None else g.kernels.to(self.device)
        self.lost, self.clipped = g.lost, None
        self.symmetry_used, self.n_kernels_computed = g.symmetry_used, g.n_kernels_computed
        self._warp_is_identity = g.warp_is_identity
        # the largest chief-ray displacement relative to the half-diagonal (no radial distortion here)
        self.real_distortion = g.max_displacement_px / max(corner_radius_px(self.image_size, ax), 1.0)
        self.max_distortion = self.real_distortion
        self.distortion_coefficient = torch.zeros((), dtype=torch.float64)

    # -- real lenses ---------------------------------------------------------------------------
    def source_points(self, qx: Tensor, qy: Tensor) -> tuple[Tensor, Tensor]:
        """Paraxial sensor points s (px) whose real chief ray lands at q (px): s = D⁻¹(q)."""
        if self.distortion == "kernel" or self._warp_is_identity:
            return qx, qy
        if self._general is not None:
            return self._general.source_pixels(qx, qy)
        rq = torch.sqrt(qx * qx + qy * qy)
        rs = torch.as_tensor(np.interp(rq.detach().cpu().numpy(), self._rho_q, self._rho_s), dtype=qx.dtype)
        scale = torch.where(rq > 0, rs / torch.where(rq > 0, rq, torch.ones_like(rq)), torch.ones_like(rq))
        return qx * scale, qy * scale

    def _compute_real(self, qx: Tensor, qy: Tensor, spectra: list[Any]) -> tuple[Tensor, float]:
        p = self.pixel_pitch
        sx, sy = self.source_points(qx, qy)
        out, lost = [], 0.0
        entry = get_model(self.model, "prescription")
        # the per-node options this model takes (the catalogue's list); the rest are field-level arguments
        allowed = {"supersample", "n_radial", "n_angular", "pupil_samples"} & set(entry.options)
        kw = {k: v for k, v in self.psf_kwargs.items() if k in allowed}
        unknown = set(self.psf_kwargs) - set(kw)
        if unknown:
            raise TypeError(f"PSFField(model={self.model!r}) got unexpected keywords {sorted(unknown)}; "
                            f"it takes {sorted(allowed)}")
        compute = entry.compute["prescription"]  # the catalogue's real-lens model
        for spec in spectra:
            wl, weights = (None, None) if spec is None else spec  # a channel's spectrum, or the prescription's
            k, info = compute(KernelRequest(
                self.prescription, sx * p, sy * p, p, self.kernel_size, (qx * p, qy * p), "sensor", None, wl,
                self.dtype, kw.get("supersample"), 0.98, kw.get("n_radial"), kw.get("n_angular"), weights,
                kw.get("pupil_samples"), self.ray_aiming,
            ))
            out.append(k)
            lost = max(lost, float(info.lost.max()))
        kern = torch.stack(out, 0) if self.channels is not None else out[0]
        return kern, lost

    def _real_warp_grid(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """The warp grid and flux of the real chief ray's distortion (module docstring of field/real_rays.py)."""
        key = (str(device), dtype)
        if self._warp_grid_cache is not None and self._warp_grid_cache[0] == key:
            return self._warp_grid_cache[1]
        if self._general is not None:
            self._warp_grid_cache = (key, self._general.warp_grid(self.image_size, self.axis, device, dtype))
            return self._warp_grid_cache[1]
        H, W = self.image_size
        rows = torch.arange(H, dtype=torch.float64) - self.axis[0]
        cols = torch.arange(W, dtype=torch.float64) - self.axis[1]
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        sx, sy = self.source_points(qx, qy)
        gxn = 2 * (sx + self.axis[1]) / (W - 1) - 1 if W > 1 else torch.zeros_like(sx)
        gyn = 2 * (sy + self.axis[0]) / (H - 1) - 1 if H > 1 else torch.zeros_like(sy)
        grid = torch.stack([gxn, gyn], dim=-1).to(device=device, dtype=dtype)
        rs = torch.sqrt(sx * sx + sy * sy).numpy()
        drq = np.gradient(self._rho_q, self._rho_s)
        slope = np.interp(rs, self._rho_s, drq)
        rq = np.interp(rs, self._rho_s, self._rho_q)
        ratio = np.where(rs > 0, rq / np.where(rs > 0, rs, 1.0), slope)
        flux = torch.as_tensor(1.0 / (ratio * slope)).to(device=device, dtype=dtype)
        self._warp_grid_cache = (key, (grid, flux))
        return grid, flux

    def _probe_cheap_model(self, psf_kwargs: dict[str, Any]) -> None:
        """Eq. 29 correlation of this field's model against real rays at 3 diagonal probes (K of the field)."""
        p = self.pixel_pitch
        rho = corner_radius_px(self.image_size, self.axis)
        frac = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
        c = frac * rho / math.sqrt(2.0) * p
        K = self.kernel_size
        try:
            real = real_ray_kernel(self.prescription, c, c, p, K, plane="sensor", ray_aiming=self.ray_aiming,
                                   dtype=torch.float64)
        except ValueError as err:
            self._probe_report = f"  real-ray probes failed ({err}); no accuracy check"
            return
        cheap = psf_kernel(self.lens, c, c, p, K, model=self.model, plane="sensor", dtype=torch.float64, **psf_kwargs)
        corr = correlation(cheap, real)
        self.probe_correlation = float(corr.min())
        parts = ", ".join(f"{float(r):.3f} at {100 * float(f):.0f}%" for r, f in zip(corr, frac, strict=True))
        self._probe_report = f"  accuracy vs real rays (Eq. 29 correlation, field fraction of the corner): {parts}"
        if self.probe_correlation < WARN_CORRELATION:
            msg = (f"the third-order model {self.model!r} correlates only {self.probe_correlation:.3f} with this lens's"
                   " "
                   f"real-ray PSF (< {WARN_CORRELATION}); use model='real_rays' for this lens")
            self._probe_report += "\n  WARNING: " + msg
            warnings.warn(msg, stacklevel=user_stacklevel())

    def _real_explain(self) -> str:
        """explain() of a real-lens model: the model, settings, distortion, colour."""
        H, W = self.image_size
        gy, gx = self.grid
        lines = [
            f"PSFField: {self.model} kernels ("
            + ("exact real rays" if self.model == "real_rays" else "wave optics of the real exit pupil")
            + f", ray aiming {self.ray_aiming!r}) on a {gy}x{gx} grid, "
            f"K={self.kernel_size}, for a {H}x{W} image at pixel pitch {self.pixel_pitch * 1000:.4g} µm",
            f"  settings ({'suggested' if self._settings_suggested else 'given'}): {self.settings.reason}",
            f"  kernels {tuple(self.kernels.shape)}"
            + (f", channels {self.channels}" if self.channels is not None else ", the prescription's spectrum"),
            f"  layout: cartesian ({getattr(self, 'layout_reason', 'the default layout')})",
            f"  symmetry: {self.symmetry_used}; {self.n_kernels_computed} of {gy * gx} node kernels computed"
            f" per channel, built in {self.build_time_s * 1000:.1f} ms",
            f"  largest fraction of light lost at a node (vignetting, TIR): {self.lost:.3g}",
        ]
        if self._general is not None:
            lines += general_explain_lines(self._general, self.distortion)
        elif self.distortion == "warp":
            lines.append(f"  distortion: the real chief ray's, {100 * self.real_distortion:.3g} % at most, applied by "
                         "warp; kernels are centred on the real chief ray" if not self._warp_is_identity else
                         "  distortion: none")
        else:
            lines.append(f"  distortion: kept in the kernels ({100 * self.real_distortion:.3g} % at most)")
        return "\n".join(lines)

    # -- kernels -------------------------------------------------------------------------------
    def _compute(self, qx: Tensor, qy: Tensor, k: Tensor) -> tuple[Tensor, Tensor | None]:
        """Kernels ``batch + (m, K, K)`` at output offsets ``q`` (px from the axis), one batched call."""
        p = self.pixel_pitch
        lens_e = self.lens.reshape(tuple(self.lens.batch_shape) + (1,))
        center = None
        if self.distortion == "warp" and not self._warp_is_identity:
            k_e = k.reshape(tuple(self.lens.batch_shape) + (1,))
            sx, sy = undistort(k_e, qx, qy)
            shape = sx.shape
            center = (torch.broadcast_to(qx * p, shape), torch.broadcast_to(qy * p, shape))
            x, y = sx * p, sy * p
        else:
            x, y = qx * p, qy * p
        choice = self.model_choice
        model = self.model if choice is None else "diffraction" if choice.model == "mixed" else choice.model
        out = psf_kernel(
            lens_e, x, y, p, self.kernel_size, model=model, center=center, plane="sensor",
            dtype=self.dtype, return_info=True, **self.psf_kwargs,
        )
        kern, info = out
        full = tuple(self.lens.batch_shape) + (qx.numel(), self.kernel_size, self.kernel_size)
        if choice is not None and choice.model == "mixed":  # each lens/wavelength its own model
            geo = psf_kernel(lens_e, x, y, p, self.kernel_size, model=choice.geometric_model, center=center,
                             plane="sensor", dtype=self.dtype, **self.psf_kwargs)
            use = choice.use_diffraction.to(kern.device)
            kern = torch.where(use.reshape(use.shape + (1, 1, 1)), kern, geo)
        kern = torch.broadcast_to(kern, full)
        clipped = info.clipped
        if clipped is not None:
            clipped = torch.broadcast_to(clipped, full[:-2])
        return kern, clipped

    # -- distortion ----------------------------------------------------------------------------
    def _warp_grid(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Sampling grid ``batch + (H, W, 2)`` of ``D⁻¹`` (normalised, align_corners=True) and the
        flux factor ``batch + (H, W)``, ``1/det ∂D/∂s`` at the source points; cached per device/dtype."""
        if self._real:
            return self._real_warp_grid(device, dtype)
        key = (str(device), dtype)
        if self._warp_grid_cache is not None and self._warp_grid_cache[0] == key:
            return self._warp_grid_cache[1]
        H, W = self.image_size
        rows = torch.arange(H, dtype=torch.float64, device=device) - self.axis[0]
        cols = torch.arange(W, dtype=torch.float64, device=device) - self.axis[1]
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        k = self.distortion_coefficient.to(device).reshape(tuple(self.lens.batch_shape) + (1, 1))
        sx, sy = undistort(k, qx, qy)
        col = sx + self.axis[1]
        row = sy + self.axis[0]
        gxn = 2 * col / (W - 1) - 1 if W > 1 else torch.zeros_like(col)
        gyn = 2 * row / (H - 1) - 1 if H > 1 else torch.zeros_like(row)
        grid = torch.stack([gxn, gyn], dim=-1).to(dtype)
        # D(s) = s (1 − k|s|²) stretches radially by 1 − 3k|s|² and tangentially by 1 − k|s|²;
        # each source pixel's light is conserved, so the remapped irradiance is divided by the
        # area ratio (the per-pixel scatter model does the same implicitly).
        c = k * (sx * sx + sy * sy)
        flux = (1.0 / ((1.0 - 3.0 * c) * (1.0 - c))).to(dtype)
        if not (grid.requires_grad or flux.requires_grad):
            self._warp_grid_cache = (key, (grid, flux))
        return grid, flux

    @property
    def warp_is_identity(self) -> bool:
        """Whether :meth:`warp` is the identity (no distortion, or ``distortion="kernel"``)."""
        return bool(self._warp_is_identity)

    def source_grid(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float64) -> Tensor:
        """The ``grid_sample`` grid (normalised, align_corners=True) of the source point ``D⁻¹(q)`` of
        every output pixel q that :meth:`warp` samples: ``batch + (H, W, 2)``."""
        dev = torch.device(device) if device is not None else self.kernels.device
        return self._warp_grid(dev, dtype)[0]

    def warp(self, x: Tensor, boundary: str = "zero") -> Tensor:
        """Apply the lens distortion as a geometric remap (bilinear ``grid_sample``), conserving flux.

        Output pixel ``q`` takes the input at ``s = D⁻¹(q)``, ``D(s) = s(1 − k|s|²)`` with
        ``k = E M² p²/Z2²`` (see :func:`distortion_coefficient`), times ``1/det ∂D/∂s`` =
        ``1/((1 − 3k|s|²)(1 − k|s|²))``: the light of each scene point is kept, as in the
        per-pixel model where every source pixel's PSF (which carries the distortion shift)
        sums to one. Returns ``x`` itself (no work) when the lens has ``E = 0`` or the field was
        built with ``distortion="kernel"``.
        ``boundary`` says what the scene is outside the image, as for the blur: ``"zero"`` ->
        zeros, ``"reflect"`` -> reflection, ``"replicate"``/``"circular"`` -> border.
        Input HW, CHW or BCHW with spatial size ``image_size``; per-channel / per-sample lenses
        warp each channel / sample with its own distortion.
        """
        if self._polar is not None:
            return self._polar.warp(x, boundary=boundary)
        check_choice("boundary", boundary, BOUNDARIES)
        xb, restore = to_bchw(x)
        self._check_image(xb)
        if self._warp_is_identity:
            return x
        if xb.numel() == 0:  # batch or channels 0: an empty result, as kornia gives
            return x.clone()
        B, C, H, W = xb.shape
        grid, flux = self._warp_grid(xb.device, xb.dtype)
        pad = {"zero": "zeros", "reflect": "reflection", "replicate": "border", "circular": "border"}[boundary]
        bs = tuple(self.lens.batch_shape)
        if len(bs) == 0:
            out = F_nn.grid_sample(xb, grid.expand(B, H, W, 2), mode=_WARP_MODE, padding_mode=pad, align_corners=True)
            return restore(out * flux)
        grid = grid.reshape((1,) * (2 - len(bs)) + bs + (H, W, 2))
        grid = torch.broadcast_to(grid, (B, C, H, W, 2)).reshape(B * C, H, W, 2)
        flux = flux.reshape((1,) * (2 - len(bs)) + bs + (H, W))
        out = F_nn.grid_sample(xb.reshape(B * C, 1, H, W), grid, mode=_WARP_MODE, padding_mode=pad,
                               align_corners=True)
        return restore(out.reshape(B, C, H, W) * flux)

    def _check_image(self, xb: Tensor) -> None:
        if tuple(xb.shape[-2:]) != self.image_size:
            raise ValueError(
                f"x must have spatial size image_size {self.image_size} of this field, got {tuple(xb.shape[-2:])}"
            )

    def _place_nodes(self) -> Any:
        """Node pixels and sensor points (``node_rows/cols``, ``node_x/y``) and the symmetry plan."""
        (H, W), (gy, gx) = self.image_size, self.grid
        self.node_rows, self.node_cols = node_pixel_coordinates(self.image_size, self.grid)
        if self._centred:
            off_y, off_x = centred_offsets(H, gy), centred_offsets(W, gx)
        else:
            off_y, off_x = self.node_rows - self.axis[0], self.node_cols - self.axis[1]
        ny, nx = torch.meshgrid(off_y, off_x, indexing="ij")
        self.node_x, self.node_y = nx * self.pixel_pitch, ny * self.pixel_pitch
        return _symmetry_plan(off_y, off_x, self._centred, self.kernel_size, self.symmetry)

    # -- the polar layout ----------------------------------------------------------------------
    def _build_polar(self, lens: Any, args: tuple, kwargs: dict[str, Any]) -> bool:
        """Resolve ``layout`` ("polar" or "auto"); build the ring field when it is polar (True)."""
        if kwargs["channels"] is None:
            del kwargs["channels"]
        if kwargs["ray_aiming"] == "real":
            del kwargs["ray_aiming"]
        self.layout, self.layout_reason = psf_field_layout(lens, args, kwargs)
        if self.layout != "polar":
            return False
        if self.photometry != "unit":
            raise ValueError("photometry: 'relative' is not available with layout='polar' yet; use the Cartesian "
                             "layout (layout='cartesian')")
        self._polar = polar_from_psf_field_args(lens, args, kwargs, self.layout_reason)
        return True

    def __getattr__(self, name: str) -> Any:
        # layout="polar": the ring field's attributes (ring_kernels, radii, kernels, n_kernels_computed, ...)
        polar = self.__dict__.get("_polar")
        if polar is None or name.startswith("__"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        return getattr(polar, name)

    # -- operator ------------------------------------------------------------------------------
    def operator(self, boundary: str = "zero", **kw: Any) -> SpatiallyVaryingBlur:
        """The blur as a :class:`~svblur.operator.SpatiallyVaryingBlur` over these kernels
        (for inputs of this field's ``image_size`` only: another size is refused).

        Warns ``KernelExceedsImageWarning`` when the kernel is larger than the image and
        ``boundary="zero"`` (the light spread past the edge is lost): use ``boundary="reflect"``.
        With ``layout="polar"`` it is the ring field's :class:`~svblur.operator.polar.PolarBlur`."""
        if self._polar is not None:
            return self._polar.operator(boundary=boundary, **kw)
        kw.setdefault("image_size", self.image_size)
        too_large = kernel_exceeds_image(self.kernel_size, self.image_size, boundary)  # issue 22: say it, once
        if too_large is not None:
            warnings.warn(too_large, KernelExceedsImageWarning, stacklevel=user_stacklevel())
        return SpatiallyVaryingBlur(self.kernels, boundary=boundary, **kw)

    def apply(self, x: Tensor, boundary: str = "zero", **operator_kwargs: Any) -> Tensor:
        """Warp (distortion) then blur: the image the lens forms of scene ``x``.

        ``boundary`` is used for both; ``operator_kwargs`` (``window=``, ``method=``) go to the
        operator, which is cached per setting.
        """
        if self._polar is not None:
            return self._polar.apply(x, boundary=boundary, **operator_kwargs)
        xb, _ = to_bchw(x)
        self._check_image(xb)
        if xb.numel() == 0:  # batch or channels 0: an empty result, as kornia gives
            check_choice("boundary", boundary, BOUNDARIES)
            return x.clone()
        key = repr((boundary, sorted(operator_kwargs.items())))
        op = self._operators.get(key)
        if op is None:
            op = self._operators[key] = self.operator(boundary=boundary, **operator_kwargs)
        return op(self.warp(x, boundary=boundary))

    # -- reporting -----------------------------------------------------------------------------
    def explain(self) -> str:
        """What this field is and what it chose, in a few lines (a prescription: also the real
        distortion and light loss, or the accuracy of a third-order model against real rays)."""
        if self._polar is not None:
            return self._polar.explain()
        if self._real:
            return self._real_explain()
        if self.prescription is not None:
            head = f"PSFField of a prescription: model {self.model!r} on prescription.to_lens() (third-order optics)"
            return "\n".join([head, self._seidel_explain(), self._probe_report])
        return self._seidel_explain()

    def _seidel_explain(self) -> str:
        H, W = self.image_size
        gy, gx = self.grid
        K = self.kernel_size
        bs = tuple(self.lens.batch_shape)
        n_lens = math.prod(bs) if bs else 1
        total = gy * gx
        lines = [
            f"PSFField: {self.model} kernels on a {gy}x{gx} grid, K={K}, for a {H}x{W} image "
            f"at pixel pitch {self.pixel_pitch * 1000:.4g} µm",
            f"  optical axis at pixel (row {self.axis[0]:.1f}, col {self.axis[1]:.1f})"
            + (" (image centre)" if self._centred else ""),
            f"  settings ({'suggested' if self._settings_suggested else 'given'}): {self.settings.reason}"
            + (f" (K raised to {K} for the Airy rings)" if K != self.settings.kernel_size else ""),
            f"  kernels {tuple(self.kernels.shape)} {str(self.dtype).replace('torch.', '')} on "
            f"{self.kernels.device}; lens batch {bs if bs else 'scalar'}",
            f"  layout: cartesian ({getattr(self, 'layout_reason', 'the default layout')})",
            f"  symmetry: {self.symmetry_used}; {self.n_kernels_computed} of {total} node kernels computed per lens"
            f" ({self.n_kernels_computed * n_lens} in all), built in {self.build_time_s * 1000:.1f} ms",
        ]
        if getattr(self, "photometry", "unit") == "relative":
            ill = getattr(self, "illumination", None)
            lines.append("  photometry: relative, the corner falloff is below half a grey level (not applied)"
                         if ill is None else f"  photometry: relative, kernels carry the relative illumination "
                         f"({float(ill.min()):.3g} at the darkest node)")
        if self._warp_is_identity and self.distortion == "warp":
            lines.append("  distortion: E = 0, warp is the identity (no work)")
        elif self.distortion == "warp":
            corner_px = self.max_distortion * math.sqrt(
                max((r - self.axis[0]) ** 2 + (c - self.axis[1]) ** 2 for r in (0, H - 1) for c in (0, W - 1))
            )
            lines.append(
                f"  distortion: applied by warp (grid_sample), {self.max_distortion * 100:.3g} % = "
                f"{corner_px:.2f} px at the farthest corner; kernels exclude it"
            )
        else:
            lines.append(f"  distortion: kept inside the kernels ({self.max_distortion * 100:.3g} % at the corner)")
        if self.model_choice is not None:
            lines.append(f"  {self.model_choice.reason()}")
        if self.clipped is not None and bool(self.clipped.any()):
            n = int(self.clipped.sum())
            lines.append(f"  skew-normal: {n} of {self.clipped.numel()} node fits clipped at the skewness limit")
        return "\n".join(lines)

    def __repr__(self) -> str:
        if self._polar is not None:
            return f"PSFField(layout='polar', {self._polar!r})"
        return (
            f"PSFField(model={self.model!r}, image_size={self.image_size}, grid={self.grid}, "
            f"kernel_size={self.kernel_size}, kernels={tuple(self.kernels.shape)})"
        )


def _real_models() -> tuple[str, ...]:
    return tuple(n for n in model_names("prescription") if "prescription" in get_model(n, "prescription").compute)


class RealRayField(PSFField):
    """Deprecated alias: ``RealRayField(prescription, ...)`` is ``PSFField(prescription, ...)`` (one
    field class for every kind of optics, issue 17); it warns DeprecationWarning."""

    def __init__(self, lens: Any, *args: Any, **kwargs: Any) -> None:
        warnings.warn("RealRayField is deprecated: use svblur.PSFField(prescription, ...), one class for every "
                      "kind of optics", DeprecationWarning, stacklevel=2)
        super().__init__(lens, *args, **kwargs)


def render_prescription(
    x: Tensor, prescription: Any, pixel_pitch: float, *, channels: SpectralResponse | str | None = None,
    boundary: str = "zero", cache: dict[Any, PSFField] | None = None, ray_aiming: str = "real",
    model: str = "real_rays",
) -> tuple[Tensor, PSFField]:
    """Blur a BCHW image with a prescription's real-ray field (warp, then blur): the image it forms.

    The field (suggested grid and K) is built once per image size and cached in ``cache``.
    ``channels`` as for :class:`PSFField` (its C must equal the image's channel count; None uses
    the prescription's spectrum for every channel); ``model`` a real-lens model of the catalogue
    (``"real_rays"``, ``"diffraction"``). What ``svblur.LensBlur(prescription, ...)`` runs.

    Raises ValueError when the per-channel responses do not match the image's channels.
    """
    B, C, H, W = x.shape
    names = None if channels is None else resolve_channels(channels)[0]
    if names is not None and len(names) != C:
        raise ValueError(f"channels has {len(names)} responses {names} but the image has {C} channels")
    key = (H, W, float(pixel_pitch), None if names is None else (names, id(channels)), ray_aiming, model)
    field = None if cache is None else cache.get(key)
    if field is None:
        field = PSFField(prescription, (H, W), pixel_pitch, model=model, channels=channels, ray_aiming=ray_aiming,
                         dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device)
        if cache is not None:
            cache[key] = field
    return field.apply(x, boundary=boundary), field
