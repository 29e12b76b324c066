"""Matrix DFT from a pupil grid straight onto pixel sub-samples (the chirp-z idea, as two products).

For a pupil sampled at normalised coordinates ``u_i`` (a uniform grid on [−1, 1]) and output
points ``o_a`` (sensor offsets in pixels), the far field

    U(o_x, o_y) = Σ_{j,i} P[j, i] · exp(−2πi g (u_i o_x + u_j o_y))

is separable in x and y, so with ``A[a, i] = exp(−2πi g u_i o_a)`` it is ``U = A P Aᵀ``: two
matrix products of sizes ``m×n·n×n`` and ``m×n·n×m``, at any output spacing and offset, with no
zero padding and no interpolation (Soummer et al., "Fast computation of Lyot-style coronagraph
propagation", Opt. Express 15, 2007; the matrix Fourier transform). ``g`` is the dimensionless
frequency scale ``f·p``: pupil frequency per unit u (cycles/mm) times the pixel pitch (mm).

The result is periodic in o with period ``1/(|g| δu)`` pixels, ``δu`` the pupil step: the
periodic copies of a PSF lie that far apart (Poisson summation), which is what the sampling
plan of :mod:`svblur.psf.diffraction` sizes.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .._quadrature import gauss_legendre

__all__ = ["dft_matrix", "matrix_dft", "pixel_dft_matrix", "pupil_coordinates", "single_pixel_dft_matrix",
           "subpixel_offsets", "subpixel_weights2"]

#: What depends only on sizes (pixel indices, sub-pixel nodes and weights) by (what, sizes, dtype,
#: device): built once, read-only (issue 23: a single kernel rebuilt them every call).
_SIZED: dict[tuple, Tensor] = {}
_SIZED_MAX = 64


def _sized(key: tuple, make: Callable[[], Tensor]) -> Tensor:
    hit = _SIZED.get(key)
    if hit is None:
        while len(_SIZED) >= _SIZED_MAX:
            _SIZED.pop(next(iter(_SIZED)))
        hit = _SIZED[key] = make()
    return hit


def subpixel_weights2(supersample: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[s, s]`` products ``w_a w_b`` of the Gauss–Legendre sub-sample weights of :func:`subpixel_offsets`
    (summing to 1) in ``dtype``, built once per (s, dtype, device)."""
    def make() -> Tensor:
        wi = torch.as_tensor(gauss_legendre(supersample)[1] / 2.0, dtype=torch.float64, device=device)
        return (wi[:, None] * wi[None, :]).to(dtype)
    return _sized(("w2", supersample, dtype, torch.device(device)), make)


def pupil_coordinates(n: int, *, dtype: torch.dtype = torch.float64, device: torch.device | None = None) -> Tensor:
    """Cell centres ``u_i = −1 + (i + ½)·δu`` of an n-cell grid on [−1, 1], δu = 2/n."""
    return (torch.arange(n, dtype=dtype, device=device) + 0.5) * (2.0 / n) - 1.0


def subpixel_offsets(size: int, supersample: int, *, dtype: torch.dtype = torch.float64,
                     device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Gauss–Legendre sub-samples of every pixel: offsets (px from the kernel centre) and weights.

    Pixel ``j`` (offset ``j − size//2``) holds the s Gauss–Legendre nodes of [−½, ½] shifted to
    it, pixel-major (``size·s`` values); the weights (s values, summing to 1) give the pixel
    mean ``Σ_ab w_a w_b I(x_a, y_b)``, exact for polynomials of degree 2s − 1 in each axis, so a
    band-limited intensity converges exponentially in s (the midpoint rule only as 1/s²).
    """
    xi, wi = gauss_legendre(supersample)
    pix = torch.arange(size, dtype=dtype, device=device) - size // 2
    sub = torch.as_tensor(xi / 2.0, dtype=dtype, device=device)
    return (pix[:, None] + sub[None, :]).reshape(-1), torch.as_tensor(wi / 2.0, dtype=dtype, device=device)


def dft_matrix(u: Tensor, offsets: Tensor, g: Tensor, dtype: torch.dtype) -> Tensor:
    """``A[..., a, i] = exp(−2πi g u_i o_a)`` of shape ``g.shape + (m, n)`` in complex ``dtype``.

    ``g`` (float64, any shape) is the frequency scale per batch element; the phase is formed in
    float64 (it reaches hundreds of radians) and only then cast.
    """
    phase = (-2.0 * math.pi) * g[..., None, None] * offsets[:, None] * u[None, :]
    real = torch.float32 if dtype == torch.complex64 else torch.float64
    return torch.polar(torch.ones((), dtype=real, device=u.device).expand(phase.shape), phase.to(real))


def pixel_dft_matrix(u: Tensor, size: int, supersample: int, g: Tensor, dtype: torch.dtype) -> Tensor:
    """:func:`dft_matrix` at the offsets of :func:`subpixel_offsets` (``size·supersample`` rows), formed as
    the product of a per-pixel and a per-sub-sample factor: with o = j + ξ_b,
    ``exp(−2πi g u o) = exp(−2πi g u j) · exp(−2πi g u ξ_b)``, so (size + s)·n phases are taken
    instead of size·s·n (issue 23). Same values to the rounding of ``dtype``."""
    dev = torch.device(u.device)
    # the pixel offsets then the sub-sample offsets, one column: one phase table for both factors
    offsets = _sized(("pix+sub", size, supersample, dev), lambda: torch.cat((
        torch.arange(size, dtype=torch.float64, device=dev) - size // 2,
        torch.as_tensor(gauss_legendre(supersample)[0] / 2.0, dtype=torch.float64, device=dev)))[:, None])
    real = torch.float32 if dtype == torch.complex64 else torch.float64
    gu = (-2.0 * math.pi) * g[..., None] * u  # [..., n]
    ph = (gu[..., None, :] * offsets).to(real)  # [..., size + s, n]
    # e^{iφ} as cos + i sin (faster than torch.polar on CPU; the same values to the rounding of ``real``)
    factors = torch.complex(torch.cos(ph), torch.sin(ph))
    per_pix, per_sub = factors[..., :size, :], factors[..., size:, :]
    return (per_pix[..., :, None, :] * per_sub[..., None, :, :]).reshape(g.shape + (size * supersample, u.numel()))


#: One kernel's DFT matrices by (g's values, size, s, dtype, u's identity): they depend on the lens, pitch
#: and λ only through g, so repeated single kernels reuse them (issue 23): a Lens's kernels share one g; a
#: prescription's kernel has one per wavelength (its scale depends on the field point, so it is the same
#: call again that reuses them). Each entry holds its u, so that memory is not reused while the entry lives.
_SINGLE_DFT: dict[tuple, tuple[Tensor, Tensor]] = {}
_SINGLE_DFT_MAX = 8
#: The most frequency scales one cached entry holds (one kernel's wavelengths; a batch is not cached)
SINGLE_DFT_MAX_SCALES = 8


def single_pixel_dft_matrix(u: Tensor, size: int, supersample: int, g: Tensor, dtype: torch.dtype) -> Tensor:
    """:func:`pixel_dft_matrix` of one kernel's frequency scales (``g`` of at most
    ``SINGLE_DFT_MAX_SCALES`` elements), cached while no graph is recorded through ``g`` or ``u`` (the same
    tensor as the uncached call: read-only, do not edit it)."""
    if g.numel() > SINGLE_DFT_MAX_SCALES or g.requires_grad or u.requires_grad:
        return pixel_dft_matrix(u, size, supersample, g, dtype)
    key = (tuple(g.reshape(-1).tolist()), tuple(g.shape), size, supersample, dtype, u.device, u.data_ptr(),
           u.storage_offset(), u.numel(), u.stride(), u._version)
    hit = _SINGLE_DFT.get(key)
    if hit is not None:  # u edited in place has a new version, so a new key
        return hit[1]
    a = pixel_dft_matrix(u, size, supersample, g, dtype)
    while len(_SINGLE_DFT) >= _SINGLE_DFT_MAX:
        _SINGLE_DFT.pop(next(iter(_SINGLE_DFT)))
    _SINGLE_DFT[key] = (u, a)
    return a


def matrix_dft(pupil: Tensor, a: Tensor) -> Tensor:
    """``U = A P Aᵀ`` batched: pupil ``[..., n, n]`` (rows y, columns x), ``A`` ``[..., m, n]``.

    One batched product for the whole batch (broadcasting ``A`` over kernels that share it); one kernel
    takes two plain matrix products (the same products without the broadcast's expands and reshapes).
    """
    if pupil.numel() == pupil.shape[-1] * pupil.shape[-2] and a.numel() == a.shape[-1] * a.shape[-2]:
        a2 = a.reshape(a.shape[-2:])
        lead = torch.broadcast_shapes(pupil.shape[:-2], a.shape[:-2])
        return torch.mm(torch.mm(a2, pupil.reshape(pupil.shape[-2:])), a2.t()).reshape(lead + (a.shape[-2],) * 2)
    if pupil.shape[:-2] == a.shape[:-2]:  # one A per pupil (e.g. a kernel's wavelengths): two batched products
        a3 = a.reshape((-1,) + a.shape[-2:])
        u = torch.bmm(torch.bmm(a3, pupil.reshape((-1,) + pupil.shape[-2:])), a3.transpose(-1, -2))
        return u.reshape(a.shape[:-1] + (a.shape[-2],))
    return torch.matmul(torch.matmul(a, pupil), a.transpose(-1, -2))
