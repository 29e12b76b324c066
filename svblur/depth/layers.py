"""Depth layers: disparity-uniform quantisation from a PSF tolerance, and soft coverage.

Defocus grows (to first order) linearly in the *disparity* u = 1/d (d the object distance):
the image distance obeys 1/Z_Foc,Img = 1/f − u, so equal steps in u are roughly equal steps
of blur. The layers therefore sit on a grid uniform in disparity, anchored at the focal
plane:

    u_k = u_f + k Δ,        k integer,

and the step Δ is the largest for which the PSFs of adjacent layers differ by less than a
stated tolerance: their RMS radii ``ρ = √(μ20 + μ02)`` (geometric, from the closed-form moments
of :func:`~svblur.optics.psf_moments`, in pixels) differ by less than ``tolerance`` (default
0.25 px) at every probe point of the field (centre, edge midpoints, corners and points in
between). With the slope bound ``s = max |∂ρ/∂u|`` over the disparities of interest,
``Δ = 0.98 · tolerance / s``. A pure-defocus lens has ``ρ = |1 − Z2/Z1(u)| |M| R/√2 / p``, so the
layer count over a depth range grows linearly with the aperture R and with the disparity span.

Soft coverage
-------------
A pixel at disparity u has the fractional layer position τ = (u − u_f)/Δ. It is split between
its two neighbouring layers k = ⌊τ⌋ (farther) and k + 1 (nearer) by the linear (hat) weights

    β_k = 1 − (τ − k),    β_{k+1} = τ − k,

its *shares* (they sum to one, so a quantised ramp shows no steps). Compositing back to front
needs *opacities* instead: the share of a layer divided by what nearer layers leave,
α_l = β_l / (1 − Σ_{j nearer} β_j). For the hat weights this is simply

    α_{k+1} = τ − k   (the nearer layer of the pair),    α_k = 1   (the farther one),

and 0 for every other layer. A layer no pixel has a share in is *unoccupied* and costs nothing.
The grid stops inside [0, 1/d_min): disparities beyond it (u = 0 at infinity, the nearest real
object) use the end layer, at most one step away, within the tolerance.

One layer
---------
When the PSF over the scene's whole disparity range stays within the tolerance (the RMS
radius spans less than ``tolerance`` at every probe), the scene is one layer: at the scene's
disparity when it is flat (exact), at the focal plane when the scene lies within the depth
of field (the in-focus field), else at the middle of its disparity range.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = [
    "LayerPlan",
    "disparity",
    "probe_offsets",
    "layer_step",
    "plan_layers",
    "layer_position",
    "layer_coverage",
    "layer_opacity",
    "layer_share",
    "layer_hidden",
    "occupied_layers",
    "STEP_SAFETY",
]

#: Fraction of the tolerance-limited step actually used (margin for the sampled slope bound).
STEP_SAFETY = 0.98
_N_SLOPE_SAMPLES = 257
_N_SPAN_SAMPLES = 65
_SNAP = 1e-9  # layer positions this close to an integer are snapped to it
_NO_LIMIT = 2**62  # grid end when every disparity forms a real image

RmsFunction = Callable[[Tensor], Tensor]  # disparities [n] (1/mm) -> RMS radius [n, P] (px)


def disparity(depth: Tensor) -> Tensor:
    """u = 1/d (1/mm) of object distances d (mm); ``inf`` gives 0. float64 unless float64 already."""
    return 1.0 / depth.to(torch.float64)


def probe_offsets(image_size: tuple[int, int], n: int = 5) -> tuple[Tensor, Tensor]:
    """Probe pixels' offsets (px) from the image centre: an ``n×n`` lattice including the borders.

    Returns ``(dx, dy)`` float64 tensors ``[n²]`` (columns follow x, rows follow y).
    """
    H, W = image_size
    ys = torch.linspace(0, H - 1, min(n, H), dtype=torch.float64) - (H - 1) / 2
    xs = torch.linspace(0, W - 1, min(n, W), dtype=torch.float64) - (W - 1) / 2
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return gx.reshape(-1), gy.reshape(-1)


@dataclass(frozen=True)
class LayerPlan:
    """The depth layers of one scene: where they are, which the scene occupies, and why.

    Attributes
    ----------
    focus_disparity : float
        u_f = 1/focus_distance (1/mm).
    step : float or None
        Δ (1/mm); ``None`` for a one-layer scene.
    indices : tuple of int
        Occupied layer indices k, farthest first (ascending disparity).
    disparities : tuple of float
        u_k of the occupied layers (1/mm), in the same order.
    k_range : (int, int)
        The grid's end layers (clamping range of τ).
    reason : str
        Why this many layers.
    rms_px : tuple of float
        Largest RMS radius (px) over the probes of each occupied layer.
    """

    focus_disparity: float
    step: float | None
    indices: tuple[int, ...]
    disparities: tuple[float, ...]
    k_range: tuple[int, int]
    reason: str
    rms_px: tuple[float, ...] = field(default=())

    @property
    def n_layers(self) -> int:
        return len(self.indices)

    def depths(self) -> tuple[float, ...]:
        """Object distances (mm) of the occupied layers (``inf`` at zero disparity)."""
        return tuple(math.inf if u == 0 else 1.0 / u for u in self.disparities)


def layer_step(rms_of: RmsFunction, u_lo: float, u_hi: float, tolerance: float) -> tuple[float, float]:
    """The disparity step Δ = STEP_SAFETY · tolerance / max|∂ρ/∂u| over ``[u_lo, u_hi]``.

    The slope is bounded by finite differences on ``_N_SLOPE_SAMPLES`` points (ρ is smooth
    except for the kink |t| at the focal plane, where the differences still bound it).
    Returns ``(step, slope)``; ``step = inf`` when ρ does not change.
    """
    u = torch.linspace(u_lo, u_hi, _N_SLOPE_SAMPLES, dtype=torch.float64)
    rho = rms_of(u)  # [n, P]
    du = float(u[1] - u[0]) if u_hi > u_lo else 1.0
    slope = float((rho[1:] - rho[:-1]).abs().amax()) / du if u_hi > u_lo else 0.0
    if slope == 0.0:
        return math.inf, 0.0
    return STEP_SAFETY * tolerance / slope, slope


def _slope_range(u_scene_max: float, u_f: float, u_limit: float) -> tuple[float, float]:
    """Disparity range the step is derived on: [0, cap], cap a power-of-two multiple of 1 m⁻¹.

    Rounding the cap up to a power of two keeps Δ (and so the cached layer fields) the same for
    scenes of similar depth.
    """
    top = max(u_scene_max, u_f, 1e-6)
    ref = 1e-3
    cap = ref * 2.0 ** math.ceil(math.log2(top / ref))
    return 0.0, min(cap, u_limit * (1 - 1e-9))


def plan_layers(
    u_min: float,
    u_max: float,
    u_f: float,
    rms_of: RmsFunction,
    tolerance: float,
    *,
    u_limit: float,
    occupied: Callable[[LayerPlan], tuple[int, ...]] | None = None,
    max_layers: int = 64,
) -> LayerPlan:
    """The layers for a scene whose disparities span ``[u_min, u_max]`` (module docstring).

    Parameters
    ----------
    u_min, u_max : float
        Smallest and largest disparity in the scene (1/mm; 0 at infinity).
    u_f : float
        Focal-plane disparity.
    rms_of : callable
        Disparities ``[n]`` -> RMS radius ``[n, P]`` (px) at the probe points.
    tolerance : float
        Largest RMS-radius difference between adjacent layers (px).
    u_limit : float
        1/d_min: disparities at or beyond it form no real image.
    occupied : callable, optional
        ``plan -> indices`` of the layers the scene's pixels have a share in (given the grid);
        default every grid layer between the scene's ends.
    max_layers : int
        Upper bound on the grid size; a scene needing more gets a coarser step (stated).
    """
    if u_min == u_max:
        rho = float(rms_of(torch.tensor([u_min], dtype=torch.float64)).amax())
        return LayerPlan(u_f, None, (0,), (u_min,), (0, 0), "flat scene (one depth): one layer at that depth", (rho,))
    span_u = torch.linspace(u_min, u_max, _N_SPAN_SAMPLES, dtype=torch.float64)
    rho_span = rms_of(span_u)
    span = float((rho_span.amax(0) - rho_span.amin(0)).amax())
    if span < tolerance:
        if u_min <= u_f <= u_max or _within(rms_of, u_f, rho_span, tolerance):
            u_one, where = u_f, "the focal plane (the scene lies within the depth of field)"
        else:
            u_one, where = 0.5 * (u_min + u_max), "the middle of its disparity range"
        rho = float(rms_of(torch.tensor([u_one], dtype=torch.float64)).amax())
        return LayerPlan(
            u_f, None, (0,), (u_one,), (0, 0),
            f"the PSF's RMS radius varies by {span:.3g} px < tolerance {tolerance:g} px over the scene: one layer at "
            f"{where}", (rho,),
        )
    lo, hi = _slope_range(u_max, u_f, u_limit)  # u_limit may be inf
    step, slope = layer_step(rms_of, lo, hi, tolerance)
    note = ""
    k_lo = math.ceil((0.0 - u_f) / step - 1e-9)
    k_hi = math.floor((u_limit - u_f) / step - 1e-9) if math.isfinite(u_limit) else _NO_LIMIT
    need_lo = max(k_lo, math.floor((u_min - u_f) / step + 1e-9))
    need_hi = min(k_hi, math.ceil((u_max - u_f) / step - 1e-9))
    if need_hi - need_lo + 1 > max_layers:
        step_new = (u_max - u_min) / (max_layers - 1)
        note = (f"; capped at max_layers={max_layers}: step {step_new:.4g} instead of {step:.4g} 1/mm, so adjacent "
                f"layers differ by up to {tolerance * step_new / step:.3g} px")
        step = step_new
        k_lo = math.ceil((0.0 - u_f) / step - 1e-9)
        k_hi = math.floor((u_limit - u_f) / step - 1e-9) if math.isfinite(u_limit) else _NO_LIMIT
        need_lo = max(k_lo, math.floor((u_min - u_f) / step + 1e-9))
        need_hi = min(k_hi, math.ceil((u_max - u_f) / step - 1e-9))
    grid = LayerPlan(u_f, step, tuple(range(need_lo, need_hi + 1)),
                     tuple(u_f + k * step for k in range(need_lo, need_hi + 1)), (need_lo, need_hi), "")
    idx = occupied(grid) if occupied is not None else grid.indices
    disp = tuple(u_f + k * step for k in idx)
    rho_layers = rms_of(torch.tensor(disp, dtype=torch.float64)).amax(1)
    reason = (
        f"disparity step {step:.4g} 1/mm (max dρ/du {slope:.4g} px·mm over u in [{lo:.3g}, {hi:.3g}] 1/mm; adjacent "
        f"layers' RMS radii differ < {tolerance:g} px), anchored at the focal plane; the scene spans layers "
        f"{need_lo}..{need_hi} and occupies {len(idx)} of them{note}"
    )
    return LayerPlan(u_f, step, tuple(idx), disp, (need_lo, need_hi), reason, tuple(float(r) for r in rho_layers))


def _within(rms_of: RmsFunction, u_f: float, rho_span: Tensor, tolerance: float) -> bool:
    """Is the focal plane's PSF within ``tolerance`` (RMS radius) of every sampled scene PSF?"""
    rho_f = rms_of(torch.tensor([u_f], dtype=torch.float64))  # [1, P]
    return bool(((rho_span - rho_f).abs().amax()) < tolerance)


def layer_position(u: Tensor, plan: LayerPlan) -> Tensor:
    """τ = (u − u_f)/Δ clamped to the plan's grid ends (float64; zeros for a one-layer plan).

    Positions within 1e-9 of an integer are snapped to it (a depth given on a layer is that layer).
    """
    if plan.step is None:
        return torch.zeros_like(u, dtype=torch.float64)
    tau = (u.to(torch.float64) - plan.focus_disparity) / plan.step
    # a depth given on a layer (up to the rounding of 1/(1/u)) is that layer, not a sliver of two
    near = torch.round(tau)
    tau = torch.where((tau - near).abs() < _SNAP, near, tau)
    return tau.clamp(plan.k_range[0], plan.k_range[1])


def occupied_layers(tau: Tensor) -> tuple[int, ...]:
    """Layer indices with a non-zero share somewhere: ⌊τ⌋ everywhere, ⌊τ⌋ + 1 where τ is fractional."""
    f = torch.floor(tau)
    frac = tau - f
    lower = torch.unique(f)
    upper = torch.unique(f[frac > 0] + 1)
    return tuple(sorted({int(v) for v in lower.tolist()} | {int(v) for v in upper.tolist()}))


def layer_opacity(tau: Tensor, k: int) -> Tensor:
    """α_k alone: ``min(1, max(0, 1 + d))``, and 0 where d >= 1, with d = τ − k (see :func:`layer_coverage`)."""
    d = tau - k
    return (1.0 + d).clamp_(0.0, 1.0).masked_fill_(d >= 1, 0.0)


def layer_share(tau: Tensor, k: int) -> Tensor:
    """β_k alone: ``max(0, 1 − |τ − k|)``."""
    return (1.0 - (tau - k).abs_()).clamp_min_(0.0)


def layer_hidden(tau: Tensor, k: int) -> Tensor:
    """1 where τ ≥ k + 1 (nearer layers cover the pixel completely), else 0."""
    return torch.zeros_like(tau).masked_fill_(tau >= k + 1, 1.0)


def layer_coverage(tau: Tensor, k: int, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Opacity α_k, share β_k and hidden mask of layer ``k`` at layer positions ``tau``.

    α_k = 1 where ⌊τ⌋ = k, τ − ⌊τ⌋ where ⌊τ⌋ = k − 1, else 0 (module docstring);
    β_k = max(0, 1 − |τ − k|); hidden = 1 where τ ≥ k + 1 (nearer layers cover the pixel
    completely, so layer k's content there is unknown). All in ``dtype``.
    """
    d = tau - k  # in [-1, 0): the nearer layer of the pair (α = τ − ⌊τ⌋ = 1 + d); [0, 1): the farther (α = 1)
    alpha = torch.where(d >= 0, (d < 1).to(tau.dtype), (1.0 + d).clamp_min(0.0))
    share = (1.0 - d.abs()).clamp_min(0.0)
    hidden = (d >= 1).to(tau.dtype)
    return alpha.to(dtype), share.to(dtype), hidden.to(dtype)
