"""The ray system shared by the tensor and numpy tracers (`lenses/raytrace.py`, `lenses/_raytrace_numpy.py`).

:class:`RaySystem` (a lens as plain float64 tensors), :class:`ParaxialData` and
:func:`system_paraxial`, the per-system memo (`_memo`), the fused-step surface plan (`_surface_plan`,
`_surface_floats`, `_Surface`), the media indices (`_media`, `_numpy_media`), and the aim constants and
caches both tracers share (`_control_set`, `_MAP_DEGREE`, `_AIM_MAPS`, `_warm_tag`): one home for what
both import, so that nothing imports in a circle. The public names are re-exported by
`svblur.lenses.raytrace`, their documented home; conventions in its module docstring.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from .paraxial import ynu_trace as _ynu  # the one y–nu trace (issue 17)
from .polynomials import monomials as _monomials  # one home, shared with psf/real_pupil.py

#: Codes in :attr:`RayTrace.reason`: why a ray was dropped (0 = it arrived).
REASONS = {0: "arrived", 1: "missed a surface", 2: "vignetted", 3: "total internal reflection", 4: "not aimed"}


class RaySystem(NamedTuple):
    """A lens as the tracer sees it (float64 tensors; ``*b`` a lens batch, W wavelengths, N surfaces).

    curvature, conic, thickness, semi_diameter : ``[*b, N]`` (semi_diameter ``inf``: no clip)
    aspheric : ``[*b, N, A]`` (A4, A6, ...; A may be 0)
    index : ``[*b, W, N+1]``: index[..., 0] object space, index[..., i+1] after surface i
    primary_index : ``[*b, N+1]`` at the primary wavelength (pupils, field naming)
    stop : int, the stop surface
    object_distance : ``[*b]`` from the first vertex (> 0 for a real object; ``inf`` allowed)
    entrance_pupil_radius : ``[*b]`` (mm)
    wavelengths, wavelength_weights : ``[W]`` (mm; weights sum to 1)
    ideal_power : ``[N]`` or None: 1/f of the ideal thin lenses (0 elsewhere), not batched
    odd_aspheric : ``[N, P]`` or None: odd terms B3, B5, ... of the sag (Zemax ODDASPHE), not batched
    """

    curvature: Tensor
    conic: Tensor
    aspheric: Tensor
    thickness: Tensor
    semi_diameter: Tensor
    index: Tensor  # type: ignore[assignment]  # shadows tuple.index; the name the team uses
    primary_index: Tensor
    stop: int
    object_distance: Tensor
    entrance_pupil_radius: Tensor
    wavelengths: Tensor
    wavelength_weights: Tensor
    ideal_power: Tensor | None = None
    odd_aspheric: Tensor | None = None

    @property
    def batch_shape(self) -> torch.Size:
        return self.curvature.shape[:-1]

    @property
    def n_surfaces(self) -> int:
        return int(self.curvature.shape[-1])

    @property
    def vertex_z(self) -> Tensor:
        """``[*b, N]`` axial position of each vertex."""
        t = self.thickness
        return torch.cumsum(torch.cat((torch.zeros_like(t[..., :1]), t[..., :-1]), -1), -1)

    @property
    def image_z(self) -> Tensor:
        """``[*b]`` axial position of the image plane (the sensor)."""
        return self.thickness.sum(-1)

    @classmethod
    def from_arrays(
        cls, radius: Sequence[float] | Tensor, thickness: Sequence[float] | Tensor,
        index: Sequence[float] | Tensor, *, conic: Sequence[float] | Tensor | None = None,
        aspheric: Tensor | None = None, semi_diameter: Sequence[float] | Tensor | None = None,
        stop: int = 0, object_distance: float | Tensor = math.inf, entrance_pupil_radius: float | Tensor = 1.0,
        wavelengths: Sequence[float] | Tensor | None = None, wavelength_weights: Sequence[float] | Tensor | None = None,
    ) -> RaySystem:
        """A system from radii (``inf`` = flat), thicknesses and indices ``[..., (W,) N+1]``.

        ``index`` of shape ``[*b, N+1]`` is one wavelength; ``[*b, W, N+1]`` several (the first
        is the primary). Raises ValueError on inconsistent lengths or a stop out of range.
        """
        r = torch.as_tensor(radius, dtype=torch.float64)
        c = torch.where(torch.isinf(r), torch.zeros_like(r), 1.0 / torch.where(torch.isinf(r), torch.ones_like(r), r))
        t = torch.as_tensor(thickness, dtype=torch.float64)
        n = torch.as_tensor(index, dtype=torch.float64)
        ns = c.shape[-1]
        if t.shape[-1] != ns or n.shape[-1] != ns + 1:
            raise ValueError(
                f"radius ({ns}), thickness ({t.shape[-1]}) and index ({n.shape[-1]}, must be N+1) lengths disagree"
            )
        if not 0 <= stop < ns:
            raise ValueError(f"stop must be a surface number in [0, {ns - 1}], got {stop}")
        if n.dim() == c.dim():
            n = n.unsqueeze(-2)
        w = n.shape[-2]
        k = torch.zeros_like(c) if conic is None else torch.as_tensor(conic, dtype=torch.float64)
        a = torch.zeros(c.shape + (0,), dtype=torch.float64) if aspheric is None else torch.as_tensor(
            aspheric, dtype=torch.float64)
        sd = (torch.full_like(c, math.inf) if semi_diameter is None
              else torch.as_tensor(semi_diameter, dtype=torch.float64))
        lam = torch.full((w,), 0.5875618e-3, dtype=torch.float64) if wavelengths is None else torch.as_tensor(
            wavelengths, dtype=torch.float64)
        ww = torch.full((w,), 1.0 / w, dtype=torch.float64) if wavelength_weights is None else torch.as_tensor(
            wavelength_weights, dtype=torch.float64)
        b = torch.broadcast_shapes(c.shape[:-1], t.shape[:-1], n.shape[:-2], k.shape[:-1], sd.shape[:-1])
        return cls(
            c.expand(b + (ns,)), k.expand(b + (ns,)), a.expand(b + a.shape[-2:]), t.expand(b + (ns,)),
            sd.expand(b + (ns,)), n.expand(b + n.shape[-2:]), n[..., 0, :].expand(b + (ns + 1,)), stop,
            torch.as_tensor(object_distance, dtype=torch.float64).expand(b),
            torch.as_tensor(entrance_pupil_radius, dtype=torch.float64).expand(b), lam, ww / ww.sum(),
        )


# ----------------------------------------------------------------------------- paraxial (y–nu)
class ParaxialData(NamedTuple):
    """First-order data the tracer needs (``[*b]`` float64, primary wavelength; positions from vertex 1).

    entrance_pupil_z, entrance_pupil_radius, exit_pupil_z, stop_radius (paraxial marginal height
    at the stop), gaussian_image_z (paraxial focus), image_height_factor g (ideal image height per
    unit object-space chief slope at infinity, or the magnification m for a finite object),
    infinite (bool: object at infinity).
    """

    entrance_pupil_z: Tensor
    entrance_pupil_radius: Tensor
    exit_pupil_z: Tensor
    stop_radius: Tensor
    gaussian_image_z: Tensor
    image_height_factor: Tensor
    infinite: Tensor


def system_paraxial(system: RaySystem) -> ParaxialData:
    """Entrance/exit pupils, stop radius, paraxial focus and the field scale, by y–nu traces.

    Two rays from the first vertex plane, A = (y 1, nu 0) and B = (y 0, nu 1), reach the stop at
    heights y_A, y_B; the chief ray (through the stop centre) then crosses the axis in object
    space at z_ep = n₀ y_B / y_A (Welford §2.4). The exit pupil is where that chief ray crosses the
    axis in image space. Kept per system (identity and tensor versions) while no gradient flows.
    """
    out: ParaxialData = _memo(system, "paraxial", lambda: _system_paraxial(system))
    return out


def _system_paraxial(system: RaySystem) -> ParaxialData:
    if len(system.batch_shape) == 0 and all(not t.requires_grad and t.device.type == "cpu" and
                                            t.dtype == torch.float64 for t in _system_tensors(system)):
        return _system_paraxial_floats(system)
    c, t, n = system.curvature, system.thickness, system.primary_index
    one, zero = torch.ones_like(c[..., 0]), torch.zeros_like(c[..., 0])
    s = system.stop
    pw = system.ideal_power
    ya, _ = _ynu(one, zero, c, t, n, upto=s, power=pw)
    yb, _ = _ynu(zero, one, c, t, n, upto=s, power=pw)
    n0 = n[..., 0]
    z_ep = n0 * yb / ya
    d = system.object_distance
    infinite = torch.isinf(d)
    d_f = torch.where(infinite, torch.ones_like(d), d)
    R = system.entrance_pupil_radius
    z_last = system.vertex_z[..., -1]
    # chief ray with unit object-space slope (infinite object) or from unit object height (finite)
    u_c = torch.where(infinite, one, -1.0 / (z_ep + d_f))
    y0_c = -u_c * z_ep  # crosses z_ep at height 0
    # marginal ray: parallel at height R (infinite) or from the axial object point through the EP rim
    u_m = torch.where(infinite, zero, R / (z_ep + d_f))
    y0_m = torch.where(infinite, R, u_m * d_f)
    r_stop = y0_m * ya + n0 * u_m * yb
    ym, num = _ynu(y0_m, n0 * u_m, c, t, n, power=pw)
    yc, nuc = _ynu(y0_c, n0 * u_c, c, t, n, power=pw)
    n_img = n[..., -1]
    um, uc = num / n_img, nuc / n_img
    tiny = torch.full_like(um, 1e-300)
    z_gauss = z_last - ym / torch.where(um.abs() > 1e-300, um, tiny)
    z_xp = z_last - yc / torch.where(uc.abs() > 1e-300, uc, tiny)
    g = yc + uc * (z_gauss - z_last)  # chief height at the paraxial focus (per unit slope / height)
    return ParaxialData(z_ep, R, z_xp, r_stop, z_gauss, g, infinite)


def _system_paraxial_floats(system: RaySystem) -> ParaxialData:
    """:func:`_system_paraxial` of an unbatched CPU float64 system without gradients on Python floats:
    the same formulas in the same order (the y–nu traces of :func:`svblur.lenses.paraxial.ynu_trace`
    on floats), 0-d tensors out, the system's own entrance-pupil radius tensor kept (issue 23: a new
    lens pays a few µs instead of ~150 scalar tensor operations)."""
    c, t, n = system.curvature.tolist(), system.thickness.tolist(), system.primary_index.tolist()
    pw = None if system.ideal_power is None else system.ideal_power.tolist()
    s = system.stop
    ya, _ = _ynu(1.0, 0.0, c, t, n, upto=s, power=pw)
    yb, _ = _ynu(0.0, 1.0, c, t, n, upto=s, power=pw)
    n0 = n[0]
    z_ep = n0 * yb / ya
    d = float(system.object_distance)
    infinite = math.isinf(d)
    d_f = 1.0 if infinite else d
    R_t = system.entrance_pupil_radius
    R = float(R_t)
    z_last = 0.0
    for v in t[:-1]:  # the last vertex (the cumulative sum of the gaps)
        z_last += v
    u_c = 1.0 if infinite else -1.0 / (z_ep + d_f)
    y0_c = -u_c * z_ep
    u_m = 0.0 if infinite else R / (z_ep + d_f)
    y0_m = R if infinite else u_m * d_f
    r_stop = y0_m * ya + n0 * u_m * yb
    ym, num = _ynu(y0_m, n0 * u_m, c, t, n, power=pw)
    yc, nuc = _ynu(y0_c, n0 * u_c, c, t, n, power=pw)
    n_img = n[-1]
    um, uc = num / n_img, nuc / n_img
    z_gauss = z_last - ym / (um if abs(um) > 1e-300 else 1e-300)
    z_xp = z_last - yc / (uc if abs(uc) > 1e-300 else 1e-300)
    g = yc + uc * (z_gauss - z_last)

    def f64(v: float) -> Tensor:
        return torch.tensor(v, dtype=torch.float64)

    return ParaxialData(f64(z_ep), R_t, f64(z_xp), f64(r_stop), f64(z_gauss), f64(g), torch.tensor(infinite))


class _Surface(NamedTuple):
    """What one trace step needs of a surface: Python floats for an unbatched system without
    gradients (so spheres, planes and unclipped surfaces skip terms), else broadcastable views."""

    c: Tensor | float
    k: Tensor | float
    z0: Tensor | float
    sd2: Tensor | float | None  # None: no semi-diameter to clip by
    closed: bool  # a sphere or conic: the closed-form step (no aspheric, odd or ideal-lens term)


#: Per-system data (the step plan, the media, the paraxial data, the aim key), keyed by the system's
#: identity and its tensors' versions (an in-place edit changes a version, so no stale entry is ever
#: returned; the entry holds the system, so its id is not reused); never kept for a system with a
#: tensor that requires grad. Most recently used last, at most _PLANS_MAX entries.
_PLANS: dict[tuple, tuple[Any, tuple[int, ...], Any]] = {}


_PLANS_MAX = 64


def _system_tensors(system: RaySystem) -> tuple[Tensor, ...]:
    return tuple(t for t in system if isinstance(t, Tensor))


def _memo(system: RaySystem, what: Any, build: Any) -> Any:
    """``build()`` cached per (system, what): reused while the system is the same object with the
    same tensor versions; never cached for a system with a tensor that requires a gradient."""
    tensors = _system_tensors(system)
    if any(t.requires_grad for t in tensors):
        return build()
    key = (id(system), what)
    versions = tuple(t._version for t in tensors)
    hit = _PLANS.pop(key, None)
    if hit is not None and hit[0] is system and hit[1] == versions:
        _PLANS[key] = hit  # most recently used last: systems made per call do not push it out
        return hit[2]
    out = build()
    while len(_PLANS) >= _PLANS_MAX:
        _PLANS.pop(next(iter(_PLANS)))
    _PLANS[key] = (system, versions, out)
    return out


def _surface_plan(system: RaySystem, nd: int) -> list[_Surface]:
    """The per-surface step data of a system whose rays have ``nd`` trailing dims."""

    def build() -> list[_Surface]:
        n_s = system.n_surfaces
        floats = _surface_floats(system)
        if floats is not None:  # an unbatched system on the CPU without gradients: read on floats
            return floats
        asph = system.aspheric
        has_asph = ((asph != 0).reshape(-1, n_s, asph.shape[-1]).any(0).any(-1).tolist() if asph.shape[-1]
                    else [False] * n_s)
        odd = system.odd_aspheric
        has_odd = (odd != 0).any(-1).tolist() if odd is not None and odd.shape[-1] else [False] * n_s
        ideal = (system.ideal_power != 0).tolist() if system.ideal_power is not None else [False] * n_s
        closed = [not (a or o or p) for a, o, p in zip(has_asph, has_odd, ideal, strict=True)]
        params = (system.curvature, system.conic, system.vertex_z, system.semi_diameter)
        grads = any(t.requires_grad for t in params)
        if len(system.batch_shape) == 0 and not grads:
            cf, kf, zf, sf = (t.tolist() for t in params)
            return [_Surface(cf[i], kf[i], zf[i], None if math.isinf(sf[i]) else sf[i] * sf[i], closed[i])
                    for i in range(n_s)]
        pad = (1,) * nd
        c, k, z0, sd = (t.movedim(-1, 0).reshape((n_s,) + t.shape[:-1] + pad).unbind(0) for t in params)
        clip = torch.isfinite(system.semi_diameter).reshape(-1, n_s).any(0).tolist()
        return [_Surface(c[i], k[i], z0[i], sd[i] * sd[i] if clip[i] else None, closed[i]) for i in range(n_s)]

    plan: list[_Surface] = _memo(system, ("plan", nd), build)
    return plan


def _surface_floats(system: RaySystem) -> list[_Surface] | None:
    """:func:`_surface_plan` of an unbatched CPU system without gradients, read by one ``tolist`` per
    tensor and a running sum for the vertices (the sequential sum of :attr:`RaySystem.vertex_z`'s
    cumsum, so the same floats; tested) instead of a dozen small tensor operations (issue 23: a new
    lens's plan); None for any other system."""
    params = (system.curvature, system.conic, system.thickness, system.semi_diameter, system.aspheric)
    extra = [t for t in (system.odd_aspheric, system.ideal_power) if t is not None]
    if len(system.batch_shape) != 0 or any(t.requires_grad or t.device.type != "cpu" for t in params + tuple(extra)):
        return None
    n_s = system.n_surfaces
    cf, kf, tf, sf = (t.tolist() for t in params[:4])
    special = [False] * n_s
    for t in (system.aspheric, system.odd_aspheric):
        if t is not None and t.shape[-1]:
            special = [a or b for a, b in zip(special, (t.detach().numpy() != 0).any(-1).tolist(), strict=True)]
    if system.ideal_power is not None:
        special = [a or b for a, b in zip(special, (system.ideal_power.detach().numpy() != 0).tolist(), strict=True)]
    out, z = [], 0.0
    for i in range(n_s):
        out.append(_Surface(cf[i], kf[i], z, None if math.isinf(sf[i]) else sf[i] * sf[i], not special[i]))
        z = z + tf[i]
    return out


def _media(system: RaySystem, index: Tensor, nd: int) -> tuple[tuple[Tensor, ...], ...]:
    """Per surface i: n₁ (before it), μ = n₁/n₂, μ² and 1 − μ², viewed as ``[*b, W] + (1,)*(nd−1)``."""

    def build() -> tuple[tuple[Tensor, ...], ...]:
        nn = index.movedim(-1, 0)
        nn = nn.reshape(nn.shape + (1,) * (nd - 1))
        mu = nn[:-1] / nn[1:]
        mu2 = mu * mu
        return tuple(t.unbind(0) for t in (nn, mu, mu2, 1.0 - mu2))

    if index is system.index or index is system.primary_index:
        media: tuple[tuple[Tensor, ...], ...] = _memo(system, ("media", nd, index is system.index), build)
        return media
    return build()


def _closed_floats(plan: list[_Surface], first: int, last: int) -> bool:
    """Whether surfaces ``first .. last-1`` are spheres or conics held as floats (an unbatched
    system): what :func:`_closed_step_numpy` takes."""
    return all(plan[i].closed and isinstance(plan[i].c, float) for i in range(first, last))


def _numpy_media(system: RaySystem, index: Tensor, nd: int) -> tuple[tuple[np.ndarray, ...], ...]:
    """:func:`_media` as numpy arrays (kept per system like the media themselves)."""

    def build() -> tuple[tuple[np.ndarray, ...], ...]:
        # :func:`_media`'s arithmetic on numpy (the same correctly rounded quotients and products)
        nn = np.moveaxis(index.detach().cpu().numpy(), -1, 0)
        nn = nn.reshape(nn.shape + (1,) * (nd - 1))
        mu = nn[:-1] / nn[1:]
        mu2 = mu * mu
        return tuple(tuple(t) for t in (nn, mu, mu2, 1.0 - mu2))

    if index is system.index or index is system.primary_index:
        media: tuple[tuple[np.ndarray, ...], ...] = _memo(system, ("numpy media", nd, index is system.index), build)
        return media
    return build()


_MAP_DEGREE = 5


#: Fitted stop → entrance-pupil maps by (front group, field points, wavelengths): a map depends on
#: nothing else, so the traces that share it (a wave kernel's coarse extent and its pupil grid, a
#: field's repeated builds) aim once. Keyed by value, never with gradients; most recent last.
_AIM_MAPS: dict[tuple, tuple[Tensor, Tensor, Any]] = {}


_AIM_MAPS_MAX = 32


def _warm_tag(system: RaySystem, par: ParaxialData, ox: Tensor, oy: Tensor) -> tuple | None:
    """What a later aim compares to warm-start from this one: the front group's layout and
    first-order data (stop, surfaces to it, an unbatched lens only), its entrance pupil and the
    field points ``[n]`` (object slopes or heights); numpy copies (the comparison is a handful of
    small array operations, cheaper in numpy than in torch)."""
    if len(system.batch_shape) != 0:
        return None
    s = system.stop

    def lens_part() -> tuple:  # kept per system (its identity and tensor versions)
        front = np.concatenate([t[: s + 1].detach().cpu().numpy() for t in (system.curvature, system.thickness)])
        return front, float(par.entrance_pupil_radius), float(par.stop_radius.abs()), front.tobytes()

    front, r_ep, r_stop, front_bytes = _memo(system, "warm tag", lens_part)
    # the last slot: what warm starts derive from the kept map, filled on first use (:func:`_warm_pool`)
    return (s, system.n_surfaces, front, r_ep, r_stop, ox.detach().reshape(-1).cpu().numpy(),
            oy.detach().reshape(-1).cpu().numpy(), front_bytes, {})


#: The pseudo-inverse of the control set's monomials, ``[T, n_control]`` little-endian float64: a
#: constant of the aim (49 fixed points, degree 5; it depends on no lens), stored as
#: :func:`_control_pinv_computed` gives it (``torch.linalg.pinv``) so that a process's first aim does
#: not pay for its first LAPACK call and the monomials (~0.6-1 ms of a first real-ray build, issue 21
#: item 3). Regenerate with ``_control_pinv_computed().numpy().astype("<f8").tofile(path)``; the
#: tests hold it to the computed one.
_CONTROL_PINV_FILE = Path(__file__).with_name("data") / "aim_control_pinv.f64"


def _control_points() -> tuple[Tensor, Tensor]:
    """The aiming control set: the chief ray and 4 rings × 12 (normalised stop coordinates ``[49]``)."""
    rings = torch.tensor([0.35, 0.65, 0.88, 1.0], dtype=torch.float64)
    ang = torch.arange(12, dtype=torch.float64) * (2 * math.pi / 12)
    cu = torch.cat((torch.zeros(1, dtype=torch.float64), (rings[:, None] * torch.cos(ang)).reshape(-1)))
    cv = torch.cat((torch.zeros(1, dtype=torch.float64), (rings[:, None] * torch.sin(ang)).reshape(-1)))
    return cu, cv


def _control_pinv_computed() -> Tensor:
    """The pseudo-inverse of the degree-5 monomials at the control points ``[T, n_control]``, computed."""
    cu, cv = _control_points()
    return torch.linalg.pinv(_monomials(cu, cv, _MAP_DEGREE)[0])


@functools.lru_cache(maxsize=1)
def _control_set() -> tuple[Tensor, Tensor, Tensor]:
    """The aiming control set (chief + 4 rings × 12, normalised stop coordinates) and the
    pseudo-inverse of its degree-5 monomials (internal constants, never handed out): the stored
    one (:data:`_CONTROL_PINV_FILE`), or computed where the file cannot be read."""
    cu, cv = _control_points()
    shape = ((_MAP_DEGREE + 1) * (_MAP_DEGREE + 2) // 2, cu.numel())
    try:
        raw = np.frombuffer(_CONTROL_PINV_FILE.read_bytes(), dtype="<f8")
    except OSError:
        raw = np.empty(0)
    if raw.size != math.prod(shape):
        return cu, cv, _control_pinv_computed()
    return cu, cv, torch.from_numpy(raw.astype(np.float64).reshape(shape))  # a copy: writable, native order
