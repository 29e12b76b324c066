"""The ``Examples`` sections of svblur's docstrings run as written (doctest), module by module."""
from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import svblur


def _modules_with_examples() -> list[str]:
    """svblur's modules (imported) whose own docstrings hold examples."""
    names = ["svblur"] + [info.name for info in pkgutil.walk_packages(svblur.__path__, prefix="svblur.")]
    finder = doctest.DocTestFinder(exclude_empty=True)
    return sorted(n for n in names if any(t.examples for t in finder.find(importlib.import_module(n), n)))


pytestmark = pytest.mark.cpu_only(reason="docstring examples print CPU tensors (torch's default device)")
MODULES = _modules_with_examples()


def test_the_main_entry_points_have_examples():
    from svblur import PSFField, SpatiallyVaryingBlur, deconvolve, psf_kernel

    for obj in (psf_kernel, PSFField, SpatiallyVaryingBlur, deconvolve):
        assert obj.__doc__ is not None and ">>> " in obj.__doc__, obj.__name__


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in (t for t in finder.find(module, name) if t.examples):
        runner.run(test, clear_globs=True)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name} (output above)"
