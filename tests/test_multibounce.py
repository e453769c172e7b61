"""The multi-bounce fit (paper §5): its limits, dtypes, and its accuracy against path-traced
interreflections (that one needs the 'reference' extra)."""

import pytest
import torch
from conftest import needs_embree

import torchocc


def test_multibounce_limits():
    """Fully open stays open, fully occluded stays dark, and more albedo never darkens."""
    rho = torch.linspace(0, 1, 11).view(1, 1, 1, 11).expand(1, 3, 1, 11)
    one = torchocc.multibounce(torch.ones(1, 1, 1, 11), rho)
    assert torch.allclose(one, torch.ones_like(one), atol=1e-3)  # a + b + c = 0.9996 + 0.0005 rho
    zero = torchocc.multibounce(torch.zeros(1, 1, 1, 11), rho)
    assert torch.equal(zero, torch.zeros_like(zero))
    x = torch.full((1, 1, 1, 11), 0.5)
    out = torchocc.multibounce(x, rho)
    assert bool((out >= 0.5).all()) and bool((out[..., 1:] >= out[..., :-1]).all())  # brighter with albedo


# measured MAE of multibounce(the ray-traced AO) against the path-traced multi-bounce visibility
# (48x36, radius infinite, 256 rays/px), and of the AO itself: {(scene, albedo): (fit, ao)}
MULTIBOUNCE_VS_PATH_TRACED = {("corner", 0.5): (0.0166, 0.1736), ("corner", 0.8): (0.0424, 0.3406),
                              ("box", 0.5): (0.0130, 0.0616), ("box", 0.8): (0.0167, 0.1249),
                              ("stairs", 0.5): (0.0090, 0.0574), ("stairs", 0.8): (0.0137, 0.1060)}


@needs_embree
@pytest.mark.parametrize("name", ["corner", "box", "stairs"])
def test_the_paper_fit_against_path_traced_interreflections(name, scene_cache):
    """The paper's fit (§5) applied to the ray-traced single-bounce AO, against Embree's path-traced
    visibility with unbounded bounces on the same uniform albedo: within 1.5x of its measured MAE,
    and at most a quarter of the AO's own error there (measured 4-10x smaller)."""
    from torchocc.reference import comparison_mask, raytraced_ao

    g, geo = scene_cache(name, 48, 36)
    mask = comparison_mask(geo, g)
    for rho in (0.5, 0.8):
        scene = geo.with_albedo(rho)
        ao = raytraced_ao(scene, g, spp=256, seed=1)
        multi = raytraced_ao(scene, g, spp=256, bounces=-1, seed=2)[:, :1]
        fit = torchocc.multibounce(ao, torch.full((1, 3) + tuple(ao.shape[-2:]), rho))[:, :1]
        fit_error, ao_error = (float((x - multi)[mask].abs().mean()) for x in (fit, ao))
        measured, _ = MULTIBOUNCE_VS_PATH_TRACED[(name, rho)]
        assert fit_error <= 1.5 * measured and fit_error <= ao_error / 4, (rho, fit_error, ao_error)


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
