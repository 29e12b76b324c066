"""Regularised least squares by conjugate gradients on the normal equations (Tikhonov or gradient penalty)."""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from .._checks import check_choice, check_positive_int, require_finite_float
from ._differences import div, grad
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
    _safe_div,
    _scalar,
    _sigma_per_sample,
)

__all__ = ["conjugate_gradient"]


def _cg_solve(data: _Data, lam: Tensor, penalty: str, x0: Tensor | None, mon: _Monitor) -> Tensor:
    """Batched CG (per-sample step lengths) on (AᵀA + λ LᵀL) x = Aᵀy, for at most ``mon.n_iter`` steps."""
    A, Y, aty = data.A, data.Y, data.aty

    def reg(v: Tensor) -> Tensor:  # LᵀL v
        if penalty == "identity":
            return v
        gx, gy = grad(v)
        return -div(gx, gy)

    lam4 = _col(lam)
    tiny = torch.finfo(Y.dtype).tiny
    y_norm = _bnorm(Y).clamp_min(tiny)
    b_norm = _bnorm(aty)
    if x0 is None:
        x = torch.zeros_like(aty)
        Ax = torch.zeros_like(Y)
        r = aty.clone()
    else:
        x = x0.clone()
        Ax = A(x)
        r = aty - A.adjoint(Ax) - lam4 * reg(x)
    p = r.clone()
    rs = _bdot(r, r)
    if bool((rs.sqrt() <= mon.tol * b_norm).all()):
        mon.stop("tol")
        return x
    for k in range(mon.n_iter):
        Ap_data = A(p)
        Mp = A.adjoint(Ap_data) + lam4 * reg(p)
        pMp = _bdot(p, Mp)
        alpha = _safe_div(rs, pMp)  # pMp = 0 only where p = 0 (sample solved or A p = 0, λ = 0)
        x = x + _col(alpha) * p
        Ax = Ax + _col(alpha) * Ap_data
        r = r - _col(alpha) * Mp
        rs_new = _bdot(r, r)
        rel = _safe_div(rs_new.sqrt(), b_norm)

        def info(x: Tensor = x, Ax: Tensor = Ax, rel: Tensor = rel) -> dict[str, float]:
            if penalty == "identity":
                reg_val = _bdot(x, x)
            else:
                gx, gy = grad(x)
                reg_val = _bdot(gx, gx) + _bdot(gy, gy)
            obj = 0.5 * _bdot(Ax - Y, Ax - Y) + 0.5 * lam * reg_val
            return {"residual": _bmax(_bnorm(Ax - Y) / y_norm), "objective": _scalar(obj.sum()), "change": _bmax(rel)}

        if mon.update(k, x, _bmax(rel), info):
            return x
        beta = _safe_div(rs_new, rs)
        p = r + _col(beta) * p
        rs = rs_new
    return x


def conjugate_gradient(
    y: Tensor,
    op: Operator,
    *,
    weight: float | None = None,
    penalty: str = "identity",
    n_iter: int = 100,
    tol: float = 1e-4,
    noise_sigma: float | None = None,
    discrepancy_tau: float = 1.0,
    x0: Tensor | None = None,
    callback: Callback | None = None,
) -> DeconvolutionResult:
    r"""Regularised least squares by conjugate gradients on the normal equations.

    Solves

    .. math::

        \min_x \tfrac12\|Ax - y\|_2^2 + \tfrac\lambda2\|Lx\|_2^2
        \iff (A^\top A + \lambda L^\top L)\,x = A^\top y,

    with :math:`L = I` (Tikhonov, ``penalty="identity"``) or :math:`L = \nabla` (forward
    differences, Neumann boundary; ``penalty="gradient"``, so :math:`L^\top L = -\Delta`), by
    Hestenes--Stiefel CG with per-sample step lengths (each image of the batch is its own
    system). The system matrix is symmetric positive semi-definite; step lengths divide by
    :math:`p^\top M p` only where it is positive, so a singular system (``weight=0``) stays
    finite and CG's early stopping then acts as the regulariser. CG needs no step size and
    so no operator norm.

    Weight rule (``weight=None``): the discrepancy principle (Morozov 1966): :math:`\lambda`
    such that :math:`\|Ax_\lambda - y\| = \tau\sigma\sqrt N` (N pixels per sample), by a
    per-sample bisection in :math:`\log\lambda \in [10^{-7}, 10]` (8 warm-started CG solves
    plus the final one). :math:`\sigma` is ``noise_sigma`` when given, else estimated from
    ``y`` by :func:`estimate_noise_sigma`; where it is (near) 0 the weight bottoms out at
    :math:`10^{-7}`.

    Parameters
    ----------
    y : Tensor
        Blurred data, HW/CHW/BCHW, finite (any sign).
    op : operator
        ``op(x)`` and ``op.adjoint(y)``, or a ``(forward, adjoint)`` pair.
    weight : float, optional
        :math:`\lambda \ge 0`; ``None`` (default) applies the discrepancy rule.
    penalty : {"identity", "gradient"}
        :math:`L`.
    n_iter : int
        Maximum CG iterations per solve (default 100).
    tol : float
        Stop when :math:`\|A^\top y - Mx_k\| \le \mathrm{tol}\,\|A^\top y\|` for every sample.
    noise_sigma : float, optional
        Noise standard deviation of ``y`` (> 0), for the discrepancy rule.
    discrepancy_tau : float
        :math:`\tau \ge 0.5` (default 1).
    x0 : Tensor, optional
        Start (default 0).
    callback : callable, optional
        ``callback(k, x_k, info)``; returning True stops (final solve only).

    Returns
    -------
    DeconvolutionResult
        ``history["objective"]`` is the objective above; ``history["change"]`` the relative
        normal-equation residual; ``params["weight"]`` the weight used (a list, per sample).

    Raises
    ------
    TypeError, ValueError
        As :func:`richardson_lucy`, plus ``weight < 0`` and an unknown ``penalty``.
    """
    n_iter = check_positive_int("n_iter", n_iter)
    tol = _check_tol(tol)
    penalty = check_choice("penalty", penalty, ("identity", "gradient"))
    sigma = _check_sigma(noise_sigma)
    tau = require_finite_float("discrepancy_tau", discrepancy_tau)
    if tau < 0.5:
        raise ValueError(f"discrepancy_tau must be >= 0.5, got {tau}")
    if weight is not None:
        weight = _check_weight("weight", weight)
    _check_callback(callback)
    data = _prepare_data(y, op, allow_negative=True)
    Y = data.Y
    x_start = _check_x0(x0, data.aty.shape, Y, nonnegative=False)
    params: dict[str, Any] = {"penalty": penalty, "n_iter": n_iter, "tol": tol, "discrepancy_tau": tau}
    if weight is None:
        sig, source = _sigma_per_sample(sigma, Y)
        target = tau * sig * math.sqrt(Y[0].numel())

        def solve(lam: Tensor, start: Tensor | None) -> Tensor:
            inner = _Monitor(data, n_iter, tol, record=False)
            return _cg_solve(data, lam, penalty, start if start is not None else x_start, inner)

        lam, _ = _discrepancy_search(solve, data.A, Y, target, 1e-7, 10.0, 8)
        params.update(weight_rule="discrepancy", noise_sigma=sig.tolist(), noise_sigma_source=source)
    else:
        lam = torch.full((Y.shape[0],), weight, dtype=Y.dtype, device=Y.device)
        params.update(weight_rule="given", noise_sigma=sigma)
    mon = _Monitor(data, n_iter, tol, callback)
    x = _cg_solve(data, lam, penalty, x_start, mon)
    params.update(weight=lam.tolist())
    return mon.result(x, "conjugate_gradient", params)
