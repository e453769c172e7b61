import hashlib
import math

import numpy as np
import pytest
import torch
from conftest import analytic_plane, needs_embree

import torchocc
from torchocc import camera, scenes
from torchocc.ggx import alpha_from_roughness, g2, ggx_d
from torchocc.gtso import (
    METHODS,
    TABLE_FILE,
    TABLE_SHA256,
    cap_intersection,
    load_tables,
)
from torchocc.gtso_bake import bake_cone_lobe, bake_cone_lobe_view, bake_env_brdf

# every method that reads the AO and bent normal (method="bitmask" reads the slices: tested below)
CONE_METHODS = [m for m in METHODS if m != "bitmask"]


def _inputs(ao_value=None, h=6, w=8, rough=0.4, tilt=30):
    z, n, k = analytic_plane(h, w, 60.0, tilt, 0, dtype=torch.float32)
    ao = torch.full((1, 1, h, w), 0.5 if ao_value is None else ao_value)
    return ao, n.clone(), n, torch.full((1, 1, h, w), rough), z, k


@pytest.mark.parametrize("method", CONE_METHODS)
def test_unoccluded_is_one_and_fully_occluded_is_zero(method):
    for rough in (0.0, 0.2, 0.6, 1.0):
        for tilt in (0, 40, 80):
            ao, bent, n, r, z, k = _inputs(1.0, rough=rough, tilt=tilt)
            s = torchocc.gtso(ao, bent, n, r, z, k, method=method)
            assert torch.allclose(s, torch.ones_like(s), atol=2e-3), (method, rough, tilt)
            s0 = torchocc.gtso(torch.zeros_like(ao), bent, n, r, z, k, method=method)
            assert float(s0[z > 0].max()) <= 2e-3, (method, rough, tilt)  # background stays 1


@pytest.mark.parametrize("method", CONE_METHODS)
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


@pytest.mark.parametrize("rough,ao_value,tilt", [(0.5, 0.6, 30), (0.3, 0.6, 30), (0.8, 0.6, 30), (0.5, 0.3, 60)])
def test_cone_methods_against_the_exact_cone_integral(rough, ao_value, tilt):
    """Partly occluded: a visibility cone around the normal of cos(aperture) = sqrt(1 - AO) over a
    tilted plane (every pixel its own view angle). The exact specular occlusion of that cone,
    sum of f cos / p over the reflected GGX samples inside it over the sum over all, from the
    independent torchocc.reference.ggx (50000 samples a pixel), against each method: the 4-D
    cone/lobe table (a bake of this integral) within 0.009 (measured 0.0012-0.0065, 1.4x), and
    closer to it than the normal-incidence table, the exact cone/cone intersection and AO-as-SO
    (measured 0.020-0.070, 0.060-0.106, 0.021-0.287)."""
    from torchocc.reference import ggx as ref

    ao, bent, n, r, z, k = _inputs(ao_value, rough=rough, tilt=tilt)
    h, w = z.shape[-2:]
    n_dot_v = (n * camera.view_vectors(k, h, w)).sum(1).clamp(0, 1)[0]
    rng = np.random.default_rng(0)
    u1, u2 = rng.random(50000), rng.random(50000)
    cos_cone = math.sqrt(1.0 - ao_value)
    exact = torch.zeros(1, 1, h, w)
    for i in range(h):
        for j in range(w):
            c = float(n_dot_v[i, j])
            v = np.array([math.sqrt(max(1.0 - c * c, 0.0)), 0.0, c])
            light, weight = ref.sample_reflection(np.broadcast_to(v, (len(u1), 3)), ref.alpha(rough), u1, u2)
            exact[0, 0, i, j] = float((weight * (light[:, 2] >= cos_cone)).sum() / weight.sum())
    err = {m: float((torchocc.gtso(ao, bent, n, r, z, k, method=m) - exact).abs().mean()) for m in CONE_METHODS}
    assert err["cone_lobe"] <= 0.009, err
    for other in ("cone_lobe_3d", "cone_cone_exact", "ao"):
        assert err["cone_lobe"] < err[other], (other, err)


def test_shipped_tables_checksum_and_fresh_bake():
    """A regression pin (not an accuracy test): the shipped tables are the ones the bake script makes."""
    digest = hashlib.sha256(TABLE_FILE.read_bytes()).hexdigest()
    assert digest == TABLE_SHA256, "tables changed: rebake with scripts/bake_gtso_lut.py and update TABLE_SHA256"
    tables = load_tables()
    lobe, env = tables.cone_lobe_3d, tables.env_brdf
    assert tables.cone_lobe.shape == (16, 16, 32, 32) and lobe.shape == (32, 32, 32) and env.shape == (2, 32, 32)
    fresh = bake_cone_lobe(32, 1 << 14, rows=[3, 16, 31]).float()
    assert float((fresh - lobe[[3, 16, 31]]).abs().max()) < 0.02  # fewer samples than the shipped bake
    fresh_view = bake_cone_lobe_view(samples=1 << 13, cells=[(4, 12), (15, 3)]).float()
    assert float((fresh_view - tables.cone_lobe[[4, 15], [12, 3]]).abs().max()) < 0.03
    fresh_env = bake_env_brdf(8, 1 << 12).float()
    idx = torch.linspace(0, 31, 8).round().long()
    # shipped env table at nearby grid points (8-point and 32-point grids differ slightly)
    assert float((fresh_env - env[:, idx][:, :, idx]).abs().max()) < 0.06


def _direct_integral(cos_av: float, beta: float, rough: float, theta_v: float = 0.0, n_theta: int = 1500,
                     n_phi: int = 1500) -> float:
    """S by midpoint quadrature over the hemisphere (independent of the bakes): the GGX lobe for the
    view at ``theta_v`` from the normal, masked by the cone of ``cos_av`` whose axis lies in the
    plane of incidence at ``beta`` from the mirror direction, toward the normal."""
    alpha = alpha_from_roughness(torch.tensor(rough, dtype=torch.float64))
    theta = (torch.arange(n_theta, dtype=torch.float64) + 0.5) * (math.pi / 2) / n_theta
    phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) * 2 * math.pi / n_phi
    th, ph = torch.meshgrid(theta, phi, indexing="ij")
    light = torch.stack([torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph), torch.cos(th)], -1)
    sv, cv = math.sin(theta_v), max(math.cos(theta_v), 1e-4)
    v = torch.tensor([sv, 0.0, cv], dtype=torch.float64)
    hv = (light + v) / (light + v).norm(dim=-1, keepdim=True)
    # f cos = D G2 / (4 n.v)
    f_cos = ggx_d(hv[..., 2], alpha) * g2(light[..., 2], torch.full_like(th, cv), alpha) / (4.0 * cv)
    wgt = f_cos * torch.sin(th)
    mirror, toward_n = torch.tensor([-sv, 0.0, cv], dtype=torch.float64), torch.tensor([cv, 0.0, sv], dtype=torch.float64)
    b = math.cos(beta) * mirror + math.sin(beta) * toward_n
    inside = (light @ b) >= cos_av
    return float((wgt * inside).sum() / wgt.sum())


@pytest.mark.parametrize("i_c,i_b,i_r", [(10, 6, 16), (20, 12, 25), (5, 20, 31), (15, 3, 12)])
def test_cone_lobe_table_matches_direct_integration(i_c, i_b, i_r):
    lobe = load_tables(dtype=torch.float64).cone_lobe_3d
    cos_av, beta, rough = i_c / 31, math.pi * i_b / 31, i_r / 31
    assert float(lobe[i_r, i_b, i_c]) == pytest.approx(_direct_integral(cos_av, beta, rough), abs=1e-3)


@pytest.mark.parametrize("i_r,i_v,i_b,i_c", [(8, 10, 6, 16), (12, 14, 12, 25), (15, 5, 20, 8), (5, 15, 3, 12), (10, 0, 9, 20)])
def test_view_table_matches_direct_integration(i_r, i_v, i_b, i_c):
    """The 4-D table at oblique views (up to 90 degrees) against the quadrature (float16 storage,
    2^17 Sobol samples per cell): measured differences <= 2.1e-4, tolerance 1.5x."""
    lobe = load_tables(dtype=torch.float64).cone_lobe
    rough, theta_v, beta, cos_av = i_r / 15, (math.pi / 2) * i_v / 15, math.pi * i_b / 31, i_c / 31
    assert float(lobe[i_r, i_v, i_b, i_c]) == pytest.approx(_direct_integral(cos_av, beta, rough, theta_v), abs=3.2e-4)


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
def test_pipeline_gtso_stage_against_ray_traced_specular_occlusion(scene_cache):
    """The default pipeline's specular occlusion (GTAO "high" and the cone/lobe table, per face
    roughness) against the Embree specular occlusion of the same frame, radius infinite as the
    config's: MAE within 1.5x of the measured 0.042, and below both no occlusion (0.114) and the AO
    used as the specular occlusion (0.062). A G-buffer without roughness gets no GTSO stage."""
    from torchocc.reference import comparison_mask, raytraced_specular_occlusion

    g, geo = scene_cache("spheres", 40, 30)
    pipe = torchocc.OcclusionPipeline(torchocc.PipelineConfig(outputs=("visibility", "specular_occlusion")))
    out = pipe(g)
    assert pipe.stages == ["gtao", "spatial", "gtso"] and set(out) == {"visibility", "specular_occlusion"}
    truth = raytraced_specular_occlusion(geo, g, spp=256, seed=5)
    mask = comparison_mask(geo, g)

    def mae(x):
        return float((x - truth)[mask].abs().mean())

    error = mae(out["specular_occlusion"])
    assert error <= 1.5 * 0.042, error
    assert error < mae(torch.ones_like(truth)) and error < mae(out["visibility"])
    pipe(g.replace(roughness=None))
    assert pipe.stages == ["gtao", "spatial"]


GTSO_VS_TRUTH = {  # measured MAE of gtso(cone_lobe) against raytraced_specular_occlusion, R = 1, 64x48:
    # (scene, roughness): (fed by the ray-traced AO + bent normal, fed by GTAO's "high" preset)
    # (remeasured when "high" took plane reads: docs/gtao.md, "Plane reads")
    ("spheres", 0.3): (0.0410, 0.0408), ("box", 0.3): (0.0364, 0.0478), ("stairs", 0.3): (0.0470, 0.0490),
    ("spheres", 0.8): (0.0101, 0.0140), ("box", 0.8): (0.0155, 0.0234), ("stairs", 0.8): (0.0112, 0.0208),
}


@needs_embree
@pytest.mark.parametrize("name", ["spheres", "box", "stairs"])
def test_gtso_against_ray_traced_specular_occlusion(name, scene_cache):
    """gtso() itself against the Embree specular occlusion at a finite radius, fed (a) by the
    ray-traced AO and bent normal (the method's own error) and (b) by GTAO end to end; each within
    1.5x of its measured MAE. And the orderings, fed the true visibility: at roughness 0.3 the
    cone/lobe intersection beats using the AO as the specular occlusion; at 0.8 the view-angle
    table beats both the normal-incidence table and the AO (measured 0.010-0.016 against
    0.043-0.065 and 0.015-0.030)."""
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
        else:  # a rough lobe leans off the mirror direction at oblique views: the view-angle table's regime
            assert fed_truth < mae(ao, bent, "cone_lobe_3d") and fed_truth < mae(ao, bent, "ao")


# ------------------------------------------------------------------------------ method="bitmask"
def _normal_incidence_pixel(rough: float):
    """One pixel seeing a surface head on (V = N = R), for slice records built by hand."""
    k = camera.intrinsics_from_fov(1.0, 1, 1)
    depth = torch.full((1, 1, 1, 1), 2.0)
    n = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
    return n, torch.full((1, 1, 1, 1), rough), depth, k


def _slices(horizon, sectors=None, count=0, weighting="cosine", halves=8):
    from torchocc.gtao import SliceVisibility

    t0 = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    h = horizon if isinstance(horizon, torch.Tensor) else torch.full((1, halves, 1, 1), float(horizon))
    s = None if sectors is None else torch.full((1, halves, 1, 1), sectors, dtype=torch.int64)
    return SliceVisibility(t0, h, s, count, weighting)


@pytest.mark.parametrize("backend", ["kernel", "torch"])
@pytest.mark.parametrize("rough", [0.3, 0.6])
def test_bitmask_method_integrates_the_lobe_over_the_slices(rough, backend):
    """At normal incidence a horizon at cos θ0 in every half slice leaves the cone of θ0 around
    N = R visible, whose lobe fraction the quadrature gives (cosine weighting: the horizon's
    measure is sin² θ0; uniform: 1 − cos θ0); occupied sectors k1..k2 (of N, equal in sin² θ) hide
    the ring between asin(sqrt(k1/N)) and asin(sqrt((k2+1)/N)); a fully occluded half slice of
    four hides a quarter of an azimuthally symmetric lobe (its wedge of azimuths). 4096 lobe
    samples; measured differences <= 5.7e-4 on both backends, tolerance 1.5x."""
    if backend == "kernel":
        pytest.importorskip("drjit")
    n, r, depth, k = _normal_incidence_pixel(rough)

    def so(slices):
        return float(torchocc.gtso(None, None, n, r, depth, k, method="bitmask", slices=slices, lobe_samples=4096,
                                   backend=backend))

    for c0 in (0.3, 0.7, 0.9):
        expected = _direct_integral(c0, 0.0, rough)
        assert so(_slices(1 - c0 * c0)) == pytest.approx(expected, abs=8.5e-4), c0
        assert so(_slices(1 - c0, weighting="uniform")) == pytest.approx(expected, abs=8.5e-4), c0
    ring = 1 - (_direct_integral(math.cos(math.asin(math.sqrt(5 / 8))), 0.0, rough)
                - _direct_integral(math.cos(math.asin(math.sqrt(2 / 8))), 0.0, rough))
    assert so(_slices(1.0, sectors=0b11100, count=8)) == pytest.approx(ring, abs=8.5e-4)
    quarter = torch.ones(1, 4, 1, 1)
    quarter[:, 1] = 0.0
    assert so(_slices(quarter)) == pytest.approx(0.75, abs=8.5e-4)
    assert so(_slices(0.0)) == 0.0 and so(_slices(1.0)) == 1.0


# (the default's 4 slices: 8 half slices, which the kernel reads once per pixel; 6 slices: 12,
# which it gathers per sample, _kernel_gtso._HALVES_HELD)
GTSO_KERNEL_CASES = [dict(), dict(occlusion="horizon"), dict(incidence_slice=False), dict(spatial_filter=False, noise="r2"),
                     dict(slices=6, steps=4)]


@pytest.mark.parametrize("name", scenes.names())
def test_bitmask_method_runs_the_same_on_the_kernel_and_the_torch_path(name, scene_cache):
    """The kernel's lobe over the slices (torchocc/_kernel_gtso.py) is the tensor ops' sample for
    sample: in float64 to rounding (measured at 64x48 over every built-in scene and these
    configurations, worst 8.9e-16; a sample that changed sides of a horizon would move its pixel
    by about 1e-3 or more, so 1e-12 still catches any), in float32 up to the samples that float32
    rounding moves across a horizon (measured: none above 1e-3, worst 1.8e-4 on the open plane's
    filtered edge; the bar allows 0.2% of the pixels)."""
    pytest.importorskip("drjit")
    g, _ = scene_cache(name, 64, 48)
    rough = torch.linspace(0.05, 1.0, 64).view(1, 1, 1, 64).expand_as(g.depth).contiguous()
    for dtype in (torch.float64, torch.float32):
        inputs = (g.depth.to(dtype), g.normal.to(dtype), g.intrinsics.to(dtype))
        for case in GTSO_KERNEL_CASES:
            est = torchocc.gtao(*inputs, return_slices=True, **case)
            so = {be: torchocc.gtso(None, None, inputs[1], rough.to(dtype), inputs[0], inputs[2], method="bitmask",
                                    slices=est.slices, backend=be) for be in ("kernel", "torch")}
            diff = (so["kernel"] - so["torch"]).abs()
            if dtype == torch.float64:
                assert float(diff.max()) < 1e-12, case
            else:
                assert float((diff > 1e-3).double().mean()) <= 0.002, case


@pytest.mark.parametrize("occlusion", ["horizon", "bitmask"])
def test_bitmask_method_on_an_open_plane_is_one(occlusion):
    """Nothing rises above an open plane: every lobe sample is visible, S = 1 at any roughness and
    view, with fixed or rotated and filtered slices."""
    for tilt in (0, 40, 75):
        z, n, k = analytic_plane(12, 16, 60.0, tilt, 20, dtype=torch.float32)
        for preset in ("high", "reference"):
            est = torchocc.GTAO.preset(preset, occlusion=occlusion, return_slices=True)(z, n, k)
            for rough in (0.05, 0.4, 1.0):
                s = torchocc.gtso(None, None, n, torch.full_like(z, rough), z, k, method="bitmask", slices=est.slices)
                assert torch.equal(s, torch.ones_like(s)), (tilt, preset, rough, float(s.min()))


def test_bitmask_method_refuses_bad_slices():
    ao, bent, n, r, z, k = _inputs()
    with pytest.raises(ValueError, match="slices: expected the SliceVisibility"):
        torchocc.gtso(ao, bent, n, r, z, k, method="bitmask")
    est = torchocc.gtao(z[..., :4], n[..., :4], k, return_slices=True)
    with pytest.raises(ValueError, match="same resolution"):
        torchocc.gtso(ao, bent, n, r, z, k, method="bitmask", slices=est.slices)
    with pytest.raises(ValueError, match=r"gtso: backend = 'cuda': expected one of 'auto', 'kernel', 'torch'"):
        torchocc.gtso(ao, bent, n, r, z, k, method="bitmask", slices=est.slices, backend="cuda")
    with pytest.raises(ValueError, match="lobe_samples"):
        torchocc.gtso(ao, bent, n, r, z, k, method="bitmask", slices=torchocc.gtao(z, n, k, return_slices=True).slices,
                      lobe_samples=0)


THIN_VS_TRUTH = {  # measured MAE against raytraced_specular_occlusion, R = 1, 64x48, GTAO "high" with the bitmask:
    # (scene, roughness): (gtso(method="bitmask") on its slices, gtso(cone_lobe) on its AO and bent normal)
    # (remeasured when "high" took plane reads: docs/gtao.md, "Plane reads")
    ("table", 0.3): (0.0304, 0.1082), ("slats", 0.3): (0.0543, 0.1005),
}


@needs_embree
@pytest.mark.parametrize("name", ["table", "slats"])
def test_bitmask_method_beats_the_cone_where_visibility_is_no_cone(name, scene_cache):
    """Under a table top and between slats the visible set is no cone around the bent normal:
    integrating the lobe over the slices themselves beats the cone/lobe table on the same GTAO
    call, and the incidence slice (through the mirror direction) beats leaving it out; within
    1.5x of their measured MAE."""
    from torchocc.reference import comparison_mask, raytraced_specular_occlusion

    g, geo = scene_cache(name, 64, 48)
    mask = comparison_mask(geo, g)
    rough = 0.3
    gr = g.replace(roughness=torch.full_like(g.roughness, rough))
    truth = raytraced_specular_occlusion(geo, gr, spp=256, radius=1.0, seed=37, roughness=rough)
    est = torchocc.GTAO.preset("high", radius=1.0, occlusion="bitmask", bent_normals=True, return_slices=True)(g.depth, g.normal,
                                                                                                            g.intrinsics)
    slices = torchocc.gtso(None, None, gr.normal, gr.roughness, gr.depth, gr.intrinsics, method="bitmask", slices=est.slices)
    cone = torchocc.gtso(est.visibility, est.bent_normal, gr.normal, gr.roughness, gr.depth, gr.intrinsics)
    without = torchocc.GTAO.preset("high", radius=1.0, occlusion="bitmask", return_slices=True, incidence_slice=False)(
        g.depth, g.normal, g.intrinsics)
    no_plane = torchocc.gtso(None, None, gr.normal, gr.roughness, gr.depth, gr.intrinsics, method="bitmask",
                             slices=without.slices)
    mae_slices, mae_cone, mae_no_plane = (float((so - truth)[mask].abs().mean()) for so in (slices, cone, no_plane))
    measured_slices, measured_cone = THIN_VS_TRUTH[(name, rough)]
    assert mae_slices <= 1.5 * measured_slices and mae_cone <= 1.5 * measured_cone, (mae_slices, mae_cone)
    assert mae_slices < mae_cone
    assert mae_slices < mae_no_plane  # the slice through the mirror direction (measured 0.060 and 0.078 without)


@needs_embree
def test_pipeline_bitmask_gtso(scene_cache):
    """The pipeline runs gtso(method="bitmask") on its GTAO call's slices and filters the result as
    a channel of its spatial stage (the G-buffer's second depth layer included): the same as the
    functional path, where gtso averages over the
    window the estimator used (a dropped or doubled filter, or a wrong channel, would differ). At
    half resolution (the roughness averaged per block, the result upsampled) the error against
    the ray-traced specular occlusion stays within 1.5x of its measured MAE."""
    from torchocc.gtao import PRESETS
    from torchocc.reference import comparison_mask, raytraced_specular_occlusion

    g, geo = scene_cache("table", 64, 48)
    g = g.replace(roughness=torch.full_like(g.roughness, 0.3))
    cfg = torchocc.PipelineConfig(gtao=dict(PRESETS["high"], occlusion="bitmask", radius=1.0), gtso_method="bitmask",
                                  outputs=("visibility", "specular_occlusion"))
    for frame in (0, 1):
        out = torchocc.OcclusionPipeline(cfg)(g, frame=frame)
        est = torchocc.gtao(g.depth, g.normal, g.intrinsics, frame=frame, return_slices=True, back_depth=g.back_depth, **cfg.gtao)
        so = torchocc.gtso(None, None, g.normal, g.roughness, g.depth, g.intrinsics, method="bitmask", slices=est.slices)
        assert float((out["specular_occlusion"] - so).abs().max()) < 1e-5, frame
    pipe = torchocc.OcclusionPipeline(cfg.replace(resolution=2))
    half = pipe(g)["specular_occlusion"]
    assert pipe.stages == ["downsample", "gtao", "spatial", "upsample", "gtso"]
    truth = raytraced_specular_occlusion(geo, g, spp=256, radius=1.0, seed=37, roughness=0.3)
    mask = comparison_mask(geo, g)
    assert float((half - truth)[mask].abs().mean()) <= 1.5 * HALF_RES_BITMASK_MAE


HALF_RES_BITMASK_MAE = 0.0561  # measured: table, 64x48, roughness 0.3, resolution 2 (full resolution: 0.0333)


def test_bitmask_method_at_the_extremes():
    """Roughness 0 to 1, views up to grazing, a wall rising from the plane, half precision, NaN
    roughness: finite, in [0,1], 1 on the background, and float16 in, float16 out (computed in
    float32 from the half inputs: within 1.5x of the measured mean difference)."""
    z, n, k = analytic_plane(16, 16, 70.0, 80, 10, dtype=torch.float32)
    z = z.clone()
    z[..., 6:9, 4:12] = z[..., 6:9, 4:12] * 0.5  # a step in depth: something occludes
    z[..., 0, :3] = 0  # background
    rough = torch.linspace(0, 1, 16).view(1, 1, 1, 16).expand(1, 1, 16, 16).contiguous()
    for occlusion in ("horizon", "bitmask"):
        est = torchocc.GTAO.preset("high", occlusion=occlusion, return_slices=True)(z, n, k)
        s = torchocc.gtso(None, None, n, rough, z, k, method="bitmask", slices=est.slices)
        assert torch.isfinite(s).all() and float(s.min()) >= 0 and float(s.max()) <= 1
        assert float(s.min()) < 1  # the step occludes something
        assert torch.equal(s[..., 0, :3], torch.ones(1, 1, 3))
        bad = rough.clone()
        bad[..., 3, 3] = float("nan")
        assert torch.isfinite(torchocc.gtso(None, None, n, bad, z, k, method="bitmask", slices=est.slices)).all()
        half = torchocc.GTAO.preset("high", occlusion=occlusion, return_slices=True)(z.half(), n.half(), k.half())
        s16 = torchocc.gtso(None, None, n.half(), rough.half(), z.half(), k.half(), method="bitmask", slices=half.slices)
        assert s16.dtype == torch.float16 and torch.isfinite(s16).all()
        assert float((s16.float() - s).abs().mean()) < 0.0022  # measured 3.4e-4 (horizon), 1.4e-3 (bitmask)


def test_bitmask_method_reads_roughness_out_of_range_as_the_torch_path_does():
    """The kernel takes the roughness as given and reads NaN as 0.5 and anything outside [0, 1] as
    its end (gtso._usable, which the torch path applies first): at pixels with NaN, -0.5, 1.7 and
    +-inf roughness the two paths agree in float64 to rounding (the limit of the kernel test above,
    1e-12), and a NaN pixel equals the same pixel at 0.5. A kernel that read NaN as 0, or did not
    clamp, would move those pixels by far more."""
    pytest.importorskip("drjit")
    z, n, k = analytic_plane(16, 16, 70.0, 60, 10, dtype=torch.float64)
    z = z.clone()
    z[..., 6:9, 4:12] = z[..., 6:9, 4:12] * 0.5  # a step in depth: something occludes
    est = torchocc.GTAO.preset("high", return_slices=True)(z, n, k)
    rough = torch.full_like(z, 0.3)
    odd = [(9, 5, float("nan")), (9, 7, -0.5), (9, 9, 1.7), (10, 6, float("inf")), (10, 8, -float("inf"))]
    for y, x, value in odd:
        rough[..., y, x] = value
    so = {be: torchocc.gtso(None, None, n, rough, z, k, method="bitmask", slices=est.slices, backend=be,
                            lobe_samples=64) for be in ("kernel", "torch")}
    assert float((so["kernel"] - so["torch"]).abs().max()) < 1e-12
    at_half = rough.clone()
    at_half[..., 9, 5] = 0.5
    ref = torchocc.gtso(None, None, n, at_half, z, k, method="bitmask", slices=est.slices, backend="torch",
                        lobe_samples=64)
    assert float((so["kernel"] - ref).abs().max()) < 1e-12


@needs_embree
def test_bitmask_method_batches(scene_cache):
    """A batch of two G-buffers at different frames (so different filter windows) gives each
    element's own result: the rows of every pixel stay with their slices."""
    a, _ = scene_cache("table", 40, 30)
    b, _ = scene_cache("spheres", 40, 30)
    rough = torch.cat([torch.full_like(a.roughness, 0.2), torch.full_like(b.roughness, 0.6)])
    depth, normal = torch.cat([a.depth, b.depth]), torch.cat([a.normal, b.normal])
    k = torch.cat([a.intrinsics, b.intrinsics])
    frames = torch.tensor([0, 1])
    both = torchocc.GTAO.preset("high", occlusion="bitmask", return_slices=True)(depth, normal, k, frame=frames)
    so = torchocc.gtso(None, None, normal, rough, depth, k, method="bitmask", slices=both.slices)
    for i in range(2):
        one = torchocc.GTAO.preset("high", occlusion="bitmask", return_slices=True)(depth[i:i + 1], normal[i:i + 1], k[i:i + 1],
                                                                                   frame=int(frames[i]))
        alone = torchocc.gtso(None, None, normal[i:i + 1], rough[i:i + 1], depth[i:i + 1], k[i:i + 1], method="bitmask",
                              slices=one.slices)
        assert float((so[i:i + 1] - alone).abs().max()) < 1e-5, i


@pytest.mark.parametrize("name", ["table", "plane"])
def test_every_method_and_the_lit_pipeline_have_finite_gradients(name, scene_cache):
    """Differentiated with respect to every input (visibility, bent normal, normal, roughness,
    depth), every GTSO method gives finite gradients, and so does the pipeline with its lit frame
    with respect to depth and normal. The arc cosines at +-1 (a normal facing the camera) and the
    square root of 1 - ao at an unoccluded pixel had infinite derivatives that made them NaN."""
    from torchocc.options import METHODS, PRESETS

    g, _ = scene_cache(name, 32, 24)
    r = torchocc.gtao(g.depth.double(), g.normal.double(), g.intrinsics.double(), **PRESETS["high"], bent_normals=True,
                      return_slices=True)
    for method in METHODS:
        inputs = [x.detach().clone().requires_grad_() for x in (r.visibility, r.bent_normal, g.normal.double(),
                                                                  g.roughness.double(), g.depth.double())]
        so = torchocc.gtso(*inputs[:4], inputs[4], g.intrinsics.double(), method=method,
                           slices=r.slices if method == "bitmask" else None)
        so.sum().backward()
        for x in inputs:
            assert x.grad is None or torch.isfinite(x.grad).all(), method
    d, n = g.depth.clone().requires_grad_(), g.normal.clone().requires_grad_()
    gb = torchocc.GBuffer(d, n, g.intrinsics, g.albedo, g.roughness, g.world_from_view)
    out = torchocc.OcclusionPipeline(torchocc.PipelineConfig(shading={"light": "sky_sun"},
                                                             outputs=("visibility", "radiance")))(gb, frame=0)
    (out["radiance"].sum() + out["visibility"].sum()).backward()
    assert torch.isfinite(d.grad).all() and torch.isfinite(n.grad).all()
    assert float(d.grad.abs().sum()) > 0
