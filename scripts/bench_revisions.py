"""Time one gtao call at two revisions of this repository, alternating, in fresh processes.

A change to the kernel that saves 5% cannot be seen in two runs of ``bench_speed.py`` minutes
apart: on a shared 2-core machine their timings move by 20% and more between runs. Here each
round runs every revision once, in alternating order, each in a process of its own (import,
warm-up call, then the median of ``--calls`` calls), and the report is the median over rounds
per revision and their ratio.

    python scripts/bench_revisions.py fe5f88f HEAD                      # the default preset at 1080p
    python scripts/bench_revisions.py fe5f88f HEAD --case horizon-scan --case bitmask-scan --rounds 6
    python scripts/bench_revisions.py HEAD WORKTREE --out docs/results  # WORKTREE: the files as they are

Each revision other than WORKTREE is checked out (``git worktree add --detach``) into a temporary
folder that is removed afterwards. The inputs are ``torchocc.evaluation.synthetic_inputs`` (no
renderer needed), optionally with the top of the frame off the surfaces (``--sky``), or a built-in
scene rendered once (``--scene table``).
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# the call each case times (the options are applied over the "high" preset where it says so)
CASES = {
    "bitmask-preset": "dict(PRESETS['high'], backend='kernel')",
    "horizon-preset": "dict(PRESETS['high'], occlusion='horizon', backend='kernel')",
    "bitmask-scan": "dict(PRESETS['high'], spatial_filter=False, backend='kernel')",
    "horizon-scan": "dict(PRESETS['high'], occlusion='horizon', spatial_filter=False, backend='kernel')",
    "horizon-fixed": "dict(slices=2, steps=16, occlusion='horizon', step_power=1.5, backend='kernel')",
    "bitmask-preset-bent": "dict(PRESETS['high'], bent_normals=True, backend='kernel')",
    "bitmask-preset-transfer": "dict(PRESETS['high'], transfer='sh2', backend='kernel')",
    # the AO with its slice record, then GTSO from the slices (roughness 0.3)
    "bitmask-preset-gtso": "dict(PRESETS['high'], backend='kernel')",
    # GTSO from the slices alone (the record computed once, before the timed calls)
    "gtso-only": "dict(PRESETS['high'], backend='kernel')",
}

CHILD = """
import json, statistics, sys, time, torch
import torchocc
from torchocc.evaluation import synthetic_inputs
from torchocc.options import PRESETS
width, height, sky, calls = {width}, {height}, {sky}, {calls}
if {scene!r}:  # a rendered G-buffer, saved once by the parent
    depth, normal, k = torch.load({scene_file!r})
else:
    depth, normal, k, _ = synthetic_inputs(width, height)
if sky > 0:
    depth = depth.clone()
    depth[:, :, : int(sky * height)] = float("inf")
options = {options}


record = torchocc.gtao(depth, normal, k, return_slices=True, **options) if {gtso_only} else None


def call():
    if not {gtso}:
        return torchocc.gtao(depth, normal, k, **options)
    result = record or torchocc.gtao(depth, normal, k, return_slices=True, **options)
    return torchocc.gtso(result.visibility, normal, normal, torch.full_like(depth, 0.3), depth, k, method="bitmask",
                         slices=result.slices)


call()
times = []
for _ in range(calls):
    start = time.perf_counter()
    call()
    times.append(time.perf_counter() - start)
print(json.dumps(statistics.median(times)))
"""


def checkout(rev: str, into: str) -> str:
    """The folder whose ``torchocc`` package is revision ``rev`` (the repository itself for WORKTREE)."""
    if rev == "WORKTREE":
        return ROOT
    path = os.path.join(into, rev.replace("/", "_"))
    subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-f", path, rev], check=True,
                   capture_output=True, text=True)
    return path


def render_scene(name: str, width: int, height: int, path: str) -> None:
    """Render ``name`` with this checkout's renderer and save its depth, normal and intrinsics."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    sys.path.insert(0, ROOT)
    import torch

    from torchocc import scenes

    gbuffer, _ = scenes.render(name, width, height)
    torch.save((gbuffer.depth, gbuffer.normal, gbuffer.intrinsics), path)


def time_once(path: str, case: str, args) -> float:
    code = CHILD.format(width=args.width, height=args.height, sky=args.sky, calls=args.calls, options=CASES[case],
                        gtso=case.endswith("-gtso") or case == "gtso-only", gtso_only=case == "gtso-only",
                        scene=args.scene or "", scene_file=args.scene_file)
    env = {**os.environ, "PYTHONPATH": path}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, cwd=path)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("revs", nargs=2, help="two git revisions (or WORKTREE)")
    parser.add_argument("--case", choices=sorted(CASES), action="append",
                        help="what to time (repeat for several; default bitmask-preset)")
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--sky", type=float, default=0.0, help="fraction of the rows, from the top, off the surfaces")
    parser.add_argument("--scene", help="a built-in scene (rendered once at the size) instead of the synthetic inputs")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--calls", type=int, default=5, help="timed calls per process (the median is kept)")
    parser.add_argument("--out", help="a folder: write bench_revisions_<tag>.json and .md there")
    parser.add_argument("--tag", default="", help="the report's name: bench_revisions_<tag>")
    args = parser.parse_args()
    cases = args.case or ["bitmask-preset"]
    a, b = args.revs

    temp = tempfile.mkdtemp(prefix="torchocc-revs-")
    paths = []
    results = []
    args.scene_file = os.path.join(temp, "scene.pt")
    try:
        if args.scene:
            render_scene(args.scene, args.width, args.height, args.scene_file)
        paths = [checkout(rev, temp) for rev in args.revs]
        for case in cases:
            times: dict = {rev: [] for rev in args.revs}
            for round_index in range(args.rounds):
                order = list(zip(args.revs, paths))
                if round_index % 2:
                    order.reverse()
                for rev, path in order:
                    seconds = time_once(path, case, args)
                    times[rev].append(seconds)
                    print(f"{case} round {round_index + 1} {rev}: {seconds * 1000:.0f} ms", flush=True)
            medians = {rev: statistics.median(t) for rev, t in times.items()}
            results.append({"case": case, "options": CASES[case], "times_s": times, "median_s": medians,
                            "ratio": medians[b] / medians[a]})
            print(f"{case}: {a} {medians[a] * 1000:.0f} ms, {b} {medians[b] * 1000:.0f} ms, "
                  f"{b}/{a} = {medians[b] / medians[a]:.3f}", flush=True)
    finally:
        for path in paths:
            if path != ROOT:
                subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", path], capture_output=True)
        shutil.rmtree(temp, ignore_errors=True)
    if args.out:
        sys.path.insert(0, ROOT)
        from torchocc.evaluation import machine, write_report

        command = "python scripts/bench_revisions.py " + " ".join(sys.argv[1:])
        report = {"command": command, "machine": machine(), "revisions": args.revs, "size": f"{args.width}x{args.height}",
                  "scene": args.scene,
                  "sky": args.sky, "rounds": args.rounds, "calls": args.calls, "cases": results}
        lines = [f"Command: `{command}`; machine {report['machine']['platform']}, {report['machine']['threads']} threads; "
                 f"{args.width}x{args.height}" + (f", the scene {args.scene}" if args.scene else ", the synthetic inputs")
                 + (f", the top {args.sky:.0%} of the rows off the surfaces" if args.sky else "")
                 + f"; {args.rounds} rounds, each revision once per round in alternating order, each in a fresh process "
                 f"(the median of {args.calls} calls after a warm-up). Cases: scripts/bench_revisions.py.", "",
                 f"| case | {a} | {b} | {b} / {a} | {a}, each round | {b}, each round |", "|---|---|---|---|---|---|"]
        for r in results:
            m, t = r["median_s"], r["times_s"]
            lines.append(f"| {r['case']} | {m[a] * 1000:.0f} ms | {m[b] * 1000:.0f} ms | {r['ratio']:.3f} | "
                         + ", ".join(f"{x * 1000:.0f}" for x in t[a]) + " | " + ", ".join(f"{x * 1000:.0f}" for x in t[b]) + " |")
        write_report(args.out, "bench_revisions" + (f"_{args.tag}" if args.tag else ""), report, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
