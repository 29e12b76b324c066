"""Tests of svblur.operator against an independent pixel-by-pixel scatter implementation."""
from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import make_generator
from svblur.operator import (
    SpatiallyVaryingBlur,
    adjoint_test,
    operator_norm,
    spatially_varying_blur,
    spatially_varying_blur_adjoint,
)

MODES = ("zero", "reflect", "replicate", "circular")


# ----------------------------------------------------------------------------- reference
def _hat_weights(u: float, nodes: list[float]) -> np.ndarray:
    """Bilinear interpolation weights of the nodes at coordinate u (constant beyond the ends)."""
    g = len(nodes)
    w = np.zeros(g)
    if g == 1 or u <= nodes[0]:
        w[0] = 1.0
    elif u >= nodes[-1]:
        w[-1] = 1.0
    else:
        i = int(np.searchsorted(nodes, u, side="right")) - 1
        f = (u - nodes[i]) / (nodes[i + 1] - nodes[i])
        w[i], w[i + 1] = 1.0 - f, f
    return w


def _nearest_weights(u: float, nodes: list[float]) -> np.ndarray:
    w = np.zeros(len(nodes))
    # nearest node; a tie (exactly at a midpoint) goes to the right-hand node
    i = sum(1 for a, b in zip(nodes[:-1], nodes[1:], strict=True) if u >= 0.5 * (a + b))
    w[i] = 1.0
    return w


def _source(u: int, n: int, mode: str) -> int | None:
    """Image index a scene pixel u reads under each boundary mode (None: zero)."""
    if 0 <= u < n:
        return u
    if mode == "zero":
        return None
    if mode == "replicate":
        return min(max(u, 0), n - 1)
    if mode == "circular":
        return u % n
    if n == 1:
        return 0
    period = 2 * (n - 1)  # reflect about the edge pixels, periodically
    v = u % period
    return period - v if v >= n else v


def scatter_reference(x: np.ndarray, k: np.ndarray, mode: str, weights=_hat_weights) -> np.ndarray:
    """y[t] = Σ_s h_s[t − s] x[s], h_s = interpolated node kernels; x [H, W], k [gy, gx, K1, K2]."""
    h, w = x.shape
    gy, gx, k1, k2 = k.shape
    ny = [(i + 0.5) * h / gy - 0.5 for i in range(gy)]
    nx = [(j + 0.5) * w / gx - 0.5 for j in range(gx)]
    c1, c2 = k1 // 2, k2 // 2
    big = np.zeros((h + 4 * k1, w + 4 * k2))  # output with margins, cropped at the end
    for sr in range(-k1, h + k1):
        ir = _source(sr, h, mode)
        if ir is None:
            continue
        wy = weights(sr, ny)
        for sc in range(-k2, w + k2):
            ic = _source(sc, w, mode)
            if ic is None:
                continue
            psf = np.einsum("i,j,ijab->ab", wy, weights(sc, nx), k)
            # kernel index (a, b) sends s to t = s + (a - c1, b - c2)
            r0, q0 = sr - c1 + 2 * k1, sc - c2 + 2 * k2
            big[r0 : r0 + k1, q0 : q0 + k2] += psf * x[ir, ic]
    return big[2 * k1 : 2 * k1 + h, 2 * k2 : 2 * k2 + w]


def _rand(shape, gen, dtype=torch.float64):
    return torch.rand(shape, generator=gen, dtype=dtype, device=gen.device)


def _relerr(a: torch.Tensor, b: np.ndarray) -> float:
    b = torch.as_tensor(b, dtype=torch.float64)
    return float((a.double() - b).abs().max() / b.abs().max())


# ----------------------------------------------------------------------------- exactness
CASES = [
    # (H, W, gy, gx, K): odd/even sizes, sizes not divisible by the grid, K > a patch, even K
    (7, 9, 2, 3, 3),
    (12, 10, 3, 2, 5),
    (9, 8, 4, 4, 7),
    (5, 6, 2, 2, 9),
    (10, 7, 3, 3, 4),
    (8, 8, 1, 1, 3),
]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", CASES)
def test_matches_scatter_reference_float64(case, mode):
    hh, ww, gy, gx, ks = case
    gen = make_generator(zlib.crc32(repr((case, mode)).encode()))  # fixed per case, every process
    x = torch.randn(hh, ww, generator=gen, dtype=torch.float64)
    k = _rand((gy, gx, ks, ks), gen)
    ref = scatter_reference(x.cpu().numpy(), k.cpu().numpy(), mode)
    for method, tiling in itertools.product(("fft", "direct"), ("interval", "node")):
        y = spatially_varying_blur(x, k, mode, method=method, tiling=tiling)
        assert y.dtype == torch.float64 and y.shape == x.shape
        assert _relerr(y, ref) <= 1e-12, (method, tiling)


@pytest.mark.parametrize("mode", MODES)
def test_matches_scatter_reference_float32(mode):
    gen = make_generator(3)
    x = torch.randn(11, 13, generator=gen, dtype=torch.float64)
    k = _rand((3, 4, 5, 5), gen)
    ref = scatter_reference(x.cpu().numpy(), k.cpu().numpy(), mode)
    for method in ("fft", "direct"):
        y = spatially_varying_blur(x.float(), k.float(), mode, method=method)
        assert y.dtype == torch.float32
        assert _relerr(y, ref) <= 1e-5


def test_rectangular_kernel_and_grid_larger_than_image():
    gen = make_generator(4)
    x = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    k = _rand((6, 3, 3, 5), gen)  # 6 node rows for 5 image rows; 3x5 kernels
    for mode in ("zero", "reflect"):
        ref = scatter_reference(x.cpu().numpy(), k.cpu().numpy(), mode)
        for method in ("fft", "direct"):
            assert _relerr(spatially_varying_blur(x, k, mode, method=method), ref) <= 1e-12


def test_window_none_is_nearest_node_tiles():
    gen = make_generator(5)
    x = torch.randn(10, 9, generator=gen, dtype=torch.float64)
    k = _rand((3, 2, 3, 3), gen)
    ref = scatter_reference(x.cpu().numpy(), k.cpu().numpy(), "reflect", weights=_nearest_weights)
    for method in ("fft", "direct"):
        y = spatially_varying_blur(x, k, "reflect", window="none", method=method)
        assert _relerr(y, ref) <= 1e-12


def test_cosine_window_approximates_bilinear():
    gen = make_generator(6)
    x = torch.rand(32, 32, generator=gen, dtype=torch.float64)
    base = _rand((1, 1, 5, 5), gen)
    # a smoothly varying field: the cosine window interpolates it differently but closely
    k = base + 0.1 * torch.linspace(0, 1, 4, dtype=torch.float64)[:, None, None, None] * _rand((4, 4, 5, 5), gen)
    exact = spatially_varying_blur(x, k, "reflect")
    errs = [float((spatially_varying_blur(x, k, "reflect", window="cosine", overlap=o) - exact).norm() / exact.norm())
            for o in (0.25, 1.0)]
    none = float((spatially_varying_blur(x, k, "reflect", window="none") - exact).norm() / exact.norm())
    assert 0 < errs[1] < errs[0] < none < 0.05


# ----------------------------------------------------------------------------- adjoint
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("window", ("bilinear", "cosine", "none"))
def test_adjoint_identity(mode, window):
    gen = make_generator(7)
    for (hh, ww, gy, gx, ks), method, tiling in itertools.product(
        [(9, 11, 3, 2, 5), (6, 5, 2, 2, 8)], ("fft", "direct"), ("interval", "node")
    ):
        k = _rand((gy, gx, ks, ks), gen)
        op = SpatiallyVaryingBlur(k, mode, window, method, tiling=tiling)
        assert adjoint_test(op, (2, 1, hh, ww), generator=gen) <= 1e-12, (method, tiling)


def test_functional_adjoint_matches_module():
    gen = make_generator(8)
    k = _rand((3, 2, 3, 5, 5), gen)
    y = torch.randn(2, 3, 10, 12, generator=gen, dtype=torch.float64)
    op = SpatiallyVaryingBlur(k, "replicate")
    assert torch.allclose(op.adjoint(y), spatially_varying_blur_adjoint(y, k, "replicate"), rtol=0, atol=1e-13)


def test_adjoint_is_transpose_of_explicit_matrix():
    # build the forward matrix column by column; the adjoint must be its transpose
    gen = make_generator(9)
    k = _rand((2, 2, 3, 3), gen)
    hh, ww = 5, 4
    eye = torch.eye(hh * ww, dtype=torch.float64).view(-1, 1, hh, ww)
    for mode in MODES:
        a = spatially_varying_blur(eye, k, mode).view(hh * ww, -1).T
        at = spatially_varying_blur_adjoint(eye, k, mode).view(hh * ww, -1).T
        assert torch.allclose(at, a.T, rtol=0, atol=1e-14)


# ----------------------------------------------------------------------------- autograd
@pytest.mark.parametrize("method", ("fft", "direct"))
@pytest.mark.parametrize("fast_mode", [True, pytest.param(False, marks=pytest.mark.slow)])  # full Jacobian: slow tier
def test_gradcheck_forward_and_adjoint(method, fast_mode):
    gen = make_generator(10)
    x = torch.randn(1, 1, 6, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    k = _rand((2, 2, 3, 3), gen).requires_grad_(True)
    for mode in ("zero", "reflect"):
        assert torch.autograd.gradcheck(lambda a, b, mode=mode: spatially_varying_blur(a, b, mode, method=method), (x,
                                                                                                                    k),
                                        fast_mode=fast_mode)
        assert torch.autograd.gradcheck(
            lambda a, b, mode=mode: spatially_varying_blur_adjoint(a, b, mode, method=method), (x, k),
            fast_mode=fast_mode)


def test_kernel_gradient_through_fast_path_shapes():
    # kernels that happen to be constant / deltas still get the full gradient of the model
    gen = make_generator(11)
    x = torch.randn(1, 1, 6, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    k = torch.zeros(2, 2, 3, 3, dtype=torch.float64)
    k[..., 1, 1] = 1.0
    k.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: spatially_varying_blur(a, b, "circular"), (x, k))


# ----------------------------------------------------------------------------- special fields
def _conv_reference(x: torch.Tensor, k: torch.Tensor, mode: str) -> torch.Tensor:
    """Plain spatially invariant convolution via F.pad + conv2d (flipped kernel)."""
    k1, k2 = k.shape[-2:]
    # y[t] = Σ_o k[o] x[t − o], o = index − K//2: sources reach K−1−K//2 before t and K//2 after
    pads = (k2 - 1 - k2 // 2, k2 // 2, k1 - 1 - k1 // 2, k1 // 2)
    xp = F.pad(x, pads, mode="constant" if mode == "zero" else mode)
    return F.conv2d(xp, k.flip(-1, -2)[None, None])


@pytest.mark.parametrize("mode", MODES)
def test_constant_field_is_plain_convolution(mode):
    gen = make_generator(12)
    x = torch.randn(2, 1, 17, 14, generator=gen, dtype=torch.float64)
    k0 = _rand((7, 6), gen)
    field = k0.expand(3, 4, 7, 6).clone()
    op = SpatiallyVaryingBlur(field, mode)
    assert op.plan(x.shape).path == "invariant"
    ref = _conv_reference(x, k0, mode)
    assert torch.allclose(op(x), ref, rtol=0, atol=1e-12)
    # the general overlap-add path (kernels requiring grad skip the shortcut) agrees too
    general = spatially_varying_blur(x, field.clone().requires_grad_(True), mode)
    assert torch.allclose(general, ref, rtol=0, atol=1e-12)


def test_delta_field_is_identity_and_offset_moves_right():
    x = torch.rand(2, 3, 9, 10, dtype=torch.float32)
    k = torch.zeros(3, 3, 5, 5)
    k[..., 2, 2] = 1.0
    op = SpatiallyVaryingBlur(k, "reflect")
    assert op.plan(x.shape).path == "identity" and op.chosen_method(x.shape) == "identity"
    assert torch.equal(op(x), x) and torch.equal(op.adjoint(x), x)
    # mass one column right of centre moves the image one pixel right
    k_right = torch.zeros(3, 3, 5, 5)
    k_right[..., 2, 3] = 1.0
    y = spatially_varying_blur(x, k_right, "zero")
    assert torch.allclose(y[..., 1:], x[..., :-1], atol=1e-6) and torch.all(y[..., 0].abs() < 1e-6)


def test_field_varying_along_one_axis_drops_the_other():
    gen = make_generator(13)
    row_kernels = _rand((1, 3, 5, 5), gen)
    k = row_kernels.expand(4, 3, 5, 5).clone()  # varies along columns only
    op = SpatiallyVaryingBlur(k, "reflect")
    plan = op.plan((1, 1, 12, 12))
    assert plan.path == "overlap-add" and plan.grid == (1, 3)
    x = torch.randn(1, 1, 12, 12, generator=gen, dtype=torch.float64)
    ref = scatter_reference(x[0, 0].cpu().numpy(), k.cpu().numpy(), "reflect")
    assert _relerr(op(x)[0, 0], ref) <= 1e-12


def test_per_channel_and_per_sample_kernels_route():
    gen = make_generator(14)
    x = torch.randn(3, 2, 10, 9, generator=gen, dtype=torch.float64)
    kc = _rand((2, 2, 3, 5, 5), gen)  # per channel
    ks = _rand((3, 2, 2, 3, 5, 5), gen)  # per sample
    kb = _rand((3, 1, 2, 3, 5, 5), gen)  # per sample, shared over channels
    for method in ("fft", "direct"):
        yc = spatially_varying_blur(x, kc, "reflect", method=method)
        ys = spatially_varying_blur(x, ks, "reflect", method=method)
        yb = spatially_varying_blur(x, kb, "reflect", method=method)
        for b, c in itertools.product(range(3), range(2)):
            def one(kk, b=b, c=c, method=method):
                return spatially_varying_blur(x[b, c], kk, "reflect", method=method)

            assert torch.allclose(yc[b, c], one(kc[c]), atol=1e-13)
            assert torch.allclose(ys[b, c], one(ks[b, c]), atol=1e-13)
            assert torch.allclose(yb[b, c], one(kb[b, 0]), atol=1e-13)


# ----------------------------------------------------------------------------- dtype, shape, device
def test_dtype_and_rank_follow_input():
    k = torch.rand(2, 2, 5, 5, dtype=torch.float64)
    op = SpatiallyVaryingBlur(k)
    for shape in ((8, 9), (3, 8, 9), (2, 3, 8, 9)):
        for dtype in (torch.float32, torch.float64, torch.float16, torch.bfloat16):
            x = torch.rand(shape).to(dtype)
            y = op(x)
            assert y.shape == x.shape and y.dtype == dtype
            assert op.adjoint(x).shape == x.shape
    ref = op(torch.ones(8, 9, dtype=torch.float64))
    assert torch.allclose(op(torch.ones(8, 9, dtype=torch.float16)).double(), ref, rtol=1e-2)


def test_module_to_and_buffer():
    k = torch.rand(2, 2, 3, 3)
    op = SpatiallyVaryingBlur(k)
    assert "kernels" in dict(op.named_buffers())
    x = torch.rand(1, 1, 6, 7, dtype=torch.float64)
    y32 = op(x)
    op = op.to(torch.float64)
    assert op.kernels.dtype == torch.float64
    assert torch.allclose(op(x), y32, atol=1e-6)
    # editing the kernels in place invalidates the cached spectra
    with torch.no_grad():
        op.kernels.mul_(2.0)
    assert torch.allclose(op(x), 2 * y32, atol=1e-6)


def test_non_contiguous_input():
    gen = make_generator(15)
    x = torch.randn(1, 1, 12, 10, generator=gen, dtype=torch.float64)
    k = _rand((2, 2, 3, 3), gen)
    xt = x.transpose(-1, -2).contiguous().transpose(-1, -2)[..., ::1, :]
    xs = torch.randn(1, 1, 24, 10, generator=gen, dtype=torch.float64)[:, :, ::2]
    assert torch.allclose(spatially_varying_blur(xt, k), spatially_varying_blur(x, k), atol=1e-14)
    assert torch.allclose(spatially_varying_blur(xs, k), spatially_varying_blur(xs.contiguous(), k), atol=1e-14)


@pytest.mark.gpu
def test_device_matches_cpu(accelerator):
    gen = torch.Generator(device="cpu").manual_seed(16)  # the CPU reference
    x = torch.randn(2, 3, 40, 36, generator=gen, device="cpu")
    k = _rand((2, 3, 4, 4, 7, 7), gen, torch.float32)
    op = SpatiallyVaryingBlur(k, "reflect")
    y = op(x)
    opc = op.to(accelerator)
    assert torch.allclose(opc(x.to(accelerator)).cpu(), y, atol=1e-5)
    assert adjoint_test(opc, (2, 3, 40, 36)) <= 1e-12


def test_adjoint_identity_on_device(device):
    gen = make_generator(17)
    k = _rand((3, 4, 9, 9), gen).to(device)
    for method in ("fft", "direct"):
        op = SpatiallyVaryingBlur(k, "reflect", method=method)
        assert adjoint_test(op, (2, 1, 30, 41), generator=gen) <= 1e-12
        assert op(torch.zeros(1, 1, 30, 41, dtype=torch.float64, device=device)).device.type == device.type


# ----------------------------------------------------------------------------- fast-path choice
def test_cost_model_choice_is_readable():
    gen = make_generator(17)
    small = SpatiallyVaryingBlur(_rand((4, 4, 3, 3), gen, torch.float32))
    large = SpatiallyVaryingBlur(_rand((4, 4, 63, 63), gen, torch.float32))
    shape = (1, 1, 256, 256)
    assert small.plan(shape).method == "direct" and small.chosen_method(shape) == "overlap-add-direct"
    assert large.plan(shape).method == "fft"
    text = large.explain(shape)
    assert "overlap-add" in text and "fft" in text and "ms" in text and "FFT size" in text
    forced = SpatiallyVaryingBlur(_rand((4, 4, 3, 3), gen, torch.float32), method="fft")
    assert forced.plan(shape).method == "fft" and "forced" in forced.explain(shape)


def test_per_axis_tilings_are_candidates_for_shared_cached_spectra_only():
    # the cost model estimates one tiling per axis ("rows/columns") beside the pure ones where the node
    # spectra are cached (shared kernels of a module), not for per-sample kernels (spectra every call);
    # a forced choice is honoured, an unknown one is refused
    gen = make_generator(31)
    shared = SpatiallyVaryingBlur(_rand((16, 16, 15, 15), gen, torch.float32))
    plan = shared.plan((1, 1, 512, 512))
    assert {"fft/interval", "fft/node", "fft/interval/node", "fft/node/interval"} <= set(plan.est_alternatives)
    assert plan.tiling == "interval/node"  # measured 6-11 % faster than "interval" here (docs/operator.md §7)
    assert SpatiallyVaryingBlur(_rand((8, 8, 31, 31), gen, torch.float32)).plan((1, 1, 1024, 1024)).tiling == "interval"
    per_sample = SpatiallyVaryingBlur(_rand((2, 1, 16, 16, 15, 15), gen, torch.float32))
    alts = per_sample.plan((2, 1, 512, 512)).est_alternatives
    assert "fft/interval" in alts and not any(k.count("/") == 2 for k in alts)
    one_axis = SpatiallyVaryingBlur(_rand((1, 6, 5, 5), gen))  # one node row: its tiling follows the columns'
    assert set(one_axis.plan((1, 1, 64, 64)).est_alternatives) <= {"fft/interval", "fft/node", "direct/interval",
                                                                  "direct/node"}
    forced = SpatiallyVaryingBlur(_rand((4, 4, 7, 7), gen), tiling="node/interval")
    assert forced.plan((1, 1, 64, 64)).tiling == "node/interval"
    with pytest.raises(ValueError, match="tiling"):
        SpatiallyVaryingBlur(_rand((4, 4, 7, 7), gen), tiling="interval/interval")


def test_call_model_orders_fft_and_direct_for_small_images():
    # the method is chosen by the call model (docs/operator.md §7): per-call costs that small images add,
    # and node spectra that per-sample kernels pay on every call. Its formulas give the documented
    # ordering (128², K 9: fft below direct at grid 2, direct below fft at grid 4), the tiling of each
    # method stays the base model's, and the plan reports the call model's figures
    from svblur.operator import _overlap_add as oa
    from svblur.operator import blur as B

    gen = make_generator(41)
    for g, want in ((2, "fft"), (4, "direct")):
        op = SpatiallyVaryingBlur(_rand((g, g, 9, 9), gen, torch.float32))
        plan = op.plan((1, 1, 128, 128))
        alts = plan.est_alternatives
        secs = {}
        for m in ("fft", "direct"):
            tiling = min((k for k in alts if k.startswith(m)), key=lambda k: alts[k]).split("/", 1)[1]
            ay, ax = (oa.axis_plan(128, g, 9, "zero", "bilinear", 0.25, tiling, m == "fft") for _ in range(2))
            secs[m] = B._method_seconds(ay, ax, m, 1, 0, (9, 9))
            assert alts[f"{m}/{tiling}"] == pytest.approx(secs[m], rel=1e-12)
        assert min(secs, key=lambda m: secs[m]) == want and plan.method == want
        assert plan.est_seconds == pytest.approx(min(secs.values()), rel=1e-12) == min(alts.values())
    # per-sample kernels: their spectra are counted on every call (the shared ones are cached)
    k = _rand((4, 4, 31, 31), gen, torch.float32)
    shared = SpatiallyVaryingBlur(k, tiling="interval")
    per_sample = SpatiallyVaryingBlur(k.expand(4, 3, 4, 4, 31, 31).contiguous(), tiling="interval")
    shape = (4, 3, 256, 256)
    ps, sh = per_sample.plan(shape), shared.plan(shape)
    assert ps.method == sh.method == "fft" and ps.tiling == sh.tiling
    ay = oa.axis_plan(256, 4, 31, "zero", "bilinear", 0.25, ps.tiling, True)
    spectra = B._spectra_seconds(ay, ay, 12, (31, 31))
    assert spectra > 0 and ps.est_seconds == pytest.approx(sh.est_seconds + spectra, rel=1e-9)


def test_split_kernel_spectra_match_the_padded_rfft2(monkeypatch):
    # kernels over a quarter of the FFT size: the engine's spectra by split transforms (the real one
    # over the kernel's K1 rows, then the complex one along the contiguous rows) are the padded rfft2's
    # to rounding (bit for bit at two threads; at one, pocketFFT's strided pass rounds differently:
    # <= 2.5e-16 relative measured in float64), and so is the operator built on them
    from svblur.operator import _overlap_add as oa

    gen = make_generator(43)
    for dtype, tol in ((torch.float32, 1e-6), (torch.float64, 1e-15)):
        for shape, ny, nx in (((3, 2, 4, 4, 31, 31), 96, 96), ((1, 1, 2, 3, 15, 9), 40, 50),
                              ((2, 1, 1, 1, 31, 29), 64, 81)):
            k = _rand(shape, gen, dtype)[:, :, :, [0, -1]]  # non-contiguous, as the edge parts' kernels
            want = torch.fft.rfft2(k, s=(ny, nx)).transpose(-1, -2)
            got = oa.kernel_spectra(k, ny, nx, transposed=True)
            assert got.is_contiguous() and got.shape == want.shape
            assert float((got - want).abs().max()) <= tol * float(want.abs().max())
            assert torch.equal(oa.kernel_spectra(k, ny, nx), torch.fft.rfft2(k, s=(ny, nx)))
    small = _rand((1, 1, 1, 1, 5, 5), gen).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: torch.view_as_real(oa.kernel_spectra(t, 12, 12, True)), (small,))
    # the operator (per-sample kernels: spectra on every call; both ways) against the padded rfft2's spectra
    kernels = _rand((2, 3, 4, 4, 31, 31), gen)
    kernels = kernels / kernels.sum((-1, -2), keepdim=True)
    x = _rand((2, 3, 96, 96), gen)
    op = SpatiallyVaryingBlur(kernels, method="fft")
    got = (op(x), op.adjoint(x))

    def padded_rfft2(kk, n_out_y, n_out_x, transposed=False):
        spec = torch.fft.rfft2(kk, s=(n_out_y, n_out_x))
        return spec.transpose(-1, -2).contiguous() if transposed else spec

    monkeypatch.setattr(oa, "kernel_spectra", padded_rfft2)
    want = (SpatiallyVaryingBlur(kernels, method="fft")(x), SpatiallyVaryingBlur(kernels, method="fft").adjoint(x))
    for g, w in zip(got, want, strict=True):
        assert float((g - w).abs().max()) <= 1e-12 * float(w.abs().max())


# ----------------------------------------------------------------------------- utilities
def test_adjoint_test_detects_wrong_adjoint():
    class Wrong:
        def __call__(self, x):
            return spatially_varying_blur(x, k, "reflect")

        def adjoint(self, y):
            return spatially_varying_blur(y, k, "reflect")  # forward, not transpose

    k = torch.rand(2, 2, 5, 5, dtype=torch.float64)
    assert adjoint_test(Wrong(), (1, 1, 8, 8), generator=make_generator(0)) > 1e-3


def test_operator_norm_of_normalised_nonnegative_circular_blur_is_one():
    gen = make_generator(18)
    k = _rand((1, 1, 5, 5), gen)
    k = k / k.sum()
    op = SpatiallyVaryingBlur(k.expand(2, 2, 5, 5).clone(), "circular")
    # circular convolution with a nonnegative kernel of unit sum has ||A|| = |K̂(0)| = 1
    est = operator_norm(op, (1, 1, 16, 16), n_iter=200, tol=1e-10, generator=gen, dtype=torch.float64)
    assert abs(est - 1.0) < 1e-3
    # and a general field: the estimate matches the largest singular value of the matrix
    k2 = _rand((2, 2, 3, 3), gen)
    op2 = SpatiallyVaryingBlur(k2, "reflect")
    eye = torch.eye(36, dtype=torch.float64).view(-1, 1, 6, 6)
    smax = torch.linalg.matrix_norm(op2(eye).view(36, 36), ord=2)
    est2 = operator_norm(op2, (1, 1, 6, 6), n_iter=500, tol=1e-12, generator=gen, dtype=torch.float64)
    assert abs(est2 - float(smax)) / float(smax) < 1e-4


# ----------------------------------------------------------------------------- validation
def test_validation_errors_name_parameter_and_shapes():
    x = torch.rand(2, 3, 8, 8)
    with pytest.raises(ValueError, match=r"kernels must have shape .*got \(3, 3\)"):
        SpatiallyVaryingBlur(torch.rand(3, 3))
    with pytest.raises(TypeError, match="kernels must be a torch.Tensor"):
        SpatiallyVaryingBlur([[1.0]])
    with pytest.raises(TypeError, match="kernels must be a floating-point"):
        SpatiallyVaryingBlur(torch.ones(1, 1, 3, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="kernels must be finite"):
        SpatiallyVaryingBlur(torch.full((1, 1, 3, 3), float("nan")))
    with pytest.raises(ValueError, match=r"boundary must be one of .*'symmetric'"):
        SpatiallyVaryingBlur(torch.rand(1, 1, 3, 3), boundary="symmetric")
    with pytest.raises(ValueError, match="window must be one of"):
        SpatiallyVaryingBlur(torch.rand(1, 1, 3, 3), window="gauss")
    with pytest.raises(ValueError, match="method must be one of"):
        SpatiallyVaryingBlur(torch.rand(1, 1, 3, 3), method="fast")
    with pytest.raises(ValueError, match="overlap must lie in"):
        SpatiallyVaryingBlur(torch.rand(1, 1, 3, 3), window="cosine", overlap=1.5)
    with pytest.raises(ValueError, match=r"kernels have 2 channels .* x has C=3; expected kernels with 1 or 3"):
        spatially_varying_blur(x, torch.rand(2, 1, 1, 3, 3))
    with pytest.raises(ValueError,
                       match=r"kernels have batch size 4 .* x has B=2; expected kernels with batch size 1 or 2"):
        spatially_varying_blur(x, torch.rand(4, 3, 1, 1, 3, 3))
    with pytest.raises(ValueError, match=r"x must have shape \(H, W\), \(C, H, W\) or \(B, C, H, W\)"):
        spatially_varying_blur(torch.rand(8), torch.rand(1, 1, 3, 3))
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        spatially_varying_blur(torch.ones(8, 8, dtype=torch.long), torch.rand(1, 1, 3, 3))
    with pytest.raises(ValueError, match="shape must be"):
        SpatiallyVaryingBlur(torch.rand(1, 1, 3, 3)).explain((0, 5))


def test_chunked_evaluation_matches_one_shot(monkeypatch):
    # tiny chunk budget: samples one at a time and node rows in chunks (bounded memory)
    import svblur.operator.blur as svop

    gen = make_generator(19)
    x = torch.randn(3, 2, 23, 19, generator=gen, dtype=torch.float64)
    ks = _rand((3, 2, 5, 3, 7, 7), gen)
    kshared = _rand((5, 3, 7, 7), gen)
    ref = {}
    for mode, tiling, kk in itertools.product(("zero", "reflect"), ("interval", "node"), ("ps", "shared")):
        k = ks if kk == "ps" else kshared
        ref[(mode, tiling, kk)] = (spatially_varying_blur(x, k, mode, method="fft", tiling=tiling),
                                   spatially_varying_blur_adjoint(x, k, mode, method="fft", tiling=tiling))
    monkeypatch.setattr(svop, "_CHUNK_BYTES", 2000)
    monkeypatch.setattr(svop, "_MIN_ROWS_INTERVAL", 1)
    for (mode, tiling, kk), (yf, ya) in ref.items():
        k = ks if kk == "ps" else kshared
        assert torch.allclose(spatially_varying_blur(x, k, mode, method="fft", tiling=tiling), yf, atol=1e-13)
        assert torch.allclose(spatially_varying_blur_adjoint(x, k, mode, method="fft", tiling=tiling), ya, atol=1e-13)
        op = SpatiallyVaryingBlur(k, mode, method="fft", tiling=tiling)
        assert adjoint_test(op, x.shape, generator=gen) <= 1e-12


def test_run_groups_cover_every_item_once_at_its_start():
    # the engine's strided column groups: every pair or tile exactly once, its run where the plan
    # puts it, clipped at the limit, and (for writes) no two runs of one group overlapping
    from svblur.operator import _overlap_add as oa

    plans = [oa.axis_plan(n, g, k, b, "bilinear", 0.25, til, True)
             for n, g, k, b, til in [(512, 8, 15, "zero", "interval"), (1000, 16, 31, "zero", "interval"),
                                     (512, 8, 63, "reflect", "node"), (37, 5, 9, "circular", "interval")]]
    for a in plans:
        for starts, length in ((tuple(int(v) for v in a.pair_start), a.length),
                               (tuple(int(v) for v in a.seg_start), a.n_out)):
            for limit in (a.n_image, a.n_dom + a.length, 10**6):
                for disjoint in (False, True):
                    seen = {}
                    for grp in oa.run_groups(starts, length, limit, disjoint):
                        assert disjoint is False or grp.count == 1 or grp.step >= grp.width
                        for i in range(grp.count):
                            for r in range(grp.rep):
                                item = grp.first + i * grp.item_step + r
                                assert item not in seen
                                seen[item] = (grp.start + i * grp.step, grp.width)
                    assert sorted(seen) == list(range(len(starts)))
                    for item, (st, w) in seen.items():
                        assert st == starts[item] and w == min(length, limit - starts[item])
    # uniform spacing: one group for the interior, two for the edges (interval tiling, 512/8)
    a = plans[0]
    assert len(oa.run_groups(tuple(int(v) for v in a.pair_start), a.length, a.n_image, False)) == 3


def test_clipped_run_groups_cover_each_clipped_tile_once():
    # the forward's crop-and-add groups: every tile that reaches the target exactly once, with the
    # part of it that lands inside [0, limit) (source offset, target start, width); for writes no
    # two runs of one group overlap
    from svblur.operator import _overlap_add as oa

    cases = [(tuple(range(0, 700, 64)), 96, 15, 512), ((0, 64, 192, 320, 448, 576), 160, 15, 600),
             ((0, 5, 10, 40), 30, 50, 20), ((3,), 10, 0, 8)]
    for starts, length, offset, limit in cases:
        for disjoint in (False, True):
            seen = {}
            for grp in oa.clipped_run_groups(starts, length, offset, limit, disjoint):
                assert not disjoint or grp.count == 1 or grp.step >= grp.width
                for i in range(grp.count):
                    item = grp.first + i * grp.item_step
                    assert item not in seen
                    seen[item] = (grp.dst + i * grp.step, grp.src, grp.width)
            for item, s0 in enumerate(starts):
                a = s0 - offset
                lo, hi = max(0, a), min(limit, a + length)
                assert seen.get(item) == ((lo, lo - a, hi - lo) if hi > lo else None)


_SLOW = pytest.mark.slow


@pytest.mark.parametrize("mode,tiling", [("zero", "interval"), ("reflect", "node"),
                                         pytest.param("circular", "interval", marks=_SLOW),
                                         pytest.param("zero", "node", marks=_SLOW),
                                         pytest.param("reflect", "interval", marks=_SLOW),
                                         pytest.param("circular", "node", marks=_SLOW)])
def test_outermost_segment_rows_apart_match_one_plan(monkeypatch, mode, tiling):
    # the outermost segment rows run at their own, smaller FFT size (edge_plan); the result is the
    # same operator: equal to one plan for all rows, to the scatter reference, exact adjoint
    # (two boundary/tiling pairs in the fast tier, the other four in the slow one)
    import svblur.operator.blur as svop
    from svblur.operator import _overlap_add as oa

    monkeypatch.setattr(svop, "_EDGE_MIN_SECONDS", 0.0)  # (a small image saves little time)
    gen = make_generator(23)
    x = torch.randn(2, 1, 48, 48, generator=gen, dtype=torch.float64)
    k = _rand((2, 1, 3, 3, 5, 5), gen)  # per-sample kernels
    assert oa.edge_plan(48, 3, 5, mode, "bilinear", 0.25, tiling) is not None  # rows and columns
    op = SpatiallyVaryingBlur(k, mode, method="fft", tiling=tiling)
    assert all(op.plan(x.shape).edge_transform)
    y, ya = op(x), op.adjoint(x)
    for b in range(2):
        ref = scatter_reference(x[b, 0].numpy(), k[b, 0].numpy(), mode)
        assert _relerr(y[b, 0], ref) <= 1e-12, (mode, tiling)
    assert adjoint_test(op, x.shape, generator=gen) <= 1e-12, (mode, tiling)
    with monkeypatch.context() as m:
        m.setattr(oa, "_EDGE_GAIN", 0.0)  # no edge plan: every row at the main FFT size
        oa.edge_plan.cache_clear()
        one = SpatiallyVaryingBlur(k, mode, method="fft", tiling=tiling)
        assert one.plan(x.shape).edge_transform == (0, 0)
        assert torch.allclose(one(x), y, atol=1e-13) and torch.allclose(one.adjoint(x), ya, atol=1e-13)
    oa.edge_plan.cache_clear()


@pytest.mark.parametrize("mode", MODES)
def test_mixed_axis_tilings_match_scatter_reference(monkeypatch, mode):
    # each axis tiled on its own ("rows/columns": the windows are separable): the same operator as
    # one tiling for both, the scatter reference <= 1e-12 (float64; odd sizes, K > a patch, the
    # outermost segments apart), an exact adjoint, float32 at its rounding
    import svblur.operator.blur as svop

    monkeypatch.setattr(svop, "_EDGE_MIN_SECONDS", 0.0)  # the edge plans' engine calls too
    gen = make_generator(zlib.crc32(repr(("mixed", mode)).encode()))
    edges = set()
    for hh, ww, gy, gx, ks in [(21, 26, 3, 4, 5), (9, 8, 4, 4, 7), (48, 40, 3, 3, 5)]:
        x = torch.randn(2, 1, hh, ww, generator=gen, dtype=torch.float64)
        k = _rand((gy, gx, ks, ks), gen)
        ref = [scatter_reference(x[b, 0].numpy(), k.numpy(), mode) for b in range(2)]
        one = SpatiallyVaryingBlur(k, mode, method="fft", tiling="interval")
        for tiling in ("interval/node", "node/interval"):
            op = SpatiallyVaryingBlur(k, mode, method="fft", tiling=tiling)
            assert op.plan(x.shape).tiling == tiling
            edges.add(op.plan(x.shape).edge_transform)
            y = op(x)
            for b in range(2):
                assert _relerr(y[b, 0], ref[b]) <= 1e-12, (mode, tiling, hh)
            assert float((y - one(x)).abs().max() / y.abs().max()) <= 1e-13
            assert float((op.adjoint(x) - one.adjoint(x)).abs().max() / y.abs().max()) <= 1e-13
            assert adjoint_test(op, x.shape, generator=gen) <= 1e-12, (mode, tiling, hh)
            y32 = op(x.float())
            assert y32.dtype == torch.float32 and float((y32 - y).abs().max() / y.abs().max()) <= 1e-6
            direct = SpatiallyVaryingBlur(k, mode, method="direct", tiling=tiling)
            assert _relerr(direct(x)[0, 0], ref[0]) <= 1e-12 and adjoint_test(direct, x.shape, generator=gen) <= 1e-12
    assert any(e[0] and e[1] for e in edges) and (0, 0) in edges  # edge rows and columns apart, and none


def test_box_apply_takes_per_axis_tilings():
    # a depth layer's box blur (svblur.operator.box) over a plan with one tiling per axis: the whole-image
    # forward everywhere and the adjoint on the box, both methods
    from svblur.operator.box import box_apply

    gen = make_generator(37)
    h, w, box = 48, 64, (10, 30, 20, 41)
    k = _rand((5, 7, 9, 9), gen)
    inside = torch.zeros(1, 1, h, w, dtype=torch.float64)
    inside[..., box[0] : box[1], box[2] : box[3]] = 1.0
    v = torch.randn(2, 3, h, w, generator=gen, dtype=torch.float64) * inside
    for method, tiling in itertools.product(("fft", "direct"), ("interval/node", "node/interval")):
        op = SpatiallyVaryingBlur(k, method=method, tiling=tiling)
        fwd, adj = box_apply(op, v, box), box_apply(op, v, box, adjoint=True)
        assert fwd is not None and adj is not None, (method, tiling)
        assert torch.allclose(fwd, op(v), rtol=0, atol=1e-13), (method, tiling)
        assert torch.allclose(adj, op.adjoint(v) * inside, rtol=0, atol=1e-13), (method, tiling)


@pytest.mark.parametrize("mode", ["zero", "reflect"])
def test_grouped_runs_match_scatter_reference(mode):
    # sizes that are multiples of the grid: the interior pairs and tiles go through one strided
    # view per group (and overlapping tiles through interleaved groups), against the reference
    gen = make_generator(zlib.crc32(repr(("groups", mode)).encode()))
    x = torch.randn(40, 48, generator=gen, dtype=torch.float64)
    k = _rand((4, 6, 7, 7), gen)
    ref = scatter_reference(x.numpy(), k.numpy(), mode)
    for tiling in ("interval", "node"):
        op = SpatiallyVaryingBlur(k, mode, method="fft", tiling=tiling)
        assert _relerr(op(x), ref) <= 1e-12, tiling
        assert adjoint_test(op, (1, 1, 40, 48), generator=gen) <= 1e-12, tiling


def test_unaliased_length_pads_only_rows_of_an_even_number_of_cache_lines():
    from svblur.operator import _overlap_add as oa

    for itemsize in (8, 16):  # complex64, complex128
        for n in range(1, 1100):
            m = oa._unaliased_length(n, itemsize)
            assert (m * itemsize) % 128 != 0, (n, itemsize)  # never an even number of 64-byte lines
            assert m == (n if (n * itemsize) % 128 else n + 4), (n, itemsize)  # padded only where needed
    assert oa._unaliased_length(512, 8) == 516 and oa._unaliased_length(271, 8) == 271


@pytest.mark.parametrize("mode,dtype", [("zero", torch.float32), ("reflect", torch.float64),
                                        ("circular", torch.float32)])
def test_adjoint_rows_padded_against_cache_aliasing_are_bit_equal(monkeypatch, mode, dtype):
    # the adjoint keeps its row-windowed inverse spectra in rows of an unaliased length (a layout
    # change only: a transposing copy of 512-element complex64 rows measured 7x slower than of
    # 516-element ones); bit-equal to unpadded rows, outermost segments apart included, exact adjoint
    import svblur.operator.blur as svop
    from svblur.operator import _overlap_add as oa

    monkeypatch.setattr(svop, "_EDGE_MIN_SECONDS", 0.0)  # the edge plans' engine calls too
    gen = make_generator(zlib.crc32(repr(("unaliased", mode)).encode()))
    x = torch.randn(2, 1, 128, 128, generator=gen, dtype=dtype)
    k = _rand((2, 1, 4, 4, 7, 7), gen, dtype)  # per-sample kernels; segment rows of 32 (16 + pad at the edges)
    op = SpatiallyVaryingBlur(k, mode, method="fft", tiling="interval")
    lengths: list[tuple[int, int]] = []
    padded_length = oa._unaliased_length

    def spy(n: int, itemsize: int) -> int:
        lengths.append((n, padded_length(n, itemsize)))
        return padded_length(n, itemsize)

    monkeypatch.setattr(oa, "_unaliased_length", spy)
    padded = op.adjoint(x)
    assert (32, 36) in lengths and len({n for n, _ in lengths}) == 2, lengths  # padded; edge plans ran
    monkeypatch.setattr(oa, "_unaliased_length", lambda n, itemsize: n)
    assert torch.equal(op.adjoint(x), padded)
    monkeypatch.setattr(oa, "_unaliased_length", padded_length)
    assert adjoint_test(op, x.shape, generator=gen) <= 1e-12


# ----------------------------------------------------------------------------- the operator contract
def test_blur_satisfies_the_linear_operator_protocol():
    from svblur.operator import LinearOperator

    op = SpatiallyVaryingBlur(_rand((2, 2, 3, 3), make_generator(3)))
    assert isinstance(op, LinearOperator)
    assert not isinstance(torch.nn.Identity(), LinearOperator)  # no adjoint


def test_deepinv_names_are_deprecated_aliases():
    op = SpatiallyVaryingBlur(_rand((2, 2, 3, 3), make_generator(4)))
    x = torch.randn(1, 1, 10, 12, dtype=torch.float64, generator=make_generator(5))
    with pytest.warns(DeprecationWarning, match="to_deepinv"):
        assert torch.equal(op.A(x), op(x))
    with pytest.warns(DeprecationWarning, match="to_deepinv"):
        assert torch.equal(op.A_adjoint(x), op.adjoint(x))


def test_to_deepinv_gives_a_linear_physics():
    dinv = pytest.importorskip("deepinv")
    gen = make_generator(6)
    op = SpatiallyVaryingBlur(_rand((2, 2, 5, 5), gen), boundary="reflect")
    physics = op.to_deepinv()
    assert isinstance(physics, dinv.physics.LinearPhysics)
    x = torch.randn(1, 1, 16, 16, dtype=torch.float64, generator=gen)
    assert torch.equal(physics.A(x), op(x)) and torch.equal(physics.A_adjoint(x), op.adjoint(x))
    assert abs(float(physics.adjointness_test(x))) < 1e-10
    norm = float(physics.compute_norm(x, max_iter=200, tol=1e-10, verbose=False))  # deepinv: ||A||² estimate
    assert norm == pytest.approx(operator_norm(op, x.shape, n_iter=200, tol=1e-10, dtype=torch.float64) ** 2, rel=1e-3)


# ----------------------------------------------------------------------------- per-call checks and threads
def test_input_finite_check_catches_nan_inf_and_accepts_overflowing_sums():
    # the check is one sum: a NaN/inf pixel makes it non-finite; a finite image whose sum overflows
    # goes to the exact per-pixel pass and is accepted
    op = SpatiallyVaryingBlur(_rand((2, 2, 3, 3), make_generator(6)).float())
    x = torch.rand(1, 1, 12, 10, generator=make_generator(7))
    for bad in (float("nan"), float("inf"), -float("inf")):
        xb = x.clone()
        xb[0, 0, 5, 4] = bad
        with pytest.raises(ValueError, match=r"x must be finite: it has 1 NaN/inf value\(s\) of 120"):
            op(xb)
        with pytest.raises(ValueError, match=r"y must be finite: it has 1 NaN/inf"):
            op.adjoint(xb)
    xb = x.clone()
    xb[0, 0, 0, 0], xb[0, 0, 1, 1] = float("inf"), -float("inf")  # their sum is NaN, not inf
    with pytest.raises(ValueError, match="it has 2 NaN/inf"):
        op(xb)
    huge = torch.full((1, 1, 12, 10), 3e38)
    assert math.isinf(huge.sum().item())
    op(huge)  # accepted, no ValueError (whether its float32 blur overflows is a matter of the caller's scale)


def test_engine_runs_on_the_thread_cap_and_restores_torch_threads(monkeypatch):
    from svblur.operator import _overlap_add as oa
    from svblur.operator import set_engine_threads

    seen = []
    real = oa.fft_forward

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(oa, "fft_forward", spy)
    op = SpatiallyVaryingBlur(_rand((3, 2, 5, 5), make_generator(8)), method="fft")
    x = torch.randn(1, 2, 17, 13, dtype=torch.float64, generator=make_generator(9))
    prev = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        y1 = op(x)
        assert torch.get_num_threads() == 2 and seen[-1] == 1
        set_engine_threads(None)
        y2 = op(x)
        assert seen[-1] == 2
    finally:
        set_engine_threads(1)
        torch.set_num_threads(prev)
    assert torch.allclose(y1, y2, rtol=0, atol=1e-14)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match=r"n must be an int >= 1 or None"):
            set_engine_threads(bad)


def test_small_kernel_spectra_by_dft_matrices_match_the_padded_fft():
    # kernels much smaller than the transform take two small DFT-matrix products instead of a
    # padded rfft2: the same spectrum to rounding, differentiable, even if first built under
    # inference_mode
    from svblur.operator import _overlap_add as oa

    gen = make_generator(10)
    k = _rand((2, 1, 3, 2, 7, 5), gen)
    with torch.inference_mode():
        oa.kernel_spectra(k, 36, 40)
    ref = torch.fft.rfft2(k, s=(36, 40))
    assert torch.allclose(oa.kernel_spectra(k, 36, 40), ref, rtol=0, atol=1e-14 * float(ref.abs().max()))
    scale = float(ref.abs().max())
    assert torch.allclose(oa.kernel_spectra(k.float(), 36, 40), ref.to(torch.complex64), rtol=0, atol=1e-6 * scale)
    # the engine's transposed layout [..., Fx//2 + 1, Fy], by both routes (DFT matrices; padded rfft2)
    for kk in (k, _rand((1, 1, 2, 2, 13, 11), gen)):
        want = torch.fft.rfft2(kk, s=(36, 40)).transpose(-1, -2)
        got = oa.kernel_spectra(kk, 36, 40, transposed=True)
        assert got.is_contiguous() and torch.allclose(got, want, rtol=0, atol=1e-14 * float(want.abs().max()))
    small = _rand((1, 1, 1, 1, 3, 3), gen).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: torch.view_as_real(oa.kernel_spectra(t, 12, 12)), (small,))


# ----------------------------------------------------------------------------- lazy compiler guard
_NO_DYNAMO = """
import sys, torch
import svblur.operator
from svblur.operator import SpatiallyVaryingBlur as S
from svblur.operator import eager
assert "torch._dynamo" not in sys.modules, "import svblur.operator loaded torch._dynamo"
assert not getattr(S.forward, "_torchdynamo_disable", False)
assert eager._WATCH in sys.meta_path and (S, "forward") in eager._PENDING and (S, "adjoint") in eager._PENDING
import svblur.augmentation  # its layers use the same lazy guard
assert "torch._dynamo" not in sys.modules, "import svblur.augmentation loaded torch._dynamo"
"""

_THEN_DYNAMO = _NO_DYNAMO + """
import torch._dynamo  # what torch.compile does first
assert S.forward._torchdynamo_disable and S.adjoint._torchdynamo_disable and eager._WATCH not in sys.meta_path
op = S(torch.ones(2, 2, 3, 3) / 9)
x = torch.rand(1, 1, 8, 8)
assert torch.allclose(op(x), op.adjoint(x))  # symmetric kernels, zero boundary: A = A^T here
"""


def _run_python(code: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]


@pytest.mark.slow  # a fresh process (~2 s, mostly importing torch)
def test_operator_import_defers_dynamo():
    """``import svblur.operator`` does not import torch._dynamo: the methods wait, plain, for its import."""
    _run_python(_NO_DYNAMO)


@pytest.mark.slow  # imports torch._dynamo (~1.4 s) in a fresh process
def test_dynamo_import_disables_the_operator_methods():
    """Once torch._dynamo is imported the methods are ``torch.compiler.disable``d (a compiled caller runs
    them eagerly: test_hardening's compiled training step) and the hook is gone."""
    _run_python(_THEN_DYNAMO)


@pytest.mark.slow  # imports torch._dynamo when no earlier test did
def test_eager_under_compile_disables_at_once_when_dynamo_is_loaded():
    import torch._dynamo  # noqa: F401 - the case under test: already imported

    from svblur.operator.eager import eager_under_compile

    class Layer:
        @eager_under_compile
        def forward(self, v: int) -> int:
            return v + 1

    assert Layer.forward._torchdynamo_disable
    assert Layer().forward(1) == 2


# ----------------------------------------------------------------------------- unscaled inverses, heap
def test_engine_spectra_carry_the_inverse_normalisation():
    # the engine's inverse transforms run unscaled (norm="forward"): its node spectra are the
    # transposed kernel spectra times 1/(Fy·Fx), conjugated for the adjoint, by both spectrum routes
    from svblur.operator import _overlap_add as oa

    gen = make_generator(31)
    for kk in (_rand((1, 1, 2, 3, 5, 7), gen), _rand((1, 1, 2, 2, 13, 11), gen)):
        want = torch.fft.rfft2(kk, s=(36, 40)).transpose(-1, -2) / (36 * 40)
        tol = 1e-14 * float(want.abs().max())
        assert torch.allclose(oa.engine_spectra(kk, 36, 40), want, rtol=0, atol=tol)
        got = oa.engine_spectra(kk, 36, 40, conjugate=True)
        assert not got.is_conj() and torch.allclose(got, want.conj(), rtol=0, atol=tol)


def test_the_cpu_engine_settles_the_heap_once(monkeypatch):
    import svblur.operator.blur as svop
    from svblur.operator import heap

    calls = []
    monkeypatch.setattr(svop, "settle_heap", lambda: calls.append(1))
    op = SpatiallyVaryingBlur(_rand((2, 2, 3, 3), make_generator(3)))
    op(torch.rand(1, 1, 8, 8)), op.adjoint(torch.rand(1, 1, 8, 8))
    assert len(calls) == 2  # every CPU call asks; the function itself acts once
    monkeypatch.setattr(heap, "_settled", False)
    heap.settle_heap()
    assert heap._settled
    heap.settle_heap()  # a no-op now


_FAULTS = """
import resource, statistics, torch
from svblur.operator import SpatiallyVaryingBlur
torch.set_num_threads(1)
gen = torch.Generator().manual_seed(0)
k = torch.rand(8, 8, 31, 31, generator=gen)
op = SpatiallyVaryingBlur(k / k.sum((-1, -2), keepdim=True))
x = torch.rand(1, 1, 1024, 1024, generator=gen)
for fn in (op, op.adjoint):
    faults = []
    for _ in range(10):
        r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        y = fn(x)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
        del y
    assert statistics.median(faults[2:]) <= 64, faults  # 3-8 k per call unsettled (docs/operator.md)
"""


@pytest.mark.slow  # a fresh process (~3 s: importing torch, 20 calls at 1024²)
@pytest.mark.skipif(not sys.platform.startswith("linux") or "glibc" not in (os.confstr("CS_GNU_LIBC_VERSION") or ""),
                    reason="glibc's heap thresholds")
def test_a_fresh_process_faults_no_pages_per_call():
    """In a plain process (nothing settled by the caller) a call reuses the previous call's heap:
    a median of ~0 minor page faults per forward and adjoint at 1024², grid 8, K 31."""
    _run_python(_FAULTS)
