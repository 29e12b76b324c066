"""What every solver shares: the operator wrapper, the validated data, the per-iteration monitor,
the result, argument checks, the step size from the operator norm and the discrepancy search."""
from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeAlias

import torch
from torch import Tensor

from .._checks import compute_dtype, require_finite_float, to_bchw
from ..operator.blur import SpatiallyVaryingBlur
from ..operator.linear import LinearOperator, operator_norm
from ._noise import estimate_noise_sigma

__all__ = ["Callback", "Operator", "DeconvolutionResult"]

#: ``callback(k, x_k, info)`` after iteration k; returning True stops the solver.
Callback: TypeAlias = "Callable[[int, Tensor, dict[str, float]], bool | None]"
#: What the solvers accept as an operator: a :class:`~svblur.operator.LinearOperator`, a
#: ``(forward, adjoint)`` pair of callables, or an object with ``A``/``A_adjoint`` (a deepinv
#: ``LinearPhysics``).
Operator: TypeAlias = "LinearOperator | tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]] | Any"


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
        elif (callable(getattr(op, "A", None)) and callable(getattr(op, "A_adjoint", None))
              and not isinstance(op, SpatiallyVaryingBlur)):
            # deepinv's LinearPhysics: A and A_adjoint first, even when it also has adjoint-like
            # attributes: its __call__ applies the noise model, y = noise(A x), which no solver may
            # use as the forward (svblur's own operator keeps A/A_adjoint only as deprecated aliases)
            physics: Any = op
            self._forward, self._adjoint = physics.A, physics.A_adjoint
        elif isinstance(op, SpatiallyVaryingBlur) or _is_polar_blur(op):
            # the data is checked finite once (_prepare_data) and the iterates stay finite: skip
            # the operator's per-call isfinite pass (a full read of the image, twice an iteration)
            blur: Any = op
            self._forward = lambda x: blur(x, check_finite=False)
            self._adjoint = lambda y: blur.adjoint(y, check_finite=False)
        elif callable(op) and callable(getattr(op, "adjoint", None)):
            self._forward, self._adjoint = op, op.adjoint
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


def _is_polar_blur(op: object) -> bool:
    """Whether ``op`` is a :class:`~svblur.operator.polar.PolarBlur` (which takes ``check_finite=`` as
    the Cartesian operator does), without importing the polar module for other operators."""
    polar = sys.modules.get("svblur.operator.polar")
    return polar is not None and isinstance(op, polar.PolarBlur)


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
