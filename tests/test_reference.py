import math

import numpy as np
import pytest
import torch
from conftest import needs_embree

from torchocc import GBuffer, camera

pytestmark = needs_embree


def _floor_and_wall(wall_x: float):
    from torchocc.scenes import SceneGeometry

    big = 200.0
    floor = np.array([[-big, 0, -big], [big, 0, -big], [big, 0, big], [-big, 0, big]], dtype=np.float64)
    wall = np.array([[wall_x, 0, -big], [wall_x, big, -big], [wall_x, big, big], [wall_x, 0, big]], dtype=np.float64)
    vertices = np.concatenate([floor, wall])
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]])
    n = len(faces)
    return SceneGeometry(vertices, faces, np.full((n, 3), 0.5, np.float32), np.full(n, 0.5, np.float32), np.array([0, 0, 1, 1], np.int32))


def _camera_gbuffer(eye, target, width=24, height=18, yfov=50.0):
    from torchocc.scenes import _look_at

    pose_gl = torch.from_numpy(_look_at(np.asarray(eye, float), np.asarray(target, float)))
    pose = camera.gl_from_cv(pose_gl).float()[None]
    k = camera.intrinsics_from_fov(math.radians(yfov), width, height)[None]
    dummy = torch.ones(1, 1, height, width)
    normal = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, height, width)
    return GBuffer(depth=dummy, normal=normal, intrinsics=k, world_from_view=pose)


def test_open_plane_is_exactly_one():
    from torchocc.reference import raytraced_ao

    geo = _floor_and_wall(1e6)  # wall out of reach
    g = _camera_gbuffer((0, 3, 4), (0, 0, 0))
    ao = raytraced_ao(geo, g, spp=64)
    assert torch.equal(ao, torch.ones_like(ao))
    multi = raytraced_ao(geo.with_albedo(0.8), g, spp=16, bounces=-1)
    assert torch.equal(multi, torch.ones_like(multi))


@pytest.mark.parametrize("radius", [math.inf, 1.5])
def test_floor_in_front_of_a_wall_matches_closed_form(radius):
    # A floor point at distance d from an infinite perpendicular wall: directions with
    # omega_x >= d/R hit it within R. Cosine-weighted (projected-disk) measure of that cap:
    # (acos(c) - c sqrt(1-c^2))/pi, c = min(d/R, 1); with R = inf the visibility is exactly 1/2.
    from torchocc.reference import primary_hits, raytraced_ao

    wall_x = 1.0
    geo = _floor_and_wall(wall_x)
    g = _camera_gbuffer((-1.5, 2.5, 0.5), (0.0, 0.0, 0.0))
    spp = 256
    ao = raytraced_ao(geo, g, spp=spp, radius=radius)[0, 0].double().numpy()
    hits = primary_hits(geo, g)
    on_floor = hits["hit"][0] & (np.abs(hits["position"][0][..., 1]) < 1e-4)
    d = wall_x - hits["position"][0][..., 0]
    c = np.clip(d / radius, 0.0, 1.0)
    truth = 1.0 - (np.arccos(c) - c * np.sqrt(1 - c * c)) / math.pi
    mask = on_floor & (d > 0.02)
    assert mask.sum() > 100
    err = ao[mask] - truth[mask]
    se = np.sqrt(np.clip(truth[mask] * (1 - truth[mask]), 1e-4, None) / spp)  # i.i.d. bound; Sobol is lower
    assert abs(err.mean()) < 3 * np.sqrt((se**2).mean() / mask.sum())
    assert np.abs(err / se).max() < 5


def test_multibounce_reference_brackets_and_converges(scene_cache):
    from torchocc.reference import raytraced_ao

    g, geo = scene_cache("corner", 32, 24)
    ao = raytraced_ao(geo, g, spp=128)
    one = raytraced_ao(geo, g, spp=128, bounces=1)
    full = raytraced_ao(geo, g, spp=128, bounces=-1)
    trunc = raytraced_ao(geo, g, spp=128, bounces=12)
    valid = (g.depth > 0).expand(1, 3, 24, 32)
    ao3 = ao.expand(1, 3, 24, 32)
    assert bool((one[valid] >= ao3[valid] - 1e-6).all()) and float(one[valid].mean()) > float(ao3[valid].mean()) + 0.02
    assert float(full[valid].mean()) > float(one[valid].mean())
    # Russian roulette is unbiased: the unbounded estimate agrees with a deep truncation
    assert abs(float(full[valid].mean()) - float(trunc[valid].mean())) < 0.01
    assert float(full.max()) <= 1.0 + 1e-6


def test_raytraced_bent_normals_are_unit_and_view_space(scene_cache):
    from torchocc.reference import raytraced_ao

    g, geo = scene_cache("plane", 24, 18)
    vis, bent = raytraced_ao(geo, g, spp=256, return_bent_normal=True)
    assert torch.allclose(bent.norm(dim=1), torch.ones(1, 18, 24), atol=1e-5)
    cos = (bent * g.normal).sum(1)
    assert float(cos.min()) > math.cos(math.radians(10))  # open plane: bent normal = normal (MC noise)


def test_primary_hits_agree_with_rasterised_depth(scene_cache):
    from torchocc.reference import primary_hits

    for name in ("stairs", "box"):
        g, geo = scene_cache(name, 48, 36)
        hits = primary_hits(geo, g)
        valid = (g.depth[0, 0] > 0).numpy()
        assert (hits["hit"][0] == valid).mean() > 0.99
        both = valid & hits["hit"][0]
        rel = np.abs(hits["depth"][0] - g.depth[0, 0].numpy()) / g.depth[0, 0].numpy().clip(1e-9)
        assert np.median(rel[both]) < 1e-5 and (rel[both] < 1e-3).mean() > 0.98


def test_needs_pose():
    from torchocc.reference import raytraced_ao

    g = _camera_gbuffer((0, 3, 4), (0, 0, 0)).replace(world_from_view=None)
    with pytest.raises(ValueError, match="world_from_view"):
        raytraced_ao(_floor_and_wall(1.0), g)


# ------------------------------------------------------------------------- multi-bounce fit
# ------------------------------------------------------------------------- Mitsuba cross-check
def _interior(g):
    d = g.depth
    hi = torch.nn.functional.max_pool2d(d, 3, 1, 1)
    lo = -torch.nn.functional.max_pool2d(-d, 3, 1, 1)
    return (d > 0) & (lo > 0) & (hi / lo.clamp_min(1e-9) < 1.05)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["corner", "spheres"])
@pytest.mark.parametrize("max_depth,bounces", [(2, 0), (-1, -1)])
def test_embree_agrees_with_mitsuba(name, max_depth, bounces, scene_cache):
    pytest.importorskip("mitsuba")
    from torchocc.reference import raytraced_ao
    from torchocc.reference.mitsuba_check import mitsuba_available, mitsuba_render

    if not mitsuba_available():
        pytest.skip("mitsuba has no usable variant here")
    g, geo = scene_cache(name, 64, 48)
    theirs = mitsuba_render(geo, g, spp=256, max_depth=max_depth, seed=3)
    ours = g.albedo * raytraced_ao(geo, g, spp=256, bounces=bounces, seed=3)
    mask = _interior(g).expand_as(ours)
    diff = (theirs - ours)[mask].double()
    sigma_mean = float(diff.std()) / math.sqrt(diff.numel())
    assert abs(float(diff.mean())) < 3 * sigma_mean + 1e-3
    # 8x8 block means within Monte Carlo noise too
    d = torch.where(mask, theirs - ours, torch.zeros_like(ours)).double()
    cnt = torch.nn.functional.avg_pool2d(mask.double(), 8) * 64
    block = torch.nn.functional.avg_pool2d(d, 8) * 64 / cnt.clamp_min(1)
    ok = cnt > 32
    z = block[ok] / (float(diff.std()) / cnt[ok].sqrt())
    assert float(z.abs().max()) < 4.5
