"""G-buffer layouts: built-in scenes written in each renderer's convention, read back, checked.

The writers below are independent of the readers: they take the native G-buffer (OpenCV view
frame, view z, torchocc's K) and apply each convention's definition (OpenGL frame = y and z
negated, ray distance = z |r|, NDC from near/far, world normals = R n, unit encoding n/2 + 1/2,
fov from K), so a reader that inverts a convention wrongly fails the round trip.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import needs_render

import torchocc
from torchocc import io
from torchocc.gtao import PRESETS
from torchocc.layouts import Layout, LayoutError, check_gbuffer, guess_layout, read_raw

from layout_writers import GL, _hfov, _points, write_blender, write_nerf, write_opengl, write_vray  # isort: skip

pytestmark = [pytest.mark.exr, needs_render]

SCENES = ("spheres", "box")


def _native(scene_cache, name):
    g, _ = scene_cache(name, 64, 48)
    z = g.depth[0, 0].double().numpy()
    n = g.normal[0].double().numpy()
    k = g.intrinsics[0].double().numpy()
    pose = g.world_from_view[0].double().numpy()
    return g, z, n, k, pose


def _assert_matches(g, native, depth_tol=1e-5):
    valid = native.depth > 0
    assert torch.equal(g.depth > 0, valid)
    rel = ((g.depth - native.depth).abs() / native.depth.clamp_min(1e-6))[valid]
    assert float(rel.max()) <= depth_tol
    assert float((g.normal - native.normal).abs().expand_as(native.normal)[valid.expand_as(native.normal)].max()) <= 1e-5
    assert torch.allclose(g.intrinsics, native.intrinsics, rtol=1e-5, atol=1e-4)
    # the horizon model: continuous in its inputs (the bitmask's thresholds would amplify the
    # 1e-5 rounding of a file's depth into a sector flip, which says nothing about the layout)
    ours = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=1.0, occlusion="horizon").visibility
    theirs = torchocc.gtao(native.depth, native.normal, native.intrinsics, radius=1.0, occlusion="horizon").visibility
    assert float((ours - theirs).abs().max()) <= 1e-4


@pytest.mark.parametrize("name", SCENES)
def test_every_layout_round_trips_a_built_in_scene(tmp_path, scene_cache, name):
    """Depth (1e-5 relative), normals (1e-5), K (1e-5 relative) and GTAO (1e-4: float32 of the same
    inputs) as the native G-buffer, from files in each layout's convention; and the checks pass."""
    native, z, n, k, pose = _native(scene_cache, name)
    cases = {
        "torchocc": (lambda d: (io.write_gbuffer(d / "f.exr", native), d / "f.exr")[1], "torchocc"),
        "vray": (lambda d: write_vray(d, z, n, k), "vray"),
        "vray (VRaySamplerInfo, any case)": (lambda d: write_vray(d, z, n, k, position_suffix="_vraySamplerInfo",
                                                                  normal_suffix="_Normal"), "vray"),
        "blender": (lambda d: write_blender(d, z, n, k, pose), "blender"),
        "opengl": (lambda d: write_opengl(d, z, n), {"layout": "opengl", "fov": _hfov(k, 64)}),
        "opengl, ndc": (lambda d: write_opengl(d, z, n, depth=np.where(
            z > 0, (((100.0 + 0.1) - 2 * 100.0 * 0.1 / np.where(z > 0, z, 1)) / (100.0 - 0.1) + 1) / 2, 1.0)),
            {"layout": "opengl", "fov": _hfov(k, 64), "depth_kind": "ndc", "near": 0.1, "far": 100.0}),
        "nerf": (lambda d: write_nerf(d, z, n, k, pose), {"layout": "nerf", "normal_frame": "world"}),
    }
    for label, (write, layout) in cases.items():
        folder = tmp_path / label.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "")
        folder.mkdir()
        path = write(folder)
        g = torchocc.read_gbuffer(path, layout=layout)
        # the NDC buffer is stored as float32 in [0,1]: its relative depth precision is ~1e-7 * far / near
        _assert_matches(g, native, depth_tol=2e-4 if "ndc" in label else 1e-5)
        raw = read_raw(path, Layout.of(layout))
        figures = check_gbuffer(raw, Layout.of(layout))
        assert figures["facing_fraction"] >= 0.999 and figures["unit_deviation"] <= 1e-5, (label, figures)
        # measured <= 5e-5 degrees (see CHECK_LIMITS); 4.7e-4 through the float32 NDC buffer's depth precision
        assert figures["normal_angle_deg"] <= (7e-4 if "ndc" in label else 1e-4), (label, figures)
        if "reprojection_px" in figures:
            assert figures["reprojection_px"] <= 1e-3, (label, figures)
    # every pass file of a V-Ray frame names the frame
    vray = tmp_path / "vray"
    for f in sorted(vray.glob("*.exr")):
        assert torch.equal(torchocc.read_gbuffer(f, layout="vray").depth, torchocc.read_gbuffer(vray / "shot_0007_Position.exr",
                                                                                  layout="vray").depth)
    assert guess_layout(vray / "shot_0007_normal.exr") == "vray"
    assert guess_layout(tmp_path / "blender" / "render_0001.exr") == "blender"
    assert guess_layout(tmp_path / "torchocc" / "f.exr") == "torchocc"


def test_a_16_bit_png_depth_with_its_scale(tmp_path, scene_cache):
    pytest.importorskip("PIL")
    native, z, n, k, pose = _native(scene_cache, "spheres")
    path = write_nerf(tmp_path, z, n, k, pose, png_scale=1e-3)
    g = torchocc.read_gbuffer(path, layout={"layout": "nerf", "normal_frame": "world"})
    valid = native.depth > 0
    assert float((g.depth - native.depth).abs()[valid].max()) <= 0.5e-3 + 1e-6  # half a stored unit (1 mm)
    with pytest.raises(LayoutError, match="normal_frame"):
        torchocc.read_gbuffer(path, layout="nerf")  # normal images of an unstated frame


def _refused(path, layout, *patterns):
    with pytest.raises(LayoutError) as info:
        torchocc.read_gbuffer(path, layout=layout)
    message = str(info.value)
    assert str(path.parent) in message or str(path) in message, message
    for p in patterns:
        assert p in message, message
    torchocc.read_gbuffer(path, layout=layout, checks=False)  # the escape hatch reads it as it is
    return message


def test_each_wrong_convention_is_caught_with_the_fix(tmp_path, scene_cache):
    native, z, n, k, pose = _native(scene_cache, "box")
    hfov = _hfov(k, 64)
    # OpenGL-frame normals read as OpenCV's
    path = write_opengl(tmp_path, z, n, name="gl")
    _refused(path, {"layout": "opengl", "fov": hfov, "normal_frame": "view_opencv"}, "face the camera",
             "`normal_frame: view_opengl`")
    # ray distance stored where view z is expected
    ray = z * np.sqrt(((_points(np.ones_like(z), k)) ** 2).sum(0))
    path = write_opengl(tmp_path, z, n, name="ray", depth=np.where(z > 0, ray, 0))
    _refused(path, {"layout": "opengl", "fov": hfov}, "disagree", "`depth_kind: ray_distance`")
    # a field of view 25% too narrow: the message names the right one (within 1 degree)
    path = write_opengl(tmp_path, z, n, name="fov")
    message = _refused(path, {"layout": "opengl", "fov": hfov * 0.75}, "disagree", "`fov: ")
    suggested = float(message.split("`fov: ")[1].split("`")[0])
    assert abs(suggested - hfov) < 1.0, (suggested, hfov)
    # signed normals stored where the layout expects n*0.5+0.5
    folder = tmp_path / "signed"
    folder.mkdir()
    path = write_vray(folder, z, n, k, signed_normals=True)
    _refused(path, "vray", "not unit length", "`normal_encoding: signed`")
    # a V-Ray header whose fov does not match the position pass: the reprojection residual
    folder = tmp_path / "badfov"
    folder.mkdir()
    path = write_vray(folder, z, n, k, fov=hfov * 1.2)
    message = _refused(path, "vray", "implies another camera", "`fov: ")
    suggested = float(message.split("`fov: ")[1].split("`")[0])
    assert abs(suggested - hfov) < 0.05, (suggested, hfov)
    # world normals with the wrong pose (an identity camera) are caught too
    folder = tmp_path / "pose"
    folder.mkdir()
    path = write_blender(folder, z, n, k, pose)
    cam = json.loads((folder / "camera.json").read_text())
    cam["frames"]["1"] = np.eye(4).tolist()
    (folder / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(LayoutError):
        torchocc.read_gbuffer(path, layout="blender")


def test_missing_passes_and_cameras_are_named(tmp_path, scene_cache):
    native, z, n, k, pose = _native(scene_cache, "spheres")
    path = write_opengl(tmp_path, z, n)
    with pytest.raises(LayoutError, match="no camera intrinsics.*`fov`"):
        torchocc.read_gbuffer(path, layout="opengl")
    with pytest.raises(LayoutError, match="needs `near` and `far`"):
        torchocc.read_gbuffer(path, layout={"layout": "opengl", "fov": 60.0, "depth_kind": "ndc"})
    with pytest.raises(LayoutError, match="no position pass"):
        torchocc.read_gbuffer(path, layout="vray")
    with pytest.raises(LayoutError, match=r"Depth\.Z"):
        torchocc.read_gbuffer(path, layout="blender")
    folder = tmp_path / "b"
    folder.mkdir()
    bpath = write_blender(folder, z, n, k, pose)
    (folder / "camera.json").unlink()
    with pytest.raises(LayoutError, match="no camera JSON"):
        torchocc.read_gbuffer(bpath, layout="blender")
    with pytest.raises(ValueError, match="normal_frame = 'gl'"):
        Layout(layout="opengl", normal_frame="gl")


def test_run_and_inspect_read_a_vray_folder(tmp_path, scene_cache, capsys):
    """`torchocc run` with `input.layout: vray` groups each frame's pass files into one frame and
    writes one output per frame (named by its base name); `torchocc inspect` shows the checks."""
    from torchocc.cli import main

    native, z, n, k, pose = _native(scene_cache, "spheres")
    frames = tmp_path / "renders"
    frames.mkdir()
    write_vray(frames, z, n, k, name="shot_0001")
    write_vray(frames, z, n, k, name="shot_0002")
    cfg = tmp_path / "cfg.yaml"
    # the horizon model: the bitmask's thresholds would turn the files' half-float rounding into
    # sector flips, which say nothing about the layout
    cfg.write_text("gtao:\n  preset: low\n  radius: 1.0\n  occlusion: horizon\noutputs: [visibility, bent_normal]\nsheets: true\n"
                   "input:\n  layout: vray\n")
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--input", str(frames), "--out", str(out), "--no-progress"]) == 0
    written = sorted(p.name for p in (out / "renders").glob("*.exr"))
    assert written == ["shot_0001.exr", "shot_0002.exr"]
    if __import__("importlib").util.find_spec("matplotlib"):  # the ground-truth-free sheet: normals, GTAO, bent normal
        png = (out / "renders" / "shot_0001_sheet.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(png[16:20], "big") == 3 * 320
    vis = io.read_layers(out / "renders" / "shot_0001.exr", ("visibility",))["visibility"]
    cfg_low = torchocc.PipelineConfig(gtao=dict(PRESETS["low"], radius=1.0, occlusion="horizon"), outputs=("visibility",))
    expected = torchocc.OcclusionPipeline(cfg_low)(native, frame=1)["visibility"]
    assert float((vis - expected).abs().max()) <= 1e-3  # half-float outputs
    assert main(["inspect", str(frames / "shot_0001_normal.exr")]) == 0
    capsys.readouterr()
    # an option without --layout applies to the layout the file looks like (vray), and is checked
    assert main(["inspect", str(frames / "shot_0001_normal.exr"), "--option", "normal_encoding=signed"]) == 1
    out = capsys.readouterr().out
    assert "layout: vray (guessed)" in out and "not unit length" in out, out


def test_the_blender_camera_export_matches_the_field_of_view():
    """The export script's K (run without Blender on stand-in objects) against the pinhole relation
    fx = (W/2) / tan(hfov/2) with hfov = 2 atan(sensor / (2 lens)), the sensor fit and the shift."""
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    spec = importlib.util.spec_from_file_location("bexp", Path(__file__).parents[1] / "scripts" / "blender_export_camera.py")
    bexp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bexp)

    def scene(w, h, fit="AUTO", shift=(0.0, 0.0), aspect=(1.0, 1.0)):
        render = SimpleNamespace(resolution_x=w, resolution_y=h, resolution_percentage=100, pixel_aspect_x=aspect[0],
                                 pixel_aspect_y=aspect[1])
        data = SimpleNamespace(type="PERSP", lens=50.0, sensor_width=36.0, sensor_height=24.0, sensor_fit=fit,
                               shift_x=shift[0], shift_y=shift[1], clip_start=0.1, clip_end=100.0)
        return SimpleNamespace(render=render), SimpleNamespace(data=data, name="Camera")

    hfov = 2 * math.atan(18.0 / 50.0)
    k = bexp.intrinsics(*scene(1920, 1080))
    assert math.isclose(k["fx"], 960 / math.tan(hfov / 2), rel_tol=1e-12) and k["fx"] == k["fy"]
    assert (k["cx"], k["cy"]) == (959.5, 539.5)
    # a portrait image under AUTO fits the sensor width to its height
    k = bexp.intrinsics(*scene(1080, 1920))
    assert math.isclose(k["fy"], 960 / math.tan(hfov / 2), rel_tol=1e-12)
    # VERTICAL fit measures the sensor height along the image height
    k = bexp.intrinsics(*scene(1920, 1080, fit="VERTICAL"))
    assert math.isclose(k["fy"], 540 / (12.0 / 50.0), rel_tol=1e-12)
    # a shift of 0.1 moves the principal point by a tenth of the fitted side (x left, y down)
    k = bexp.intrinsics(*scene(1920, 1080, shift=(0.1, 0.1)))
    assert math.isclose(k["cx"], 959.5 - 192.0) and math.isclose(k["cy"], 539.5 + 192.0)


def test_run_reads_every_frame_of_a_transforms_json(tmp_path, scene_cache):
    from torchocc.cli import main

    native, z, n, k, pose = _native(scene_cache, "box")
    data = tmp_path / "dataset"
    data.mkdir()
    write_nerf(data, z, n, k, pose)
    meta = json.loads((data / "transforms.json").read_text())
    meta["frames"].append(dict(meta["frames"][0]))  # a second frame with the same files
    (data / "transforms.json").write_text(json.dumps(meta))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("gtao:\n  preset: low\noutputs: [visibility]\ninput:\n  layout: nerf\n  normal_frame: world\n")
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--input", str(data), "--out", str(out), "--no-progress"]) == 0
    assert sorted(p.name for p in (out / "dataset").glob("*.exr")) == ["frame_0000.exr", "frame_0001.exr"]
    cfg.write_text("input:\n  layout: nerf\n  normal_frame: wrold\n")
    assert main(["run", str(cfg), "--input", str(data), "--out", str(out)]) == 2  # a bad input key is a config error


def test_vray_passes_tiled_half_rgba(tmp_path, scene_cache):
    """A tiled, half-float RGBA normal pass next to a float position pass: read the same (the
    normals within the half precision of n*0.5+0.5 decoded: 2 x 2^-12 = 4.9e-4)."""
    import OpenEXR

    native, z, n, k, pose = _native(scene_cache, "spheres")
    path = write_vray(tmp_path, z, n, k)
    enc = np.einsum("ij,jhw->ihw", GL, n) * 0.5 + 0.5
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 16, 16, OpenEXR.LevelMode.ONE_LEVEL
    channels = {c: enc[i].astype(np.float16) for i, c in enumerate("RGB")}
    channels["A"] = np.ones_like(z, dtype=np.float16)
    io.write_exr(tmp_path / "shot_0007_normal.exr", channels, {"type": OpenEXR.tiledimage, "tiles": tiles})
    g = torchocc.read_gbuffer(path, layout="vray")
    valid = (native.depth > 0).expand_as(native.normal)
    assert torch.equal(g.depth, native.depth.to(g.depth.dtype)) or float((g.depth - native.depth).abs().max()) <= 1e-5
    assert float((g.normal - native.normal).abs()[valid].max()) <= 4.9e-4 * 1.5


@pytest.mark.parametrize("name", ["plane", "corner", "spheres", "pillars", "stairs", "box", "table", "slats"])
def test_check_figures_of_a_consistent_file(tmp_path, scene_cache, name):
    """The figures CHECK_LIMITS quotes, on every procedural scene as an OpenGL file: all pixels face
    the camera, | |n| - 1 | measured <= 5e-8, the median normal angle measured <= 5e-5 degrees (1.5x
    each); a converter that mixed up a frame or an axis would leave them far from these."""
    native, z, n, k, pose = _native(scene_cache, name)
    path = write_opengl(tmp_path, z, n)
    layout = Layout(layout="opengl", fov=_hfov(k, 64))
    figures = check_gbuffer(read_raw(path, layout), layout)
    assert figures["facing_fraction"] == 1.0, figures
    assert figures["unit_deviation"] <= 7.5e-8 and figures["normal_angle_deg"] <= 7.5e-5, figures


PROCEDURAL = ["plane", "corner", "spheres", "pillars", "stairs", "box", "table", "slats"]


@pytest.mark.parametrize("name", PROCEDURAL)
def test_filtered_renders_pass_every_check(tmp_path, name):
    """Frames written the way production renderers write them (supersampled and box/Gaussian
    filtered, one jittered sample per pixel, bump-mapped shading normals, half storage) pass every
    layout's checks. The worst figures over 1680 such frames are in CHECK_LIMITS' comment
    (scripts/check_calibration.py); the limits sit 1.6x (normal angle) to 15x (principal point)
    above them, so this test fails if a limit is tightened onto the noise of filtered passes."""
    from layout_writers import write_layout

    from torchocc import scenes

    cases = [(2, "box", 0.0, 4, False), (4, "gaussian", 8.0, 4, False), (4, "jitter", 8.0, 10, True)]
    for factor, flt, bump, period, half in cases:
        frame = scenes.render_filtered(name, 64, 48, factor, flt, bump_deg=bump, bump_period=period)
        for layout in ("torchocc", "vray", "blender", "opengl", "nerf"):
            path, options = write_layout(layout, tmp_path / f"{factor}{flt}{layout}", frame, half=half)
            g = torchocc.read_gbuffer(path, layout=options)  # raises if a check refuses it
            assert float((g.depth > 0).double().mean()) > 0.2


def test_filtered_wrong_conventions_fail_with_a_fix_that_passes(tmp_path):
    """On a 4x4 Gaussian-filtered position pass: a V-Ray header 2% off in field of view, and a principal
    point half a pixel off, are refused; each suggested setting differs from the one in effect and,
    applied, passes. The fitted camera is the true one: the suggested fov within 1e-3 deg (its printed
    precision 5e-4 plus the fit's measured 1.8e-4), the principal point within 0.0055 px (measured
    0.0036, 1.5x)."""
    from layout_writers import write_vray

    from torchocc import scenes

    frame = scenes.render_filtered("box", 64, 48, 4, "gaussian", bump_deg=8.0)
    z, n, k = frame["depth"], frame["normal"], frame["K"]
    hfov = _hfov(k, 64)
    folder = tmp_path / "fov"
    folder.mkdir()
    path = write_vray(folder, z, n, k, fov=hfov * 1.02, position=frame["position"])
    message = _refused(path, "vray", "implies another camera", "`fov: ")
    suggested = float(message.split("`fov: ")[1].split("`")[0])
    assert abs(suggested - hfov) < 1e-3 and abs(suggested - hfov * 1.02) > 1.0, (suggested, hfov)
    torchocc.read_gbuffer(path, layout={"layout": "vray", "fov": suggested})  # the fix passes
    folder = tmp_path / "pp"
    folder.mkdir()
    path = write_vray(folder, z, n, k, position=frame["position"])
    shifted = [[k[0, 0], 0, k[0, 2] + 0.5], [0, k[1, 1], k[1, 2] + 0.5], [0, 0, 1]]
    message = _refused(path, {"layout": "vray", "intrinsics": shifted}, "implies another camera", "`intrinsics: ")
    fixed = json.loads(message.split("`intrinsics: ")[1].split("`")[0])
    assert abs(fixed[0][2] - k[0, 2]) < 0.0055 and abs(fixed[1][2] - k[1, 2]) < 0.0055, fixed
    torchocc.read_gbuffer(path, layout={"layout": "vray", "intrinsics": fixed})


def test_a_noise_level_residual_is_read(tmp_path):
    """One jittered sample per pixel leaves the position pass ~0.4 px from the pixel centres (the
    old check refused that at 0.1 px); the camera it implies is the header's, so it is read."""
    from layout_writers import write_vray

    from torchocc import scenes
    from torchocc.layouts import Layout, check_gbuffer, read_raw

    frame = scenes.render_filtered("spheres", 64, 48, 8, "jitter")
    path = write_vray(tmp_path, frame["depth"], frame["normal"], frame["K"], position=frame["position"])
    figures = check_gbuffer(read_raw(path, Layout("vray")), Layout("vray"))
    assert figures["reprojection_px"] > 0.2 and figures["focal_error"] < 0.005, figures


BLENDER5 = Path(__file__).parent / "data" / "blender5" / "box"


def test_a_blender_5_multipart_frame_reads_with_its_checks(scene_cache, capsys):
    """tests/data/blender5/box: what Blender 5.0.1 itself wrote (Cycles, 16 samples, one part per pass;
    made by `python scripts/blender_frames.py --out tests/data/blender5 --scenes box --size 64x48
    --samples 16 --no-report`), read with layout='blender' and its camera JSON, checks on. Against
    pyrender's render of the same triangles and camera: the median relative depth difference at
    most 1.6e-5 (measured 1.06e-5, 1.5x), K equal (measured 0; 1e-6 covers float32 rounding), the
    median angle to pyrender's normals below 0.1 degrees (measured 0, which float32 cosines resolve
    to about 0.02 degrees); `inspect` lists every part and passes the checks."""
    from torchocc.cli import main

    g = torchocc.read_gbuffer(BLENDER5 / "render_0001.exr", layout="blender")
    native, *_ = _native(scene_cache, "box")
    valid = (g.depth > 0) & (native.depth > 0)
    assert float(valid.double().mean()) > 0.99
    rel = ((g.depth - native.depth).abs() / native.depth)[valid]
    assert float(rel.median()) <= 1.6e-5, float(rel.median())
    assert torch.allclose(g.intrinsics.double(), native.intrinsics.double(), rtol=0, atol=1e-6)
    cos = (g.normal * native.normal).sum(1, keepdim=True)[valid]
    assert float(cos.median()) >= math.cos(math.radians(0.1))
    assert main(["inspect", str(BLENDER5 / "render_0001.exr")]) == 0
    text = capsys.readouterr().out
    for part in ("ViewLayer.Combined", "ViewLayer.Depth", "ViewLayer.Normal", "ViewLayer.Position", "ViewLayer.Ambient Occlusion"):
        assert f"part '{part}'" in text, text
    assert "layout: blender (guessed)" in text and "checks passed" in text


def test_multipart_tiled_half_files_merge_as_one_part(tmp_path, scene_cache):
    """A multi-part file whose parts carry bare channel names (``Z`` in part ``ViewLayer.Depth``, one
    part tiled and half) reads as the same passes written as one part; the single-part writer's file
    and the multi-part one give the same G-buffer (normals within half precision, 4.9e-4)."""
    import OpenEXR

    native, z, n, k, pose = _native(scene_cache, "spheres")
    single = write_blender(tmp_path, z, n, k, pose)
    channels, _ = io.read_exr(single)
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 16, 16, OpenEXR.LevelMode.ONE_LEVEL
    depth = OpenEXR.Part({"name": "ViewLayer.Depth", "type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION},
                         {"Z": channels["ViewLayer.Depth.Z"]})
    normal = OpenEXR.Part({"name": "ViewLayer.Normal", "type": OpenEXR.tiledimage, "tiles": tiles,
                           "compression": OpenEXR.ZIP_COMPRESSION},
                          {c: channels[f"ViewLayer.Normal.{c}"].astype(np.float16) for c in "XYZ"})
    multi = tmp_path / "multi"
    multi.mkdir()
    (multi / "camera.json").write_text((tmp_path / "camera.json").read_text())
    OpenEXR.File([depth, normal]).write(str(multi / "render_0001.exr"))
    parts = io.read_exr_parts(multi / "render_0001.exr")
    assert [p["name"] for p in parts] == ["ViewLayer.Depth", "ViewLayer.Normal"] and parts[1]["type"] == "tiledimage"
    a = torchocc.read_gbuffer(single, layout="blender")
    b = torchocc.read_gbuffer(multi / "render_0001.exr", layout="blender")
    assert torch.equal(a.depth, b.depth) and float((a.normal - b.normal).abs().max()) <= 4.9e-4 * 1.5
