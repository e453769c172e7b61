"""GTAO estimator report: error against the heightfield Monte Carlo reference, noise options,
and eager time per frame.

    python scripts/gtao_report.py --out docs/results            # full report (~10 min on 2 cores)
    python scripts/gtao_report.py --quick --out /tmp/report      # small sizes, a smoke run

Writes ``gtao_report.json`` and ``gtao_report.md``. Errors are against
``torchocc.reference.heightfield_ao`` with an unbounded radius (the estimator runs with
``radius=inf``, ``falloff=0``): they isolate the estimator and its depth reads from the
heightfield assumption, which the mesh ground truth measures separately. (At a finite radius
the two also differ inside quads that span a depth discontinuity, where the interpolated
sub-pixel "skirt" is sampled at different places.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import machine, write_report
from torchocc.gtao import DEPTH_SAMPLING, PRESETS
from torchocc.metrics import error_metrics
from torchocc.reference import heightfield_ao


def errors(estimate: torch.Tensor, reference: torch.Tensor, valid: torch.Tensor) -> dict:
    m = error_metrics(estimate, reference, valid, perceptual=True)
    return {k: m[k] for k in ("mae", "bias", "rmse", "ssim", "flip")}


def time_call(fn, repeats: int) -> dict:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": repeats}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="96x72", help="size for the error runs")
    parser.add_argument("--spp", type=int, default=256, help="reference rays per pixel")
    parser.add_argument("--radius", type=float, default=math.inf, help="radius of the error runs")
    parser.add_argument("--timing-radius", type=float, default=1.0)
    parser.add_argument("--timing-sizes", default="640x480,1920x1080")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for a smoke run")
    parser.add_argument("--timing-only", action="store_true",
                        help="rerun only the timings (on a quiet machine), keeping the error tables of --out")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp, args.timing_sizes, args.repeats = "48x36", 64, "64x48", 1
    width, height = (int(v) for v in args.size.split("x"))
    torch.set_grad_enabled(False)
    report = {
        "machine": machine(),
        "command": "python scripts/gtao_report.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
        "size": [width, height], "spp": args.spp, "radius": args.radius,
        "depth_sampling": {}, "presets": {}, "noise": {}, "timing": {},
    }
    names = scenes.procedural_names()
    if args.timing_only:
        with open(os.path.join(args.out, "gtao_report.json")) as f:
            previous = json.load(f)
        for key in ("depth_sampling", "presets", "noise", "size", "spp", "radius"):
            report[key] = previous[key]
        report["timing"] = timings(args)
        write(report, names, args.out)
        return
    data = {}
    for name in names:
        g, _ = scenes.render(name, width, height)
        ref = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=args.radius, spp=args.spp, seed=3)
        data[name] = (g, ref, g.depth > 0)
        print(f"reference {name} done", flush=True)

    # 1. depth-sampling options, at an exhaustive setting and at 4x8 with fixed directions
    for mode in DEPTH_SAMPLING:
        rows = {}
        for setting, opts in (("exhaustive", dict(slices=32, steps="all")), ("4x8, fixed directions", dict(slices=4, steps=8))):
            per_scene = {}
            for name, (g, ref, valid) in data.items():
                v = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=args.radius, falloff=0.0,
                                  depth_sampling=mode, **opts).visibility
                per_scene[name] = errors(v, ref, valid)
            rows[setting] = per_scene
        report["depth_sampling"][mode] = rows
        print(f"depth sampling {mode} done", flush=True)

    # 2. presets (default depth sampling), single frame, as the presets run (noise and the 4x4
    # filter where they have them), and "high" with fixed slice directions for comparison
    for preset, opts in [*PRESETS.items(), ("high, noise none", dict(PRESETS["high"], noise="none", spatial_filter=False))]:
        per_scene = {}
        for name, (g, ref, valid) in data.items():
            v = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=args.radius, falloff=0.0, **opts).visibility
            per_scene[name] = errors(v, ref, valid)
        report["presets"][preset] = per_scene
        print(f"preset {preset} done", flush=True)

    # 3. noise: 1 slice x 6 steps, averaged over N frames and a 4x4 box (what the paper's
    # spatial + temporal filters gather), against the 32-slice estimate with the same steps.
    for noise in ("paper", "r2"):
        per_n = {}
        for frames in (1, 6, 24):
            per_scene = {}
            for name, (g, _, valid) in data.items():
                target = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=args.radius, slices=32, steps=6,
                                       falloff=0.0).visibility
                acc = torch.zeros_like(target)
                for f in range(frames):
                    acc += torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=args.radius, slices=1, steps=6,
                                         falloff=0.0, noise=noise, frame=f, clamp=False).visibility
                box = torch.nn.functional.avg_pool2d(acc / frames, 4, stride=1, padding=0)
                target_box = torch.nn.functional.avg_pool2d(target, 4, stride=1, padding=0)
                valid_box = torch.nn.functional.avg_pool2d(valid.double(), 4, stride=1) == 1
                per_scene[name] = errors(box.clamp(0, 1), target_box, valid_box)
            per_n[str(frames)] = per_scene
        report["noise"][noise] = per_n
        print(f"noise {noise} done", flush=True)

    report["timing"] = timings(args)
    write(report, names, args.out)


def timings(args) -> dict:
    """Eager time per frame of every preset (median of repeats, spheres scene)."""
    out = {}
    for size in args.timing_sizes.split(","):
        tw, th = (int(v) for v in size.split("x"))
        g, _ = scenes.render("spheres", tw, th)
        row = {}
        for preset, opts in PRESETS.items():
            if preset == "reference" and tw * th > 64 * 48:
                continue  # minutes per frame on 2 cores (4096 samples per pixel): not a real-time setting
            module = torchocc.GTAO(radius=args.timing_radius, **opts)
            row[preset] = time_call(lambda m=module, g=g: m(g.depth, g.normal, g.intrinsics), args.repeats)
            print(f"timing {size} {preset}: {row[preset]['median_s'] * 1000:.0f} ms", flush=True)
        out[size] = row
    return out


def write(report: dict, names: list, out_dir: str) -> None:
    write_report(out_dir, "gtao_report", report, markdown(report, names))


def _mean(per_scene: dict, key: str = "mae") -> float:
    return statistics.mean(v[key] for v in per_scene.values())


def markdown(report: dict, names: list[str]) -> str:
    lines = [f"Command: `{report['command']}`; machine: {report['machine']['platform']}, "
             f"{report['machine']['threads']} threads, torch {report['machine']['torch']}. "
             f"Size {report['size'][0]}x{report['size'][1]}, radius {report['radius']}, reference {report['spp']} spp.", ""]
    head = "| " + " | ".join(names) + " | mean |"
    sep = "|---" * (len(names) + 2) + "|"
    lines += ["**Depth sampling** (MAE against the heightfield reference, falloff 0)", "",
              "| option | setting " + head, "|---" + sep]
    for mode, rows in report["depth_sampling"].items():
        for setting, per in rows.items():
            lines.append(f"| {mode} | {setting} | " + " | ".join(f"{per[n]['mae']:.4f}" for n in names) + f" | {_mean(per):.4f} |")
    if all("flip" in v for rows in report["depth_sampling"].values() for per in rows.values() for v in per.values()):
        lines += ["", "**Depth sampling, perceptual** (MAE / SSIM / FLIP, mean over the scenes)", "",
                  "| option | " + " | ".join(next(iter(report["depth_sampling"].values()))) + " |",
                  "|---" * (1 + len(next(iter(report["depth_sampling"].values())))) + "|"]
        for mode, rows in report["depth_sampling"].items():
            lines.append(f"| {mode} | " + " | ".join(f"{_mean(per):.4f} / {_mean(per, 'ssim'):.3f} / {_mean(per, 'flip'):.4f}"
                                                     for per in rows.values()) + " |")
    lines += ["", "**Presets** (MAE / bias against the heightfield reference, one frame, each preset's noise and filter)", "",
              "| preset " + head, sep]
    for preset, per in report["presets"].items():
        lines.append(f"| {preset} | " + " | ".join(f"{per[n]['mae']:.4f} / {per[n]['bias']:+.4f}" for n in names)
                     + f" | {_mean(per):.4f} |")
    if all("flip" in v for per in report["presets"].values() for v in per.values()):
        lines += ["", "**Presets, perceptual** (mean over the scenes; SSIM: higher is better, FLIP: lower is better)", "",
                  "| preset | MAE | SSIM | FLIP |", "|---|---|---|---|"]
        for preset, per in report["presets"].items():
            lines.append(f"| {preset} | {_mean(per):.4f} | {_mean(per, 'ssim'):.4f} | {_mean(per, 'flip'):.4f} |")
    lines += ["", "**Noise** (1 slice x 6 steps, mean of N frames then a 4x4 box, MAE against 32 slices x 6 steps)", "",
              "| noise | frames " + head, "|---" + sep]
    for noise, per_n in report["noise"].items():
        for frames, per in per_n.items():
            lines.append(f"| {noise} | {frames} | " + " | ".join(f"{per[n]['mae']:.4f}" for n in names) + f" | {_mean(per):.4f} |")
    lines += ["", "**Eager time per frame** (median of repeats, spheres scene)", "", "| size | " +
              " | ".join(PRESETS) + " |", "|---" * (len(PRESETS) + 1) + "|"]
    for size, row in report["timing"].items():
        lines.append(f"| {size} | " + " | ".join(f"{row[p]['median_s'] * 1000:.0f} ms" if p in row else "-" for p in PRESETS) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
