"""Quadrature rules that several families use, computed once per order (issue 23: what does not
depend on the lens is not recomputed per call)."""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["gauss_legendre"]


def _legendre_nodes(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of the n-point Gauss–Legendre rule by Newton's method on P_n (three-term
    recurrence, Abramowitz & Stegun 22.7.10; start cos(π(i − ¼)/(n + ½)), Tricomi), in plain numpy.

    The rule of ``numpy.polynomial.legendre.leggauss`` (nodes to 1 ulp, weights to 4e-15 for n ≤ 64:
    its moments err by up to 7e-15, these by ≤ 3.3e-16; tests/test_diffraction.py holds both), without
    importing ``numpy.polynomial``: that import is 8 ms of a process's first kernel (issue 21, first
    builds). Symmetrised and normalised to Σw = 2 as leggauss does.
    """
    i = np.arange(1, n + 1, dtype=np.float64)
    x = np.cos(math.pi * (i - 0.25) / (n + 0.5))
    for _ in range(100):
        p0, p1 = np.ones_like(x), x.copy()
        for k in range(2, n + 1):
            p0, p1 = p1, ((2 * k - 1) * x * p1 - (k - 1) * p0) / k
        dp = n * (x * p1 - p0) / (x * x - 1.0)  # P_n'(x) from P_n and P_{n-1}
        step = p1 / dp if n > 0 else np.zeros_like(x)
        x = x - step
        if np.max(np.abs(step)) < 1e-16:
            break
    p0, p1 = np.ones_like(x), x.copy()
    for k in range(2, n + 1):
        p0, p1 = p1, ((2 * k - 1) * x * p1 - (k - 1) * p0) / k
    dp = n * (x * p1 - p0) / (x * x - 1.0)
    w = 2.0 / ((1.0 - x * x) * dp * dp)
    x = np.sort(x)
    w = w[::-1].copy()  # x descended from cos(): reverse the weights with it
    x = (x - x[::-1]) / 2
    w = (w + w[::-1]) / 2
    return x, w * (2.0 / w.sum())


#: The rules n = 1 … ``STORED_MAX`` as :func:`_legendre_nodes` computes them (little-endian float64; for
#: each n its n nodes, then its n weights), so that a process's first kernel reads its rules instead of
#: polishing them (0.2–0.5 ms a rule of a first diffraction or polar field, issue 21 item 3). Regenerate
#: with ``_stored_rules_computed().astype("<f8").tofile(path)``; the tests hold it to the computed rules.
_STORED_FILE = Path(__file__).with_name("lenses") / "data" / "gauss_legendre.f64"
STORED_MAX = 64


def _stored_rules_computed() -> np.ndarray:
    """Every stored rule, computed: n nodes then n weights for n = 1 … ``STORED_MAX``."""
    return np.concatenate([np.concatenate(_legendre_nodes(n)) for n in range(1, STORED_MAX + 1)])


@lru_cache(maxsize=1)
def _stored_rules() -> np.ndarray | None:
    """The stored rules (:data:`_STORED_FILE`), None where the file cannot be read or has another size."""
    try:
        raw = np.frombuffer(_STORED_FILE.read_bytes(), dtype="<f8")
    except OSError:
        return None
    return raw if raw.size == STORED_MAX * (STORED_MAX + 1) else None


@lru_cache(maxsize=64)
def _nodes(n: int) -> tuple[np.ndarray, np.ndarray]:
    raw = _stored_rules() if 1 <= n <= STORED_MAX else None
    if raw is not None:
        start = n * (n - 1)  # the rules before n: 2·(1 + … + (n − 1)) values
        xi, wi = raw[start:start + n].astype(np.float64), raw[start + n:start + 2 * n].astype(np.float64)
    else:
        xi, wi = _legendre_nodes(n)
    xi.setflags(write=False)
    wi.setflags(write=False)
    return xi, wi


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The n-point Gauss–Legendre nodes (ascending) and weights on [−1, 1] (the rule of
    ``numpy.polynomial.legendre.leggauss``, :func:`_legendre_nodes`), computed once per n; fresh copies
    (``torch.as_tensor`` may share and write them)."""
    xi, wi = _nodes(int(n))
    return xi.copy(), wi.copy()
