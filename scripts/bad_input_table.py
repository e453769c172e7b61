"""What each broken input gets from the API, `torchocc inspect` and `torchocc run`: the table of
docs/gbuffers.md ("Bad input"), made by running every case for real.

Each case is one bad frame written as a torchocc EXR beside a good one (the `box` scene, 32x24),
then read three ways: ``torchocc.gtao`` on the tensors, ``torchocc inspect FILE`` and ``torchocc
run`` over the folder. The table has the message, the exit statuses and what the run wrote.

    python scripts/bad_input_table.py --out docs/results       # ~1 min
"""

from __future__ import annotations

import argparse
import contextlib
import io as _io
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from bad_inputs import CASES  # noqa: E402

import torchocc  # noqa: E402
from torchocc import io, scenes  # noqa: E402
from torchocc.cli import main as cli  # noqa: E402


def _capture(argv):
    out, err = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = cli(argv)
    return status, out.getvalue() + err.getvalue()


def _write_raw(path, d, n, k):
    io.write_exr(path, {"Z": d[0, 0].float(), "N.x": n[0, 0].float(), "N.y": n[0, 1].float(), "N.z": n[0, 2].float()},
                 {"torchocc.layout": io.LAYOUT_VERSION, "torchocc.intrinsics": k[0].double().numpy()})


def _file_cases(tmp: Path, g):
    """Cases that live in files: (name, writer of frame_0001.exr, config text)."""
    low = "gtao: {preset: low}\noutputs: [visibility]\n"

    def truncated(path):
        io.write_gbuffer(path, g)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])

    def missing_channel(path):
        io.write_exr(path, {"Z": g.depth[0], "N.x": g.normal[0, 0], "N.y": g.normal[0, 1]},
                     {"torchocc.intrinsics": g.intrinsics[0].double().numpy()})

    def tiny(path):
        io.write_gbuffer(path, torchocc.GBuffer(g.depth[..., 12:13, 16:17], g.normal[..., 12:13, 16:17],
                                                torchocc.camera.intrinsics_from_fov(1.0, 1, 1)))

    def nan_output(path):
        k = g.intrinsics.clone()
        k[..., 0, 0] = 0.0
        _write_raw(path, g.depth, g.normal, k)

    paper = (ROOT / "configs" / "paper.yaml").read_text()
    return [("truncated EXR", truncated, low), ("a missing channel (N.z)", missing_channel, low),
            ("a 1x1 frame under configs/paper.yaml", tiny, paper),
            ("zero focal length with `input: {checks: false}` (NaN output)", nan_output, low + "input: {checks: false}\n")]


def run(out_dir: Path | None) -> list:
    g, _ = scenes.render("box", 32, 24)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = []
        for name, (change, _) in CASES.items():
            d, n, k = change(g.depth, g.normal, g.intrinsics)
            try:
                torchocc.gtao(d, n, k, radius=1.0)
                api = "accepted"
            except torchocc.InputError as exc:
                api = str(exc)
            cases.append((name, lambda p, d=d, n=n, k=k: _write_raw(p, d, n, k), "gtao: {preset: low}\noutputs: [visibility]\n",
                          api))
        for name, writer, config in _file_cases(tmp, g):
            cases.append((name, writer, config, "-"))
        try:
            torchocc.gtao(g.depth.transpose(-1, -2), g.normal, g.intrinsics)
        except torchocc.InputError as exc:
            rows.append({"input": "a transposed depth (B,1,W,H)", "api": str(exc), "inspect": "-", "run": "-",
                         "run_status": "-", "written": "-"})
        for i, (name, writer, config, api) in enumerate(cases):
            folder = tmp / f"case{i}" / "in"
            folder.mkdir(parents=True)
            io.write_gbuffer(folder / "frame_0000.exr", g)
            writer(folder / "frame_0001.exr")
            status_i, text = _capture(["inspect", str(folder / "frame_0001.exr")])
            verdict = [line.strip() for line in text.splitlines() if line.strip().startswith(("refused:", "unreadable:",
                                                                                            "checks passed"))]
            cfg = tmp / f"case{i}" / "cfg.yaml"
            cfg.write_text(config)
            out = tmp / f"case{i}" / "out"
            status_r, _ = _capture(["run", str(cfg), "--input", str(folder), "--out", str(out), "--no-progress"])
            summary = json.loads((out / "summary.json").read_text())
            written = sorted(str(p.relative_to(out)) for p in out.rglob("*.exr"))
            rows.append({"input": name, "api": api.replace(str(tmp), "…"), "inspect": f"exit {status_i}: " +
                         " ".join(verdict).replace(str(tmp), "…"),
                         "run": "; ".join(f["reason"] for f in summary["failed"]).replace(str(tmp), "…"),
                         "run_status": status_r, "written": ", ".join(written) + f" (done {summary['done']}, failed "
                                                                                 f"{len(summary['failed'])})"})
    lines = ["# Bad input: what the API, `torchocc inspect` and `torchocc run` say", "",
             "`python scripts/bad_input_table.py --out docs/results`: each bad frame (`frame_0001.exr`) beside a good "
             "one (`frame_0000.exr`, the `box` scene at 32x24). `…` is the case's temporary folder.", "",
             "| input | `gtao()` | `torchocc inspect` | `torchocc run`: reason in summary.json | run exit | written |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [r["input"], r["api"], r["inspect"], r["run"], str(r["run_status"]), r["written"]]
        lines.append("| " + " | ".join(c.replace("|", "\\|").replace("\n", " ") for c in cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "bad_inputs.md").write_text(text)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None)
    run(parser.parse_args().out)
