"""Relative illumination (svblur/photometry): closed forms, vignetting against brute force, gradients."""
from __future__ import annotations

import math

import pytest
import torch

from svblur import Lens
from svblur.lenses import Prescription, Surface, chief_ray, field_from_angle, trace_rays
from svblur.photometry import relative_illumination

pytestmark = pytest.mark.cpu_only(reason="the real-lens family runs on the CPU")

N_BK7 = (1.5168, 64.17)


def _thin_lens(front_stop: float | None = None, epd: float = 5.0, r: float = 51.68) -> Prescription:
    """A 0.2 mm biconvex lens, f ≈ 50 mm; stop at the lens, or ``front_stop`` mm in front of it."""
    lens = [Surface(radius=r, thickness=0.2, material=N_BK7, stop=front_stop is None),
            Surface(radius=-r, thickness=None)]
    if front_stop is not None:
        lens.insert(0, Surface(thickness=front_stop, stop=True))
    return Prescription(lens, entrance_pupil_diameter=epd)


def test_thin_lens_stop_at_lens_follows_cos4():
    lens = _thin_lens()
    th = torch.tensor([5.0, 15.0, 22.5, 30.0], dtype=torch.float64)
    x, y = field_from_angle(lens, th, 0.0)
    ri = relative_illumination(lens, x, y, plane="focused", vignetting=False)  # no semi-diameters to clip
    cos4 = torch.cos(torch.deg2rad(th)) ** 4
    assert torch.allclose(ri, cos4, rtol=5e-3)


def test_stop_in_front_gives_the_pupil_aberration_form():
    """A stop in front: energy conservation in object space. The beam's cross-section is the stop's
    area times cos θ, and it lands on the area the real chief ray sweeps, so
    RI(θ) = f² cos θ sin θ / (h(θ) h'(θ)) with h the real chief-ray height (the distortion and the
    pupil aberration that cos⁴ of the image-space angle leaves out)."""
    lens = _thin_lens(front_stop=15.0)
    th = torch.tensor([5.0, 10.0, 15.0], dtype=torch.float64)
    t = torch.deg2rad(th).requires_grad_(True)
    x, y = field_from_angle(lens, torch.rad2deg(t), 0.0)
    h = chief_ray(lens, x, y)[0][..., 0]
    dh = torch.autograd.grad(h.sum(), t)[0]
    f = lens.paraxial().efl
    expected = (f**2 * torch.cos(t) * torch.sin(t) / (h * dh)).detach()
    ri = relative_illumination(lens, x.detach(), y.detach(), plane="focused")
    assert torch.allclose(ri, expected, rtol=5e-3)
    cos4 = torch.cos(t.detach()) ** 4
    assert (ri - cos4).abs().max() > 0.02  # a different law from cos^4: the test can tell them apart


def test_mechanical_vignetting_is_the_clipped_pupil_fraction():
    """A clipping semi-diameter behind the stop: RI with / without vignetting equals the fraction
    of a brute-force uniform pupil sampling (unit weights, its own grid) that passes the apertures."""
    lens = Prescription([Surface(thickness=15.0, stop=True),
                         Surface(radius=51.68, thickness=0.8, material=N_BK7, semi_diameter=5.0),
                         Surface(radius=-51.68, thickness=None)], entrance_pupil_diameter=8.0)
    th = torch.tensor([0.0, 8.0, 14.0], dtype=torch.float64)
    x, y = field_from_angle(lens, th, 0.0)
    with_v = relative_illumination(lens, x, y, plane="focused", n_radial=24, n_angular=48)
    without = relative_illumination(lens, x, y, plane="focused", vignetting=False)
    n = 161
    u = torch.linspace(-1, 1, n, dtype=torch.float64)
    px, py = torch.meshgrid(u, u, indexing="xy")
    inside = px**2 + py**2 <= 1
    px, py = px[inside], py[inside]
    arrived = trace_rays(lens, x, y, plane="focused", pupil=(px, py), clip=True).valid[..., 0, :]
    fraction = arrived.double().mean(-1)
    assert fraction[0] == 1 and fraction[-1] < 0.8  # the far field is vignetted
    assert torch.allclose(with_v / without, fraction / fraction[0], atol=0.01)


def _vignetting_lens(sd=5.0, radius=51.68, stop_distance=15.0, epd=8.0):
    return Prescription([Surface(thickness=stop_distance, stop=True),
                         Surface(radius=radius, thickness=0.8, material=N_BK7, semi_diameter=sd),
                         Surface(radius=-51.68, thickness=None)], entrance_pupil_diameter=epd)


def test_smooth_vignetted_fraction_converges_to_the_clipped_area_and_has_a_gradient():
    """The soft-edged clipped area: closer to a dense brute-force count than the count at the same
    sampling, exact where nothing clips, and differentiable (the count's gradient is zero): its
    derivative in the semi-diameter and the field matches central differences."""
    from svblur.photometry import vignetted_fraction

    lens = _vignetting_lens()
    x, y = field_from_angle(lens, torch.tensor([0.0, 11.0, 17.0], dtype=torch.float64), 0.0)
    n = 141
    u = torch.linspace(-1, 1, n, dtype=torch.float64)
    px, py = torch.meshgrid(u, u, indexing="xy")
    inside = px**2 + py**2 <= 1
    brute = trace_rays(lens, x, y, plane="focused", pupil=(px[inside], py[inside])).valid[..., 0, :].double().mean(-1)
    smooth = vignetted_fraction(lens, x, y, plane="focused", n_radial=12, n_angular=24)
    count = 1 - trace_rays(lens, x, y, plane="focused", n_radial=12, n_angular=24).lost[..., 0]
    assert float(smooth[0]) == 1.0 and float(brute[-1]) < 0.5
    # the brute-force grid itself is good to ~1e-3 (141² pixels of the disc's edge)
    assert float((smooth - brute).abs().max()) < 3e-3 < float((count - brute).abs().max())

    def frac(sd, h):
        return vignetted_fraction(_vignetting_lens(sd=sd), h, 0.0, plane="focused", n_radial=8, n_angular=16)

    sd = torch.tensor(5.0, dtype=torch.float64, requires_grad=True)
    h = x[1].clone().requires_grad_(True)
    g_sd, g_h = torch.autograd.grad(frac(sd, h), (sd, h))
    d = 1e-5
    with torch.no_grad():
        fd_sd = (frac(sd + d, h) - frac(sd - d, h)) / (2 * d)
        fd_h = (frac(sd, h + d) - frac(sd, h - d)) / (2 * d)
    assert float(g_sd) > 0.05 and float(g_h) < -0.005  # a larger aperture passes more; a farther field less
    assert float(g_sd) == pytest.approx(float(fd_sd), rel=1e-4)
    assert float(g_h) == pytest.approx(float(fd_h), rel=1e-4)


@pytest.mark.slow
def test_gradcheck_vignetting():
    """float64 gradcheck of the vignetted relative illumination in radius, thickness, stop size, field."""
    def ri(radius, stop_distance, epd, h):
        lens = _vignetting_lens(radius=radius, stop_distance=stop_distance, epd=epd)
        return relative_illumination(lens, h, 0.0, plane="focused", n_edge=12, n_radial=8, n_angular=16)

    args = (torch.tensor(51.68, dtype=torch.float64, requires_grad=True),
            torch.tensor(15.0, dtype=torch.float64, requires_grad=True),
            torch.tensor(8.0, dtype=torch.float64, requires_grad=True),
            torch.tensor(9.0, dtype=torch.float64, requires_grad=True))
    assert float(ri(*args).detach()) < 0.85  # vignetted there
    assert torch.autograd.gradcheck(ri, args, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_paper_lens_pinhole_is_cos4_and_a_large_pupil_is_brighter_at_the_edge():
    z2 = 10.0
    s = z2 * torch.tan(torch.deg2rad(torch.tensor([10.0, 25.0, 40.0], dtype=torch.float64)))
    pin = relative_illumination(Lens(aperture_radius=1e-3, z1=math.inf, z2=z2), s, 0.0)
    assert torch.allclose(pin, (z2 / torch.hypot(s, torch.tensor(z2))) ** 4, rtol=1e-6)
    wide = relative_illumination(Lens(aperture_radius=4.0, z1=math.inf, z2=z2), s, 0.0)
    # a disc of radius a: the exact Lambertian-disc form (checked against direct integration)
    a = 4.0
    r = torch.linspace(0, a, 801, dtype=torch.float64)[None, :, None]
    ph = torch.linspace(0, 2 * math.pi, 801, dtype=torch.float64)[None, None, :]
    dx, dy = r * torch.cos(ph) - s[:, None, None], r * torch.sin(ph)
    d2 = dx * dx + dy * dy + z2 * z2
    integrand = z2 * z2 / d2**2 * r  # cos θ cos θ' / d² · r dr dφ
    e = torch.trapezoid(torch.trapezoid(integrand, ph[0, 0], dim=-1), r[0, :, 0], dim=-1)
    e0 = math.pi * a * a / (z2 * z2 + a * a)
    assert torch.allclose(wide, e / e0, rtol=1e-4)
    assert bool((wide > pin).all())


def test_gradcheck_paper_lens():
    def paper(radius, z2, s):
        return relative_illumination(Lens(aperture_radius=radius, z1=math.inf, z2=z2), s, 0.3 * s)

    args = (torch.tensor(1.5, dtype=torch.float64, requires_grad=True),
            torch.tensor(12.0, dtype=torch.float64, requires_grad=True),
            torch.tensor([2.0, 6.0], dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(paper, args)


def test_prescription_gradient_matches_finite_difference():
    """The fast check: d RI / d(field) and d RI / d(stop size) of a real lens against central differences."""
    def ri(epd, h):
        lens = Prescription([Surface(thickness=15.0, stop=True), Surface(radius=51.68, thickness=0.2, material=N_BK7),
                             Surface(radius=-51.68, thickness=None)], entrance_pupil_diameter=epd)
        return relative_illumination(lens, h, 0.0, n_edge=12, vignetting=False)

    epd = torch.tensor(5.0, dtype=torch.float64, requires_grad=True)
    h = torch.tensor(8.0, dtype=torch.float64, requires_grad=True)
    g_epd, g_h = torch.autograd.grad(ri(epd, h), (epd, h))
    d = 1e-5
    with torch.no_grad():
        fd_epd = (ri(epd + d, h) - ri(epd - d, h)) / (2 * d)
        fd_h = (ri(epd, h + d) - ri(epd, h - d)) / (2 * d)
    assert float(g_h) == pytest.approx(float(fd_h), rel=1e-4) and float(g_h) < 0
    assert float(g_epd) == pytest.approx(float(fd_epd), rel=1e-3, abs=1e-7)


@pytest.mark.slow
def test_gradcheck_prescription():
    def real(radius, thickness, epd, h):
        lens = Prescription([Surface(thickness=thickness, stop=True),
                             Surface(radius=radius, thickness=0.2, material=N_BK7),
                             Surface(radius=-51.68, thickness=None)], entrance_pupil_diameter=epd)
        return relative_illumination(lens, h, 0.0, n_edge=16, vignetting=False)

    args = (torch.tensor(51.68, dtype=torch.float64, requires_grad=True),
            torch.tensor(15.0, dtype=torch.float64, requires_grad=True),
            torch.tensor(5.0, dtype=torch.float64, requires_grad=True),
            torch.tensor(8.0, dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(real, args, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_bad_optics_type():
    with pytest.raises(TypeError, match="optics must be"):
        relative_illumination("cooke_triplet", 0.0, 0.0)
    with pytest.raises(TypeError, match="ray-trace options"):
        relative_illumination(Lens(aperture_radius=1.0, z1=math.inf, z2=10.0), 0.0, 0.0, n_edge=8)


# -- photometry="relative": the kernels carry the light that reaches the sensor ----------------------


def _wide_lens() -> Lens:
    return Lens(aperture_radius=0.2, z1=1.0, z2=1.0, D=-0.002)  # in focus, a short exit-pupil distance: strong falloff


def test_psf_field_relative_kernels_carry_the_illumination_and_stay_adjoint():
    from svblur import PSFField, adjoint_test

    lens = _wide_lens()
    f = PSFField(lens, (24, 32), 0.02, photometry="relative")
    ri_nodes = relative_illumination(lens, f.node_x, f.node_y)
    assert torch.allclose(f.kernels.sum((-1, -2)).double(), ri_nodes, atol=1e-6)
    # a flat scene comes out as the illumination map, to one grey level (the nodes were chosen for it)
    from svblur.photometry import relative_illumination_map

    flat = f.operator(boundary="replicate")(torch.ones(1, 1, 24, 32))[0, 0]
    ri_map = relative_illumination_map(lens, (24, 32), 0.02)
    # the nodes interpolate the map to one grey level; the blur of the border adds up to one more
    assert float(ri_map.min()) < 0.8 and float((flat - ri_map).abs().max()) < 2 / 255
    assert adjoint_test(f.operator(), (1, 1, 24, 32)) < 1e-12
    unit = PSFField(lens, (24, 32), 0.02, grid=f.grid, kernel_size=f.kernel_size)
    assert torch.allclose(unit.kernels.sum((-1, -2)), torch.ones(()), atol=1e-6)


def test_relative_photometry_skips_a_negligible_falloff():
    from svblur import PSFField, psf_kernel

    tele = Lens(aperture_radius=0.5, z1=math.inf, z2=200.0)  # 0.3 mm corner at 200 mm: falloff ~1e-5
    f = PSFField(tele, (32, 32), 0.01, photometry="relative")
    g = PSFField(tele, (32, 32), 0.01)
    assert f.illumination is None and torch.equal(f.kernels, g.kernels) and "not applied" in f.explain()
    lens = _wide_lens()
    k = psf_kernel(lens, 0.3, 0.1, 0.01, 15, plane="sensor", photometry="relative")
    assert float(k.sum()) == pytest.approx(float(relative_illumination(lens, 0.3, 0.1)), rel=1e-6)


def test_lens_blur_relative_darkens_the_corners_as_the_lens_does():
    from svblur import LensBlur, RandomLensBlur
    from svblur.photometry import relative_illumination_map

    lens = _wide_lens()
    x = torch.ones(1, 1, 40, 40)
    y = LensBlur(lens, 0.01, photometry="relative", boundary="replicate")(x)[0, 0]
    # RI ⊙ x then the blur: a flat scene gives the (slightly blurred) illumination map
    assert torch.allclose(y, relative_illumination_map(lens, (40, 40), 0.01), atol=2e-3)
    aug = RandomLensBlur(p=1.0, photometry="relative", generator=torch.Generator().manual_seed(0))
    xb = torch.ones(3, 1, 32, 32)
    out = aug(xb)
    assert bool((out[:, 0, 0, 0] < 0.95).all()) and torch.equal(aug(xb, params=aug._params), out)


def test_camera_channels_resolve_to_the_profile_response():
    from svblur.field._real_rays import _resolve_channels
    from svblur.sensor import camera_response

    names, spectra = _resolve_channels("camera:nikon_d850")
    resp = camera_response("nikon_d850")
    assert names == ("R", "G", "B")
    assert all(torch.equal(w, resp.wavelengths[c]) for c, (w, _) in enumerate(spectra))
    with pytest.raises(ValueError, match="camera must be one of"):
        _resolve_channels("camera:nope")


def test_depth_blur_passes_photometry_to_its_layers():
    from svblur import DepthBlur
    from svblur.depth import ThickLens

    cam = ThickLens.preset("single_lens_camera")
    depth = torch.full((1, 1, 24, 32), 2000.0)
    flat = torch.ones(1, 1, 24, 32)
    unit = DepthBlur(cam, (24, 32), 16 * 1.4e-3, 2000.0, boundary="replicate")(flat, depth)
    rel = DepthBlur(cam, (24, 32), 16 * 1.4e-3, 2000.0, boundary="replicate", photometry="relative")(flat, depth)
    from svblur.photometry import relative_illumination_map

    ratio = (rel / unit)[0, 0]  # the layer's darkening, whatever the blur and warp do to a flat scene
    ri = relative_illumination_map(cam.lens_at(2000.0), (24, 32), 16 * 1.4e-3)
    assert float(ri.min()) < 1 - 2 / 255
    assert float((ratio - ri).abs().max()) < 2 / 255
