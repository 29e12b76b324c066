"""The result of a calibration: the fitted lens, per-spot evidence, uncertainties and ``explain()``.

Besides the :class:`~svblur.Lens` itself, a :class:`LensFit` keeps everything needed to judge
the fit: every spot's measured and predicted moments and kernels and their correlation (the
paper's Eq. 29 on the spot's window), the per-spot misfit and robust weight, the rejected
detections with their reasons, the branches of the moment stage, each fitted parameter's
standard error with the parameter correlations (Fisher/Gauss–Newton approximation), and the
identifiability statements (what the data fixed and what it could not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..field import PSFField
from ..optics import Lens
from ..psf import psf_kernel
from .linear import LinearFit
from .params import pixel_to_sensor
from .spots import NoiseEstimate, RejectedSpot

__all__ = ["SpotFit", "LensFit", "IdentifiabilityWarning", "correlation"]

_UNITS = {"B": "mm^-3", "C": "mm^-1", "D": "mm^-1", "E": "", "F": "mm^-2", "z2": "mm", "aperture_radius": "mm"}


class IdentifiabilityWarning(UserWarning):
    """A fitted parameter (or its sign) is not determined by the data."""


def correlation(a: Tensor, b: Tensor, mask: Tensor | None = None) -> Tensor:
    """Pearson correlation of two kernels over their last two dims (Eq. 29 of the paper)."""
    if mask is None:
        mask = torch.ones_like(a, dtype=torch.bool)
    m = mask.to(a.dtype)
    n = m.sum((-1, -2)).clamp_min(1)
    am = (a * m).sum((-1, -2), keepdim=True) / n[..., None, None]
    bm = (b * m).sum((-1, -2), keepdim=True) / n[..., None, None]
    da, db = (a - am) * m, (b - bm) * m
    return (da * db).sum((-1, -2)) / torch.sqrt((da * da).sum((-1, -2)) * (db * db).sum((-1, -2))).clamp_min(1e-300)


@dataclass(frozen=True)
class SpotFit:
    """One spot: what was measured and what the fitted lens predicts there.

    Attributes
    ----------
    row, col : float               measured centroid (px)
    ideal_row, ideal_col : float   the ideal (undistorted) image point: given, or inferred
    measured, predicted : Tensor [9]
        Moments in ``MOMENT_NAMES`` order (px units; pixel-integrated spots).
    measured_kernel, predicted_kernel : Tensor [k, k]
        The spot's own window, background removed, each normalised to unit sum.
    correlation : float            Eq. 29 between the two kernels
    chi2 : float                   reduced χ² of the spot's pixels (robust weights included)
    weight : float                 per-spot robust weight (1 = fully used)
    snr : float                    flux signal-to-noise ratio
    """

    row: float
    col: float
    ideal_row: float
    ideal_col: float
    measured: Tensor
    predicted: Tensor
    measured_kernel: Tensor
    predicted_kernel: Tensor
    correlation: float
    chi2: float
    weight: float
    snr: float


@dataclass
class LensFit:
    """A lens fitted to a photograph (:func:`svblur.fit_lens`) or to a chart pair.

    Attributes
    ----------
    lens : Lens                     the fitted lens (fields not fitted keep their given values)
    model : str                     PSF model of the kernel-space fit
    fitted : tuple of str           the fitted fields
    values, uncertainties : dict    fitted value and standard error of each fitted field
    covariance : Tensor [P, P]      their covariance (Fisher/Gauss–Newton, scaled by χ²/dof)
    spots : list of SpotFit         accepted spots (empty for a chart pair)
    rejected : list of RejectedSpot detections not used, and why
    linear : LinearFit or None      the weighted linear fit of the moment constants
    branches : list                 moment-stage minima: (values dict, χ²), best first
    identifiability : list of str   what the data did and did not determine
    warnings : list of str          the warnings issued
    chi2, dof : float, int          kernel-space misfit at the optimum
    noise : NoiseEstimate or None
    pixel_pitch : float
    axis : (row, col)
    image_size : (H, W)
    psf_kwargs : dict               passed to psf_kernel in the fit
    timings : dict                  seconds per stage
    positions_given : bool          ideal image points known (positions=, or a registered chart)
    source : str                    "spots" (fit_lens) or "pair" (fit_lens_from_pair)
    channels : list of LensFit      per-channel fits of a CHW photograph (empty otherwise)
    """

    lens: Lens
    model: str
    fitted: tuple[str, ...]
    values: dict[str, float]
    uncertainties: dict[str, float]
    covariance: Tensor
    spots: list[SpotFit]
    rejected: list[RejectedSpot]
    linear: LinearFit | None
    branches: list[tuple[dict[str, float], float]]
    identifiability: list[str]
    warnings: list[str]
    chi2: float
    dof: int
    noise: NoiseEstimate | None
    pixel_pitch: float
    axis: tuple[float, float]
    image_size: tuple[int, int]
    psf_kwargs: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    positions_given: bool = False
    source: str = "spots"
    channels: list[LensFit] = field(default_factory=list)

    # ------------------------------------------------------------------ per-spot arrays
    @property
    def measured_moments(self) -> Tensor:
        """``[N, 9]`` measured moments (``MOMENT_NAMES``; px units)."""
        return torch.stack([s.measured for s in self.spots]) if self.spots else torch.zeros(0, 9)

    @property
    def predicted_moments(self) -> Tensor:
        """``[N, 9]`` moments of the fitted lens's kernels at the spots."""
        return torch.stack([s.predicted for s in self.spots]) if self.spots else torch.zeros(0, 9)

    @property
    def correlations(self) -> Tensor:
        """``[N]`` Eq. 29 correlation of measured and predicted spot kernels."""
        return torch.tensor([s.correlation for s in self.spots], dtype=torch.float64)

    @property
    def residuals(self) -> Tensor:
        """``[N, 9]`` measured − predicted moments."""
        return self.measured_moments - self.predicted_moments

    @property
    def correlation_matrix(self) -> Tensor:
        """Correlations between the fitted parameters."""
        d = torch.sqrt(torch.diagonal(self.covariance)).clamp_min(1e-300)
        return self.covariance / torch.outer(d, d)

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    # ------------------------------------------------------------------ using the lens
    def predict_kernels(self, rows: Any, cols: Any, size: int, *, model: str | None = None) -> Tensor:
        """Kernels of the fitted lens at ideal image points (pixel rows, cols), centred on them.

        This is the held-out check: compare with measured spots that were not in the fit.
        """
        r = torch.as_tensor(rows, dtype=torch.float64)
        c = torch.as_tensor(cols, dtype=torch.float64)
        ux, uy = pixel_to_sensor(r, c, self.axis, self.pixel_pitch)
        return psf_kernel(
            self.lens,
            ux,
            uy,
            self.pixel_pitch,
            size,
            model=model or self.model,
            plane="sensor",
            dtype=torch.float64,
            **self.psf_kwargs,
        )

    def field(self, **kwargs: Any) -> PSFField:
        """``PSFField`` of the fitted lens on the photograph's pixel grid (same model and axis)."""
        kw: dict[str, Any] = dict(model=self.model)
        if self.axis != ((self.image_size[0] - 1) / 2, (self.image_size[1] - 1) / 2):
            kw["axis"] = self.axis
        kw.update(kwargs)
        return PSFField(self.lens, self.image_size, self.pixel_pitch, **kw)

    # ------------------------------------------------------------------ report
    def explain(self) -> str:
        """What was fitted, how well, and what the data did and did not determine."""
        if self.source == "pair":
            lines = [
                f"fit_lens_from_pair: model={self.model!r}, image {self.image_size[0]}x{self.image_size[1]}, "
                "chart content registered (ideal image points known)"
            ]
        else:
            lines = [
                f"fit_lens: model={self.model!r}, {len(self.spots)} spots used, {len(self.rejected)} rejected"
                + (", positions given" if self.positions_given else ", positions inferred from the centroids")
            ]
        for r in self.rejected[:10]:
            lines.append(f"  rejected at (row {r.row:.1f}, col {r.col:.1f}): {r.reason}")
        if len(self.rejected) > 10:
            lines.append(f"  ... and {len(self.rejected) - 10} more rejected")
        if self.noise is not None:
            lines.append(
                f"background {self.noise.level:.4g}, noise sigma {self.noise.sigma:.3g}"
                + ("" if self.noise.gain is None else f", gain {self.noise.gain:.3g}")
            )
        if self.linear is not None:
            lines.append(
                f"linear stage (moment constants): chi2/dof = {self.linear.reduced_chi2:.3g} "
                f"(dof {self.linear.dof}, rank {self.linear.rank}"
                f"{', with third moments' if self.linear.used_third else ', second moments only'})"
            )
        if self.branches:
            lines.append(
                f"moment-stage branches: {len(self.branches)} distinct minima; best chi2 {self.branches[0][1]:.4g}"
            )
        lines.append(
            ("image-space" if self.source == "pair" else "kernel-space")
            + f" fit: chi2/dof = {self.reduced_chi2:.4g} (dof {self.dof})"
        )
        lines.append("fitted parameters (value ± standard error):")
        for n in self.fitted:
            v, e = self.values[n], self.uncertainties[n]
            rel = abs(e / v) if v != 0 else math.inf
            lines.append(f"  {n:>15} = {v: .6g} ± {e:.2g} {_UNITS.get(n, '')}  (relative {rel:.2g})")
        fixed = [n for n in ("B", "C", "D", "E", "F", "z2", "aperture_radius") if n not in self.fitted]
        if fixed:
            lines.append(
                "held at the given values: " + ", ".join(f"{n} = {float(getattr(self.lens, n)):.6g}" for n in fixed)
            )
        if self.spots:
            c = self.correlations
            lines.append(f"spot kernels: correlation min {float(c.min()):.4f}, median {float(c.median()):.4f}")
        lines.append("identifiability:")
        lines += [f"  - {s}" for s in self.identifiability] or ["  - (nothing to report)"]
        return "\n".join(lines)

    def __repr__(self) -> str:
        vals = ", ".join(f"{n}={self.values[n]:.4g}±{self.uncertainties[n]:.2g}" for n in self.fitted)
        return f"LensFit(model={self.model!r}, spots={len(self.spots)}, {vals})"
