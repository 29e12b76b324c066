"""PSF kernel shapes on the pixel grid, and ``psf_kernel``, the one entry point to all of them."""
from __future__ import annotations

from .kernel import (
    DEFAULT_WAVELENGTH,
    MAX_SUPERSAMPLE,
    PHI_SN,
    PIXEL_INTEGRATION_FLOOR,
    PSFInfo,
    SkewNormalFit,
    fit_skew_normal,
    gaussian_kernel,
    psf_kernel,
    rasterize_spots,
    skew_normal_kernel,
)

__all__ = [
    "gaussian_kernel", "fit_skew_normal", "SkewNormalFit", "skew_normal_kernel", "rasterize_spots",
    "psf_kernel", "PSFInfo", "PHI_SN", "DEFAULT_WAVELENGTH", "MAX_SUPERSAMPLE", "PIXEL_INTEGRATION_FLOOR",
]
