"""Lens container, validation and constructors (from_thick_lens, from_wavefront), presets."""
from __future__ import annotations

import json
import math

import pytest
import torch

from svblur import presets
from svblur.optics import LENS_FIELDS, Lens
from svblur.optics.trace import pupil_quadrature, ray_map

BASE = dict(B=-0.04, C=-0.17, D=-0.28, E=0.3, F=0.02, aperture_radius=0.9, pupil_magnification=1.36,
            z1=4.08, z2=3.9)


def test_fields_are_float64_and_positional_order():
    lens = Lens(*[BASE[n] for n in LENS_FIELDS])
    for n in LENS_FIELDS:
        t = getattr(lens, n)
        assert t.dtype == torch.float64 and float(t) == pytest.approx(BASE[n])
    assert lens.batch_shape == ()


def test_batch_shape_broadcasts_and_indexing():
    lens = Lens(B=torch.tensor([[-0.04], [0.0]]), C=torch.tensor([0.1, 0.2, 0.3]), aperture_radius=1.0,
                z1=5.0, z2=4.0)
    assert lens.batch_shape == (2, 3)
    sub = lens[1, 2]
    assert sub.batch_shape == () and float(sub.C) == pytest.approx(0.3) and float(sub.B) == 0.0
    assert lens[0].batch_shape == (3,)
    with pytest.raises(ValueError, match="broadcast"):
        Lens(B=torch.zeros(2), C=torch.zeros(3), aperture_radius=1.0, z1=5.0, z2=4.0)


def test_ratio_and_derived():
    lens = Lens(**BASE)
    assert float(lens.ratio) == pytest.approx(3.9 / 4.08)
    inf = lens.replace(z1=math.inf)
    assert float(inf.ratio) == 0.0 and float(inf.inv_z1) == 0.0 and float(inf.defocus_factor) == 1.0
    assert float(lens.f_number) == pytest.approx(3.9 / (2 * 1.36 * 0.9))


def test_replace_stack_to_dict_roundtrip():
    lens = Lens(**BASE)
    two = Lens.stack([lens, lens.replace(B=0.01, z1=math.inf)])
    assert two.batch_shape == (2,)
    d = two.to_dict()
    back = Lens.from_dict(json.loads(json.dumps(d)))
    for n in LENS_FIELDS:
        assert torch.equal(getattr(back, n), getattr(two, n).expand(2))
    assert Lens.from_dict({**Lens(**BASE).to_dict(), "z1": "inf"}).z1.item() == math.inf
    with pytest.raises(ValueError, match="unknown"):
        Lens.from_dict({**BASE, "G": 1.0})
    with pytest.raises(TypeError):
        lens.replace(G=1.0)
    with pytest.raises(ValueError, match="equal batch"):
        Lens.stack([lens, two])


def test_immutable_and_to():
    lens = Lens(**BASE)
    with pytest.raises(AttributeError):
        lens.B = 1.0
    assert lens.to("cpu").device.type == "cpu"


def test_gradients_flow_to_fields():
    B = torch.tensor(-0.04, dtype=torch.float64, requires_grad=True)
    lens = Lens(**{**BASE, "B": B})
    (lens.B * 2).backward()
    assert B.grad is not None


@pytest.mark.parametrize("field,value,match", [
    ("aperture_radius", 0.0, "aperture_radius"),
    ("aperture_radius", -1.0, "aperture_radius"),
    ("pupil_magnification", 0.0, "pupil_magnification"),
    ("pupil_magnification", math.inf, "pupil_magnification"),
    ("z1", 0.0, "z1"),
    ("z2", 0.0, "z2"),
    ("z2", -1.0, "z2"),
    ("z2", math.inf, "z2"),
    ("B", math.nan, "B"),
    ("F", math.inf, "F"),
    ("z1", math.nan, "z1"),
])
def test_validation_names_parameter_and_value(field, value, match):
    with pytest.raises(ValueError, match=match) as info:
        Lens(**{**BASE, field: value})
    assert str(value)[:3].lower() in str(info.value).lower()


def test_type_errors():
    with pytest.raises(TypeError):
        Lens(**{**BASE, "B": "big"})
    with pytest.raises(TypeError):
        Lens(**{**BASE, "B": torch.tensor([True])})
    with pytest.raises(TypeError, match="missing"):
        Lens(B=0.0)


def test_z1_may_be_infinite_or_negative():
    assert Lens(**{**BASE, "z1": -math.inf}).ratio.item() == 0.0
    assert Lens(**{**BASE, "z1": -10.0}).ratio.item() == pytest.approx(-0.39)


# --------------------------------------------------------------------------- from_thick_lens
def test_thick_lens_table1_reading():
    lens = Lens.from_thick_lens(24.1078, 136.2007, 38.2355, 100e3, 58.0355, 31.0)
    s, sp = 24.1078 - 136.2007, 38.2355
    f = 1 / (1 / s + 1 / sp)
    assert f == pytest.approx(58.030, abs=1e-3)
    assert abs(float(lens.pupil_magnification)) == pytest.approx(0.34111, abs=1e-5)
    zfoc = 1 / (1 / f - 1 / 100e3)
    assert float(lens.z1) == pytest.approx(zfoc - sp, rel=1e-12)
    assert float(lens.z1) == pytest.approx(19.828, abs=1e-3)
    assert float(lens.z2) == pytest.approx(19.800, abs=1e-3)


def test_thick_lens_table2_needs_flipped_reading():
    with pytest.raises(ValueError, match="focal length"):
        Lens.from_thick_lens(0.7157, 1.5079, 1.0767, 10e3, 3.0834, 0.94)
    lens = Lens.from_thick_lens(0.7157, 1.5079, 1.0767, 10e3, 3.0834, 0.94, pupil_reading="flipped")
    assert abs(float(lens.pupil_magnification)) == pytest.approx(1.359, abs=1e-3)
    assert float(lens.z2) == pytest.approx(4.160, abs=1e-3)
    # Gaussian optics: Z2/|M| is close to f = 2.998 mm.
    assert float(lens.z2 / lens.pupil_magnification.abs()) == pytest.approx(3.06, abs=0.01)


def test_thick_lens_object_at_focus_gives_infinite_z1_and_virtual_image():
    f = 50.0
    at_f = Lens.from_thick_lens(10.0, 30.0, 20.0, f, 60.0, 5.0, focal_length=f)
    assert math.isinf(float(at_f.z1)) and float(at_f.ratio) == 0.0
    inside = Lens.from_thick_lens(10.0, 30.0, 20.0, 0.5 * f, 60.0, 5.0, focal_length=f)
    assert float(inside.z1) < 0
    at_inf = Lens.from_thick_lens(10.0, 30.0, 20.0, math.inf, 60.0, 5.0, focal_length=f)
    assert float(at_inf.z1) == pytest.approx(f - 20.0)


@pytest.mark.parametrize("kw,match", [
    (dict(z_enter=24.1078), "z_enter"),
    (dict(z_exit=0.0), "z_exit"),
    (dict(focal_length=-5.0), "focal_length"),
    (dict(z_obj=0.0), "z_obj"),
    (dict(z_img=0.0, defocus=-60.0), "z2"),
    (dict(pupil_reading="mirror"), "pupil_reading"),
])
def test_thick_lens_validation(kw, match):
    args = dict(t_lens=24.1078, z_enter=136.2007, z_exit=38.2355, z_obj=100e3, z_img=58.0355, aperture_radius=31.0)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        Lens.from_thick_lens(**args)


# --------------------------------------------------------------------------- from_wavefront
@pytest.mark.parametrize("m", [1.3, -0.7])
def test_from_wavefront_reproduces_wavefront_transverse_aberration(m):
    """ε = −(Z1/(|M|R)) ∇_u W on the focused plane equals the model's (Z1/M) Δ(ρ, θ)."""
    R, Z1, h_max = 0.8, 5.0, 0.6
    W = dict(W040=2e-3, W131=-1.5e-3, W222=1e-3, W220=-2.5e-3, W311=0.7e-3)
    lens = Lens.from_wavefront(**W, field_height=h_max, aperture_radius=R, z1=Z1, z2=Z1,
                               pupil_magnification=m)
    xs = torch.tensor([0.0, 0.4, -0.3], dtype=torch.float64)
    ys = torch.tensor([0.0, 0.25, 0.5], dtype=torch.float64)
    px, py, _ = pupil_quadrature(torch.tensor(R, dtype=torch.float64), 5, 9)
    sx, sy = ray_map(lens, xs, ys, px, py)  # in focus: arrival on the focused plane
    u = torch.stack((px, py), -1) * (m / (abs(m) * R))  # normalised exit-pupil point
    u = u.expand(3, -1, -1).clone().requires_grad_(True)
    H = torch.stack((xs, ys), -1)[:, None, :] / h_max
    uu = (u * u).sum(-1)
    uH = (u * H).sum(-1)
    HH = (H * H).sum(-1)
    Wf = W["W040"] * uu**2 + W["W131"] * uu * uH + W["W222"] * uH**2 + W["W220"] * HH * uu + W["W311"] * HH * uH
    (grad,) = torch.autograd.grad(Wf.sum(), u)
    eps = -(Z1 / (abs(m) * R)) * grad
    assert torch.allclose(sx - xs[:, None], eps[..., 0], atol=1e-15, rtol=1e-11)
    assert torch.allclose(sy - ys[:, None], eps[..., 1], atol=1e-15, rtol=1e-11)


def test_from_wavefront_in_waves_and_field_slope():
    a = Lens.from_wavefront(W040=2.0, field_height=0.5, aperture_radius=1.0, z1=5.0, z2=5.0, wavelength=5e-4)
    b = Lens.from_wavefront(W040=1e-3, field_slope=0.1, aperture_radius=1.0, z1=5.0, z2=5.0)
    assert float(a.B) == pytest.approx(float(b.B))
    c = Lens.from_wavefront(W131=1e-3, field_slope=0.1, aperture_radius=1.0, z1=math.inf, z2=5.0)
    assert float(c.F) == pytest.approx(1e-3 / 0.1)
    with pytest.raises(ValueError, match="exactly one"):
        Lens.from_wavefront(W040=1.0, aperture_radius=1.0, z1=5.0, z2=5.0)
    with pytest.raises(ValueError, match="field_slope"):
        Lens.from_wavefront(W040=1.0, field_height=1.0, aperture_radius=1.0, z1=math.inf, z2=5.0)
    with pytest.raises(ValueError, match="wavelength"):
        Lens.from_wavefront(W040=1.0, field_height=1.0, aperture_radius=1.0, z1=5.0, z2=5.0, wavelength=0.0)


# --------------------------------------------------------------------------- presets
def test_presets_geometry_and_sensors():
    ir = presets.ir_telescope()
    assert float(ir.z2) == pytest.approx(19.800, abs=1e-3)
    assert float(presets.ir_telescope(defocus=0.2).z2 - ir.z2) == pytest.approx(0.2)
    cam = presets.single_lens_camera()
    assert float(cam.aperture_radius) == pytest.approx(0.47)
    assert float(presets.single_lens_camera(aperture_reading="radius").aperture_radius) == pytest.approx(0.94)
    assert set(presets.SENSORS) == {"ir_telescope", "single_lens_camera"} == set(presets.PRESETS)
    # The camera sensor puts the paper's 10° field near the image corner.
    s = presets.SENSORS["single_lens_camera"]
    theta = float(cam.pupil_magnification.abs() / cam.z2) * s.half_diagonal
    assert math.degrees(math.atan(theta)) == pytest.approx(10.0, abs=0.6)
    with pytest.raises(ValueError):
        presets.Sensor(pixel_pitch=0.0, image_size=(10, 10), wavelength=5e-4)


def test_presets_give_visible_spatially_varying_blur():
    from svblur.optics.moments import psf_moments

    for name, dz in (("ir_telescope", 0.2), ("single_lens_camera", -0.084)):
        lens, s = presets.PRESETS[name](defocus=dz), presets.SENSORS[name]
        r = torch.linspace(0, s.half_diagonal, 5)
        m = psf_moments(lens, r, torch.zeros(5), plane="sensor")
        sigma_px = torch.sqrt(torch.maximum(m.mu20, m.mu02)) / s.pixel_pitch
        assert float(sigma_px[0]) > 1.5 and float(sigma_px[0]) < 6.0
        assert float(sigma_px[-1]) > 1.05 * float(sigma_px[0])


def test_pickle_and_copy():
    import copy
    import pickle

    lens = Lens(**{**BASE, "B": torch.tensor([-0.04, 0.01])})
    for other in (pickle.loads(pickle.dumps(lens)), copy.deepcopy(lens), copy.copy(lens)):
        assert other.batch_shape == (2,)
        for n in LENS_FIELDS:
            assert torch.equal(getattr(other, n), getattr(lens, n))


# --------------------------------------------------------------------------- dataclass and batch methods
def test_lens_is_a_frozen_dataclass_with_tensor_fields():
    import dataclasses

    lens = Lens(**BASE)
    assert dataclasses.is_dataclass(lens)
    names = [f.name for f in dataclasses.fields(lens) if f.init]
    assert names == list(LENS_FIELDS)
    moved = dataclasses.replace(lens, z2=4.2)
    assert float(moved.z2) == 4.2 and float(moved.B) == float(lens.B)
    with pytest.raises(ValueError, match="z2"):
        dataclasses.replace(lens, z2=-1.0)  # validated like the constructor
    with pytest.raises(dataclasses.FrozenInstanceError):
        lens.z2 = torch.tensor(1.0)


def test_lens_batch_methods_act_like_tensor_methods():
    lens = Lens(**BASE)
    two = Lens.stack([lens, lens.replace(B=0.01)])
    e = lens.expand(3)
    assert e.batch_shape == (3,) and torch.equal(e.B, lens.B.expand(3))
    r = two.reshape(2, 1)
    assert r.batch_shape == (2, 1) and float(r[1, 0].B) == 0.01
    assert two.reshape(-1, 1).batch_shape == (2, 1) and two.expand(4, 2).batch_shape == (4, 2)
    assert two.expand(3, -1).batch_shape == (3, 2)
    with pytest.raises(ValueError, match="reshape"):
        two.reshape(3)
    with pytest.raises(ValueError, match="expand"):
        two.expand(3)
    assert not two.requires_grad
    assert Lens(**{**BASE, "B": torch.tensor(0.1, dtype=torch.float64, requires_grad=True)}).requires_grad


def test_scaled_lens_gives_the_same_blur_in_pixels():
    from svblur.optics.moments import psf_moments

    lens = Lens(**{**BASE, "F": 0.02, "C": -0.1})
    k, p = 2.5, 0.01
    big = lens.scaled(k)
    assert float(big.z2) == pytest.approx(k * float(lens.z2)) and float(big.E) == float(lens.E)
    m1 = psf_moments(lens, 0.3, -0.2, plane="sensor")
    m2 = psf_moments(big, 0.3 * k, -0.2 * k, plane="sensor")
    # lengths x k, pitch x k: first moments x k, second x k², third x k³ -> equal in pixels
    for order, (a, b) in zip((1, 1, 2, 2, 2, 3, 3, 3, 3), zip(m1, m2, strict=True), strict=True):
        assert float(b) / (k * p) ** order == pytest.approx(float(a) / p**order, rel=1e-12, abs=1e-15)
    assert lens.scaled(1.0) is lens
    with pytest.raises(ValueError, match="k"):
        lens.scaled(0.0)
