"""The elliptical Gaussian PSF (Eq. 21), integrated over the pixels."""
from __future__ import annotations

import torch
from torch import Tensor

from .._checks import _show, broadcast_shapes, resolve_kernel_size
from ._pixel import check_mean_cov, check_size, clamp_psd, cov_parts, render_bucketed, sym_eig

__all__ = ["gaussian_kernel"]


def gaussian_kernel(mean: Tensor, cov: Tensor, kernel_size: int | None = None, *, supersample: int | None = None,
                    size: int | None = None) -> Tensor:
    """Pixel-integrated Gaussian kernels (Eq. 21, centred on ``mean``).

    Parameters
    ----------
    mean : Tensor ``[..., 2]``
        (x, y) offset of the Gaussian's centre from the kernel's centre pixel, in pixels.
    cov : Tensor ``[..., 2, 2]``
        Covariance in px², symmetric positive semi-definite (a singular one is a delta or a
        line; the sub-pixel box keeps it finite).
    kernel_size : int
        Kernel side K (``size=`` is its deprecated name).
    supersample : int, optional
        Sub-pixel factor s; default per kernel from its narrowest σ (1 when σ ≥ 1 px, up to 8).

    Returns
    -------
    Tensor ``[..., K, K]``
        dtype of ``mean``/``cov`` (promoted), non-negative, each kernel summing to 1.

    Raises
    ------
    TypeError
        Non-floating inputs.
    ValueError
        Wrong shapes, non-finite values, or a covariance with a negative eigenvalue.
    """
    size = check_size(resolve_kernel_size(kernel_size, size), "kernel_size")
    mean, cov = check_mean_cov(mean, cov)
    batch = broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    dtype = torch.promote_types(mean.dtype, cov.dtype)
    m = mean.to(dtype).expand(batch + (2,)).reshape(-1, 2)
    a, b, c = (t.to(dtype).expand(batch).reshape(-1) for t in cov_parts(cov))
    lo, _ = sym_eig(a.detach().double(), b.detach().double(), c.detach().double())
    tr = (a + c).detach().double().abs()
    if bool((lo < -1e-6 * tr - 1e-12).any()):
        raise ValueError(f"cov must be positive semi-definite, got smallest eigenvalue {_show(lo.min())}")
    a, b, c = clamp_psd(a, b, c)
    lo = lo.clamp_min(0.0).to(dtype)
    k = render_bucketed(m, a, b, c, None, size, supersample, lo)
    return k.reshape(batch + (size, size))


def _psd_gaussian_kernel(mean: Tensor, cov: Tensor, size: int, supersample: int | None) -> Tensor:
    """:func:`gaussian_kernel` of a mean and a covariance already checked and PSD (what ``psf_kernel``
    builds: clamped, plus the floors): the render alone, without the validation and the eigenvalue
    clamp done once upstream (issue 23: a single kernel's setup). ``mean`` ``[..., 2]``, ``cov`` ``[..., 2, 2]``
    of one dtype and batch."""
    batch = mean.shape[:-1]
    m = mean.reshape(-1, 2)
    a, b, c = (t.reshape(-1) for t in cov_parts(cov.expand(batch + (2, 2))))
    lo, _ = sym_eig(a.detach().double(), b.detach().double(), c.detach().double())  # as gaussian_kernel
    return render_bucketed(m, a, b, c, None, size, supersample, lo.clamp_min(0.0).to(m.dtype)).reshape(
        batch + (size, size))
