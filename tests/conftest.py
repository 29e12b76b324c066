"""Shared test configuration: the ``--device`` option and ``device`` fixture, fixed hypothesis
seeds, and the hypothesis strategy of lens fields used by the property tests.

``python -m pytest --device cuda`` runs the device-aware tests (those taking the ``device``
fixture) on the GPU and compares them with CPU references; the default is ``cpu``.
"""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# Reproducible property tests: the same examples in every run and process.
settings.register_profile("svblur", derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("svblur")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--device", action="store", default="cpu",
                     help="torch device for the device-aware tests (cpu, cuda, cuda:1, ...); default cpu")


@pytest.fixture(scope="session")
def device(request: pytest.FixtureRequest) -> torch.device:
    """The device of ``--device``; the tests that take it are skipped if that device is absent."""
    dev = torch.device(request.config.getoption("--device"))
    if dev.type == "cuda" and not torch.cuda.is_available():
        pytest.skip(f"--device {dev} given but CUDA is not available")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        pytest.skip(f"--device {dev} given but MPS is not available")
    return dev


@pytest.fixture(scope="session")
def accelerator(device: torch.device) -> torch.device:
    """The ``--device`` when it is not the CPU (for tests comparing a device with the CPU); else skip."""
    if device.type == "cpu":
        pytest.skip("compares a device with the CPU: run with --device cuda")
    return device


def lens_fields(
    *,
    B: float = 0.1,
    C: float = 0.5,
    D: float = 0.5,
    E: float = 1.0,
    F: float = 0.1,
    aperture_radius: tuple[float, float] = (0.05, 2.0),
    magnification: tuple[float, float] = (0.2, 3.0),
    z1: tuple[float, float] = (1.0, 50.0),
    z2: tuple[float, float] = (0.5, 50.0),
) -> st.SearchStrategy[dict[str, float]]:
    """Keyword arguments of a random ``Lens``: coefficients in ±bound, pupil magnification of
    either sign, z1 finite of either sign or infinite (the model's whole domain)."""
    return st.fixed_dictionaries(dict(
        B=st.floats(-B, B), C=st.floats(-C, C), D=st.floats(-D, D), E=st.floats(-E, E), F=st.floats(-F, F),
        aperture_radius=st.floats(*aperture_radius),
        pupil_magnification=st.floats(*magnification) | st.floats(-magnification[1], -magnification[0]),
        z1=st.floats(*z1) | st.floats(-z1[1], -z1[0]) | st.just(math.inf), z2=st.floats(*z2),
    ))
