"""Error metrics: the plain ones against hand-computed values, SSIM against its closed form on
constant images, FLIP's ranking of structured error over noise (the reason it is reported)."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchocc.metrics import error_metrics, flip, ssim

HAS_FLIP = True
try:
    import flip_evaluator  # noqa: F401
except ImportError:
    HAS_FLIP = False
needs_flip = pytest.mark.skipif(not HAS_FLIP, reason="needs the 'perceptual' extra (flip-evaluator)")


def test_error_metrics_by_hand():
    est = torch.tensor([0.5, 0.7, 1.0, 0.2]).view(1, 1, 2, 2)
    ref = torch.tensor([0.6, 0.7, 0.8, 0.9]).view(1, 1, 2, 2)
    mask = torch.tensor([True, True, True, False]).view(1, 1, 2, 2)
    m = error_metrics(est, ref, mask)
    assert m["pixels"] == 3
    assert m["mae"] == pytest.approx(0.1) and m["bias"] == pytest.approx(0.1 / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(0.05 / 3)) and m["psnr"] == pytest.approx(10 * math.log10(3 / 0.05))


def test_ssim_of_constant_images_is_the_luminance_term():
    """For constant images only SSIM's luminance term is left: (2ab + C1) / (a^2 + b^2 + C1), C1 = 0.01^2."""
    a = torch.full((1, 1, 32, 40), 0.7, dtype=torch.float64)
    b = torch.full_like(a, 0.72)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-8)
    assert ssim(a, b) == pytest.approx((2 * 0.7 * 0.72 + 1e-4) / (0.49 + 0.72**2 + 1e-4), abs=1e-8)


def _wedges_and_noise(h=96, w=128):
    """A grey 0.7 image; the same with +-0.02 wedges around its centre (MAE 0.020) and with Gaussian
    noise of MAE 0.030."""
    ref = torch.full((1, 1, h, w), 0.7, dtype=torch.float64)
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    wedges = ref + 0.02 * torch.sign(torch.sin(4 * torch.atan2(y - h / 2, x - w / 2)))
    noise = ref + torch.from_numpy(np.random.default_rng(0).normal(0, 0.03 * math.sqrt(math.pi / 2), (1, 1, h, w)))
    return ref, wedges, noise


@needs_flip
def test_flip_ranks_structured_error_above_noise():
    """Wedges of MAE 0.020 against noise of MAE 0.030: MAE prefers the wedges, FLIP (measured 0.102
    against 0.065) does not; identical images are 0. The ratio 1.4 is the measured 1.56 with margin."""
    ref, wedges, noise = _wedges_and_noise()
    assert error_metrics(wedges, ref)["mae"] < error_metrics(noise, ref)["mae"]
    assert flip(ref, ref) == 0.0
    assert flip(wedges, ref) > 1.4 * flip(noise, ref)
    # the mask selects pixels of the error map: wedges on the left half only, the right quarter masked in
    left = torch.where(torch.arange(ref.shape[-1]) < ref.shape[-1] // 2, wedges, ref)
    right = torch.zeros_like(ref, dtype=torch.bool)
    right[..., 3 * ref.shape[-1] // 4:] = True
    assert flip(left, ref, right) < 0.01 * flip(left, ref, ~right)


def test_flip_without_the_extra_names_it():
    code = ("import sys; sys.modules['flip_evaluator'] = None\nimport torch\nfrom torchocc.metrics import flip\n"
            "try:\n    flip(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4))\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "'perceptual' extra" in out.stdout, out.stdout + out.stderr


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match=r"ssim: expected two \(B,1,H,W\) images"):
        ssim(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4))
