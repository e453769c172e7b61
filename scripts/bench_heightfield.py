"""Speed of the depth-buffer Monte Carlo reference (``torchocc.reference.heightfield_ao``).

    python scripts/bench_heightfield.py --out docs/results
    python scripts/bench_heightfield.py --baseline REV --out docs/results   # also time revision REV

Times ``heightfield_ao`` (with bent normals) on the procedural scenes at 256x192, 8 rays per pixel,
radius inf and 1, and reports seconds per ray per pixel and rays per second. With ``--baseline``,
the same G-buffers also run through the ``heightfield_ao`` of git revision ``REV`` (checked out in a
temporary worktree, in a subprocess) and the table gains its times, the speed-up and the largest
difference between the two revisions' outputs (0 where the march visits the same samples).
Writes ``bench_heightfield.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import scenes
from torchocc.evaluation import machine, write_report

ROOT = Path(__file__).resolve().parent.parent

# Run in a subprocess with another revision's package first on sys.path: times each case and saves
# the outputs. Only heightfield_ao's public signature is assumed.
_CHILD = r"""
import statistics, sys, time, torch
sys.path.insert(0, sys.argv[1])
import torchocc.reference as ref
assert ref.__file__.startswith(sys.argv[1]), ref.__file__
cases = torch.load(sys.argv[2])
out = {}
for key, c in cases.items():
    times = []
    for _ in range(c["repeats"]):
        t = time.perf_counter()
        v, b = ref.heightfield_ao(c["depth"], c["normal"], c["k"], radius=c["radius"], spp=c["spp"], seed=c["seed"],
                                  return_bent_normal=True)
        times.append(time.perf_counter() - t)
    out[key] = {"seconds": statistics.median(times), "visibility": v, "bent_normal": b}
torch.save(out, sys.argv[3])
"""


def _time(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def _baseline(rev: str, cases: dict) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                       capture_output=True)
        try:
            torch.save(cases, Path(tmp) / "cases.pt")
            subprocess.run([sys.executable, "-c", _CHILD, str(tree), str(Path(tmp) / "cases.pt"), str(Path(tmp) / "out.pt")],
                           check=True)
            return torch.load(Path(tmp) / "out.pt")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="256x192")
    parser.add_argument("--spp", type=int, default=8)
    parser.add_argument("--radii", default="inf,1")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--scenes", default=",".join(scenes.procedural_names()))
    parser.add_argument("--baseline", default=None, help="git revision to time as well (e.g. a commit before a change)")
    parser.add_argument("--quick", action="store_true", help="one scene at 64x48, 2 rays per pixel")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp, args.scenes, args.repeats = "64x48", 2, "corner", 1
    width, height = (int(v) for v in args.size.split("x"))
    radii = [float(r) for r in args.radii.split(",")]
    torch.set_grad_enabled(False)
    from torchocc.reference import heightfield_ao

    cases, rows = {}, {}
    for name in args.scenes.split(","):
        g, _ = scenes.render(name, width, height)
        pixels = int((g.depth > 0).sum())
        for radius in radii:
            key = f"{name} r={radius:g}"
            cases[key] = dict(depth=g.depth, normal=g.normal, k=g.intrinsics, radius=radius, spp=args.spp, seed=5,
                              repeats=args.repeats)
            heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=1, seed=5)  # warm-up
            def run(g=g, radius=radius):
                return heightfield_ao(g.depth, g.normal, g.intrinsics, radius=radius, spp=args.spp, seed=5,
                                      return_bent_normal=True)

            seconds, (vis, bent) = _time(run, args.repeats)
            rows[key] = {"seconds": seconds, "seconds_per_spp": seconds / args.spp,
                         "mrays_per_s": pixels * args.spp / seconds / 1e6, "visibility": vis, "bent_normal": bent}
            print(f"{key}: {seconds:.2f} s ({seconds / args.spp * 1000:.0f} ms per ray per pixel)", flush=True)
    if args.baseline:
        base = _baseline(args.baseline, cases)
        for key, row in rows.items():
            b = base[key]
            row["baseline_seconds"] = b["seconds"]
            row["speedup"] = b["seconds"] / row["seconds"]
            row["max_abs_difference"] = max(float((row["visibility"] - b["visibility"]).abs().max()),
                                            float((row["bent_normal"] - b["bent_normal"]).abs().max()))
            print(f"{key}: baseline {b['seconds']:.2f} s, {row['speedup']:.1f}x, max diff {row['max_abs_difference']:.1e}")
    for row in rows.values():
        del row["visibility"], row["bent_normal"]
    command = "python scripts/bench_heightfield.py" + (" --quick" if args.quick else "") + \
        (f" --baseline {args.baseline}" if args.baseline else "") + f" --out {args.out}"
    report = {"command": command, "machine": machine(), "size": [width, height], "spp": args.spp, "radii": radii,
              "baseline": args.baseline, "rows": rows}
    write_report(args.out, "bench_heightfield", report, markdown(report))


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = [f"Command: `{r['command']}`; machine {m['platform']}, {m['threads']} threads, torch {m['torch']}. "
             f"`heightfield_ao` with bent normals at {r['size'][0]}x{r['size'][1]}, {r['spp']} rays per pixel "
             "(median of the repeats).", ""]
    head = "| scene, radius | seconds | ms per ray per pixel | Mrays/s |"
    sep = "|---|---|---|---|"
    if r["baseline"]:
        head += f" baseline ({r['baseline']}) seconds | speed-up | max output difference |"
        sep += "---|---|---|"
    lines += [head, sep]
    for key, row in r["rows"].items():
        line = f"| {key} | {row['seconds']:.2f} | {row['seconds_per_spp'] * 1000:.0f} | {row['mrays_per_s']:.2f} |"
        if r["baseline"]:
            line += f" {row['baseline_seconds']:.2f} | {row['speedup']:.1f}x | {row['max_abs_difference']:.1e} |"
        lines.append(line)
    if r["baseline"]:
        speedups = [row["speedup"] for row in r["rows"].values()]
        total = sum(row["baseline_seconds"] for row in r["rows"].values()) / sum(row["seconds"] for row in r["rows"].values())
        lines += ["", f"Speed-up over all cases (total time): {total:.1f}x; per case {min(speedups):.1f}x to "
                  f"{max(speedups):.1f}x (geometric mean {math.exp(statistics.mean(math.log(s) for s in speedups)):.1f}x)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
