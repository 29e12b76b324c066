"""The linear start of a calibration: weighted least squares on the moment constants, and back to B..F.

In the sensor-plane form of the corrected Eq. 4–10 (``docs/model.md`` §4, ``svblur.optics.moments``)
the central moments of the PSF at the field slope θ = M u/Z2 are *linear* in ten constants
K1…K10 (K_k = S_k (Z1/M)^n, finite at Z1 = ±inf)::

    μ20 = K1 + K2 θx² + K3 |θ|² + K4 (θx⁴ + θx²θy²) + K5 |θ|⁴        (μ11, μ02 alike)
    μ30 = K6 (3θx⁵ − 3θxθy⁴) + K7 (3θx³θy² + 3θxθy⁴) + K8 θx³ + 3K9 θxθy² + 3K10 θx   (…)

so with the spots' measured moments d_i and their covariances C_i the weighted linear least
squares ``min Σ_i (A_i K − d_i)ᵀ C_i⁻¹ (A_i K − d_i)`` gives K̂, its covariance (ΣAᵀC⁻¹A)⁻¹ and a
χ² that says whether the data follow the model's polynomial form at all. The map K → (B, C, D, F)
is inverted in closed form up to discrete branches (the signs of D and F, the roots of the
quadratics in B and C)::

    D = ±2√K5/(|a|R),   C² + CD = K4/(a²R²),   B²Z2²R⁶/(8M²) + B t Z2 R⁴/3 + t²M²R²/4 = K1,
    F² = 3(K2 − C Z2 t R²)/(a²R⁴) − 2BC,   F = K10/g(B)   (a = Z2/M, t = 1 − Z2/Z1)

and every branch is polished by Levenberg–Marquardt on the same weighted moment misfit, now
as a function of the lens fields (which, for a fixed geometry, equals the K-space misfit
‖K(B..F) − K̂‖²_{ΣAᵀC⁻¹A} up to a constant). The best branch starts the kernel-space
refinement; branches that fit as well are reported as ambiguities.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..optics import Lens, psf_moments
from .params import difference_steps, forward_jacobian, lens_from_vector, source_points, vector_from_lens

__all__ = [
    "slope_design",
    "LinearFit",
    "fit_slope_constants",
    "constants_to_candidates",
    "MomentModel",
    "levenberg_marquardt",
    "MomentFitResult",
    "fit_moments",
]

_SECOND = slice(0, 3)


def slope_design(tx: Tensor, ty: Tensor) -> Tensor:
    """``[N, 7, 10]`` design matrix: (μ20, μ11, μ02, μ30, μ21, μ12, μ03) = A · (K1…K10)."""
    x, y = tx.double(), ty.double()
    z = torch.zeros_like(x)
    one = torch.ones_like(x)
    x2, y2 = x * x, y * y
    rr = x2 + y2
    x3, y3, x4, y4 = x2 * x, y2 * y, x2 * x2, y2 * y2
    x5, y5 = x4 * x, y4 * y
    rows = [
        [one, x2, rr, x4 + x2 * y2, rr * rr, z, z, z, z, z],
        [z, x * y, z, x3 * y + x * y3, z, z, z, z, z, z],
        [one, y2, rr, y4 + x2 * y2, rr * rr, z, z, z, z, z],
        [z, z, z, z, z, 3 * x5 - 3 * x * y4, 3 * x3 * y2 + 3 * x * y4, x3, 3 * x * y2, 3 * x],
        [z, z, z, z, z, 5 * x4 * y + 4 * x2 * y3 - y5, y5 - 2 * x4 * y - x2 * y3, x2 * y, y3 - 2 * x2 * y, y],
        [z, z, z, z, z, 5 * x * y4 + 4 * x3 * y2 - x5, x5 - 2 * x * y4 - x3 * y2, x * y2, x3 - 2 * x * y2, x],
        [z, z, z, z, z, 3 * y5 - 3 * x4 * y, 3 * x2 * y3 + 3 * x4 * y, y3, 3 * x2 * y, 3 * y],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


@dataclass(frozen=True)
class LinearFit:
    """Result of the weighted linear fit of the moment constants.

    Attributes
    ----------
    constants : Tensor [10]
        K̂1…K̂10 (mm², mm³; the third-moment ones are 0 when not fitted).
    covariance : Tensor [10, 10]
    chi2 : float
    dof : int
    rank : int
        Rank of the weighted design (10, or 5 without third moments, when the spots cover the
        field well enough).
    used_third : bool
    """

    constants: Tensor
    covariance: Tensor
    chi2: float
    dof: int
    rank: int
    used_third: bool

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")


def _whiten(cov: Tensor) -> Tensor:
    """Per-spot inverse Cholesky factors ``[N, m, m]`` (jitter relative to the diagonal)."""
    m = cov.shape[-1]
    d = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(1e-300)
    jitter = 1e-10 * d.max(dim=-1).values[..., None, None] * torch.eye(m, dtype=cov.dtype)
    L = torch.linalg.cholesky(cov + jitter)
    return torch.linalg.inv(L)


def fit_slope_constants(tx: Tensor, ty: Tensor, data: Tensor, cov: Tensor, *, use_third: bool) -> LinearFit:
    """Weighted linear least squares for K1…K10 (or K1…K5) from per-spot moments (mm units).

    Parameters
    ----------
    tx, ty : Tensor [N]
        Field slopes θ of the spots.
    data : Tensor [N, 7]
        Measured (μ20, μ11, μ02, μ30, μ21, μ12, μ03), with the model's pixel-integration
        variance already subtracted from μ20, μ02.
    cov : Tensor [N, 7, 7]
        Their covariances.
    use_third : bool
        Fit the third-moment constants K6…K10 too.
    """
    A = slope_design(tx, ty)
    rows = slice(0, 7) if use_third else _SECOND
    ncon = 10 if use_third else 5
    A = A[:, rows, :ncon]
    d = data[:, rows]
    Wh = _whiten(cov[:, rows, rows])
    At = (Wh @ A).reshape(-1, ncon)
    dt = (Wh @ d[..., None]).reshape(-1)
    scale = At.norm(dim=0).clamp_min(1e-300)
    sol = torch.linalg.lstsq(At / scale, dt[:, None], rcond=1e-12)
    K = sol.solution[:, 0] / scale
    rank = int(torch.linalg.matrix_rank(At / scale, rtol=1e-10))
    N = At / scale
    cov_k = torch.linalg.pinv(N.T @ N, hermitian=True, rtol=1e-12) / torch.outer(scale, scale)
    res = At @ K - dt
    full_K = torch.zeros(10, dtype=torch.float64)
    full_K[:ncon] = K
    full_cov = torch.zeros(10, 10, dtype=torch.float64)
    full_cov[:ncon, :ncon] = cov_k
    return LinearFit(full_K, full_cov, float(res @ res), int(At.shape[0] - rank), rank, use_third)


def _roots(a: float, b: float, c: float) -> list[float]:
    """Real roots of a x² + b x + c (the vertex when they are complex; the linear root if a = 0)."""
    if abs(a) < 1e-300:
        return [-c / b] if abs(b) > 1e-300 else [0.0]
    disc = b * b - 4 * a * c
    if disc < 0:
        return [-b / (2 * a)]
    s = math.sqrt(disc)
    return [(-b + s) / (2 * a), (-b - s) / (2 * a)]


def constants_to_candidates(K: Tensor, base: Lens, names: Sequence[str], *, use_third: bool) -> list[Tensor]:
    """Closed-form lens vectors (fitted ``names``) reproducing K̂, one per discrete branch.

    Fields not fitted keep ``base``'s values; E keeps its base value (the moments carry no E).
    """
    k = [float(v) for v in K]
    M = float(base.pupil_magnification)
    Z2 = float(base.z2)
    R = float(base.aperture_radius)
    t = float(1.0 - base.ratio)
    a = Z2 / M
    fixed = {n: float(getattr(base, n)) for n in ("B", "C", "D", "E", "F")}
    Ds = (
        [math.copysign(2 * math.sqrt(max(k[4], 0.0)) / (abs(a) * R), s) for s in (1.0, -1.0)]
        if "D" in names
        else [fixed["D"]]
    )
    cands: list[dict[str, float]] = []
    for D in Ds:
        q = k[3] / (a * a * R * R)
        Cs = _roots(1.0, D, -q) if "C" in names else [fixed["C"]]
        for C in Cs:
            Bs = (
                _roots(Z2 * Z2 * R**6 / (8 * M * M), t * Z2 * R**4 / 3, t * t * M * M * R * R / 4 - k[0])
                if "B" in names
                else [fixed["B"]]
            )
            for B in Bs:
                Fs = [fixed["F"]]
                if "F" in names:
                    f2a = 3 * (k[1] - C * Z2 * t * R * R) / (a * a * R**4) - 2 * B * C
                    f2b = 6 * (k[2] - 0.5 * D * Z2 * t * R * R) / (a * a * R**4) - 2 * B * D
                    f_abs = math.sqrt(max(0.5 * (f2a + f2b), 0.0))
                    Fs = [f_abs, -f_abs]
                    if use_third:
                        g = (
                            -M * R**4 * t * t * Z2 / 6
                            - 7 * B * R**6 * t * Z2 * Z2 / (24 * M)
                            - B * B * R**8 * Z2**3 / (8 * M**3)
                        )
                        if abs(g) > 1e-300:
                            Fs.append(k[9] / g)
                for F in Fs:
                    cands.append(dict(B=B, C=C, D=D, E=fixed["E"], F=F))
    out: list[Tensor] = []
    for c in cands:
        v = torch.tensor([c[n] if n in c else float(getattr(base, n)) for n in names], dtype=torch.float64)
        if bool(torch.isfinite(v).all()) and not any(bool(torch.allclose(v, o, rtol=1e-9, atol=1e-14)) for o in out):
            out.append(v)
    return out


@dataclass
class MomentModel:
    """The weighted moment misfit of a lens over the measured spots (closed-form moments).

    Attributes
    ----------
    base : Lens
        Values of the fields that are not fitted.
    names : tuple of str
        Fitted fields.
    pitch : float
        Pixel pitch (mm).
    axis : (row, col)
    centroids : Tensor [N, 2]
        Measured centroids (row, col).
    positions : Tensor [N, 2] or None
        Known ideal (undistorted) image points (row, col); None: inferred from the centroids.
    data : Tensor [N, 9]
        Measured moments (``spots.MOMENT_NAMES`` order, px units).
    whiten : Tensor [N, m, m]
        Inverse Cholesky factors of the used rows' covariance.
    rows : list of int
        The rows of the nine used (centroid only with positions; third moments only for
        models with third moments).
    extra_var : Tensor [N]
        The PSF model's pixel-integration variance (px²) added to μ20 and μ02.
    """

    base: Lens
    names: tuple[str, ...]
    pitch: float
    axis: tuple[float, float]
    centroids: Tensor
    positions: Tensor | None
    data: Tensor
    whiten: Tensor
    rows: list[int]
    extra_var: Tensor

    @classmethod
    def build(
        cls,
        base: Lens,
        names: Sequence[str],
        pitch: float,
        axis: tuple[float, float],
        data: Tensor,
        cov: Tensor,
        positions: Tensor | None,
        use_third: bool,
        extra_var: Tensor,
    ) -> MomentModel:
        rows = ([0, 1] if positions is not None else []) + [2, 3, 4] + ([5, 6, 7, 8] if use_third else [])
        idx = torch.tensor(rows)
        Wh = _whiten(cov[:, idx][:, :, idx])
        return cls(base, tuple(names), pitch, axis, data[:, [1, 0]].clone(), positions, data, Wh, rows, extra_var)

    def lens(self, v: Tensor) -> Lens:
        """The lens at ``v`` ``[P]``, or a batch ``(B, 1)`` of lenses for ``v`` ``[B, P]``."""
        if v.ndim == 2:
            return self.base.replace(**{n: v[:, i, None] for i, n in enumerate(self.names)})
        return lens_from_vector(self.base, self.names, v)

    def sensor_points(self, lens: Lens) -> tuple[Tensor, Tensor]:
        """Paraxial sensor points u (mm) of the spots: the given positions, or the centroids
        mapped back through the centroid law u = c/(1 − F R² − E|θ|²) (fixed point)."""
        return source_points(lens, self.pitch, self.axis, self.positions, self.centroids)

    def predict(self, v: Tensor) -> Tensor:
        """``[N, 9]`` (or ``[B, N, 9]``) predicted measured moments (px units, pixel integration included)."""
        lens = self.lens(v)
        ux, uy = self.sensor_points(lens)
        m = psf_moments(lens, ux, uy, plane="sensor")
        p = self.pitch
        ev = self.extra_var
        return torch.stack(
            [
                m.mean_x / p + self.axis[1],
                m.mean_y / p + self.axis[0],
                m.mu20 / p**2 + ev,
                m.mu11 / p**2,
                m.mu02 / p**2 + ev,
                m.mu30 / p**3,
                m.mu21 / p**3,
                m.mu12 / p**3,
                m.mu03 / p**3,
            ],
            dim=-1,
        )

    def residual(self, v: Tensor) -> Tensor:
        """Whitened residuals of the used rows, flattened (``[B, n]`` for a batch ``v`` ``[B, P]``)."""
        diff = (self.predict(v) - self.data)[..., self.rows]
        out = (self.whiten @ diff[..., None])[..., 0]
        return out.reshape(v.shape[0], -1) if v.ndim == 2 else out.reshape(-1)

    def jacobian(self, v: Tensor) -> Tensor:
        """Central-difference Jacobian of :meth:`residual`, all columns in one batched evaluation."""
        h = difference_steps(v, self.base, self.names, self.pitch)
        P = v.numel()
        E = torch.diag(h)
        batch = torch.cat((v + E, v - E), 0)
        r = self.residual(batch)
        return ((r[:P] - r[P:]) / (2 * h[:, None])).T


def levenberg_marquardt(
    fn: Callable[[Tensor], Tensor],
    v0: Tensor,
    *,
    n_iter: int = 60,
    tol: float = 1e-13,
    jacobian: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, float, Tensor]:
    """Minimise ‖fn(v)‖² by Levenberg–Marquardt (Marquardt's diagonal scaling).

    ``jacobian(v)`` gives ∂fn/∂v (default: forward-mode AD). Returns the minimiser, the final
    ‖r‖² and the Gauss–Newton matrix JᵀJ there. Points where ``fn`` raises ``ValueError`` (an
    invalid lens) are treated as infinitely bad.
    """
    jac = jacobian if jacobian is not None else (lambda w: forward_jacobian(fn, w))
    v = v0.clone()
    r = fn(v)
    chi = float(r @ r)
    lam = 1e-3
    rel = 1.0
    J = jac(v)
    for _ in range(n_iter):
        g = J.T @ r
        H = J.T @ J
        s = torch.sqrt(torch.diagonal(H)).clamp_min(1e-300)
        Hn, gn = H / torch.outer(s, s), g / s
        improved = False
        while lam < 1e12:
            step = -torch.linalg.solve(Hn + lam * torch.eye(len(v), dtype=torch.float64), gn) / s
            v_new = v + step
            try:
                r_new = fn(v_new)
                chi_new = float(r_new @ r_new)
            except ValueError:
                chi_new = math.inf
            if math.isfinite(chi_new) and chi_new <= chi:
                improved = True
                rel = (chi - chi_new) / max(chi, 1e-300)
                v, r, chi = v_new, r_new, chi_new
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved:
            break
        J = jac(v)
        if rel < tol or chi == 0.0:
            break
    return v, chi, J.T @ J


@dataclass(frozen=True)
class MomentFitResult:
    """Polished branches of the moment-space fit, best first: (vector, χ², JᵀJ) each."""

    vectors: list[Tensor]
    chi2: list[float]
    normal: list[Tensor]

    @property
    def best(self) -> Tensor:
        return self.vectors[0]


def fit_moments(model: MomentModel, starts: Sequence[Tensor], *, n_iter: int = 60) -> MomentFitResult:
    """Polish each start by Levenberg–Marquardt on the moment misfit; distinct minima, best first."""
    found: list[tuple[float, Tensor, Tensor]] = []
    for v0 in starts:
        try:
            model.residual(v0)
        except ValueError:
            continue
        v, chi, H = levenberg_marquardt(model.residual, v0, n_iter=n_iter, jacobian=model.jacobian)
        if not math.isfinite(chi):
            continue
        if any(bool(torch.allclose(v, w, rtol=1e-6, atol=1e-12)) for _, w, _ in found):
            continue
        found.append((chi, v, H))
    if not found:
        raise ValueError("no starting lens gives valid moments (check z1, z2, aperture_radius, pupil_magnification)")
    found.sort(key=lambda e: e[0])
    return MomentFitResult([e[1] for e in found], [e[0] for e in found], [e[2] for e in found])


def start_vector(base: Lens, names: Sequence[str]) -> Tensor:
    """The base lens's own values of the fitted fields (a start that is always tried too)."""
    return vector_from_lens(base, names)
