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
    "push_pull",
    "push_pull_adjoint",
    "push_pull_reach",
    "fill_radius",
    "fill_levels",
    "HIDDEN_MODES",
]

HIDDEN_MODES = ("inpaint", "none")
_PULL_THETA = 0.25  # known fraction from which a pyramid block's own mean is trusted fully
_PULL_EPS = 1e-3  # floor of the pulled confidence (the fill stays within the data's range, fades beyond reach)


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


def _down(v: Tensor) -> Tensor:
    """2 × 2 block means (even sizes)."""
    B, C, h, w = v.shape
    return v.reshape(B, C, h // 2, 2, w // 2, 2).mean(dim=(3, 5))


def push_pull(data: Tensor, known: Tensor, levels: int) -> Tensor:
    """Pull-push fill (Gortler et al., *The Lumigraph*, SIGGRAPH 1996, §3.5; Grossman & Dally 1998).

    ``data`` (BCHW, zero where unknown) holds premultiplied values, ``known`` (B or 1, 1, H, W,
    in [0, 1]) how much of each pixel is known. Push (``levels`` times, ↓ the 2 × 2 block mean):
    ``n_{j+1} = ↓n_j``, ``d_{j+1} = ↓d_j``, with n_0 = data, d_0 = known. Pull, coarse to fine,
    on confidence-weighted values (↑ bilinear, a_j = min(1, d_j/θ), θ = 1/4: a block is trusted
    as soon as a quarter of it is known):

        p_L = n_L / max(d_L, θ),   c_L = a_L,
        p_j = n_j / max(d_j, θ) + (1 − a_j) · ↑p_{j+1},   c_j = a_j + (1 − a_j) · ↑c_{j+1},
        P(data) = p_0 / max(c_0, ε)            (ε = 1e-3)

    Known pixels keep their value (a_0 = 1); an unknown one takes the finest level that has
    data near it, so the fill continues the local neighbourhood; a constant is filled with
    itself wherever some data lies within reach (c_0 ≥ ε), and fades to 0 beyond. For a fixed
    ``known`` the map is **linear in data** (its transpose: :func:`push_pull_adjoint`). A value
    depends on data at most :func:`push_pull_reach` px away.
    """
    h, w = data.shape[-2:]
    f = 2**levels
    ph, pw = (-h) % f, (-w) % f
    n = F_nn.pad(data, (0, pw, 0, ph)) if ph or pw else data
    d = F_nn.pad(known, (0, pw, 0, ph)) if ph or pw else known
    ns, ds = [n], [d]
    for _ in range(levels):
        ns.append(_down(ns[-1]))
        ds.append(_down(ds[-1]))
    p = ns[-1] / ds[-1].clamp_min(_PULL_THETA)
    c = (ds[-1] / _PULL_THETA).clamp(max=1.0)
    for j in range(levels - 1, -1, -1):
        a_j = (ds[j] / _PULL_THETA).clamp(max=1.0)
        up_p = F_nn.interpolate(p, scale_factor=2, mode="bilinear", align_corners=False)
        up_c = F_nn.interpolate(c, scale_factor=2, mode="bilinear", align_corners=False)
        p = ns[j] / ds[j].clamp_min(_PULL_THETA) + (1.0 - a_j) * up_p
        c = a_j + (1.0 - a_j) * up_c
    return (p / c.clamp_min(_PULL_EPS))[..., :h, :w]


def push_pull_adjoint(w: Tensor, known: Tensor, levels: int) -> Tensor:
    """The exact transpose of :func:`push_pull` in ``data`` (reverse-mode derivative of the linear map)."""
    with torch.enable_grad():
        z = torch.zeros_like(w, requires_grad=True)
        (g,) = torch.autograd.grad(push_pull(z, known, levels), z, grad_outputs=w)
    return g


def push_pull_reach(levels: int) -> int:
    """Pixels beyond which data cannot change a :func:`push_pull` value (3 · 2^levels ≥ Σ_j 2^j + 2^(L−1) + 2^L)."""
    return 3 * 2**levels


def fill_radius(radii: Sequence[int], i: int) -> int:
    """How far (px) layer ``i``'s hidden content can show: the largest kernel radius of the layer
    itself and of the nearer layers (0 for the nearest layer: nothing hides it)."""
    if i + 1 >= len(radii):
        return 0
    return int(max(radii[i:]))


def fill_levels(radius: int) -> int:
    """Pyramid levels of the fill: 2^L ≥ radius (the coarsest block spans the reach of hidden content)."""
    return max(1, math.ceil(math.log2(radius))) if radius > 1 else 1


def _bbox(mask: Tensor) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the non-zero pixels of a ``(..., H, W)`` mask (over all leading dims)."""
    on = (mask > 0).reshape(-1, *mask.shape[-2:]).any(0)
    rows, cols = on.any(1).nonzero(), on.any(0).nonzero()
    if rows.numel() == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


class _Fill:
    """The hidden-content term of one layer (premultiplied pull-push), only where it can be non-zero.

    Layer l's light ``α ⊙ x`` and its opacity ``α`` are extended together into the pixels
    nearer layers hide, by :func:`push_pull` with the visible pixels ``known = 1 − hidden`` as
    weights: ``c = α ⊙ x + hidden ⊙ P(α ⊙ x)`` and ``ᾱ = α + hidden ⊙ P(α)``. Premultiplied,
    so a plane split between two layers (soft coverage) is extended as a whole: behind an
    occluder its two layers' opacities again compose to the plane's, and their light to its
    colour (no double counting). P reaches ``push_pull_reach`` px, so the term can be non-zero
    only on ``inner``: the hidden pixels' box cut to the share's box grown by the reach. P is
    computed on ``outer`` (``inner`` grown by the reach, its start aligned to the pyramid
    blocks): inside ``inner`` its values are those of the whole-image computation exactly.
    """

    def __init__(self, layer: CompositeLayer, radius: int) -> None:
        H, W = layer.alpha.shape[-2:]
        self.levels = levels = fill_levels(radius)
        f = 2**levels
        reach = push_pull_reach(levels)
        self.empty = True
        box_h, box_s = layer.boxes()
        if box_h is None or box_s is None:
            return
        r0, r1 = max(box_h[0], box_s[0] - reach), min(box_h[1], box_s[1] + reach)
        c0, c1 = max(box_h[2], box_s[2] - reach), min(box_h[3], box_s[3] + reach)
        if r0 >= r1 or c0 >= c1:
            return
        R0, C0 = max(0, (r0 - reach) // f * f), max(0, (c0 - reach) // f * f)
        R1, C1 = min(H, r1 + reach), min(W, c1 + reach)
        rows, cols = slice(R0, R1), slice(C0, C1)
        hidden = layer.hidden_window(rows, cols)
        self.known = 1.0 - hidden
        self.alpha_outer = layer.alpha[..., rows, cols]
        ii = (slice(r0 - R0, r1 - R0), slice(c0 - C0, c1 - C0))
        ext = (hidden * push_pull(self.alpha_outer, self.known, levels))[..., ii[0], ii[1]]
        box_e = _bbox(ext)
        if box_e is None:
            return
        e0, e1, f0, f1 = box_e
        self.empty = False
        self.hidden_inner = hidden[..., ii[0], ii[1]][..., e0:e1, f0:f1]
        self.alpha_ext = ext[..., e0:e1, f0:f1]  # hidden ⊙ P(α) on inner
        r0, r1, c0, c1 = r0 + e0, r0 + e1, c0 + f0, c0 + f1
        self.inner = (slice(r0, r1), slice(c0, c1))
        self.outer = (rows, cols)
        self.inner_in_outer = (slice(r0 - R0, r1 - R0), slice(c0 - C0, c1 - C0))

    def coverage(self, alpha: Tensor) -> Tensor:
        """ᾱ = α + hidden ⊙ P(α): the opacity with its extension (a new tensor)."""
        out = alpha.clone()
        r, c = self.inner
        out[..., r, c] += self.alpha_ext
        return out

    def add_forward(self, c: Tensor, x: Tensor) -> Tensor:
        """c + hidden ⊙ P(α ⊙ x) (on the window)."""
        (R, Cc), (ri, ci) = self.outer, self.inner_in_outer
        num = push_pull(self.alpha_outer * x[..., R, Cc], self.known, self.levels)
        r, cc = self.inner
        c[..., r, cc] += self.hidden_inner * num[..., ri, ci]
        return c

    def add_adjoint(self, out: Tensor, v: Tensor) -> Tensor:
        """out + α ⊙ Pᵀ(hidden ⊙ v) (the transpose of :meth:`add_forward`)."""
        (R, Cc), (ri, ci) = self.outer, self.inner_in_outer
        big = v.new_zeros(v.shape[:2] + (R.stop - R.start, Cc.stop - Cc.start))
        r, cc = self.inner
        big[..., ri, ci] = self.hidden_inner * v[..., r, cc]
        out[..., R, Cc] += self.alpha_outer * push_pull_adjoint(big, self.known, self.levels)
        return out


def _layer_fill(layer: CompositeLayer, radius: int, hidden_mode: str) -> _Fill | None:
    if hidden_mode != "inpaint" or radius < 1:
        return None
    fill = _Fill(layer, radius)
    return None if fill.empty else fill


def _support(layer: CompositeLayer, fill: _Fill | None) -> Box | None:
    """A box holding the layer's content c_l (its share's support and the fill's window)."""
    box = layer.boxes()[1]
    if box is None or fill is None:
        return box
    r, c = fill.inner
    return min(box[0], r.start), max(box[1], r.stop), min(box[2], c.start), max(box[3], c.stop)


def _content(x: Tensor, layer: CompositeLayer, fill: _Fill | None) -> Tensor:
    """c_l = α_l ⊙ x + h_l ⊙ P_l(α_l ⊙ x)."""
    c = layer.alpha * x
    if fill is None:
        return c
    c = c.expand(x.shape).clone() if c.shape != x.shape else c
    return fill.add_forward(c, x)


def _content_adjoint(v: Tensor, layer: CompositeLayer, fill: _Fill | None) -> Tensor:
    """c_lᵀ(v) = α_l ⊙ v + α_l ⊙ P_lᵀ(h_l ⊙ v)."""
    out = layer.alpha * v
    if fill is None:
        return out
    out = out.expand(v.shape).clone() if out.shape != v.shape else out
    return fill.add_adjoint(out, v)


def _coverage(layer: CompositeLayer, fill: _Fill | None) -> Tensor:
    """ᾱ_l = α_l + h_l ⊙ P_l(α_l): the opacity, extended with the layer's hidden content."""
    return layer.alpha if fill is None else fill.coverage(layer.alpha)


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
        boxed = getattr(op, "box_apply", None)  # a field-varying blur over the nodes that reach the box
        out = None if boxed is None or box is None else boxed(v, box, adjoint)
        if out is not None:
            return out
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
        fill = _layer_fill(layer, fill_radius(radii, i), hidden_mode)
        box = _support(layer, fill)
        content = _content(x, layer, fill)
        if y is None:  # the farthest layer: nothing lies behind it, its coverage is not needed
            y = _blur(layer.blur, content, box)
            continue
        # y (1 − A(ᾱ)) + A(c): the light (C channels) and the coverage (1 channel) blurred in one
        # call, as C + 1 stacked channels (one plan, one pass over the kernel spectra)
        cov = _coverage(layer, fill).expand(x.shape[0], 1, *x.shape[-2:])
        both = _blur(layer.blur, torch.cat([content.expand(x.shape), cov], 1), box)
        C = x.shape[1]
        y = torch.addcmul(both[:, :C], y, 1.0 - both[:, C:])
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
        fill = _layer_fill(layer, fill_radius(radii, i), hidden_mode)
        box = _support(layer, fill)
        ty = y if trans is None else trans * y
        term = _content_adjoint(_blur(layer.blur, ty, box, adjoint=True), layer, fill)
        xh = term if xh is None else xh + term
        if i > 0:
            t_l = 1.0 - _blur(layer.blur, _coverage(layer, fill), box)
            trans = t_l if trans is None else trans * t_l
    if xh is None:
        raise ValueError("composite_adjoint needs at least one layer")
    return xh
