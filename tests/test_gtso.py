import hashlib
import math

import pytest
import torch
from conftest import analytic_plane, needs_embree

import torchocc
from torchocc import camera
from torchocc.ggx import alpha_from_roughness, g2, ggx_d
from torchocc.gtso import (
    METHODS,
    TABLE_FILE,
    TABLE_SHA256,
    bake_cone_lobe,
    bake_env_brdf,
    cap_intersection,
    load_tables,
)


def _inputs(ao_value=None, h=6, w=8, rough=0.4, tilt=30):
    z, n, k = analytic_plane(h, w, 60.0, tilt, 0, dtype=torch.float32)
    ao = torch.full((1, 1, h, w), 0.5 if ao_value is None else ao_value)
    return ao, n.clone(), n, torch.full((1, 1, h, w), rough), z, k


@pytest.mark.parametrize("method", METHODS)
def test_unoccluded_is_one_and_fully_occluded_is_zero(method):
    for rough in (0.0, 0.2, 0.6, 1.0):
        for tilt in (0, 40, 80):
            ao, bent, n, r, z, k = _inputs(1.0, rough=rough, tilt=tilt)
            s = torchocc.gtso(ao, bent, n, r, z, k, method=method)
            assert torch.allclose(s, torch.ones_like(s), atol=2e-3), (method, rough, tilt)
            s0 = torchocc.gtso(torch.zeros_like(ao), bent, n, r, z, k, method=method)
            assert float(s0[z > 0].max()) <= 2e-3, (method, rough, tilt)  # background stays 1


@pytest.mark.parametrize("method", METHODS)
def test_extremes_finite_and_in_range(method):
    ao, bent, n, r, z, k = _inputs(h=8, w=8)
    rough = torch.linspace(0, 1, 8).view(1, 1, 1, 8).expand(1, 1, 8, 8).contiguous()
    ao = torch.linspace(0, 1, 8).view(1, 1, 8, 1).expand(1, 1, 8, 8).contiguous()
    view = camera.view_vectors(k, 8, 8)
    refl = 2 * (n * view).sum(1, keepdim=True) * n - view
    for bent_case in (refl, -refl, torch.zeros_like(n), n, torch.full_like(n, float("nan"))):  # β = 0, π, degenerate
        s = torchocc.gtso(ao, bent_case, n, rough, z, k, method=method)
        assert torch.isfinite(s).all() and float(s.min()) >= 0 and float(s.max()) <= 1
    s16 = torchocc.gtso(ao.half(), refl.half(), n.half(), rough.half(), z.half(), k.half(), method=method)
    assert s16.dtype == torch.float16 and torch.isfinite(s16).all()
    zb = z.clone()
    zb[..., 0] = 0
    assert torch.equal(torchocc.gtso(ao, refl, n, rough, zb, k, method=method)[..., 0], torch.ones(1, 1, 8))


def test_order_on_a_partly_occluded_configuration():
    ao, bent, n, r, z, k = _inputs(0.6, rough=0.5)
    vals = {m: float(torchocc.gtso(ao, bent, n, r, z, k, method=m).mean()) for m in METHODS}
    assert all(0 < v < 1 for v in vals.values())


def test_shipped_tables_checksum_and_fresh_bake():
    """A regression pin (not an accuracy test): the shipped tables are the ones the bake script makes."""
    digest = hashlib.sha256(TABLE_FILE.read_bytes()).hexdigest()
    assert digest == TABLE_SHA256, "tables changed: rebake with scripts/bake_gtso_lut.py and update TABLE_SHA256"
    lobe, env = load_tables()
    assert lobe.shape == (32, 32, 32) and env.shape == (2, 32, 32)
    fresh = bake_cone_lobe(32, 1 << 14, rows=[3, 16, 31]).float()
    assert float((fresh - lobe[[3, 16, 31]]).abs().max()) < 0.02  # fewer samples than the shipped bake
    fresh_env = bake_env_brdf(8, 1 << 12).float()
    idx = torch.linspace(0, 31, 8).round().long()
    # shipped env table at nearby grid points (8-point and 32-point grids differ slightly)
    assert float((fresh_env - env[:, idx][:, :, idx]).abs().max()) < 0.06


def _direct_integral(cos_av: float, beta: float, rough: float, n_theta: int = 1500, n_phi: int = 1500) -> float:
    """S at normal incidence by midpoint quadrature over the hemisphere (independent of the bake)."""
    alpha = alpha_from_roughness(torch.tensor(rough, dtype=torch.float64))
    theta = (torch.arange(n_theta, dtype=torch.float64) + 0.5) * (math.pi / 2) / n_theta
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * 2 * math.pi / n_phi
    th, ph = torch.meshgrid(theta, phi, indexing="ij")
    light = torch.stack([torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph), torch.cos(th)], -1)
    v = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    hv = (light + v) / (light + v).norm(dim=-1, keepdim=True)
    f_cos = ggx_d(hv[..., 2], alpha) * g2(light[..., 2], torch.ones_like(th), alpha) / 4.0  # D G2 / (4 n.v), n.v = 1
    wgt = f_cos * torch.sin(th)
    b = torch.tensor([math.sin(beta), 0.0, math.cos(beta)], dtype=torch.float64)
    inside = (light @ b) >= cos_av
    return float((wgt * inside).sum() / wgt.sum())


@pytest.mark.parametrize("i_c,i_b,i_r", [(10, 6, 16), (20, 12, 25), (5, 20, 31), (15, 3, 12)])
def test_cone_lobe_table_matches_direct_integration(i_c, i_b, i_r):
    lobe, _ = load_tables(dtype=torch.float64)
    cos_av, beta, rough = i_c / 31, math.pi * i_b / 31, i_r / 31
    assert float(lobe[i_r, i_b, i_c]) == pytest.approx(_direct_integral(cos_av, beta, rough), abs=1e-3)


def test_exact_cap_intersection_against_sampling():
    torch.manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(1_000_000, 3, dtype=torch.float64), dim=1)
    for t1, t2, sep in [(0.5, 0.7, 0.6), (1.2, 0.3, 1.0), (1.5, 1.4, 2.0), (0.3, 1.2, 0.2)]:
        a2 = torch.tensor([math.sin(sep), 0, math.cos(sep)], dtype=torch.float64)
        mc = float((((d[:, 2] > math.cos(t1)) & ((d @ a2) > math.cos(t2))).double().mean())) * 4 * math.pi
        exact = float(cap_intersection(*(torch.tensor(math.cos(x), dtype=torch.float64) for x in (t1, t2, sep))))
        assert exact == pytest.approx(mc, abs=0.01)


def test_env_brdf_limits():
    nv = torch.linspace(0.05, 1, 10).view(1, 1, 1, 10)
    smooth = torchocc.env_brdf(nv, torch.zeros_like(nv))
    assert torch.allclose(smooth[:, 0] + smooth[:, 1], torch.ones(1, 1, 10), atol=0.02)  # a mirror reflects all (F0 = 1)
    rough = torchocc.env_brdf(nv, torch.ones_like(nv))
    assert bool((rough[:, 0] + rough[:, 1] < 0.9).all())  # multiple scattering lost by single-scattering GGX


def test_module_keeps_its_method_and_bad_method():
    """GTSO("ao") is AO used as specular occlusion: exactly the visibility; GTSO("lagarde") at normal
    incidence with AO 0.5 and roughness 0.4 is (1 + 0.5)^(2^(-16*0.16 - 1)) - 1 + 0.5 (Lagarde & de
    Rousiers 2014, with alpha = roughness^2): a module that ignored its method would return cone_lobe."""
    ao, bent, n, r, z, k = _inputs(tilt=0)
    ao = ao * torch.linspace(0.2, 1.0, 8).view(1, 1, 1, 8)
    assert torch.equal(torchocc.GTSO("ao")(ao, bent, n, r, z, k), ao)
    centre = torchocc.GTSO("lagarde")(torch.full_like(ao, 0.5), bent, n, r, z, k)[0, 0, 3, 4]
    v = camera.view_vectors(k, 6, 8)[0, :, 3, 4]
    n_dot_v = float((v * n[0, :, 3, 4]).sum())
    expected = (n_dot_v + 0.5) ** (2.0 ** (-16 * 0.4**2 - 1)) - 1 + 0.5
    assert float(centre) == pytest.approx(expected, abs=1e-5)
    with pytest.raises(ValueError, match="method"):
        torchocc.gtso(ao, bent, n, r, z, k, method="ssr")
    with pytest.raises(ValueError, match="method"):
        torchocc.GTSO("ssr")


@needs_embree
def test_white_dome_equality_with_true_visibility(scene_cache):
    from torchocc.reference import raytraced_specular_occlusion

    g, geo = scene_cache("corner", 40, 30)
    so, vw, ww = raytraced_specular_occlusion(geo, g, spp=256, return_integrals=True)
    view = camera.view_vectors(g.intrinsics, 30, 40)
    nv = (g.normal * view).sum(1, keepdim=True).clamp(0, 1)
    dfg = torchocc.env_brdf(nv, g.roughness)
    split = so * (dfg[:, 0:1] + dfg[:, 1:2])  # S x (F0 A + B), F0 = 1
    valid = g.depth > 0
    assert float((split - vw)[valid].abs().mean()) < 0.01  # equals the Monte Carlo ∫ V f cos
    assert float((split - vw)[valid].mean()) == pytest.approx(0.0, abs=0.005)


@needs_embree
def test_pipeline_gtso_stage(scene_cache):
    g, _ = scene_cache("spheres", 40, 30)
    pipe = torchocc.OcclusionPipeline(torchocc.PipelineConfig(outputs=("visibility", "specular_occlusion")))
    out = pipe(g)
    assert pipe.stages == ["gtao", "spatial", "gtso"] and set(out) == {"visibility", "specular_occlusion"}
    assert float(out["specular_occlusion"].min()) >= 0 and float(out["specular_occlusion"].max()) <= 1
    pipe(g.replace(roughness=None))
    assert pipe.stages == ["gtao", "spatial"]


GTSO_VS_TRUTH = {  # measured MAE of gtso(cone_lobe) against raytraced_specular_occlusion, R = 1, 64x48:
    # (scene, roughness): (fed by the ray-traced AO + bent normal, fed by GTAO's "high" preset)
    ("spheres", 0.3): (0.0436, 0.0672), ("box", 0.3): (0.0350, 0.0577), ("stairs", 0.3): (0.0479, 0.0978),
    ("spheres", 0.8): (0.0433, 0.0630), ("box", 0.8): (0.0575, 0.0604), ("stairs", 0.8): (0.0646, 0.0707),
}


@needs_embree
@pytest.mark.parametrize("name", ["spheres", "box", "stairs"])
def test_gtso_against_ray_traced_specular_occlusion(name, scene_cache):
    """gtso() itself against the Embree specular occlusion at a finite radius, fed (a) by the
    ray-traced AO and bent normal (the method's own error) and (b) by GTAO end to end; each within
    1.5x of its measured MAE. And the ordering the visibility cone is for: at roughness 0.3, fed
    the true visibility, the cone/lobe intersection beats using the AO as the specular occlusion."""
    from torchocc.reference import comparison_mask, raytraced_ao, raytraced_specular_occlusion

    g, geo = scene_cache(name, 64, 48)
    mask = comparison_mask(geo, g)
    ao, bent = raytraced_ao(geo, g, radius=1.0, spp=256, seed=31, return_bent_normal=True, progress=False)
    est = torchocc.GTAO.preset("high", radius=1.0, bent_normals=True)(g.depth, g.normal, g.intrinsics)
    for rough in (0.3, 0.8):
        gr = g.replace(roughness=torch.full_like(g.roughness, rough))
        truth = raytraced_specular_occlusion(geo, gr, spp=256, radius=1.0, seed=37, roughness=rough)

        def mae(v, b, method="cone_lobe", gr=gr, truth=truth):
            so = torchocc.gtso(v, b, gr.normal, gr.roughness, gr.depth, gr.intrinsics, method=method)
            return float((so - truth)[mask].abs().mean())

        fed_truth, end_to_end = mae(ao, bent), mae(est.visibility, est.bent_normal)
        measured_a, measured_b = GTSO_VS_TRUTH[(name, rough)]
        assert fed_truth <= 1.5 * measured_a and end_to_end <= 1.5 * measured_b, (rough, fed_truth, end_to_end)
        if rough == 0.3:
            assert fed_truth < mae(ao, bent, "ao")
