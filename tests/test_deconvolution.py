"""Tests of svblur.deconvolution: convergence, exactness against dense solves, hard cases, errors.

The solvers only need an operator with ``op(x)`` and ``op.adjoint(y)``. Most tests use small
operators defined here (a shift-invariant zero-boundary convolution, a dense matrix, the
identity) so that they do not depend on the optics model; the last group uses
``svblur.SpatiallyVaryingBlur`` with a field of Gaussian kernels built directly in the test.
"""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from conftest import make_generator
from svblur.deconvolution import (
    DeconvolutionResult,
    conjugate_gradient,
    deconvolve,
    estimate_noise_sigma,
    richardson_lucy,
    total_variation,
)

SOLVERS = {
    "richardson_lucy": richardson_lucy,
    "conjugate_gradient": conjugate_gradient,
    "total_variation": total_variation,
}


# ----------------------------------------------------------------------------------------
# test operators and images
# ----------------------------------------------------------------------------------------


def gaussian_kernel(sigma: float, size: int, dtype=torch.float64) -> torch.Tensor:
    r = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * sigma**2))
    return (g / g.sum()).to(dtype)


class ConvOp:
    """Shift-invariant blur y[t] = sum_s h[t - s] x[s] with a zero boundary (same-size output)."""

    def __init__(self, kernel: torch.Tensor) -> None:
        self.kernel = kernel
        self.pad = kernel.shape[-1] // 2

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        k = self.kernel.flip(-1, -2).to(x)[None, None].expand(x.shape[1], 1, -1, -1)
        return F.conv2d(x, k, padding=self.pad, groups=x.shape[1])

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        k = self.kernel.to(y)[None, None].expand(y.shape[1], 1, -1, -1)
        return F.conv2d(y, k, padding=self.pad, groups=y.shape[1])


class DenseOp:
    """A dense matrix acting on flattened (C, H, W) images of one fixed shape."""

    def __init__(self, matrix: torch.Tensor, shape: tuple[int, int, int]) -> None:
        self.matrix = matrix
        self.shape = shape

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[1:]) != self.shape:
            raise ValueError(f"DenseOp expects images of shape {self.shape}, got {tuple(x.shape[1:])}")
        return (x.flatten(1) @ self.matrix.T.to(x)).reshape(x.shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        if tuple(y.shape[1:]) != self.shape:
            raise ValueError(f"DenseOp expects images of shape {self.shape}, got {tuple(y.shape[1:])}")
        return (y.flatten(1) @ self.matrix.to(y)).reshape(y.shape)


class IdentityOp:
    def __call__(self, x):
        return x.clone()

    def adjoint(self, y):
        return y.clone()


def dense_matrix(op, shape, dtype=torch.float64) -> torch.Tensor:
    """Materialise op on (1, C, H, W) images: column j = op(e_j)."""
    n = math.prod(shape)
    eye = torch.eye(n, dtype=dtype).reshape(n, *shape)
    return op(eye).reshape(n, n).T


def make_image(size: int = 48, dtype=torch.float64) -> torch.Tensor:
    """A piecewise-smooth test image in [0.1, 0.9]: camera man, area-downsampled."""
    from skimage import data

    cam = torch.tensor(data.camera() / 255.0, dtype=torch.float64)[None, None]
    cam = F.adaptive_avg_pool2d(cam[..., 96:416, 96:416], size)
    return (0.1 + 0.8 * cam).to(dtype)


def psnr(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float(10 * torch.log10(1.0 / ((x.double() - ref.double()) ** 2).mean()))


@pytest.fixture(scope="module")
def problem():
    """Camera 48^2, Gaussian blur sigma 1.5 px (zero boundary), noise sigma 0.002."""
    x = make_image(48)
    op = ConvOp(gaussian_kernel(1.5, 11))
    gen = make_generator(1)
    y = op(x) + 0.002 * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    return x, op, y.clamp_min(0), 0.002


def error_trace(solver, y, op, x_true, **kw):
    errors = []
    res = solver(y, op, callback=lambda k, xk, info: errors.append(float((xk - x_true).norm())), **kw)
    return res, errors


def test_test_operators_are_exact_adjoints():
    gen = make_generator(0)
    op = ConvOp(gaussian_kernel(1.3, 7) + 0.01 * torch.rand(7, 7, generator=gen, dtype=torch.float64))
    x = torch.randn(2, 3, 17, 13, generator=gen, dtype=torch.float64)
    y = torch.randn(2, 3, 17, 13, generator=gen, dtype=torch.float64)
    assert float((op(x) * y).sum()) == pytest.approx(float((x * op.adjoint(y)).sum()), rel=1e-12)


# ----------------------------------------------------------------------------------------
# convergence and restoration quality, per solver
# ----------------------------------------------------------------------------------------

# Stated PSNR gains over the blurred data on `problem` (48^2 camera, blur 1.5 px, noise 0.002).
# Measured: RL 30 it +3.9 dB, CG (discrepancy weight) +3.8 dB, TV (default weight) +4.3 dB.
GAINS = {"richardson_lucy": 3.0, "conjugate_gradient": 3.0, "total_variation": 3.0}
KW = {
    "richardson_lucy": {"n_iter": 30, "tol": 0.0},
    "conjugate_gradient": {"noise_sigma": 0.002},
    "total_variation": {"noise_sigma": 0.002, "n_iter": 60},
}


@pytest.mark.parametrize("name", list(SOLVERS))
def test_error_decreases_monotonically_then_psnr_gain(problem, name):
    x, op, y, _ = problem
    res, errors = error_trace(SOLVERS[name], y, op, x, **KW[name])
    assert isinstance(res, DeconvolutionResult) and res.method == name
    first = errors[:6]
    assert len(first) == 6
    assert all(b < a for a, b in zip(first, first[1:], strict=False)), first
    gain = psnr(res.image, x) - psnr(y, x)
    assert gain >= GAINS[name], (name, gain)
    assert len(res.history["residual"]) == res.iterations
    assert len(res.history["objective"]) == res.iterations


def test_richardson_lucy_conserves_flux(problem):
    x, op, y, _ = problem
    sums = []
    richardson_lucy(y, op, n_iter=15, tol=0.0, callback=lambda k, xk, info: sums.append(float(op(xk).sum())))
    # sum(A x_k) = sum(y) for every k >= 1 (normalisation by A^T 1), though A^T 1 < 1 at the edges
    assert float(op.adjoint(torch.ones_like(y)).min()) < 0.7
    for s in sums:
        assert s == pytest.approx(float(y.sum()), rel=1e-10)


def test_richardson_lucy_normalisation_leaves_no_edge_artefact():
    # A constant scene blurred with a zero boundary is dark at the edges; the A^T 1-normalised
    # RL update keeps the true constant scene as its fixed point, edges included.
    op = ConvOp(gaussian_kernel(2.0, 13))
    x = torch.full((1, 1, 32, 32), 0.6, dtype=torch.float64)
    y = op(x)
    assert float(y[..., 0, 0]) < 0.3  # the data's corner is dark
    res = richardson_lucy(y, op, n_iter=5, tol=0.0, x0=x)
    torch.testing.assert_close(res.image, x, rtol=1e-12, atol=1e-12)
    # and from the default start it converges towards it everywhere, corners included
    res = richardson_lucy(y, op, n_iter=300, tol=0.0)
    assert float((res.image - x).abs().max()) < 0.05


def test_richardson_lucy_tv_term_improves_noisy_restoration():
    x = make_image(48)
    op = ConvOp(gaussian_kernel(1.5, 11))
    gen = make_generator(3)
    y = (op(x) + 0.03 * torch.randn(x.shape, generator=gen, dtype=x.dtype)).clamp_min(0)
    plain = richardson_lucy(y, op, n_iter=60, tol=0.0)
    tv = richardson_lucy(y, op, n_iter=60, tol=0.0, tv_weight=0.01)
    assert psnr(tv.image, x) > psnr(plain.image, x) + 0.3
    assert float(tv.image.min()) >= 0


def test_richardson_lucy_discrepancy_stop(problem):
    x, op, y, sigma = problem
    res = richardson_lucy(y, op, n_iter=500, tol=0.0, noise_sigma=sigma)
    assert res.converged and res.params["stop"] == "discrepancy"
    n = y.numel()
    assert float((op(res.image) - y).norm()) <= sigma * math.sqrt(n) * (1 + 1e-9)
    # the history ends at the returned iterate; the one before it was still above the target
    assert res.history["residual"][-1] * float(y.norm()) <= sigma * math.sqrt(n) * (1 + 1e-9)
    assert res.history["residual"][-2] * float(y.norm()) > sigma * math.sqrt(n)


@pytest.mark.parametrize("penalty", ["identity", "gradient"])
def test_cg_matches_dense_solve_of_the_normal_equations(penalty):
    gen = make_generator(0)
    shape = (1, 6, 5)
    op = ConvOp(gaussian_kernel(1.0, 5))
    A = dense_matrix(op, shape)
    if penalty == "identity":
        LtL = torch.eye(30, dtype=torch.float64)
    else:
        from svblur.deconvolution._differences import div, grad

        eye = torch.eye(30, dtype=torch.float64).reshape(30, *shape)
        LtL = (-div(*grad(eye))).reshape(30, 30).T
    y = torch.rand((1, *shape), generator=gen, dtype=torch.float64)
    lam = 0.05
    dense = torch.linalg.solve(A.T @ A + lam * LtL, A.T @ y.flatten())
    res = conjugate_gradient(y, op, weight=lam, penalty=penalty, n_iter=200, tol=1e-13)
    assert res.converged
    torch.testing.assert_close(res.image.flatten(), dense, rtol=1e-9, atol=1e-10)
    # a generic dense operator gives the same solution as the convolution it materialises
    res_dense = conjugate_gradient(y, DenseOp(A, shape), weight=lam, penalty=penalty, n_iter=200, tol=1e-13)
    torch.testing.assert_close(res_dense.image, res.image, rtol=1e-9, atol=1e-10)


def test_cg_discrepancy_rule_hits_the_noise_level(problem):
    x, op, y, sigma = problem
    res = conjugate_gradient(y, op, noise_sigma=sigma)
    assert res.params["weight_rule"] == "discrepancy"
    r = float((op(res.image) - y).norm()) / math.sqrt(y.numel())
    assert r == pytest.approx(sigma, rel=0.05)


def test_cg_objective_decreases(problem):
    x, op, y, _ = problem
    res = conjugate_gradient(y, op, weight=1e-3, penalty="gradient", n_iter=40, tol=0.0)
    obj = res.history["objective"]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(obj, obj[1:], strict=False))


def test_tv_fista_is_monotone(problem):
    x, op, y, _ = problem
    fista = total_variation(y, op, weight=2e-4, n_iter=60, tol=0.0)
    obj = fista.history["objective"]
    assert len(obj) == 60 and all(b <= a for a, b in zip(obj, obj[1:], strict=False))
    assert float(fista.image.min()) >= 0  # the constraint x >= 0 holds exactly


@pytest.mark.slow
def test_tv_fista_agrees_with_pdhg(problem):
    x, op, y, _ = problem
    lam = 2e-4
    fista = total_variation(y, op, weight=lam, n_iter=150, tol=0.0)
    obj = fista.history["objective"]
    assert all(b <= a for a, b in zip(obj, obj[1:], strict=False))
    pdhg = total_variation(y, op, weight=lam, n_iter=1000, tol=0.0, algorithm="pdhg")
    # same problem, two algorithms: objectives agree to 1% and the images are close (away from
    # the poorly determined zero-boundary margin, where both still move)
    assert pdhg.history["objective"][-1] == pytest.approx(obj[-1], rel=1e-2)
    inner = (pdhg.image - fista.image).abs()[..., 8:-8, 8:-8]
    assert float(inner.mean()) < 3e-3 and float(inner.max()) < 3e-2, (float(inner.mean()), float(inner.max()))
    # the constraint x >= 0 holds exactly
    assert float(fista.image.min()) >= 0 and float(pdhg.image.min()) >= 0


@pytest.mark.slow
def test_tv_fista_beats_pdhg_per_iteration(problem):
    x, op, y, _ = problem
    lam = 2e-4
    ref = total_variation(y, op, weight=lam, n_iter=400, tol=0.0).history["objective"][-1]
    f = total_variation(y, op, weight=lam, n_iter=30, tol=0.0).history["objective"][-1]
    p = total_variation(y, op, weight=lam, n_iter=30, tol=0.0, algorithm="pdhg").history["objective"][-1]
    assert f - ref < 0.5 * (p - ref)


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_tv_without_weight_and_bounds_is_least_squares():
    gen = make_generator(2)
    shape = (1, 5, 5)
    op = ConvOp(gaussian_kernel(0.6, 3))  # condition number 6.4: FISTA reaches 1e-7 in 500 steps
    A = dense_matrix(op, shape)
    y = torch.rand((1, *shape), generator=gen, dtype=torch.float64)
    ls = torch.linalg.lstsq(A, y.flatten()).solution
    res = total_variation(y, op, weight=0.0, bounds=None, n_iter=500, tol=0.0, n_inner=1)
    torch.testing.assert_close(res.image.flatten(), ls, rtol=0, atol=1e-5)


@pytest.mark.slow  # 0.4-1 s: in the slow tier to keep the fast one under 60 s
def test_discrepancy_weight_search_for_tv(problem):
    x, op, y, sigma = problem
    res = total_variation(y, op, weight="discrepancy", noise_sigma=sigma, n_iter=60)
    r = float((op(res.image) - y).norm()) / math.sqrt(y.numel())
    assert r == pytest.approx(sigma, rel=0.1)


# ----------------------------------------------------------------------------------------
# batches, ranks, dtypes, devices
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SOLVERS))
def test_batch_equals_individual_solves(name):
    op = ConvOp(gaussian_kernel(1.2, 7))
    gen = make_generator(4)
    x = torch.stack([make_image(24)[0], 0.5 * make_image(24)[0].flip(-1)])
    y = (op(x) + 0.01 * torch.randn(x.shape, generator=gen, dtype=x.dtype)).clamp_min(0)
    kw = {"n_iter": 12, "tol": 0.0}
    if name != "richardson_lucy":
        kw["weight"] = 1e-3
    if name == "total_variation":
        kw["op_norm"] = 1.0  # the power-iteration estimate depends on the batch's random start
    batch = SOLVERS[name](y, op, **kw)
    for i in range(2):
        single = SOLVERS[name](y[i : i + 1], op, **kw)
        torch.testing.assert_close(batch.image[i : i + 1], single.image, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("name", list(SOLVERS))
def test_rank_and_dtype_follow_the_input(name):
    op = ConvOp(gaussian_kernel(1.0, 5))
    x = make_image(16, torch.float32)
    for shaped in (x[0, 0], x[0], x.expand(2, 3, -1, -1).contiguous()):
        res = SOLVERS[name](op(shaped if shaped.ndim == 4 else shaped.reshape(1, -1, 16, 16)).reshape(shaped.shape),
                            op, n_iter=5)
        assert res.image.shape == shaped.shape and res.image.dtype == torch.float32
    y16 = op(x).to(torch.bfloat16)
    res = SOLVERS[name](y16, op, n_iter=5)
    assert res.image.dtype == torch.bfloat16 and torch.isfinite(res.image.float()).all()


def _hard_cases(dtype):
    size = 24
    op_blur = ConvOp(gaussian_kernel(1.5, 9))
    zero = torch.zeros(1, 1, size, size, dtype=dtype)
    const = torch.full((1, 1, size, size), 0.5, dtype=dtype)
    scene = make_image(size, dtype) * 3.0
    saturated = op_blur(scene).clamp(max=1.0)  # a sensor clipped at 1 over most of the frame
    return {
        "zero": (zero, op_blur),
        "constant": (op_blur(const), op_blur),
        "saturated": (saturated, op_blur),
        "delta_field": (make_image(size, dtype), IdentityOp()),
        "tiny": (torch.full((1, 1, size, size), 1e-30, dtype=dtype), op_blur),
    }


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", ["zero", "constant", "saturated", "delta_field", "tiny"])
@pytest.mark.parametrize("name", list(SOLVERS))
def test_hard_cases_stay_finite(name, case, dtype):
    y, op = _hard_cases(dtype)[case]
    res = SOLVERS[name](y, op, n_iter=20)
    assert res.image.dtype == dtype
    assert torch.isfinite(res.image).all(), (name, case)
    assert all(math.isfinite(v) for vals in res.history.values() for v in vals)
    if case == "zero":
        assert float(res.image.abs().max()) == 0.0
    if case == "delta_field":
        # identity operator: every solver returns (close to) the data
        assert float((res.image - y).abs().max()) < 0.05
    if name in ("richardson_lucy", "total_variation"):
        assert float(res.image.min()) >= 0


def test_identity_operator_is_solved_exactly_by_cg():
    y = make_image(16)
    res = conjugate_gradient(y, IdentityOp(), weight=0.0)
    torch.testing.assert_close(res.image, y)
    assert res.iterations == 1


@pytest.mark.parametrize("name", list(SOLVERS))
def test_runs_on_the_device(name, device):
    op = ConvOp(gaussian_kernel(1.0, 5).to(device))
    x = make_image(32).to(device)
    y = op(x)
    res = SOLVERS[name](y, op, n_iter=10)
    assert res.image.device.type == device.type and torch.isfinite(res.image).all()
    assert psnr(res.image.cpu(), x.cpu()) > psnr(y.cpu(), x.cpu())  # it restores, on any device


# ----------------------------------------------------------------------------------------
# stopping, callbacks, deconvolve
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SOLVERS))
def test_callback_can_stop_and_tol_stops_early(problem, name):
    x, op, y, _ = problem
    kw = {} if name == "richardson_lucy" else {"weight": 1e-3}
    res = SOLVERS[name](y, op, n_iter=50, tol=0.0, callback=lambda k, xk, info: k == 2, **kw)
    assert res.iterations == 3 and res.converged and res.params["stop"] == "callback"
    res = SOLVERS[name](y, op, n_iter=500, tol=1e-2, **kw)
    assert res.converged and res.params["stop"] == "tol" and res.iterations < 500
    assert res.history["change"][-1] < 1e-2


def test_deconvolve_dispatch(problem):
    x, op, y, sigma = problem
    assert deconvolve(y, op, n_iter=3).method == "total_variation"
    assert deconvolve(y, op, noise="poisson", n_iter=3).method == "richardson_lucy"
    assert deconvolve(y, op, "cg", weight=1e-3).method == "conjugate_gradient"
    assert deconvolve(y, op, "rl", n_iter=2).method == "richardson_lucy"
    res = deconvolve(y, op)  # only y and op: documented defaults
    assert psnr(res.image, x) > psnr(y, x) + 2.0
    assert res.params["noise_sigma_source"].startswith("estimated")


def test_estimate_noise_sigma():
    gen = make_generator(5)
    noise = 0.05 * torch.randn(2, 1, 64, 64, generator=gen, dtype=torch.float64)
    smooth = ConvOp(gaussian_kernel(2.0, 11))(make_image(64).expand(2, 1, -1, -1))
    est = estimate_noise_sigma(smooth + noise)
    assert est.shape == (2,)
    torch.testing.assert_close(est, torch.full((2,), 0.05, dtype=torch.float64), rtol=0.1, atol=0)
    assert estimate_noise_sigma((smooth + noise)[0, 0]).ndim == 0


# ----------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------


class NoAdjoint:
    def __call__(self, x):
        return x


@pytest.mark.parametrize("name", list(SOLVERS))
def test_validation_errors(problem, name):
    x, op, y, _ = problem
    solve = SOLVERS[name]
    with pytest.raises(TypeError, match="y must be a torch.Tensor"):
        solve(y.cpu().numpy(), op)
    with pytest.raises(TypeError, match="floating-point"):
        solve(y.to(torch.int64), op)
    with pytest.raises(TypeError, match="op must be a linear operator"):
        solve(y, NoAdjoint())
    with pytest.raises(ValueError, match="y must be finite"):
        solve(torch.where(y > 0.5, torch.nan, y), op)
    with pytest.raises(ValueError, match="does not match the operator"):
        solve(y, DenseOp(torch.eye(25, dtype=torch.float64), (1, 5, 5)))
    with pytest.raises(ValueError, match="n_iter must be an integer >= 1"):
        solve(y, op, n_iter=0)
    with pytest.raises(ValueError, match="tol must be >= 0"):
        solve(y, op, tol=-1.0)
    with pytest.raises(ValueError, match="noise_sigma must be a finite number > 0"):
        solve(y, op, noise_sigma=0.0)
    with pytest.raises(ValueError, match="x0 must have the shape"):
        solve(y, op, x0=torch.zeros(1, 1, 5, 5, dtype=y.dtype))
    with pytest.raises(TypeError, match="callback must be callable"):
        solve(y, op, callback=3)
    with pytest.raises(ValueError, match="y must have shape"):
        solve(y[0, 0, 0], op)


def test_method_specific_validation(problem):
    x, op, y, _ = problem
    with pytest.raises(ValueError, match=r"y must be >= 0 .*clip_negative"):
        richardson_lucy(y - 0.1, op)
    assert torch.isfinite(richardson_lucy(y - 0.1, op, clip_negative=True, n_iter=3).image).all()
    with pytest.raises(ValueError, match="x0 must be >= 0"):
        richardson_lucy(y, op, x0=-torch.ones_like(y))
    with pytest.raises(ValueError, match="tv_weight must be >= 0"):
        richardson_lucy(y, op, tv_weight=-0.1)
    with pytest.raises(ValueError, match="tv_epsilon must be a finite number > 0"):
        richardson_lucy(y, op, tv_weight=0.01, tv_epsilon=0.0)
    with pytest.raises(ValueError, match="discrepancy_tau must be >= 0.5"):
        richardson_lucy(y, op, noise_sigma=0.01, discrepancy_tau=0.1)
    with pytest.raises(ValueError, match="non-negative operator"):
        richardson_lucy(y, (lambda v: -v, lambda v: -v))
    with pytest.raises(ValueError, match="weight must be >= 0"):
        conjugate_gradient(y, op, weight=-1.0)
    with pytest.raises(ValueError, match="penalty must be one of"):
        conjugate_gradient(y, op, penalty="laplace")
    with pytest.raises(ValueError, match="algorithm must be one of"):
        total_variation(y, op, algorithm="admm")
    with pytest.raises(ValueError, match="bounds must satisfy lower < upper"):
        total_variation(y, op, bounds=(1.0, 0.0))
    with pytest.raises(ValueError, match="op_norm must be a finite number > 0"):
        total_variation(y, op, op_norm=0.0)
    with pytest.raises(ValueError, match="n_inner must be an integer >= 1"):
        total_variation(y, op, n_inner=0)
    with pytest.raises(ValueError, match="weight must be one of"):
        total_variation(y, op, weight="gcv")
    with pytest.raises(ValueError, match="method must be one of"):
        deconvolve(y, op, method="wiener")
    with pytest.raises(ValueError, match="noise must be one of"):
        deconvolve(y, op, noise="laplace")
    with pytest.raises(TypeError, match="deconvolve.*unexpected keyword"):
        deconvolve(y, op, "rl", weight=1.0)
    with pytest.raises(ValueError, match="non-finite values"):
        total_variation(y, (lambda v: v * torch.inf, lambda v: v * torch.inf))


# ----------------------------------------------------------------------------------------
# with svblur.SpatiallyVaryingBlur: a known field of Gaussian kernels, built here
# ----------------------------------------------------------------------------------------


def gaussian_field(grid: int, size: int, sigma_centre: float, sigma_corner: float) -> torch.Tensor:
    """[grid, grid, size, size] Gaussian kernels whose width grows with the distance from the
    centre, elongated radially (like an off-axis lens PSF)."""
    r = torch.arange(size, dtype=torch.float64) - size // 2
    u = (torch.arange(grid, dtype=torch.float64) + 0.5) / grid * 2 - 1  # node positions in [-1, 1]
    kernels = torch.empty(grid, grid, size, size, dtype=torch.float64)
    for i in range(grid):
        for j in range(grid):
            rho = math.hypot(u[i], u[j]) / math.sqrt(2)
            s_rad = sigma_centre + (sigma_corner - sigma_centre) * rho**2
            theta = math.atan2(float(u[i]), float(u[j]))
            c, s = math.cos(theta), math.sin(theta)
            along = r[None, :] * c + r[:, None] * s  # x = column, y = row
            across = -r[None, :] * s + r[:, None] * c
            g = torch.exp(-0.5 * (along**2 / s_rad**2 + across**2 / sigma_centre**2))
            kernels[i, j] = g / g.sum()
    return kernels


@pytest.fixture(scope="module")
def sv_problem():
    from svblur.operator.blur import SpatiallyVaryingBlur

    x = make_image(48)
    kernels = gaussian_field(4, 11, 0.8, 2.4)
    op = SpatiallyVaryingBlur(kernels)
    gen = make_generator(7)
    y = (op(x) + 0.003 * torch.randn(x.shape, generator=gen, dtype=x.dtype)).clamp_min(0)
    centre = SpatiallyVaryingBlur(kernels[1:3, 1:3].mean(dim=(0, 1))[None, None])  # 1x1 grid: the centre PSF
    return x, op, centre, y


# Stated gains over the blurred data on `sv_problem` (48², 4x4 Gaussian field, noise 0.003).
SV_GAINS = {"richardson_lucy": 2.5, "conjugate_gradient": 2.5, "total_variation": 3.0}
SV_KW = {
    "richardson_lucy": {"n_iter": 40, "tol": 0.0},
    "conjugate_gradient": {"weight": 1e-3, "penalty": "gradient"},
    "total_variation": {"weight": 3e-4, "n_iter": 60},
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "total_variation" else n
                                  for n in SOLVERS])  # TV restores in the fast tier's other tests
def test_spatially_varying_operator_restores_and_beats_the_centre_psf(sv_problem, name):
    x, op, centre, y = sv_problem
    res, errors = error_trace(SOLVERS[name], y, op, x, **SV_KW[name])
    first = errors[:5]
    assert all(b < a for a, b in zip(first, first[1:], strict=False)), first
    gain = psnr(res.image, x) - psnr(y, x)
    assert gain >= SV_GAINS[name], (name, gain)
    # restoring with the centre PSF only (the shift-invariant model) is clearly worse
    res_centre = SOLVERS[name](y, centre, **SV_KW[name])
    assert psnr(res.image, x) > psnr(res_centre.image, x) + 0.5


@pytest.mark.slow  # 0.4 s: in the slow tier to keep the fast one under 60 s
def test_spatially_varying_rl_conserves_flux_and_uses_operator_norm(sv_problem):
    x, op, _, y = sv_problem
    res = richardson_lucy(y, op, n_iter=10, tol=0.0)
    assert float(op(res.image).sum()) == pytest.approx(float(y.sum()), rel=1e-10)
    tv = total_variation(y, op, weight=3e-4, n_iter=3)
    from svblur.operator import operator_norm

    ref = operator_norm(op, tuple(y.shape), n_iter=60, tol=1e-8, dtype=torch.float64)
    assert tv.params["op_norm"] == pytest.approx(1.02 * ref, rel=1e-2)


def test_spatially_varying_per_sample_kernels():
    from svblur.operator.blur import SpatiallyVaryingBlur

    k_a, k_b = gaussian_field(2, 7, 0.7, 1.5), gaussian_field(2, 7, 1.2, 0.8)
    op = SpatiallyVaryingBlur(torch.stack([k_a, k_b])[:, None])  # [B=2, C=1, gy, gx, K, K]
    x = torch.stack([make_image(24)[0], make_image(24)[0].flip(-2)])
    y = op(x)
    for name in SOLVERS:
        kw = {"n_iter": 8, "tol": 0.0} | ({} if name == "richardson_lucy" else {"weight": 1e-3})
        batch = SOLVERS[name](y, op, **kw)
        single = SOLVERS[name](y[1:], SpatiallyVaryingBlur(k_b),
                               **kw | ({"op_norm": batch.params["op_norm"]} if name == "total_variation" else {}))
        torch.testing.assert_close(batch.image[1:], single.image, rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="does not match the operator"):
        conjugate_gradient(y[:1], op, weight=1e-3)


class PhysicsLike:
    """deepinv's LinearPhysics interface: A, A_adjoint, and a __call__ that adds noise (must not be used)."""

    def __init__(self, op: ConvOp) -> None:
        self.A, self.A_adjoint = op, op.adjoint

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        raise AssertionError("the solvers must use A, not the noisy forward model")


def test_deconvolve_accepts_a_deepinv_style_physics(problem):
    x, op, y, sigma = problem
    direct = deconvolve(y, op, noise_sigma=sigma, n_iter=15)
    via = deconvolve(y, PhysicsLike(op), noise_sigma=sigma, n_iter=15)
    torch.testing.assert_close(via.image, direct.image, rtol=0, atol=0)


def test_no_scalar_conversion_warning_with_grad_requiring_data(problem, recwarn):
    x, op, y, sigma = problem
    yg = y.clone().requires_grad_(True)
    for name in SOLVERS:
        SOLVERS[name](yg, op, n_iter=3)
    assert not [w for w in recwarn.list if "requires_grad" in str(w.message)], [str(w.message) for w in recwarn.list]


def test_solvers_check_the_data_once_not_every_operator_call(sv_problem, monkeypatch):
    """The data is validated finite once; the per-iteration operator calls skip the isfinite pass."""
    from svblur.operator import blur as blur_mod

    x, op, _, y = sv_problem
    checked: list[str] = []
    real = blur_mod._check_finite_input
    monkeypatch.setattr(blur_mod, "_check_finite_input", lambda t, name: (checked.append(name), real(t, name)))
    res = total_variation(y, op, weight=3e-4, n_iter=4, tol=0.0, op_norm=1.0)
    assert res.iterations == 4 and checked == []
    op(y)  # called directly, the operator still checks its input
    assert checked == ["x"]
    bad = y.clone()
    bad[..., 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        total_variation(bad, op, weight=3e-4, n_iter=2)
    assert torch.isnan(op(bad, check_finite=False)).any()  # the per-call override
