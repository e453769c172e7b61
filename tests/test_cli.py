import json

import pytest

from conftest import needs_exr, needs_render

pytestmark = [needs_render, needs_exr]


def test_render_scenes_writes_exr_and_previews(tmp_path):
    from torchocc import cli, io

    rc = cli.main(["render-scenes", "--out", str(tmp_path), "--size", "32x24", "--scenes", "plane", "box", "--frames", "2"])
    assert rc == 0
    for scene in ("plane", "box"):
        for f in (0, 1):
            g = io.read_gbuffer(tmp_path / scene / f"frame_{f:04d}.exr")
            assert g.depth.shape == (1, 1, 24, 32) and g.has_pose
        assert (tmp_path / scene / "frame_0000_normal.png").stat().st_size > 0


def test_demo_runs_gtao(tmp_path):
    from torchocc import cli, io

    assert cli.main(["demo", "--out", str(tmp_path), "--size", "32x24", "--scenes", "plane", "corner", "--preset", "low"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenes"]["plane"]["mean_visibility"] == pytest.approx(1.0, abs=2e-3)
    assert summary["scenes"]["corner"]["mean_visibility"] < 0.99
    layers = io.read_layers(tmp_path / "corner.exr", ("visibility", "bent_normal"))
    assert layers["visibility"].shape == (1, 1, 24, 32)


def test_bad_arguments():
    from torchocc import cli

    with pytest.raises(SystemExit):
        cli.main(["render-scenes", "--out", "x", "--size", "big"])
    with pytest.raises(SystemExit, match="unknown scene"):
        cli.main(["render-scenes", "--out", "x", "--scenes", "nope"])
