"""What the presets look like: noise-free slices against rotated slices + the 4x4 spatial filter.

    python scripts/preset_study.py --out docs/results          # ~15 min on 2 cores (ground truth cached)
    python scripts/preset_study.py --quick --out /tmp/presets  # smoke run

With a fixed set of slice directions (``noise: none``) every pixel looks along the same few
azimuths, so the error is structured: wedges across curved surfaces, fans and bands on floors.
Rotating the slices per pixel (the paper's 4x4 noise tile, or the R2 sequence in the same strata)
and averaging the tile with the edge-aware 4x4 filter turns it into a 16x larger set of
directions per neighbourhood. This script measures both on every built-in scene (and the test
meshes when present) at AO radius 1 against the Embree ground truth: MAE, bias, SSIM and FLIP
(FLIP on the AO shown as a grey image, the metric that sees the wedges) for each preset, and
writes preset_study.json/.md. The presets' defaults (torchocc.gtao.PRESETS) were chosen from it.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import scenes
from torchocc.evaluation import load_frames, machine, write_report
from torchocc.metrics import error_metrics
from torchocc.pipeline import OcclusionPipeline, PipelineConfig

RADIUS = 1.0
# the slice counts and step counts of the named presets, each with the three slice layouts
SHAPES = {"low": (2, 4), "medium": (3, 6), "high": (4, 8), "ultra": (8, 16)}
LAYOUTS = {
    "none": dict(noise="none", spatial=False),  # fixed directions, no filter
    "paper+filter": dict(noise="paper", spatial=True),
    "r2+filter": dict(noise="r2", spatial=True),
}


def estimate(frame, slices, steps, noise, spatial, **extra):
    cfg = PipelineConfig(gtao=dict(slices=slices, steps=steps, noise=noise, radius=RADIUS, **extra), spatial=spatial,
                         outputs=("visibility",))
    with torch.no_grad():
        return OcclusionPipeline(cfg)(frame.gbuffer, frame=0)["visibility"]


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
    rows = []
    for fr in frames:
        t0 = time.perf_counter()
        ref = fr.reference(RADIUS)
        print(f"{fr.name}: ground truth {time.perf_counter() - t0:.1f} s", flush=True)
        for preset, (slices, steps) in SHAPES.items():
            for layout, opts in LAYOUTS.items():
                m = error_metrics(estimate(fr, slices, steps, **opts), ref, fr.mask, perceptual=True)
                rows.append(dict(scene=fr.name, preset=preset, layout=layout, **{k: m[k] for k in ("mae", "bias", "ssim", "flip")}))
        high = {r["layout"]: r for r in rows if r["scene"] == fr.name and r["preset"] == "high"}
        print("  high: " + "  ".join(f"{k} MAE {v['mae']:.4f} FLIP {v['flip']:.4f}" for k, v in high.items()), flush=True)

    def mean(preset, layout, key):
        vals = [r[key] for r in rows if r["preset"] == preset and r["layout"] == layout]
        return sum(vals) / len(vals)

    summary = {p: {lay: {k: mean(p, lay, k) for k in ("mae", "bias", "ssim", "flip")} for lay in LAYOUTS} for p in SHAPES}
    result = dict(machine=machine(), size=[width, height], radius=RADIUS, ground_truth_spp=args.spp,
                  scenes=[f.name for f in frames], rows=rows, summary=summary)
    md = ["# Preset layouts: fixed slices vs rotated slices + 4x4 filter\n",
          f"`python scripts/preset_study.py --out docs/results`: {width}x{height}, AO radius {RADIUS:g}, against "
          f"Embree ({args.spp} rays/px), {len(frames)} scenes, one frame (frame 0: no temporal accumulation). "
          "FLIP: LDR-FLIP of the AO as a grey image (lower is better); SSIM (higher is better).\n",
          "## Mean over the scenes\n",
          "| preset | layout | MAE | bias | SSIM | FLIP | FLIP vs none |", "|---|---|---|---|---|---|---|"]
    for p in SHAPES:
        for lay in LAYOUTS:
            s = summary[p][lay]
            md.append(f"| {p} | {lay} | {s['mae']:.4f} | {s['bias']:+.4f} | {s['ssim']:.4f} | {s['flip']:.4f} | "
                      f"{s['flip'] / summary[p]['none']['flip']:.2f}x |")
    md += ["", "## Per scene (\"high\", 4 slices x 8 steps)\n", "| scene | " + " | ".join(
        f"{lay} MAE | {lay} FLIP" for lay in LAYOUTS) + " |", "|---|" + "---|---|" * len(LAYOUTS)]
    for fr in frames:
        cells = []
        for lay in LAYOUTS:
            r = next(r for r in rows if r["scene"] == fr.name and r["preset"] == "high" and r["layout"] == lay)
            cells += [f"{r['mae']:.4f}", f"{r['flip']:.4f}"]
        md.append(f"| {fr.name} | " + " | ".join(cells) + " |")
    write_report(args.out, "preset_study", result, "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
