"""The layered occlusion model, streamed back to front, and its exact adjoint.

For layers l ordered far to near, each with a spatially varying blur A_l and a coverage
(opacity) map α_l, the image of the scene x is (the "over" operator of Porter & Duff applied
to blurred layers, as in layered depth-of-field rendering)::

    y = Σ_l A_l(c_l) · Π_{l' nearer than l} (1 − A_l'(α_l')),        c_l = α_l ⊙ x + e_l ⊙ F_l(x)

* ``A_l(c_l)``: the layer's light, blurred with the layer's own PSF field;
* ``1 − A_l'(α_l')``: how much of what lies behind a nearer layer gets past its *blurred*
  coverage, so a defocused foreground spreads over the background at its edge and nothing
  leaks through an opaque foreground's interior;
* ``e_l ⊙ F_l(x)``: hidden content. A layer's scene behind nearer layers is unknown; without
  it, a blurred foreground edge would reveal black (a dark halo). The standard remedy, used
  here, is to inpaint the hidden part of each layer from its visible neighbourhood:
  ``F_l(x) = G_σ(β_l ⊙ x) / G_σ(β_l)`` (normalised convolution of the layer's visible share
  β_l with a Gaussian G_σ), over the hidden pixels near the layer's support with the weight
  ``e_l = hidden_l ⊙ min(1, G_σ(β_l)/0.02)``. Hidden content shows in two ways: through a
  nearer layer's blurred edge (up to that layer's kernel radius inside the occluder), and
  through the layer's own blur (a pixel just outside a *sharp* occluder sees, across the
  aperture, scene points that lie behind it, up to the layer's own kernel radius away). So
  σ = r/2 with r the largest kernel radius of the layer itself and of the nearer layers; a
  straight edge's G_σ(β) falls to 0.02 at 2σ = r inside the occluder, so the extension is
  complete wherever hidden content can show, and fades beyond. ``hidden="none"`` drops the
  term (e_l = 0): then a blurred layer darkens next to a sharp occluder and a blurred
  occluder's edge darkens over a sharp background.

For a fixed depth map every α_l, β_l, e_l and the products Π(1 − A(α)) are independent of x,
so the model is **linear in x**, and its transpose is

    xᵀ-side:  x̂ = Σ_l c_lᵀ( A_lᵀ( T_l ⊙ y ) ),    T_l = Π_{l' nearer} (1 − A_l'(α_l')),
    c_lᵀ(v) = α_l ⊙ v + β_l ⊙ G_σᵀ(e_l ⊙ v / G_σ(β_l)),

exact to rounding (G_σᵀ by reverse-mode differentiation of the linear map G_σ).

Streaming: the forward keeps one accumulator and processes one layer at a time (its content
and coverage blurred in one operator call with C + 1 channels); the farthest layer's coverage
is never blurred (nothing lies behind it). The adjoint runs near to far, carrying T_l. Memory
is the image, the accumulator and one layer's few buffers, whatever the number of layers.

With all A_l the identity and hidden="none" the model returns x exactly: at a pixel split
between a nearer layer (α = τ − k) and a farther one (α = 1),
``y = (τ − k) x + (1 − (τ − k)) x = x``.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F_nn
from torch import Tensor

__all__ = [
    "CompositeLayer",
    "LayerBlur",
    "composite_forward",
    "composite_adjoint",
    "smooth",
    "smooth_adjoint",
    "fill_sigma",
    "HIDDEN_MODES",
]

HIDDEN_MODES = ("inpaint", "none")
_FILL_EPS = 1e-3  # floor of G_σ(β) in the normalised convolution (F stays within the range of x)
_FILL_EDGE = 0.02  # G_σ(β) at which the extension weight reaches 1 (a straight edge's value at 2σ)


class LayerBlur(Protocol):
    """A layer's blur: a linear operator with its transpose (e.g. a SpatiallyVaryingBlur)."""

    def __call__(self, x: Tensor) -> Tensor: ...

    def adjoint(self, y: Tensor) -> Tensor: ...


@dataclass
class CompositeLayer:
    """One depth layer as the compositor sees it.

    Attributes
    ----------
    blur : LayerBlur or None
        A_l; ``None`` is the identity (a sub-pixel PSF: no work).
    alpha, share, hidden : Tensor ``(B or 1, 1, H, W)``
        Opacity α_l, visible share β_l, and the mask of pixels nearer layers cover completely.
    """

    blur: LayerBlur | None
    alpha: Tensor
    share: Tensor
    hidden: Tensor


LayerSource = Callable[[int], CompositeLayer]


def _gaussian_taps(sigma: float) -> list[float]:
    r = max(1, math.ceil(3.0 * sigma))
    g = [math.exp(-0.5 * (t / sigma) ** 2) for t in range(-r, r + 1)]
    total = sum(g)
    return [v / total for v in g]


def _blur_axis(v: Tensor, taps: list[float], dim: int) -> Tensor:
    """Correlate ``v`` with ``taps`` along ``dim`` (replicated edges) by shifted multiply-adds.

    A handful of taps on a reduced image: shifted adds are faster than a convolution call, and
    their reverse-mode derivative (slices and pads) is cheap, which the adjoint relies on.
    """
    r = (len(taps) - 1) // 2
    n = v.shape[dim]
    pad = (r, r, 0, 0) if dim == 3 else (0, 0, r, r)
    vp = F_nn.pad(v, pad, mode="replicate")
    out = vp.narrow(dim, 0, n) * taps[0]
    for j in range(1, len(taps)):
        out = out + vp.narrow(dim, j, n) * taps[j]
    return out


def smooth(v: Tensor, sigma: float) -> Tensor:
    """G_σ(v): a Gaussian-like low-pass of ``v`` (BCHW), linear in ``v``, edges replicated.

    For σ >= 2 px the image is first averaged over f × f blocks (f = 2^⌊log2 σ⌋, so that
    σ/f lies in [1, 2)), blurred with the Gaussian of width σ/f (at most 13 taps per axis), and
    upsampled bilinearly: a pyramid approximation of G_σ whose cost does not grow with σ.
    σ < 0.5 returns ``v``.
    """
    if sigma < 0.5:
        return v
    H, W = v.shape[-2:]
    f = 2 ** math.floor(math.log2(sigma)) if sigma >= 2.0 else 1
    f = max(1, min(f, 2 ** math.floor(math.log2(max(1, min(H, W) // 2)))))
    work = v
    if f > 1:
        ph, pw = (-H) % f, (-W) % f
        if ph or pw:
            work = F_nn.pad(work, (0, pw, 0, ph), mode="replicate")
        work = F_nn.avg_pool2d(work, f)
    taps = _gaussian_taps(sigma / f)
    work = _blur_axis(_blur_axis(work, taps, 3), taps, 2)
    if f > 1:
        work = F_nn.interpolate(work, scale_factor=f, mode="bilinear", align_corners=False)[..., :H, :W]
    return work


def smooth_adjoint(w: Tensor, sigma: float) -> Tensor:
    """G_σᵀ(w): the exact transpose of :func:`smooth` (reverse-mode derivative of the linear map)."""
    if sigma < 0.5:
        return w
    with torch.enable_grad():
        z = torch.zeros_like(w, requires_grad=True)
        (g,) = torch.autograd.grad(smooth(z, sigma), z, grad_outputs=w)
    return g


def fill_sigma(radii: Sequence[int], i: int) -> float:
    """σ of layer ``i``'s hidden-content fill: half the largest kernel radius of the layer itself
    and the nearer layers (0 for the nearest layer: nothing hides it)."""
    if i + 1 >= len(radii):
        return 0.0
    return 0.5 * max(radii[i:])


def _extension(layer: CompositeLayer, sigma: float, hidden_mode: str) -> tuple[Tensor, Tensor] | None:
    """(e_l, G_σ(β_l) floored) of the hidden-content term, or ``None`` when it is zero."""
    if hidden_mode == "none" or sigma < 0.5 or not bool((layer.hidden > 0).any()):
        return None
    g_share = smooth(layer.share, sigma)
    ext = layer.hidden * (g_share / _FILL_EDGE).clamp(0.0, 1.0)
    if not bool((ext > 0).any()):
        return None
    return ext, g_share.clamp_min(_FILL_EPS)


def _content(x: Tensor, layer: CompositeLayer, ext: tuple[Tensor, Tensor] | None, sigma: float) -> Tensor:
    c = layer.alpha * x
    if ext is not None:
        e, den = ext
        c = c + e * smooth(layer.share * x, sigma) / den
    return c


def _content_adjoint(v: Tensor, layer: CompositeLayer, ext: tuple[Tensor, Tensor] | None, sigma: float) -> Tensor:
    out = layer.alpha * v
    if ext is not None:
        e, den = ext
        out = out + layer.share * smooth_adjoint(e * v / den, sigma)
    return out


def _blur(op: LayerBlur | None, v: Tensor) -> Tensor:
    return v if op is None else op(v)


def composite_forward(
    x: Tensor, n_layers: int, layer_at: LayerSource, radii: Sequence[int], hidden_mode: str = "inpaint"
) -> Tensor:
    """y = Σ_l A_l(c_l) Π_{nearer}(1 − A_l'(α_l')), layers streamed far (0) to near.

    ``x`` is BCHW in the compute dtype; ``layer_at(i)`` builds layer ``i`` on demand (so only
    one layer's maps exist at a time); ``radii[i]`` is its kernel radius (0 for the identity).
    The nearer layers' content and coverage go through their operator in one call
    (``C + 1`` channels).
    """
    C = x.shape[1]
    y: Tensor | None = None
    for i in range(n_layers):
        layer = layer_at(i)
        sigma = fill_sigma(radii, i)
        c = _content(x, layer, _extension(layer, sigma, hidden_mode), sigma)
        if y is None:
            y = _blur(layer.blur, c)
            continue
        both = _blur(layer.blur, torch.cat([c, layer.alpha.expand(c.shape[0], 1, -1, -1)], dim=1))
        y = y * (1.0 - both[:, C:]) + both[:, :C]
    if y is None:
        raise ValueError("composite_forward needs at least one layer")
    return y


def composite_adjoint(
    y: Tensor, n_layers: int, layer_at: LayerSource, radii: Sequence[int], hidden_mode: str = "inpaint"
) -> Tensor:
    """The exact transpose of :func:`composite_forward` for the same layers (streamed near to far).

    ``x̂ = Σ_l c_lᵀ(A_lᵀ(T_l ⊙ y))`` with ``T_l = Π_{nearer}(1 − A_l'(α_l'))`` accumulated as
    the loop moves away from the camera.
    """
    xh: Tensor | None = None
    trans: Tensor | None = None
    for i in reversed(range(n_layers)):
        layer = layer_at(i)
        sigma = fill_sigma(radii, i)
        ty = y if trans is None else trans * y
        v = ty if layer.blur is None else layer.blur.adjoint(ty)
        term = _content_adjoint(v, layer, _extension(layer, sigma, hidden_mode), sigma)
        xh = term if xh is None else xh + term
        if i > 0:
            t_l = 1.0 - _blur(layer.blur, layer.alpha)
            trans = t_l if trans is None else trans * t_l
    if xh is None:
        raise ValueError("composite_adjoint needs at least one layer")
    return xh
