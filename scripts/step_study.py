"""Step count against the slab thickness: the default model ("high"'s slices, the bitmask) at 8, 16 and
32 steps per side, with the constant thickness at 0.15, 0.2 and 0.3 x the radius, with the thickness
estimated from each object's visible extent (the default, capped at 0.3 x the radius) and with the
second depth layer, against the ray-traced AO of the mesh on every built-in scene (R = 1).

    python scripts/step_study.py --out docs/results          # ~6 min on 2 cores
    python scripts/step_study.py --quick --out /tmp/steps     # smoke run

It asks one question: does sampling a slice more densely (what a thin occluder needs) help or hurt
with each thickness model? And, at the preset's own slices and steps, where along the slice the
steps should sit: the option ``step_power`` (step k at ``((k + offset) / steps) ** power`` of the
reach; 1 is even spacing, XeGTAO uses 2) at 1, 1.25, 1.5 and 2 for the default model and at 1 and
1.5 for the horizon model. The rotated presets' ``step_power`` (options.STEP_POWER) is the power of
lowest mean MAE for the default model. Writes step_study.json and step_study.md.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import evaluate, load_frames, machine, mae_bias_cells, mean_and_worst, write_report
from torchocc.gtao import PRESETS

RADIUS = 1.0
STEPS = (8, 16, 32)
POWERS = (("bitmask (the default model)", {}, (1.0, 1.25, 1.5, 2.0)), ("horizon", dict(occlusion="horizon"), (1.0, 1.5)))
THICKNESS = (("constant 0.15 x R", dict(thickness_model="constant", object_thickness=0.15 * RADIUS)),
             ("constant 0.2 x R", dict(thickness_model="constant", object_thickness=0.2 * RADIUS)),
             ("constant 0.3 x R", dict(thickness_model="constant")),
             ("extent, at most 0.3 x R", dict(thickness_model="extent")),
             ("faces without the silhouette bound, at most 0.3 x R (default)", {}), ("second layer", dict(back=True)))


def run(frames, steps: int, opts: dict) -> dict:
    opts = dict(opts)
    back = opts.pop("back", False)

    def estimate(g):
        return torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, back_depth=g.back_depth if back else None,
                             **{**PRESETS["high"], "steps": steps, **opts}).visibility

    return {name: {"mae": m["mae"], "bias": m["bias"]} for name, m in evaluate(frames, RADIUS, estimate).items()}


def markdown(r: dict) -> str:
    names = r["scenes"]
    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, torch "
             f"{r['machine']['torch']}; {r['size'][0]}x{r['size'][1]}, R = {RADIUS}, the \"high\" preset ({r['slices']} slices, "
             f"the bitmask) with the steps and thickness of each row, against Embree ({r['spp']} rays per pixel).", "",
             "| thickness | steps | mean MAE | worst scene (MAE, bias) |", "|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['thickness']} | {row['steps']} | {mean_and_worst(row['scenes'], names)} |")
    if r.get("powers"):
        lines += ["", f"Where the steps sit (the \"high\" preset, {r['slices']} x {r['high_steps']}, thickness as in the "
                  "model's default), by `step_power`:", "", "| model | step_power | mean MAE | worst scene (MAE, bias) |",
                  "|---|---|---|---|"]
        for row in r["powers"]:
            lines.append(f"| {row['model']} | {row['step_power']:g} | {mean_and_worst(row['scenes'], names)} |")
        lines += ["", f"Lowest mean MAE for the default model: step_power = {r['best_power']:g} (the presets use "
                  f"{r['preset_power']:g})."]
    lines += ["", "MAE (bias) per scene:", "",
              "| thickness | steps | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for row in r["rows"]:
        per = row["scenes"]
        lines.append(f"| {row['thickness']} | {row['steps']} | " + mae_bias_cells(per, names) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--size", default="256x192")
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--quick", action="store_true", help="three scenes at 64x48, 32 rays, two step counts")
    a = p.parse_args()
    torch.set_grad_enabled(False)
    width, height = (int(v) for v in a.size.split("x"))
    names, steps, spp = scenes.names(), STEPS, a.spp
    if a.quick:
        names, steps, (width, height), spp = ["plane", "table", "shelves"], STEPS[:2], (64, 48), 32
    frames = load_frames(names, width, height, spp=spp, seed=5)
    rows = []
    for label, opts in THICKNESS:
        for n in steps:
            rows.append({"thickness": label, "steps": n, "scenes": run(frames, n, opts)})
            print(f"{label}, {n} steps done", flush=True)
    powers = []
    for label, opts, values in POWERS:
        for power in values[:2] if a.quick else values:
            powers.append({"model": label, "step_power": power,
                           "scenes": run(frames, PRESETS["high"]["steps"], {**opts, "step_power": power})})
            print(f"{label}, step_power {power} done", flush=True)

    def mean(row):
        return sum(row["scenes"][n]["mae"] for n in names) / len(names)

    best = min((row for row in powers if row["model"] == POWERS[0][0]), key=mean)
    result = {"command": "python scripts/step_study.py " + ("--quick " if a.quick else "") + f"--out {a.out}",
              "machine": machine(), "size": [width, height], "spp": spp, "scenes": names, "rows": rows,
              "slices": PRESETS["high"]["slices"], "high_steps": PRESETS["high"]["steps"], "powers": powers,
              "best_power": best["step_power"], "preset_power": PRESETS["high"]["step_power"]}
    write_report(a.out, "step_study", result, markdown(result))


if __name__ == "__main__":
    main()
