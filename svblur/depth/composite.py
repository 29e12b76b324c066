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

    x̂ = Σ_l c_lᵀ( A_lᵀ( T_l ⊙ y ) ),    T_l = Π_{l' nearer} (1 − A_l'(α_l')),
    c_lᵀ(v) = α_l ⊙ v + β_l ⊙ G_σᵀ(e_l ⊙ v / G_σ(β_l)),

exact to rounding (G_σᵀ by reverse-mode differentiation of the linear map G_σ). The fill is
computed only on the window where e_l can be non-zero (near the layer's occlusion edges),
with the same values as over the whole image (:class:`_Fill`).

Streaming: the forward keeps one accumulator and processes one layer at a time (its content
blurred with the image's C channels, its coverage in a 1-channel call); the farthest layer's
coverage is never blurred (nothing lies behind it). The adjoint runs near to far, carrying
T_l. Memory is the image, the accumulator and one layer's few buffers, whatever the number of
layers.

With all A_l the identity and hidden="none" the model returns x exactly: at a pixel split
between a nearer layer (α = τ − k) and a farther one (α = 1),
``y = (τ − k) x + (1 − (τ − k)) x = x``.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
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
    "pyramid_factor",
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


Box = tuple[int, int, int, int]  # (r0, r1, c0, c1), half-open
WindowFn = Callable[[slice, slice], Tensor]


class CompositeLayer:
    """One depth layer as the compositor sees it.

    Parameters
    ----------
    blur : LayerBlur or None
        A_l; ``None`` is the identity (a sub-pixel PSF: no work).
    alpha : Tensor ``(B or 1, 1, H, W)``
        Opacity α_l.
    share, hidden : Tensor or callable
        Visible share β_l and the mask of pixels nearer layers cover completely (same shape as
        ``alpha``), or callables ``(rows, cols) -> window`` computing them on a window: they
        are only needed by the hidden-content fill, which only looks near occlusion edges.
    boxes : callable, optional
        ``() -> (hidden box, share box)``: bounding boxes (r0, r1, c0, c1) of the hidden pixels
        (exact) and of the share's support (may be larger), ``None`` when empty. Required with
        callable ``share``/``hidden``; computed from the tensors otherwise.
    """

    def __init__(self, blur: LayerBlur | None, alpha: Tensor, share: Tensor | WindowFn, hidden: Tensor | WindowFn,
                 boxes: Callable[[], tuple[Box | None, Box | None]] | None = None) -> None:
        if boxes is None and not (isinstance(share, Tensor) and isinstance(hidden, Tensor)):
            raise TypeError("CompositeLayer needs boxes= when share or hidden is a callable")
        self.blur = blur
        self.alpha = alpha
        self._share = share
        self._hidden = hidden
        self._boxes = boxes

    def share_window(self, rows: slice, cols: slice) -> Tensor:
        s = self._share
        return s[..., rows, cols] if isinstance(s, Tensor) else s(rows, cols)

    def hidden_window(self, rows: slice, cols: slice) -> Tensor:
        h = self._hidden
        return h[..., rows, cols] if isinstance(h, Tensor) else h(rows, cols)

    def boxes(self) -> tuple[Box | None, Box | None]:
        if self._boxes is not None:
            return self._boxes()
        assert isinstance(self._hidden, Tensor) and isinstance(self._share, Tensor)
        return _bbox(self._hidden), _bbox(self._share)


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


def pyramid_factor(sigma: float, image_size: tuple[int, int]) -> int:
    """f = 2^⌈log2 σ⌉ for σ > 1 (so σ/f lies in (0.5, 1]), at most half the smaller image side."""
    H, W = image_size
    f = 2 ** math.ceil(math.log2(sigma)) if sigma > 1.0 else 1
    return max(1, min(f, 2 ** math.floor(math.log2(max(1, min(H, W) // 2)))))


def smooth(v: Tensor, sigma: float, factor: int | None = None) -> Tensor:
    """G_σ(v): a Gaussian-like low-pass of ``v`` (BCHW), linear in ``v``, edges replicated.

    For σ > 1 px the image is first averaged over f × f blocks (f = :func:`pyramid_factor`,
    or ``factor``), blurred with the Gaussian of width σ/f (at most 7 taps per axis), and
    upsampled bilinearly: a pyramid approximation of G_σ whose cost falls with σ. σ < 0.5
    returns ``v``.
    """
    if sigma < 0.5:
        return v
    B, C, H, W = v.shape
    f = pyramid_factor(sigma, (H, W)) if factor is None else factor
    work = v
    if f > 1:
        ph, pw = (-H) % f, (-W) % f
        if ph or pw:
            work = F_nn.pad(work, (0, pw, 0, ph), mode="replicate")
        hb, wb = work.shape[-2] // f, work.shape[-1] // f
        work = work.reshape(B, C, hb, f, wb, f).mean(dim=(3, 5))
    taps = _gaussian_taps(sigma / f)
    work = _blur_axis(_blur_axis(work, taps, 3), taps, 2)
    if f > 1:
        work = F_nn.interpolate(work, scale_factor=f, mode="bilinear", align_corners=False)[..., :H, :W]
    return work


def smooth_adjoint(w: Tensor, sigma: float, factor: int | None = None) -> Tensor:
    """G_σᵀ(w): the exact transpose of :func:`smooth` (reverse-mode derivative of the linear map)."""
    if sigma < 0.5:
        return w
    with torch.enable_grad():
        z = torch.zeros_like(w, requires_grad=True)
        (g,) = torch.autograd.grad(smooth(z, sigma, factor), z, grad_outputs=w)
    return g


def fill_sigma(radii: Sequence[int], i: int) -> float:
    """σ of layer ``i``'s hidden-content fill: half the largest kernel radius of the layer itself
    and the nearer layers (0 for the nearest layer: nothing hides it)."""
    if i + 1 >= len(radii):
        return 0.0
    return 0.5 * max(radii[i:])


def _needs_fill(layer: CompositeLayer, sigma: float, hidden_mode: str) -> bool:
    return hidden_mode == "inpaint" and sigma >= 0.5


def _bbox(mask: Tensor) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the non-zero pixels of a ``(..., H, W)`` mask (over all leading dims)."""
    on = (mask > 0).reshape(-1, *mask.shape[-2:]).any(0)
    rows, cols = on.any(1).nonzero(), on.any(0).nonzero()
    if rows.numel() == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


class _Fill:
    """The hidden-content term of one layer, computed only where it can be non-zero.

    ``w = e / max(G_σ(β), eps)`` with ``e = hidden ⊙ min(1, G_σ(β)/0.02)``. G_σ reaches
    ``reach`` pixels, so e can be non-zero only on ``inner``: the hidden pixels' bounding box
    cut down to the share's bounding box grown by the reach. Both smoothings (G_σ(β) and
    G_σ(β ⊙ x)) are computed on ``outer``: ``inner`` grown by the reach, its start aligned to
    the pyramid blocks, so their values inside ``inner`` are those of the whole-image
    computation (the pyramid blocks coincide and the replicated crop edges lie beyond the
    reach): the result equals the formula over the whole image, at the cost of the window.
    """

    def __init__(self, layer: CompositeLayer, sigma: float) -> None:
        H, W = layer.alpha.shape[-2:]
        self.sigma = sigma
        f = self.factor = pyramid_factor(sigma, (H, W))
        reach = f * (len(_gaussian_taps(sigma / f)) // 2 + 2)
        self.empty = True
        box_h, box_s = layer.boxes()
        if box_h is None or box_s is None:
            return
        r0, r1 = max(box_h[0], box_s[0] - reach), min(box_h[1], box_s[1] + reach)
        c0, c1 = max(box_h[2], box_s[2] - reach), min(box_h[3], box_s[3] + reach)
        if r0 >= r1 or c0 >= c1:
            return
        # stage 1 (one channel): G_σ(β) and e on the candidate window
        R0, C0 = max(0, (r0 - reach) // f * f), max(0, (c0 - reach) // f * f)
        R1, C1 = min(H, r1 + reach), min(W, c1 + reach)
        g_share = smooth(layer.share_window(slice(R0, R1), slice(C0, C1)), sigma, f)[..., r0 - R0 : r1 - R0,
                                                                                      c0 - C0 : c1 - C0]
        ext = layer.hidden_window(slice(r0, r1), slice(c0, c1)) * (g_share / _FILL_EDGE).clamp(0.0, 1.0)
        box_e = _bbox(ext)
        if box_e is None:
            return
        # stage 2: the window where e > 0 exactly, for the C-channel numerator
        e0, e1, f0, f1 = box_e
        weight = (ext / g_share.clamp_min(_FILL_EPS))[..., e0:e1, f0:f1]
        r0, r1, c0, c1 = r0 + e0, r0 + e1, c0 + f0, c0 + f1
        R0, C0 = max(0, (r0 - reach) // f * f), max(0, (c0 - reach) // f * f)
        R1, C1 = min(H, r1 + reach), min(W, c1 + reach)
        self.empty = False
        self.weight = weight
        self.inner = (slice(r0, r1), slice(c0, c1))
        self.outer = (slice(R0, R1), slice(C0, C1))
        self.inner_in_outer = (slice(r0 - R0, r1 - R0), slice(c0 - C0, c1 - C0))
        self.share_outer = layer.share_window(slice(R0, R1), slice(C0, C1))

    def add_forward(self, c: Tensor, x: Tensor) -> Tensor:
        """c + e ⊙ G_σ(β ⊙ x)/G_σ(β) (on the window)."""
        (R, Cc), (ri, ci) = self.outer, self.inner_in_outer
        num = smooth(self.share_outer * x[..., R, Cc], self.sigma, self.factor)
        r, cc = self.inner
        c[..., r, cc] += self.weight * num[..., ri, ci]
        return c

    def add_adjoint(self, out: Tensor, v: Tensor) -> Tensor:
        """out + β ⊙ G_σᵀ(w ⊙ v) (the transpose of :meth:`add_forward`)."""
        (R, Cc), (ri, ci) = self.outer, self.inner_in_outer
        big = v.new_zeros(v.shape[:2] + (R.stop - R.start, Cc.stop - Cc.start))
        r, cc = self.inner
        big[..., ri, ci] = self.weight * v[..., r, cc]
        out[..., R, Cc] += self.share_outer * smooth_adjoint(big, self.sigma, self.factor)
        return out


def _layer_fill(layer: CompositeLayer, sigma: float, hidden_mode: str) -> _Fill | None:
    if not _needs_fill(layer, sigma, hidden_mode):
        return None
    fill = _Fill(layer, sigma)
    return None if fill.empty else fill


def _support(layer: CompositeLayer, fill: _Fill | None) -> Box | None:
    """A box holding the layer's content c_l (its share's support and the fill's window)."""
    box = layer.boxes()[1]
    if box is None or fill is None:
        return box
    r, c = fill.inner
    return min(box[0], r.start), max(box[1], r.stop), min(box[2], c.start), max(box[3], c.stop)


def _content(x: Tensor, layer: CompositeLayer, fill: _Fill | None) -> Tensor:
    """c_l = α_l ⊙ x + e_l ⊙ G_σ(β_l ⊙ x) / G_σ(β_l)."""
    c = layer.alpha * x
    if fill is None:
        return c
    c = c.expand(x.shape).clone() if c.shape != x.shape else c
    return fill.add_forward(c, x)


def _content_adjoint(v: Tensor, layer: CompositeLayer, fill: _Fill | None) -> Tensor:
    """c_lᵀ(v) = α_l ⊙ v + β_l ⊙ G_σᵀ(w_l ⊙ v)."""
    out = layer.alpha * v
    if fill is None:
        return out
    out = out.expand(v.shape).clone() if out.shape != v.shape else out
    return fill.add_adjoint(out, v)


def _blur(op: LayerBlur | None, v: Tensor, box: Box | None, adjoint: bool = False) -> Tensor:
    """A_l(v) (or A_lᵀ(v)), on a crop when the operator allows it.

    An operator with a ``local`` attribute ``(r, crop_op)`` (an invariant kernel reaching at
    most r px, zero boundary; ``crop_op`` the same blur for images of any size) is applied to
    ``box`` grown by r only. Forward: ``v`` vanishes outside
    ``box``, so A(v) vanishes beyond box ± r and inside it equals the crop's zero-boundary
    convolution exactly. Adjoint: Aᵀ(v) is returned on ``box`` only (zero elsewhere), where it
    needs v on box ± r: the compositor only reads it there (it multiplies by α_l and reads the
    fill window, both inside the content's box).
    """
    if op is None:
        return v
    local = getattr(op, "local", None)
    H, W = v.shape[-2:]
    if local is None or box is None:
        return op.adjoint(v) if adjoint else op(v)
    r, crop_op = local
    r0, r1, c0, c1 = box
    R0, R1, C0, C1 = max(0, r0 - r), min(H, r1 + r), max(0, c0 - r), min(W, c1 + r)
    if (R0, R1, C0, C1) == (0, H, 0, W):
        return op.adjoint(v) if adjoint else op(v)
    sub = v[..., R0:R1, C0:C1]
    out = v.new_zeros(v.shape[:-2] + (H, W))
    if adjoint:
        out[..., r0:r1, c0:c1] = crop_op.adjoint(sub)[..., r0 - R0 : r1 - R0, c0 - C0 : c1 - C0]
    else:
        out[..., R0:R1, C0:C1] = crop_op(sub)
    return out


def composite_forward(
    x: Tensor, n_layers: int, layer_at: LayerSource, radii: Sequence[int], hidden_mode: str = "inpaint"
) -> Tensor:
    """y = Σ_l A_l(c_l) Π_{nearer}(1 − A_l'(α_l')), layers streamed far (0) to near.

    ``x`` is BCHW in the compute dtype; ``layer_at(i)`` builds layer ``i`` on demand (so only
    one layer's maps exist at a time); ``radii[i]`` is its kernel radius (0 for the identity).
    Each layer's light goes through its operator with the image's C channels and, for all but
    the farthest layer, its coverage in a second, 1-channel call; operators that allow it
    (``local``) work on the layer's box only.
    """
    y: Tensor | None = None
    for i in range(n_layers):
        layer = layer_at(i)
        fill = _layer_fill(layer, fill_sigma(radii, i), hidden_mode)
        box = _support(layer, fill)
        c = _blur(layer.blur, _content(x, layer, fill), box)
        # y (1 − A(α)) + A(c); the coverage is blurred in its own 1-channel call: the light's call
        # then has the image's channel count, exactly as a single-layer blur of the image
        y = c if y is None else torch.addcmul(c, y, 1.0 - _blur(layer.blur, layer.alpha, box))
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
        fill = _layer_fill(layer, fill_sigma(radii, i), hidden_mode)
        box = _support(layer, fill)
        ty = y if trans is None else trans * y
        term = _content_adjoint(_blur(layer.blur, ty, box, adjoint=True), layer, fill)
        xh = term if xh is None else xh + term
        if i > 0:
            t_l = 1.0 - _blur(layer.blur, layer.alpha, box)
            trans = t_l if trans is None else trans * t_l
    if xh is None:
        raise ValueError("composite_adjoint needs at least one layer")
    return xh
