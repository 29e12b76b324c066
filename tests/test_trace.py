"""The ray tracer: quadrature exactness, Monte Carlo agreement, reproducibility, shapes."""
from __future__ import annotations

import math

import pytest
import torch

from _optics_cases import COEFS, FIELD_X, FIELD_Y, GEOM, relative_errors
from conftest import make_generator
from svblur.optics import Lens
from svblur.optics.trace import RaySpots, pupil_quadrature, ray_map, spot_moments, trace_spots

LENS = Lens(**COEFS, **GEOM, z2=0.93 * GEOM["z1"])


def test_quadrature_integrates_degree_9_disk_monomials_exactly():
    # E[ρx^i ρy^j] over the disk = 2 R^{i+j}/(i+j+2) (i-1)!!(j-1)!!/(i+j)!! for even i, j.
    R = torch.tensor(0.7, dtype=torch.float64)
    px, py, w = pupil_quadrature(R, 6, 10)

    def dfact(n):
        return 1 if n <= 0 else n * dfact(n - 2)

    for i in range(10):
        for j in range(10 - i):
            got = float((w * px**i * py**j).sum())
            even = 2 * 0.7 ** (i + j) / (i + j + 2) * dfact(i - 1) * dfact(j - 1) / dfact(i + j)
            want = 0.0 if (i % 2 or j % 2) else even
            assert got == pytest.approx(want, abs=1e-15), (i, j)
    pxs, pys, ws = pupil_quadrature(R, 6, 10, stagger=True)
    assert float((ws * pxs**4 * pys**2).sum()) == pytest.approx(float((w * px**4 * py**2).sum()), abs=1e-16)


def test_quadrature_moments_independent_of_resolution():
    a = spot_moments(trace_spots(LENS, FIELD_X, FIELD_Y, relative=True))
    b = spot_moments(trace_spots(LENS, FIELD_X, FIELD_Y, n_radial=6, n_angular=10, relative=True))
    assert max(relative_errors(a, b).values()) < 1e-11


def test_monte_carlo_agrees_within_its_standard_error():
    g = make_generator(3)
    n = 200_000
    spots = trace_spots(LENS, FIELD_X[1:3], FIELD_Y[1:3], method="monte_carlo", n_rays=n, generator=g, relative=True)
    mc = spot_moments(spots)
    ref = spot_moments(trace_spots(LENS, FIELD_X[1:3], FIELD_Y[1:3], relative=True))
    dx = spots.x - ref.mean_x[..., None]
    dy = spots.y - ref.mean_y[..., None]
    for got, want, sample in ((mc.mean_x, ref.mean_x, dx), (mc.mu20, ref.mu20, dx * dx),
                              (mc.mu02, ref.mu02, dy * dy), (mc.mu30, ref.mu30, dx**3)):
        se = sample.std(dim=-1) / math.sqrt(n)
        assert bool(((got - want).abs() < 5 * se + 1e-15).all())


def test_monte_carlo_generator_reproducible():
    a = trace_spots(LENS, 0.2, 0.1, method="monte_carlo", n_rays=1000, generator=make_generator(7))
    b = trace_spots(LENS, 0.2, 0.1, method="monte_carlo", n_rays=1000, generator=make_generator(7))
    c = trace_spots(LENS, 0.2, 0.1, method="monte_carlo", n_rays=1000, generator=make_generator(8))
    assert torch.equal(a.x, b.x) and not torch.equal(a.x, c.x)
    assert float(a.weight.sum()) == pytest.approx(1.0)


def test_ray_map_is_the_model_map():
    # Spot of an aberration-free, defocused lens = the exit-pupil disk scaled by (1 - r) M.
    lens = Lens(aperture_radius=0.5, pupil_magnification=1.5, z1=4.0, z2=3.0)
    px = torch.tensor([0.5, 0.0, -0.3], dtype=torch.float64)
    py = torch.tensor([0.0, 0.5, 0.2], dtype=torch.float64)
    sx, sy = ray_map(lens, torch.tensor(0.4, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64), px, py)
    assert torch.allclose(sx, 0.75 * 0.4 + 0.25 * 1.5 * px) and torch.allclose(sy, 0.25 * 1.5 * py)
    # Pure distortion in focus: every ray lands on x*(1 - E θ²).
    lens = Lens(E=0.5, aperture_radius=0.5, pupil_magnification=1.5, z1=4.0, z2=4.0)
    sx, sy = ray_map(lens, torch.tensor(0.4, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64), px, py)
    theta = 1.5 * 0.4 / 4.0
    assert torch.allclose(sx, torch.full_like(sx, 0.4 * (1 - 0.5 * theta**2)), rtol=1e-14)


def test_spot_symmetric_under_sign_of_m():
    a = trace_spots(LENS, 0.3, -0.2)
    b = trace_spots(LENS.replace(pupil_magnification=-LENS.pupil_magnification), 0.3, -0.2)
    # Same ray set (each ray maps to the one through -ρ): equal sorted coordinates.
    assert torch.allclose(torch.sort(a.x).values, torch.sort(b.x).values, atol=1e-14)


def test_shapes_and_broadcasting():
    lens = LENS.replace(B=torch.tensor([[-0.04], [0.0]]))
    s = trace_spots(lens, FIELD_X, FIELD_Y, n_radial=4, n_angular=8)
    assert isinstance(s, RaySpots) and s.x.shape == (2, 5, 32) and s.weight.shape == (2, 5, 32)
    assert torch.allclose(s.weight.sum(-1), torch.ones(2, 5, dtype=torch.float64))
    inf = trace_spots(LENS.replace(z1=math.inf), 0.1, 0.0, plane="sensor")
    assert torch.isfinite(inf.x).all()


@pytest.mark.parametrize("kw,err", [
    (dict(method="grid"), ValueError),
    (dict(plane="pupil"), ValueError),
    (dict(n_radial=0), ValueError),
    (dict(method="monte_carlo", n_rays=0), ValueError),
    (dict(method="monte_carlo", generator=3), TypeError),
])
def test_bad_input(kw, err):
    with pytest.raises(err):
        trace_spots(LENS, 0.1, 0.1, **kw)
    with pytest.raises(TypeError):
        spot_moments((1, 2))
