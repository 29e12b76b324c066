"""Kernel-space refinement: LBFGS on the pixel misfit of the rendered PSFs, robust weights, Fisher errors.

Each accepted spot i is a window d_i of the photograph. The model of that window is

    m_i = a_i · k(lens, u_i) + b_i

with k the pixel-integrated PSF kernel of the chosen model (:func:`svblur.psf_kernel`,
``plane="sensor"``) rendered about the window's centre pixel, a_i the spot's flux and b_i a
residual background. The misfit is

    L(lens, u) = Σ_i Σ_pix w_pix (d_i − a_i k_i − b_i)²,     w_pix = ρ_pix / var_pix

where (a_i, b_i) are eliminated in closed form for every lens (variable projection, Golub &
Pereyra 1973), var_pix = σ_bg² + s·max(m, 0) is the noise model (s estimated from the residuals
of a first pass when the gain is unknown) and ρ are Huber weights (min(1, c/|r/σ|), c = 3)
times a per-spot weight min(1, q/χ²_i) that keeps a bad spot (a blend, a hot pixel, a
flaw in the target) from pulling the fit. u_i is the given position, or the centroid mapped back
through the centroid law plus a free sub-pixel offset δ_i.

The lens fields are whitened with the Gauss–Newton matrix of the moment stage (v = v₀ + T z)
and z, δ are minimised with ``torch.optim.LBFGS`` (strong-Wolfe line search, gradients by
autograd). Up to three Gauss–Newton steps with the Jacobian J of the whitened residuals
(central differences; the δ columns of all spots from one pair of evaluations per direction,
since each spot's pixels depend on its own δ only) polish the minimum; the parameter
covariance is the Fisher/Gauss–Newton approximation
``σ̂² (JᵀJ)⁻¹`` (nuisance offsets δ included, then marginalised), σ̂² = χ²/dof.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..optics import Lens
from ..psf import psf_kernel
from .params import difference_steps, lens_from_vector, source_points
from .spots import NoiseEstimate, Spot

__all__ = ["SpotData", "KernelModel", "RefineResult", "refine_kernel_space", "HUBER_C"]

#: Huber threshold in noise standard deviations.
HUBER_C = 3.0


@dataclass
class SpotData:
    """Windows of the accepted spots, stacked on a common K×K support.

    Attributes
    ----------
    data : Tensor [N, K, K]   pixel values (background not subtracted)
    mask : Tensor [N, K, K]   True inside each spot's own window
    center_rows, center_cols : Tensor [N]  the support's centre pixel
    size : int                K
    """

    data: Tensor
    mask: Tensor
    center_rows: Tensor
    center_cols: Tensor
    size: int

    @classmethod
    def from_spots(cls, image: Tensor, spots: Sequence[Spot], *, size: int | None = None) -> SpotData:
        half = max(s.half for s in spots) if size is None else size // 2
        K = 2 * half + 1
        H, W = image.shape
        img = image.detach().double()
        n = len(spots)
        data = torch.zeros(n, K, K, dtype=torch.float64)
        mask = torch.zeros(n, K, K, dtype=torch.bool)
        ar = torch.arange(K) - half
        for i, s in enumerate(spots):
            rows, cols = s.center_row + ar, s.center_col + ar
            okr, okc = (rows >= 0) & (rows < H), (cols >= 0) & (cols < W)
            sub = img[rows.clamp(0, H - 1)][:, cols.clamp(0, W - 1)]
            own = (ar.abs()[:, None] <= s.half) & (ar.abs()[None, :] <= s.half)
            data[i] = sub
            mask[i] = own & okr[:, None] & okc[None, :]
        cr = torch.tensor([s.center_row for s in spots], dtype=torch.float64)
        cc = torch.tensor([s.center_col for s in spots], dtype=torch.float64)
        return cls(data, mask, cr, cc, K)


@dataclass
class KernelModel:
    """The rendered-PSF model of the spot windows (see the module docstring)."""

    base: Lens
    names: tuple[str, ...]
    pitch: float
    axis: tuple[float, float]
    model: str
    spots: SpotData
    positions: Tensor | None  # [N, 2] (row, col) ideal points, or None
    centroids: Tensor  # [N, 2] measured (row, col)
    psf_kwargs: dict[str, Any] = field(default_factory=dict)

    def sensor_points(self, lens: Lens, delta: Tensor | None) -> tuple[Tensor, Tensor]:
        p = self.pitch
        ux, uy = source_points(lens, p, self.axis, self.positions, self.centroids)
        if delta is not None:
            ux, uy = ux + p * delta[:, 0], uy + p * delta[:, 1]
        return ux, uy

    def kernels(self, v: Tensor, delta: Tensor | None = None) -> Tensor:
        """``[N, K, K]`` unit-sum kernels about each window's centre pixel."""
        lens = lens_from_vector(self.base, self.names, v)
        ux, uy = self.sensor_points(lens, delta)
        p = self.pitch
        cx = (self.spots.center_cols - self.axis[1]) * p
        cy = (self.spots.center_rows - self.axis[0]) * p
        k = psf_kernel(
            lens,
            ux,
            uy,
            p,
            self.spots.size,
            model=self.model,
            center=(cx, cy),
            plane="sensor",
            dtype=torch.float64,
            **self.psf_kwargs,
        )
        return k

    def project(self, k: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Best flux a and background b per spot (weighted LSQ, closed form) and the model a·k + b."""
        d = self.spots.data
        w = weight
        s_w = w.sum((-1, -2))
        s_k = (w * k).sum((-1, -2))
        s_kk = (w * k * k).sum((-1, -2))
        s_d = (w * d).sum((-1, -2))
        s_kd = (w * k * d).sum((-1, -2))
        det = s_kk * s_w - s_k * s_k
        a = (s_kd * s_w - s_k * s_d) / det
        b = (s_kk * s_d - s_k * s_kd) / det
        return a, b, a[:, None, None] * k + b[:, None, None]

    def residuals(self, v: Tensor, delta: Tensor | None, weight: Tensor) -> Tensor:
        """Whitened residuals √w (d − a k − b), ``[N, K, K]`` (0 outside the windows)."""
        k = self.kernels(v, delta)
        _, _, m = self.project(k, weight)
        return torch.sqrt(weight) * (self.spots.data - m)


@dataclass
class RefineResult:
    """Outcome of :func:`refine_kernel_space`.

    Attributes
    ----------
    vector : Tensor [P]              fitted lens fields (``names`` order)
    delta : Tensor [N, 2] or None    sub-pixel offsets of the inferred positions (px)
    covariance : Tensor [P, P]       Fisher/Gauss–Newton covariance of ``vector``
    chi2, dof : float, int
    weight : Tensor [N, K, K]        final pixel weights (robust / variance)
    kernels : Tensor [N, K, K]       predicted unit-sum kernels
    flux, background : Tensor [N]
    spot_weight : Tensor [N]         per-spot robust weights
    shot_noise : float               fitted variance per unit signal (s)
    iterations : int                 LBFGS function evaluations
    seconds : float
    fisher : Tensor [P, P]           JᵀJ of the lens fields (nuisances marginalised)
    alternatives : list of (Δχ², Tensor [P])
        The other refined branches (short runs): their misfit above the optimum (final
        weights) and their lens fields.
    """

    vector: Tensor
    delta: Tensor | None
    covariance: Tensor
    chi2: float
    dof: int
    weight: Tensor
    kernels: Tensor
    flux: Tensor
    background: Tensor
    spot_weight: Tensor
    shot_noise: float
    iterations: int
    seconds: float
    fisher: Tensor
    alternatives: list[tuple[float, Tensor]] = field(default_factory=list)


def _whitening(normal: Tensor) -> Tensor:
    """T with Tᵀ H T ≈ I (eigen-decomposition, tiny eigenvalues floored)."""
    H = 0.5 * (normal + normal.T)
    s = torch.sqrt(torch.diagonal(H)).clamp_min(1e-300)
    Hn = H / torch.outer(s, s)
    lam, V = torch.linalg.eigh(Hn)
    lam = lam.clamp_min(float(lam.max()) * 1e-12 + 1e-300)
    return (V / torch.sqrt(lam)) / s[:, None]


def _lbfgs(
    model: KernelModel, v0: Tensor, T: Tensor, weight: Tensor, fit_delta: bool, delta0: Tensor | None, max_iter: int
) -> tuple[Tensor, Tensor | None, int]:
    z = torch.zeros(v0.numel(), dtype=torch.float64, requires_grad=True)
    params = [z]
    delta = None
    if fit_delta:
        delta = (
            torch.zeros(model.spots.data.shape[0], 2, dtype=torch.float64) if delta0 is None else delta0.clone()
        ).requires_grad_(True)
        params.append(delta)
    opt = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=max_iter,
        max_eval=max_iter,  # max_iter bounds the function evaluations, line searches included
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-12,
    )
    count = [0]
    scale: list[float] = []  # the loss is divided by its starting value: tolerances are relative

    def closure() -> Tensor:
        opt.zero_grad()
        count[0] += 1
        try:
            r = model.residuals(v0 + T @ z, delta, weight)
            loss = 0.5 * (r * r).sum()
        except ValueError:  # an invalid lens (e.g. a negative radius) on a trial step
            loss = (z * 0).sum() + 1e30
        if not scale:
            scale.append(max(float(loss.detach()), 1e-300))
        loss = loss / scale[0]
        loss.backward()
        return loss

    opt.step(closure)
    v = (v0 + T @ z).detach()
    return v, None if delta is None else delta.detach(), count[0]


def _noise_model(model: KernelModel, r_raw: Tensor, m: Tensor, noise: NoiseEstimate) -> tuple[Tensor, float]:
    """var = σ_bg² + s·max(m − b, 0): s from the regression of r² − σ_bg² on the signal."""
    mask = model.spots.mask
    sig = (m - m.amin(dim=(-1, -2), keepdim=True)).clamp_min(0.0)
    if noise.gain is not None:
        s = 1.0 / noise.gain
    else:
        x = sig[mask]
        y = r_raw[mask] ** 2 - noise.sigma**2
        s = float((x * y).sum() / (x * x).sum().clamp_min(1e-300)) if x.numel() else 0.0
        s = max(s, 0.0)
    return noise.sigma**2 + s * sig, s


def _robust_weights(model: KernelModel, r_raw: Tensor, var: Tensor) -> tuple[Tensor, Tensor]:
    mask = model.spots.mask
    z = r_raw / torch.sqrt(var)
    hub = torch.where(z.abs() > HUBER_C, HUBER_C / z.abs().clamp_min(1e-300), torch.ones_like(z))
    n_i = mask.sum((-1, -2)).clamp_min(1)
    chi_i = ((z * z) * mask).sum((-1, -2)) / n_i
    q = max(2.0, 2.0 * float(chi_i.median()))
    spot_w = torch.clamp(q / chi_i.clamp_min(1e-300), max=1.0)
    return hub * spot_w[:, None, None] * mask / var, spot_w


def _chi2(model: KernelModel, v: Tensor, weight: Tensor) -> float:
    try:
        with torch.no_grad():
            r = model.residuals(v, None, weight)
        return float((r * r).sum())
    except ValueError:
        return math.inf


def refine_kernel_space(
    model: KernelModel,
    starts: Sequence[tuple[Tensor, Tensor]],
    noise: NoiseEstimate,
    *,
    max_iter: int = 40,
    robust: bool = True,
    n_branches: int = 2,
    gn_steps: int = 3,
) -> RefineResult:
    """Minimise the robust kernel-space misfit from the moment-stage branches.

    Parameters
    ----------
    model : KernelModel
    starts : sequence of (v0 [P], normal [P, P])
        Moment-stage minima and their Gauss–Newton matrices (used for whitening). All are
        scored by the kernel-space misfit; the ``n_branches`` best get a short LBFGS run each,
        and the best of those is carried on.
    noise : NoiseEstimate
    max_iter : int
        LBFGS evaluations of the first pass: a quarter for each short branch run, the rest for
        the carried-on branch; the second, robust pass gets a quarter.
    robust : bool
        Re-weight (noise model, Huber, per-spot) and run a second pass.
    n_branches : int
    gn_steps : int
        Gauss–Newton polish steps at most (each costs one central-difference Jacobian).
    """
    t0 = time.perf_counter()
    fit_delta = model.positions is None
    mask = model.spots.mask
    var = torch.full_like(model.spots.data, noise.sigma**2)
    if noise.gain is not None:
        var = noise.variance((model.spots.data - noise.level).clamp_min(0.0))
    weight = mask / var
    spot_w = torch.ones(mask.shape[0], dtype=torch.float64)
    scored = sorted(((_chi2(model, v, weight), i) for i, (v, _) in enumerate(starts)), key=lambda e: e[0])
    n_eval = len(starts)
    short = max(max_iter // 4, 5)
    tried = []
    for chi, i in scored[: max(1, n_branches)]:
        if not math.isfinite(chi):
            continue
        v_i, normal_i = starts[i]
        T_i = _whitening(normal_i)
        v, delta, n = _lbfgs(model, v_i, T_i, weight, fit_delta, None, short if n_branches > 1 else max_iter)
        n_eval += n
        with torch.no_grad():
            r = model.residuals(v, delta, weight)
        tried.append((float((r * r).sum()), v, delta, T_i))
    if not tried:
        raise ValueError("no moment-stage branch gives a valid lens for the kernel-space fit")
    tried.sort(key=lambda e: e[0])
    _, v, delta, T = tried[0]
    if n_branches > 1:
        v, delta, n = _lbfgs(model, v, T, weight, fit_delta, delta, max_iter - short)
        n_eval += n
    shot = 0.0 if noise.gain is None else 1.0 / noise.gain
    if robust:
        with torch.no_grad():
            k = model.kernels(v, delta)
            _, _, m = model.project(k, weight)
            r_raw = (model.spots.data - m) * mask
            var, shot = _noise_model(model, r_raw, m, noise)
            weight, spot_w = _robust_weights(model, r_raw, var)
        v, delta, n2 = _lbfgs(model, v, T, weight, fit_delta, delta, max(max_iter // 4, 5))
        n_eval += n2

    # Gauss–Newton polish and Fisher covariance (forward-mode Jacobian; δ columns by colouring).
    P = v.numel()
    N = mask.shape[0]
    nd = 2 if fit_delta else 0

    def resid_flat(theta: Tensor) -> Tensor:
        d = None
        if fit_delta:
            assert delta is not None
            d = delta + torch.stack(
                (theta[P] * torch.ones(N, dtype=theta.dtype), theta[P + 1] * torch.ones(N, dtype=theta.dtype)), -1
            )
        return model.residuals(theta[:P], d, weight)[mask]

    def jacobian(v: Tensor) -> tuple[Tensor, Tensor]:
        theta = torch.cat((v, torch.zeros(nd, dtype=torch.float64)))
        steps = torch.cat(
            (difference_steps(v, model.base, model.names, model.pitch), torch.full((nd,), 1e-5, dtype=torch.float64))
        )
        with torch.no_grad():
            r = resid_flat(theta)
            cols = [
                (resid_flat(theta + steps[i] * e) - resid_flat(theta - steps[i] * e)) / (2 * steps[i])
                for i, e in enumerate(torch.eye(P + nd, dtype=torch.float64))
            ]
        J_lens = torch.stack(cols[:P], 1)
        if not fit_delta:
            return r, J_lens
        # One pair of evaluations per offset direction: each spot's pixels depend on its own δ only.
        J_d = torch.stack(cols[P:], 1)
        spot_of_row = torch.arange(N)[:, None, None].expand(mask.shape)[mask]
        Jd_full = torch.zeros(r.numel(), 2 * N, dtype=torch.float64)
        rows = torch.arange(r.numel())
        Jd_full[rows, 2 * spot_of_row] = J_d[:, 0]
        Jd_full[rows, 2 * spot_of_row + 1] = J_d[:, 1]
        return r, torch.cat((J_lens, Jd_full), dim=1)

    r, J = jacobian(v)
    chi2 = float(r @ r)
    for _ in range(gn_steps):
        H = J.T @ J
        g = J.T @ r
        s = torch.sqrt(torch.diagonal(H)).clamp_min(1e-300)
        try:
            step = -torch.linalg.lstsq(H / torch.outer(s, s), (g / s)[:, None], rcond=1e-13).solution[:, 0] / s
            v_new = v + step[:P]
            d_new = None if not fit_delta else delta + step[P:].reshape(N, 2)
            r_new = model.residuals(v_new, d_new, weight)[mask].detach()
        except (RuntimeError, ValueError):
            break
        chi_new = float(r_new @ r_new)
        if not chi_new < chi2:
            break
        gain = (chi2 - chi_new) / max(chi2, 1e-300)
        v, delta, chi2 = v_new, d_new, chi_new
        r, J = jacobian(v)
        if gain < 1e-10:
            break
    H = J.T @ J
    dof = int(mask.sum()) - P - 2 * N - (2 * N if fit_delta else 0)
    scale = chi2 / dof if dof > 0 else float("nan")
    Hinv = torch.linalg.pinv(H, hermitian=True, rtol=1e-14)
    cov = scale * Hinv[:P, :P]
    fisher = torch.linalg.pinv(Hinv[:P, :P], hermitian=True, rtol=1e-14)
    alternatives = []
    for _, v_alt, d_alt, T_alt in tried[1:]:
        try:
            with torch.no_grad():
                r_alt = model.residuals(v_alt, d_alt, weight)[mask]
            d_chi = float(r_alt @ r_alt) - chi2
            if d_chi < 100 * max(scale, 1e-300):  # a close competitor: polish it under the final weights
                v_alt, d_alt, n = _lbfgs(model, v_alt, T_alt, weight, fit_delta, d_alt, short)
                n_eval += n
                with torch.no_grad():
                    r_alt = model.residuals(v_alt, d_alt, weight)[mask]
                d_chi = float(r_alt @ r_alt) - chi2
            alternatives.append((d_chi, v_alt))
        except ValueError:
            continue
    with torch.no_grad():
        k = model.kernels(v, delta)
        a, b, _ = model.project(k, weight)
    return RefineResult(
        v,
        delta,
        cov,
        chi2,
        dof,
        weight,
        k.detach(),
        a.detach(),
        b.detach(),
        spot_w,
        shot,
        n_eval,
        time.perf_counter() - t0,
        fisher,
        alternatives,
    )
