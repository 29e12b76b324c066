"""``fit_lens_from_pair``: a lens from a photographed chart and its registered sharp content.

For users who cannot make point sources: photograph a printed pattern or a monitor image,
register its known sharp content x to the photograph y (same pixel grid), and minimise

    L(lens, g, o) = Σ_interior (g · A(lens) x + o − y)²

over the lens fields, with A(lens) the spatially varying operator of the lens's PSF field
(:class:`svblur.PSFField` → :class:`svblur.SpatiallyVaryingBlur`, scatter model) in the loop
and the photometric gain g and offset o eliminated in closed form for every lens. Only pixels
at least K/2 from the border enter (the content beyond the frame is unknown). Coarse to fine:
the pair is first averaged 2×2 per level (pixel pitch doubled, a coarser node grid), the fit
at each level starts the next. Distortion is kept in the kernels (``distortion="kernel"``), so E
is fitted like the other coefficients; the registration fixes the ideal image points.

Start: the given ``initial`` lens; when the blur coefficients are all zero there, a scan over
on-axis blur sizes σ ∈ {0.5, 1, 2, 4, 8} px (B = −σ√8|M|/(Z2R³), the in-focus S1) picks the
start with the lowest coarse misfit (at an aberration-free lens the gradient in B vanishes).
Uncertainties: Gauss–Newton with a central-difference Jacobian of the residual image,
covariance σ̂²(JᵀJ)⁻¹, σ̂² the residual variance.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as nnf
from torch import Tensor

from .._checks import check_float_pair, check_kernel_size, check_positive_int, require_finite_float, user_stacklevel
from ..field import PSFField
from ..optics import Lens
from ..psf.registry import get_model, model_names
from .fit import check_linear_image
from .params import COEFFICIENTS, check_fit_names, known_geometry, lens_from_vector, natural_units, vector_from_lens
from .result import IdentifiabilityWarning, LensFit

__all__ = ["fit_lens_from_pair"]


class _PairModel:
    """g·A(lens)x + o against y on the interior, at one resolution level."""

    def __init__(
        self,
        blurred: Tensor,
        sharp: Tensor,
        base: Lens,
        names: tuple[str, ...],
        pitch: float,
        axis: tuple[float, float] | None,
        grid: tuple[int, int],
        kernel_size: int,
        model: str,
        psf_kwargs: dict[str, Any],
    ) -> None:
        self.y = blurred.double()
        self.x = sharp.double()
        self.base, self.names, self.pitch = base, names, pitch
        self.axis, self.grid, self.K, self.model = axis, grid, kernel_size, model
        self.psf_kwargs = psf_kwargs
        m = kernel_size // 2
        H, W = self.y.shape
        self.mask = torch.zeros(H, W, dtype=torch.bool)
        self.mask[m : H - m, m : W - m] = True

    def field(self, v: Tensor) -> PSFField:
        lens = lens_from_vector(self.base, self.names, v)
        kw: dict[str, Any] = {} if self.axis is None else {"axis": self.axis}
        return PSFField(
            lens,
            (int(self.y.shape[0]), int(self.y.shape[1])),
            self.pitch,
            grid=self.grid,
            kernel_size=self.K,
            model=self.model,
            distortion="kernel",
            dtype=torch.float64,
            **kw,
            **self.psf_kwargs,
        )

    def residual(self, v: Tensor) -> Tensor:
        op = self.field(v).operator(boundary="reflect")
        ax = op(self.x[None, None])[0, 0][self.mask]
        yy = self.y[self.mask]
        n = ax.numel()
        sa, sy = ax.sum(), yy.sum()
        saa, say = (ax * ax).sum(), (ax * yy).sum()
        det = n * saa - sa * sa
        g = (n * say - sa * sy) / det
        o = (saa * sy - sa * say) / det
        return g * ax + o - yy

    def loss(self, v: Tensor) -> Tensor:
        r = self.residual(v)
        return 0.5 * (r * r).sum()


def _pool(img: Tensor, f: int) -> Tensor:
    if f == 1:
        return img
    H, W = img.shape
    img = img[: H - H % f, : W - W % f]
    return nnf.avg_pool2d(img[None, None], f)[0, 0]


def _lbfgs(model: _PairModel, v0: Tensor, unit: Tensor, max_iter: int) -> tuple[Tensor, int]:
    z = torch.zeros_like(v0, requires_grad=True)
    opt = torch.optim.LBFGS(
        [z],
        lr=1.0,
        max_iter=max_iter,
        history_size=10,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )
    count = [0]
    scale: list[float] = []

    def closure() -> Tensor:
        opt.zero_grad()
        count[0] += 1
        try:
            loss = model.loss(v0 + unit * z)
        except ValueError:
            loss = (z * 0).sum() + 1e30
        if not scale:
            scale.append(float(loss.detach()) or 1.0)
        loss = loss / scale[0]
        loss.backward()
        return loss

    opt.step(closure)
    return (v0 + unit * z).detach(), count[0]


def _start_scan(model: _PairModel, v0: Tensor, base: Lens) -> Tensor:
    names = model.names
    if "B" not in names or any(float(v0[i]) != 0.0 for i, n in enumerate(names) if n in ("B", "C", "D")):
        return v0
    M, Z2, R = abs(float(base.pupil_magnification)), float(base.z2), float(base.aperture_radius)
    best, best_v = math.inf, v0
    iB = names.index("B")
    for s_px in (0.5, 1.0, 2.0, 4.0, 8.0):
        v = v0.clone()
        v[iB] = -s_px * model.pitch * math.sqrt(8.0) * M / (Z2 * R**3)
        try:
            with torch.no_grad():
                L = float(model.loss(v))
        except ValueError:
            continue
        if L < best:
            best, best_v = L, v
    return best_v


def fit_lens_from_pair(
    blurred: Tensor,
    sharp: Tensor,
    *,
    pixel_pitch: float,
    aperture_radius: float | None = None,
    pupil_magnification: float | None = None,
    z1: float | None = None,
    z2: float | None = None,
    fit: Sequence[str] = ("B", "C", "D", "E", "F"),
    model: str = "gaussian",
    axis: tuple[float, float] | None = None,
    initial: Lens | dict[str, float] | None = None,
    kernel_size: int | None = None,
    grid: tuple[int, int] = (5, 5),
    levels: int = 2,
    max_iter: int = 30,
    psf_kwargs: dict[str, Any] | None = None,
    lens: Lens | None = None,
) -> LensFit:
    """Fit a lens to a photographed chart and its registered sharp content.

    Parameters
    ----------
    blurred : Tensor HW
        The photograph (linear intensities, float).
    sharp : Tensor HW
        The chart's sharp content, registered to ``blurred`` pixel for pixel (same shape).
    pixel_pitch, aperture_radius, pupil_magnification, z1, z2 : float
        As for :func:`svblur.fit_lens` (lengths in mm; the geometry may be ``lens=`` instead).
    fit : sequence of str
        Fields to fit (``"B", "C", "D", "E", "F", "z2", "aperture_radius"``).
    model : {"gaussian", "skew_normal", "rays"}
        PSF model of the field in the loop (default ``"gaussian"``: the cheapest).
    axis : (row, col), optional
        Optical axis pixel; default the image centre.
    initial : Lens or dict, optional
        Start (and the values of fields not fitted); default 0 with a blur-size scan.
    kernel_size : int, optional
        K at full resolution (odd; default 2·⌈H/12⌉+1, at least 15). Must hold the largest PSF.
    grid : (gy, gx)
        PSF node grid at full resolution (halved per coarser level, at least 3×3).
    levels : int
        Resolution levels (2×2 averaging per level; 1 = full resolution only).
    max_iter : int
        LBFGS evaluations per level.
    lens : Lens, optional
        The known geometry as a scalar :class:`svblur.Lens` (its R, M, Z1, Z2; its coefficients
        are not used: pass ``initial=lens`` to start from them), instead of the four numbers.
    psf_kwargs : dict, optional
        Passed to ``psf_kernel`` through ``PSFField``.

    Returns
    -------
    LensFit
        ``.lens``, values, uncertainties, ``explain()``; no per-spot entries.

    Raises
    ------
    TypeError, ValueError
        Non-float or non-linear images, shapes that differ, too small an image for the kernel,
        bad ``fit``/``model``/``levels``.
    """
    t_start = time.perf_counter()
    aperture_radius, pupil_magnification, z1, z2 = known_geometry(lens, aperture_radius, pupil_magnification, z1, z2)
    y = check_linear_image(blurred, "blurred")
    x = check_linear_image(sharp, "sharp", lattice=False)  # designed content may be binary
    pixel_pitch = require_finite_float("pixel_pitch", pixel_pitch, positive=True)
    kernel_size = None if kernel_size is None else check_kernel_size("kernel_size", kernel_size)
    max_iter = check_positive_int("max_iter", max_iter)
    axis = None if axis is None else check_float_pair("axis", axis)
    if y.ndim == 3:
        y = y.mean(0)
    if x.ndim == 3:
        x = x.mean(0)
    if y.shape != x.shape:
        raise ValueError(f"blurred {tuple(y.shape)} and sharp {tuple(x.shape)} must have the same shape (registered)")
    get_model(model, "lens", allowed=model_names("lens", fittable=True))
    if not (isinstance(levels, int) and levels >= 1):
        raise ValueError(f"levels must be an int >= 1, got {levels!r}")
    names = check_fit_names(fit)
    init = {n: 0.0 for n in COEFFICIENTS}
    if isinstance(initial, Lens):
        init = {n: float(getattr(initial, n)) for n in COEFFICIENTS}
    elif isinstance(initial, dict):
        init.update({k: float(v) for k, v in initial.items() if k in COEFFICIENTS})
    elif initial is not None:
        raise TypeError(f"initial must be a Lens or a dict of B..F, got {type(initial).__name__}")
    base = Lens(**init, aperture_radius=aperture_radius, pupil_magnification=pupil_magnification, z1=z1, z2=z2)
    H, W = y.shape
    K = kernel_size if kernel_size is not None else max(15, 2 * math.ceil(min(H, W) / 12) + 1)
    if K % 2 == 0 or K < 3:
        raise ValueError(f"kernel_size must be an odd int >= 3, got {K}")
    if min(H, W) < 3 * K:
        raise ValueError(f"the images ({H}x{W}) must be at least 3x kernel_size ({K}) on each side")
    kw = dict(psf_kwargs or {})
    v = vector_from_lens(base, names)
    timings: dict[str, float] = {}
    n_eval = 0
    pm: _PairModel | None = None
    for level in range(levels - 1, -1, -1):
        t0 = time.perf_counter()
        f = 2**level
        p = pixel_pitch * f
        ax = None if axis is None else ((axis[0] + 0.5) / f - 0.5, (axis[1] + 0.5) / f - 0.5)
        g = (max(3, grid[0] // f), max(3, grid[1] // f))
        k = max(7, (K // f) | 1)
        pm = _PairModel(_pool(y, f), _pool(x, f), base, names, p, ax, g, k, model, kw)
        if level == levels - 1:
            v = _start_scan(pm, v, base)
        v, n = _lbfgs(pm, v, natural_units(base, names, p), max_iter)
        n_eval += n
        timings[f"level_{f}x"] = time.perf_counter() - t0
    assert pm is not None

    # Gauss–Newton uncertainties at full resolution (central differences).
    t0 = time.perf_counter()
    unit = natural_units(base, names, pixel_pitch) * 1e-3
    with torch.no_grad():
        r0 = pm.residual(v)
        cols = [
            (pm.residual(v + unit[i] * e) - pm.residual(v - unit[i] * e)) / (2 * unit[i])
            for i, e in enumerate(torch.eye(len(names), dtype=torch.float64))
        ]
    J = torch.stack(cols, 1)
    dof = r0.numel() - len(names) - 2
    s2 = float(r0 @ r0) / max(dof, 1)
    Hm = J.T @ J
    cov = s2 * torch.linalg.pinv(Hm, hermitian=True, rtol=1e-14)
    timings["uncertainty"] = time.perf_counter() - t0
    sd = torch.sqrt(torch.diagonal(cov).clamp_min(0))
    lens = lens_from_vector(base, names, v).detach()
    ident: list[str] = []
    warned: list[str] = []
    for i, name in enumerate(names):
        val, e = float(v[i]), float(sd[i])
        if val != 0 and e > 0.5 * abs(val):
            msg = f"{name} is poorly determined by this chart ({val:.4g} ± {e:.2g})"
            warnings.warn(msg, IdentifiabilityWarning, stacklevel=user_stacklevel())
            warned.append(msg)
            ident.append(msg)
        else:
            ident.append(f"{name} identified: {val:.6g} ± {e:.2g}")
    t = float(1.0 - base.ratio)
    if any(n in names for n in ("B", "C", "D")) and abs(t) < 1e-3:
        ident.append(
            f"the sensor is at focus (t = {t:.2g}): the PSF is invariant under (B, C, D) -> -(B, C, D), "
            "so their common sign is not determined (the PSF field is)"
        )
    ident.append(f"{n_eval} LBFGS evaluations over {levels} level(s); residual rms {math.sqrt(s2):.3g}")
    timings["total"] = time.perf_counter() - t_start
    return LensFit(
        lens=lens,
        model=model,
        fitted=names,
        values={n: float(v[i]) for i, n in enumerate(names)},
        uncertainties={n: float(sd[i]) for i, n in enumerate(names)},
        covariance=cov,
        spots=[],
        rejected=[],
        linear=None,
        branches=[],
        identifiability=ident,
        warnings=warned,
        chi2=float(r0 @ r0) / max(s2, 1e-300),
        dof=dof,
        noise=None,
        pixel_pitch=float(pixel_pitch),
        axis=((H - 1) / 2.0, (W - 1) / 2.0) if axis is None else (float(axis[0]), float(axis[1])),
        image_size=(H, W),
        psf_kwargs=kw,
        timings=timings,
        positions_given=True,
        source="pair",
    )
