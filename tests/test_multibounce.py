"""The multi-bounce fit (paper §5): its constants, limits and dtypes. No extra needed."""

import pytest
import torch

import torchocc
from torchocc.multibounce import PAPER_COEFFICIENTS


def test_multibounce_paper_constants_and_limits():
    assert PAPER_COEFFICIENTS == ((2.0404, -0.3324), (-4.7951, 0.6417), (2.7552, 0.6903))
    rho = torch.linspace(0, 1, 11).view(1, 1, 1, 11).expand(1, 3, 1, 11)
    one = torchocc.multibounce(torch.ones(1, 1, 1, 11), rho)
    assert torch.allclose(one, torch.ones_like(one), atol=1e-3)  # a + b + c = 0.9996 + 0.0005 rho
    zero = torchocc.multibounce(torch.zeros(1, 1, 1, 11), rho)
    assert torch.equal(zero, torch.zeros_like(zero))
    x = torch.full((1, 1, 1, 11), 0.5)
    out = torchocc.multibounce(x, rho)
    assert bool((out >= 0.5).all()) and bool((out[..., 1:] >= out[..., :-1]).all())  # brighter with albedo
    rho06 = torch.full((1, 3, 1, 1), 0.6)
    a, b, c = 2.0404 * 0.6 - 0.3324, -4.7951 * 0.6 + 0.6417, 2.7552 * 0.6 + 0.6903
    expected = max(0.3, ((a * 0.3 + b) * 0.3 + c) * 0.3)
    assert float(torchocc.multibounce(torch.full((1, 1, 1, 1), 0.3), rho06)[0, 0]) == pytest.approx(expected, rel=1e-6)


def test_multibounce_module_and_dtypes():
    torch.manual_seed(0)
    x = torch.rand(2, 1, 4, 5)
    albedo = torch.rand(2, 3, 4, 5)
    module = torchocc.MultiBounce()
    out = module(x, albedo)
    assert out.shape == (2, 3, 4, 5)
    # never darker than single-bounce, brighter for each channel's albedo, 1 stays 1
    assert bool((out >= x - 1e-6).all())
    assert bool((module(x, albedo.clamp_max(0.5)) <= module(x, albedo.clamp_min(0.5)) + 1e-6).all())
    assert torch.allclose(module(torch.ones_like(x), albedo), torch.ones_like(albedo), atol=1e-3)
    half = torchocc.multibounce(x.half(), albedo.half())
    # half inputs are computed in float32 and rounded once: bit-equal to doing that by hand
    assert half.dtype == torch.float16
    assert torch.equal(half, torchocc.multibounce(x.half().float(), albedo.half().float()).half())
    with pytest.raises(ValueError, match="albedo"):
        torchocc.multibounce(x, albedo[:, :2])
