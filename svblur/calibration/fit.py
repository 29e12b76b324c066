"""``fit_lens``: a lens from a photograph of point sources (detection → linear start → kernel fit).

The stages, each in its own module:

1. :mod:`.spots` — background and noise, detection, windowed moments with their covariances;
2. :mod:`.linear` — the weighted linear fit of the moment constants K1…K10 (a consistency
   check of the data against the model's polynomial form) and its closed-form inversion to
   B..F on every discrete branch, each polished by Levenberg–Marquardt on the moment misfit;
3. :mod:`.refine` — LBFGS on the robust pixel misfit of the rendered PSFs, Gauss–Newton polish,
   Fisher uncertainties;
4. identifiability — E without positions, mirror-symmetric sign flips of the solution, weakly
   determined or degenerate parameters — reported in :meth:`LensFit.explain` and as
   :class:`IdentifiabilityWarning`.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from .._checks import (
    check_finite,
    check_float_pair,
    check_has_data,
    check_positive_int,
    optional_float,
    require_finite_float,
    user_stacklevel,
)
from ..optics import Lens, psf_moments
from ..psf.kernel import added_variance_px2
from ..psf.registry import get_model, model_names
from .linear import (
    LinearFit,
    MomentModel,
    constants_to_candidates,
    fit_moments,
    fit_slope_constants,
    start_vector,
)
from .params import COEFFICIENTS, check_fit_names, known_geometry, lens_from_vector, pixel_to_sensor
from .refine import KernelModel, RefineResult, SpotData, refine_kernel_space
from .result import IdentifiabilityWarning, LensFit, SpotFit, correlation
from .spots import SpotDetections, detect_spots, spot_moments

__all__ = ["fit_lens", "check_linear_image", "PSF_MODELS"]

#: PSF models the kernel-space fit can use: the catalogue's fittable ones (svblur/psf/registry.py).
PSF_MODELS: tuple[str, ...] = model_names("lens", fittable=True)
#: Δχ² (in units of the residual variance) below which a mirrored solution counts as equally good.
AMBIGUITY_DCHI2 = 9.0


# ----------------------------------------------------------------------------- input checks
def check_linear_image(image: object, name: str = "image", *, lattice: bool = True) -> Tensor:
    """Validate a linear photograph: a real float tensor, HW or CHW, finite, not 8-bit encoded.

    Raises
    ------
    TypeError
        Not a tensor, or an integer tensor (8-bit data is almost always gamma-encoded).
    ValueError
        Wrong rank, non-finite values, a constant image, or values on the 1/255 lattice of
        8-bit encoded data (a gamma-encoded JPEG/PNG converted to float; checked when
        ``lattice`` and the image has at least 16 distinct levels in [0, 1]).
    """
    if not isinstance(image, Tensor):
        raise TypeError(
            f"{name} must be a torch.Tensor (HW or CHW, linear float intensities), got {type(image).__name__}"
        )
    if not image.is_floating_point():
        hint = (
            " 8-bit images are almost always gamma-encoded (sRGB): use the camera's linear raw data"
            if image.dtype == torch.uint8
            else " convert linear raw counts with .double()"
        )
        raise TypeError(f"{name} must be a floating-point tensor of linear intensities, got {image.dtype}.{hint}")
    check_has_data(name, image)
    if image.ndim not in (2, 3) or image.numel() == 0:
        raise ValueError(f"{name} must be a non-empty HW or CHW tensor, got shape {tuple(image.shape)}")
    if not bool(torch.isfinite(image).all()):
        raise ValueError(f"{name} contains NaN or inf values")
    img = image.detach().double()
    lo, hi = float(img.min()), float(img.max())
    if hi <= lo:
        raise ValueError(f"{name} is constant ({lo:.4g}): no spots can be found")
    v = img.reshape(-1)
    sample = v[:: max(1, v.numel() // 20000)]
    levels = torch.unique(sample)
    if lattice and 16 <= levels.numel() <= 256 and hi <= 1.0 and lo >= 0.0:
        q = sample * 255.0
        if bool(((q - q.round()).abs() < 1e-6).all()):
            raise ValueError(
                f"{name} is not linear: its values lie on the 1/255 lattice of 8-bit encoded data "
                f"({levels.numel()} levels), i.e. a gamma-encoded JPEG/PNG. Use linear raw intensities "
                "(demosaiced raw, no tone curve); a gamma curve makes the spots' moments meaningless."
            )
    return image


def _match_positions(det: SpotDetections, positions: Tensor, radius: float) -> tuple[list[int], Tensor, list[str]]:
    """Assign each accepted spot the nearest given position within ``radius`` px (one-to-one)."""
    cen = torch.tensor([[s.row, s.col] for s in det.spots], dtype=torch.float64)
    d = torch.cdist(cen, positions)
    keep: list[int] = []
    assigned: list[int] = []
    notes: list[str] = []
    used: set[int] = set()
    for i in range(cen.shape[0]):
        j = int(d[i].argmin())
        if float(d[i, j]) <= radius and j not in used:
            keep.append(i)
            assigned.append(j)
            used.add(j)
        else:
            notes.append(
                f"spot at (row {cen[i, 0]:.1f}, col {cen[i, 1]:.1f}) matches no given position within {radius:.1f} px"
            )
    missing = positions.shape[0] - len(used)
    if missing:
        notes.append(f"{missing} given position(s) have no accepted spot")
    return keep, positions[assigned] if assigned else positions[:0], notes


def _extra_variance(lens: Lens, model: str, pitch: float, psf_kwargs: dict[str, Any]) -> float:
    """Variance (px²) the model's pixel integration adds to μ20 and μ02 (the catalogue's terms:
    :func:`svblur.psf.kernel.added_variance_px2`)."""
    return added_variance_px2(model, lens, pitch, supersample=psf_kwargs.get("supersample"),
                              variance_floor=psf_kwargs.get("variance_floor"),
                              wavelength=psf_kwargs.get("wavelength") or None)


def _ray_quadrature(lens: Lens, ux: Tensor, uy: Tensor, pitch: float, ray_spacing: float) -> dict[str, int]:
    """Fixed pupil quadrature for the whole fit (the loss must not jump when the spread changes)."""
    m = psf_moments(lens, ux, uy, plane="sensor")
    spread = float(torch.sqrt((m.mu20 + m.mu02).clamp_min(0)).max()) / pitch
    na = int(min(max(math.ceil(2 * math.pi * 2.5 * spread / ray_spacing), 32), 256))
    na = 4 * math.ceil(na / 4)
    return {"n_angular": na, "n_radial": max(na // 2, 8)}


# ----------------------------------------------------------------------------- identifiability
_MIRRORS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("B, C, D", ("B", "C", "D")),
    ("F", ("F",)),
    ("B, C, D and F", ("B", "C", "D", "F")),
)


def _mirror_checks(
    kmodel: KernelModel, ref: RefineResult, names: tuple[str, ...], lens: Lens
) -> list[tuple[str, float]]:
    """Δχ² of the sign-flipped solutions (the model's discrete symmetries), in residual-variance units."""
    out = []
    scale = ref.chi2 / ref.dof if ref.dof > 0 and ref.chi2 > 0 else 1.0
    mask = kmodel.spots.mask
    for label, flip in _MIRRORS:
        if not any(n in names for n in flip):
            continue
        if all(float(getattr(lens, n)) == 0.0 for n in flip):
            continue
        v = ref.vector.clone()
        for i, n in enumerate(names):
            if n in flip:
                v[i] = -v[i]
        base = kmodel.base
        if any(n not in names and float(getattr(base, n)) != 0.0 for n in flip):
            continue  # a fixed non-zero field breaks the symmetry
        try:
            with torch.no_grad():
                r = kmodel.residuals(v, ref.delta, ref.weight)[mask]
        except ValueError:
            continue
        out.append((label, (float(r @ r) - ref.chi2) / max(scale, 1e-300)))
    return out


def _identifiability(
    fit_names: tuple[str, ...],
    dropped: list[str],
    ref: RefineResult,
    mirrors: list[tuple[str, float]],
    lens: Lens,
    model: str,
    positions_given: bool,
) -> tuple[list[str], list[str]]:
    """Statements for explain() and the subset that deserve a warning."""
    notes: list[str] = []
    warn: list[str] = []
    for n in dropped:
        if n == "E":
            msg = (
                "E (distortion) is not identifiable without positions=: distortion moves a spot without "
                "blurring it, so only the known ideal image points reveal it; E was held at "
                f"{float(lens.E):.4g}. Pass positions= (the chart's layout) to fit it."
            )
            notes.append(msg)
            warn.append(msg)
    t = float(1.0 - lens.ratio)
    for label, dchi in mirrors:
        if dchi < AMBIGUITY_DCHI2:
            why = ""
            if label.startswith("B"):
                why = (
                    " The PSF is exactly invariant under this flip when the sensor is at focus "
                    f"(t = 1 − z2/z1 = {t:.3g}); "
                    "the fitted PSF field is still determined, only the signs are not."
                )
            elif label == "F" and model == "gaussian" and not positions_given:
                why = " The Gaussian model carries no third moments, and without positions no centroid shift fixes it."
            msg = f"the sign of {label} is not identified: the sign-flipped lens fits within Δχ² = {dchi:.3g}.{why}"
            notes.append(msg)
            warn.append(msg)
        else:
            notes.append(f"the sign of {label} is identified (the flipped lens is worse by Δχ² = {dchi:.3g})")
    sd = torch.sqrt(torch.diagonal(ref.covariance).clamp_min(0))
    scale = ref.chi2 / ref.dof if ref.dof > 0 and ref.chi2 > 0 else 1.0
    for dchi, v_alt in ref.alternatives:
        z = ((v_alt - ref.vector).abs() / sd.clamp_min(1e-300)).max()
        if dchi / max(scale, 1e-300) < AMBIGUITY_DCHI2 and float(z) > 5:
            alt = ", ".join(f"{n} = {float(v_alt[i]):.4g}" for i, n in enumerate(fit_names))
            msg = (
                f"two lenses fit equally well (Δχ² = {dchi / max(scale, 1e-300):.3g}): the other is {alt}. "
                "Their PSFs agree to within the noise here (e.g. the two roots of the defocus/spherical "
                "quadratic when the model has no third moments); a model with third moments "
                "(skew_normal, rays), positions, or a more defocused target separates them."
            )
            notes.append(msg)
            warn.append(msg)
    for i, n in enumerate(fit_names):
        v, e = float(ref.vector[i]), float(sd[i])
        if not math.isfinite(e) or (v != 0 and e > 0.5 * abs(v)):
            msg = f"{n} is poorly determined by these spots ({v:.4g} ± {e:.2g})"
            notes.append(msg)
            warn.append(msg)
        else:
            notes.append(f"{n} identified: {v:.6g} ± {e:.2g}")
    if len(fit_names) > 1:
        d = sd.clamp_min(1e-300)
        C = ref.covariance / torch.outer(d, d)
        for i in range(len(fit_names)):
            for j in range(i + 1, len(fit_names)):
                if abs(float(C[i, j])) > 0.99:
                    notes.append(
                        f"{fit_names[i]} and {fit_names[j]} are nearly degenerate (correlation {float(C[i, j]):.4f}):"
                        " their combination is determined better than either"
                    )
    return notes, warn


# ----------------------------------------------------------------------------- linearity
#: |γ̂ − 1| above which the photograph is declared non-linear (and more than 5 standard errors).
GAMMA_TOLERANCE = 0.15


def response_exponent(kmodel: KernelModel, ref: RefineResult) -> tuple[float, float]:
    """Exponent γ̂ of the sensor response fitted to the spots, and its standard error.

    Model of a window: d = b + a·k_max·(k/k_max)^γ (γ = 1 for linear data). One Gauss–Newton
    step from γ = 1 on the residuals of the fitted lens, with the basis a·k·ln(k/k_max) made
    orthogonal (per spot, weighted) to the flux and background directions k and 1::

        γ̂ − 1 = Σ w g r / Σ w g²,   se = √(σ̂² / Σ w g²)

    A gamma-encoded image (γ ≈ 0.45) flattens every spot's core against its wings, which no
    lens reproduces; the misfit then points along g.
    """
    k = ref.kernels
    w = ref.weight
    m = ref.flux[:, None, None] * k
    r = kmodel.spots.data - m - ref.background[:, None, None]
    kn = (k / k.amax(dim=(-1, -2), keepdim=True)).clamp_min(1e-12)
    basis = m * torch.log(kn)

    def dot(a: Tensor, b: Tensor) -> Tensor:
        return (w * a * b).sum((-1, -2), keepdim=True)

    e1 = k / torch.sqrt(dot(k, k)).clamp_min(1e-300)  # weighted Gram–Schmidt of (k, 1), per spot
    one = torch.ones_like(k)
    e2 = one - dot(one, e1) * e1
    e2 = e2 / torch.sqrt(dot(e2, e2)).clamp_min(1e-300)
    g = basis - dot(basis, e1) * e1 - dot(basis, e2) * e2
    num = float((w * g * r).sum())
    den = float((w * g * g).sum())
    if den <= 0:
        return 1.0, math.inf
    scale = ref.chi2 / ref.dof if ref.dof > 0 else 1.0
    return 1.0 + num / den, math.sqrt(max(scale, 0.0) / den)


# ----------------------------------------------------------------------------- the fit
def _spot_fits(det_spots: list, kmodel: KernelModel, ref: RefineResult, lens: Lens) -> list[SpotFit]:
    out = []
    ux, uy = kmodel.sensor_points(lens, ref.delta)
    p = kmodel.pitch
    half_all = kmodel.spots.size // 2
    mask = kmodel.spots.mask
    for i, s in enumerate(det_spots):
        h = s.half
        sl = slice(half_all - h, half_all + h + 1)
        meas = kmodel.spots.data[i, sl, sl] - s.background
        pred = ref.flux[i] * ref.kernels[i, sl, sl]
        pm, _, _ = spot_moments(pred, torch.ones_like(pred), 0.0, s.center_row - h, s.center_col - h)
        wmask = mask[i]
        w = ref.weight[i]
        r = (kmodel.spots.data[i] - ref.flux[i] * ref.kernels[i] - ref.background[i]) * torch.sqrt(w)
        chi = float((r * r)[wmask].sum()) / max(int(wmask.sum()), 1)
        out.append(
            SpotFit(
                row=s.row,
                col=s.col,
                ideal_row=float(uy[i] / p + kmodel.axis[0]),
                ideal_col=float(ux[i] / p + kmodel.axis[1]),
                measured=s.moments,
                predicted=pm,
                measured_kernel=meas / meas.sum(),
                predicted_kernel=pred / pred.sum(),
                correlation=float(correlation(meas, pred)),
                chi2=chi,
                weight=float(ref.spot_weight[i]),
                snr=s.snr,
            )
        )
    return out


def _check_counts(det: SpotDetections, n_params: int, threshold: float) -> None:
    n = len(det.spots)
    if n == 0:
        if det.n_components == 0:
            raise ValueError(
                f"no spots found: nothing rises {threshold:g}σ above the background (level {det.noise.level:.4g}, "
                f"noise σ {det.noise.sigma:.3g}). Check the exposure, or lower threshold=."
            )
        sat = [r for r in det.rejected if r.reason.startswith("saturated")]
        if len(sat) == len(det.rejected):
            raise ValueError(
                f"all {len(sat)} spots are saturated (the sensor clips at {det.saturation:.4g}): moments of clipped "
                "spots are wrong. Shorten the exposure so the brightest pixel stays below the clipping level."
            )
        reasons = sorted({r.reason.split(" (")[0] for r in det.rejected})
        raise ValueError(f"no usable spots: all {len(det.rejected)} detections were rejected ({'; '.join(reasons)})")
    if n < n_params:
        raise ValueError(
            f"{n} usable spot(s) but {n_params} parameters to fit: fewer spots than parameters. Photograph a "
            "grid that covers the field (e.g. 5x5 or more), or fit fewer parameters (fit=)."
        )


def fit_lens(
    image: Tensor,
    *,
    pixel_pitch: float,
    aperture_radius: float | None = None,
    pupil_magnification: float | None = None,
    z1: float | None = None,
    z2: float | None = None,
    positions: Tensor | Sequence[Sequence[float]] | None = None,
    fit: Sequence[str] = ("B", "C", "D", "E", "F"),
    model: str = "rays",
    axis: tuple[float, float] | None = None,
    initial: Lens | dict[str, float] | None = None,
    gain: float | None = None,
    saturation: float | None = None,
    threshold: float = 5.0,
    max_iter: int = 40,
    robust: bool = True,
    ray_spacing: float = 1.0,
    n_branches: int = 2,
    psf_kwargs: dict[str, Any] | None = None,
    lens: Lens | None = None,
) -> LensFit:
    """Fit a lens to a linear photograph of point sources (a star grid, pinholes, an LED array).

    Parameters
    ----------
    image : Tensor HW or CHW
        Linear intensities (raw, black level removed or not), float. CHW with C > 1 is fitted
        channel by channel and gives a lens of batch shape ``(C,)``.
    pixel_pitch : float
        Pixel pitch p (mm).
    aperture_radius, pupil_magnification, z1, z2 : float, optional
        The known lens geometry (or ``lens=``): entrance-pupil radius R (mm), pupil magnification
        M, exit pupil to focused-image plane Z1 and to sensor Z2 (mm). z2 and aperture_radius
        are starting values when fitted.
    positions : [N, 2], optional
        Ideal (undistorted) image points (pixel row, column) of the sources, e.g. the chart's
        known layout; matched to the detected spots (nearest within a third of their spacing).
        Required to fit E.
    fit : sequence of str
        Fields to fit: any of ``"B", "C", "D", "E", "F", "z2", "aperture_radius"``.
    model : {"rays", "skew_normal", "gaussian"}
        PSF model of the kernel-space fit (:func:`svblur.psf_kernel`). ``"gaussian"`` carries
        no third moments (the sign of F then needs positions).
    axis : (row, col), optional
        Pixel position of the optical axis; default the image centre.
    initial : Lens or dict, optional
        Values of B..F that are not fitted (default 0), and a start that is always tried.
    gain : float, optional
        Shot-noise variance per unit signal is 1/gain; default estimated from the residuals.
    saturation : float, optional
        Clipping level; default detected (a flat top at the image maximum).
    threshold : float
        Detection threshold (σ of the smoothed image above the background).
    max_iter : int
        LBFGS evaluations of the first kernel-space pass.
    robust : bool
        Second pass with the fitted noise model, Huber and per-spot weights.
    ray_spacing : float
        Spacing (px) of the traced rays for ``model="rays"`` (fixed for the whole fit; 1 px keeps
        a 6×6 grid fit well under 30 s on one core).
    n_branches : int
        Moment-stage branches (best by the kernel-space misfit) given a kernel-space run each.
    lens : Lens, optional
        The known geometry as a scalar :class:`svblur.Lens` (its R, M, Z1, Z2; its coefficients
        are not used: pass ``initial=lens`` to start from them), instead of the four numbers.
    psf_kwargs : dict, optional
        Passed to ``psf_kernel`` (``supersample``, ``variance_floor``, ``wavelength``,
        ``n_radial``, ``n_angular``).

    Returns
    -------
    LensFit
        ``.lens``, per-spot measured/predicted moments and kernels, correlations, residuals,
        uncertainties, ``explain()``.

    Raises
    ------
    TypeError
        ``image`` is not a float tensor (8-bit data: gamma-encoded), bad ``fit``/``initial``.
    ValueError
        Not linear (8-bit lattice), no spots found, all spots saturated, fewer usable spots than
        parameters, invalid geometry or model.

    Warns
    -----
    IdentifiabilityWarning
        E requested without positions (dropped), a sign not determined (a flip fits as well),
        two refined branches that fit equally well (Δχ² < 9), a parameter with a standard error
        above half its value.
    """
    t_start = time.perf_counter()
    aperture_radius, pupil_magnification, z1, z2 = known_geometry(lens, aperture_radius, pupil_magnification, z1, z2)
    get_model(model, "lens", allowed=model_names("lens", fittable=True))
    img = check_linear_image(image)
    names = check_fit_names(fit)
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    threshold = require_finite_float("threshold", threshold, positive=True)
    ray_spacing = require_finite_float("ray_spacing", ray_spacing, positive=True)
    gain = optional_float("gain", gain, positive=True)
    saturation = optional_float("saturation", saturation, positive=True)
    max_iter = check_positive_int("max_iter", max_iter)
    n_branches = check_positive_int("n_branches", n_branches)
    axis = None if axis is None else check_float_pair("axis", axis)
    init = {"B": 0.0, "C": 0.0, "D": 0.0, "E": 0.0, "F": 0.0}
    if initial is not None:
        if isinstance(initial, Lens):
            init = {n: float(getattr(initial, n)) for n in COEFFICIENTS}
        elif isinstance(initial, dict):
            bad = set(initial) - set(COEFFICIENTS)
            if bad:
                raise ValueError(f"initial has unknown keys {sorted(bad)}; allowed {COEFFICIENTS}")
            init.update({k: require_finite_float(f"initial[{k!r}]", v) for k, v in initial.items()})
        else:
            raise TypeError(f"initial must be a Lens or a dict of B..F, got {type(initial).__name__}")
    if img.ndim == 3 and img.shape[0] > 1:
        fits = [
            fit_lens(
                img[c],
                pixel_pitch=pixel_pitch,
                aperture_radius=aperture_radius,
                pupil_magnification=pupil_magnification,
                z1=z1,
                z2=z2,
                positions=positions,
                fit=fit,
                model=model,
                axis=axis,
                initial=initial,
                gain=gain,
                saturation=saturation,
                threshold=threshold,
                max_iter=max_iter,
                robust=robust,
                ray_spacing=ray_spacing,
                n_branches=n_branches,
                psf_kwargs=psf_kwargs,
            )
            for c in range(img.shape[0])
        ]
        return _stack_channels(fits)
    if img.ndim == 3:
        img = img[0]
    base = Lens(**init, aperture_radius=aperture_radius, pupil_magnification=pupil_magnification, z1=z1, z2=z2)
    p = float(pixel_pitch)
    if not (math.isfinite(p) and p > 0):
        raise ValueError(f"pixel_pitch must be a finite number > 0 (mm), got {pixel_pitch!r}")
    H, W = img.shape
    ax = ((H - 1) / 2.0, (W - 1) / 2.0) if axis is None else (float(axis[0]), float(axis[1]))
    kw = dict(psf_kwargs or {})
    timings: dict[str, float] = {}
    warned: list[str] = []

    # 1. spots
    t0 = time.perf_counter()
    det = detect_spots(img, threshold=threshold, gain=gain, saturation=saturation)
    timings["detect"] = time.perf_counter() - t0
    dropped: list[str] = []
    pos_t: Tensor | None = None
    notes: list[str] = []
    if positions is not None:
        try:
            pos_all = torch.as_tensor(positions, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as err:
            raise TypeError(f"positions must be [N, 2] (row, col) numbers, got {type(positions).__name__}") from err
        check_finite("positions", pos_all)
        if pos_all.ndim != 2 or pos_all.shape[1] != 2:
            raise ValueError(f"positions must be [N, 2] (row, col), got shape {tuple(pos_all.shape)}")
        if len(det.spots) >= 2:
            cen = torch.tensor([[s.row, s.col] for s in det.spots], dtype=torch.float64)
            dd = torch.cdist(cen, cen) + torch.eye(len(det.spots)) * 1e9
            radius = float(dd.min(dim=1).values.median()) / 3.0
        else:
            radius = 10.0
        keep, pos_t, notes = _match_positions(det, pos_all, radius) if det.spots else ([], pos_all[:0], [])
        det.spots = [det.spots[i] for i in keep]
    elif "E" in names:
        dropped.append("E")
        names = tuple(n for n in names if n != "E")
        if not names:
            raise ValueError("fit=('E',) needs positions=: distortion is only visible against the ideal image points")
    _check_counts(det, len(names), threshold)
    spots = det.spots

    # 2. linear start
    t0 = time.perf_counter()
    use_third = model != "gaussian"
    ev = _extra_variance(base, model, p, kw)
    data = det.moments()
    cov = det.covariances()
    if pos_t is not None:
        r0, c0 = pos_t[:, 0], pos_t[:, 1]
    else:
        r0, c0 = data[:, 1], data[:, 0]
    ux0, uy0 = pixel_to_sensor(r0, c0, ax, p)
    k = float(base.pupil_magnification / base.z2)
    dmm = torch.stack(
        [data[:, 2] - ev, data[:, 3], data[:, 4] - ev, data[:, 5], data[:, 6], data[:, 7], data[:, 8]], -1
    )
    powers = torch.tensor([2, 2, 2, 3, 3, 3, 3], dtype=torch.float64)
    scale = p**powers
    lin: LinearFit = fit_slope_constants(
        k * ux0, k * uy0, dmm * scale, cov[:, 2:, 2:] * torch.outer(scale, scale), use_third=use_third
    )
    mmodel = MomentModel.build(
        base, names, p, ax, data, cov, pos_t, use_third, torch.full((len(spots),), ev, dtype=torch.float64)
    )
    starts = constants_to_candidates(lin.constants, base, names, use_third=use_third)
    starts.append(start_vector(base, names))
    branches = fit_moments(mmodel, starts)
    timings["linear"] = time.perf_counter() - t0
    if lin.dof > 0 and lin.reduced_chi2 > 100:
        notes.append(
            f"the spot moments follow the model's polynomials poorly (linear chi2/dof = {lin.reduced_chi2:.3g}): "
            "check that the image is linear, the background flat and the axis right"
        )

    # 3. kernel-space refinement
    t0 = time.perf_counter()
    v0 = branches.best
    lens0 = lens_from_vector(base, names, v0)
    if model == "rays" and not ("n_angular" in kw and "n_radial" in kw):
        ux, uy = mmodel.sensor_points(lens0)
        kw = {**_ray_quadrature(lens0, ux, uy, p, ray_spacing), **kw}
    sd = SpotData.from_spots(img, spots)
    cen = torch.tensor([[s.row, s.col] for s in spots], dtype=torch.float64)
    kmodel = KernelModel(base, names, p, ax, model, sd, pos_t, cen, kw)
    ref = refine_kernel_space(
        kmodel,
        list(zip(branches.vectors, branches.normal, strict=True)),
        det.noise,
        max_iter=max_iter,
        robust=robust,
        n_branches=n_branches,
    )
    timings["refine"] = time.perf_counter() - t0
    timings["lbfgs_evaluations"] = float(ref.iterations)
    lens = lens_from_vector(base, names, ref.vector).detach()

    gamma, gamma_se = response_exponent(kmodel, ref)
    if abs(gamma - 1.0) > GAMMA_TOLERANCE and abs(gamma - 1.0) > 5 * gamma_se:
        raise ValueError(
            f"image is not linear: the spots' profiles follow a response exponent γ ≈ {gamma:.2f} ± {gamma_se:.2g} "
            "(1 for linear data; ≈ 0.45 for sRGB/gamma-encoded images) that no lens reproduces. Use linear raw "
            "intensities; if the data are linear, the lens is outside the model (see docs/calibration.md)."
        )
    ident_gamma = f"sensor response exponent γ = {gamma:.4f} ± {gamma_se:.2g} (1 = linear)"

    # 4. identifiability and the result
    mirrors = _mirror_checks(kmodel, ref, names, lens)
    ident, to_warn = _identifiability(names, dropped, ref, mirrors, lens, model, pos_t is not None)
    if len(branches.vectors) > 1:
        second = branches.chi2[1] - branches.chi2[0]
        ident.append(f"moment stage: next-best branch worse by chi2 {second:.4g} (of {len(branches.vectors)} branches)")
    ident += notes + [ident_gamma]
    for msg in to_warn:
        warnings.warn(msg, IdentifiabilityWarning, stacklevel=user_stacklevel())
        warned.append(msg)
    sdv = torch.sqrt(torch.diagonal(ref.covariance).clamp_min(0))
    timings["total"] = time.perf_counter() - t_start
    return LensFit(
        lens=lens,
        model=model,
        fitted=names,
        values={n: float(ref.vector[i]) for i, n in enumerate(names)},
        uncertainties={n: float(sdv[i]) for i, n in enumerate(names)},
        covariance=ref.covariance,
        spots=_spot_fits(spots, kmodel, ref, lens),
        rejected=det.rejected,
        linear=lin,
        branches=[
            ({n: float(v[i]) for i, n in enumerate(names)}, c)
            for v, c in zip(branches.vectors, branches.chi2, strict=True)
        ],
        identifiability=ident,
        warnings=warned,
        chi2=ref.chi2,
        dof=ref.dof,
        noise=det.noise,
        pixel_pitch=p,
        axis=ax,
        image_size=(H, W),
        psf_kwargs=kw,
        timings=timings,
        positions_given=pos_t is not None,
    )


def _stack_channels(fits: list[LensFit]) -> LensFit:
    """One LensFit for a CHW photograph: the lens stacked over channels, the rest from channel 0."""
    first = fits[0]
    lens = Lens.stack([f.lens for f in fits])
    out = LensFit(**{**first.__dict__, "lens": lens})
    out.identifiability = [f"channel {c}: {s}" for c, f in enumerate(fits) for s in f.identifiability]
    out.values = {f"{n}[{c}]": f.values[n] for c, f in enumerate(fits) for n in f.fitted}
    out.uncertainties = {f"{n}[{c}]": f.uncertainties[n] for c, f in enumerate(fits) for n in f.fitted}
    out.channels = fits
    return out
