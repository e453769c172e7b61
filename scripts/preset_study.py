"""How the presets spend their samples, and what their slice layouts look like.

    python scripts/preset_study.py --out docs/results          # ~8 min on 2 cores (ground truth cached)
    python scripts/preset_study.py --quick --out /tmp/presets  # smoke run

Two questions, on every built-in scene (and the test meshes when present) at AO radius 1 against
the Embree ground truth, with the default model through ``OcclusionPipeline`` (which uses the
G-buffer's second depth layer, as every built-in frame has one), each preset's slices rotated per
pixel (R2 noise) and the 4x4 filter:

1. Slices or steps: at each preset's budget of samples per pixel (slices x steps per side), which
   split is the most accurate? Rotated slices and the 4x4 filter already give a neighbourhood 16
   azimuths per slice, while a thin occluder between two steps is missed by every slice alike, so
   the split is measured, not assumed. MAE, bias, worst scene and FLIP for every split, with the
   second layer and without it (a depth buffer alone).
2. Layouts: with a fixed set of slice directions (``noise: none``) every pixel looks along the same
   few azimuths, so the error is structured (wedges across curved surfaces, fans and bands on
   floors); rotating the slices per pixel (the paper's 4x4 noise tile, or the R2 sequence in the
   same strata) and averaging the tile with the edge-aware filter turns it into a 16x larger set of
   directions per neighbourhood. MAE, bias, SSIM and FLIP (on the AO shown as a grey image, the
   metric that sees the wedges) for each preset as it is.

The presets (torchocc.options.PRESETS) were chosen from it: at each budget the split of lowest mean
MAE, unless its FLIP is over 5% worse than another split's.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import scenes
from torchocc.evaluation import load_frames, machine, write_report
from torchocc.metrics import error_metrics
from torchocc.options import PRESETS, STEP_POWER
from torchocc.pipeline import OcclusionPipeline, PipelineConfig

RADIUS = 1.0
NAMED = ("low", "medium", "high", "ultra")
# the splits of each budget (samples per pixel and side of a slice, summed over the slices) measured
BUDGETS = {8: ((1, 8), (2, 4)), 16: ((1, 16), (2, 8), (4, 4)), 32: ((1, 32), (2, 16), (4, 8)),
           128: ((2, 64), (4, 32), (8, 16))}
LAYOUTS = {
    "none": dict(noise="none", spatial=False),  # fixed directions, no filter
    "paper+filter": dict(noise="paper", spatial=True),
    "r2+filter": dict(noise="r2", spatial=True),
}


def estimate(frame, slices, steps, noise, spatial, layer: bool = True, **extra):
    """The pipeline's AO as it runs: with the G-buffer's second depth layer (every built-in frame has
    one), or with ``layer=False`` without it, as a depth buffer alone gives."""
    cfg = PipelineConfig(gtao=dict(slices=slices, steps=steps, noise=noise, radius=RADIUS, **extra), spatial=spatial,
                         outputs=("visibility",))
    gbuffer = frame.gbuffer if layer else dataclasses.replace(frame.gbuffer, back_depth=None)
    with torch.no_grad():
        return OcclusionPipeline(cfg)(gbuffer, frame=0)["visibility"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--size", default="320x240", help="WIDTHxHEIGHT (default 320x240, the demo's)")
    ap.add_argument("--spp", type=int, default=1024, help="ground-truth rays per pixel (default 1024: its own noise "
                    "must stay well below the estimators' FLIP)")
    ap.add_argument("--quick", action="store_true", help="two scenes at 160x120, 128 rays/px")
    args = ap.parse_args()
    width, height = map(int, args.size.split("x"))
    names = scenes.names()
    if args.quick:
        width, height, args.spp, names = 160, 120, 128, ["spheres", "box"]
    frames = load_frames(names, width, height, spp=args.spp, seed=11)
    splits, layouts = [], []
    for fr in frames:
        t0 = time.perf_counter()
        ref = fr.reference(RADIUS)
        print(f"{fr.name}: ground truth {time.perf_counter() - t0:.1f} s", flush=True)
        for budget, shapes in BUDGETS.items():
            for slices, steps in shapes:
                # each split as a rotated preset would run it, with the presets' step spacing, with and
                # without the second layer
                for layer in (True, False):
                    m = error_metrics(estimate(fr, slices, steps, layer=layer, step_power=STEP_POWER, **LAYOUTS["r2+filter"]),
                                      ref, fr.mask, perceptual=True)
                    splits.append(dict(scene=fr.name, budget=budget, slices=slices, steps=steps, layer=layer,
                                       **{k: m[k] for k in ("mae", "bias", "flip")}))
        for preset in NAMED:
            shape = PRESETS[preset]
            for layout, opts in LAYOUTS.items():
                m = error_metrics(estimate(fr, shape["slices"], shape["steps"], step_power=shape.get("step_power", 1.0), **opts),
                                  ref, fr.mask, perceptual=True)
                layouts.append(dict(scene=fr.name, preset=preset, layout=layout, **{k: m[k] for k in ("mae", "bias", "ssim", "flip")}))
        high = {r["layout"]: r for r in layouts if r["scene"] == fr.name and r["preset"] == "high"}
        print("  high: " + "  ".join(f"{k} MAE {v['mae']:.4f} FLIP {v['flip']:.4f}" for k, v in high.items()), flush=True)

    def mean(rows, key, **where):
        vals = [r[key] for r in rows if all(r[k] == v for k, v in where.items())]
        return sum(vals) / len(vals)

    def worst(rows, **where):
        return max((r for r in rows if all(r[k] == v for k, v in where.items())), key=lambda r: r["mae"])

    split_summary = []
    for layer in (True, False):
        for budget, shapes in BUDGETS.items():
            for slices, steps in shapes:
                where = dict(budget=budget, slices=slices, steps=steps, layer=layer)
                w = worst(splits, **where)
                split_summary.append(dict(**where, **{k: mean(splits, k, **where) for k in ("mae", "bias", "flip")},
                                          worst_scene=w["scene"], worst_mae=w["mae"], worst_bias=w["bias"]))
    summary = {p: {lay: {k: mean(layouts, k, preset=p, layout=lay) for k in ("mae", "bias", "ssim", "flip")} for lay in LAYOUTS}
               for p in NAMED}
    result = dict(machine=machine(), size=[width, height], radius=RADIUS, ground_truth_spp=args.spp,
                  scenes=[f.name for f in frames], presets={p: dict(PRESETS[p]) for p in NAMED}, splits=splits,
                  split_summary=split_summary, layouts=layouts, summary=summary)
    md = ["# Presets: slices against steps, and slice layouts\n",
          f"`python scripts/preset_study.py --out docs/results`: {width}x{height}, AO radius {RADIUS:g}, the default "
          f"model, against Embree ({args.spp} rays/px), {len(frames)} scenes, one frame (frame 0: no temporal "
          "accumulation), through `OcclusionPipeline`, which uses the G-buffer's second depth layer where it has one "
          "(every built-in frame does; the splits are measured without it too). FLIP: LDR-FLIP of the AO as a grey "
          "image (lower is better); SSIM (higher is better).\n",
          f"## Slices against steps at each budget (R2 noise + 4x4 filter, step_power {STEP_POWER:g})\n",
          "Budget: slices x steps per side. The presets now: " + ", ".join(
              f"{p} {PRESETS[p]['slices']}x{PRESETS[p]['steps']}" for p in NAMED) + ".\n",
          "| budget | slices x steps | second layer | MAE | bias | FLIP | worst scene (MAE, bias) |", "|---|---|---|---|---|---|---|"]
    for r in split_summary:
        md.append(f"| {r['budget']} | {r['slices']}x{r['steps']} | {'yes' if r['layer'] else 'no'} | {r['mae']:.4f} | "
                  f"{r['bias']:+.4f} | {r['flip']:.4f} | {r['worst_scene']} ({r['worst_mae']:.3f}, {r['worst_bias']:+.3f}) |")
    md += ["", "## Layouts: mean over the scenes (each preset's own step spacing)\n",
           "| preset | layout | MAE | bias | SSIM | FLIP | FLIP vs none |", "|---|---|---|---|---|---|---|"]
    for p in NAMED:
        for lay in LAYOUTS:
            s_ = summary[p][lay]
            md.append(f"| {p} | {lay} | {s_['mae']:.4f} | {s_['bias']:+.4f} | {s_['ssim']:.4f} | {s_['flip']:.4f} | "
                      f"{s_['flip'] / summary[p]['none']['flip']:.2f}x |")
    shape = PRESETS["high"]
    md += ["", f"## Per scene (\"high\", {shape['slices']} slices x {shape['steps']} steps)\n", "| scene | " + " | ".join(
        f"{lay} MAE | {lay} FLIP" for lay in LAYOUTS) + " |", "|---|" + "---|---|" * len(LAYOUTS)]
    for fr in frames:
        cells = []
        for lay in LAYOUTS:
            r = next(r for r in layouts if r["scene"] == fr.name and r["preset"] == "high" and r["layout"] == lay)
            cells += [f"{r['mae']:.4f}", f"{r['flip']:.4f}"]
        md.append(f"| {fr.name} | " + " | ".join(cells) + " |")
    write_report(args.out, "preset_study", result, "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
