import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import ROOT, needs_exr, needs_render

import torchocc

pytestmark = [needs_exr, needs_render]

CONFIG = """
gtao:
  preset: low
  radius: 1.0
temporal: true
outputs: [visibility, multibounce]
"""


@pytest.fixture()
def inputs(tmp_path, scene_cache):
    from torchocc import io

    seq_a = tmp_path / "in" / "seqA"
    seq_b = tmp_path / "in" / "seqB"
    for f in range(3):
        g, _ = scene_cache("corner", 32, 24, f)
        io.write_gbuffer(seq_a / f"frame_{f:04d}.exr", g, frame=f)
    (seq_a / "frame_0003.exr").write_bytes(b"\x76\x2f\x31\x01" + b"garbage" * 10)  # corrupt (EXR magic, no content)
    g, _ = scene_cache("corner", 32, 24, 4)
    io.write_gbuffer(seq_a / "frame_0004.exr", g, frame=4)
    for f in range(2):
        g, _ = scene_cache("box", 32, 24, f)
        io.write_gbuffer(seq_b / f"frame_{f:04d}.exr", g.replace(world_from_view=None), frame=f)
    # a frame missing a channel
    g, _ = scene_cache("box", 32, 24, 2)
    io.write_exr(seq_b / "frame_0002.exr", {"Z": g.depth[0], "N.x": g.normal[0, 0], "N.y": g.normal[0, 1]},
                 {"torchocc.intrinsics": g.intrinsics[0].double().numpy()})
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(CONFIG)
    return tmp_path, cfg


def _run(args, **kw):
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", "torchocc.cli", *args], capture_output=True, text=True, env=env, **kw)


def test_run_survives_bad_frames_and_outputs_are_correct(inputs):
    from torchocc import OcclusionPipeline, io
    from torchocc.config import load_config

    tmp, cfg = inputs
    out = tmp / "out"
    res = _run(["run", str(cfg), "--input", str(tmp / "in"), "--out", str(out), "--batch", "2"])
    assert res.returncode == 1, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 8 and summary["done"] == 6 and len(summary["failed"]) == 2
    reasons = {Path(f["source"]).name + "@" + f["sequence"]: f["reason"] for f in summary["failed"]}
    assert "truncated" in reasons["frame_0003.exr@seqA"]
    assert "missing channel 'N.z'" in reasons["frame_0002.exr@seqB"]
    assert (out / "config.resolved.yaml").is_file()
    # outputs equal the pipeline run directly on the same frames (history restarts after the bad frame)
    config = load_config(cfg)
    pipe = OcclusionPipeline(config.pipeline)
    for f in (0, 1, 2):
        g = torchocc.read_gbuffer(tmp / "in" / "seqA" / f"frame_{f:04d}.exr")
        expected = pipe(g, frame=f)
        got = io.read_layers(out / "seqA" / f"frame_{f:04d}.exr", ("visibility", "multibounce"))
        assert torch.allclose(got["visibility"], expected["visibility"], atol=1e-3)
        assert torch.allclose(got["multibounce"], expected["multibounce"], atol=2e-3)
    fresh = OcclusionPipeline(config.pipeline)
    g4 = torchocc.read_gbuffer(tmp / "in" / "seqA" / "frame_0004.exr")
    got = io.read_layers(out / "seqA" / "frame_0004.exr", ("visibility",))
    assert torch.allclose(got["visibility"], fresh(g4, frame=4)["visibility"], atol=1e-3)
    assert not list(out.rglob("*.tmp*"))


def test_paper_config_in_batch_equals_the_pipeline_frame_by_frame(tmp_path, scene_cache):
    """configs/paper.yaml through ``torchocc run`` (two sequences in one batch, one starting at an odd
    frame, so the lanes' 4x4 windows alternate out of step) against OcclusionPipeline called frame by
    frame with int frames. Catches the window not alternating for the batch's tensor of frames (that
    bug gave a max difference of 0.56); float outputs, and the batch of two lanes computes what the
    pipeline computes on one (measured max difference 0.0; 1e-5 leaves room for float32 reordering)."""
    from torchocc import OcclusionPipeline, io
    from torchocc.config import load_config

    seqs = {"seqA": ("corner", range(0, 4)), "seqB": ("box", range(1, 5))}
    for seq, (scene, frames) in seqs.items():
        for f in frames:
            g, _ = scene_cache(scene, 48, 32, f)
            io.write_gbuffer(tmp_path / "in" / seq / f"frame_{f:04d}.exr", g, frame=f)
    cfg = tmp_path / "paper.yaml"
    cfg.write_text((ROOT / "configs" / "paper.yaml").read_text() + "\nhalf_outputs: false\n")
    out = tmp_path / "out"
    res = _run(["run", str(cfg), "--input", str(tmp_path / "in"), "--out", str(out), "--batch", "2", "--no-progress"])
    assert res.returncode == 0, res.stdout + res.stderr
    config = load_config(cfg)
    layers = config.outputs
    assert set(layers) == {"visibility", "multibounce", "specular_occlusion"}
    worst = 0.0
    for seq, (_, frames) in seqs.items():
        pipe = OcclusionPipeline(config.pipeline)
        for f in frames:
            g = torchocc.read_gbuffer(tmp_path / "in" / seq / f"frame_{f:04d}.exr")
            expected = pipe(g, frame=f)
            assert pipe.stages == ["downsample", "gtao", "spatial", "temporal", "upsample", "multibounce", "gtso"]
            got = io.read_layers(out / seq / f"frame_{f:04d}.exr", layers)
            for name in layers:
                worst = max(worst, float((got[name] - expected[name]).abs().max()))
    assert worst <= 1e-5, worst


def test_resume_skips_complete_frames_and_redoes_incomplete(inputs):
    tmp, cfg = inputs
    out = tmp / "out"
    good = ["--input", str(tmp / "in" / "seqA" / "frame_000[0-2].exr")]
    assert _run(["run", str(cfg), *good, "--out", str(out)]).returncode == 0
    done = sorted((out / "seqA").glob("*.exr"))
    assert len(done) == 3
    # simulate an interrupted run: one output lost, one truncated
    done[1].unlink()
    data = done[2].read_bytes()
    done[2].write_bytes(data[: len(data) // 2])
    before = done[0].stat().st_mtime_ns
    time.sleep(0.01)
    res = _run(["run", str(cfg), *good, "--out", str(out), "--resume"])
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == 1 and summary["done"] == 2
    assert done[0].stat().st_mtime_ns == before  # not recomputed
    from torchocc.batch import output_complete

    assert all(output_complete(p, ("visibility", "multibounce")) for p in done)


def test_ctrl_c_leaves_no_partial_file_and_resume_finishes(tmp_path):
    cfg = tmp_path / "slow.yaml"
    cfg.write_text("gtao:\n  preset: ultra\noutputs: [visibility]\n")
    out = tmp_path / "out"
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
    args = [sys.executable, "-m", "torchocc.cli", "run", str(cfg), "--input", "scene:spheres", "--scene-frames", "40",
            "--scene-size", "96x72", "--out", str(out), "--no-progress"]
    # A shell starts background jobs with SIGINT ignored, and Python then installs no handler for it:
    # restore the default in the child so that the interrupt is delivered however pytest was started.
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "scene_spheres").glob("frame_*.exr"))) < 2:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    partial = len(list((out / "scene_spheres").glob("frame_*.exr")))
    assert 2 <= partial < 40
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    res = subprocess.run(args + ["--resume"], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] >= partial and summary["skipped"] + summary["done"] == 40


def test_two_rank_torchrun_covers_every_sequence_once(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("gtao:\n  preset: low\noutputs: [visibility]\n")
    out = tmp_path / "out"
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl", "OMP_NUM_THREADS": "1"}
    scenes_in = ["scene:plane", "scene:corner", "scene:box", "scene:stairs", "scene:spheres"]
    args = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517", "-m", "torchocc.cli",
            "run", str(cfg), "--scene-frames", "2", "--scene-size", "32x24", "--out", str(out), "--no-progress"]
    for s in scenes_in:
        args += ["--input", s]
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    merged = json.loads((out / "summary.json").read_text())
    assert merged["world_size"] == 2 and merged["frames"] == 10 and merged["done"] == 10
    seen = [s for r in merged["ranks"] for s in r["sequences"]]
    assert sorted(seen) == sorted(f"scene_{s.split(':')[1]}" for s in scenes_in)  # each exactly once
    assert all(r["sequences"] for r in merged["ranks"])  # both ranks got work
    assert len(list(out.rglob("frame_*.exr"))) == 10


def test_cli_reports_bad_config_and_missing_input(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("resolution: -1\n")
    res = _run(["run", str(bad), "--input", "scene:plane", "--out", str(tmp_path / "o")])
    assert res.returncode == 2 and "resolution" in res.stderr and "bad.yaml" in res.stderr
    res = _run(["run", str(ROOT / "configs" / "demo.yaml"), "--input", str(tmp_path / "nothing_here"), "--out", str(tmp_path / "o")])
    assert res.returncode == 2 and "no such file or folder" in res.stderr
    # an empty folder and a pattern that matches nothing are errors too, not "0 done"
    (tmp_path / "empty").mkdir()
    res = _run(["run", str(ROOT / "configs" / "demo.yaml"), "--input", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert res.returncode == 2 and "empty: the folder holds no G-buffer frames (looked for *.exr" in res.stderr
    res = _run(["run", str(ROOT / "configs" / "demo.yaml"), "--input", str(tmp_path / "empty" / "*.exr"), "--out",
                str(tmp_path / "o")])
    assert res.returncode == 2 and "the pattern matches no .exr file" in res.stderr


def test_run_bitmask_config_writes_the_specular_occlusion_of_the_pipeline(tmp_path, scene_cache):
    """configs/bitmask.yaml through ``torchocc run``: the G-buffer's second depth layer and roughness
    survive the EXR round trip, and the written specular occlusion is the pipeline's on the frame
    read back (within the float16 storage of the outputs)."""
    from torchocc import OcclusionPipeline, io
    from torchocc.config import load_config

    g, _ = scene_cache("table", 48, 36)
    src = tmp_path / "in" / "table" / "frame_0000.exr"
    io.write_gbuffer(src, g, frame=0)
    out = tmp_path / "out"
    res = _run(["run", str(ROOT / "configs" / "bitmask.yaml"), "--input", str(tmp_path / "in"), "--out", str(out)])
    assert res.returncode == 0, res.stdout + res.stderr
    read = torchocc.read_gbuffer(src)
    assert read.back_depth is not None and read.roughness is not None
    expected = OcclusionPipeline(load_config(ROOT / "configs" / "bitmask.yaml").pipeline)(read, frame=0)
    got = io.read_layers(out / "table" / "frame_0000.exr", ("specular_occlusion",))
    assert float(expected["specular_occlusion"].min()) < 0.5  # under the table top
    assert torch.allclose(got["specular_occlusion"], expected["specular_occlusion"], atol=1e-3)


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_outputs(tmp_path, scene_cache):
    """A 12-frame sequence with temporal accumulation, killed with SIGKILL (no handler runs) after
    3 and after 7 outputs, then resumed: every output equals the uninterrupted run's. Without the
    accumulator's checkpoint the resumed frames restarted their history and differed by up to 0.95
    here: 0.24 after 3 frames). Float outputs; the computation is the same, so the
    measured difference is 0 (the bound 1e-6 leaves room for float reordering only)."""
    from torchocc import io

    for f in range(12):
        g, _ = scene_cache("corner", 96, 72, f)
        io.write_gbuffer(tmp_path / "in" / "seq" / f"frame_{f:04d}.exr", g, frame=f)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("gtao: {preset: high, radius: 1.0}\ntemporal: true\noutputs: [visibility, bent_normal]\n"
                   "half_outputs: false\n")
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}

    def args(out):
        return [sys.executable, "-m", "torchocc.cli", "run", str(cfg), "--input", str(tmp_path / "in"), "--out", str(out),
                "--no-progress"]

    reference = tmp_path / "reference"
    assert subprocess.run(args(reference), env=env, capture_output=True, text=True).returncode == 0
    layers = ("visibility", "bent_normal")
    for kill_after in (3, 7):
        out = tmp_path / f"killed{kill_after}"
        proc = subprocess.Popen(args(out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        while time.time() < deadline and len(list((out / "seq").glob("frame_*.exr"))) < kill_after:
            time.sleep(0.005)
        proc.kill()
        proc.wait()
        written = len(list((out / "seq").glob("frame_*.exr")))
        assert kill_after <= written < 12, written  # killed mid-sequence
        res = subprocess.run(args(out) + ["--resume"], env=env, capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        summary = json.loads((out / "summary.json").read_text())
        assert summary["skipped"] + summary["done"] == 12 and summary["skipped"] >= kill_after - 1, summary
        worst = 0.0
        for f in range(12):
            got = io.read_layers(out / "seq" / f"frame_{f:04d}.exr", layers)
            want = io.read_layers(reference / "seq" / f"frame_{f:04d}.exr", layers)
            worst = max(worst, max(float((got[k] - want[k]).abs().max()) for k in layers))
        assert worst <= 1e-6, (kill_after, worst)
        assert not [p for p in out.rglob("*") if ".tmp" in p.name]
