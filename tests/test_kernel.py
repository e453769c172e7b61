"""The scan kernel (backend="kernel", Dr.Jit) against the torch path it must reproduce, on every
built-in scene and both occlusion models, and the backend option's choices (docs/kernel.md).

The two paths compute the same formulas in a different order (the kernel per pixel, with fused
multiply-adds; the torch path per tensor op), so in float64 they agree to rounding, and in float32
the horizon model agrees to a few 1e-5 while the bitmask's sector and surface decisions, being
thresholds, flip on some pixels (the figures are measured by this file's float32 test and stated
there)."""

from __future__ import annotations

import importlib
import math
import warnings

import pytest
import torch
from conftest import analytic_plane, needs_render, render_cached

import torchocc
from torchocc import _kernel, scenes

pytestmark = pytest.mark.skipif(_kernel.unavailable_reason(torch.device("cpu"), torch.float32) is not None,
                                reason="the kernel needs the 'kernel' extra (drjit with an LLVM library)")
gtao_module = importlib.import_module("torchocc.gtao")

SIZE = (96, 72)
# every option the kernel implements, in as few configurations as exercise each branch
HORIZON_CASES = [
    dict(occlusion="horizon", bent_normals=True, return_slices=True),  # the defaults: bilinear 1/z, linear falloff
    dict(occlusion="horizon", noise="paper", depth_sampling="nearest", falloff=0.0, weighting="uniform", bent_normals=True),
    dict(occlusion="horizon", depth_sampling="bilinear", falloff_shape="smooth", thickness=0.5, step_power=2.0, return_slices=True,
         incidence_slice=True),
    dict(occlusion="horizon", radius=math.inf, steps=6, step_power=1.3),  # a general power (dr.power)
    dict(occlusion="horizon", steps="all", radius=0.4, slices=2),
    # plane reads: the surface texture read at its nearest texel, for the horizon model too
    dict(occlusion="horizon", depth_sampling="plane", bent_normals=True, noise="r2"),
]
BITMASK_CASES = [
    dict(occlusion="bitmask", bent_normals=True, return_slices=True, incidence_slice=True, noise="r2", step_power=1.5),
    dict(occlusion="bitmask", depth_sampling="nearest", weighting="uniform", bent_normals=True, sectors=62),
    dict(occlusion="bitmask", depth_sampling="bilinear", object_thickness=math.inf, return_slices=True),
    dict(occlusion="bitmask", steps="all", radius=0.4, slices=2, step_power=2.0),
    # the constant slab (no thickness plane); a power of 2.5 takes _power's square-and-multiply and its root
    dict(occlusion="bitmask", thickness_model="constant", bent_normals=True, step_power=2.5),
    # the faces' thickness, which the tensor ops write into the kernel's texels
    dict(occlusion="bitmask", thickness_model="faces", steps=24),
    # the high preset's reads and thickness: plane reads, the faces without the silhouette bound
    dict(occlusion="bitmask", depth_sampling="plane", thickness_model="faces", silhouette_slope=math.inf, noise="r2",
         bent_normals=True, return_slices=True, incidence_slice=True),
]


def _scene_names() -> list[str]:
    return scenes.names()  # the procedural scenes, and the test meshes where the folder is present


def _both(gb, dtype, back: bool, **options):
    depth, normal, k = gb.depth.to(dtype), gb.normal.to(dtype), gb.intrinsics.to(dtype)
    back_depth = gb.back_depth.to(dtype) if back and gb.back_depth is not None else None
    ref = torchocc.gtao(depth, normal, k, back_depth=back_depth, backend="torch", **options)
    out = torchocc.gtao(depth, normal, k, back_depth=back_depth, backend="kernel", **options)
    return ref, out


def _differences(ref, out) -> dict:
    """The largest difference of each output, and the share of pixels whose visibility differs by more than 1e-4."""
    diff = (ref.visibility - out.visibility).abs()
    figures = {"visibility": float(diff.max()), "mean": float(diff.mean()), "flipped": float((diff > 1e-4).double().mean())}
    if ref.bent_normal is not None:
        figures["bent_normal"] = float((ref.bent_normal - out.bent_normal).abs().max())
    if ref.slices is not None:
        s, t = ref.slices, out.slices
        figures["horizon"] = float((s.horizon - t.horizon).abs().max())
        figures["tangent"] = float((s.tangent - t.tangent).abs().max())
        if s.sectors is not None:
            figures["sectors"] = float((s.sectors != t.sectors).double().mean())
        if s.incidence_horizon is not None:
            figures["incidence"] = float((s.incidence_horizon - t.incidence_horizon).abs().max())
    return figures


# float64: the paths differ by rounding, which a few configurations amplify. Measured worst over
# every built-in scene and case (scripts/kernel_equality.py has the float32 figures): 2.3e-7 of
# visibility with radius=inf, where a slice along a screen axis divides by a direction component
# of ~1e-17 whose sign decides the side it searches; 9.5e-11 of the horizon measure and 1.3e-5 of
# the incidence slice's (acos near 1 amplifies rounding, and the incidence plane is ill-defined
# where N ~ V); the rest is rounding: <= 3.5e-13 (bent normal), 6.2e-13 (tangent), 7.5e-13
# (bitmask horizon). Limits: 1.5x the amplified figures; 1e-9 for the pure rounding figures (another
# CPU's fused multiply-adds and math library move them by orders, not by 1.5x). A formula or index
# error is >= 1e-4 (one texel or one sector of one slice); a float64 sector flip was not measured
# and the test allows none.
F64_LIMITS = {"visibility": 3.5e-7, "horizon": 1.5e-10, "incidence": 2e-5, "bent_normal": 1e-9, "tangent": 1e-9}
# the full sweep (14 scenes x 13 cases x two paths, ~4 min) is marked slow; these three scenes
# (thin slats, tall pillars, a floating table top) run by default
QUICK_SCENES = ("slats", "pillars", "table")


def _float64_sweep(name: str) -> None:
    gb, _ = render_cached(name, *SIZE)
    for back in (False, True):
        for options in HORIZON_CASES + BITMASK_CASES:
            if back and options.get("occlusion") != "bitmask":
                continue
            ref, out = _both(gb, torch.float64, back, **options)
            figures = _differences(ref, out)
            where = f"{name}, back layer {back}, {options}: {figures}"
            for key, limit in F64_LIMITS.items():
                if key in figures:
                    assert figures[key] < limit, where
            if "sectors" in figures:
                assert figures["sectors"] == 0.0, where


@needs_render
@pytest.mark.parametrize("name", QUICK_SCENES)
def test_kernel_equals_the_torch_path_in_float64(name):
    _float64_sweep(name)


@pytest.mark.slow
@needs_render
@pytest.mark.parametrize("name", [n for n in _scene_names() if n not in QUICK_SCENES])
def test_kernel_equals_the_torch_path_in_float64_on_every_scene(name):
    _float64_sweep(name)


# float32, horizon model: measured worst over every built-in scene at 96x72: mean difference
# 2.6e-7, max 1.3e-4 (bilinear reads at a depth edge, where a 1e-7 change of the position moves
# the read across the edge). The bar is a mean of 1e-5; the max limit is 1.5x.
F32_HORIZON_MEAN, F32_HORIZON_MAX = 1e-5, 2e-4
# float32, bitmask: a sector boundary flips on some pixels, and the continuous decisions (joins,
# blends, reaching the tangent plane) pass float32 rounding on (scripts/kernel_equality.py).
# Measured worst share of pixels off by more than 1e-4: one pixel of the 6912 (0.014%; the teapot,
# the box and the slats), by at most 0.0048 (about one sector of one side at 4 slices). Before slabs
# reached the tangent plane within a margin (_scan.REACH_MARGIN) the ties of the scenes themselves
# (back faces resting on the floor) flipped 6.6% of the pixels, by up to 0.056. Since samples beyond
# the border continue its surfaces (off_screen="extend"), one border pixel of the corner with the
# second layer flips one sector of a wide half slice, by 0.0092: the torch path clamps those reads a
# few ulps beyond the border (_scan.onto_image), the kernel onto it exactly. The share's limit is
# the bar, 0.1% (seven pixels: 1.5x the one measured pixel would fail on the next one that
# rounding flips on another machine); the size's limit is 1.5x the measured 0.0092.
F32_BITMASK_FLIPPED, F32_BITMASK_MAX = 0.001, 0.014
# float32, horizon model with plane reads (the "high" preset's): the kernel reads packed texels, the
# gradient relative to 1/z in half precision (docs/kernel.md, "Packed texels"). Measured worst over
# every built-in scene at 96x72 (scripts/kernel_equality.py, "float32 horizon, plane reads"): mean
# 3.2e-6 (the shelves), max 2.3e-4 (the pillars); with the texels unpacked 7.6e-8 and 2.5e-5 (a
# development run, before the switch that unpacked them was removed). Limits: the mean
# bar, 1e-5, and 1.5x the max.
F32_PACKED_MEAN, F32_PACKED_MAX = 1e-5, 3.5e-4


@needs_render
@pytest.mark.parametrize("name", _scene_names())
def test_kernel_matches_the_torch_path_in_float32(name):
    gb, _ = render_cached(name, *SIZE)
    for options in (dict(occlusion="horizon", bent_normals=True), dict(occlusion="bitmask", bent_normals=True),
                    dict(occlusion="horizon", depth_sampling="plane", bent_normals=True)):
        for back in (False, True) if options.get("occlusion") == "bitmask" else (False,):
            ref, out = _both(gb, torch.float32, back, **options)
            figures = _differences(ref, out)
            where = f"{name}, back layer {back}, {options}: {figures}"
            if options.get("occlusion") == "bitmask":
                assert figures["flipped"] <= F32_BITMASK_FLIPPED and figures["visibility"] <= F32_BITMASK_MAX, where
            elif options.get("depth_sampling") == "plane":
                assert figures["mean"] <= F32_PACKED_MEAN and figures["visibility"] <= F32_PACKED_MAX, where
            else:
                assert figures["mean"] <= F32_HORIZON_MEAN and figures["visibility"] <= F32_HORIZON_MAX, where


def _plane(h=24, w=32, dtype=torch.float32):
    """A fronto-parallel plane at z = 3 (conftest.analytic_plane) in ``dtype``."""
    return tuple(x.to(dtype) for x in analytic_plane(h, w, math.degrees(1.0), 0.0))


def test_backend_choice(monkeypatch):
    """'torch' never runs the kernel; 'auto' and 'kernel' do; inputs that require grad and
    compile=True run the torch path (the gradient exists)."""
    calls = []
    real = _kernel.scan_image
    monkeypatch.setattr(_kernel, "scan_image", lambda *a, **k: calls.append(1) or real(*a, **k))
    depth, normal, k = _plane()
    torchocc.gtao(depth, normal, k, backend="torch")
    assert calls == []
    torchocc.gtao(depth, normal, k)  # the default is auto
    torchocc.gtao(depth, normal, k, backend="kernel")
    assert len(calls) == 2
    d = depth.clone().requires_grad_(True)
    out = torchocc.gtao(d, normal, k, backend="kernel", radius=0.5)
    assert len(calls) == 2
    out.visibility.sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all()


def test_backend_falls_back_with_one_warning_or_refuses(monkeypatch):
    depth, normal, k = _plane()
    monkeypatch.setattr(_kernel, "unavailable_reason", lambda device, dtype: "drjit does not import (test)")
    monkeypatch.setattr(_kernel, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="drjit does not import"):
        first = torchocc.gtao(depth, normal, k)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process and reason
        second = torchocc.gtao(depth, normal, k)
    assert torch.equal(first.visibility, second.visibility)
    with pytest.raises(torchocc.InputError, match="backend='kernel' cannot run here: drjit does not import"):
        torchocc.gtao(depth, normal, k, backend="kernel")


def test_unsupported_dtype_and_device_are_named():
    assert "float16" in _kernel.unavailable_reason(torch.device("cpu"), torch.float16)
    assert "meta" in _kernel.unavailable_reason(torch.device("meta"), torch.float32)


def test_open_plane_is_one_in_the_kernel():
    depth, normal, k = _plane(dtype=torch.float64)
    for options in ({}, dict(occlusion="bitmask"), dict(occlusion="bitmask", object_thickness=0.01, bent_normals=True)):
        out = torchocc.gtao(depth, normal, k, backend="kernel", **options)
        assert float((out.visibility - 1).abs().max()) < 1e-12, options


def test_a_second_resolution_compiles_nothing():
    """The image size and the float options are kernel parameters: another resolution or radius
    reuses the compiled kernel (Dr.Jit's kernel history records a cache hit)."""
    dr = _kernel._drjit()
    torchocc.gtao(*_plane(24, 32), backend="kernel", radius=0.7)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()  # clears it
        torchocc.gtao(*_plane(40, 56), backend="kernel", radius=0.3)
        history = [e for e in dr.kernel_history() if e["type"] == dr.KernelType.JIT]
    assert history and all(e["cache_hit"] for e in history), history


@needs_render
def test_batches_and_broadcast_noise():
    """A batch of two different frames gives each frame's own result (per-batch intrinsics and
    noise indices), with the temporal noise per batch element."""
    gb, _ = render_cached("table", 48, 36)
    depth = torch.cat([gb.depth, gb.depth.flip(-1)])
    normal = torch.cat([gb.normal, gb.normal.flip(-1) * torch.tensor([-1.0, 1, 1]).view(1, 3, 1, 1)])
    k = torch.stack([gb.intrinsics[0], gb.intrinsics[0]])
    k[1, 0, 2] = 47 - k[1, 0, 2]
    frames = torch.tensor([3, 5])
    both = torchocc.gtao(depth, normal, k, frame=frames, backend="kernel", noise="r2", bent_normals=True)
    for i in range(2):
        one = torchocc.gtao(depth[i:i + 1], normal[i:i + 1], k[i], frame=int(frames[i]), backend="kernel", noise="r2",
                            bent_normals=True)
        assert torch.equal(both.visibility[i:i + 1], one.visibility)
        assert torch.equal(both.bent_normal[i:i + 1], one.bent_normal)


def test_the_noise_tile_at_an_odd_size():
    """The kernel reads the 4x4 noise tile at (y mod 4, x mod 4); the torch path reads the full-size
    noise. At a size that is not a multiple of 4 (a tile cut at the edge) the two agree as on the
    built-in scenes (horizon: the equality tests' 1e-5 mean), for both noises and a batch."""
    depth, normal, k = _plane(23, 37)
    depth = depth * (1.0 + 0.3 * torch.rand(1, 1, 23, 37, generator=torch.Generator().manual_seed(2)))
    for noise in ("paper", "r2"):
        opts = dict(noise=noise, occlusion="horizon", frame=torch.tensor([1, 6]))
        depth2, normal2 = depth.expand(2, -1, -1, -1), normal.expand(2, -1, -1, -1)
        a = torchocc.gtao(depth2, normal2, k, backend="kernel", **opts).visibility
        b = torchocc.gtao(depth2, normal2, k, backend="torch", **opts).visibility
        assert float((a - b).abs().mean()) < 1e-5 and not torch.equal(a[0], a[1]), noise


def test_cases_cover_every_kernel_branch():
    """The equality tests above exercise each option value the kernel branches on."""
    cases = HORIZON_CASES + BITMASK_CASES
    seen = {key: {c.get(key, torchocc.options.GTAO_OPTIONS[key].default) for c in cases}
            for key in ("depth_sampling", "weighting", "falloff_shape", "occlusion", "bent_normals", "noise",
                        "thickness_model")}
    assert seen["thickness_model"] == {"extent", "faces", "constant"}
    assert seen["depth_sampling"] == {"nearest", "bilinear", "bilinear_inv", "plane"}
    assert seen["weighting"] == {"cosine", "uniform"} and seen["falloff_shape"] == {"linear", "smooth"}
    assert seen["occlusion"] == {"horizon", "bitmask"} and seen["bent_normals"] == {True, False}
    assert any(c.get("steps") == "all" for c in cases) and any(c.get("thickness", 0) > 0 for c in cases)
    assert any(math.isinf(c.get("radius", 1.0)) for c in cases) and any(c.get("falloff") == 0.0 for c in cases)


def test_an_interrupt_inside_the_kernel_stays_an_interrupt(monkeypatch):
    """Dr.Jit wraps an exception raised while it traces a loop in a RuntimeError; a Ctrl-C that
    lands there must reach the caller as KeyboardInterrupt (a batch run stops and can resume,
    instead of recording the frame as failed and going on), and other errors stay errors."""
    import drjit as dr

    z, n, k = analytic_plane(8, 8, 60.0, 20, 0)

    def tracing_raises(error):
        def fake_kernel(dr_, tp, *args):
            def body(j):
                raise error
            dr.while_loop((tp.U(0),), lambda j: j < 3, body)
        return fake_kernel

    monkeypatch.setattr(_kernel, "_kernel", tracing_raises(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        torchocc.gtao(z, n, k, backend="kernel")
    monkeypatch.setattr(_kernel, "_kernel", tracing_raises(ValueError("a bug")))
    with pytest.raises(RuntimeError):
        torchocc.gtao(z, n, k, backend="kernel")


# The surface texture built by Dr.Jit kernels (torchocc._kernel_texture) against build_texture's
# tensor ops, with the extent's thickness and the faces' (with and without the silhouette bound).
# Measured on every built-in scene at 96x72: float64 agrees to 4.3e-16 of each plane's
# largest value (rounding), float32 to 3.0e-7 (a few units in the
# last place: the kernel fuses multiply-adds), and no cut between runs of one surface flips. Limits:
# 1e-12 and 2e-6 relative (rounding on another CPU moves these by orders, not by 1.5x: a wrong
# neighbour, sign or run end is >= 1e-3), and at most 0.1% of texels off by more (a cut test that
# float32 rounding decides the other way on another machine changes a whole run's thickness).
@needs_render
@pytest.mark.parametrize("name", _scene_names())
def test_kernel_surface_texture_equals_the_tensor_ops(name):
    from torchocc._kernel_texture import surface_texels
    from torchocc._scan import build_texture
    from torchocc.camera import prepare_normals, valid_depth
    from torchocc.thickness import extent_thickness, face_thickness

    gb, _ = render_cached(name, *SIZE)
    for dtype, limit in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
        z, k = gb.depth.to(dtype), gb.intrinsics.to(dtype)
        k = k if k.dim() == 3 else k[None]
        valid = valid_depth(z)
        n = prepare_normals(gb.normal.to(dtype), z, k)
        for cap, slope in ((0.3, None), (None, None), (0.3, 8.0), (0.3, math.inf)):
            if cap is None:
                fill = None
            elif slope is None:
                def fill(plane, z=z, valid=valid, k=k, cap=cap):
                    extent_thickness(z, valid, k, cap, out=plane)
            else:
                def fill(plane, z=z, valid=valid, k=k, n=n, cap=cap, slope=slope):
                    face_thickness(z, valid, k, n, cap, out=plane, slope=slope)
            ref_texture = build_texture(z, valid, "bilinear_inv", surface=True, thickness=fill, for_kernel=True)
            ref = ref_texture.surface
            texels = surface_texels(z, valid, k, cap, normal=None if slope is None else n,
                                    **({} if slope is None else dict(slope=slope)))
            got = texels.permute(0, 3, 1, 2)
            # given the texels, build_texture takes the largest 1/z as 1/min z, in blocks: to the bit
            with_texels = build_texture(z, valid, "bilinear_inv", surface=True, thickness=fill, for_kernel=True,
                                        texels=texels)
            assert torch.equal(with_texels.far_below, ref_texture.far_below), name
            for c in range(ref.shape[1]):
                scale = float(ref[:, c].abs().max())
                off = (got[:, c] - ref[:, c]).abs() > limit * scale
                share = float(off.double().mean())
                assert share <= (0.0 if dtype == torch.float64 else 0.001), f"{name} {dtype} cap {cap} slope {slope} plane {c}: {share}"
            assert float(got[:, :, 0].abs().max()) == 0 and float(got[:, :, -1].abs().max()) == 0  # the frame
            assert float(got[:, :, :, 0].abs().max()) == 0 and float(got[:, :, :, -1].abs().max()) == 0
            if cap is None:
                assert float(got[:, 3].abs().max()) == 0


def _filter_inputs(dtype, w=53):
    """A batch of two with depth steps (a raised band), background (+inf and 0) and noisy normals,
    five channels of values in [0, 1]."""
    g = torch.Generator().manual_seed(1)
    h = 37
    depth = 2.0 + torch.rand(2, 1, h, w, generator=g, dtype=dtype)
    depth[:, :, 4:17] += 3.0
    depth[1, 0, 9, 2:25] = float("inf")
    depth[0, 0, 20:22, 30:40] = 0.0
    normal = torch.nn.functional.normalize(torch.randn(2, 3, h, w, generator=g, dtype=dtype) + torch.tensor(
        [0.0, 0.0, -3.0], dtype=dtype).view(1, 3, 1, 1), dim=1)
    return torch.rand(2, 5, h, w, generator=g, dtype=dtype), depth, normal


# largest |kernel - torch path| over the cases below, measured: 6.7e-16 (float64) and 4.2e-7
# (float32), a few units of the last place of values <= 1 (the two paths round their taps' products
# and sums in their own order; each lane sums its taps in one fixed order, so threads do not move
# it); the limits are 1.5x those
_FILTER_LIMIT = {torch.float64: 1.0e-15, torch.float32: 6.3e-7}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_filter_kernel_equals_the_torch_filter(dtype):
    """tile_filter's kernel (torchocc/_kernel_filter.py) against its tensor ops: both window placements
    and one per batch element, with and without the normal term, integer (by squaring) and fractional
    normal powers and no normal term (power 0), a narrow and a wide depth sigma, a width of whole
    quads and one that the kernel pads, and windows of 2 and 5 besides 4. A window one pixel off, a
    tap beyond the image that weighed something, a background tap, a wrong pixel of a quad or a wrong
    channel's read would each be off by far more than rounding."""
    from torchocc.resample import tile_filter

    worst = 0.0
    for width in (53, 52):
        values, depth, normal = _filter_inputs(dtype, width)
        for shift in (0, 1, torch.tensor([0, 1])):
            for nrm, power in ((normal, 8.0), (None, 8.0), (normal, 2.5), (normal, 0.0), (normal, 3.0)):
                for sigma, size in ((0.05, 4), (1.0, 4), (0.05, 2), (0.05, 5)):
                    kw = dict(shift=shift, normal_power=power, depth_sigma=sigma, size=size)
                    ref = tile_filter(values, depth, nrm, backend="torch", **kw)
                    got = tile_filter(values, depth, nrm, backend="kernel", **kw)
                    assert got.shape == ref.shape and got.dtype == ref.dtype
                    worst = max(worst, float((got - ref).abs().max()))
    assert worst <= _FILTER_LIMIT[dtype], worst


def test_the_filter_kernel_clamps_the_first_part_only():
    """gtao's filter clamps the filtered visibility into [0, 1] (its estimate is unclamped before the
    filter, so it may leave that range): the kernel clips the first part's channels as it writes
    them. Against the tensor ops' filter followed by a clamp of that part alone, on values spread
    over [-0.5, 1.5] (so that the clip has work in every tile): the kernel within float32 rounding of
    that (measured worst 6.6e-7, values of up to 1.5 in magnitude: the limit 1e-6 is 1.5x), and the
    second part left unclamped. A clip missing from the kernel, or applied to another part, is off by
    up to 0.5."""
    limit = 1e-6
    from torchocc.resample import tile_filter_parts

    values, depth, normal = _filter_inputs(torch.float32, 52)
    first = 2.0 * values[:, :1] - 0.5
    second = 2.0 * values[:, 1:3] - 0.5
    for shift in (0, 1):
        got = tile_filter_parts([first, second], depth, normal, shift=shift, backend="kernel", clamp_first=True)
        ref = tile_filter_parts([first, second], depth, normal, shift=shift, backend="torch")
        assert float(ref[0].min()) < 0.0 and float(ref[0].max()) > 1.0  # (the clip has work)
        assert float((got[0] - ref[0].clamp(0.0, 1.0)).abs().max()) <= limit
        assert float((got[1] - ref[1]).abs().max()) <= limit
        torch_clamped = tile_filter_parts([first, second], depth, normal, shift=shift, backend="torch", clamp_first=True)
        assert torch.equal(torch_clamped[0], ref[0].clamp(0.0, 1.0)) and torch.equal(torch_clamped[1], ref[1])


@needs_render
@pytest.mark.parametrize("name", _scene_names())
def test_the_filter_kernel_equals_the_torch_filter_on_every_scene(name):
    """The same, on each built-in scene's own depth and normals (its edges, its background, its
    batch), four channels, both window placements, float64 and float32. Measured worst over the
    scenes at 96x72: 4.4e-16 and 4.2e-7, within the limits above."""
    from torchocc.resample import tile_filter

    gb, _ = render_cached(name, *SIZE)
    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float64, torch.float32):
        depth, normal = gb.depth.to(dtype), gb.normal.to(dtype)
        values = torch.rand(depth.shape[0], 4, *depth.shape[2:], generator=g, dtype=dtype)
        for shift in (0, 1):
            got = tile_filter(values, depth, normal, shift=shift, backend="kernel")
            ref = tile_filter(values, depth, normal, shift=shift, backend="torch")
            assert float((got - ref).abs().max()) <= _FILTER_LIMIT[dtype], (name, dtype, shift)


def test_the_filter_runs_on_the_torch_path_for_grad_and_half_values(monkeypatch):
    """Values that require grad are filtered by the tensor ops (the gradient exists); float16 values
    too under 'auto', and backend='kernel' refuses them with the dtype named."""
    from torchocc import _kernel_filter
    from torchocc.resample import tile_filter

    calls = []
    real = _kernel_filter.tile_filter_rows
    monkeypatch.setattr(_kernel_filter, "tile_filter_rows", lambda *a: calls.append(1) or real(*a))
    values, depth, normal = _filter_inputs(torch.float32)
    tile_filter(values, depth, normal)
    assert calls == [1]  # 'auto' runs the kernel
    v = values.clone().requires_grad_(True)
    tile_filter(v, depth, normal, backend="kernel").sum().backward()
    assert calls == [1] and v.grad is not None and torch.isfinite(v.grad).all()
    half = tile_filter(values.half(), depth.half(), normal.half())
    assert calls == [1] and half.dtype == torch.float16
    with pytest.raises(torchocc.InputError, match="float16"):
        tile_filter(values.half(), depth, normal, backend="kernel")


# ------------------------------------------------------------- the frame's checks and normals
def _scene_frame(name, dtype):
    gb, _ = render_cached(name, *SIZE)
    k = gb.intrinsics.to(dtype)
    return gb.depth.to(dtype), gb.normal.to(dtype), (k if k.dim() == 3 else k[None])


@needs_render
@pytest.mark.parametrize("name", _scene_names())
def test_the_frame_kernels_equal_the_tensor_ops_on_every_scene(name):
    """On each built-in scene (its background, its edges, its batch), float64 and float32: the
    check kernel clears the frame (no hand-back: these frames are far from every limit) with
    frame_figures' figures, and the normals kernel gives prepare_normals' unit normals, with the
    view vector where the scene's background has no normal. Measured here: both to the bit (the
    same operations in the same order, the multiply-adds fused as this torch build's addcmul fuses
    them). Limits: where another build does not fuse them, a component differs by one rounding
    (the dtype's eps, at unit length) and a pixel on a threshold (n . ray = 0) may count the other
    way, so the figures are held to two pixels' share."""
    from torchocc import _kernel_frame
    from torchocc._checks import frame_figures
    from torchocc.camera import prepare_normals, valid_depth

    for dtype in (torch.float64, torch.float32):
        depth, normal, k = _scene_frame(name, dtype)
        figures = _kernel_frame.frame_check(depth, normal, k)
        ref = frame_figures(depth, normal, k, exact=False)
        pixel = 2.0 / depth[0].numel()
        assert figures is not None and figures.keys() == ref.keys(), (name, dtype, figures, ref)
        assert all(figures[key] == pytest.approx(ref[key], abs=pixel) for key in ref), (name, dtype, figures, ref)
        got = _kernel_frame.unit_normals(normal, depth, k, with_valid=True)
        assert got is not None, (name, dtype)
        got, valid = got
        assert float((got - prepare_normals(normal, depth, k)).abs().max()) <= torch.finfo(dtype).eps, (name, dtype)
        assert torch.equal(valid, valid_depth(depth)), (name, dtype)  # the surface mask the kernel writes too


def _counted_frame(dtype=torch.float32):
    """An analytic plane (96x72, every normal facing and unit length) with a batch of two."""
    depth, normal, k = analytic_plane(72, 96, 60.0, 30.0, dtype=dtype)
    return depth.expand(2, -1, -1, -1).clone(), normal.expand(2, -1, -1, -1).clone(), k.expand(2, 3, 3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_frame_check_kernel_counts_what_the_tensor_ops_count(dtype):
    """Frames built to land on each count, in the second batch element: +inf at the border (not a
    hole: the figures are the tensor ops'), +inf inside (a hole: handed back), NaN and negative
    depth and a NaN normal (handed back), zero normals on a share of the surface, normals turned
    away on a share (figures equal, or handed back within the slack of the 80% limit), normals off
    unit length on more than half (handed back: the median must be measured)."""
    from torchocc import _kernel_frame
    from torchocc._checks import frame_figures

    def same(d, n, k):
        got = _kernel_frame.frame_check(d, n, k)
        assert got == frame_figures(d, n, k, exact=False)
        return got

    d, n, k = _counted_frame(dtype)
    assert same(d, n, k)["facing_fraction"] == 1.0
    d[1, 0, 0, 5] = d[1, 0, 40, 0] = math.inf  # on the border: background, not a hole
    assert same(d, n, k) is not None
    hole = d.clone()
    hole[1, 0, 30, 40] = math.inf
    assert _kernel_frame.frame_check(hole, n, k) is None
    hole[1, 0, 30, 41] = 0.0  # a neighbour is background: no longer a hole
    assert same(hole, n, k) is not None
    for value in (math.nan, -1.0):
        bad = d.clone()
        bad[1, 0, 7, 9] = value
        assert _kernel_frame.frame_check(bad, n, k) is None
    bad = n.clone()
    bad[1, 2, 7, 9] = math.nan
    assert _kernel_frame.frame_check(d, bad, k) is None
    zero = n.clone()
    zero[1, :, :20] = 0.0  # 20 of 72 rows
    surface = torch.isfinite(d[1, 0]) & (d[1, 0] > 0)
    assert same(d, zero, k)["zero_normal_fraction"] == pytest.approx(float(surface[:20].sum() / surface.sum()))
    for rows in (10, 30):  # turned away on 10 or 30 rows: above and below the 80% limit, far from it
        away = n.clone()
        away[1, :, :rows] *= -1.0
        assert same(d, away, k)["facing_fraction"] == pytest.approx(1 - float(surface[:rows].sum() / surface.sum()))
    # turned away on exactly a fifth of the surface pixels (to the pixel): at the limit, handed back
    away = n.clone().permute(0, 2, 3, 1)
    flat = away[1].reshape(-1, 3)
    turn = surface.reshape(-1).nonzero()[:, 0][: round(0.2 * int(surface.sum()))]
    flat[turn] *= -1.0
    away[1] = flat.reshape(away[1].shape)
    assert _kernel_frame.frame_check(d, away.permute(0, 3, 1, 2).contiguous(), k) is None
    long = n.clone()
    long[1, :, :40] *= 1.2  # 40 of 72 rows off unit length by 0.2
    assert _kernel_frame.frame_check(d, long, k) is None
    long = n.clone()
    long[1, :, :30] *= 1.2  # fewer than half: the median is within the limit, as the tensor ops find
    assert same(d, long, k) is not None


def test_the_frame_kernels_hand_broken_frames_to_the_tensor_ops():
    """Every broken frame of tests/bad_inputs.py is refused by gtao's checks with the message of
    the tensor ops alone; a surface pixel without a normal hands the normals to prepare_normals (the
    rebuild from depth), a background one does not."""
    from bad_inputs import CASES

    from torchocc import _kernel_frame
    from torchocc._checks import check_frame
    from torchocc.camera import prepare_normals, valid_depth

    d0, n0, k0 = _counted_frame()
    for case, (change, _) in CASES.items():
        d, n, k = change(d0, n0, k0)
        messages = []
        for prechecked in (None, _kernel_frame.frame_check):
            with pytest.raises(torchocc.InputError) as info:
                check_frame(d, n, k, prechecked=prechecked)
            messages.append(str(info.value))
        assert messages[0] == messages[1], case
    n = n0.clone()
    n[1, :, 30, 40] = 0.0
    assert _kernel_frame.unit_normals(n, d0, k0) is None
    d = d0.clone()
    d[1, 0, 30, 40] = 0.0  # background there now
    got = _kernel_frame.unit_normals(n, d, k0)
    assert got is not None and float((got - prepare_normals(n, d, k0)).abs().max()) <= torch.finfo(got.dtype).eps
    n[0, :, 3, 4] = math.inf  # (non-finite at background: the view vector, as the tensor ops give)
    d[0, 0, 3, 4] = math.inf
    got = _kernel_frame.unit_normals(n, d, k0)  # (the limit: the scenes' test says why)
    assert got is not None and float((got - prepare_normals(n, d, k0)).abs().max()) <= torch.finfo(got.dtype).eps
    d[0, 0, 5, 6], d[0, 0, 7, 8], d[1, 0, 9, 10] = math.nan, -math.inf, -2.0  # (their normals: background's)
    n[0, :, 5, 6] = n[0, :, 7, 8] = n[1, :, 9, 10] = 0.0
    got = _kernel_frame.unit_normals(n, d, k0, with_valid=True)
    assert got is not None and torch.equal(got[1], valid_depth(d))  # every kind of background, as the mask reads it


# ------------------------------------------------------------------------------ packed texels
def test_the_kernel_decodes_every_half_as_torch_does():
    """_kernel._from_half against torch's float16 -> float32 on every finite half (normals,
    subnormals, both zeros): to the bit."""
    from torchocc._kernel import _backend, _from_half

    bits = torch.arange(1 << 16, dtype=torch.int32)
    halves = bits.to(torch.int16).view(torch.float16)
    finite = torch.isfinite(halves)
    dr, tp = _backend(torch.device("cpu"), torch.float32)
    got = _from_half(dr, tp.F, tp.U, tp.U(bits.to(torch.int64).to(torch.int32).numpy().astype("uint32"))).torch()
    assert torch.equal(got[finite].view(torch.int32), halves[finite].float().view(torch.int32))


@needs_render
@pytest.mark.parametrize("name", ["table", "slats", "spheres"])
def test_the_column_bands_give_the_unbanded_texture(name, monkeypatch):
    """The marches down the columns run in bands of rows, one kernel each, the state carried from
    band to band (_kernel_texture._march_loop); a 96x72 frame is one band at the default size, so
    here the bands are forced to 16 rows at any width: five bands, the last one partial. The texels
    (the faces' thickness and the extent's) equal the one-band march's to the bit: a state lost or
    reset between bands, or a band's end off by one row, moves whole runs."""
    from torchocc import _kernel_texture
    from torchocc.camera import prepare_normals, valid_depth

    gb, _ = render_cached(name, *SIZE)
    z, k = gb.depth, gb.intrinsics if gb.intrinsics.dim() == 3 else gb.intrinsics[None]
    valid = valid_depth(z)
    n = prepare_normals(gb.normal, z, k)
    for normal, slope in ((None, None), (n, math.inf), (n, 8.0)):
        kw = {} if slope is None else dict(normal=normal, slope=slope)
        one = _kernel_texture.surface_texels(z, valid, k, 0.3, **kw).clone()
        with monkeypatch.context() as m:
            m.setattr(_kernel_texture, "_BAND", 16)
            m.setattr(_kernel_texture, "_BAND_WIDTH", 1)
            banded = _kernel_texture.surface_texels(z, valid, k, 0.3, **kw)
        assert z.shape[2] > 4 * 16 and torch.equal(banded, one), (name, slope)


@needs_render
@pytest.mark.parametrize("name", QUICK_SCENES + ("plane", "mesh:spot"))
def test_packed_texels_hold_the_surface_texture(name):
    """surface_texels(packed=True): the first float is the texels' 1/z to the bit; the second's two
    halves are their gradient over 1/z rounded to half precision, as torch rounds it (within one
    unit of the half's last place: the kernel multiplies by 1/(1/z) where torch divides); the frame
    and the background hold zeros."""
    from torchocc._kernel_texture import surface_texels
    from torchocc.camera import valid_depth

    gb, _ = render_cached(name, *SIZE)
    z, k = gb.depth.float(), gb.intrinsics.float()
    k = k if k.dim() == 3 else k[None]
    valid = valid_depth(z)
    full = surface_texels(z, valid, k, None)
    packed = surface_texels(z, valid, k, None, packed=True)
    assert packed.shape == full.shape[:-1] + (2,)
    assert torch.equal(packed[..., 0], full[..., 0])
    halves = packed[..., 1:2].contiguous().view(torch.float16).float()  # (..., 2): u, v
    iz = full[..., 0:1]
    expected = torch.where(iz > 0, full[..., 1:3] / torch.where(iz > 0, iz, 1.0), 0.0).to(torch.float16)
    ulp = torch.where(expected.float().abs() < 6.1e-5, 6e-8, expected.float().abs() * 2.0 ** -10)
    assert bool(((halves - expected.float()).abs() <= ulp).all()), name
    assert float(halves[:, 0].abs().max()) == 0 and float(halves[:, :, 0].abs().max()) == 0
    assert float(halves[~(iz[..., 0] > 0)].abs().max()) == 0
