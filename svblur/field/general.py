"""The PSF field of a prescription without rotational symmetry: a 2-D field and a 2-D warp (issue 19).

:class:`svblur.PSFField` builds this for a :class:`svblur.Prescription` whose
:attr:`~svblur.Prescription.rotationally_symmetric` is False (decentred or tilted surfaces,
coordinate breaks, mirrors, biconics, toroids, apertures; a copy drawn by
:meth:`svblur.Tolerances.sample`) with ``model="real_rays"``; a symmetric prescription keeps the
symmetric fast path (``tracer="auto"``; ``tracer="general"`` forces this one, for comparisons).

Geometry
--------
Pixel (row, col) is the sensor point ``q = ((col − axis_col)·p, (row − axis_row)·p)`` in the
image plane's own frame (:mod:`svblur.lenses.frames`: its x, y axes; the sensor centre where the
last thickness ends is the default axis pixel). The field points are
``u = (tan θx, tan θy)`` (object at infinity, direction ∝ (u_x, u_y, 1) in the first surface's
frame) or the object point (mm). The real chief ray (aimed at the centre of the real stop) maps
``u`` to its sensor point ``C(u)``; its Jacobian at the centre of the field, ``J = ∂C/∂u (0)``
(central differences), is the first-order map, and the scene is the image that map forms:
the scene point of ``u`` is ``s = J u``. The warp is the rest of the chief ray's mapping,

    q = D(s) = C(J⁻¹ s),

a 2-D table (not a radial distortion): the image shift of a decentred element (D(0) = C(0), the
chief ray of the field centre), keystone from a tilted sensor, anamorphic and ordinary distortion.
:meth:`~svblur.PSFField.warp` applies it as the symmetric field does: output pixel q takes the scene
at ``s = D⁻¹(q)`` (solved on a coarse table of q by the chord method with J, then interpolated
bicubically per pixel) times ``det ∂D⁻¹/∂q`` (flux kept). For a symmetric system J = g·I (g the
paraxial image-height factor at the sensor) and D is the radial real distortion of the symmetric
field.

Kernels
-------
Node q's kernel is the real-ray PSF (:func:`svblur.psf.general_rays.general_ray_kernels`) of the
field point ``u = J⁻¹ D⁻¹(q)`` rendered about q (``distortion="warp"``; its chief ray lands on q),
or of ``u = J⁻¹ q`` rendered about q (``"kernel"``: the warp is inside the kernels). Every node is
traced (no rotational symmetry), except that a system mirror-symmetric about the y–z plane
(every frame decentred in y only and tilted about x only, apertures centred in x) has kernels at
(−x, y) equal to those at (x, y) with their columns reversed, and likewise about the x–z plane
(decentres in x, tilts about y); with a centred axis, an odd K and ``symmetry="auto"`` only the
nodes of one half (or quadrant) are traced (:func:`mirror_symmetry`, ``explain()`` says which).

Settings
--------
:func:`suggest_general_settings`: real spots at a 5 × 5 grid of probe pixels (corners and edges
included) give K (offset + 3σ of the largest spot) and the node spacing per axis (the bilinear
interpolation error of the spot variance and centroid, as :func:`svblur.field.suggest_real_ray_settings`
does along the diagonal of a symmetric lens).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F_nn
from torch import Tensor

from ..lenses.frames import Frame
from ..lenses.general_trace import GeneralSystem, aim_at_stop, first_order, general_system, launch_rays
from ..lenses.general_trace import trace_general_rays as _trace
from ..lenses.prescription import Prescription
from ..psf.general_rays import field_directions, general_ray_kernels, general_spot_moments
from .settings import FieldSettings

__all__ = [
    "ChiefRayMap", "GeneralField", "WarpTable", "warp_table", "mirror_symmetry", "suggest_general_settings",
    "build_general_field",
    "TRACERS",
]

#: ``PSFField(tracer=...)``: "auto" (the symmetric fast path when the prescription allows it),
#: "symmetric" (refused for a non-symmetric prescription), "general" (this module, always).
TRACERS = ("auto", "symmetric", "general")
#: The inverse chief-ray map is solved to this residual (px).
_INVERSE_TOLERANCE_PX = 1e-7
#: Coarse warp-table spacing (px) before the per-pixel bicubic interpolation.
_TABLE_SPACING_PX = 16


def mirror_symmetry(prescription: Prescription) -> tuple[bool, bool]:
    """Whether the system is mirror-symmetric about its y–z plane (x → −x) and about its x–z plane (y → −y).

    x → −x holds when every frame (``frame_before``, ``frame_after``) is decentred in y only and
    tilted about x only, and every :class:`~svblur.lenses.shapes.Aperture` is centred in x (biconic
    and toroidal sags are even in x and y); y → −y likewise with decentres in x and tilts about y.
    """
    mx = my = True
    for s in prescription.surfaces:
        for f in (s.frame_before, s.frame_after):
            if isinstance(f, Frame):
                if f.decenter_x or f.tilt_y or f.tilt_z:
                    mx = False
                if f.decenter_y or f.tilt_x or f.tilt_z:
                    my = False
        if s.aperture is not None:
            mx = mx and s.aperture.decenter_x == 0
            my = my and s.aperture.decenter_y == 0
    return mx, my


class ChiefRayMap:
    """The real chief ray's map ``C(u)`` from field points to sensor points (mm, image frame), its
    first-order part ``J`` and the inverse (module docstring), at the primary wavelength."""

    def __init__(self, prescription: Prescription, system: GeneralSystem | None = None) -> None:
        self.system = general_system(prescription) if system is None else system
        fo = first_order(self.system, entrance=prescription)
        self.first_order = fo
        self.stop_radius = (float(fo.stop_radius[0]), float(fo.stop_radius[1]))
        self.infinite = math.isinf(self.system.object_distance)
        self.step = 1e-4 if self.infinite else 1e-4 * max(1.0, self.system.object_distance)
        h = self.step
        u = torch.tensor([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h], [0.0, 0.0]], dtype=torch.float64)
        q, ok, _ = self.chief(u)
        if not bool(ok.all()):
            raise ValueError("the real chief ray of the field centre cannot be aimed through the stop or is lost")
        self.jacobian = torch.stack(((q[0] - q[1]) / (2 * h), (q[2] - q[3]) / (2 * h)), -1)  # [2 (q), 2 (u)]
        det = float(torch.linalg.det(self.jacobian))
        if not math.isfinite(det) or abs(det) < 1e-300:
            raise ValueError("the chief-ray map of this system is singular at the field centre (no image)")
        self.inverse_jacobian = torch.linalg.inv(self.jacobian)
        self.centre = q[4]  # C(0): where the chief ray of the field centre lands

    def chief(self, u: Tensor, initial: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Sensor points ``[..., 2]`` (mm) of the real chief rays of field points ``u [..., 2]``, ok, and
        their launch parameters ``[..., 2]`` (``initial``: a guess of those, e.g. of nearby points)."""
        shape = u.shape[:-1]
        uf = u.reshape(-1, 2)
        f = field_directions(self.system, uf)
        zero = torch.zeros(1, 2, dtype=torch.float64)
        ff = (f[0].reshape(-1, 1), f[1].reshape(-1, 1))
        a, ok = aim_at_stop(self.system, ff, zero, scale=max(self.stop_radius),
                            initial=None if initial is None else initial.reshape(-1, 1, 2))
        with torch.no_grad():
            tr = _trace(self.system, launch_rays(self.system, ff, a), clip=False)
        q = torch.stack((tr.x[:, 0], tr.y[:, 0]), -1)
        return q.reshape(shape + (2,)), (ok[:, 0] & tr.valid[:, 0]).reshape(shape), a[:, 0].reshape(shape + (2,))

    def field_of_scene(self, s: Tensor) -> Tensor:
        """``u = J⁻¹ s`` of scene points ``s [..., 2]`` (mm)."""
        return s @ self.inverse_jacobian.T

    def source(self, q: Tensor, pixel_pitch: float, iters: int = 30) -> Tensor:
        """Scene points ``s = D⁻¹(q)`` (mm) of sensor points ``q [..., 2]`` (mm), to 1e-7 px: the chord
        method with the Jacobian of D at the first guess ``s = q − C(0)`` (forward differences), each
        chief ray aimed from the previous one's launch.

        Raises
        ------
        ValueError
            A chief ray is lost, or the iteration does not converge (the warp folds).
        """
        s = q - self.centre
        tol = _INVERSE_TOLERANCE_PX * pixel_pitch
        lost = ValueError("the real chief ray is lost inside the image (vignetted or missed); cannot map the warp")
        d, ok, a = self.chief(self.field_of_scene(s))
        h = self.step * float(self.jacobian.abs().max())
        cols = []
        for j in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[j] = h
            dj, okj, _ = self.chief(self.field_of_scene(s + e), initial=a)
            ok = ok & okj
            cols.append((dj - d) / h)
        if not bool(ok.all()):
            raise lost
        jac = torch.stack(cols, -1)  # [..., 2 (D), 2 (s)]
        det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
        if not bool((det.abs() > 1e-12).all()):
            raise ValueError("the real chief ray's map folds inside the image (its Jacobian is singular)")
        for _ in range(iters):
            res = d - q
            if float(res.abs().max()) <= tol:
                return s
            step = torch.stack((jac[..., 1, 1] * res[..., 0] - jac[..., 0, 1] * res[..., 1],
                                -jac[..., 1, 0] * res[..., 0] + jac[..., 0, 0] * res[..., 1]), -1) / det[..., None]
            s = s - step
            d, ok, a = self.chief(self.field_of_scene(s), initial=a)
            if not bool(ok.all()):
                raise lost
        raise ValueError("the real chief ray's map could not be inverted inside the image (the warp folds)")


@dataclass
class GeneralField:
    """What :func:`build_general_field` computed (the field copies it; ``warp_grid`` makes the warp)."""

    settings: FieldSettings
    settings_suggested: bool
    grid: tuple[int, int]
    kernel_size: int
    kernels: Tensor
    lost: float
    symmetry_used: str
    n_kernels_computed: int
    mirror: tuple[bool, bool]
    chief: ChiefRayMap
    image_shift_px: tuple[float, float]
    max_displacement_px: float
    warp_is_identity: bool
    node_u: Tensor
    table: WarpTable

    def source_pixels(self, qx: Tensor, qy: Tensor) -> tuple[Tensor, Tensor]:
        """Scene offsets (px from the axis) of output offsets ``q`` (px), by the table (bicubic)."""
        return self.table.source_pixels(qx, qy)

    def warp_grid(self, image_size: tuple[int, int], axis: tuple[float, float], device: torch.device,
                  dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """The ``grid_sample`` grid (normalised, align_corners=True) of ``D⁻¹(q)`` for every output pixel
        ``[H, W, 2]`` and the flux factor ``det ∂D⁻¹/∂q`` ``[H, W]``."""
        H, W = image_size
        rows = torch.arange(H, dtype=torch.float64) - axis[0]
        cols = torch.arange(W, dtype=torch.float64) - axis[1]
        qy, qx = torch.meshgrid(rows, cols, indexing="ij")
        sx, sy = self.source_pixels(qx, qy)
        gxn = 2 * (sx + axis[1]) / (W - 1) - 1 if W > 1 else torch.zeros_like(sx)
        gyn = 2 * (sy + axis[0]) / (H - 1) - 1 if H > 1 else torch.zeros_like(sy)
        grid = torch.stack([gxn, gyn], dim=-1)
        # det ∂s/∂q by central differences over the pixels (one-sided at the border)
        one, zero = torch.ones_like(sx), torch.zeros_like(sx)
        dsx_dc, dsy_dc = (torch.gradient(sx, dim=1)[0], torch.gradient(sy, dim=1)[0]) if W > 1 else (one, zero)
        dsx_dr, dsy_dr = (torch.gradient(sx, dim=0)[0], torch.gradient(sy, dim=0)[0]) if H > 1 else (zero, one)
        flux = (dsx_dc * dsy_dr - dsx_dr * dsy_dc).abs()
        return grid.to(device=device, dtype=dtype), flux.to(device=device, dtype=dtype)


@dataclass
class WarpTable:
    """``D⁻¹`` on a coarse grid of output offsets (px from the axis): rows ``[my]``, cols ``[mx]``,
    the scene offsets ``source [my, mx, 2]`` (px), and the largest |q − s| (px)."""

    rows: Tensor
    cols: Tensor
    source: Tensor
    max_displacement_px: float
    extra: Tensor | None = None  # exact D⁻¹ (px) of the extra points asked for

    def source_pixels(self, qx: Tensor, qy: Tensor) -> tuple[Tensor, Tensor]:
        """Scene offsets (px) of output offsets ``q`` (px): the table's displacement, bicubic."""
        grid_q = torch.stack(torch.meshgrid(self.cols, self.rows, indexing="xy"), -1)  # [my, mx, 2] (x, y)
        disp = (self.source - grid_q).permute(2, 0, 1)[None]
        r0, r1 = float(self.rows[0]), float(self.rows[-1])
        c0, c1 = float(self.cols[0]), float(self.cols[-1])
        qx64, qy64 = qx.to(torch.float64), qy.to(torch.float64)
        gx = 2 * (qx64 - c0) / (c1 - c0) - 1
        gy = 2 * (qy64 - r0) / (r1 - r0) - 1
        g = torch.stack((gx, gy), -1).reshape(1, 1, -1, 2)
        d = F_nn.grid_sample(disp, g, mode="bicubic", align_corners=True, padding_mode="border")[0, :, 0]
        return (qx64 + d[0].reshape(qx.shape)).to(qx.dtype), (qy64 + d[1].reshape(qy.shape)).to(qy.dtype)


def warp_table(chief: ChiefRayMap, image_size: tuple[int, int], axis: tuple[float, float], pixel_pitch: float,
               distortion: str, extra: Tensor | None = None) -> WarpTable:
    """``D⁻¹`` at output pixels every ~16 px, from a pixel beyond the image on every side (solved exactly,
    :meth:`ChiefRayMap.source`); the identity for ``distortion="kernel"``. ``extra [m, 2]``: more output
    offsets (px) solved in the same call (one batch of chief rays), kept in ``table.extra``."""
    H, W = image_size
    ty = torch.linspace(-1.0, float(H), max(4, math.ceil((H + 1) / _TABLE_SPACING_PX) + 1), dtype=torch.float64)
    tx = torch.linspace(-1.0, float(W), max(4, math.ceil((W + 1) / _TABLE_SPACING_PX) + 1), dtype=torch.float64)
    ty, tx = ty - axis[0], tx - axis[1]
    TY, TX = torch.meshgrid(ty, tx, indexing="ij")
    q = torch.stack((TX, TY), -1)
    m = 0 if extra is None else extra.shape[0]
    allq = q.reshape(-1, 2) if extra is None else torch.cat((q.reshape(-1, 2), extra.to(torch.float64)))
    src = allq.clone() if distortion == "kernel" else chief.source(allq * pixel_pitch, pixel_pitch) / pixel_pitch
    table_src = src[: src.shape[0] - m].reshape(q.shape)
    return WarpTable(ty, tx, table_src, float((q - table_src).norm(dim=-1).max()),
                     None if extra is None else src[src.shape[0] - m:])


def _probe_pixels(image_size: tuple[int, int], axis: tuple[float, float], n: int = 5) -> tuple[Tensor, Tensor]:
    """Output offsets (px) of an n × n probe grid over the image, corners included: ``[n, n]`` each."""
    H, W = image_size
    rows = torch.linspace(0.0, H - 1.0, n, dtype=torch.float64) - axis[0]
    cols = torch.linspace(0.0, W - 1.0, n, dtype=torch.float64) - axis[1]
    qy, qx = torch.meshgrid(rows, cols, indexing="ij")
    return qx, qy


def _scene_of(chief: ChiefRayMap, qx: Tensor, qy: Tensor, p: float, distortion: str,
              table: WarpTable | None = None) -> Tensor:
    """Scene points (mm) ``[..., 2]`` whose kernels sit at output offsets q (px): exact, or by ``table``."""
    q = torch.stack((qx, qy), -1) * p
    if distortion == "kernel":
        return q
    if table is not None:
        sx, sy = table.source_pixels(qx, qy)
        return torch.stack((sx, sy), -1) * p
    return chief.source(q, p)


def suggest_general_settings(
    prescription: Prescription, image_size: tuple[int, int], pixel_pitch: float, *, axis: tuple[float, float],
    distortion: str = "warp", grid: tuple[int, int] | None = None, kernel_size: int | None = None,
    chief: ChiefRayMap | None = None, table: WarpTable | None = None, n_sigma: float = 3.0,
    tolerance: float = 0.1, max_grid: int = 32,
    max_kernel_size: int = 255, n_probes: int = 5,
) -> FieldSettings:
    """Grid and K of a non-symmetric prescription's field from real spots at an ``n_probes``² grid of
    probe pixels (module docstring): K = 2·ceil(max |centroid offset| + n_sigma·σ_max + ½) + 1; per
    axis a node spacing that keeps the bilinear interpolation error (Δ²/8)|∂²v| of the spot variance
    v = tr Σ + 1/6 below ``tolerance``·v and that of the centroid below 0.25 px. ``table``: the warp
    table that places the probes' scene points (else each is solved exactly)."""
    cm = ChiefRayMap(prescription) if chief is None else chief
    p = float(pixel_pitch)
    qx, qy = _probe_pixels(image_size, axis, n_probes)
    s = _scene_of(cm, qx, qy, p, distortion, table)
    u = cm.field_of_scene(s).reshape(-1, 2)
    centre = torch.stack((qx, qy), -1).reshape(-1, 2) * p
    with torch.no_grad():
        mean, cov, _ = general_spot_moments(prescription, u, centre, p, n_radial=6, n_angular=12,
                                            stop_radius=cm.stop_radius)
    sxx, syy, sxy = cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1]
    lam = 0.5 * (sxx + syy) + torch.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2) + 1.0 / 12
    extent = float((mean.norm(dim=-1) + n_sigma * lam.sqrt()).max()) + 0.5
    need = max(3, 2 * math.ceil(extent) + 1)
    reasons = []
    if kernel_size is None:
        K = min(need, max_kernel_size if max_kernel_size % 2 else max_kernel_size - 1)
        reasons.append(f"K={K} holds the largest real spot (offset + {n_sigma:g}σ = {extent:.1f} px over "
                       f"{n_probes}x{n_probes} probes)" + (f", capped from {need}" if K < need else ""))
    else:
        K = kernel_size
    if grid is None:
        H, W = image_size
        v = (sxx + syy + 1.0 / 6).reshape(n_probes, n_probes)
        mx, my = mean[:, 0].reshape(n_probes, n_probes), mean[:, 1].reshape(n_probes, n_probes)
        steps = (float(qx[0, 1] - qx[0, 0]) if n_probes > 1 else W, float(qy[1, 0] - qy[0, 0]) if n_probes > 1 else H)
        delta = []
        for dim, h in ((1, steps[0]), (0, steps[1])):
            if n_probes < 3 or h <= 0:
                delta.append(float(max(image_size)))
                continue
            d2v = (v.diff(2, dim=dim).abs() / h**2).clamp_min(1e-300)
            vm = v.narrow(dim, 1, n_probes - 2)
            d2o = torch.maximum(mx.diff(2, dim=dim).abs(), my.diff(2, dim=dim).abs()) / h**2
            lim_v = float(torch.sqrt(8 * tolerance * vm / d2v).min())
            lim_o = float(torch.sqrt(8 * 0.25 / d2o.clamp_min(1e-300)).min())
            delta.append(min(lim_v, lim_o, float(max(image_size))))
        gx = int(min(max(2, math.ceil(W / max(delta[0], 1e-9))), max_grid, W))
        gy = int(min(max(2, math.ceil(H / max(delta[1], 1e-9))), max_grid, H))
        reasons.append(f"grid {gy}x{gx}: node spacing ≤ {delta[1]:.0f} px (rows), {delta[0]:.0f} px (columns) keeps "
                       f"the interpolated spot variance within {100 * tolerance:g} % and the centroid within 0.25 px "
                       f"({n_probes}x{n_probes} real-ray probes, no rotational symmetry)")
        g = (gy, gx)
    else:
        g = grid
    return FieldSettings(g, K, "; ".join(reasons) + "." if reasons else "given by the caller.", None, extent, need)


def _mirror_axis(off: Tensor, use: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Computed node indices along one axis, and for every node the computed one it copies and
    whether it is flipped (``use``: the offsets are antisymmetric, compute the non-negative half)."""
    n = off.numel()
    idx = torch.arange(n)
    if not use or n == 1:
        return idx, idx, torch.zeros(n, dtype=torch.bool)
    h = n // 2
    keep = idx[h:]
    src = torch.where(idx >= h, idx, n - 1 - idx) - h
    return keep, src, idx < h


def build_general_field(
    prescription: Prescription, *, image_size: tuple[int, int], pixel_pitch: float, axis: tuple[float, float],
    centred: bool, off_x: Tensor, off_y: Tensor, grid_given: tuple[int, int] | None, settings: FieldSettings,
    settings_suggested: bool, spectra: list[Any], channels: bool, distortion: str, symmetry: str, dtype: torch.dtype,
    psf_kwargs: dict[str, Any], chief: ChiefRayMap, table: WarpTable,
) -> GeneralField:
    """Kernels at the ``(gy, gx)`` nodes (offsets ``off_y [gy]``, ``off_x [gx]`` px from the axis) and
    the warp table of a non-symmetric prescription (module docstring)."""
    p = float(pixel_pitch)
    K = settings.kernel_size
    gy, gx = off_y.numel(), off_x.numel()
    mx, my = mirror_symmetry(prescription)
    usable = symmetry == "auto" and centred and K % 2 == 1
    use_x, use_y = usable and mx and gx > 1, usable and my and gy > 1
    cols, col_src, col_flip = _mirror_axis(off_x, use_x)
    rows, row_src, row_flip = _mirror_axis(off_y, use_y)
    qy, qx = torch.meshgrid(off_y[rows], off_x[cols], indexing="ij")
    extra = table.extra
    if extra is not None and extra.shape[0] == gy * gx and distortion == "warp":  # the nodes, solved with the table
        s = (extra.reshape(gy, gx, 2)[rows][:, cols] * p)
    else:
        s = _scene_of(chief, qx, qy, p, distortion)
    u = chief.field_of_scene(s).reshape(-1, 2)
    centre = torch.stack((qx, qy), -1).reshape(-1, 2) * p
    out, lost = [], 0.0
    for spec in spectra:
        with torch.no_grad():
            k, info = general_ray_kernels(prescription, u, centre, p, K, spectrum=spec, dtype=dtype,
                                          supersample=psf_kwargs.get("supersample"),
                                          n_radial=psf_kwargs.get("n_radial"), n_angular=psf_kwargs.get("n_angular"),
                                          stop_radius=chief.stop_radius)
        out.append(k.reshape(rows.numel(), cols.numel(), K, K))
        lost = max(lost, float(info.lost.max()))
    kern = torch.stack(out, 0) if channels else out[0]
    # rebuild the full grid: copy, then reverse the columns / rows of the mirrored nodes
    full = kern.index_select(-4, row_src).index_select(-3, col_src)
    full = torch.where(col_flip[None, :, None, None], full.flip(-1), full)
    full = torch.where(row_flip[:, None, None, None], full.flip(-2), full)
    kind = {(False, False): "none", (True, False): "mirror x (about the y-z plane)",
            (False, True): "mirror y (about the x-z plane)", (True, True): "mirror x and y"}[(use_x, use_y)]
    disp = table.max_displacement_px
    shift = chief.centre / p
    return GeneralField(
        settings, settings_suggested, (gy, gx), K, full, lost, kind, int(rows.numel() * cols.numel()), (mx, my),
        chief, (float(shift[0]), float(shift[1])), disp, distortion == "kernel" or disp < 1e-9,
        u.reshape(rows.numel(), cols.numel(), 2), table,
    )


def general_explain_lines(g: GeneralField, distortion: str) -> list[str]:
    """The lines ``explain()`` adds for a non-symmetric prescription."""
    mx, my = g.mirror
    sym = ("mirror-symmetric about the y-z plane (x -> -x)" if mx else "") + (" and " if mx and my else "") + (
        "mirror-symmetric about the x-z plane (y -> -y)" if my else "")
    j = g.chief.jacobian
    lines = [
        "  tracer: general (frames, mirrors, toroids, apertures; no rotational symmetry, nodes traced in 2-D)"
        + (f"; {sym} by its frames" if sym else "; no mirror symmetry in its frames"),
        f"  first-order map J = dC/du = [[{float(j[0, 0]):.5g}, {float(j[0, 1]):.5g}], [{float(j[1, 0]):.5g}, "
        f"{float(j[1, 1]):.5g}]] mm per unit field",
    ]
    if distortion == "warp":
        lines.append(
            "  distortion: the real chief ray's 2-D mapping (a table, not radial), applied by warp: the image "
            f"centre moves by ({g.image_shift_px[0]:.3g}, {g.image_shift_px[1]:.3g}) px, at most "
            f"{g.max_displacement_px:.3g} px; kernels are centred on the real chief ray")
    else:
        lines.append(f"  distortion: kept in the kernels (the chief ray moves up to {g.max_displacement_px:.3g} px)")
    return lines


__all__ += ["general_explain_lines"]
