"""The linear-operator contract of svblur, and the two checks every operator gets.

A :class:`LinearOperator` is anything with ``op(x)`` (the forward map A) and ``op.adjoint(y)``
(its exact transpose Aᵀ): :class:`~svblur.operator.SpatiallyVaryingBlur`, a
:class:`~svblur.field.PSFField`'s operator, or a user's own class. The solvers of
:mod:`svblur.deconvolution` are typed with it; :func:`adjoint_test` and :func:`operator_norm`
work on any of them.
"""
from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from .._checks import (
    check_device,
    check_float_dtype,
    check_generator,
    check_operator,
    check_positive_int,
    check_shape,
    require_finite_float,
)

__all__ = ["LinearOperator", "adjoint_test", "operator_norm", "operator_device"]


@runtime_checkable
class LinearOperator(Protocol):
    """A linear map ``A`` with its exact transpose: ``op(x) = A x``, ``op.adjoint(y) = Aᵀ y``."""

    def __call__(self, x: Tensor) -> Tensor: ...

    def adjoint(self, y: Tensor) -> Tensor: ...


def operator_device(op: object) -> torch.device:
    """The device an operator works on: that of its ``kernels`` buffer when it has one, else CPU."""
    k = getattr(op, "kernels", None)
    return k.device if isinstance(k, Tensor) else torch.device("cpu")


def _standard_normal(shape: tuple[int, ...], generator: torch.Generator | None, dtype: torch.dtype) -> Tensor:
    """A standard normal draw on the generator's device (the CPU without one), whatever torch's default device."""
    device = generator.device if generator is not None else torch.device("cpu")
    return torch.randn(shape, generator=generator, dtype=dtype, device=device)


def adjoint_test(
    op: LinearOperator,
    shape: tuple[int, ...] | torch.Size,
    *,
    dtype: torch.dtype = torch.float64,
    generator: torch.Generator | None = None,
) -> float:
    """Relative mismatch of the adjoint identity ``<A x, y> = <x, Aᵀ y>``.

    ``op`` is any object with ``op(x)`` and ``op.adjoint(y)`` whose input and output have
    ``shape``. Draws standard normal ``x`` and ``y`` (from ``generator``, on its device, the CPU
    without one, then moved to the operator's device) and returns ``|<Ax, y> − <x, Aᵀy>| / (‖Ax‖·‖y‖)``, which is ~1e-16
    in float64 for an exact adjoint (pylops' ``dottest``, deepinv's ``adjointness_test``).

    Examples
    --------
    >>> import torch
    >>> from svblur.operator import SpatiallyVaryingBlur
    >>> op = SpatiallyVaryingBlur(torch.rand(2, 2, 5, 5, dtype=torch.float64), boundary="reflect")
    >>> adjoint_test(op, (1, 1, 16, 16), generator=torch.Generator().manual_seed(0)) < 1e-13
    True
    """
    op = check_operator("op", op)
    shape = check_shape("shape", shape)
    dtype = check_float_dtype("dtype", dtype)
    generator = check_generator("generator", generator)
    device = operator_device(op)
    x = _standard_normal(shape, generator, dtype).to(device)
    y = _standard_normal(shape, generator, dtype).to(device)
    with torch.no_grad():
        ax = op(x)
        aty = op.adjoint(y)
        lhs = torch.sum(ax * y)
        rhs = torch.sum(x * aty)
        scale = torch.linalg.vector_norm(ax) * torch.linalg.vector_norm(y)
        scale = torch.maximum(scale, torch.linalg.vector_norm(x) * torch.linalg.vector_norm(aty))
    if float(scale) == 0.0:
        return 0.0 if float(lhs - rhs) == 0.0 else math.inf
    return float((lhs - rhs).abs() / scale)


def operator_norm(
    op: LinearOperator,
    shape: tuple[int, ...] | torch.Size,
    *,
    n_iter: int = 50,
    tol: float = 1e-6,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> float:
    """Spectral norm ``‖A‖₂`` by power iteration on ``AᵀA`` (deepinv's ``compute_norm``).

    ``v ← AᵀA v / ‖AᵀA v‖`` from a standard normal start (drawn from ``generator`` on its device, the
    CPU without one, then moved to ``device``, default the operator's); the estimate ``√‖AᵀA v‖`` converges to ‖A‖₂
    from below. Stops after ``n_iter`` iterations or when the estimate changes by less than
    ``tol`` (relative). Returns 0 for the zero operator, and the last finite estimate if the
    operator returns non-finite values.

    Raises
    ------
    TypeError, ValueError
        ``n_iter`` not a positive integer, ``tol`` not a positive finite number.
    """
    n_iter = check_positive_int("n_iter", n_iter)
    tol = require_finite_float("tol", tol, positive=True)
    op = check_operator("op", op)
    shape = check_shape("shape", shape)
    dtype = check_float_dtype("dtype", dtype)
    generator = check_generator("generator", generator)
    dev = operator_device(op) if device is None else check_device("device", device)
    v = _standard_normal(shape, generator, dtype).to(dev)
    v = v / torch.linalg.vector_norm(v)
    est = 0.0
    with torch.no_grad():
        for _ in range(n_iter):
            u = op.adjoint(op(v))
            nrm = float(torch.linalg.vector_norm(u))
            if not math.isfinite(nrm):
                return est
            if nrm == 0.0:
                return 0.0
            new = math.sqrt(nrm)
            v = u / nrm
            if abs(new - est) <= tol * new:
                est = new
                break
            est = new
    return est
