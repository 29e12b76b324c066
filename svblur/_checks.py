"""Input validation shared by every public function.

Errors name the parameter, the value received and what is allowed, so that bad input fails
at the API boundary with a ``ValueError``/``TypeError`` and never as a NaN deep inside.
"""
from __future__ import annotations

import math
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import torch
from torch import Tensor

Number = float | int


def as_float64(name: str, value: object, device: torch.device | None = None) -> Tensor:
    """Return ``value`` as a float64 tensor (keeps autograd), checking it is finite or +-inf-free.

    Raises ``TypeError`` for non-numeric input and ``ValueError`` for NaN.
    """
    if isinstance(value, Tensor):
        if value.dtype == torch.bool or not (value.is_floating_point() or value.dtype in _INT_DTYPES):
            raise TypeError(f"{name} must be a real number or a real tensor, got dtype {value.dtype}")
        t = value.to(dtype=torch.float64, device=device if device is not None else value.device)
    elif isinstance(value, (bool,)) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a real number or a tensor, got {type(value).__name__}")
    else:  # a Python number: checked in Python, one tensor op (issue 23)
        v = float(value)
        if math.isnan(v):
            raise ValueError(f"{name} must not be NaN, got {v!r}")
        return torch.tensor(v, dtype=torch.float64, device=device)
    if _scalar_of(t, math.isnan) if t.numel() == 1 else bool(torch.isnan(t).any()):
        raise ValueError(f"{name} must not be NaN, got {_show(t)}")
    return t


def real_values(name: str, value: object) -> Tensor:
    """A number, a sequence of numbers or a real tensor as a float64 tensor (``torch.as_tensor``), with a
    string, a bool or anything torch cannot read as numbers a ``TypeError`` naming ``name``."""
    if isinstance(value, Tensor):
        return as_float64(name, value)
    if isinstance(value, (str, bytes, bool)):
        raise TypeError(f"{name} must be a number, a sequence of numbers or a tensor, got {type(value).__name__}")
    try:
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"{name} must be a number, a sequence of numbers or a tensor, got {value!r}") from err


def finite_value(name: str, value: Any) -> Any:
    """``value`` unchanged in kind when it is finite: a Python number as a float (checked in Python), a
    real tensor as itself (autograd kept; every element checked). For a parameter that stays a number
    or a tensor (a sensor shift, a scale factor); ``TypeError``/``ValueError`` naming ``name`` otherwise."""
    if isinstance(value, Tensor):
        check_finite(name, as_float64(name, value))
        return value
    return require_finite_float(name, value)


def finite_float64(name: str, value: object, device: torch.device | None = None) -> Tensor:
    """:func:`as_float64` then :func:`check_finite`, with a Python number checked in Python
    (one tensor op for a scalar argument, issue 23)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = float(value)
        if math.isnan(v):
            raise ValueError(f"{name} must not be NaN, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
        return torch.tensor(v, dtype=torch.float64, device=device)
    return check_finite(name, as_float64(name, value, device=device))


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """``torch.broadcast_shapes`` of shapes given as sequences, in plain Python: torch's reference
    implementation costs ~80 µs a call, a single kernel's setup pays it several times (issue 23);
    ``RuntimeError`` as it. Anything else (an int for a shape) goes to torch."""
    first = shapes[0]
    if all(s == first for s in shapes[1:]):
        return torch.Size(first)
    if not all(isinstance(s, (tuple, list)) for s in shapes):  # torch.Size is a tuple
        return torch.broadcast_shapes(*shapes)
    ndim = max(len(s) for s in shapes)
    out = [1] * ndim
    for s in shapes:
        for i, d in enumerate(s, ndim - len(s)):
            if not isinstance(d, int) or d < 0:
                return torch.broadcast_shapes(*shapes)  # torch's own message
            if d != 1 and out[i] != d:
                if out[i] != 1:
                    raise RuntimeError(f"Shape mismatch: objects cannot be broadcast to a single shape: "
                                       f"{' and '.join(str(tuple(t)) for t in shapes)}")
                out[i] = d
    return torch.Size(out)


def _scalar_of(t: Tensor, test: Callable[[float], bool]) -> bool:
    """``test`` on the value of a one-element tensor: one ``item()`` instead of an elementwise op,
    a reduction and a read (what a call's scalar checks cost, issue 23)."""
    return test(float(t.item()))


_INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def _show(t: Tensor) -> str:
    if t.numel() == 1:
        return repr(float(t.detach().reshape(())))
    flat = t.detach().reshape(-1)
    bad = flat[~torch.isfinite(flat)]
    sample = (bad if bad.numel() else flat)[:3].tolist()
    return f"tensor of shape {tuple(t.shape)} containing {sample}"


def check_finite(name: str, t: Tensor) -> Tensor:
    if not (_scalar_of(t, math.isfinite) if t.numel() == 1 else bool(torch.isfinite(t).all())):
        raise ValueError(f"{name} must be finite, got {_show(t)}")
    return t


def records_graph(*tensors: Tensor) -> bool:
    """Whether autograd records a graph through any of ``tensors`` (grad mode on and one of them requires
    grad): the one test of the paths that write in place or leave torch only where no graph is recorded."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


#: What a caller with a ``check_finite`` switch adds to :func:`check_finite_pixels`' message.
FINITE_SKIP_HINT = "; clean the input, or pass check_finite=False to skip this check"


def check_finite_pixels(name: str, t: Tensor, hint: str = "") -> Tensor:
    """NaN/inf pixels of an image ``t`` -> ``ValueError`` naming ``name`` (one NaN spreads over a
    kernel's support, or through a demosaic, silently); ``hint`` ends the message (e.g.
    :data:`FINITE_SKIP_HINT`). Every image check of the package (operators, layers, sensor) is this one.

    One reduction decides the common case: a NaN or inf anywhere makes the sum non-finite (a finite
    sum proves every pixel finite, ~10× cheaper than the per-pixel pass on a batch); only then the exact
    per-pixel pass runs, which also accepts huge finite images whose sum overflowed."""
    if t.numel() == 0 or math.isfinite(t.detach().sum().item()):
        return t
    finite = torch.isfinite(t)
    if not bool(finite.all()):
        raise ValueError(f"{name} must be finite: it has {int((~finite).sum())} NaN/inf value(s) of {t.numel()}{hint}")
    return t


def check_range(
    name: str,
    t: Tensor,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    allow_inf: bool = False,
) -> Tensor:
    """Check ``low <= t <= high`` elementwise (strict where asked) and finiteness unless allowed."""
    if t.numel() == 1:  # one read, then float comparisons (issue 23)
        v = float(t.item())
        if not allow_inf and not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
        lo_ok = low is None or (v >= low if low_inclusive else v > low)
        hi_ok = high is None or (v <= high if high_inclusive else v < high)
    else:
        if not allow_inf:
            check_finite(name, t)
        lo_ok = True if low is None else bool(((t >= low) if low_inclusive else (t > low)).all())
        hi_ok = True if high is None else bool(((t <= high) if high_inclusive else (t < high)).all())
    if not (lo_ok and hi_ok):
        lb = "-inf" if low is None else f"{low:g}"
        hb = "inf" if high is None else f"{high:g}"
        lbr = "[" if low_inclusive and low is not None else "("
        hbr = "]" if high_inclusive and high is not None else ")"
        raise ValueError(f"{name} must lie in {lbr}{lb}, {hb}{hbr}, got {_show(t)}")
    return t


def check_nonzero(name: str, t: Tensor) -> Tensor:
    if (t == 0).any():
        raise ValueError(f"{name} must be non-zero, got {_show(t)}")
    return t


def check_positive_int(name: str, value: object, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int,)) and not (
        isinstance(value, Tensor) and value.numel() == 1 and not value.is_floating_point()
    ):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v}")
    return v


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def check_pair(name: str, value: object, *, minimum: int = 1) -> tuple[int, int]:
    """An int or a pair of ints (rows, cols), each >= ``minimum``."""
    if isinstance(value, (int,)) and not isinstance(value, bool):
        value = (value, value)
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise TypeError(f"{name} must be an int or a pair of ints (rows, cols), got {value!r}")
    a, b = (check_positive_int(f"{name}[{i}]", v, minimum=minimum) for i, v in enumerate(value))
    return a, b


def check_float_pair(name: str, value: object) -> tuple[float, float]:
    """A pair of finite real numbers (a point such as an axis ``(row, col)``), ``TypeError``/``ValueError``
    naming ``name`` and the element otherwise."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list, Tensor)) or len(value) != 2:
        raise TypeError(f"{name} must be a pair of finite numbers, got {value!r}")
    a, b = (require_finite_float(f"{name}[{i}]", v) for i, v in enumerate(value))
    return a, b


def check_has_data(name: str, x: Tensor) -> Tensor:
    """``x`` unless it is a meta tensor (a shape without data: every image computation reads the
    pixels, and torch's own error comes from deep inside, e.g. ``Tensor.item()``)."""
    if x.is_meta:
        raise ValueError(f"{name} is on the meta device (a shape without data); pass a tensor on the CPU or a GPU")
    return x


def to_bchw(x: object, name: str = "x") -> tuple[Tensor, Callable[[Tensor], Tensor]]:
    """View an HW, CHW or BCHW float tensor as BCHW; return it and a function restoring the rank."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    check_has_data(name, x)
    if x.ndim == 4:
        return x, lambda y: y
    if x.ndim == 3:
        return x.unsqueeze(0), lambda y: y.squeeze(0)
    if x.ndim == 2:
        return x[None, None], lambda y: y[0, 0]
    raise ValueError(f"{name} must have shape (H, W), (C, H, W) or (B, C, H, W), got {tuple(x.shape)}")


def require_finite_float(name: str, value: object, *, positive: bool = False, nonnegative: bool = False) -> float:
    """A plain Python float parameter (a weight, a tolerance): finite, and > 0 (or >= 0) if asked."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, Tensor) and value.numel() == 1:
            value = float(value)
        else:
            raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0) or (nonnegative and v < 0):
        bound = " > 0" if positive else " >= 0" if nonnegative else ""
        raise ValueError(f"{name} must be a finite number{bound}, got {v}")
    return v


def optional_float(name: str, value: object, *, positive: bool = False) -> float | None:
    """``None``, or :func:`require_finite_float` of ``value`` (an optional level, gain or scale)."""
    return None if value is None else require_finite_float(name, value, positive=positive)


def check_generator(name: str, generator: object) -> torch.Generator | None:
    """``None`` or a ``torch.Generator`` (a NumPy generator, a seed or a string is a ``TypeError``
    naming ``name``: every random draw in svblur takes a ``torch.Generator``)."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{name} must be a torch.Generator or None, got {type(generator).__module__}."
                        f"{type(generator).__name__} (seed one with torch.Generator().manual_seed(n))")
    return generator


def check_device(name: str, device: object) -> torch.device | None:
    """``None`` or a device torch can place tensors on: a ``torch.device``, a string such as
    ``"cpu"`` or ``"cuda:0"``, or a CUDA index; an unknown name or a CUDA device on a machine
    without one is a ``ValueError`` naming ``name``."""
    if device is None:
        return None
    if isinstance(device, bool) or not isinstance(device, (torch.device, str, int)):
        raise TypeError(f"{name} must be a torch.device, a string such as 'cpu' or 'cuda:0', or None, "
                        f"got {type(device).__name__}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ValueError(f"{name} must be a device such as 'cpu' or 'cuda:0', got {device!r}") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{name} is {device!r} but CUDA is not available on this machine; use 'cpu'")
    return dev


def check_operator(name: str, op: object) -> Any:
    """``op`` if it is a linear operator (callable, with a callable ``adjoint``), else a ``TypeError``
    naming ``name`` (before ``op(x)`` or ``op.adjoint`` fails inside a loop)."""
    if not (callable(op) and callable(getattr(op, "adjoint", None))):
        raise TypeError(f"{name} must be a linear operator: callable as {name}(x) with a method {name}.adjoint(y) "
                        f"(e.g. svblur.SpatiallyVaryingBlur), got {type(op).__name__}")
    return op


def check_shape(name: str, shape: object) -> tuple[int, ...]:
    """A tensor shape: a non-empty sequence of integers, each >= 1 (``TypeError``/``ValueError`` naming ``name``)."""
    if isinstance(shape, (str, bytes)) or not isinstance(shape, (tuple, list, torch.Size)) or not shape:
        raise TypeError(f"{name} must be a tuple of positive ints such as (1, 1, 64, 64), got {shape!r}")
    return tuple(check_positive_int(f"{name}[{i}]", v) for i, v in enumerate(shape))


def check_sequence(name: str, value: object, what: str = "numbers") -> Iterable[Any]:
    """``value`` if it is an iterable other than a string (a list, a tuple, a numpy array, a tensor, a
    generator), else a ``TypeError`` naming ``name`` and ``what`` it should hold (before ``for v in value``
    fails, or iterates a string's letters)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a sequence of {what}, got {type(value).__name__}")
    return value


def check_instance(name: str, value: object, types: type | tuple[type, ...], what: str) -> Any:
    """``value`` if it is an instance of ``types``, else a ``TypeError`` naming ``name`` and ``what``
    it must be (a public entry point's check of an object argument, before attribute access fails deep inside)."""
    if not isinstance(value, types):
        raise TypeError(f"{name} must be {what}, got {type(value).__name__}")
    return value


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the numerics run in for an input of ``dtype``: float16/bfloat16 -> float32.

    FFTs, convolutions and iterative solvers in half precision are unsupported on CPU or
    inaccurate, so they run in float32 and results are cast back to the input's dtype.
    """
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def shape4(shape: Sequence[int] | torch.Size) -> tuple[int, int, int, int]:
    """An HW, CHW or BCHW shape as ``(B, C, H, W)``; every size must be >= 1."""
    s = tuple(int(v) for v in shape)
    if len(s) == 2:
        s = (1, 1) + s
    elif len(s) == 3:
        s = (1,) + s
    if len(s) != 4 or any(v < 1 for v in s):
        raise ValueError(f"shape must be (H, W), (C, H, W) or (B, C, H, W) with positive sizes, got {tuple(shape)}")
    b, c, h, w = s
    return b, c, h, w


def check_float_dtype(name: str, dtype: object) -> torch.dtype:
    """A floating-point ``torch.dtype`` (``TypeError`` naming ``name`` otherwise)."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"{name} must be a floating-point torch.dtype, got {dtype!r}")
    return dtype


def output_dtype(x: object, dtype: torch.dtype | None) -> torch.dtype:
    """The dtype of a result computed for input ``x``: ``dtype`` when given (floating), else that of
    ``x`` if it is a floating tensor, else ``torch.get_default_dtype()``."""
    if dtype is not None:
        return check_float_dtype("dtype", dtype)
    if isinstance(x, Tensor) and x.is_floating_point():
        return x.dtype
    return torch.get_default_dtype()


# ----------------------------------------------------------------------------------------
# size bounds: the one home of the limits that keep a call within memory (issue 9)
# ----------------------------------------------------------------------------------------
#: Largest kernel side K (px) of any PSF model: 1025² float32 = 4 MiB per kernel.
MAX_KERNEL_SIZE = 1025
#: Largest node grid per axis of the lens-blur layers and ``svblur-simulate``.
MAX_GRID = 64
#: Largest sub-pixel integration factor per axis a caller may ask for (the automatic choice
#: of :mod:`svblur.psf` stops at 8).
MAX_SUPERSAMPLE = 32
#: Largest sub-pixel grid side K·s of one kernel: 8200² float64 = 0.5 GiB for one kernel.
MAX_SUBPIXEL_SIDE = 8 * MAX_KERNEL_SIZE
#: Largest ``n_radial`` / ``n_angular`` of a ray quadrature (4096² ≈ 16.8 M rays per kernel).
MAX_RAYS = 4096
#: Largest node-kernel tensor (bytes) one call builds (a PSF field, the lens-blur layers).
MAX_KERNEL_BYTES = 2 * 2**30


def check_kernel_size(name: str, value: object) -> int:
    """A kernel side in ``[1, MAX_KERNEL_SIZE]`` (``ValueError``/``TypeError`` naming ``name``)."""
    k = check_positive_int(name, value)
    if k > MAX_KERNEL_SIZE:
        raise ValueError(f"{name} must be an integer in [1, {MAX_KERNEL_SIZE}], got {k}")
    return k


def resolve_kernel_size(kernel_size: Any, size: Any, *, stacklevel: int = 3, required: bool = True) -> Any:
    """``kernel_size``, or its deprecated name ``size`` (a DeprecationWarning pointing at the caller's
    caller: ``stacklevel`` counts from this function). Raises TypeError when both, or (``required``)
    neither, are given."""
    if size is not None:
        if kernel_size is not None:
            raise TypeError("give kernel_size or its deprecated name size, not both")
        warnings.warn("size= is deprecated: use kernel_size= (the one name for the kernel side across svblur)",
                      DeprecationWarning, stacklevel=stacklevel)
        return size
    if kernel_size is None and required:
        raise TypeError("kernel_size is required (the kernel side K in pixels)")
    return kernel_size


def renamed_argument(name: str, value: Any, old_name: str, old_value: Any, *, stacklevel: int = 3) -> Any:
    """``value``, or the one given under the deprecated ``old_name`` (a DeprecationWarning; ``stacklevel``
    counts from this function). Raises TypeError when both, or neither, are given."""
    if old_value is not None:
        if value is not None:
            raise TypeError(f"give {name} or its deprecated name {old_name}, not both")
        warnings.warn(f"{old_name}= is deprecated: use {name}=", DeprecationWarning, stacklevel=stacklevel)
        return old_value
    if value is None:
        raise TypeError(f"{name} is required")
    return value


def check_supersample(name: str, value: object, kernel_size: int) -> int:
    """A sub-pixel factor s in ``[1, min(MAX_SUPERSAMPLE, MAX_SUBPIXEL_SIDE // K)]``: one kernel's
    sub-pixel grid (K·s)² must fit in memory."""
    s = check_positive_int(name, value)
    top = max(1, min(MAX_SUPERSAMPLE, MAX_SUBPIXEL_SIDE // max(int(kernel_size), 1)))
    if s > top:
        raise ValueError(f"{name} must be an integer in [1, {top}] for kernel size {kernel_size} (the sub-pixel grid "
                         f"side K·s at most {MAX_SUBPIXEL_SIDE}, s at most {MAX_SUPERSAMPLE}), got {s}")
    return s


def check_ray_count(name: str, value: object, *, minimum: int = 1) -> int:
    """A ray-quadrature size (``n_radial``, ``n_angular``) in ``[minimum, MAX_RAYS]``."""
    n = check_positive_int(name, value, minimum=minimum)
    if n > MAX_RAYS:
        raise ValueError(f"{name} must be an integer in [{minimum}, {MAX_RAYS}], got {n}")
    return n


# ----------------------------------------------------------------------------------------
# the memory limit (issue 18): the estimated peak of a call is checked before any work
# ----------------------------------------------------------------------------------------
#: Environment variable of the memory limit: bytes, or a number with a unit (``"512MiB"``, ``"4GB"``).
MEMORY_LIMIT_ENV = "SVBLUR_MEMORY_LIMIT"
#: float64 pupil arrays a wave-optics kernel holds per pupil sample and wavelength while it is
#: built (ray values, OPD, amplitude, weights, their interpolation: psf/real_pupil.py, psf/diffraction.py).
PUPIL_ARRAYS = 10
#: Pupil samples across the diameter assumed when the automatic choice is not yet known: the
#: smallest the sampling rules pick (psf/diffraction.py MIN_PUPIL_SAMPLES), so the estimate is a lower bound.
MIN_PUPIL_SAMPLES_ESTIMATE = 64
_UNIT_BYTES = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "kib": 2**10, "m": 1e6, "mb": 1e6, "mib": 2**20,
               "g": 1e9, "gb": 1e9, "gib": 2**30, "t": 1e12, "tb": 1e12, "tib": 2**40}
_memory_limit: int | None = None


def parse_bytes(name: str, value: object) -> int:
    """A memory size: an int (bytes) or a string such as ``"2GiB"``, ``"512 MiB"``, ``"1.5e9"``; > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise TypeError(f"{name} must be a number of bytes or a string like '2GiB', got {type(value).__name__}")
    if isinstance(value, str):
        text = value.strip().lower().replace(" ", "")
        num = text.rstrip("kmgtib")
        unit = text[len(num):]
        try:
            v = float(num) * _UNIT_BYTES[unit]
        except (ValueError, KeyError):
            raise ValueError(f"{name} must be bytes or a number with a unit (B, KiB, MiB, GiB, TiB, kB, MB, GB, "
                             f"TB), got {value!r}") from None
    else:
        v = float(value)
    if not (math.isfinite(v) and v >= 1):
        raise ValueError(f"{name} must be a finite size >= 1 byte, got {value!r}")
    return int(v)


def memory_limit() -> int:
    """The most bytes one call may hold at its estimated peak: :func:`set_memory_limit`, else the
    environment variable ``SVBLUR_MEMORY_LIMIT``, else 2 GiB (:data:`MAX_KERNEL_BYTES`)."""
    if _memory_limit is not None:
        return _memory_limit
    env = os.environ.get(MEMORY_LIMIT_ENV)
    return MAX_KERNEL_BYTES if not env else parse_bytes(MEMORY_LIMIT_ENV, env)


def set_memory_limit(limit: int | str | None) -> int | None:
    """Set the memory limit of one call (bytes, or a string such as ``"8GiB"``); ``None`` restores
    the default (``SVBLUR_MEMORY_LIMIT``, else 2 GiB). Returns the previous setting (``None`` for
    the default), so ``old = set_memory_limit("8GiB"); ...; set_memory_limit(old)`` restores it.

    A PSF field or kernel call whose estimated peak memory exceeds the limit is refused before
    any work with a one-line ``ValueError`` naming the size and what to lower.
    """
    global _memory_limit
    previous = _memory_limit
    _memory_limit = None if limit is None else parse_bytes("limit", limit)
    return previous


def format_bytes(nbytes: float) -> str:
    """``nbytes`` in GiB, MiB or KiB (3 significant digits)."""
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= size:
            return f"{nbytes / size:.3g} {unit}"
    return f"{int(nbytes)} B"


def pupil_work_bytes(n_kernels: int, n_wavelengths: int, pupil_samples: int | None) -> int:
    """Estimated bytes of the float64 pupil arrays of ``n_kernels`` wave-optics kernels:
    ``n_kernels · n_wavelengths · n² · 8 · PUPIL_ARRAYS``, with ``n = pupil_samples`` or, when the
    sampling rules will choose it, :data:`MIN_PUPIL_SAMPLES_ESTIMATE` (a lower bound)."""
    n = MIN_PUPIL_SAMPLES_ESTIMATE if pupil_samples is None else int(pupil_samples)
    return int(n_kernels) * max(int(n_wavelengths), 1) * n * n * 8 * PUPIL_ARRAYS


def check_memory(nbytes: int, what: str, lower: str) -> int:
    """Refuse work whose estimated peak ``nbytes`` exceeds :func:`memory_limit`, before it starts:
    a one-line ``ValueError`` naming ``what`` needs the memory and the sizes to ``lower``."""
    limit = memory_limit()
    if nbytes > limit:
        raise ValueError(f"{what} would need about {format_bytes(nbytes)}; at most {format_bytes(limit)} per call: "
                         f"lower {lower} (or raise the limit: svblur.set_memory_limit, {MEMORY_LIMIT_ENV})")
    return int(nbytes)


def wavelength_count(psf_kwargs: dict) -> int:
    """Wavelengths a kernel call integrates: the last axis of ``wavelength_weights`` when given, else 1."""
    w = psf_kwargs.get("wavelength_weights")
    return int(w.shape[-1]) if isinstance(w, Tensor) and w.ndim else 1


def check_kernel_bytes(n_kernels: int, kernel_size: int, dtype: torch.dtype, what: str, *,
                       copies: int = 1, work_bytes: int = 0, work: str = "work memory") -> int:
    """Refuse, before allocating, ``n_kernels`` kernels of side K in ``dtype`` whose estimated peak
    exceeds :func:`memory_limit` (default 2 GiB, :data:`MAX_KERNEL_BYTES`).

    The peak is ``copies`` times the kernels plus ``work_bytes`` (what the computation holds
    besides them, e.g. :func:`pupil_work_bytes`, named ``work`` in the message). ``what`` names
    the sizes the caller can lower (e.g. ``"grid / kernel_size"``). Returns the estimated peak (bytes).
    """
    nbytes = int(n_kernels) * int(kernel_size) ** 2 * (torch.finfo(dtype).bits // 8)
    limit = memory_limit()
    peak = int(copies) * nbytes + int(work_bytes)
    if nbytes <= limit and peak <= limit:  # the messages are formed only when one is raised
        return peak
    where = f"at most {format_bytes(limit)} per call"
    raise_it = f" (or raise the limit: svblur.set_memory_limit, {MEMORY_LIMIT_ENV})"
    if nbytes > limit:
        raise ValueError(f"the kernels would take {format_bytes(nbytes)} ({n_kernels} kernels of {kernel_size}²); "
                         f"{where}: lower {what}{raise_it}")
    if peak > limit:
        extra = f", plus {format_bytes(work_bytes)} of {work}" if work_bytes else ""
        raise ValueError(f"computing the kernels would peak at about {format_bytes(peak)} ({n_kernels} kernels of "
                         f"{kernel_size}² take {format_bytes(nbytes)}, x{copies} while built{extra}); {where}: "
                         f"lower {what}{raise_it}")
    return peak


# ----------------------------------------------------------------------------------------
# warnings: they point at the user's call (issue 22)
# ----------------------------------------------------------------------------------------
_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__)) + os.sep
#: Frames skipped besides svblur's own: the module machinery a user's call passes through (nn.Module.__call__).
_FRAMEWORK_DIRS = (os.path.dirname(os.path.abspath(str(torch.__file__))) + os.sep,)


def user_stacklevel() -> int:
    """The ``stacklevel`` for ``warnings.warn`` in the calling function that points at the user's
    line: the first frame outside svblur (and outside torch's module machinery, e.g.
    ``nn.Module.__call__``, and kornia's augmentation base when installed).
    """
    frame = sys._getframe(1)  # the function that warns: stacklevel 1
    level = 1
    skip = (_PACKAGE_DIR,) + _FRAMEWORK_DIRS + _kornia_dirs()
    while frame is not None and frame.f_code.co_filename.startswith(skip):
        frame = frame.f_back  # type: ignore[assignment]
        level += 1
    return level


def _kornia_dirs() -> tuple[str, ...]:
    mod = sys.modules.get("kornia")
    path = getattr(mod, "__file__", None)
    return (os.path.dirname(os.path.abspath(path)) + os.sep,) if path else ()


class KernelExceedsImageWarning(UserWarning):
    """A kernel larger than the image with the zero boundary: light spread past the edge is lost."""


def kernel_exceeds_image(kernel_size: int, image_size: tuple[int, int], boundary: str) -> str | None:
    """The warning text when a kernel of side K exceeds the image (``K > min(H, W)``) with
    ``boundary="zero"`` (the output mean darkens: the light spread past the edge is lost), else ``None``."""
    H, W = image_size
    if boundary != "zero" or int(kernel_size) <= min(int(H), int(W)):
        return None
    return (f"kernel_size {kernel_size} exceeds the {H}x{W} image with boundary='zero': the light spread beyond "
            f"the edge is lost and the image darkens; use boundary='reflect' (or a smaller blur or a larger image)")
