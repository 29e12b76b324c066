"""Keep methods out of ``torch.compile`` graphs without importing ``torch._dynamo`` up front.

``@torch.compiler.disable`` imports ``torch._dynamo`` when the decorated class is defined: over a
second (measured 1.35 s on the 2-core development machine) that every ``import svblur``, CLI
subprocess and test collection paid although only a caller of ``torch.compile`` needs it.
:func:`eager_under_compile` marks a method the same way, but only once ``torch._dynamo`` is
imported (by ``torch.compile`` or anything else): at class definition when it already is,
otherwise from a one-shot import hook that runs right after ``torch._dynamo`` finishes loading,
before anything can be traced. Until then the method is the plain function (no wrapper, no
per-call cost); afterwards it is exactly ``torch.compiler.disable(method)``, so a compiled
caller runs it eagerly (one graph break), as before.
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["eager_under_compile"]

_DYNAMO = "torch._dynamo"
_PENDING: list[tuple[type, str]] = []
_LOCK = threading.Lock()


def _disable(owner: type, name: str) -> None:
    import torch  # the caller has imported it: only the module object is looked up

    fn = owner.__dict__[name]
    if not getattr(fn, "_torchdynamo_disable", False):
        setattr(owner, name, torch.compiler.disable(fn))


def _flush() -> None:
    """Disable every pending method (``torch._dynamo`` is loaded now)."""
    with _LOCK:
        pending = list(_PENDING)
        _PENDING.clear()
    for owner, name in pending:
        _disable(owner, name)


class _ThenDisable(importlib.abc.Loader):
    """``torch._dynamo``'s own loader, followed by :func:`_flush` (then it steps aside)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> Any:
        return self.inner.create_module(spec)

    def exec_module(self, module: Any) -> None:
        try:
            self.inner.exec_module(module)
        finally:
            module.__loader__ = self.inner
            if module.__spec__ is not None:
                module.__spec__.loader = self.inner
        _flush()

    def __getattr__(self, name: str) -> Any:  # get_source, is_package, resource readers
        return getattr(self.inner, name)


class _WatchDynamo(importlib.abc.MetaPathFinder):
    """Meta-path finder that only wraps the loader of ``torch._dynamo`` (once, then removes itself)."""

    def find_spec(self, fullname: str, path: Any, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if fullname != _DYNAMO:
            return None
        with _LOCK:
            if self in sys.meta_path:
                sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is None or spec.loader is None:
            return None
        spec.loader = _ThenDisable(spec.loader)
        return spec


_WATCH = _WatchDynamo()


def eager_under_compile(fn: Callable[..., Any]) -> Any:
    """Method decorator: ``torch.compiler.disable``, applied once ``torch._dynamo`` is imported.

    Parameters
    ----------
    fn : callable
        A function defined in a class body (a method).

    Returns
    -------
    A marker that :meth:`object.__set_name__` replaces by ``fn`` itself on the class (or by
    ``torch.compiler.disable(fn)`` if ``torch._dynamo`` is already imported).
    """
    return _Marker(fn)


class _Marker:
    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn

    def __set_name__(self, owner: type, name: str) -> None:
        setattr(owner, name, self.fn)
        with _LOCK:
            loaded = _DYNAMO in sys.modules
            if not loaded:
                _PENDING.append((owner, name))
                if _WATCH not in sys.meta_path:
                    sys.meta_path.insert(0, _WATCH)
        if loaded:
            _disable(owner, name)
