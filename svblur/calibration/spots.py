"""Point sources in a photograph: background and noise, detection, and unbiased windowed moments.

The input is a linear photograph of point sources (a star grid, pinholes, an LED array) on a
dark background. Each source's image is the lens PSF at that field point, integrated over the
pixels. This module finds the spots and measures, for each, the flux, the centroid and the
second and third central moments, with the covariance of those nine numbers propagated from
the pixel noise. All positions are in pixels (x = column, y = row, rows increasing downward).

Moments (Hu's raw moments, not his normalised invariants; ``docs/model.md`` §0)::

    S = Σ I_i,   x̄ = Σ I_i x_i / S,   μ_pq = Σ I_i (x_i − x̄)^p (y_i − ȳ)^q / S

over a square window around the spot, after subtracting the local background (the median of
a ring just outside the window). The window is iterated with the spot's own size: half-width
``max(n_sigma·σ_max, footprint + 2)``, where σ_max² is the largest eigenvalue of the measured
covariance and the footprint is the extent of the spot's above-threshold pixels. A window that
holds the whole spot, with the background removed, gives moments without truncation bias; the
pixel box (variance 1/12 px²) is *not* removed here, because the kernels the fit compares
against are pixel-integrated too (the fit adds each PSF model's own integration term).

Noise: the pixel variance is ``σ_bg² + max(I − b, 0)/gain`` (read plus shot noise; shot noise
only when ``gain`` is known). The covariance of the nine numbers is ``G diag(var) Gᵀ`` plus the
background term ``var_b (G·1)(G·1)ᵀ``, with G the gradient of each moment with respect to the
pixel values (first-order propagation)::

    ∂x̄/∂I_i   = (x_i − x̄)/S
    ∂μ_pq/∂I_i = [dx_i^p dy_i^q − μ_pq − p μ_{p−1,q} dx_i − q μ_{p,q−1} dy_i]/S
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as nnf
from skimage.measure import label
from torch import Tensor

__all__ = [
    "NoiseEstimate",
    "Spot",
    "RejectedSpot",
    "SpotDetections",
    "estimate_background",
    "detect_spots",
    "spot_moments",
    "MOMENT_NAMES",
]

#: Order of the nine measured numbers of a spot.
MOMENT_NAMES: tuple[str, ...] = ("mean_x", "mean_y", "mu20", "mu11", "mu02", "mu30", "mu21", "mu12", "mu03")
_MAD_TO_SIGMA = 1.4826
_MEDIAN_EFFICIENCY = math.pi / 2.0  # var(median) ≈ (π/2) σ²/n for Gaussian samples


@dataclass(frozen=True)
class NoiseEstimate:
    """Global background level and pixel noise of an image (robust estimates).

    Attributes
    ----------
    level : float
        Background level (sigma-clipped median).
    sigma : float
        Standard deviation of the background pixels (1.4826·MAD after clipping).
    gain : float or None
        Signal units per detected photon's variance unit: shot-noise variance = signal/gain.
        ``None`` when unknown (only the read/background term is used).
    """

    level: float
    sigma: float
    gain: float | None = None

    def variance(self, signal: Tensor) -> Tensor:
        """Pixel variance σ_bg² + max(signal, 0)/gain (signal above background)."""
        var = torch.full_like(signal, self.sigma**2)
        if self.gain is not None:
            var = var + signal.clamp_min(0.0) / self.gain
        return var


@dataclass(frozen=True)
class Spot:
    """One measured spot.

    Attributes
    ----------
    index : int
        Position in the list of accepted spots.
    row, col : float
        Centroid (pixels).
    window : (r0, r1, c0, c1)
        The measurement window, rows r0..r1−1 and columns c0..c1−1 (half-width ``half``
        around the centre pixel ``(center_row, center_col)``).
    center_row, center_col : int
    half : int
    background : float
        Local background subtracted (median of the ring outside the window).
    flux : float
        Σ of the background-subtracted window.
    snr : float
        flux / its standard deviation.
    moments : Tensor [9]
        ``MOMENT_NAMES`` in pixel units (absolute centroid; central moments px², px³).
    covariance : Tensor [9, 9]
        Their covariance from the pixel noise.
    peak : float
        Largest pixel value in the window (before background subtraction).
    """

    index: int
    row: float
    col: float
    window: tuple[int, int, int, int]
    center_row: int
    center_col: int
    half: int
    background: float
    flux: float
    snr: float
    moments: Tensor
    covariance: Tensor
    peak: float


@dataclass(frozen=True)
class RejectedSpot:
    """A detected component that was not used, and why."""

    row: float
    col: float
    reason: str


@dataclass
class SpotDetections:
    """Accepted and rejected spots of one image, with the noise estimate used."""

    spots: list[Spot]
    rejected: list[RejectedSpot]
    noise: NoiseEstimate
    saturation: float | None
    image_shape: tuple[int, int]
    n_components: int
    notes: list[str] = field(default_factory=list)

    def moments(self) -> Tensor:
        """``[N, 9]`` moments of the accepted spots."""
        if not self.spots:
            return torch.zeros(0, 9, dtype=torch.float64)
        return torch.stack([s.moments for s in self.spots])

    def covariances(self) -> Tensor:
        """``[N, 9, 9]`` covariances of the accepted spots."""
        if not self.spots:
            return torch.zeros(0, 9, 9, dtype=torch.float64)
        return torch.stack([s.covariance for s in self.spots])


# ----------------------------------------------------------------------------- background
def estimate_background(image: Tensor, *, n_clip: int = 5, clip: float = 3.0) -> tuple[float, float]:
    """Robust background level and noise: sigma-clipped median and 1.4826·MAD.

    Pixels more than ``clip`` σ above (or below) the running median are dropped, ``n_clip``
    times; on a dark-field photograph of point sources this removes the spots.

    Returns
    -------
    (level, sigma) : floats. ``sigma`` is 0 only for a noise-free image (then a tiny positive
    value relative to the image range is returned, so thresholds stay defined).
    """
    v = image.detach().reshape(-1).double()
    keep = v
    level, sigma = float(v.median()), 0.0
    for _ in range(n_clip):
        level = float(keep.median())
        sigma = _MAD_TO_SIGMA * float((keep - level).abs().median())
        if sigma <= 0:
            break
        nxt = keep[(keep - level).abs() <= clip * sigma]
        if nxt.numel() == keep.numel() or nxt.numel() < 16:
            break
        keep = nxt
    if sigma <= 0:  # noise-free synthetic data: the floor keeps thresholds meaningful
        span = float(v.max() - v.min())
        sigma = max(span * 1e-9, 1e-300)
    return level, sigma


def _smooth(img: Tensor, sigma: float) -> tuple[Tensor, float]:
    """Gaussian smoothing (reflect padding); returns the image and the noise-variance gain."""
    r = max(1, int(math.ceil(3 * sigma)))
    t = torch.arange(-r, r + 1, dtype=img.dtype)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()
    x = img[None, None]
    x = nnf.pad(x, (r, r, r, r), mode="reflect")
    x = nnf.conv2d(x, g.view(1, 1, 1, -1))
    x = nnf.conv2d(x, g.view(1, 1, -1, 1))
    return x[0, 0], float((g * g).sum()) ** 2  # variance gain of the separable 2-D filter: (Σg²)²


def _auto_saturation(img: Tensor, level: float, sigma: float) -> float | None:
    """The clipping level when two touching pixels share the image maximum (a flat top), else None."""
    top = float(img.max())
    if top <= level + 10 * sigma:
        return None
    at_top = (img >= top).double()[None, None]
    neighbours = nnf.conv2d(at_top, torch.ones(1, 1, 3, 3, dtype=torch.float64), padding=1)[0, 0] - at_top[0, 0]
    flat = bool(((neighbours > 0) & (at_top[0, 0] > 0)).any())  # two touching pixels at the maximum
    return top if flat else None


# ----------------------------------------------------------------------------- moments
def spot_moments(
    window: Tensor, variance: Tensor, background_variance: float, row0: int, col0: int
) -> tuple[Tensor, Tensor, float]:
    """Flux-normalised centroid and central moments of a background-subtracted window.

    Parameters
    ----------
    window : Tensor [h, w]
        Background-subtracted pixel values; pixel (i, j) sits at row ``row0 + i``, column
        ``col0 + j``.
    variance : Tensor [h, w]
        Pixel noise variance.
    background_variance : float
        Variance of the subtracted background level (common to all pixels).

    Returns
    -------
    (moments [9], covariance [9, 9], flux) in pixel units (``MOMENT_NAMES`` order).

    Raises
    ------
    ValueError
        The window's flux is not positive.
    """
    w = window.double()
    h, wd = w.shape
    ys = torch.arange(h, dtype=torch.float64)[:, None].expand(h, wd) + row0
    xs = torch.arange(wd, dtype=torch.float64)[None, :].expand(h, wd) + col0
    S = w.sum()
    if not bool(S > 0):
        raise ValueError(f"spot flux must be positive, got {float(S):.3g}")
    mx, my = (w * xs).sum() / S, (w * ys).sum() / S
    dx, dy = xs - mx, ys - my
    powers = ((2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))
    mus = {pq: (w * dx ** pq[0] * dy ** pq[1]).sum() / S for pq in powers}
    mus[(1, 0)] = mus[(0, 1)] = torch.zeros((), dtype=torch.float64)
    mus[(0, 0)] = torch.ones((), dtype=torch.float64)
    grads = [dx / S, dy / S]
    for p, q in powers:
        g = dx**p * dy**q - mus[(p, q)]
        if p >= 1:
            g = g - p * mus.get((p - 1, q), torch.zeros(())) * dx
        if q >= 1:
            g = g - q * mus.get((p, q - 1), torch.zeros(())) * dy
        grads.append(g / S)
    G = torch.stack([g.reshape(-1) for g in grads])  # [9, npix]
    cov = (G * variance.double().reshape(1, -1)) @ G.T
    g1 = G.sum(dim=1)
    cov = cov + background_variance * torch.outer(g1, g1)
    m = torch.stack([mx, my] + [mus[pq] for pq in powers])
    return m, cov, float(S)


# ----------------------------------------------------------------------------- detection
def _ring_background(
    img: Tensor, owner: np.ndarray, label_id: int, cr: int, cc: int, half: int, width: int
) -> tuple[float, int]:
    """Median of the ring between half+1 and half+width around (cr, cc), other spots excluded."""
    H, W = img.shape
    r0, r1 = max(cr - half - width, 0), min(cr + half + width + 1, H)
    c0, c1 = max(cc - half - width, 0), min(cc + half + width + 1, W)
    patch = img[r0:r1, c0:c1]
    rr = torch.arange(r0, r1)[:, None] - cr
    cc_ = torch.arange(c0, c1)[None, :] - cc
    cheb = torch.maximum(rr.abs(), cc_.abs())
    own = torch.from_numpy(owner[r0:r1, c0:c1])
    ring = (cheb > half) & ((own == 0) | (own == label_id))
    vals = patch[ring]
    if vals.numel() < 8:
        return float("nan"), 0
    return float(vals.median()), int(vals.numel())


def _measure_component(
    img: Tensor,
    owner: np.ndarray,
    label_id: int,
    comp_rows: np.ndarray,
    comp_cols: np.ndarray,
    noise: NoiseEstimate,
    n_sigma: float,
    ring: int,
    max_iter: int = 10,
) -> tuple[dict | None, str | None]:
    """Iterate the window of one component; returns its measurement or a rejection reason."""
    H, W = img.shape
    vals = img[comp_rows, comp_cols].double() - noise.level
    wts = vals.clamp_min(0.0)
    tot = float(wts.sum())
    if tot <= 0:
        return None, "no flux above the background"
    cy = float((wts * torch.from_numpy(comp_rows).double()).sum()) / tot
    cx = float((wts * torch.from_numpy(comp_cols).double()).sum()) / tot
    half = None
    last = None
    for it in range(max_iter):
        cr, cc = int(round(cy)), int(round(cx))
        foot = float(np.max(np.maximum(np.abs(comp_rows - cy), np.abs(comp_cols - cx)))) + 2.0
        if half is None:
            half = int(math.ceil(foot))
        if cr - half - ring < 0 or cc - half - ring < 0 or cr + half + ring >= H or cc + half + ring >= W:
            return None, "clipped by the image edge"
        own = owner[cr - half : cr + half + 1, cc - half : cc + half + 1]
        others = (own != 0) & (own != label_id)
        if bool(others.any()):
            return None, "overlaps a neighbouring spot"
        bg, n_ring = _ring_background(img, owner, label_id, cr, cc, half, ring)
        if not math.isfinite(bg):
            return None, "no background ring (crowded)"
        win = img[cr - half : cr + half + 1, cc - half : cc + half + 1].double() - bg
        var = noise.variance(win)
        var_b = _MEDIAN_EFFICIENCY * noise.sigma**2 / max(n_ring, 1)
        try:
            m, cov, flux = spot_moments(win, var, var_b, cr - half, cc - half)
        except ValueError:
            return None, "no flux above the background"
        cx, cy = float(m[0]), float(m[1])
        lam = 0.5 * (float(m[2] + m[4]) + math.sqrt(float((m[2] - m[4]) ** 2 + 4 * m[3] ** 2)))
        # n_sigma·σ, at least the footprint; at most 1.5× the footprint, so noise in the wings
        # (which inflates σ as the window grows) cannot make the window run away.
        new_half = int(math.ceil(min(max(n_sigma * math.sqrt(max(lam, 0.0)), foot, 3.0), 1.5 * foot + 2.0)))
        state = (int(round(cy)), int(round(cx)), new_half)
        same_centre = (int(round(cy)), int(round(cx))) == (cr, cc)
        if state == last or (same_centre and (new_half == half or (it >= 3 and new_half <= half))):
            snr = flux / math.sqrt(float(var.sum()) + var_b * win.numel() ** 2)
            return dict(
                row=cy,
                col=cx,
                window=(cr - half, cr + half + 1, cc - half, cc + half + 1),
                center_row=cr,
                center_col=cc,
                half=half,
                background=bg,
                flux=flux,
                snr=snr,
                moments=m,
                covariance=cov,
                peak=float(img[cr - half : cr + half + 1, cc - half : cc + half + 1].max()),
            ), None
        last = (cr, cc, half)
        # After a few rounds the window may only grow: no oscillation between two sizes.
        half = new_half if it < 3 else max(new_half, half)
    return None, "window did not converge (the spot's size keeps changing: blended or too faint)"


def detect_spots(
    image: Tensor,
    *,
    threshold: float = 5.0,
    n_sigma: float = 4.0,
    gain: float | None = None,
    saturation: float | None = None,
    min_pixels: int = 4,
    min_snr: float = 10.0,
    smoothing: float = 1.0,
    ring: int = 3,
) -> SpotDetections:
    """Find point-source images and measure their moments.

    Parameters
    ----------
    image : Tensor [H, W]
        Linear intensities (float).
    threshold : float
        Detection threshold in units of the smoothed image's noise, above the background.
    n_sigma : float
        Window half-width in units of the spot's largest standard deviation (at least the
        above-threshold footprint + 2 px).
    gain : float, optional
        Shot-noise variance = signal/gain; unknown (None) uses the background noise only.
    saturation : float, optional
        Pixel value at which the sensor clips; default: the image maximum if two touching
        pixels share it (a flat top), else none.
    min_pixels : int
        Smallest component (after a 1-px dilation) kept; smaller ones are hot pixels or hits.
    min_snr : float
        Spots with a flux signal-to-noise ratio below this are rejected.
    smoothing : float
        σ (px) of the Gaussian smoothing used for detection only.
    ring : int
        Width (px) of the background ring outside each window.

    Returns
    -------
    SpotDetections
    """
    img = image.detach().double().cpu()
    H, W = img.shape
    level, sigma = estimate_background(img)
    noise = NoiseEstimate(level, sigma, gain)
    sat = saturation if saturation is not None else _auto_saturation(img, level, sigma)
    sm, g2 = _smooth(img - level, smoothing)
    mask = sm > threshold * sigma * math.sqrt(g2)
    # Join the fragments of one spot (rings of a defocused pupil, the flare of coma).
    mask = nnf.max_pool2d(mask[None, None].double(), 3, stride=1, padding=1)[0, 0] > 0
    # The footprint that sizes the windows ignores the faint skirt (< 1e-3 of the local peak):
    # on noise-free data the threshold alone would keep the whole rendered support.
    labels = label(mask.numpy(), connectivity=2)
    n_comp = int(labels.max())
    spots: list[Spot] = []
    rejected: list[RejectedSpot] = []
    for lab in range(1, n_comp + 1):
        rows, cols = np.nonzero(labels == lab)
        vals = sm[rows, cols].numpy()
        strong = vals >= 1e-3 * float(vals.max())
        rows, cols = rows[strong], cols[strong]
        r_mean, c_mean = float(rows.mean()), float(cols.mean())
        if rows.size < min_pixels:
            rejected.append(RejectedSpot(r_mean, c_mean, f"only {rows.size} pixels (hot pixel or hit)"))
            continue
        meas, why = _measure_component(img, labels, lab, rows, cols, noise, n_sigma, ring)
        if meas is None:
            rejected.append(RejectedSpot(r_mean, c_mean, why or "rejected"))
            continue
        if sat is not None and meas["peak"] >= sat:
            rejected.append(RejectedSpot(meas["row"], meas["col"], f"saturated (peak {meas['peak']:.4g} >= {sat:.4g})"))
            continue
        if meas["snr"] < min_snr:
            rejected.append(RejectedSpot(meas["row"], meas["col"], f"too faint (SNR {meas['snr']:.1f} < {min_snr})"))
            continue
        spots.append(Spot(index=len(spots), **meas))
    return SpotDetections(spots, rejected, noise, sat, (H, W), n_comp)
