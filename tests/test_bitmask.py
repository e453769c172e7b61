"""The visibility-bitmask model (occlusion="bitmask"): analytic cases, the horizon model as its
infinitely thick limit, the mesh ground truth, the second depth layer and its plumbing."""

import math

import pytest
import torch
from conftest import analytic_plane, analytic_slab, needs_embree, needs_render, slab_blocked_fraction

from torchocc import InputError, gtao
from torchocc._scan import (
    Texture,
    _sector_directions_cpu,
    bent_slice,
    blended_read,
    build_texture,
    plane_read,
    read_texture,
)

THIN = ["corner", "spheres", "pillars", "stairs", "box", "table", "slats"]


# ---------------------------------------------------------------------------------- analytic
@pytest.mark.parametrize("tilt", [5, 55, 85])
@pytest.mark.parametrize("roll", [0, 130])
def test_open_plane_is_one_with_slabs_and_a_second_layer(tilt, roll):
    # 120 degree fov, as for the horizon model; a slab model must not darken an open plane either,
    # whatever its thickness or second layer. Measured: exactly 1 (up to 1e-16).
    z, n, k = analytic_plane(24, 32, 120.0, tilt, roll)
    valid = z > 0
    back = torch.where(valid, z + 0.1, z)
    for opts in (dict(object_thickness=0.05), dict(back_depth=back), dict(radius=0.8, back_depth=back),
                 dict(depth_sampling="plane", back_depth=back), dict(depth_sampling="plane", thickness_model="faces", radius=0.8)):
        opts = {"radius": math.inf, **opts}
        v = gtao(z, n, k, slices=16, steps=8, occlusion="bitmask", **opts).visibility
        assert float((1 - v[valid]).abs().max()) <= 1e-6, opts


def test_floating_slab_matches_the_form_factor():
    """A floor under a thin square slab, seen from above with the floor visible under the slab's
    near half: the closed-form point-to-rectangle form factor against GTAO at unbounded radius.
    Measured (16 slices, 64 steps): bitmask + second layer MAE 0.0114, thickness 0.02 without the
    layer 0.0193, the horizon model 0.2113 (the heightfield fills the space under the slab)."""
    depth, normal, k, back, floor = analytic_slab()
    truth = 1 - slab_blocked_fraction(floor[0, 0], floor[0, 2], 0.5, -0.5, 0.5, -0.5, 0.5)
    under = torch.isfinite(truth) & (floor[0, 0].abs() < 0.6) & (floor[0, 2].abs() < 0.6) & (truth < 0.95)
    assert int(under.sum()) > 500

    def mae(**opts):
        v = gtao(depth, normal, k, radius=math.inf, slices=16, steps=64, **opts).visibility[0, 0]
        return float((v - truth)[under].abs().mean())

    layered = mae(occlusion="bitmask", back_depth=back, object_thickness=0.2)
    slab = mae(occlusion="bitmask", object_thickness=0.02)
    assert layered <= 0.017, layered  # 1.5 x 0.0114
    assert slab <= 0.029, slab  # 1.5 x 0.0193
    assert mae(occlusion="horizon") > 10 * layered  # the case discriminates: the horizon model is far off


def test_infinite_thickness_is_the_horizon_model(scene_cache):
    """A slab whose back reaches the tangent plane is the horizon model, without quantisation; at
    infinite thickness only slabs whose camera ray passes above the tangent plane differ (there the
    slab is the more faithful heightfield). Measured at 80x60: mean |difference| 0 (corner, stairs)
    to 5.5e-5 (box), at most 1.81% of the pixels above 1e-4 (box, 0.46% with off_screen="empty":
    the floor continued beyond the border adds such slabs); bent normals within 0.0162 deg on
    average (box). Limits 1.5x those."""
    for name in THIN:
        g, _ = scene_cache(name, 80, 60)
        horizon = gtao(g.depth, g.normal, g.intrinsics, occlusion="horizon", bent_normals=True)
        bitmask = gtao(g.depth, g.normal, g.intrinsics, occlusion="bitmask", object_thickness=math.inf, bent_normals=True)
        diff = (bitmask.visibility - horizon.visibility).abs()
        assert float(diff.mean()) <= 8.3e-5, name
        assert float((diff > 1e-4).float().mean()) <= 0.027, name
        angle = torch.rad2deg(torch.acos((bitmask.bent_normal * horizon.bent_normal).sum(1).clamp(-1, 1)))
        assert float(angle.mean()) <= 0.0243, name


def test_sparse_steps_find_thin_boards_on_average(scene_cache):
    """The shelves' 3 cm boards seen nearly edge-on are a pixel or two tall at 128x96, and 16 steps
    per side step over most of them: each front that a step does hit stands for its footprint along
    its own surface (docs/bitmask.md, "A slab's footprint"), so that on average the boards occlude
    what they would if every step found them. Against the Monte Carlo of the same slabs (the second
    layer; 64 rays per pixel, a fixed seed), the "high" preset's bias. Measured with its plane reads
    +0.0215; with bilinear 1/z reads, whose blends at the boards' edges occlude less, +0.042 (64
    steps +0.027); and with each front standing for its own point only, +0.074 (64 steps +0.034).
    Limit 1.5x."""
    from torchocc import GTAO, reference

    g, _ = scene_cache("shelves", 128, 96)
    slabs = reference.heightfield_ao(g.depth, g.normal, g.intrinsics, radius=1.0, spp=64, back_depth=g.back_depth,
                                     off_screen="extend")
    v = GTAO.preset("high", radius=1.0)(g.depth, g.normal, g.intrinsics, back_depth=g.back_depth).visibility
    valid = g.depth > 0
    assert float((v - slabs)[valid].mean()) <= 0.032


def test_thinner_slabs_let_more_light_through(scene_cache):
    g, _ = scene_cache("pillars", 80, 60)
    means = [float(gtao(g.depth, g.normal, g.intrinsics, occlusion="bitmask", object_thickness=t).visibility.mean())
             for t in (0.05, 0.2, 1.0, math.inf)]
    assert means[0] > means[1] > means[2] >= means[3] - 1e-6


# ---------------------------------------------------------------------------------- mesh ground truth
@needs_embree
@needs_render
def test_bitmask_beats_the_horizon_model_on_floating_geometry():
    """Against the Embree ground truth (R = 1, 64x48, 128 rays/px). Measured MAE: pillars horizon
    0.0680, bitmask 0.0232, bitmask + second layer 0.0217; table 0.0528 / 0.0371 / 0.0462."""
    from torchocc.evaluation import load_frames

    for frame in load_frames(["pillars", "table"], 64, 48, spp=128, seed=3):
        g, ref, mask = frame.gbuffer, frame.reference(1.0), frame.mask
        err = {label: float((gtao(g.depth, g.normal, g.intrinsics, radius=1.0, **opts).visibility - ref).abs()[mask].mean())
               for label, opts in (("horizon", dict(occlusion="horizon")), ("bitmask", dict(occlusion="bitmask")),
                                   ("layered", dict(occlusion="bitmask", back_depth=g.back_depth)))}
        assert err["bitmask"] < 0.75 * err["horizon"], (frame.name, err)
        assert err["layered"] < 0.9 * err["horizon"], (frame.name, err)
        assert err["bitmask"] <= {"pillars": 0.035, "table": 0.056}[frame.name], (frame.name, err)


# ---------------------------------------------------------------------------------- pieces
def test_blended_reads_are_flagged_at_depth_edges_only():
    """A bilinear 1/z read is flagged as blended where it leaves the nearest texel's plane by more than
    BLEND_LIMIT: 40% of the way across a 20% depth step (off by 6.7% of itself), but never on a plane,
    however steep (here neighbouring rows differ by up to 30% in z), nor beside the step. A bug in
    the gradient's one-sidedness or in the texel offsets flags the plane; a missing test flags
    nothing."""
    rows = torch.arange(6, dtype=torch.float64).view(1, 1, 6, 1).expand(1, 1, 6, 8)
    steep = 1.0 / (0.5 - 0.06 * rows)
    step = torch.where(torch.arange(8).view(1, 1, 1, 8) < 4, torch.tensor(2.0, dtype=torch.float64),
                       torch.tensor(2.4, dtype=torch.float64)).expand(1, 1, 6, 8)
    cases = ((steep, (4.0, 3.4), False), (steep, (2.3, 5.6), False), (step, (4.4, 3.0), True),
             (step, (4.6, 3.0), True), (step, (2.5, 3.0), False), (step, (6.3, 2.2), False))
    for z, at, flagged in cases:
        tex = build_texture(z, z > 0, "bilinear_inv", surface=True)
        gx = torch.tensor([[at[0] * 2.0 / (tex.width - 1) - 1.0]], dtype=torch.float64).view(1, 1, 1)
        gy = torch.tensor([[at[1] * 2.0 / (tex.height - 1) - 1.0]], dtype=torch.float64).view(1, 1, 1)
        for flat in (False, True):
            grid = torch.stack([gx, gy], -1)
            iz = read_texture(tex, gx, gy, grid, False, flat)
            blend, _, _, _ = blended_read(tex, iz, gx, gy)
            assert bool(blend > 1.0) == flagged, (at, flat)  # off its planes by more than BLEND_LIMIT


def test_plane_reads_are_on_one_surface_never_between_two():
    """``depth_sampling="plane"`` reads the nearest texel's plane: on a steep plane the analytic 1/z
    at any position (to rounding, measured 1e-16), and beside a 20% depth step exactly the 1/z of
    the side whose texel is nearest, 0.5 or 1/2.4 (a bilinear read 40% of the way across gives a blend
    of the two, off both by 6.7%: the test fails for a read that interpolates). A texel without a
    surface reads none (0), the continued plane does not leak into it."""
    rows = torch.arange(6, dtype=torch.float64).view(1, 1, 6, 1).expand(1, 1, 6, 8)
    cols = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 8)
    steep = 1.0 / (0.5 - 0.06 * rows + 0.01 * cols)
    step = torch.where(cols < 4, torch.tensor(2.0, dtype=torch.float64), torch.tensor(2.4, dtype=torch.float64)).expand(1, 1, 6, 8)
    hole = step.clone()
    hole[:, :, :, 6:] = 0.0  # background
    # (framed texel coordinates: image pixel (x, y) is texel (x + 1, y + 1))
    cases = ((steep, (4.0, 3.4), 0.5 - 0.06 * 2.4 + 0.01 * 3.0), (steep, (2.3, 5.6), 0.5 - 0.06 * 4.6 + 0.01 * 1.3),
             (step, (4.4, 3.0), 0.5), (step, (4.6, 3.0), 1.0 / 2.4), (step, (6.3, 2.2), 1.0 / 2.4),
             (hole, (6.4, 2.0), 1.0 / 2.4), (hole, (6.6, 2.0), 0.0))
    for z, at, expected in cases:
        tex = build_texture(z, z > 0, "plane", surface=True)
        gx = torch.tensor([[at[0] * 2.0 / (tex.width - 1) - 1.0]], dtype=torch.float64).view(1, 1, 1)
        gy = torch.tensor([[at[1] * 2.0 / (tex.height - 1) - 1.0]], dtype=torch.float64).view(1, 1, 1)
        for flat in (False, True):
            iz = plane_read(tex, gx, gy, torch.stack([gx, gy], -1), flat)[0]
            assert abs(float(iz) - expected) < 1e-12, (at, flat, float(iz), expected)


def test_surface_gradient_is_exact_on_a_plane_and_one_sided_at_edges():
    u = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 8)
    v = torch.arange(5, dtype=torch.float64).view(1, 1, 5, 1)
    iz = 0.4 + 0.01 * u - 0.02 * v
    z = (1.0 / iz).expand(1, 1, 5, 8).clone()
    z[..., 6:] = 10.0  # a far wall to the right: the gradient left of it must stay the plane's
    tex = build_texture(z, z > 0, "bilinear_inv", surface=True)
    d_u, d_v = tex.surface[0, 1, 1:-1, 1:-1], tex.surface[0, 2, 1:-1, 1:-1]
    assert torch.allclose(d_u[:, :6], torch.full_like(d_u[:, :6], 0.01), atol=1e-12)
    assert torch.allclose(d_v[:, :6], torch.full_like(d_v[:, :6], -0.02), atol=1e-12)


@pytest.mark.parametrize("path", ["tensor ops", "kernel"])
def test_a_plane_pixel_without_neighbours_along_an_axis_gets_the_planes_gradient(path):
    """Pixels of a plane whose two neighbours along u (or v) are background, or the frame and
    background, have no difference along that axis; they take the gradient of their neighbours
    across it, which on a plane is the plane's own (exact to rounding, measured 1e-17). Without that
    they read 0 (flat), which a plane read continues above the plane (the open plane at tilt 55,
    roll 130 came out at 0.908 near its vanishing line). A pixel alone in every direction keeps 0."""
    u = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 8)
    v = torch.arange(6, dtype=torch.float64).view(1, 1, 6, 1)
    z = (1.0 / (0.4 + 0.01 * u - 0.02 * v)).expand(1, 1, 6, 8).clone()
    z[0, 0, 2, 4] = z[0, 0, 2, 6] = 0.0  # (2, 5): background left and right
    z[0, 0, 3, 0] = z[0, 0, 5, 0] = 0.0  # (4, 0): background above and below
    z[0, 0, 1:, 7] = 0.0  # (0, 7): the frame above, background below
    z[0, 0, 3, 3] = z[0, 0, 3, 5] = z[0, 0, 2, 4] = z[0, 0, 4, 4] = 0.0  # (3, 4): alone
    valid = z > 0
    if path == "kernel":
        from torchocc import _kernel
        from torchocc._kernel_texture import surface_texels

        if _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is not None:
            pytest.skip("the kernel needs the 'kernel' extra")
        k = torch.tensor([[[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
        planes = surface_texels(z, valid, k, None).permute(0, 3, 1, 2)
    else:
        planes = build_texture(z, valid, "bilinear_inv", surface=True).surface
    d_u, d_v = planes[0, 1, 1:-1, 1:-1], planes[0, 2, 1:-1, 1:-1]
    for (row, col), axis in (((2, 5), "u"), ((4, 0), "v"), ((0, 7), "v")):
        got = float((d_u if axis == "u" else d_v)[row, col])
        assert abs(got - (0.01 if axis == "u" else -0.02)) < 1e-12, (path, row, col, axis, got)
    assert float(d_u[3, 4]) == 0.0 and float(d_v[3, 4]) == 0.0


def test_sector_direction_table_sums_to_the_open_side():
    """The per-sector bent-normal integrals (bisection boundaries, closed-form antiderivatives)
    sum over a side to Algorithm 2's closed form over the open side (an independent formula)."""
    table = _sector_directions_cpu(32, "cosine")  # (G, 32, 2), + side
    gamma = torch.linspace(-math.pi / 2, math.pi / 2, table.shape[0], dtype=torch.float64)[1:-1]
    total = table[1:-1].sum(dim=1)
    # bent_slice over [h0, h1] = [0, gamma + pi/2] is the + side alone
    t0, t1 = bent_slice(torch.zeros_like(gamma), gamma + math.pi / 2, gamma)
    # bent_slice integrates with |sin| from h0 = 0, where the - side contributes nothing
    assert torch.allclose(total[:, 0], t0 - bent_slice(torch.zeros_like(gamma), torch.zeros_like(gamma), gamma)[0], atol=1e-9)
    assert torch.allclose(total[:, 1], t1 - bent_slice(torch.zeros_like(gamma), torch.zeros_like(gamma), gamma)[1], atol=1e-9)


# ---------------------------------------------------------------------------------- robustness
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs(dtype):
    z, n, k = analytic_plane(12, 16, 70.0, 35, 0, dtype=torch.float64)
    z = z.clone()
    z[:, :, 4:6, 4:8] *= 0.6
    back = torch.where(z > 0, z * 1.05, z)
    ref = gtao(z.float(), n.float(), k.float(), occlusion="bitmask", back_depth=back.float(), slices=3, steps=4)
    out = gtao(z.to(dtype), n.to(dtype), k.to(dtype), occlusion="bitmask", back_depth=back.to(dtype), slices=3, steps=4)
    assert out.visibility.dtype == dtype and torch.isfinite(out.visibility).all()
    # computed in float32 on the rounded inputs and rounded once: bit-equal to doing that by hand
    by_hand = gtao(z.to(dtype).float(), n.to(dtype).float(), k.to(dtype).float(), occlusion="bitmask",
                   back_depth=back.to(dtype).float(), slices=3, steps=4)
    assert torch.equal(out.visibility, by_hand.visibility.to(dtype))
    # against the unrounded inputs (depth rounded to 11 / 8 bits moves the slabs): measured mean
    # differences 7.6e-6 (float16) and 7.7e-5 (bfloat16), tolerances 1.5x those
    assert float((out.visibility.double() - ref.visibility.double()).abs().mean()) < {torch.float16: 1.15e-5, torch.bfloat16: 1.16e-4}[dtype]


def test_gradients_are_finite():
    z, n, k = analytic_plane(12, 16, 70.0, 35, 0, dtype=torch.float64)
    z = z.clone()
    z[:, :, 4:6, 4:8] *= 0.6
    depth = z.clone().requires_grad_(True)
    normal = n.clone().requires_grad_(True)
    back = torch.where(z > 0, z + 0.05, z)
    r = gtao(depth, normal, k, occlusion="bitmask", back_depth=back, bent_normals=True, slices=3, steps=4)
    (r.visibility.sum() + r.bent_normal.sum()).backward()
    assert torch.isfinite(depth.grad).all() and torch.isfinite(normal.grad).all()
    assert float(normal.grad.abs().max()) > 0  # the slice integral depends on the normal


def test_bad_bitmask_options_name_the_option():
    z, n, k = analytic_plane(8, 8, 60.0, 20, 0)
    with pytest.raises(InputError, match="occlusion"):
        gtao(z, n, k, occlusion="slabs")
    with pytest.raises(InputError, match="object_thickness"):
        gtao(z, n, k, occlusion="bitmask", object_thickness=-1.0)
    with pytest.raises(InputError, match="sectors"):
        gtao(z, n, k, occlusion="bitmask", sectors=63)
    with pytest.raises(InputError, match="thickness"):
        gtao(z, n, k, thickness=0.5)  # the horizon model's heuristic, and the default model is the bitmask
    with pytest.raises(InputError, match="back_depth"):
        gtao(z, n, k, occlusion="horizon", back_depth=z)  # the horizon model has no use for it
    with pytest.raises(InputError, match="back_depth"):
        gtao(z, n, k, occlusion="bitmask", back_depth=z[..., :4])
    bad = z.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="back_depth: 1 NaN"):
        gtao(z, n, k, occlusion="bitmask", back_depth=bad)


# The model's decisions are continuous (docs/bitmask.md, "Stability"): a relative depth noise of
# 1e-6, far below anything a renderer means, moved 0.64% (slats), 2.15% (table) and 1.30% (pillars)
# of the pixels by more than 0.005, by up to 0.33, while they were thresholds; measured since (at
# the default thickness 0.3 x radius): 0%, 0.013% and 0.047% (none to four pixels), by at most
# 0.0098 (about a sector of a slice). The
# limits: 0.2% of the pixels (a margin for the few flips float rounding moves from one machine to
# another, still 3x below the smallest old figure) and 0.02.
STABILITY_SHARE, STABILITY_MAX = 0.002, 0.02


def _moves_under_depth_noise(g, backend: str, layer: bool):
    """Per seed (4 draws), ``(share, largest)``: the share of the surface pixels whose visibility moves
    by more than 0.005 when the depth (and the second layer with ``layer``) is multiplied by
    ``1 + 1e-6 n``, ``n`` standard normal per pixel, and the largest move (4x8, radius 1)."""
    from torchocc import _kernel

    if backend == "kernel" and _kernel.unavailable_reason(torch.device("cpu"), torch.float32) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    valid = g.depth > 0
    opts = dict(radius=1.0, slices=4, steps=8, backend=backend)
    layers = (g.depth, g.back_depth) if layer else (g.depth,)
    base = gtao(g.depth, g.normal, g.intrinsics, back_depth=g.back_depth if layer else None, **opts).visibility
    assert (base < 0.8).any()
    moves = []
    for seed in range(4):
        noise = torch.randn(g.depth.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        noisy = [(x.double() * (1.0 + 1e-6 * noise)).float() for x in layers]
        moved = (gtao(noisy[0], g.normal, g.intrinsics, back_depth=noisy[1] if layer else None, **opts).visibility - base).abs()
        moves.append((float((moved > 0.005)[valid].double().mean()), float(moved.max())))
    return moves


@pytest.mark.parametrize("backend", ["kernel", "torch"])
def test_a_depth_change_far_below_rendering_precision_barely_moves_the_occlusion(scene_cache, backend):
    for name in ("slats", "table", "pillars"):
        for seed, (share, largest) in enumerate(_moves_under_depth_noise(scene_cache(name, 96, 72)[0], backend, False)):
            assert share <= STABILITY_SHARE, (name, seed)
            assert largest <= STABILITY_MAX, (name, seed)


# With the second layer, objects resting on the floor or a board end their slabs exactly at the
# tangent plane: a tie in the scene, which a threshold at the plane left to rounding (docs/bitmask.md,
# "Stability"). Measured at 96x72, 4x8, the same noise on both layers: with the reach margin at most
# 0.054% of the pixels (the shelves; one pixel of the box) move by more than 0.005, by at most 0.0113,
# on both paths; without it (REACH_MARGIN = 0) the box moved 0.17%, by up to 0.057. The limits: the
# share as above (0.2%), and 1.5x the measured move (0.017).
LAYER_STABILITY_MAX = 0.017


@pytest.mark.parametrize("backend", ["kernel", "torch"])
def test_slabs_ending_on_the_tangent_plane_do_not_flip_under_depth_noise(scene_cache, backend):
    for name in ("box", "shelves"):
        for seed, (share, largest) in enumerate(_moves_under_depth_noise(scene_cache(name, 96, 72)[0], backend, True)):
            assert share <= STABILITY_SHARE, (name, seed)
            assert largest <= LAYER_STABILITY_MAX, (name, seed, largest)


def test_scale_invariance_with_the_default_thickness(scene_cache):
    """The default thickness is a fraction of the radius: scaling a scene and its radius together
    keeps the bitmask's occlusion (a thickness in fixed world units would not). The model's sector
    and surface decisions are thresholds, so float rounding flips some of them, and how many
    depends on the CPU and the thread count: the bound is therefore the flicker that a relative
    depth noise of 1e-7 (seeded) causes in the same run, 1.5x its largest draw, and at least 1.5x
    the scalings' own measured figure. Measured here: the noise moves the mean by 1.4e-8 to 2.2e-6
    (3.7e-5 to 5.4e-5 while the second layer's samples still joined by depth; 1.0e-3 to 3.2e-3
    before the model's decisions were made continuous); the two scalings by 3.5e-6 and 1.1e-8 (one
    pixel of 1280 moves by more than 1e-3), on 1 and 2 threads alike; a thickness fixed in world
    units by 2.8e-3."""
    g, _ = scene_cache("table", 40, 32)

    def ao(depth, radius, back, **kw):
        return gtao(depth, g.normal, g.intrinsics, radius=radius, occlusion="bitmask", back_depth=back, **kw).visibility

    base = ao(g.depth, 1.0, g.back_depth)
    assert (base < 0.9).any()
    noise_mean, noise_frac = [], []
    for seed in range(4):
        eps = 1 + 1e-7 * torch.randn(g.depth.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        d = (ao((g.depth.double() * eps).float(), 1.0, g.back_depth) - base).abs()
        noise_mean.append(float(d.mean()))
        noise_frac.append(float((d > 1e-3).float().mean()))
    floor_mean, floor_frac = 1.5 * max(max(noise_mean), 3.5e-6), 1.5 * max(max(noise_frac), 1 / 1280)
    for scale in (1e-4, 1e6):
        diff = (ao(g.depth * scale, scale, g.back_depth * scale) - base).abs()
        assert float(diff.mean()) <= floor_mean, (scale, float(diff.mean()), noise_mean)
        assert float((diff > 1e-3).float().mean()) <= floor_frac, (scale, noise_frac)
    # a thickness fixed in world units breaks it: the same scene at 1e-4 with 0.2 units is heightfield-thin
    fixed = ao(g.depth * 1e-4, 1e-4, g.back_depth * 1e-4, object_thickness=0.2)
    assert float((fixed - base).abs().mean()) > 5 * max(noise_mean)


def test_texture_framing_reads_the_frame_beyond_the_image():
    # the interpolated image reads far negative in its frame (no surface); the surface texture is
    # framed alike, with 1/z = 0 (a point at infinity) and no gradient there
    z = torch.full((1, 1, 4, 4), 2.0)
    tex = build_texture(z, z > 0, "bilinear_inv", surface=True)
    assert isinstance(tex, Texture) and tex.image.shape == (1, 1, 6, 6) and tex.surface.shape == (1, 3, 6, 6)
    assert float(tex.image[0, 0, 0, 0]) < 0 and float(tex.image[0, 0, 1, 1]) == pytest.approx(0.5)
    assert float(tex.surface[:, :, 0].abs().max()) == 0.0 and float(tex.surface[0, 0, 1, 1]) == pytest.approx(0.5)


def test_surface_gradient_in_blocks_of_rows_is_the_whole_image_computation(monkeypatch):
    # _surface_gradient works in blocks of rows (the v gradient with one row of context on either
    # side): every block size must give the whole-image result bit for bit, the frame rows included
    # (a block edge that dropped its context row would give a one-sided difference there)
    from torchocc import _scan

    g = torch.Generator().manual_seed(3)
    z = 1.0 + torch.rand(2, 1, 23, 17, generator=g, dtype=torch.float64)
    z[:, :, 5:9, 4:11] += 3.0  # depth edges inside and across block boundaries
    z[0, 0, 12, :] = float("inf")  # a background row
    valid = torch.isfinite(z)
    iz = torch.where(valid, 1.0 / z, 0.0)
    whole = [_scan._gradient_block(iz, valid, dim) for dim in (3, 2)]
    for rows in (1, 2, 5, 22):
        monkeypatch.setattr(_scan, "_GRADIENT_BLOCK", rows * 17 * 2)
        for dim, expected in zip((3, 2), whole):
            assert torch.equal(_scan._surface_gradient(iz, valid, dim), expected), (rows, dim)


@pytest.mark.parametrize("mode", ["bilinear_inv", "bilinear"])
def test_the_kernel_layout_is_the_same_texture_without_copies(mode):
    # build_texture(for_kernel=True): the same planes as the torch path's, stored texel by texel so
    # that the kernel's texel view is the buffer itself (no 133 MB copy at 4K); in bilinear_inv the
    # kernel reads 1/z from the planes, so there is no separate image, and far_below is the value
    # the image holds off the surfaces
    from torchocc._kernel import _texels

    g = torch.Generator().manual_seed(4)
    z = 1.0 + torch.rand(2, 1, 9, 13, generator=g)
    z[1, 0, 2:4, 3:6] = 0.0  # background
    valid = z > 0
    for thickness in (None, lambda plane: plane.fill_(0.25)):
        plain = build_texture(z, valid, mode, surface=True, thickness=thickness)
        lean = build_texture(z, valid, mode, surface=True, thickness=thickness, for_kernel=True)
        assert torch.equal(plain.surface, lean.surface)
        texels = _texels(lean.surface)
        assert texels.data_ptr() == lean.surface.data_ptr() and texels.shape == (2, 11, 15, 4)
        assert torch.equal(texels[..., :plain.surface.shape[1]], plain.surface.permute(0, 2, 3, 1))
        assert torch.equal(_texels(plain.surface), texels)  # the copying path gives the same layout
        if mode == "bilinear_inv":
            assert lean.image is None
            off = plain.image[:, :, 0, 0].reshape(-1)  # the frame
            assert torch.equal(lean.far_below.reshape(-1), off) and bool((off < 0).all())
        else:
            assert torch.equal(plain.image, lean.image)
