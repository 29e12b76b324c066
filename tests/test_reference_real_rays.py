"""The per-pixel real-ray reference (svblur.field.per_pixel_real_ray_blur): the octant symmetry, the scatter
formula, convergence in the pupil and agreement with real_ray_kernel, bad input."""
from __future__ import annotations

import functools

import pytest
import torch

from conftest import make_generator
from svblur import presets
from svblur.field import per_pixel_real_ray_blur, per_pixel_real_ray_kernels
from svblur.psf import psf_kernel

D = torch.float64


@functools.lru_cache(maxsize=1)
def _lens_and_pitch() -> tuple[object, float]:
    """The Cooke triplet opened 2x, at the pitch that puts the 20° field at the corner of a 128² image (spots of
    0.6-1.7 px, coma and astigmatism): the polar benchmark's lens."""
    from svblur.augmentation.prescriptions import shift_and_stop
    from svblur.lenses.raytrace import field_from_angle

    base = presets.cooke_triplet()
    return shift_and_stop(base, 0.0, 2.0), float(field_from_angle(base, 20.0)[1]) / (2**0.5 * 127 / 2)


def _expand(kern: torch.Tensor, index: torch.Tensor, transpose: torch.Tensor, flip: torch.Tensor) -> torch.Tensor:
    k = kern[index]
    k = torch.where(transpose[..., None, None], k.transpose(-1, -2), k)
    k = torch.where(flip[0][..., None, None], k.flip(-1), k)
    return torch.where(flip[1][..., None, None], k.flip(-2), k)  # [H, W, K, K]


def test_octant_kernels_are_the_kernels_traced_at_each_pixel_and_the_blur_is_the_scatter_formula():
    """A centred 24² image of a rotationally symmetric lens: the octant's traced kernels, mirrored and transposed,
    are the kernels traced at the pixels themselves, one in each octant (the pupil maps onto itself, so to
    rounding), and the blur is y[t] = sum_s h_s[t - s] x[s] with a zero boundary."""
    lens, p = _lens_and_pitch()
    N, K, quad = 24, 7, dict(n_radial=9, n_angular=16)
    octant = per_pixel_real_ray_kernels(lens, N, p, K, points_per_trace=200, **quad)
    assert octant[0].shape[0] == 12 * 13 // 2  # (u, v) in {0.5, ..., 11.5}, v <= u
    kf = _expand(*octant)
    assert kf.shape == (N, N, K, K) and float((kf.sum((-1, -2)) - 1).abs().max()) < 1e-12
    picks = [(dy, dx) for a, b in ((2.5, 9.5), (9.5, 2.5)) for dy, dx in ((a, b), (a, -b), (-a, b), (-a, -b))]
    for dy, dx in picks:  # one pixel of each octant, traced on its own (a one-pixel image, the axis off it)
        own = per_pixel_real_ray_kernels(lens, 1, p, K, axis=(-dy, -dx), symmetry="none", **quad)[0][0]
        assert float((kf[int(dy + 11.5), int(dx + 11.5)] - own).abs().max()) < 1e-12, (dy, dx)
    # the eight kernels differ (coma turns with the azimuth): the symmetry maps are not trivially right
    ks = torch.stack([kf[int(dy + 11.5), int(dx + 11.5)] for dy, dx in picks])
    gaps = (ks[:, None] - ks[None]).abs().sum((-1, -2)) + torch.eye(8, dtype=D)
    assert float(gaps.min()) > 0.01, gaps

    x = torch.rand(2, 1, N, N, dtype=D, generator=make_generator(3))
    y = per_pixel_real_ray_blur(lens, x, p, K, kernels=octant)
    pad = torch.zeros(2, 1, N + K - 1, N + K - 1, dtype=D)
    for i in range(K):  # y[r + i - K//2, c + j - K//2] += h_(r,c)[i, j] x[r, c], all (r, c) at once
        for j in range(K):
            pad[..., i:i + N, j:j + N] += kf[..., i, j] * x
    expect = pad[..., K // 2:K // 2 + N, K // 2:K // 2 + N]
    assert torch.allclose(y, expect, rtol=1e-12, atol=1e-14)
    # HW in, HW out, in the input's dtype
    y32 = per_pixel_real_ray_blur(lens, x[0, 0].float(), p, K, kernels=octant)
    assert y32.dtype == torch.float32 and y32.shape == (N, N)
    assert torch.allclose(y32.double(), y[0, 0], atol=1e-6)


def test_reference_kernels_converge_in_the_pupil_and_agree_with_real_ray_kernel():
    """At three field points of the opened triplet (25-75 % of the 20° field) the traced kernels converge as the
    pupil is refined (13x24 -> 25x48 -> 49x96; the default 97x192 is measured in the benchmark) and agree with
    real_ray_kernel, an independent quadrature (its interpolated ray map), to the latter's ray noise: measured
    0.11-0.40 % L1 here, 0.7-2.5e-3 relative L2 on the double Gauss (docs/field.md); a kernel rotated the wrong
    way is 17-31 % off."""
    lens, p = _lens_and_pitch()
    K = 11
    pts = ((20.5, 10.5), (40.5, 0.5), (60.5, 30.5))  # (u, v) px from the axis: a one-pixel image with the axis off it

    def traced(rays: tuple[int, int]) -> torch.Tensor:
        return torch.stack([per_pixel_real_ray_kernels(lens, 1, p, K, axis=(-v, -u), n_radial=rays[0],
                                                       n_angular=rays[1], symmetry="none")[0][0] for u, v in pts])

    ref = traced((49, 96))
    d_coarse = (traced((13, 24)) - ref).abs().sum((-1, -2))
    d_mid = (traced((25, 48)) - ref).abs().sum((-1, -2))
    # measured: 13x24 0.8-2.5 % L1, 25x48 0.04-0.44 % (each doubling 5-20x closer)
    assert bool((d_mid < 0.4 * d_coarse).all()), (d_coarse, d_mid)
    direct = torch.stack([psf_kernel(lens, torch.tensor(u * p, dtype=D), torch.tensor(v * p, dtype=D), p, K,
                                     model="real_rays", plane="sensor", dtype=D) for u, v in pts])
    l1 = (direct - ref).abs().sum((-1, -2))
    assert float(l1.max()) < 0.008, l1
    # and the kernel is centred where distortion="kernel" puts it: its centroid is the real spot's, off the
    # paraxial point along the radius (the triplet's distortion), not across it
    c = torch.arange(K, dtype=D) - K // 2
    cx, cy = (ref.sum(-2) * c).sum(-1), (ref.sum(-1) * c).sum(-1)
    u, v = torch.tensor([q[0] for q in pts], dtype=D), torch.tensor([q[1] for q in pts], dtype=D)
    sin_off_radius = (cx * v - cy * u) / (torch.hypot(cx, cy) * torch.hypot(u, v))
    assert float(torch.hypot(cx, cy).min()) > 0.05 and float(sin_off_radius.abs().max()) < 0.02, sin_off_radius


def test_bad_input_names_the_parameter():
    lens, p = _lens_and_pitch()
    with pytest.raises(TypeError, match="Prescription"):
        per_pixel_real_ray_kernels(presets.single_lens_camera(), 4, p, 5)
    with pytest.raises(ValueError, match="square image"):
        per_pixel_real_ray_kernels(lens, (4, 6), p, 5)
    with pytest.raises(ValueError, match="square image"):
        per_pixel_real_ray_kernels(lens, 4, p, 5, axis=(1.0, 1.5))
    with pytest.raises(ValueError, match="multiple of 4"):
        per_pixel_real_ray_kernels(lens, 4, p, 5, n_angular=10)
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        per_pixel_real_ray_kernels(lens, 4, p, 6)
    with pytest.raises(ValueError, match="symmetry"):
        per_pixel_real_ray_kernels(lens, 4, p, 5, symmetry="quadrant")
    with pytest.raises(ValueError, match="pixel_pitch"):
        per_pixel_real_ray_kernels(lens, 4, float("nan"), 5)
    with pytest.raises(ValueError, match="n_radial"):
        per_pixel_real_ray_kernels(lens, 4, p, 5, n_radial=0)
    kern = (torch.zeros(3, 5, 5, dtype=D), torch.zeros(4, 4, dtype=torch.long), torch.zeros(4, 4, dtype=torch.bool),
            torch.zeros(2, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="kernels are for image"):
        per_pixel_real_ray_blur(lens, torch.zeros(5, 5), p, 5, kernels=kern)
    from svblur.lenses.frames import Frame

    s = lens.surfaces[2]
    moved = lens.replace(surfaces=lens.surfaces[:2] + (s.replace(frame_before=Frame(decenter_x=0.05)),)
                         + lens.surfaces[3:])
    with pytest.raises(ValueError, match="rotationally symmetric"):
        per_pixel_real_ray_kernels(moved, 4, p, 5)
