"""A prescription's per-channel diffraction field (field/field.py, the channel loop): each channel's node
kernels are the real-pupil kernel of that channel's spectrum at the node (docs/diffraction.md §7).

The guard a batched channel path must keep: kernels identical to the per-channel call to 1e-12
(float64), whatever the channels' sampling plans (they differ: each channel plans its own pupil
samples from its shortest wavelength).
"""
from __future__ import annotations

import warnings

import pytest
import torch

from svblur import presets
from svblur.field import PSFField
from svblur.psf.real_pupil import prescription_diffraction_kernel
from svblur.psf.spectrum import rgb_response


@pytest.fixture(scope="module")
def rgb_field() -> PSFField:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # coarse sampling on purpose: the test is the identity, not the optics
        return PSFField(presets.cooke_triplet(), (32, 32), 0.004, grid=(1, 2), kernel_size=9, model="diffraction",
                        channels="rgb", distortion="kernel", symmetry="none", dtype=torch.float64, pupil_samples=32)


def test_channel_kernels_are_the_per_channel_real_pupil_kernels(rgb_field: PSFField) -> None:
    f = rgb_field
    resp = rgb_response()
    assert f.channels == resp.names and f.kernels.shape == (3, 1, 2, 9, 9)
    x, y = f.node_x.reshape(-1), f.node_y.reshape(-1)  # mm; distortion="kernel": the kernel centre is the node
    for c in range(3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            want = prescription_diffraction_kernel(
                f.prescription, x, y, f.pixel_pitch, 9, (x, y), plane="sensor", spectrum=(resp.wavelengths[c],
                resp.weights[c]), pupil_samples=32, dtype=torch.float64)
        got = f.kernels[c].reshape(-1, 9, 9)
        # (plain maxima: torch.testing.assert_close's first call costs ~1 s of imports)
        assert float((got - want).abs().max()) <= 1e-12
        assert float((got.sum((-2, -1)) - 1.0).abs().max()) <= 1e-12
    # the channels are different optics (lateral and axial colour), not one kernel three times
    assert float((f.kernels[0] - f.kernels[2]).abs().max()) > 1e-3
