import json

import pytest
import torch
from conftest import HAS_EMBREE, needs_exr, needs_render

import torchocc

pytestmark = [needs_render, needs_exr]


def test_render_scenes_writes_exr_and_previews(tmp_path):
    from torchocc import cli

    rc = cli.main(["render-scenes", "--out", str(tmp_path), "--size", "32x24", "--scenes", "plane", "box", "--frames", "2"])
    assert rc == 0
    for scene in ("plane", "box"):
        for f in (0, 1):
            g = torchocc.read_gbuffer(tmp_path / scene / f"frame_{f:04d}.exr")
            assert g.depth.shape == (1, 1, 24, 32) and g.has_pose
        assert (tmp_path / scene / "frame_0000_normal.png").stat().st_size > 0


def test_demo_runs_the_demo_config_and_writes_sheets(tmp_path):
    from torchocc import cli, io

    assert cli.main(["demo", "--out", str(tmp_path), "--size", "32x24", "--scenes", "plane", "corner"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["done"] == 2 and not summary["failed"]
    plane = io.read_layers(tmp_path / "plane" / "frame_0000.exr", ("visibility", "bent_normal", "multibounce"))
    assert torch.allclose(plane["visibility"], torch.ones(1, 1, 24, 32), atol=2e-3)
    corner = io.read_layers(tmp_path / "corner" / "frame_0000.exr", ("visibility",))
    assert float(corner["visibility"].mean()) < 0.99
    # the rendered G-buffers are kept, and pass inspect's checks
    assert cli.main(["inspect", str(tmp_path / "gbuffers" / "corner" / "frame_0000.exr")]) == 0
    # the lit frame of the demo's shading block: linear HDR (the sky and the sun above 1), and its PNG
    lit = io.read_layers(tmp_path / "corner" / "frame_0000.exr", ("radiance",))["radiance"]
    assert lit.shape == (1, 3, 24, 32) and float(lit.min()) >= 0 and float(lit.max()) > 1.0
    assert (tmp_path / "corner" / "frame_0000_lit.png").stat().st_size > 0
    # the labelled sheet: 320 pixels of width per panel whatever the render size (normals, albedo, GTAO,
    # multi-bounce, GTSO, the lit frame, ground truth, error map with its colour bar)
    from PIL import Image

    with Image.open(tmp_path / "corner" / "frame_0000_sheet.png") as sheet:
        assert sheet.size[0] == (8 if HAS_EMBREE else 6) * 320 and sheet.size[1] > 240


def test_bad_arguments(tmp_path):
    from torchocc import cli

    out = tmp_path / "x"
    with pytest.raises(SystemExit):
        cli.main(["render-scenes", "--out", str(out), "--size", "big"])
    with pytest.raises(SystemExit, match="unknown scene"):
        cli.main(["render-scenes", "--out", str(out), "--scenes", "nope"])
    assert not out.exists()  # a refused command writes nothing
