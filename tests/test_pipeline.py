import math

import pytest
import torch
from conftest import analytic_plane

import torchocc
from torchocc import GBuffer, OcclusionPipeline, PipelineConfig, TemporalAccumulator, camera
from torchocc.resample import depth_aware_upsample, downsample_gbuffer_tensors, tile_filter


def _plane_gbuffer(h=24, w=32, tilt=30, pose=None, albedo=True):
    z, n, k = analytic_plane(h, w, 70.0, tilt, 10, dtype=torch.float32)
    return GBuffer(depth=z, normal=n, intrinsics=k,
                   albedo=torch.full((1, 3, h, w), 0.5) if albedo else None,
                   world_from_view=torch.eye(4)[None] if pose is None else pose)


def _box_over_plane(shift_x=0.0, h=32, w=40):
    """Fronto-parallel plane at z=5 with a square occluder at z=2; camera moved by shift_x."""
    k = camera.intrinsics_from_fov(math.radians(60), w, h)[None]
    rays = camera.pixel_rays(k, h, w)
    # camera at (shift_x, 0, 0): a point X seen at pixel p has X = C + rays * z
    z = torch.full((1, 1, h, w), 5.0)
    x = rays[:, 0:1] * 2.0 + shift_x
    y = rays[:, 1:2] * 2.0
    box = (x.abs() < 0.4) & (y.abs() < 0.4)
    z = torch.where(box, torch.full_like(z, 2.0), z)
    n = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, h, w).contiguous()
    pose = torch.eye(4)[None].clone()
    pose[0, 0, 3] = shift_x
    return GBuffer(depth=z, normal=n, intrinsics=k, world_from_view=pose), box


def test_static_camera_converges_to_the_96_direction_average(scene_cache):
    g, _ = scene_cache("corner", 40, 32)
    g = g.replace(albedo=None)
    cfg = PipelineConfig(gtao=dict(slices=1, steps=6, noise="paper", radius=1.0), temporal=True, temporal_max_frames=24,
                         outputs=("visibility",))
    pipe = OcclusionPipeline(cfg)
    for f in range(24):
        out = pipe(g, frame=f)
    # the pipeline's default model (the bitmask) reads the G-buffer's second depth layer
    mean = sum(torchocc.gtao(g.depth, g.normal, g.intrinsics, slices=1, steps=6, noise="paper", radius=1.0, frame=f,
                             clamp=False, back_depth=g.back_depth).visibility for f in range(24)) / 24
    assert torch.allclose(out["visibility"], mean.clamp(0, 1), atol=1e-5)
    # with the 4x4 filter the 16 x 6 directions approach a many-slice estimate
    spatial = OcclusionPipeline(cfg.replace(spatial=True))
    for f in range(24):
        out = spatial(g, frame=f)
    dense = torchocc.gtao(g.depth, g.normal, g.intrinsics, slices=48, steps=6, radius=1.0, back_depth=g.back_depth).visibility
    valid = g.depth > 0
    assert float((out["visibility"] - dense).abs()[valid].mean()) < 0.02
    assert spatial.stages == ["gtao", "spatial", "temporal"]


def test_disocclusion_is_rejected_not_smeared():
    first, _ = _box_over_plane(0.0)
    second, _ = _box_over_plane(0.25)
    acc = TemporalAccumulator(max_frames=8)
    acc(torch.zeros(1, 1, 32, 40), first.depth, first.intrinsics, first.world_from_view)
    out = acc(torch.ones(1, 1, 32, 40), second.depth, second.intrinsics, second.world_from_view)
    # background points of the second frame that sat behind the box in the first (analytic)
    k = first.intrinsics
    rays = camera.pixel_rays(k, 32, 40)
    world_x = rays[:, 0:1] * 5.0 + 0.25
    world_y = rays[:, 1:2] * 5.0
    seen_from_first_x = world_x / 5.0 * 2.0  # where the ray from camera 1 crosses the box plane
    seen_from_first_y = world_y / 5.0 * 2.0
    hidden_before = (seen_from_first_x.abs() < 0.4) & (seen_from_first_y.abs() < 0.4) & (second.depth > 4)
    assert hidden_before.sum() > 10
    assert torch.equal(out[hidden_before], torch.ones_like(out[hidden_before]))  # restarted, not blended
    assert torch.equal(acc.count[hidden_before], torch.ones_like(acc.count[hidden_before]))
    near_edge = torch.nn.functional.max_pool2d(hidden_before.float(), 5, 1, 2) > 0  # silhouette texels of frame 1
    stable = (second.depth > 4) & ~near_edge
    interior = torch.zeros_like(stable)
    interior[..., 3:-3, 3:-6] = True
    blended = stable & interior
    assert torch.allclose(out[blended], torch.full_like(out[blended], 0.5))


def test_history_read_beside_a_depth_edge_takes_the_points_own_surface():
    # previous frame: the background (z = 5) holds 1, the box (z = 2) holds 0; the camera then moves
    # by a fraction of a pixel, so that background points beside the box's silhouette land between
    # a box texel and a background texel of the previous image
    first, box = _box_over_plane(0.0)
    second, _ = _box_over_plane(0.013)
    values = (~box).to(torch.float32)
    warped, valid, (u, v) = torchocc.temporal.warp_previous(values, first.depth, first.world_from_view, first.intrinsics,
                                                           second.depth, second.intrinsics, second.world_from_view)
    background = second.depth > 4
    # a plain bilinear read of the previous values at the same coordinates: where it is strictly
    # between 0 and 1 the read straddles the edge
    from kornia.geometry.transform import remap
    plain = remap(values, u[:, 0], v[:, 0], mode="bilinear", padding_mode="border", align_corners=True)
    straddles = (plain > 1e-3) & (plain < 1 - 1e-3)
    beside = background & valid & straddles
    assert beside.sum() >= 10  # such points exist, and they keep their history
    assert torch.equal(warped[background & valid], torch.ones_like(warped[background & valid]))
    on_box = ~background & valid
    assert on_box.sum() > 10 and torch.equal(warped[on_box], torch.zeros_like(warped[on_box]))


def test_history_read_on_one_surface_is_the_bilinear_read():
    # a slanted plane with a smooth ramp of values; a small camera move: every texel around a
    # reprojected point lies on the plane, so the read is kornia's bilinear remap of the same
    # coordinates (float64: the two agree to rounding). The plane is steep enough that its depth
    # changes by more than the 2% tolerance from one texel to the next: a test of each texel's
    # depth against the point's alone would drop the farther texels here
    g = _plane_gbuffer(tilt=30)
    z = g.depth.double()
    k = g.intrinsics.double()
    pose = torch.eye(4, dtype=torch.float64)[None]
    moved = pose.clone()
    moved[0, :3, 3] = torch.tensor([0.021, -0.013, 0.0])
    h, w = z.shape[-2:]
    ramp = (torch.arange(w, dtype=torch.float64).view(1, 1, 1, w) * 0.03
            + torch.arange(h, dtype=torch.float64).view(1, 1, h, 1) * 0.02).expand(1, 2, h, w).contiguous()
    ramp[:, 1] = ramp[:, 1] ** 2  # a second channel, not linear in the texel coordinates
    warped, valid, (u, v) = torchocc.temporal.warp_previous(ramp, z, pose, k, z, k, moved)
    from kornia.geometry.transform import remap
    plain = remap(ramp, u[:, 0], v[:, 0], mode="bilinear", padding_mode="border", align_corners=True)
    interior = valid & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    assert interior.sum() > 0.8 * h * w
    assert float((warped - plain).abs()[interior.expand_as(warped)].max()) < 1e-12


def _painted_wall(yaw_deg: float, h=48, w=64):
    """A flat wall at world z = 5 whose normal map turns by 60 degrees at world x = 0 (a crease the
    depth does not show, as a normal map paints one), seen by a camera at the origin turned by
    ``yaw_deg`` about the vertical: (depth, view-space normals, intrinsics, pose, world x)."""
    k = camera.intrinsics_from_fov(math.radians(60), w, h, dtype=torch.float64)[None]
    a = math.radians(yaw_deg)
    rot = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)[None].clone()
    pose[0, :3, :3] = rot
    rays = camera.pixel_rays(k, h, w)  # (1,3,H,W), z = 1
    world = torch.einsum("ij,bjhw->bihw", rot, rays)
    depth = 5.0 / world[:, 2:3]  # the ray's length to z = 5 in units of its view z (which is 1)
    x = world[:, 0:1] * depth
    t = math.radians(30)
    left = torch.tensor([-math.sin(t), 0.0, -math.cos(t)], dtype=torch.float64)
    right = torch.tensor([math.sin(t), 0.0, -math.cos(t)], dtype=torch.float64)
    n_world = torch.where(x < 0, left.view(1, 3, 1, 1), right.view(1, 3, 1, 1))
    return depth, torch.einsum("ji,bjhw->bihw", rot, n_world), k, pose, x


def test_history_read_keeps_to_its_face_of_a_crease_the_depth_does_not_show():
    # the previous frame holds 0 on the left face and 1 on the right; the camera then turns by 4
    # degrees. With the normals (turned into one frame by the poses: at a tolerance of 3 degrees the
    # texels of the point's own face would not count without that), every valid pixel of the right
    # face reads 1 exactly; by depth alone the points beside the crease blend the left face in.
    z0, n0, k, pose0, x0 = _painted_wall(0.0)
    z1, n1, _, pose1, x1 = _painted_wall(4.0)
    values = (x0 >= 0).to(torch.float64)
    warp = torchocc.temporal.warp_previous
    with_normals, valid, _ = warp(values, z0, pose0, k, z1, k, pose1, 0.02, None, n0, n1, 3.0)
    depth_only, valid_d, _ = warp(values, z0, pose0, k, z1, k, pose1, 0.02)
    right = (x1 >= 0) & valid
    assert right.sum() > 100 and torch.equal(with_normals[right], torch.ones_like(with_normals[right]))
    left = (x1 < 0) & valid
    assert left.sum() > 100 and torch.equal(with_normals[left], torch.zeros_like(with_normals[left]))
    blended = valid_d & (depth_only > 1e-6) & (depth_only < 1 - 1e-6)
    assert blended.sum() >= 10  # the crease is invisible to the depth test


def test_a_checkpoint_without_normals_restores_and_the_next_frame_tests_depth_only():
    g = _plane_gbuffer()
    acc = TemporalAccumulator(max_frames=4)
    acc(torch.full((1, 1, 24, 32), 0.2), g.depth, g.intrinsics, g.world_from_view, normal=g.normal)
    state = acc.lane_state(0)
    assert "normal" in state
    del state["normal"]  # as written before the accumulator kept normals
    restored = TemporalAccumulator(max_frames=4)
    restored.load_lane_state(0, 1, state)
    assert restored.normal is None
    out = restored(torch.full((1, 1, 24, 32), 0.6), g.depth, g.intrinsics, g.world_from_view, normal=g.normal)
    assert torch.allclose(out, torch.full_like(out, 0.4))  # the history carried on
    assert restored.normal is not None


def test_accumulator_state_survives_to_and_reset():
    g = _plane_gbuffer()
    acc = TemporalAccumulator(max_frames=4)
    acc(torch.full((1, 1, 24, 32), 0.2), g.depth, g.intrinsics, g.world_from_view)
    acc = acc.to(torch.float64)
    assert acc.history.dtype == torch.float64 and acc.pose.dtype == torch.float64
    out = acc(torch.full((1, 1, 24, 32), 0.6, dtype=torch.float64), g.depth.double(), g.intrinsics.double(),
              g.world_from_view.double())
    assert torch.allclose(out, torch.full_like(out, 0.4))  # (0.2 + 0.6) / 2: history carried through .to()
    for _ in range(10):
        out = acc(torch.full((1, 1, 24, 32), 1.0, dtype=torch.float64), g.depth.double(), g.intrinsics.double(),
                  g.world_from_view.double())
    assert float(acc.count.max()) == 4  # capped running average
    acc.reset()
    assert not acc.has_history
    out = acc(torch.full((1, 1, 24, 32), 0.3, dtype=torch.float64), g.depth.double(), g.intrinsics.double(),
              g.world_from_view.double())
    assert torch.allclose(out, torch.full_like(out, 0.3))


def test_each_batch_element_is_its_own_sequence_and_cuts_reset():
    g = _plane_gbuffer()
    two = GBuffer.stack([g, g])
    acc = TemporalAccumulator(max_frames=8, cut_rotation_deg=20)
    acc(torch.zeros(2, 1, 24, 32), two.depth, two.intrinsics, two.world_from_view)
    pose = two.world_from_view.clone()
    rot = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degree turn of element 1: a cut
    pose[1, :3, :3] = rot
    out = acc(torch.ones(2, 1, 24, 32), two.depth, two.intrinsics, pose)
    assert torch.allclose(out[0], torch.full_like(out[0], 0.5))
    assert torch.equal(out[1], torch.ones_like(out[1]))
    with pytest.raises(ValueError, match="world_from_view"):
        acc(torch.ones(2, 1, 24, 32), two.depth, two.intrinsics, None)


def test_size_change_resets_history():
    acc = TemporalAccumulator()
    g = _plane_gbuffer()
    acc(torch.zeros(1, 1, 24, 32), g.depth, g.intrinsics, g.world_from_view)
    small = _plane_gbuffer(12, 16)
    out = acc(torch.ones(1, 1, 12, 16), small.depth, small.intrinsics, small.world_from_view)
    assert torch.equal(out, torch.ones_like(out))


def test_stages_follow_config_and_scene():
    g = _plane_gbuffer()
    pipe = OcclusionPipeline(PipelineConfig.paper())
    out = pipe(g)
    assert pipe.stages == ["downsample", "gtao", "spatial", "temporal", "upsample", "multibounce"]
    assert set(out) == {"visibility", "multibounce"}
    pipe = OcclusionPipeline(PipelineConfig.paper())
    out = pipe(g.replace(albedo=None, world_from_view=None))
    assert pipe.stages == ["downsample", "gtao", "spatial", "upsample"]
    assert set(out) == {"visibility"}
    with pytest.raises(ValueError, match="no world_from_view"):
        OcclusionPipeline(PipelineConfig.paper(temporal_required=True))(g.replace(world_from_view=None))
    pipe = OcclusionPipeline(PipelineConfig(outputs=("visibility", "bent_normal")))
    out = pipe(g)
    assert pipe.stages == ["gtao", "spatial"] and out["bent_normal"].shape == (1, 3, 24, 32)
    assert torch.allclose(out["bent_normal"].norm(dim=1), torch.ones(1, 24, 32), atol=1e-5)


def test_open_plane_through_the_paper_pipeline_is_one():
    g = _plane_gbuffer(32, 40)
    pipe = OcclusionPipeline(PipelineConfig.paper())
    for f in range(3):
        out = pipe(g, frame=f)
    assert torch.allclose(out["visibility"], torch.ones_like(out["visibility"]), atol=1e-5)
    assert torch.allclose(out["multibounce"], torch.ones(1, 3, 32, 40), atol=1e-3)


@pytest.mark.parametrize("mode", ["nearest", "mean_inv", "min", "max"])
def test_downsample_keeps_planes_on_the_plane(mode):
    z, n, k = analytic_plane(24, 32, 70.0, 40, 0, dtype=torch.float64)
    d, nl, kl = downsample_gbuffer_tensors(z, n, k, 2, mode)
    assert d.shape == (1, 1, 12, 16) and nl.shape == (1, 3, 12, 16)
    pts = camera.unproject(d, kl)
    plane_n = n[0, :, 0, 0]
    offset = torch.einsum("i,bihw->bhw", plane_n, pts) - plane_n[2] * 3.0
    if mode in ("nearest", "mean_inv"):
        assert float(offset.abs().max()) < 1e-9  # exact: the texel's own position / 1/z affine on planes
    else:
        # min/max put a texel at the block centre: off the plane by up to half a full-res pixel
        assert float((offset.abs() / d[:, 0]).max()) < 0.05


def _window_mean(values, level, y, x, size, shift):
    """Mean of ``values`` over the pixels of the ``size x size`` window at ``(y, x)`` (starting
    ``size//2 - shift`` up and left) that lie in the image and share the pixel's depth level."""
    h, w = values.shape
    lo = size // 2 - shift
    picked = [values[j, i] for j in range(y - lo, y - lo + size) for i in range(x - lo, x - lo + size)
              if 0 <= j < h and 0 <= i < w and level[j, i] == level[y, x]]
    return sum(picked) / len(picked)


def _filter_backends():
    from torchocc import _kernel

    ok = _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is None
    return ["torch", pytest.param("kernel", marks=pytest.mark.skipif(not ok, reason="the kernel needs the 'kernel' extra"))]


@pytest.mark.parametrize("backend", _filter_backends())
def test_tile_filter_window_placement_shift_and_depth_edges(backend):
    """Against a per-pixel loop: on a fronto-parallel plane every in-image pixel of the window weighs 1,
    across a depth step (2 vs 4, 50 depth sigmas) none does, so the filter is the window's mean over
    the pixel's own side. Checks the window's placement, its alternation (``shift``, also one per batch
    element) and the image border; a wrong offset or a window that did not move would fail. On the
    torch path and in the kernel."""
    torch.manual_seed(0)
    h, w, size = 9, 11, 4
    level = (torch.arange(w) >= 6).long().view(1, w).expand(h, w)
    depth = (2.0 + 2.0 * level).to(torch.float64).view(1, 1, h, w).expand(2, 1, h, w).contiguous()
    normal = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).expand(2, 3, h, w)
    values = torch.rand(2, 1, h, w, dtype=torch.float64)
    per_batch = tile_filter(values, depth, normal, size=size, shift=torch.tensor([0, 1]), backend=backend)
    for shift in (0, 1):
        out = tile_filter(values, depth, normal, size=size, shift=shift, backend=backend)
        for bi in range(2):
            expected = torch.tensor([[_window_mean(values[bi, 0], level, y, x, size, shift) for x in range(w)]
                                     for y in range(h)], dtype=torch.float64)
            assert torch.allclose(out[bi, 0], expected, atol=1e-12), (shift, bi)
        assert torch.equal(per_batch[shift], out[shift])
    assert not torch.allclose(tile_filter(values, depth, normal, shift=0, backend=backend),
                              tile_filter(values, depth, normal, shift=1, backend=backend))


def test_tile_filter_in_blocks_of_rows_is_the_whole_image_filter(monkeypatch):
    """tile_filter works in blocks of rows, each with the window's rows above and below: every block
    size (down to one row, fewer than the window's context) gives the one-block result bit for bit,
    for both window placements and with several channels; a block that lost its context rows would
    filter its edge rows as if they were the image's border. (The torch path: the kernel filters the
    whole image at once.)"""
    from torchocc import resample

    g = torch.Generator().manual_seed(1)
    h, w = 13, 10
    depth = 2.0 + torch.rand(2, 1, h, w, generator=g, dtype=torch.float64)
    depth[:, :, 4:7] += 3.0
    depth[1, 0, 9, 2:5] = float("inf")  # background
    normal = torch.nn.functional.normalize(torch.randn(2, 3, h, w, generator=g, dtype=torch.float64) + torch.tensor(
        [0.0, 0.0, -3.0], dtype=torch.float64).view(1, 3, 1, 1), dim=1)
    values = torch.rand(2, 3, h, w, generator=g, dtype=torch.float64)
    for shift in (0, 1):
        whole = tile_filter(values, depth, normal, shift=shift, backend="torch")
        for rows in (1, 2, 3, 12):
            monkeypatch.setattr(resample, "_FILTER_BLOCK", rows * 2 * w)
            assert torch.equal(tile_filter(values, depth, normal, shift=shift, backend="torch"), whole), (shift, rows)
        monkeypatch.undo()


def test_upsample_restores_depth_edges():
    g, box = _box_over_plane()
    values = torch.where(box, torch.zeros(1, 1, 32, 40), torch.ones(1, 1, 32, 40))
    low_d, _, _ = downsample_gbuffer_tensors(g.depth, g.normal, g.intrinsics, 2, "nearest")
    low_v = torch.where(low_d < 3, torch.zeros_like(low_d), torch.ones_like(low_d))
    up = depth_aware_upsample(low_v, low_d, g.depth, 2)
    # measured mean error 0 (every full-resolution pixel finds a low-resolution one at its depth);
    # a plain bilinear upsample bleeds across the box's edge (mean error 0.018)
    assert float((up - values).abs().mean()) < 0.01
