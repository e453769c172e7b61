"""GTAO against the mesh ground truth (Embree), and the tuning of torchocc's defaults.

    python scripts/gtao_vs_raytraced.py --out docs/results              # ~15 min on 2 cores
    python scripts/gtao_vs_raytraced.py --quick --out /tmp/gt            # smoke run

1. Tunes falloff range and shape, radius scale, thickness and depth sampling for the "high"
   preset by coordinate search, minimising the mean MAE over the six procedural scenes at two
   radii (as XeGTAO auto-tuned against its ray tracer). The meshes of ../shared/meshes, when
   present, are held out: they are only evaluated, never tuned on.
2. Reports MAE / RMSE / PSNR / bias per scene for each preset with the chosen defaults, cosine
   vs uniform weighting, with and without the thickness heuristic, and a row with XeGTAO's
   published defaults (radius multiplier 1.457, falloff range 0.615, sample distribution
   power 2, final power 2.2; notes/anchors-gtao.md §2).

Writes gtao_vs_raytraced.json and gtao_vs_raytraced.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import evaluate, load_frames, mean_metric
from torchocc.gtao import PRESETS

# XeGTAO v1.30 defaults (GameTechDev/XeGTAO XeGTAO.h, via notes/anchors-gtao.md §2).
XEGTAO = dict(radius_scale=1.457, falloff=0.615, step_power=2.0, final_power=2.2)


def run(frames, radius, final_power=1.0, **opts):
    def fn(g):
        v = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=radius, **opts).visibility
        return v.pow(final_power) if final_power != 1.0 else v

    return evaluate(frames, radius, fn)


def objective(frames, radii, opts) -> float:
    return sum(mean_metric(run(frames, r, **opts)) for r in radii) / len(radii)


def tune(frames, radii, base: dict, log) -> tuple[dict, list]:
    history = []

    def score(opts):
        value = objective(frames, radii, opts)
        history.append({"options": dict(opts), "mean_mae": value})
        log(f"  {value:.5f}  {opts}")
        return value

    best = dict(base)
    best_score = score(best)
    grids = [
        {"falloff": [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], "radius_scale": [0.8, 1.0, 1.2, 1.457, 1.7, 2.0]},
        {"thickness": [0.0, 0.2, 0.5, 0.8, 0.95]},
        {"falloff_shape": ["linear", "smooth"]},
        {"depth_sampling": ["nearest", "bilinear", "bilinear_inv"]},
        {"step_power": [1.0, 1.5, 2.0, 2.5]},
        {"falloff": [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], "radius_scale": [0.8, 1.0, 1.2, 1.457, 1.7, 2.0]},
    ]
    for grid in grids:
        keys = list(grid)
        for values in itertools.product(*(grid[k] for k in keys)):
            cand = {**best, **dict(zip(keys, values))}
            if cand == best:
                continue
            s = score(cand)
            if s < best_score - 1e-6:
                best, best_score = cand, s
        log(f"best after {keys}: {best_score:.5f} {best}")
    return best, history


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="128x96")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--radii", default="0.5,1.0")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp = "48x36", 32
    width, height = (int(v) for v in args.size.split("x"))
    radii = [float(r) for r in args.radii.split(",")]
    torch.set_grad_enabled(False)
    log = lambda m: print(m, flush=True)  # noqa: E731

    tuning = load_frames(scenes.procedural_names(), width, height, spp=args.spp, seed=5)
    held_out = load_frames([n for n in scenes.names() if n.startswith("mesh:")], width, height, spp=args.spp, seed=5)
    base = dict(PRESETS["high"], falloff=0.3, radius_scale=1.0, thickness=0.0, falloff_shape="linear",
                depth_sampling="bilinear_inv", step_power=2.0)  # the starting point ("untuned" row)
    log("tuning on the procedural scenes (mean MAE over scenes and radii):")
    best, history = tune(tuning, radii, base, log)
    defaults = {k: best[k] for k in ("falloff", "radius_scale", "thickness", "falloff_shape", "depth_sampling", "step_power")}

    rows = {}
    all_frames = tuning + held_out

    def add(label, frames=all_frames, **opts):
        rows[label] = {str(r): run(frames, r, **opts) for r in radii}
        log(f"{label}: " + ", ".join(f"R={r}: {mean_metric(rows[label][str(r)]):.4f}" for r in radii))

    for preset, popts in PRESETS.items():
        if preset == "reference":
            continue
        add(f"{preset}", **{**defaults, **popts})
    add("high, uniform weighting", **{**defaults, **PRESETS["high"], "weighting": "uniform"})
    add("high, thickness 0", **{**defaults, **PRESETS["high"], "thickness": 0.0})
    add("high, thickness 0.8", **{**defaults, **PRESETS["high"], "thickness": 0.8})
    add("high, untuned (falloff 0.3, scale 1, thickness 0)", **base)
    add("high, XeGTAO defaults", **{**PRESETS["high"], "radius_scale": XEGTAO["radius_scale"], "falloff": XEGTAO["falloff"],
                                    "step_power": XEGTAO["step_power"], "final_power": XEGTAO["final_power"]})

    result = {
        "command": "python scripts/gtao_vs_raytraced.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads(), "torch": torch.__version__},
        "size": [width, height], "spp": args.spp, "radii": radii,
        "tuning_scenes": [f.name for f in tuning], "held_out_scenes": [f.name for f in held_out],
        "chosen_defaults": defaults, "tuning_history": history, "rows": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "gtao_vs_raytraced.json"), "w") as f:
        json.dump(result, f, indent=2)
    md = markdown(result)
    with open(os.path.join(args.out, "gtao_vs_raytraced.md"), "w") as f:
        f.write(md)
    print(md)


def markdown(r: dict) -> str:
    scenes_all = r["tuning_scenes"] + r["held_out_scenes"]
    short = [s.replace("mesh:", "") for s in scenes_all]
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, ground truth {r['spp']} rays/px; "
             f"machine {r['machine']['platform']}, {r['machine']['threads']} threads.", "",
             f"Chosen defaults (tuned on {', '.join(r['tuning_scenes'])}; meshes held out): `{r['chosen_defaults']}`.", ""]
    for radius in r["radii"]:
        lines += [f"**MAE at radius {radius}** (tuning scenes | held-out meshes)", "",
                  "| configuration | " + " | ".join(short) + " | mean (tuning) | mean (held out) |",
                  "|---" * (len(short) + 3) + "|"]
        for label, per_r in r["rows"].items():
            per = per_r[str(radius)]
            tune_vals = [per[s]["mae"] for s in r["tuning_scenes"]]
            held_vals = [per[s]["mae"] for s in r["held_out_scenes"]]
            held = f"{sum(held_vals) / len(held_vals):.4f}" if held_vals else "-"
            lines.append(f"| {label} | " + " | ".join(f"{per[s]['mae']:.4f}" for s in scenes_all)
                         + f" | {sum(tune_vals) / len(tune_vals):.4f} | {held} |")
        lines.append("")
    radius = r["radii"][-1]
    lines += [f"**All metrics of the default (\"high\") at radius {radius}**", "", "| scene | MAE | RMSE | PSNR | bias |", "|---|---|---|---|---|"]
    per = r["rows"]["high"][str(radius)]
    for s in scenes_all:
        m = per[s]
        lines.append(f"| {s} | {m['mae']:.4f} | {m['rmse']:.4f} | {m['psnr']:.1f} | {m['bias']:+.4f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
