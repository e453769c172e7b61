"""One validation of a frame (torchocc._checks.frame_problems) behind the API, `torchocc inspect`
and `torchocc run`: each broken input is refused by all three with the same reason, named by
tensor, file or key, and a run records it, goes on with the other frames and exits non-zero.
The table in docs/gbuffers.md ("Bad input") lists these cases and what each writes."""

import json

import pytest
from conftest import needs_exr, needs_render

import torchocc
from torchocc import InputError

from bad_inputs import CASES, _zero_focal  # isort: skip

pytestmark = [needs_exr, needs_render]


def _frame(scene_cache):
    g, _ = scene_cache("box", 32, 24)
    return g


@pytest.mark.parametrize("case", list(CASES))
def test_the_api_refuses_each_broken_frame(scene_cache, case):
    g = _frame(scene_cache)
    change, phrase = CASES[case]
    d, n, k = change(g.depth, g.normal, g.intrinsics)
    with pytest.raises(InputError) as info:
        torchocc.gtao(d, n, k, radius=1.0)
    assert phrase in str(info.value), str(info.value)
    assert "torchocc.set_validation(False)" in str(info.value)  # the API's own way out
    with torchocc.validation(False):  # ... which reads it as it is
        torchocc.gtao(d, n, k, radius=1.0)
    # the good frame passes
    torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=1.0)


@pytest.mark.parametrize("case", list(CASES))
def test_inspect_and_run_give_the_api_verdict(tmp_path, scene_cache, case, capsys):
    """The same reason from `inspect` (exit 1, 'refused') and from `run` (the frame in summary.json's
    failures, no output for it, the good frame beside it done, exit 1), with the config key that
    turns the checks off instead of the Python call."""
    from torchocc import io
    from torchocc.cli import main

    g = _frame(scene_cache)
    change, phrase = CASES[case]
    d, n, k = change(g.depth, g.normal, g.intrinsics)
    folder = tmp_path / "in"
    # written channel by channel: write_gbuffer would store a NaN or inf depth as background
    io.write_exr(folder / "frame_0001.exr", {"Z": d[0, 0].float(), "N.x": n[0, 0].float(), "N.y": n[0, 1].float(),
                                             "N.z": n[0, 2].float()},
                 {"torchocc.layout": io.LAYOUT_VERSION, "torchocc.intrinsics": k[0].double().numpy()})
    io.write_gbuffer(folder / "frame_0000.exr", g)
    assert main(["inspect", str(folder / "frame_0001.exr")]) == 1
    text = capsys.readouterr().out
    assert "refused" in text and phrase in text, text
    assert "--no-checks" in text and "set_validation" not in text
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("gtao: {preset: low}\noutputs: [visibility]\n")
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--input", str(folder), "--out", str(out), "--no-progress"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 1 and len(summary["failed"]) == 1, summary
    reason = summary["failed"][0]["reason"]
    assert phrase in reason and "frame_0001.exr" in reason, reason
    assert "`input: {checks: false}`" in reason and "set_validation" not in reason
    assert (out / "in" / "frame_0000.exr").is_file() and not (out / "in" / "frame_0001.exr").exists()


def test_a_transposed_depth_is_named_as_such(scene_cache):
    g = _frame(scene_cache)
    with pytest.raises(InputError, match=r"depth is \(1, 1, 32, 24\) and normal \(1, 3, 24, 32\): one of them is transposed"):
        torchocc.gtao(g.depth.transpose(-1, -2), g.normal, g.intrinsics)
    with pytest.raises(InputError, match=r"channels-last"):
        torchocc.gtao(g.depth, g.normal.permute(0, 2, 3, 1), g.intrinsics)


def test_frames_too_small_for_the_config_fail_alone(tmp_path, scene_cache):
    """A 1x1 frame under configs/paper.yaml (half resolution) is refused with the minimum size and
    the config key; 0x0 by gtao itself; in a run the other frames are done."""
    from conftest import ROOT

    from torchocc import io
    from torchocc.cli import main

    g = _frame(scene_cache)
    tiny = torchocc.GBuffer(g.depth[..., 12:13, 16:17], g.normal[..., 12:13, 16:17],
                            torchocc.camera.intrinsics_from_fov(1.0, 1, 1), world_from_view=g.world_from_view)
    torchocc.gtao(tiny.depth, tiny.normal, tiny.intrinsics)  # one pixel is a frame gtao computes
    pipe = torchocc.OcclusionPipeline(torchocc.PipelineConfig.paper())
    with pytest.raises(InputError, match=r"the frame is 1x1; it must be at least 2x2 \(resolution: 2"):
        pipe(tiny)
    with pytest.raises(InputError, match="the frame is 0x0"):
        torchocc.gtao(g.depth[..., :0, :0], g.normal[..., :0, :0], g.intrinsics)
    folder = tmp_path / "in"
    io.write_gbuffer(folder / "frame_0000.exr", tiny)
    io.write_gbuffer(folder / "frame_0001.exr", g)
    out = tmp_path / "out"
    assert main(["run", str(ROOT / "configs" / "paper.yaml"), "--input", str(folder), "--out", str(out),
                 "--no-progress"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 1 and "at least 2x2" in summary["failed"][0]["reason"]


def test_a_nan_output_is_a_failed_frame(tmp_path, scene_cache, monkeypatch):
    """A frame whose computed output holds NaN (checks off, a broken K) is recorded as failed and
    writes nothing; it is never 'done'."""
    from torchocc import io
    from torchocc.cli import main

    g = _frame(scene_cache)
    folder = tmp_path / "in"
    d, n, k = _zero_focal(g.depth, g.normal, g.intrinsics)
    with torchocc.validation(False):
        io.write_gbuffer(folder / "frame_0000.exr", torchocc.GBuffer(d, n, k))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("gtao: {preset: low}\noutputs: [visibility]\ninput: {checks: false}\n")
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--input", str(folder), "--out", str(out), "--no-progress"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 0 and "non-finite" in summary["failed"][0]["reason"], summary
    assert not list((out / "in").glob("*.exr")) if (out / "in").exists() else True
