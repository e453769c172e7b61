import math

import pytest
import torch
from conftest import analytic_plane, analytic_slab, needs_embree, needs_render, slab_blocked_fraction

import torchocc
from torchocc import GTAO, InputError, gtao
from torchocc._scan import bent_slice as _bent_slice
from torchocc.gtao import PRESETS, paper_noise, r2_noise
from torchocc.reference import heightfield_ao

SCENES = ["plane", "corner", "spheres", "pillars", "stairs", "box"]


def block_mean(x, size=8):
    return torch.nn.functional.avg_pool2d(x.double(), size)


# ---------------------------------------------------------------------------------- analytic
@pytest.mark.parametrize("tilt", [5, 30, 55, 85])
@pytest.mark.parametrize("roll", [0, 130])
def test_open_plane_is_one_anywhere_in_a_wide_fov(tilt, roll):
    # 120 degree field of view: off-axis pixels are where screen-uniform slices are biased.
    z, n, k = analytic_plane(24, 32, 120.0, tilt, roll)
    valid = z > 0
    for slices, tol in ((16, 2e-3), (64, 1e-4)):
        v = gtao(z, n, k, radius=math.inf, slices=slices, steps=8).visibility
        assert float((1 - v[valid]).abs().max()) <= tol, (slices, tol)
    # plane reads (the high preset's), both models: on the plane by construction, to its vanishing line
    for occlusion in ("bitmask", "horizon"):
        v = gtao(z, n, k, radius=math.inf, slices=16, steps=8, depth_sampling="plane", occlusion=occlusion).visibility
        assert float((1 - v[valid]).abs().max()) <= 2e-3, occlusion


def test_open_plane_finite_radius_float32_and_noise():
    z, n, k = analytic_plane(24, 32, 90.0, 60, 20, dtype=torch.float32)
    valid = z > 0
    v = gtao(z, n, k, radius=0.8, slices=16, steps=6, falloff=0.4).visibility
    assert float((1 - v[valid]).abs().max()) <= 2e-3
    for noise in ("paper", "r2"):
        # Jittered slices no longer bracket the grazing-angle kink symmetrically: per-pixel
        # quadrature error, zero on average.
        v = gtao(z, n, k, radius=0.8, slices=16, steps=6, falloff=0.4, noise=noise, frame=5).visibility
        assert float((1 - v[valid]).abs().max()) <= 5e-3, noise
        assert float((1 - v[valid]).mean()) <= 5e-4, noise


def test_one_noisy_slice_per_pixel_is_unbiased_on_an_open_plane():
    # Slices uniform in azimuth: averaging the paper's 4x4 tile over its 6 rotations gives 1
    # (unclamped: a single slice overshoots 1 in some directions, undershoots in others).
    z, n, k = analytic_plane(32, 32, 90.0, 50, 30)
    total = torch.zeros_like(z)
    for frame in range(6):
        total += gtao(z, n, k, radius=math.inf, slices=1, steps=4, noise="paper", frame=frame, clamp=False).visibility
    tile_mean = torch.nn.functional.avg_pool2d(total / 6, 4)
    assert float((tile_mean - 1).abs().max()) < 0.02
    assert float((tile_mean - 1).abs().mean()) < 0.005


def test_bent_slice_matches_quadrature():
    h0, h1, n = torch.tensor([-1.2, -0.3, -1.5]), torch.tensor([0.9, 1.4, 0.2]), torch.tensor([0.3, -0.2, -0.6])
    t0, t1 = _bent_slice(h0, h1, n)
    theta = torch.linspace(0, 1, 20001, dtype=torch.float64)
    for i in range(3):
        th = h0[i].double() + (h1[i] - h0[i]).double() * theta
        wgt = torch.cos(th - n[i].double()) * torch.sin(th).abs()
        bt = torch.trapezoid(torch.sin(th) * wgt, th)
        bv = torch.trapezoid(torch.cos(th) * wgt, th)
        assert float(t0[i]) == pytest.approx(float(bt), abs=1e-6)
        assert float(t1[i]) == pytest.approx(float(bv), abs=1e-6)


def test_open_plane_bent_normal_is_the_normal():
    z, n, k = analytic_plane(16, 20, 80.0, 40, 10)
    r = gtao(z, n, k, radius=math.inf, slices=32, steps=4, bent_normals=True)
    cos = (r.bent_normal * n).sum(1)[(z > 0)[:, 0]]
    assert float(cos.min()) > math.cos(math.radians(0.5))


def _floor_and_wall(width: int, height: int, guard: int, dtype=torch.float64):
    """A floor (y = 0) meeting a wall (z = 0), ray cast exactly from above and in front: depth and
    view-space normals of the ``width x height`` frame inside a guard band of ``guard`` pixels on
    every side, and the intrinsics of both."""
    big_w, big_h = width + 2 * guard, height + 2 * guard
    f = 0.9 * width
    k = torch.tensor([[f, 0.0, (big_w - 1) / 2], [0.0, f, (big_h - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)[None]
    eye = torch.tensor([0.4, 1.1, 2.2], dtype=dtype)
    forward = torch.tensor([0.0, 0.35, 0.0], dtype=dtype) - eye
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0], dtype=dtype))
    right = right / right.norm()
    world_from_view = torch.stack([right, torch.linalg.cross(forward, right), forward], dim=1)  # OpenCV axes
    d = torch.einsum("ij,jhw->ihw", world_from_view, torchocc.camera.pixel_rays(k, big_h, big_w)[0])  # view z = 1
    inf = torch.full_like(d[0], math.inf)
    t_floor = torch.where(d[1] < 0, -eye[1] / d[1], inf)
    t_wall = torch.where(d[2] < 0, -eye[2] / d[2], inf)
    t_floor = torch.where(eye[2] + t_floor * d[2] >= 0, t_floor, inf)  # the floor in front of the wall
    t_wall = torch.where(eye[1] + t_wall * d[1] >= 0, t_wall, inf)  # the wall above the floor
    up, out = torch.tensor([0.0, 1.0, 0.0], dtype=dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    n_world = torch.where((t_wall < t_floor).unsqueeze(0), out.view(3, 1, 1), up.view(3, 1, 1))
    depth = torch.minimum(t_floor, t_wall)[None, None]  # view z: the ray's parameter, its z being 1
    normal = torch.einsum("ji,jhw->ihw", world_from_view, n_world)[None]
    k_frame = k.clone()
    k_frame[:, 0, 2] -= guard
    k_frame[:, 1, 2] -= guard
    return depth, normal, k, k_frame


@pytest.mark.parametrize("backend", ["torch", "kernel"])
def test_samples_beyond_the_border_continue_its_planes(backend):
    """A floor and a wall, both cut by the frame: with off_screen="extend" the frame alone gives the
    occlusion that the frame inside a guard band wide enough for every search (max_radius_px below
    the band) gives, since each border pixel's plane is the scene beyond it. Measured (both models,
    float32 and float64, both backends): mean |difference| <= 4.2e-6 for the horizon model and
    6.5e-6 for the bitmask (whose fronts are widened along their surfaces), at most 1.6e-3 (where the
    floor-wall edge crosses the border, whose continuation is one plane or the other); with
    off_screen="empty" 0.014 mean (0.35 at most: the wall's foot loses the floor beyond the frame
    edge). Limits 1.5x; the last, that empty stays above 0.01, shows the case discriminates."""
    if backend == "kernel" and torchocc._kernel.unavailable_reason(torch.device("cpu"), torch.float32) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    width, height, guard = 96, 72, 48
    depth, normal, k, k_frame = _floor_and_wall(width, height, guard)
    inner = (..., slice(guard, guard + height), slice(guard, guard + width))
    for dtype in (torch.float64, torch.float32):
        for occlusion in ("horizon", "bitmask"):
            opts = dict(radius=1.0, slices=4, steps=16, occlusion=occlusion, backend=backend, max_radius_px=40.0)
            banded = gtao(depth.to(dtype), normal.to(dtype), k.to(dtype), **opts).visibility[inner]
            args = (depth[inner].to(dtype), normal[inner].to(dtype), k_frame.to(dtype))
            extended = (gtao(*args, off_screen="extend", **opts).visibility - banded).abs()
            empty = (gtao(*args, off_screen="empty", **opts).visibility - banded).abs()
            where = (dtype, occlusion)
            limit = 6.3e-6 if occlusion == "horizon" else 9.7e-6
            assert float(extended.mean()) <= limit and float(extended.max()) <= 2.4e-3, where
            assert float(empty.mean()) >= 0.01, where


# ---------------------------------------------------------------------------------- heightfield MC
@pytest.mark.parametrize("name", SCENES)
def test_exhaustive_gtao_matches_heightfield_reference(name, scene_cache):
    g, _ = scene_cache(name, 40, 32)
    ref = heightfield_ao(g.depth, g.normal, g.intrinsics, spp=256, seed=1)
    opts = dict(radius=math.inf, slices=32, steps="all", falloff=0.0, thickness=0.0)
    cosine = gtao(g.depth, g.normal, g.intrinsics, **opts).visibility
    mae = float((block_mean(cosine) - block_mean(ref)).abs().mean())
    assert mae < 0.01, mae
    if name != "plane":  # on the open plane both weightings are exactly 1
        uniform = gtao(g.depth, g.normal, g.intrinsics, weighting="uniform", **opts).visibility
        valid = g.depth > 0
        assert float((cosine - ref).abs()[valid].mean()) < float((uniform - ref).abs()[valid].mean())


@pytest.mark.parametrize("name", ["corner", "spheres"])
def test_bent_normals_match_heightfield_reference(name, scene_cache):
    g, _ = scene_cache(name, 40, 32)
    _, bent_ref = heightfield_ao(g.depth, g.normal, g.intrinsics, spp=256, seed=2, return_bent_normal=True)
    r = gtao(g.depth, g.normal, g.intrinsics, radius=math.inf, slices=32, steps="all", falloff=0.0, bent_normals=True)
    valid = (g.depth > 0)[:, 0]
    angle = torch.rad2deg(torch.acos((r.bent_normal.double() * bent_ref.double()).sum(1).clamp(-1, 1)))[valid]
    assert float(angle.mean()) < 2.0
    assert torch.allclose(r.bent_normal.norm(dim=1), torch.ones(1))


def test_more_samples_converge_toward_exhaustive(scene_cache):
    g, _ = scene_cache("box", 40, 32)
    args = (g.depth, g.normal, g.intrinsics)
    exact = gtao(*args, radius=math.inf, slices=32, steps="all", falloff=0.0).visibility
    errs = [float((gtao(*args, radius=math.inf, slices=s, steps=t, falloff=0.0).visibility - exact).abs().mean())
            for s, t in ((2, 4), (8, 16), (32, 48))]
    assert errs[0] > errs[1] > errs[2]


def test_radius_limits_occlusion(scene_cache):
    g, _ = scene_cache("corner", 40, 32)
    args = (g.depth, g.normal, g.intrinsics)
    small = gtao(*args, radius=0.05).visibility
    large = gtao(*args, radius=2.0).visibility
    assert float(small.mean()) > float(large.mean())
    assert torch.equal(gtao(*args, radius=0.0).visibility, torch.ones_like(small))


def test_thickness_heuristic_lightens_thin_occluders(scene_cache):
    g, _ = scene_cache("pillars", 40, 32)
    args = (g.depth, g.normal, g.intrinsics)
    thick = gtao(*args, radius=1.0, occlusion="horizon", thickness=0.0).visibility
    thin = gtao(*args, radius=1.0, occlusion="horizon", thickness=0.5).visibility
    assert bool((thin >= thick - 1e-6).all()) and float(thin.mean()) > float(thick.mean())


def test_batched_per_sample_intrinsics(scene_cache):
    a, _ = scene_cache("corner", 40, 32)
    b, _ = scene_cache("stairs", 40, 32)
    kb = b.intrinsics.clone()
    kb[:, 0, 0] *= 1.3  # fx != fy on one element
    batch = torchocc.GBuffer.stack([a, b.replace(intrinsics=kb)])
    both = gtao(batch.depth, batch.normal, batch.intrinsics, slices=3, steps=5, noise="paper", frame=torch.tensor([0, 7]))
    one = gtao(a.depth, a.normal, a.intrinsics, slices=3, steps=5, noise="paper", frame=0)
    two = gtao(b.depth, b.normal, kb, slices=3, steps=5, noise="paper", frame=7)
    assert torch.allclose(both.visibility[:1], one.visibility, atol=1e-6)
    assert torch.allclose(both.visibility[1:], two.visibility, atol=1e-6)


# ---------------------------------------------------------------------------------- noise
def test_paper_noise_tile_and_cycle():
    direction, offset = paper_noise(4, 4, 5, dtype=torch.float64)  # frame 5: rotation 0, offset 0
    assert sorted((direction.flatten() * 16).round().long().tolist()) == list(range(16))
    assert set((offset.flatten() * 4).round().long().tolist()) == {0, 1, 2, 3}
    frames = [paper_noise(4, 4, f, dtype=torch.float64) for f in range(24)]
    pairs = {(round(float(d[0, 0, 1, 2]), 6), round(float(o[0, 0, 1, 2]), 6)) for d, o in frames}
    assert len(pairs) == 24  # a 24-frame cycle
    assert torch.equal(paper_noise(4, 4, 24)[0], paper_noise(4, 4, 0)[0])


def test_r2_noise_keeps_strata_and_never_repeats():
    direction, _ = r2_noise(4, 4, 3, dtype=torch.float64)
    gaps = torch.diff(torch.sort(direction.flatten()).values)
    assert torch.allclose(gaps, torch.full_like(gaps, 1 / 16), atol=1e-9)  # 16 evenly spaced per tile
    seen = {round(float(r2_noise(4, 4, f, dtype=torch.float64)[0][0, 0, 0, 0]), 9) for f in range(96)}
    assert len(seen) == 96


# ---------------------------------------------------------------------------------- extremes
def _finite_in_range_with_grads(depth, normal, k, **opts):
    depth = depth.clone().requires_grad_(True)
    normal = normal.clone().requires_grad_(True)
    r = gtao(depth, normal, k, bent_normals=True, **opts)
    v = r.visibility
    assert torch.isfinite(v).all() and float(v.detach().min()) >= 0 and float(v.detach().max()) <= 1
    assert torch.isfinite(r.bent_normal).all()
    (v.float().sum() + r.bent_normal.float().sum()).backward()
    assert torch.isfinite(depth.grad).all() and torch.isfinite(normal.grad).all()
    return v


def _scene(h=12, w=16, dtype=torch.float32):
    z, n, k = analytic_plane(h, w, 70.0, 35, 0, dtype=torch.float64)
    z = z.clone()
    z[:, :, h // 3 : h // 2, w // 4 : w // 2] *= 0.6  # a box in front: occlusion
    return z.to(dtype), n.to(dtype), k.to(dtype)


@pytest.mark.parametrize(
    "case",
    ["grazing", "perpendicular", "backfacing", "depth_range", "one_by_one", "one_by_n", "n_by_one",
     "background", "radius0", "radius_huge", "slices1_steps1", "zero_normals", "nan_normals"],
)
def test_extremes_finite_in_unit_range_with_finite_gradients(case):
    z, n, k = _scene()
    opts = dict(slices=3, steps=4)
    from torchocc import camera

    view = camera.view_vectors(k, z.shape[2], z.shape[3])
    if case == "grazing":
        n = torch.nn.functional.normalize(n - 0.99999 * view * (n * view).sum(1, keepdim=True), dim=1)
    elif case == "perpendicular":
        n = torch.nn.functional.normalize(torch.cross(view, torch.ones_like(view), dim=1), dim=1)
    elif case == "backfacing":
        n = -n
    elif case == "depth_range":
        z = z.clone()
        z[..., ::2] = 1e-4
        z[..., 1::2] = 1e5
    elif case == "one_by_one":
        z, n, k = z[..., :1, :1], n[..., :1, :1], torchocc.camera.intrinsics_from_fov(1.0, 1, 1)
    elif case == "one_by_n":
        z, n = z[..., 5:6, :], n[..., 5:6, :]
        k = torchocc.camera.intrinsics_from_fov(1.0, z.shape[3], 1)
    elif case == "n_by_one":
        z, n = z[..., :, 5:6], n[..., :, 5:6]
        k = torchocc.camera.intrinsics_from_fov(1.0, 1, z.shape[2])
    elif case == "background":
        z = torch.zeros_like(z)
        z[..., ::2, ::2] = math.inf
    elif case == "radius0":
        opts["radius"] = 0.0
    elif case == "radius_huge":
        opts["radius"] = 1e9
    elif case == "slices1_steps1":
        opts.update(slices=1, steps=1, noise="paper")
    elif case == "zero_normals":
        n = torch.zeros_like(n)
    elif case == "nan_normals":
        n = n.clone()
        n[:, :, 0, 0] = float("nan")
    refused = {"perpendicular": "face the camera", "backfacing": "face the camera", "zero_normals": "zero at 100.0%",
               "nan_normals": r"non-finite value\(s\) at surface pixels"}
    if case in refused:
        # the frame checks refuse such a frame by default (docs/gbuffers.md, "What is checked"); read
        # as it is, the estimator's policy (flip, rebuild from depth) still keeps every value finite
        with pytest.raises(InputError, match=refused[case]):
            gtao(z, n, k, **opts)
        with torchocc.validation(False):
            v = _finite_in_range_with_grads(z, n, k, **opts)
    else:
        v = _finite_in_range_with_grads(z, n, k, **opts)
    if case in ("background", "radius0"):
        assert torch.equal(v, torch.ones_like(v))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_dtypes(dtype):
    z, n, k = _scene()
    ref = gtao(z, n, k, slices=3, steps=4, bent_normals=True)
    out = gtao(z.to(dtype), n.to(dtype), k.to(dtype), slices=3, steps=4, bent_normals=True)
    assert out.visibility.dtype == dtype and out.bent_normal.dtype == dtype
    if dtype != torch.float64:
        # half inputs are computed in float32 and rounded once at the end: bit-equal to doing that by hand
        # (catches arithmetic in half precision, whose 8-11 bit mantissas would wreck the horizon angles)
        by_hand = gtao(z.to(dtype).float(), n.to(dtype).float(), k.to(dtype).float(), slices=3, steps=4, bent_normals=True)
        assert torch.equal(out.visibility, by_hand.visibility.to(dtype))
        assert torch.equal(out.bent_normal, by_hand.bent_normal.to(dtype))
    # against float32 on the unrounded inputs: the rounded geometry and the output rounding. Measured mean
    # differences 3.9e-5 (float16), 2.9e-4 (bfloat16), 2.2e-8 (float64); tolerances 1.5x those.
    tol = {torch.float16: 6e-5, torch.bfloat16: 4.4e-4, torch.float64: 3.3e-8}[dtype]
    assert float((out.visibility.double() - ref.visibility.double()).abs().mean()) < tol


def test_gradcheck_smooth_scene():
    # A sphere bulging toward the camera over a plane: smooth depth and normals.
    h = w = 7
    k = torchocc.camera.intrinsics_from_fov(1.0, w, h, dtype=torch.float64)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h, dtype=torch.float64), torch.linspace(-1, 1, w, dtype=torch.float64), indexing="ij")
    depth = (3.0 - 0.4 * torch.exp(-(xx**2 + yy**2) * 2)).view(1, 1, h, w)
    normal = torchocc.camera.normals_from_depth(depth, k).detach()
    normal = torch.where(torch.isfinite(normal), normal, torch.zeros_like(normal))

    def f(d, nrm):
        r = gtao(d, nrm, k, radius=math.inf, slices=2, steps=3, bent_normals=True)
        return r.visibility, r.bent_normal

    assert torch.autograd.gradcheck(f, (depth.requires_grad_(), normal.requires_grad_()), eps=1e-6, atol=1e-5, fast_mode=True)

    # the default model as the "high" preset runs it (the faces' thickness, plane reads, the 4x4
    # filter), at a finite radius: the bump's slabs reach the tangent plane, so every decision is
    # continuous there and the analytic gradient is the finite differences'
    def g(d, nrm):
        r = gtao(d, nrm, k, **dict(PRESETS["high"], radius=2.0), bent_normals=True)
        return r.visibility, r.bent_normal

    assert torch.autograd.gradcheck(g, (depth, normal), eps=1e-6, atol=1e-5, fast_mode=True)


@pytest.mark.parametrize("name", ["table", "shelves", "mesh:stanford-bunny"])
def test_the_presets_gradients_are_finite(name, scene_cache):
    """Every preset as it runs (4x4 filter, plane reads, the faces' thickness), with the second
    layer, the bent normal and the transfer of bands 0..3, differentiated with respect to depth and
    normal on the torch path: every gradient finite and some non-zero. Two masked 0/0 (the surface
    gradient where no side has a neighbour, the widened front's limit on a flat surface) had made
    the bitmask's gradients NaN, and the filter's in-place weights had made backward raise."""
    g, _ = scene_cache(name, 40, 30)
    for preset in ("high", "ultra", "medium"):
        for layer in (None, g.back_depth):
            d = g.depth.double().requires_grad_()
            n = g.normal.double().requires_grad_()
            r = GTAO.preset(preset, bent_normals=True, transfer="sh3")(d, n, g.intrinsics.double(),
                                                                        back_depth=None if layer is None else layer.double())
            (r.visibility.sum() + r.bent_normal.sum() + r.transfer.sum()).backward()
            assert torch.isfinite(d.grad).all() and torch.isfinite(n.grad).all(), (preset, layer is None)
            assert float(d.grad.abs().sum()) > 0 and float(n.grad.abs().sum()) > 0, (preset, layer is None)


def test_the_filters_autograd_path_is_its_fast_path_and_gradchecks():
    """tile_filter's tensor ops out of place (what autograd records) give the in-place path's values
    to the bit, and their gradients with respect to the values, the depth and the normal pass
    gradcheck on a small frame."""
    from torchocc.resample import tile_filter

    g = torch.Generator().manual_seed(7)
    depth = (2.0 + 0.3 * torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64))
    normal = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1)
                                           + 0.3 * torch.randn(1, 3, 6, 7, generator=g, dtype=torch.float64), dim=1)
    values = torch.rand(1, 2, 6, 7, generator=g, dtype=torch.float64)
    fast = tile_filter(values, depth, normal, backend="torch")
    tracked = tile_filter(values.clone().requires_grad_(), depth, normal, backend="torch")
    assert torch.equal(fast, tracked.detach())

    def f(v, d, nrm):
        return tile_filter(v, d, nrm, backend="torch")

    assert torch.autograd.gradcheck(f, (values.requires_grad_(), depth.requires_grad_(), normal.requires_grad_()),
                                    eps=1e-6, atol=1e-6)


@pytest.mark.slow
def test_compiled_equals_eager():
    z, n, k = _scene()
    module = GTAO(slices=2, steps=3, noise="paper", bent_normals=True, occlusion="horizon")  # the bitmask under compile=True: below
    eager = module(z, n, k, frame=2)
    compiled_fn = torch.compile(module, fullgraph=True, dynamic=False)
    comp = compiled_fn(z, n, k, frame=2)
    assert torch.allclose(comp.visibility, eager.visibility, atol=1e-5)
    assert torch.allclose(comp.bent_normal, eager.bent_normal, atol=1e-4)


@pytest.mark.slow
def test_compiled_gradients_equal_eager():
    """Under torch.compile (the whole module, fullgraph) the gradients match eager autograd."""
    z, n, k = _scene()
    module = GTAO(slices=2, steps=3, occlusion="horizon")
    grads = []
    for fn in (module, torch.compile(module, fullgraph=True, dynamic=False)):
        depth = z.clone().requires_grad_(True)
        fn(depth, n, k).visibility.square().sum().backward()
        grads.append(depth.grad)
    assert grads[0].abs().max() > 0
    assert torch.allclose(grads[1], grads[0], atol=1e-4, rtol=1e-3)


# ---------------------------------------------------------------------------------- API
def test_presets_and_the_module_options():
    """Each preset is the slices x steps the README documents; overrides win over the preset; the module
    keeps its options and passes the per-call frame and back depth through (with noise, another frame
    must give another image; with a second layer, the bitmask must see it)."""
    assert {name: (p["slices"], p["steps"]) for name, p in PRESETS.items()} == {
        "low": (1, 8), "medium": (1, 16), "high": (2, 16), "ultra": (4, 32), "paper": (1, 6), "reference": (32, 64)}
    module = GTAO.preset("medium", radius=0.7, steps=5)
    assert (module.slices, module.steps, module.radius) == (1, 5, 0.7)
    assert GTAO.preset("paper", noise="r2").noise == "r2"
    assert repr(module) == "GTAO(radius=0.7, slices=1, steps=5, noise='r2', spatial_filter=True, step_power=1.5)"
    z, n, k = _scene()
    noisy = GTAO.preset("paper")
    assert not torch.equal(noisy(z, n, k, frame=0).visibility, noisy(z, n, k, frame=1).visibility)
    layered = GTAO(occlusion="bitmask", object_thickness=math.inf)
    back = torch.where(z > 0, z * 1.01, z)
    assert float(layered(z, n, k, back_depth=back).visibility.mean()) > float(layered(z, n, k).visibility.mean())


def test_bad_inputs_name_the_tensor():
    z, n, k = _scene()
    bad = z.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"depth: 1 NaN \(first at row 0, column 0\) value\(s\)"):
        gtao(bad, n, k)
    with pytest.raises(InputError, match=r"normal: .*dim 1 must be 3"):
        gtao(z, n[:, :2], k)
    with pytest.raises(InputError, match="unknown name"):
        GTAO.preset("fast")


def test_row_chunking_does_not_change_the_result(scene_cache):
    g, _ = scene_cache("stairs", 40, 32)
    args = (g.depth, g.normal, g.intrinsics)
    for opts in (dict(noise="paper", frame=3), dict(radius=math.inf, steps="all", slices=4), dict(occlusion="horizon", thickness=0.4),
                 dict(occlusion="horizon", thickness=0.4, steps="all", radius=0.5)):
        whole = gtao(*args, bent_normals=True, chunk_samples=0, **opts)
        chunked = gtao(*args, bent_normals=True, chunk_samples=40 * 3 * 4 * 2 * 8, **opts)  # 3 rows (8 steps) or 24-step blocks of one row ("all")
        # equal up to float32 rounding (vectorised math kernels round a tensor's tail differently)
        assert torch.allclose(whole.visibility, chunked.visibility, atol=1e-6, rtol=0)
        assert torch.allclose(whole.bent_normal, chunked.bent_normal, atol=1e-6, rtol=0)


def test_grid_written_in_place_equals_the_autograd_path(scene_cache):
    """Without gradients the sample grid's two channels are written in place (out=); with gradients
    they are stacked. Both must give the same result, bit for bit (the same arithmetic)."""
    g, _ = scene_cache("pillars", 40, 32)
    for opts in (dict(), dict(noise="r2", frame=5, bent_normals=True), dict(depth_sampling="nearest"), dict(occlusion="horizon", thickness=0.3),
                 dict(occlusion="bitmask", bent_normals=True)):
        with torch.no_grad():
            fast = gtao(g.depth, g.normal, g.intrinsics, backend="torch", **opts)
        depth = g.depth.clone().requires_grad_(True)
        slow = gtao(depth, g.normal, g.intrinsics, **opts)
        assert torch.equal(fast.visibility, slow.visibility.detach()), opts
        if fast.bent_normal is not None:
            assert torch.equal(fast.bent_normal, slow.bent_normal.detach()), opts
        assert (fast.visibility < 0.99).any()  # the scene is occluded somewhere


@pytest.mark.slow
def test_compile_option_equals_eager_and_does_not_recompile(scene_cache):
    """gtao(compile=True): the compiled chunks (flat-index reads fused by inductor) against eager
    mode (grid_sample reads) on three scenes at two resolutions, the horizon model (see below).

    Both read the same positions; the bilinear weights round differently by about one ulp of 1/z,
    and near-horizon samples amplify that through 1/z - 1/z_P (float32 cancellation). Measured at
    80x60 and 128x96, horizon model: mean |difference| <= 3e-8, max 9.6e-5 (stairs), more than
    1e-5 at <= 11 pixels of 12288 (pillars). The bitmask's sector and surface decisions are
    thresholds that such ulps flip at about 1% of the pixels: mean <= 7.1e-5, max 0.034, more than
    1e-3 at <= 0.87% of the pixels, bent normals max 0.045. How many flip depends on the CPU and the
    thread count, so the bitmask is bounded by the flicker that a seeded relative depth noise of 1e-7
    causes in eager mode in the same run (measured here: mean 1e-3 to 3e-3, max 0.13-0.29), not by a
    pin of one machine's figures. The second resolution and scene must reuse the compiled code."""
    import torch._dynamo

    limits = {"horizon": dict(mean=5e-7, max=3e-4, share=0.002, bent=3e-4, level=1e-5), "bitmask": None}
    # the horizon model only: since the bitmask's surface test reads the four texels of each bilinear
    # read, inductor took more than three minutes (not waited out) to compile its chunks, too long
    # for the suite; its formulas are checked against the kernel in float64 (tests/test_kernel.py)
    for opts in (dict(occlusion="horizon", bent_normals=True, noise="r2", frame=3),):
        compiles = None
        for name, size in (("stairs", (80, 60)), ("pillars", (128, 96)), ("table", (128, 96))):
            g, _ = scene_cache(name, *size)
            eager = gtao(g.depth, g.normal, g.intrinsics, backend="torch", **opts)  # the torch path, eager
            limit = limits[opts.get("occlusion", "horizon")] or _noise_floor(g, eager, opts)
            fast = gtao(g.depth, g.normal, g.intrinsics, compile=True, **opts)
            diff = (fast.visibility - eager.visibility).abs()
            assert float(diff.mean()) <= limit["mean"], (name, opts)
            assert float(diff.max()) <= limit["max"], (name, opts)
            assert float((diff > limit["level"]).float().mean()) <= limit["share"], (name, opts)
            assert float((fast.bent_normal - eager.bent_normal).abs().max()) <= limit["bent"], (name, opts)
            frames = torch._dynamo.utils.counters["stats"]["unique_graphs"]
            if compiles is None:
                compiles = frames
            assert frames == compiles, f"recompiled for {name} {size}"


def _noise_floor(g, eager, opts) -> dict:
    """The bitmask's own flicker in eager mode under a seeded 1e-7 relative depth noise, as limits."""
    worst = dict(mean=0.0, max=0.0, share=0.0, bent=0.0, level=1e-3)
    for seed in range(2):
        eps = 1 + 1e-7 * torch.randn(g.depth.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        noisy = gtao((g.depth.double() * eps).float(), g.normal, g.intrinsics, backend="torch", **opts)
        d = (noisy.visibility - eager.visibility).abs()
        worst = dict(mean=max(worst["mean"], float(d.mean())), max=max(worst["max"], float(d.max())),
                     share=max(worst["share"], float((d > 1e-3).float().mean())),
                     bent=max(worst["bent"], float((noisy.bent_normal - eager.bent_normal).abs().max())), level=1e-3)
    return worst


@pytest.mark.slow
def test_compile_option_gradients_equal_eager():
    z, n, k = _scene()
    grads = []
    for compiled in (False, True):
        depth = z.clone().requires_grad_(True)
        gtao(depth, n, k, slices=2, steps=3, compile=compiled).visibility.square().sum().backward()
        grads.append(depth.grad)
    assert grads[0].abs().max() > 0
    assert torch.allclose(grads[1], grads[0], atol=1e-4, rtol=1e-3)


# The bitmask (the default model) decides sectors and joins by thresholds, and scaling a float32
# depth buffer rounds it: measured on this scene, 0.23-0.39% of the pixels (3 to 5 of 1280) move by
# more than 2e-4, by at most 0.0088 (two sectors); the limits are 1.5x the share, rounded up to 1%,
# and 1.5x the size. An absolute epsilon deciding a hit would move most pixels at some scale.
BITMASK_SCALE_SHARE, BITMASK_SCALE_MAX = 0.01, 0.0132


@pytest.mark.parametrize("opts", [dict(occlusion="horizon"), dict(occlusion="horizon", depth_sampling="bilinear", bent_normals=True),
                                  dict(occlusion="horizon", thickness=0.5, noise="r2"), dict(bent_normals=True)],
                         ids=["horizon", "bilinear_z", "thickness", "bitmask"])
def test_scale_invariance_over_the_float32_range(scene_cache, opts):
    """Scaling the scene and the radius together leaves the visibility unchanged, from micrometre
    to astronomical depths (no absolute epsilon may decide what is a hit)."""
    g, _ = scene_cache("stairs", 40, 32)
    base = gtao(g.depth, g.normal, g.intrinsics, radius=1.0, **opts)
    assert (base.visibility < 0.9).any()
    for scale in (1e-6, 1e-3, 1e3, 1e8, 1e14):
        scaled = gtao(g.depth * scale, g.normal, g.intrinsics, radius=scale, **opts)
        if opts.get("occlusion") == "horizon":
            assert torch.allclose(scaled.visibility, base.visibility, atol=2e-4, rtol=0), scale
        else:
            diff = (scaled.visibility - base.visibility).abs()
            assert float((diff > 2e-4).double().mean()) <= BITMASK_SCALE_SHARE, scale
            assert float(diff.max()) <= BITMASK_SCALE_MAX, scale
        if base.bent_normal is not None and opts.get("occlusion") == "horizon":
            assert torch.allclose(scaled.bent_normal, base.bent_normal, atol=2e-3, rtol=0), scale


# ---------------------------------------------------------------------------------- the default path
# gtao() exactly as a user calls it (radius 1, every other option at its default: 4 slices x 8 steps,
# search radius 1.2x, falloff 0.2, bilinear 1/z reads) against the Embree ground truth of the mesh at
# radius 1 (64x48, 128 rays per pixel, comparison mask of torchocc.reference.comparison_mask).
# Measured MAE / bias per scene, for the default model (the bitmask) and the horizon model; the
# tolerances are 1.5x those. A change of any default that makes the library less accurate on these
# scenes fails here.
DEFAULT_PATH = {  # measured (MAE, bias)
    ("corner", "bitmask"): (0.01101, 0.00653),
    ("spheres", "bitmask"): (0.01667, 0.01265),
    ("stairs", "bitmask"): (0.01084, 0.00505),
    ("box", "bitmask"): (0.03663, 0.03216),
    ("corner", "horizon"): (0.01388, 0.01307),
    ("spheres", "horizon"): (0.01821, -0.01000),
    ("stairs", "horizon"): (0.02249, 0.00064),
    ("box", "horizon"): (0.02711, 0.00610),
}


@needs_embree
@needs_render
@pytest.mark.parametrize("name,model", list(DEFAULT_PATH))
def test_the_default_path_against_the_mesh_ground_truth(name, model):
    from torchocc.evaluation import load_frame

    frame = load_frame(name, 64, 48, spp=128, seed=3)
    g, ref, mask = frame.gbuffer, frame.reference(1.0), frame.mask
    opts = {} if model == "bitmask" else dict(occlusion=model)
    diff = (gtao(g.depth, g.normal, g.intrinsics, radius=1.0, **opts).visibility - ref)[mask]
    mae, bias = DEFAULT_PATH[name, model]
    assert float(diff.abs().mean()) <= 1.5 * mae
    assert abs(float(diff.mean())) <= 1.5 * abs(bias)


@pytest.mark.parametrize("radius", [math.inf, 1.0])
def test_heightfield_reference_skipping_changes_nothing(radius, scene_cache):
    """The reference skips the stretches of a ray that cannot be blocked and ends rays at the radius'
    screen box; both tests are conservative, so visiting every sample must give the same bits (a
    window too small, a wrong end of the 1/z interval or a box too tight would flip rays)."""
    for name in ("corner", "pillars", "stairs"):
        g, _ = scene_cache(name, 40, 30)
        fast = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=4, seed=7, return_bent_normal=True)
        every = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=4, seed=7, return_bent_normal=True,
                               skip_empty=False)
        assert torch.equal(fast[0], every[0]) and torch.equal(fast[1], every[1]), name


# ---------------------------------------------------------------------------------- the slabs' reference
def test_slab_reference_leaves_an_open_plane_at_one():
    """heightfield_ao with slabs (thickness or a second layer; a zero thickness is a sheet that still
    blocks the rays that cross it): every ray of a plane leaves it upward. Measured: exactly 1."""
    z, n, k = analytic_plane(24, 32, 120.0, 55.0, 130.0)
    valid = z > 0
    for opts in (dict(thickness=0.05), dict(thickness=0.0), dict(back_depth=torch.where(valid, z + 0.1, z)),
                 dict(thickness=torch.full_like(z, 0.02), radius=0.8, off_screen="extend")):
        v = heightfield_ao(z, n, k, spp=32, **opts)
        assert float((1 - v[valid]).abs().max()) <= 1e-12, opts


def test_slab_reference_matches_the_floating_slab_form_factor():
    """The floor under a thin square board (analytic_slab, the board 0.02 thick) against the closed-form
    point-to-rectangle form factor, 64 rays per pixel at unbounded radius. Measured MAE (bias): the
    board's second layer 0.0164 (-0.0028), a 0.02 view-z slab 0.0164 (+0.0012), a sheet (thickness 0)
    0.0183 (+0.0103), mostly Monte Carlo noise; limits 1.5x. A march that checked only the samples
    (no crossing within a step) or only one crossing direction lets the rays from the floor through the
    sheet (+0.36 measured); the heightfield without slabs fills the space under the board (-0.21)."""
    depth, normal, k, back, floor = analytic_slab()
    truth = 1 - slab_blocked_fraction(floor[0, 0], floor[0, 2], 0.5, -0.5, 0.5, -0.5, 0.5)
    under = torch.isfinite(truth) & (floor[0, 0].abs() < 0.6) & (floor[0, 2].abs() < 0.6) & (truth < 0.95)
    assert int(under.sum()) > 500

    def error(**opts):
        e = (heightfield_ao(depth, normal, k, spp=64, seed=3, **opts)[0, 0] - truth)[under]
        return float(e.abs().mean()), float(e.mean())

    for opts, limit in ((dict(back_depth=back), 0.025), (dict(thickness=0.02), 0.025), (dict(thickness=0.0), 0.0275)):
        mae, bias = error(**opts)
        assert mae <= limit and abs(bias) <= 0.0155, (opts, mae, bias)
    assert error()[1] < -0.15


def test_slab_reference_thinner_slabs_let_more_light_through_and_infinite_ones_are_the_heightfield(scene_cache):
    """Per pixel, a thinner slab blocks a subset of the rays a thicker one blocks (same seed, so the same
    rays): visibility never falls as the thickness falls. An unbounded slab is the heightfield where the
    frame has no depth edge (the corner: a crease of two planes), up to the surface between texel centres
    (tangent-plane patches here, bilinear quads there): measured mean |difference| 0.0026 at 32 rays,
    limit 1.5x. Across a depth edge they differ by design: the bilinear quads join a pillar to the floor
    behind it, the patches do not (0.038 on the pillars at 40x30)."""
    for name in ("pillars", "corner"):
        g, _ = scene_cache(name, 40, 30)
        runs = [heightfield_ao(g.depth, g.normal, g.intrinsics, radius=1.0, spp=32, seed=4, thickness=t)
                for t in (0.0, 0.05, 0.3, math.inf)]
        for thinner, thicker in zip(runs, runs[1:]):
            assert bool((thinner >= thicker - 1e-12).all()), name
        if name == "pillars":
            assert float((runs[0] - runs[-1]).mean()) > 0.01, name  # the thickness matters there
        else:
            plain = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=1.0, spp=32, seed=4)
            assert float((runs[-1] - plain).abs().mean()) <= 0.0038, name


def test_slab_reference_beyond_the_border_continues_the_border_patches():
    """The floor and wall cut by the frame (as for GTAO's off_screen above), 0.3 thick, R = 1, 32 rays:
    with off_screen="extend" the frame alone gives the banded frame's occlusion on average (each border
    patch is the plane beyond it). Measured mean difference +0.00006 (limit 1.5x, the rays differ with the
    pixel count, so single pixels differ by the noise); "empty" +0.0166, the case discriminates."""
    width, height, guard = 96, 72, 48
    depth, normal, k, k_frame = _floor_and_wall(width, height, guard)
    inner = (..., slice(guard, guard + height), slice(guard, guard + width))
    banded = heightfield_ao(depth, normal, k, radius=1.0, spp=32, seed=2, thickness=0.3)[inner]

    def bias(mode):
        v = heightfield_ao(depth[inner], normal[inner], k_frame, radius=1.0, spp=32, seed=2, thickness=0.3, off_screen=mode)
        return float((v - banded).mean())

    assert abs(bias("extend")) <= 0.00009
    assert bias("empty") >= 0.011


@pytest.mark.parametrize("radius", [math.inf, 1.0])
def test_slab_reference_skipping_changes_nothing(radius, scene_cache):
    """The skipping's bound for the slabs covers the patches' slopes and the segment from the sample
    before: visiting every sample gives the same bits (measured: identical on the shelves at 128x96)."""
    g, _ = scene_cache("table", 40, 30)
    for opts in (dict(back_depth=g.back_depth, thickness=0.1), dict(thickness=0.0, off_screen="extend")):
        fast = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=4, seed=7, return_bent_normal=True, **opts)
        every = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=4, seed=7, return_bent_normal=True,
                               skip_empty=False, **opts)
        assert torch.equal(fast[0], every[0]) and torch.equal(fast[1], every[1]), opts


def test_slab_reference_bad_thickness_names_the_argument():
    z, n, k = analytic_plane(8, 8, 60.0, 30.0, 0.0)
    with pytest.raises(InputError, match="thickness"):
        heightfield_ao(z, n, k, spp=2, thickness=-0.1)
    with pytest.raises(InputError, match="thickness"):
        heightfield_ao(z, n, k, spp=2, thickness=torch.ones(1, 1, 4, 4))
    with pytest.raises(InputError, match="back_depth"):
        heightfield_ao(z, n, k, spp=2, back_depth=torch.ones(1, 1, 8, 9))
    with pytest.raises(InputError, match="off_screen"):
        heightfield_ao(z, n, k, spp=2, off_screen="extend")  # the bilinear heightfield has no continuation


def test_the_presets_spatial_filter_keeps_an_open_plane_at_one_and_runs_once_in_a_pipeline(scene_cache):
    """A filtered preset leaves an open plane at 1 (a filter that weighted off-image or background
    texels would darken its border); the pipeline runs a preset's filter as its own spatial stage,
    once: its output equals the module's (a pipeline that also filtered inside gtao, or dropped the
    preset's filter, would differ); the filtered bent normals stay unit length."""
    from torchocc import OcclusionPipeline, PipelineConfig

    z, n, k = analytic_plane(48, 64, 60.0, 50.0, 20.0)
    for name in ("low", "high", "paper"):
        v = GTAO.preset(name)(z, n, k, frame=3).visibility
        assert float((v[z > 0] - 1).abs().max()) < 1e-6, name
    g, _ = scene_cache("spheres", 64, 48)
    for frame in (0, 1):  # both placements of the 4x4 window
        module = GTAO.preset("high", radius=1.0, bent_normals=True)(g.depth, g.normal, g.intrinsics, frame=frame,
                                                                    back_depth=g.back_depth)  # the pipeline reads the layer
        pipe = OcclusionPipeline(PipelineConfig(gtao=dict(PRESETS["high"], radius=1.0), outputs=("visibility", "bent_normal")))
        out = pipe(g, frame=frame)
        assert pipe.stages == ["gtao", "spatial"]
        assert torch.allclose(out["visibility"], module.visibility, atol=1e-6)
        assert torch.allclose(out["bent_normal"], module.bent_normal, atol=1e-5)
    valid = g.depth[:, 0] > 0
    assert torch.allclose(module.bent_normal.norm(dim=1)[valid], torch.ones(()), atol=1e-5)
    unfiltered = GTAO.preset("high", radius=1.0, spatial_filter=False)(g.depth, g.normal, g.intrinsics).visibility
    assert not torch.allclose(unfiltered, module.visibility, atol=1e-3)


PRESET_VS_FIXED = {  # measured (MAE, FLIP) of noise="none" and of the "high" preset, 128x96, 256 rays/px
    # (remeasured when "high" took plane reads: docs/gtao.md, "Plane reads")
    "spheres": ((0.0145, 0.0598), (0.0104, 0.0457)),
    "box": ((0.0294, 0.1158), (0.0217, 0.0875)),
    "table": ((0.0173, 0.0761), (0.0098, 0.0478)),
}


@needs_embree
@needs_render
@pytest.mark.parametrize("name", ["spheres", "box", "table"])
def test_the_high_preset_beats_fixed_slice_directions_against_the_mesh(name):
    """The preset's rotated slices + 4x4 filter against the same 4 x 8 with fixed directions, on the
    mesh ground truth: lower MAE and lower FLIP (the wedges of fixed directions are what FLIP sees),
    and both within 1.5x of the measured values."""
    pytest.importorskip("flip_evaluator")
    from torchocc.evaluation import load_frame
    from torchocc.metrics import error_metrics

    frame = load_frame(name, 128, 96, spp=256, seed=3)
    g, ref, mask = frame.gbuffer, frame.reference(1.0), frame.mask
    fixed = error_metrics(gtao(g.depth, g.normal, g.intrinsics, radius=1.0, slices=4, steps=8).visibility, ref, mask,
                          perceptual=True)
    preset = error_metrics(GTAO.preset("high", radius=1.0)(g.depth, g.normal, g.intrinsics).visibility, ref, mask,
                           perceptual=True)
    assert preset["mae"] < fixed["mae"] and preset["flip"] < fixed["flip"]
    (fixed_mae, fixed_flip), (preset_mae, preset_flip) = PRESET_VS_FIXED[name]
    assert preset["mae"] <= 1.5 * preset_mae and preset["flip"] <= 1.5 * preset_flip
