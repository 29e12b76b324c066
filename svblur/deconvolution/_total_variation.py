"""Least squares plus total variation: monotone FISTA with a warm-started FGP prox, or Chambolle–Pock."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import check_choice, check_positive_int, require_finite_float
from ._differences import div, grad, tv_per_sample
from ._problem import (
    Callback,
    DeconvolutionResult,
    Operator,
    _bdot,
    _bmax,
    _bnorm,
    _check_callback,
    _check_sigma,
    _check_tol,
    _check_weight,
    _check_x0,
    _col,
    _Data,
    _discrepancy_search,
    _Monitor,
    _prepare_data,
    _resolve_op_norm,
    _safe_div,
    _scalar,
    _sigma_per_sample,
)

__all__ = ["total_variation"]

# Empirical default weight, calibrated by scripts/bench_deconv.py (docs/deconvolution.md):
# total_variation uses lambda = _TV_WEIGHT_PER_SIGMA * sigma (sigma given or estimated).
_TV_WEIGHT_PER_SIGMA = 0.1
_TV_WEIGHT_FLOOR = 1e-4


def _project_unit_ball(px: Tensor, py: Tensor, radius: Tensor | float = 1.0) -> tuple[Tensor, Tensor]:
    """Pointwise projection of (px, py) onto {|p|_2 <= radius}."""
    scale = torch.clamp(torch.sqrt(px * px + py * py) / radius, min=1.0)
    return px / scale, py / scale


def _project_box(x: Tensor, lower: float | None, upper: float | None) -> Tensor:
    if lower is None and upper is None:
        return x
    return x.clamp(min=lower, max=upper)


def _tv_prox(
    v: Tensor,
    mu: Tensor,
    lower: float | None,
    upper: float | None,
    dual: tuple[Tensor, Tensor],
    n_inner: int,
) -> tuple[Tensor, tuple[Tensor, Tensor]]:
    r"""FGP (Beck & Teboulle 2009): :math:`\arg\min_{x \in C} \tfrac12\|x-v\|^2 + \mu\,\mathrm{TV}(x)`.

    Accelerated projected gradient on the dual :math:`\{|p_i| \le 1\}` with step
    :math:`1/(8\mu)` (:math:`\|\nabla\|^2 \le 8`); the primal is
    :math:`x = P_C(v + \mu\,\mathrm{div}\,p)`. ``dual`` warm-starts it (the outer solver keeps
    it from one iteration to the next, so a few inner steps suffice).
    """
    mu4 = _col(mu) if mu.ndim == 1 else mu
    step = _safe_div(torch.ones_like(mu4), 8.0 * mu4)
    px, py = dual
    rx, ry = px, py
    t = 1.0
    for _ in range(n_inner):
        x = _project_box(v + mu4 * div(rx, ry), lower, upper)
        gx, gy = grad(x)
        qx, qy = _project_unit_ball(rx + step * gx, ry + step * gy)
        t_next = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
        w = (t - 1.0) / t_next
        rx, ry = qx + w * (qx - px), qy + w * (qy - py)
        px, py, t = qx, qy, t_next
    x = _project_box(v + mu4 * div(px, py), lower, upper)
    return x, (px, py)


def _check_bounds(bounds: object) -> tuple[float | None, float | None]:
    if bounds is None:
        return None, None
    if not isinstance(bounds, (tuple, list)) or len(bounds) != 2:
        raise TypeError(f"bounds must be None or a pair (lower, upper) of numbers or None, got {bounds!r}")
    lo = None if bounds[0] is None else require_finite_float("bounds[0]", bounds[0])
    hi = None if bounds[1] is None else require_finite_float("bounds[1]", bounds[1])
    if lo is not None and hi is not None and lo >= hi:
        raise ValueError(f"bounds must satisfy lower < upper, got {bounds!r}")
    return lo, hi


def total_variation(
    y: Tensor,
    op: Operator,
    *,
    weight: float | None = None,
    n_iter: int = 100,
    tol: float = 1e-4,
    algorithm: str = "fista",
    bounds: tuple[float | None, float | None] | None = (0.0, None),
    noise_sigma: float | None = None,
    n_inner: int = 10,
    op_norm: float | None = None,
    x0: Tensor | None = None,
    callback: Callback | None = None,
) -> DeconvolutionResult:
    r"""Edge-preserving deconvolution for Gaussian noise: least squares plus total variation.

    .. math::

        \min_{x \in C}\; \tfrac12\|Ax - y\|_2^2 + \lambda\,\mathrm{TV}(x), \qquad
        \mathrm{TV}(x) = \sum_i \|(\nabla x)_i\|_2,\quad C = \{l \le x \le u\},

    isotropic TV with forward differences and a Neumann boundary, :math:`C` from ``bounds``
    (default :math:`x \ge 0`).

    ``algorithm="fista"`` (default): monotone FISTA (MFISTA, Beck & Teboulle 2009) with
    step :math:`1/L`, :math:`L = \|A\|_2^2`; each step's proximal map of
    :math:`\lambda\mathrm{TV} + \iota_C` is solved by ``n_inner`` FGP iterations warm-started
    from the previous step's dual variable. Per iteration it applies the operator exactly
    twice (one forward, one adjoint: the forward image of the extrapolated point is
    combined linearly from stored ones), and the objective is evaluated exactly, which is
    what makes the monotone variant free. It converges as :math:`O(1/k^2)` in objective,
    the cheap inner TV steps doing the work the expensive blur would otherwise do.

    ``algorithm="pdhg"``: Chambolle--Pock on :math:`K = [A; \nabla]` with
    :math:`F(Ax, \nabla x) = \tfrac12\|Ax - y\|^2 + \lambda\|\nabla x\|_{2,1}`,
    :math:`G = \iota_C`, steps :math:`\tau\sigma = 0.99^2/(L + 8)` with the ratio
    :math:`\tau/\sigma = 0.4\,\overline{|y|}/\lambda` (clipped to [1, 300]²),
    over-relaxation 1. Also two operator applications per iteration, but only :math:`O(1/k)`:
    on the test problems it needs about 4-10x more iterations than FISTA for the same
    objective. Kept as a reference and for callers who want a method without inner solves.
    See docs/deconvolution.md for the measured comparison.

    Weight rule (``weight=None``): :math:`\lambda = 0.1\,\sigma` (floored at 1e-4), with
    :math:`\sigma` = ``noise_sigma`` or the MAD estimate (:func:`estimate_noise_sigma`),
    calibrated on the benchmark images (docs/deconvolution.md); ``weight="discrepancy"``
    instead searches :math:`\lambda` with :math:`\|Ax_\lambda - y\| = \sigma\sqrt N` (8 solves
    of ``n_iter // 2`` iterations plus the final solve).

    Parameters
    ----------
    y : Tensor
        Blurred data, HW/CHW/BCHW, finite (any sign).
    op : operator
        ``op(x)`` and ``op.adjoint(y)``, or a ``(forward, adjoint)`` pair.
    weight : float, "discrepancy" or None
        :math:`\lambda \ge 0` in the intensity units of ``y``.
    n_iter : int
        Maximum (outer) iterations (default 100).
    tol : float
        Stop when the relative step :math:`\|x_{k+1} - x_k\|/\|x_{k+1}\|` (FISTA: of the
        proximal-gradient step) is below ``tol`` for every sample.
    algorithm : {"fista", "pdhg"}
    bounds : (lower, upper) or None
        Box constraint; ``None`` entries are unbounded; ``None`` for no constraint.
    noise_sigma : float, optional
        Noise standard deviation of ``y`` (> 0), for the weight rule.
    n_inner : int
        FGP iterations per FISTA step (default 10).
    op_norm : float, optional
        :math:`\|A\|_2` if known; default by power iteration (about 2x15 operator calls).
    x0 : Tensor, optional
        Start (default :math:`y` when the operator keeps the shape, else :math:`A^\top y`),
        projected onto :math:`C`.
    callback : callable, optional
        ``callback(k, x_k, info)``; returning True stops.

    Returns
    -------
    DeconvolutionResult
        ``history["objective"]`` is the objective above (FISTA: non-increasing).

    Raises
    ------
    TypeError, ValueError
        As :func:`richardson_lucy`, plus ``weight < 0``, an unknown ``algorithm``,
        ``n_inner < 1``, ``op_norm <= 0`` and ``bounds`` with ``lower >= upper``.
    """
    n_iter = check_positive_int("n_iter", n_iter)
    n_inner = check_positive_int("n_inner", n_inner)
    tol = _check_tol(tol)
    algorithm = check_choice("algorithm", algorithm, ("fista", "pdhg"))
    lower, upper = _check_bounds(bounds)
    sigma = _check_sigma(noise_sigma)
    search = isinstance(weight, str)
    if search:
        check_choice("weight", weight, ("discrepancy",))
    elif weight is not None:
        weight = _check_weight("weight", weight)
    _check_callback(callback)
    data = _prepare_data(y, op, allow_negative=True)
    Y, A, aty = data.Y, data.A, data.aty
    x_start = _check_x0(x0, aty.shape, Y, nonnegative=False)
    L = _resolve_op_norm(op_norm, A, aty) ** 2
    params: dict[str, Any] = {"algorithm": algorithm, "n_iter": n_iter, "tol": tol, "bounds": (lower, upper),
                              "n_inner": n_inner, "op_norm": math.sqrt(L)}
    if x_start is None:
        x_start = Y.clone() if tuple(aty.shape) == tuple(Y.shape) else aty / L
    x_start = _project_box(x_start, lower, upper)
    run = _tv_fista if algorithm == "fista" else _tv_pdhg
    if weight is None or search:
        sig, source = _sigma_per_sample(sigma, Y)
        if search:
            target = sig * math.sqrt(Y[0].numel())

            def solve(lam: Tensor, start: Tensor | None) -> Tensor:
                s = start if start is not None else x_start
                inner = _Monitor(data, max(1, n_iter // 2), tol, record=False)
                return run(_TVProblem(data, lam, L, lower, upper, n_inner), s, inner)

            lam, _ = _discrepancy_search(solve, A, Y, target, 1e-5, 1.0, 8)
            params.update(weight_rule="discrepancy")
        else:
            lam = (_TV_WEIGHT_PER_SIGMA * sig).clamp_min(_TV_WEIGHT_FLOOR)
            params.update(weight_rule=f"{_TV_WEIGHT_PER_SIGMA:g} * noise_sigma")
        params.update(noise_sigma=sig.tolist(), noise_sigma_source=source)
    else:
        lam = torch.full((Y.shape[0],), weight, dtype=Y.dtype, device=Y.device)
        params.update(weight_rule="given", noise_sigma=sigma)
    mon = _Monitor(data, n_iter, tol, callback)
    x = run(_TVProblem(data, lam, L, lower, upper, n_inner), x_start, mon)
    params.update(weight=lam.tolist())
    return mon.result(x, "total_variation", params)


class _TVProblem(NamedTuple):
    """min_{l ≤ x ≤ u} ½‖Ax − y‖² + λ TV(x), with L = ‖A‖² and the inner FGP steps of FISTA."""

    data: _Data
    lam: Tensor
    L: float
    lower: float | None
    upper: float | None
    n_inner: int


def _tv_objective(Ax: Tensor, Y: Tensor, x: Tensor, lam: Tensor) -> Tensor:
    d = Ax - Y
    return 0.5 * _bdot(d, d) + lam * tv_per_sample(x)


def _tv_fista(prob: _TVProblem, x: Tensor, mon: _Monitor) -> Tensor:
    """MFISTA (Beck & Teboulle 2009, monotone) with warm-started FGP prox steps."""
    A, Y = prob.data.A, prob.data.Y
    lam, L, lower, upper, n_inner = prob.lam, prob.L, prob.lower, prob.upper, prob.n_inner
    tiny = torch.finfo(Y.dtype).tiny
    y_norm = _bnorm(Y).clamp_min(tiny)
    mu = lam / L
    Ax = A(x)
    F_x = _tv_objective(Ax, Y, x, lam)
    z_pt, Az_pt = x, Ax  # extrapolated point and its image
    dual = (torch.zeros_like(x), torch.zeros_like(x))
    t = 1.0
    for k in range(mon.n_iter):
        grad = A.adjoint(Az_pt - Y)
        u, dual = _tv_prox(z_pt - grad / L, mu, lower, upper, dual, n_inner)
        Au = A(u)
        F_u = _tv_objective(Au, Y, u, lam)
        change = _safe_div(_bnorm(u - z_pt), _bnorm(u))
        accept = _col(F_u <= F_x)
        x_new = torch.where(accept, u, x)
        Ax_new = torch.where(accept, Au, Ax)
        F_new = torch.where(F_u <= F_x, F_u, F_x)
        t_next = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
        a, b = t / t_next, (t - 1.0) / t_next
        # y_{k+1} = x_k + (t_k/t_{k+1})(z_k - x_k) + ((t_k - 1)/t_{k+1})(x_k - x_{k-1}); A y by linearity
        z_pt = x_new + a * (u - x_new) + b * (x_new - x)
        Az_pt = Ax_new + a * (Au - Ax_new) + b * (Ax_new - Ax)
        x, Ax, F_x, t = x_new, Ax_new, F_new, t_next
        if not (torch.isfinite(x).all() and torch.isfinite(Az_pt).all()):
            raise FloatingPointError(
                "total_variation produced a non-finite iterate; the operator returned non-finite values")
        if mon.update(k, x, _bmax(change), _tv_info(Ax, Y, y_norm, F_x, change)):
            break
    return x


def _tv_info(Ax: Tensor, Y: Tensor, y_norm: Tensor, objective: Tensor, change: Tensor) -> Callable[[], dict[str,
                                                                                                            float]]:
    return lambda: {"residual": _bmax(_bnorm(Ax - Y) / y_norm), "objective": _scalar(objective.sum()),
                    "change": _bmax(change)}


def _tv_pdhg(prob: _TVProblem, x: Tensor, mon: _Monitor) -> Tensor:
    """Chambolle-Pock (2011) on K = [A; grad], G = indicator of the box."""
    A, Y = prob.data.A, prob.data.Y
    lam, L, lower, upper = prob.lam, prob.L, prob.lower, prob.upper
    tiny = torch.finfo(Y.dtype).tiny
    y_norm = _bnorm(Y).clamp_min(tiny)
    # tau * sig * ||K||^2 < 1 with ||K||^2 <= L + 8. Their ratio balances the primal scale
    # (~ the intensity) against the dual scale (~ lam): measured best ratio ~ sqrt(0.4 mean|y| / lam)
    # over lam = 2e-5 .. 2e-2 (docs/deconvolution.md); it changes the speed, not the limit.
    scale = 0.4 * _scalar(Y.abs().mean()) / max(_scalar(lam.min()), 1e-12)
    ratio = min(max(math.sqrt(scale), 1.0), 300.0)
    tau = ratio * 0.99 / math.sqrt(L + 8.0)  # primal step
    sig = 0.99 / (ratio * math.sqrt(L + 8.0))  # dual step
    lam4 = _col(lam)
    Ax = A(x)
    q = torch.zeros_like(Y)  # dual of the data term
    px, py = torch.zeros_like(x), torch.zeros_like(x)
    x_bar, Ax_bar = x, Ax
    for k in range(mon.n_iter):
        # dual: prox of sigma F1*(v) = (v - sigma y)/(1 + sigma); F2* = indicator of |p| <= lam
        q = (q + sig * (Ax_bar - Y)) / (1.0 + sig)
        gx, gy = grad(x_bar)
        px, py = _project_unit_ball(px + sig * gx, py + sig * gy, lam4.clamp_min(tiny))
        x_new = _project_box(x - tau * (A.adjoint(q) - div(px, py)), lower, upper)
        Ax_new = A(x_new)
        change = _safe_div(_bnorm(x_new - x), _bnorm(x_new))
        x_bar, Ax_bar = 2 * x_new - x, 2 * Ax_new - Ax
        x, Ax = x_new, Ax_new
        if not torch.isfinite(x).all():
            raise FloatingPointError(
                "total_variation produced a non-finite iterate; the operator returned non-finite values")
        if mon.update(k, x, _bmax(change), _tv_info(Ax, Y, y_norm, _tv_objective(Ax, Y, x, lam), change)):
            break
    return x
