r"""Iterative non-blind deconvolution on any linear operator with a forward and an exact adjoint.

An *operator* is any object ``op`` with ``op(x)`` (the forward blur :math:`A`) and
``op.adjoint(y)`` (its exact transpose :math:`A^\top`), for example
:class:`svblur.SpatiallyVaryingBlur`; a pair ``(forward, adjoint)`` of callables also works.
The operator must act on batched images independently per sample (it may mix channels).

Solvers (each a function of its own, all returning a :class:`DeconvolutionResult`):

- :func:`richardson_lucy`: Richardson--Lucy for Poisson-like data, normalised by
  :math:`A^\top 1` (no edge artefacts with a zero boundary), optional total-variation term
  (Dey et al. 2006), positivity by construction; stopped by a discrepancy rule when the noise
  level is given.
- :func:`conjugate_gradient`: regularised least squares
  :math:`\min_x \tfrac12\|Ax-y\|^2 + \tfrac\lambda2\|Lx\|^2` (Tikhonov, :math:`L = I`, or a
  gradient penalty, :math:`L = \nabla`) by conjugate gradients on the normal equations;
  the weight by the discrepancy principle.
- :func:`total_variation`: :math:`\min_{x \ge 0} \tfrac12\|Ax-y\|^2 + \lambda\,\mathrm{TV}(x)`
  for Gaussian noise, by monotone FISTA with a warm-started inner TV proximal solver (default)
  or by the primal--dual algorithm of Chambolle and Pock.
- :func:`deconvolve`: one entry point choosing among them.

All take BCHW tensors (CHW and HW are returned in kind), run on the input's device, keep its
dtype (float16/bfloat16 are iterated in float32 and cast back), stop early on ``tol``, record a
per-iteration ``history``, call an optional ``callback`` and never return NaN or Inf: every
division is guarded, positivity is kept where the method needs it, and step sizes come from
the operator norm (power iteration).

References
----------
- W. H. Richardson, "Bayesian-based iterative method of image restoration", JOSA 62 (1972);
  L. B. Lucy, "An iterative technique for the rectification of observed distributions",
  AJ 79 (1974).
- N. Dey et al., "Richardson-Lucy algorithm with total variation regularization for 3D
  confocal microscope deconvolution", Microsc. Res. Tech. 69 (2006).
- M. R. Hestenes and E. Stiefel, "Methods of conjugate gradients for solving linear systems",
  J. Res. NBS 49 (1952).
- A. Beck and M. Teboulle, "Fast gradient-based algorithms for constrained total variation
  image denoising and deblurring problems", IEEE TIP 18 (2009) (FGP inner solver, MFISTA).
- A. Chambolle and T. Pock, "A first-order primal-dual algorithm for convex problems with
  applications to imaging", JMIV 40 (2011).
- V. A. Morozov, "On the solution of functional equations by the method of regularization",
  Soviet Math. Dokl. 7 (1966) (discrepancy principle).
- D. L. Donoho and I. M. Johnstone, "Ideal spatial adaptation by wavelet shrinkage",
  Biometrika 81 (1994) (median absolute deviation noise estimate).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeAlias

import torch
from torch import Tensor

from ._checks import check_choice, check_positive_int, compute_dtype, require_finite_float, to_bchw
from .operator.linear import LinearOperator, operator_norm

__all__ = [
    "DeconvolutionResult",
    "deconvolve",
    "richardson_lucy",
    "conjugate_gradient",
    "total_variation",
    "estimate_noise_sigma",
]

#: ``callback(k, x_k, info)`` after iteration k; returning True stops the solver.
Callback: TypeAlias = "Callable[[int, Tensor, dict[str, float]], bool | None]"
#: What the solvers accept as an operator: a :class:`~svblur.operator.LinearOperator`, a
#: ``(forward, adjoint)`` pair of callables, or an object with ``A``/``A_adjoint`` (a deepinv
#: ``LinearPhysics``).
Operator: TypeAlias = "LinearOperator | tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]] | Any"

# Empirical default weights, calibrated by scripts/bench_deconv.py (docs/deconvolution.md):
# total_variation uses lambda = _TV_WEIGHT_PER_SIGMA * sigma (sigma given or estimated), and
# richardson_lucy's optional TV term is dimensionless.
_TV_WEIGHT_PER_SIGMA = 0.1
_TV_WEIGHT_FLOOR = 1e-4


# ----------------------------------------------------------------------------------------
# result
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeconvolutionResult:
    r"""What a solver returns.

    Attributes
    ----------
    image : Tensor
        The restored image, same shape (HW, CHW or BCHW), dtype and device as the data.
    iterations : int
        Iterations run (of the final solve, when a weight search ran several).
    converged : bool
        True when the stopping rule (``tol``, discrepancy or callback) fired before ``n_iter``.
    history : dict[str, list[float]]
        Per-iteration records, one value per iteration (maximum over the batch):
        ``"residual"`` = :math:`\|Ax_k - y\| / \|y\|`, ``"objective"`` = the solver's objective
        at :math:`x_k` (summed over the batch), ``"change"`` = the quantity compared with ``tol``.
    method : str
        ``"richardson_lucy"``, ``"conjugate_gradient"`` or ``"total_variation"``.
    params : dict
        The parameters actually used (the weight chosen by a rule, the operator norm, the
        stopping reason, ``"operator_calls"``: forward plus adjoint applications, ...).
    """

    image: Tensor
    iterations: int
    converged: bool
    history: dict[str, list[float]] = field(default_factory=dict)
    method: str = ""
    params: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------
# operator plumbing and validation
# ----------------------------------------------------------------------------------------


class _CountingOperator:
    """Wrap ``op`` and count applications, so results can report their cost in operator calls.

    ``op`` is a :class:`~svblur.operator.LinearOperator` (``op(x)``, ``op.adjoint(y)``), a
    ``(forward, adjoint)`` pair, or an object with ``A(x)`` and ``A_adjoint(y)`` (deepinv's
    ``LinearPhysics``, used directly).
    """

    def __init__(self, op: Operator) -> None:
        self._forward: Callable[[Tensor], Tensor]
        self._adjoint: Callable[[Tensor], Tensor]
        if isinstance(op, (tuple, list)) and len(op) == 2 and all(callable(f) for f in op):
            self._forward, self._adjoint = op
        elif callable(op) and callable(getattr(op, "adjoint", None)):
            self._forward, self._adjoint = op, op.adjoint
        elif callable(getattr(op, "A", None)) and callable(getattr(op, "A_adjoint", None)):
            # deepinv's LinearPhysics: A and A_adjoint (its __call__ would add the noise model)
            physics: Any = op
            self._forward, self._adjoint = physics.A, physics.A_adjoint
        else:
            raise TypeError(
                "op must be a linear operator with op(x) and op.adjoint(y) (e.g. svblur.SpatiallyVaryingBlur), "
                f"a (forward, adjoint) pair, or a deepinv LinearPhysics (A, A_adjoint), got {type(op).__name__}"
            )
        self.raw = op
        self.calls = 0

    def __call__(self, x: Tensor) -> Tensor:
        self.calls += 1
        return self._forward(x)

    def adjoint(self, y: Tensor) -> Tensor:
        self.calls += 1
        return self._adjoint(y)


class _Data(NamedTuple):
    """The validated problem: data ``Y`` (BCHW, work dtype), the counting operator and ``Aᵀy``."""

    Y: Tensor
    restore: Callable[[Tensor], Tensor]
    in_dtype: torch.dtype
    A: _CountingOperator
    aty: Tensor

    def finish(self, x: Tensor) -> Tensor:
        """An iterate in the caller's rank and dtype."""
        return self.restore(x.to(self.in_dtype))


class _Monitor:
    """The per-iteration bookkeeping of every solver: history, callback, ``tol`` and the stop reason.

    ``update(k, x, change, info)`` after iteration ``k`` records ``info()`` (computed only when
    a history or callback wants it), calls the callback, and applies the ``tol`` rule on
    ``change``; it returns True when the solver should stop, with ``reason`` set.
    """

    def __init__(self, data: _Data, n_iter: int, tol: float, callback: Callback | None = None,
                 record: bool = True) -> None:
        self.data, self.n_iter, self.tol, self.callback = data, n_iter, tol, callback
        self.history: dict[str, list[float]] | None = (
            {"residual": [], "objective": [], "change": []} if record else None)
        self.iterations = 0
        self.converged = False
        self.reason = "n_iter"

    def update(self, k: int, x: Tensor, change: float, info: Callable[[], dict[str, float]]) -> bool:
        self.iterations = k + 1
        if self.history is not None or self.callback is not None:
            values = info()
            if self.history is not None:
                for key, hist in self.history.items():
                    hist.append(values[key])
            if self.callback is not None and self.callback(k, self.data.finish(x), values):
                return self.stop("callback")
        if self.tol > 0 and change < self.tol:
            return self.stop("tol")
        return False

    def stop(self, reason: str) -> bool:
        self.converged, self.reason = True, reason
        return True

    def result(self, x: Tensor, method: str, params: dict[str, Any]) -> DeconvolutionResult:
        params.update(stop=self.reason, operator_calls=self.data.A.calls)
        return DeconvolutionResult(self.data.finish(x), self.iterations, self.converged, self.history or {},
                                   method, params)


def _scalar(t: Tensor) -> float:
    """A Python float of a 0-d tensor, without autograd's scalar-conversion warning."""
    return float(t.detach())


def _prepare_data(y: object, op: Operator, *, allow_negative: bool, clip_negative: bool = False) -> _Data:
    """Validate ``y`` and ``op``; the problem with ``Y`` in the work dtype and ``Aᵀy``."""
    Y, restore = to_bchw(y, "y")
    if Y.numel() == 0:
        raise ValueError(f"y must not be empty, got shape {tuple(Y.shape)}")
    if not torch.isfinite(Y).all():
        bad = int((~torch.isfinite(Y)).sum())
        raise ValueError(f"y must be finite, got {bad} NaN/Inf value(s) in a tensor of shape {tuple(Y.shape)}")
    in_dtype = Y.dtype
    Y = Y.detach().to(compute_dtype(in_dtype))
    if not allow_negative and bool((Y < 0).any()):
        if clip_negative:
            Y = Y.clamp_min(0)
        else:
            raise ValueError(
                f"y must be >= 0 for this method (Poisson-like data), got minimum {_scalar(Y.min()):.4g}; "
                "pass clip_negative=True to clip negative values to 0, or use "
                "method='total_variation' / 'conjugate_gradient' for Gaussian noise"
            )
    A = _CountingOperator(op)
    try:
        aty = A.adjoint(Y)
    except (RuntimeError, ValueError, TypeError, IndexError) as err:
        raise ValueError(
            f"y of shape {tuple(Y.shape)} does not match the operator: op.adjoint(y) failed ({err})") from err
    if not isinstance(aty, Tensor) or aty.ndim != 4 or aty.shape[0] != Y.shape[0]:
        shape = tuple(aty.shape) if isinstance(aty, Tensor) else type(aty).__name__
        raise ValueError(f"op.adjoint(y) must return a BCHW tensor with batch {Y.shape[0]} for y of shape "
                         f"{tuple(Y.shape)}, got {shape}")
    if aty.dtype != Y.dtype or aty.device != Y.device:
        raise ValueError(f"op.adjoint(y) changed dtype/device ({Y.dtype}, {Y.device} -> {aty.dtype}, {aty.device})")
    try:
        back = A(aty)
    except (RuntimeError, ValueError, TypeError, IndexError) as err:
        raise ValueError(f"the operator cannot be applied to images of shape {tuple(aty.shape)} ({err})") from err
    if tuple(back.shape) != tuple(Y.shape):
        raise ValueError(f"the operator maps images of shape {tuple(aty.shape)} to {tuple(back.shape)}, "
                         f"but y has shape {tuple(Y.shape)}")
    if not (torch.isfinite(aty).all() and torch.isfinite(back).all()):
        raise ValueError("the operator returned non-finite values (NaN/Inf) for finite input")
    return _Data(Y, restore, in_dtype, A, aty)


def _check_x0(x0: object, shape: torch.Size, like: Tensor, *, nonnegative: bool) -> Tensor | None:
    if x0 is None:
        return None
    X, _ = to_bchw(x0, "x0")
    if tuple(X.shape) != tuple(shape):
        raise ValueError(f"x0 must have the shape of the restored image {tuple(shape)}, got {tuple(X.shape)}")
    if not torch.isfinite(X).all():
        raise ValueError("x0 must be finite")
    if nonnegative and bool((X < 0).any()):
        raise ValueError(f"x0 must be >= 0 for this method, got minimum {_scalar(X.min()):.4g}")
    return X.to(dtype=like.dtype, device=like.device).clone()


def _check_tol(tol: object) -> float:
    v = require_finite_float("tol", tol)
    if v < 0:
        raise ValueError(f"tol must be >= 0, got {v}")
    return v


def _check_weight(name: str, value: object) -> float:
    v = require_finite_float(name, value)
    if v < 0:
        raise ValueError(f"{name} must be >= 0, got {v}")
    return v


def _check_sigma(noise_sigma: object) -> float | None:
    if noise_sigma is None:
        return None
    return require_finite_float("noise_sigma", noise_sigma, positive=True)


def _check_callback(callback: object) -> None:
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable or None, got {type(callback).__name__}")


def _bnorm(t: Tensor) -> Tensor:
    """Per-sample Euclidean norm, shape (B,)."""
    return t.flatten(1).norm(dim=1)


def _bdot(a: Tensor, b: Tensor) -> Tensor:
    return (a.flatten(1) * b.flatten(1)).sum(dim=1)


def _col(v: Tensor) -> Tensor:
    """(B,) -> (B, 1, 1, 1) for broadcasting against BCHW."""
    return v.reshape(-1, 1, 1, 1)


def _safe_div(num: Tensor, den: Tensor) -> Tensor:
    """num / den where den > 0, else 0 (no NaN from 0/0)."""
    tiny = torch.finfo(den.dtype).tiny
    return torch.where(den > tiny, num / den.clamp_min(tiny), torch.zeros_like(num))


# ----------------------------------------------------------------------------------------
# image-domain helpers: gradient, divergence, TV, noise estimate, operator norm
# ----------------------------------------------------------------------------------------


def _grad(x: Tensor) -> tuple[Tensor, Tensor]:
    """Forward differences with a Neumann boundary (last difference 0): (d/dcol, d/drow)."""
    gx = torch.zeros_like(x)
    gy = torch.zeros_like(x)
    gx[..., :, :-1] = x[..., :, 1:] - x[..., :, :-1]
    gy[..., :-1, :] = x[..., 1:, :] - x[..., :-1, :]
    return gx, gy


def _div(px: Tensor, py: Tensor) -> Tensor:
    """Discrete divergence, the negative adjoint of :func:`_grad`: <grad x, p> = -<x, div p>."""
    d = torch.zeros_like(px)
    d[..., :, 0] = px[..., :, 0]
    d[..., :, 1:-1] = px[..., :, 1:-1] - px[..., :, :-2]
    d[..., :, -1] = -px[..., :, -2]
    d[..., 0, :] += py[..., 0, :]
    d[..., 1:-1, :] += py[..., 1:-1, :] - py[..., :-2, :]
    d[..., -1, :] -= py[..., -2, :]
    return d


def _tv_per_sample(x: Tensor) -> Tensor:
    """Isotropic total variation :math:`\\sum_i \\|(\\nabla x)_i\\|_2`, per sample (B,)."""
    gx, gy = _grad(x)
    return torch.sqrt(gx * gx + gy * gy).flatten(1).sum(dim=1)


def estimate_noise_sigma(y: Tensor) -> Tensor:
    r"""Estimate the standard deviation of additive white noise in ``y``, per sample.

    The median absolute deviation of the finest diagonal Haar wavelet coefficients
    (Donoho & Johnstone 1994): :math:`\hat\sigma = \mathrm{median}(|d|)/0.6745` with
    :math:`d = (x_{00} - x_{01} - x_{10} + x_{11})/2` over disjoint 2x2 blocks, pooled over
    channels. Smooth (blurred) content barely enters the diagonal band, so this is a good
    estimate for blurred images; for Poisson data it gives the median noise level.

    Parameters
    ----------
    y : Tensor
        HW, CHW or BCHW image of at least 2x2 pixels.

    Returns
    -------
    Tensor
        Shape (B,) (a 0-d tensor for HW/CHW input), dtype of ``y``.

    Raises
    ------
    ValueError
        ``y`` smaller than 2x2, empty, or holding NaN/inf.
    """
    Y, _ = to_bchw(y, "y")
    if Y.shape[-1] < 2 or Y.shape[-2] < 2:
        raise ValueError(f"y must be at least 2x2 pixels to estimate its noise, got {tuple(Y.shape[-2:])}")
    if Y.shape[0] == 0 or Y.shape[1] == 0:
        raise ValueError(f"y must have at least one sample and one channel, got shape {tuple(y.shape)}")
    if not bool(torch.isfinite(Y).all()):  # a NaN would silently become the median (or not)
        raise ValueError(f"y must be finite to estimate its noise: it has {int((~torch.isfinite(Y)).sum())} "
                         "NaN/inf value(s)")
    h, w = (Y.shape[-2] // 2) * 2, (Y.shape[-1] // 2) * 2
    Z = Y[..., :h, :w].to(compute_dtype(Y.dtype))
    d = (Z[..., 0::2, 0::2] - Z[..., 0::2, 1::2] - Z[..., 1::2, 0::2] + Z[..., 1::2, 1::2]) / 2
    sigma = d.flatten(1).abs().median(dim=1).values / 0.6745
    sigma = sigma.to(Y.dtype)
    return sigma if y.ndim == 4 else sigma[0]


def _operator_norm(A: _CountingOperator, x_like: Tensor) -> float:
    """||A||_2 by power iteration (:func:`svblur.operator_norm`) from a fixed seed, so repeated solves agree."""
    gen = torch.Generator(device="cpu").manual_seed(0)
    return operator_norm(A, tuple(x_like.shape), n_iter=30, tol=1e-4, generator=gen, dtype=x_like.dtype,
                         device=x_like.device)


def _resolve_op_norm(op_norm: object, A: _CountingOperator, x_like: Tensor) -> float:
    if op_norm is None:
        value = _operator_norm(A, x_like)
        if value <= 0:
            raise ValueError("the operator norm estimated by power iteration is 0: the operator maps everything to 0")
        # Power iteration approaches ||A|| from below; a small margin keeps 1/L a safe step.
        return 1.02 * value
    return require_finite_float("op_norm", op_norm, positive=True)


def _sigma_per_sample(noise_sigma: float | None, Y: Tensor) -> tuple[Tensor, str]:
    """Noise level per sample (B,): the given one, else the MAD estimate."""
    if noise_sigma is not None:
        return torch.full((Y.shape[0],), noise_sigma, dtype=Y.dtype, device=Y.device), "given"
    return estimate_noise_sigma(Y), "estimated (MAD of diagonal Haar coefficients)"


def _bmax(v: Tensor) -> float:
    return _scalar(v.max()) if v.numel() else 0.0


# ----------------------------------------------------------------------------------------
# Richardson-Lucy
# ----------------------------------------------------------------------------------------


def richardson_lucy(
    y: Tensor,
    op: Operator,
    *,
    n_iter: int = 50,
    tol: float = 1e-4,
    tv_weight: float = 0.0,
    tv_epsilon: float = 1e-3,
    noise_sigma: float | None = None,
    discrepancy_tau: float = 1.0,
    x0: Tensor | None = None,
    clip_negative: bool = False,
    callback: Callback | None = None,
) -> DeconvolutionResult:
    r"""Richardson--Lucy deconvolution, normalised by :math:`A^\top 1`, optional TV term.

    The multiplicative EM update for Poisson data :math:`y \sim \mathcal P(Ax)`
    (Richardson 1972, Lucy 1974), with the total-variation term of Dey et al. (2006):

    .. math::

        x_{k+1} = \frac{x_k}{A^\top 1 - \lambda\,\mathrm{div}\!\left(
                  \nabla x_k / |\nabla x_k|_\epsilon\right)}
                  \odot A^\top\!\left(\frac{y}{A x_k}\right),
        \qquad |g|_\epsilon = \sqrt{|g|^2 + \epsilon^2}.

    Dividing by the sensitivity :math:`A^\top 1` (not by 1) is what keeps a zero-boundary
    operator free of edge artefacts: near the border part of each pixel's light leaves the
    frame and :math:`A^\top 1 < 1`. With :math:`\lambda = 0` the update conserves flux
    exactly: :math:`\sum A x_{k+1} = \sum y` for every :math:`k` (up to the guards below).

    Guards (why the result is always finite and non-negative): :math:`y / Ax` is 0 where
    :math:`Ax` underflows; pixels with :math:`A^\top 1 \le 10^{-6}\max A^\top 1` (not seen by the
    data) are left unchanged; the TV denominator is kept :math:`\ge 0.1\,A^\top 1`, which is
    inactive unless ``tv_weight`` is too large (its magnitude is at most :math:`4\lambda`).

    Early stopping is the regulariser of plain RL: it stops when the relative change
    :math:`\|x_{k+1} - x_k\| / \|x_k\|` falls below ``tol`` or, when ``noise_sigma`` is given,
    by the discrepancy principle as soon as :math:`\|Ax_k - y\| \le \tau\sigma\sqrt{N}`.

    Parameters
    ----------
    y : Tensor
        Blurred data, HW/CHW/BCHW, finite and >= 0.
    op : operator
        ``op(x)`` and ``op.adjoint(y)``, or a ``(forward, adjoint)`` pair; should be
        non-negative (a blur) for RL to make sense.
    n_iter : int
        Maximum iterations (default 50: a moderate amount of restoration at low noise; use
        ``noise_sigma`` to stop by the data instead).
    tol : float
        Stop when the relative change is below ``tol`` (>= 0; 0 disables it).
    tv_weight : float
        :math:`\lambda` of the TV term, dimensionless (the KL data term and TV both scale
        linearly with the intensity); 0 (default) for plain RL, typically 1e-3 to 2e-2.
    tv_epsilon : float
        :math:`\epsilon` smoothing the TV gradient norm, in intensity units (> 0).
    noise_sigma : float, optional
        Noise standard deviation of ``y``: enables the discrepancy stop.
    discrepancy_tau : float
        :math:`\tau \ge 0.5` of the discrepancy stop.
    x0 : Tensor, optional
        Start (>= 0). Default: ``y`` clipped from below at 1e-3 of its mean (a start with
        zeros would stay zero under the multiplicative update).
    clip_negative : bool
        Clip negative data to 0 instead of raising (Gaussian noise around black).
    callback : callable, optional
        ``callback(k, x_k, info)`` after each iteration (``info`` has ``"residual"``,
        ``"objective"``, ``"change"``); returning True stops.

    Returns
    -------
    DeconvolutionResult
        ``history["objective"]`` is :math:`\mathrm{KL}(y\,\|\,Ax_k) + \lambda\mathrm{TV}(x_k)`.

    Raises
    ------
    TypeError
        ``y`` not a floating tensor, ``op`` without ``adjoint``, non-numeric parameters.
    ValueError
        ``y`` negative (unless ``clip_negative``) or non-finite; shapes that do not match the
        operator; ``n_iter < 1``, ``tol < 0``, ``tv_weight < 0``, ``tv_epsilon <= 0``,
        ``noise_sigma <= 0``, ``discrepancy_tau < 0.5``; ``x0`` of the wrong shape or negative.
    """
    n_iter = check_positive_int("n_iter", n_iter)
    tol = _check_tol(tol)
    tv_weight = _check_weight("tv_weight", tv_weight)
    tv_epsilon = require_finite_float("tv_epsilon", tv_epsilon, positive=True)
    sigma = _check_sigma(noise_sigma)
    tau = require_finite_float("discrepancy_tau", discrepancy_tau)
    if tau < 0.5:
        raise ValueError(f"discrepancy_tau must be >= 0.5, got {tau}")
    _check_callback(callback)
    data = _prepare_data(y, op, allow_negative=False, clip_negative=clip_negative)
    Y, A = data.Y, data.A
    sens = A.adjoint(torch.ones_like(Y))
    if bool((sens < 0).any()) and _scalar(sens.min()) < -1e-6 * _scalar(sens.abs().max()):
        raise ValueError("richardson_lucy needs a non-negative operator (A^T 1 >= 0); this one has negative A^T 1")
    sens = sens.clamp_min(0)
    seen = sens > 1e-6 * sens.amax(dim=(1, 2, 3), keepdim=True).clamp_min(torch.finfo(sens.dtype).tiny)
    x = _check_x0(x0, sens.shape, Y, nonnegative=True)
    if x is None:
        if tuple(sens.shape) == tuple(Y.shape):
            floor = 1e-3 * Y.mean(dim=(1, 2, 3), keepdim=True)
            x = torch.maximum(Y, floor)
        else:  # operator changes the shape: a flat start with the flux of the data
            x = (Y.flatten(1).sum(1) / sens.flatten(1).sum(1).clamp_min(1e-30)).reshape(-1, 1, 1,
                                                                                        1).expand_as(sens).clone()
    tiny = torch.finfo(Y.dtype).tiny
    n_pix = Y[0].numel()
    y_norm = _bnorm(Y).clamp_min(tiny)
    mon = _Monitor(data, n_iter, tol, callback)
    target = None if sigma is None else tau * sigma * math.sqrt(n_pix)
    Ax = A(x)
    for k in range(n_iter):
        resid = _bnorm(Ax - Y)
        if target is not None and bool((resid <= target).all()):
            mon.stop("discrepancy")
            break
        ratio = torch.where(Ax > tiny, Y / Ax.clamp_min(tiny), torch.zeros_like(Y))
        correction = A.adjoint(ratio)
        denom = sens
        if tv_weight > 0:
            gx, gy = _grad(x)
            mag = torch.sqrt(gx * gx + gy * gy + tv_epsilon**2)
            denom = (sens - tv_weight * _div(gx / mag, gy / mag)).clamp_min(0.1 * sens)
        x_new = torch.where(seen, x * _safe_div(correction, denom), x)
        change = _safe_div(_bnorm(x_new - x), _bnorm(x))
        x = x_new
        Ax = A(x)
        if not torch.isfinite(x).all():  # cannot happen with finite data; belt and braces
            raise FloatingPointError(
                "richardson_lucy produced a non-finite iterate; the operator returned non-finite values")

        def info(x: Tensor = x, Ax: Tensor = Ax, change: Tensor = change) -> dict[str, float]:
            # KL(y || Ax) = sum y log(y/Ax) - y + Ax, with 0 log 0 = 0
            ylog = torch.where(Y > 0, Y * (torch.log(Y.clamp_min(tiny)) - torch.log(Ax.clamp_min(tiny))),
                               torch.zeros_like(Y))
            obj = (ylog - Y + Ax).flatten(1).sum(1)
            if tv_weight > 0:
                obj = obj + tv_weight * _tv_per_sample(x)
            return {"residual": _bmax(_bnorm(Ax - Y) / y_norm), "objective": _scalar(obj.sum()),
                    "change": _bmax(change)}

        if mon.update(k, x, _bmax(change), info):
            break
    params: dict[str, Any] = {
        "n_iter": n_iter, "tol": tol, "tv_weight": tv_weight, "tv_epsilon": tv_epsilon, "noise_sigma": sigma,
        "discrepancy_tau": tau,
    }
    return mon.result(x, "richardson_lucy", params)


# ----------------------------------------------------------------------------------------
# Conjugate gradients on the normal equations
# ----------------------------------------------------------------------------------------


def _cg_solve(data: _Data, lam: Tensor, penalty: str, x0: Tensor | None, mon: _Monitor) -> Tensor:
    """Batched CG (per-sample step lengths) on (AᵀA + λ LᵀL) x = Aᵀy, for at most ``mon.n_iter`` steps."""
    A, Y, aty = data.A, data.Y, data.aty

    def reg(v: Tensor) -> Tensor:  # LᵀL v
        if penalty == "identity":
            return v
        gx, gy = _grad(v)
        return -_div(gx, gy)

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
                gx, gy = _grad(x)
                reg_val = _bdot(gx, gx) + _bdot(gy, gy)
            obj = 0.5 * _bdot(Ax - Y, Ax - Y) + 0.5 * lam * reg_val
            return {"residual": _bmax(_bnorm(Ax - Y) / y_norm), "objective": _scalar(obj.sum()), "change": _bmax(rel)}

        if mon.update(k, x, _bmax(rel), info):
            return x
        beta = _safe_div(rs_new, rs)
        p = r + _col(beta) * p
        rs = rs_new
    return x


def _residual_norm(A: _CountingOperator, x: Tensor, Y: Tensor) -> Tensor:
    return _bnorm(A(x) - Y)


def _discrepancy_search(
    solve: Callable[[Tensor, Tensor | None], Tensor],
    A: _CountingOperator,
    Y: Tensor,
    target: Tensor,
    lo: float,
    hi: float,
    n_steps: int,
) -> tuple[Tensor, Tensor]:
    """Per-sample bisection in log(λ) for ||A x_λ - y|| = target (B,), warm-started.

    The residual of a regularised solution is non-decreasing in λ for any convex penalty, so
    bisection brackets the discrepancy root. Returns (λ (B,), x at λ).
    """
    B = Y.shape[0]
    log_lo = torch.full((B,), math.log(lo), dtype=torch.float64, device=Y.device)
    log_hi = torch.full((B,), math.log(hi), dtype=torch.float64, device=Y.device)
    x = None
    for _ in range(n_steps):
        mid = 0.5 * (log_lo + log_hi)
        x = solve(mid.exp().to(Y.dtype), x)
        r = _residual_norm(A, x, Y).to(torch.float64)
        above = r > target.to(torch.float64)
        log_hi = torch.where(above, mid, log_hi)
        log_lo = torch.where(above, log_lo, mid)
    lam = (0.5 * (log_lo + log_hi)).exp().to(Y.dtype)
    return lam, solve(lam, x)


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


# ----------------------------------------------------------------------------------------
# Total variation: monotone FISTA with a warm-started FGP prox, or Chambolle-Pock
# ----------------------------------------------------------------------------------------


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
        x = _project_box(v + mu4 * _div(rx, ry), lower, upper)
        gx, gy = _grad(x)
        qx, qy = _project_unit_ball(rx + step * gx, ry + step * gy)
        t_next = (1.0 + math.sqrt(1.0 + 4.0 * t * t)) / 2.0
        w = (t - 1.0) / t_next
        rx, ry = qx + w * (qx - px), qy + w * (qy - py)
        px, py, t = qx, qy, t_next
    x = _project_box(v + mu4 * _div(px, py), lower, upper)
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
    return 0.5 * _bdot(d, d) + lam * _tv_per_sample(x)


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
        gx, gy = _grad(x_bar)
        px, py = _project_unit_ball(px + sig * gx, py + sig * gy, lam4.clamp_min(tiny))
        x_new = _project_box(x - tau * (A.adjoint(q) - _div(px, py)), lower, upper)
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


# ----------------------------------------------------------------------------------------
# entry point
# ----------------------------------------------------------------------------------------

_METHODS = {
    "richardson_lucy": "richardson_lucy", "rl": "richardson_lucy",
    "conjugate_gradient": "conjugate_gradient", "cg": "conjugate_gradient", "tikhonov": "conjugate_gradient",
    "total_variation": "total_variation", "tv": "total_variation",
}


def deconvolve(y: Tensor, op: Operator, method: str = "auto", *, noise: str = "gaussian",
               **kwargs: Any) -> DeconvolutionResult:
    """Restore ``y`` blurred by ``op`` (any object with ``op(x)`` and ``op.adjoint(y)``, or a deepinv physics).

    Parameters
    ----------
    y : Tensor
        Blurred data, HW/CHW/BCHW.
    op : operator
        For example ``svblur.PSFField(...).operator()`` or a ``SpatiallyVaryingBlur``; also a
        ``(forward, adjoint)`` pair, or a deepinv ``LinearPhysics`` (its ``A``/``A_adjoint``).
    method : str
        ``"auto"`` (default): :func:`total_variation` for ``noise="gaussian"`` (the best
        restorer of the benchmark at its default weight rule), :func:`richardson_lucy` for
        ``noise="poisson"``. Or one of ``"total_variation"``/``"tv"``,
        ``"conjugate_gradient"``/``"cg"``/``"tikhonov"``, ``"richardson_lucy"``/``"rl"``.
    noise : {"gaussian", "poisson"}
        The noise model, used only by ``method="auto"``.
    **kwargs
        Passed to the solver (``n_iter``, ``tol``, ``weight``, ``noise_sigma``, ``callback``...).

    Returns
    -------
    DeconvolutionResult

    Raises
    ------
    ValueError
        Unknown ``method`` or ``noise``; anything the solver rejects.

    Examples
    --------
    >>> import torch
    >>> from svblur import SpatiallyVaryingBlur
    >>> k = torch.full((1, 1, 5, 5), 1 / 25)  # one 5x5 box PSF everywhere
    >>> op = SpatiallyVaryingBlur(k, boundary="reflect")
    >>> x = torch.rand(1, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    >>> res = deconvolve(op(x), op, noise_sigma=0.01, n_iter=20)
    >>> res.method, res.image.shape
    ('total_variation', torch.Size([1, 1, 32, 32]))
    """
    check_choice("noise", noise, ("gaussian", "poisson"))
    if method == "auto":
        name = "richardson_lucy" if noise == "poisson" else "total_variation"
    else:
        if not isinstance(method, str) or method not in _METHODS:
            raise ValueError(f"method must be one of {['auto'] + sorted(_METHODS)}, got {method!r}")
        name = _METHODS[method]
    solvers: dict[str, Callable[..., DeconvolutionResult]] = {
        "richardson_lucy": richardson_lucy, "conjugate_gradient": conjugate_gradient, "total_variation": total_variation}
    solver = solvers[name]
    try:
        return solver(y, op, **kwargs)
    except TypeError as err:
        if "unexpected keyword" in str(err):
            raise TypeError(f"deconvolve(method={method!r}) -> {name}: {err}") from err
        raise
