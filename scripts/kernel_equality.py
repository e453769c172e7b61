"""How closely the scan kernel reproduces the torch path, on every built-in scene.

    python scripts/kernel_equality.py --out docs/results     # ~3 min on 2 cores

For each scene (rendered at 96x72, the size tests/test_kernel.py uses) and each configuration
(horizon, with bilinear and with plane reads, and bitmask, with bent normals; the bitmask also with
the second depth layer), in float64
and float32: the largest and the mean difference of the visibility, the largest of the bent
normal, and the share of pixels whose visibility differs by more than 1e-4. The tests' limits are
1.5x the worst figures written here. Writes kernel_equality.json and .md.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import machine, write_report

CONFIGS = {
    "horizon": dict(occlusion="horizon", bent_normals=True),
    # the "high" preset's plane reads: in float32 the kernel reads packed texels (docs/kernel.md)
    "horizon, plane reads": dict(occlusion="horizon", depth_sampling="plane", bent_normals=True),
    "bitmask": dict(occlusion="bitmask", bent_normals=True),
    "bitmask + layer": dict(occlusion="bitmask", bent_normals=True),
}


def compare(gb, dtype, name: str) -> dict:
    options = CONFIGS[name]
    back = gb.back_depth.to(dtype) if name.endswith("layer") and gb.back_depth is not None else None
    args = (gb.depth.to(dtype), gb.normal.to(dtype), gb.intrinsics.to(dtype))
    ref = torchocc.gtao(*args, back_depth=back, backend="torch", **options)
    out = torchocc.gtao(*args, back_depth=back, backend="kernel", **options)
    diff = (ref.visibility - out.visibility).abs()
    return {"max": float(diff.max()), "mean": float(diff.mean()), "flipped": float((diff > 1e-4).double().mean()),
            "bent_max": float((ref.bent_normal - out.bent_normal).abs().max())}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="96x72")
    parser.add_argument("--out", default="docs/results")
    args = parser.parse_args(argv)
    w, h = (int(v) for v in args.size.split("x"))
    rows = []
    for scene in scenes.names():
        gb, _ = scenes.render(scene, w, h)
        for dtype in (torch.float64, torch.float32):
            for name in CONFIGS:
                if name.endswith("layer") and gb.back_depth is None:
                    continue
                row = {"scene": scene, "dtype": str(dtype).replace("torch.", ""), "config": name, **compare(gb, dtype, name)}
                rows.append(row)
                print(row, flush=True)
    worst = {}
    for row in rows:
        key = f"{row['dtype']} {row['config']}"
        entry = worst.setdefault(key, {"max": 0.0, "mean": 0.0, "flipped": 0.0, "bent_max": 0.0})
        for figure in entry:
            entry[figure] = max(entry[figure], row[figure])
    command = "python scripts/kernel_equality.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"# The kernel against the torch path ({len(scenes.names())} scenes at {args.size})", "",
             f"`{command}` on {machine('cpu')['processor'] or 'this machine'} ({torch.get_num_threads()} threads, "
             f"torch {torch.__version__}).", "",
             "Worst over the scenes: visibility (largest and mean absolute difference), share of pixels off by more "
             "than 1e-4, largest bent-normal component difference.", "",
             "| precision, model | max | mean | pixels > 1e-4 | bent normal max |", "|---|---|---|---|---|"]
    lines += [f"| {key} | {e['max']:.2e} | {e['mean']:.2e} | {100 * e['flipped']:.2f}% | {e['bent_max']:.2e} |"
              for key, e in worst.items()]
    write_report(args.out, "kernel_equality", {"rows": rows, "worst": worst, "command": command, "machine": machine("cpu")},
                 "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
