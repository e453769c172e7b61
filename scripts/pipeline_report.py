"""What each stage of the paper's production path buys: error, flicker, ghosting and time.

    python scripts/pipeline_report.py --out docs/results          # ~15 min on 2 cores
    python scripts/pipeline_report.py --quick --out /tmp/pipe      # smoke run

On each procedural scene's camera path (32 frames by default), against the Embree ground
truth of every frame (radius 1, the default): the paper configuration (half resolution,
1 slice x 6 steps, paper noise) with nothing / spatial only / temporal only / both, and at full
resolution 4 slices x 8 steps with fixed directions (noise none), the "high" preset (noise and
the 4x4 filter) and the preset with temporal accumulation. Reports MAE after k frames, SSIM and
FLIP at the first and last frame, flicker (mean
|V_t - V_{t-1}| on pixels that stay visible, after reprojection), ghosting (MAE on pixels
disoccluded in that frame), the downsample modes, and time per frame at 1920x1080.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import OcclusionPipeline, PipelineConfig, scenes, temporal
from torchocc.evaluation import load_frame, machine, write_report
from torchocc.gtao import PRESETS
from torchocc.metrics import error_metrics

RADIUS = 1.0


def configs() -> dict:
    # the paper's path and the horizon rows name the horizon model; the last two rows are the
    # default model (the bitmask, with the scenes' second depth layer, as the pipeline reads it)
    horizon = dict(occlusion="horizon", radius=RADIUS)
    paper = dict(gtao=dict(slices=1, steps=6, noise="paper", **horizon), resolution=2, outputs=("visibility",))
    return {
        "paper: nothing": PipelineConfig(**paper),
        "paper: spatial": PipelineConfig(**paper, spatial=True),
        "paper: temporal": PipelineConfig(**paper, temporal=True),
        "paper: spatial + temporal": PipelineConfig(**paper, spatial=True, temporal=True),
        "r2 noise: spatial + temporal": PipelineConfig(**{**paper, "gtao": dict(slices=1, steps=6, noise="r2", **horizon)},
                                                       spatial=True, temporal=True),
        "4x8, noise none, full resolution": PipelineConfig(gtao=dict(slices=4, steps=8, **horizon),
                                                           outputs=("visibility",)),
        "high preset (noise + 4x4 filter), full resolution": PipelineConfig(gtao=dict(PRESETS["high"], **horizon),
                                                                            outputs=("visibility",)),
        "high preset + temporal, full resolution": PipelineConfig(gtao=dict(PRESETS["high"], **horizon), temporal=True,
                                                                  outputs=("visibility",)),
        "bitmask (default): high preset, full resolution": PipelineConfig(gtao=dict(PRESETS["high"], radius=RADIUS),
                                                                         outputs=("visibility",)),
        "bitmask (default): high preset + temporal, full resolution": PipelineConfig(
            gtao=dict(PRESETS["high"], radius=RADIUS), temporal=True, outputs=("visibility",)),
    }


def warp_previous(prev_values, prev_frame, cur_frame, tolerance=0.02):
    """Previous output reprojected into the current frame, and the mask of pixels that stayed visible
    (the temporal accumulator's own test, with both frames' normals: torchocc.temporal.warp_previous)."""
    g, p = cur_frame.gbuffer, prev_frame.gbuffer
    warped, stayed, _ = temporal.warp_previous(prev_values, p.depth, p.world_from_view, p.intrinsics, g.depth,
                                               g.intrinsics, g.world_from_view, tolerance, None, p.normal, g.normal)
    return warped, stayed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--spp", type=int, default=128)
    parser.add_argument("--timing-size", default="1920x1080")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.size, args.frames, args.spp, args.timing_size, args.repeats = "48x36", 8, 16, "128x96", 1
    width, height = (int(v) for v in args.size.split("x"))
    torch.set_grad_enabled(False)
    checkpoints = [k for k in (1, 6, 24, 32) if k <= args.frames]
    names = scenes.procedural_names()
    sequences = {}
    for name in names:
        sequences[name] = [load_frame(name, width, height, f, spp=args.spp, seed=21) for f in range(args.frames)]
        for fr in sequences[name]:
            fr.reference(RADIUS)
        print(f"ground truth {name}: {args.frames} frames", flush=True)

    results = {}
    for label, cfg in configs().items():
        per_scene = {}
        for name, frames in sequences.items():
            pipe = OcclusionPipeline(cfg)
            maes, flicker, ghost, prev, perceptual = [], [], [], None, {}
            for t, fr in enumerate(frames):
                vis = pipe(fr.gbuffer, frame=t)["visibility"]
                m = error_metrics(vis, fr.reference(RADIUS), fr.mask, perceptual=t + 1 in checkpoints)
                maes.append(m["mae"])
                if t + 1 in checkpoints:
                    perceptual[str(t + 1)] = {"ssim": m["ssim"], "flip": m["flip"]}
                if prev is not None:
                    warped, stayed = warp_previous(prev[0], prev[1], fr)
                    stay = stayed & fr.mask
                    if stay.any():
                        flicker.append(float((vis - warped)[stay].abs().mean()))
                    new = fr.mask & ~stayed
                    if new.sum() >= 10:
                        ghost.append(error_metrics(vis, fr.reference(RADIUS), new)["mae"])
                prev = (vis, fr)
            per_scene[name] = {
                "mae_at": {str(k): maes[k - 1] for k in checkpoints},
                "ssim_at": {k: v["ssim"] for k, v in perceptual.items()},
                "flip_at": {k: v["flip"] for k, v in perceptual.items()},
                "mae_mean_from_6": statistics.mean(maes[5:]) if len(maes) > 5 else statistics.mean(maes),
                "flicker": statistics.mean(flicker) if flicker else None,
                "ghosting_mae": statistics.mean(ghost) if ghost else None,
            }
        results[label] = per_scene
        print(f"{label}: done", flush=True)

    # ground truth's own frame-to-frame change (Monte Carlo noise + real change): the flicker floor
    floor = {}
    for name, frames in sequences.items():
        vals = []
        for a, b in zip(frames[:-1], frames[1:]):
            warped, stayed = warp_previous(a.reference(RADIUS), a, b)
            stay = stayed & b.mask
            vals.append(float((b.reference(RADIUS) - warped)[stay].abs().mean()))
        floor[name] = statistics.mean(vals)

    # the temporal stage on its own: the accumulator fed each frame's ground truth, against that
    # frame's ground truth. The truth is the same from every view, so what this measures is the
    # reprojection's own error (reads blended within a surface, a texel test that passes the wrong
    # surface), over the Monte Carlo noise of the current frame's truth
    drift = {}
    for name, frames in sequences.items():
        acc = temporal.TemporalAccumulator()
        maes = []
        for fr in frames:
            g, ref = fr.gbuffer, fr.reference(RADIUS)
            maes.append(error_metrics(acc(ref, g.depth, g.intrinsics, g.world_from_view, normal=g.normal), ref, fr.mask)["mae"])
        drift[name] = {str(k): maes[k - 1] for k in checkpoints}

    # downsample modes for the paper configuration (spatial + temporal), error after the last frame
    downsample = {}
    for mode in ("nearest", "mean_inv", "min", "max"):
        cfg = configs()["paper: spatial + temporal"].replace(downsample=mode)
        per = {}
        for name, frames in sequences.items():
            pipe = OcclusionPipeline(cfg)
            for t, fr in enumerate(frames):
                vis = pipe(fr.gbuffer, frame=t)["visibility"]
            per[name] = error_metrics(vis, frames[-1].reference(RADIUS), frames[-1].mask)["mae"]
        downsample[mode] = per
        print(f"downsample {mode}: done", flush=True)

    # time per frame
    tw, th = (int(v) for v in args.timing_size.split("x"))
    g, _ = scenes.render("spheres", tw, th)
    timing = {}
    for label, cfg in configs().items():
        pipe = OcclusionPipeline(cfg)
        pipe(g, frame=0)
        times = []
        for t in range(args.repeats):
            start = time.perf_counter()
            pipe(g, frame=t + 1)
            times.append(time.perf_counter() - start)
        timing[label] = {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times)}
        print(f"timing {label}: {timing[label]['median_s'] * 1000:.0f} ms", flush=True)

    report = {
        "command": "python scripts/pipeline_report.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
        "machine": machine(),
        "size": [width, height], "frames": args.frames, "spp": args.spp, "radius": RADIUS, "timing_size": [tw, th],
        "results": results, "ground_truth_flicker": floor, "temporal_drift": drift, "downsample": downsample, "timing": timing,
    }
    write_report(args.out, "pipeline_report", report, markdown(report, names, checkpoints))


def _avg(values):
    values = [v for v in values if v is not None]
    return statistics.mean(values) if values else float("nan")


def markdown(r: dict, names: list[str], checkpoints: list[int]) -> str:
    last = str(checkpoints[-1])
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, {r['frames']} frames per camera path, ground truth "
             f"{r['spp']} rays/px at radius {r['radius']}; machine {r['machine']['platform']}, {r['machine']['threads']} threads.", "",
             "| configuration | " + " | ".join(f"MAE @{k}" for k in checkpoints) + f" | SSIM @{last} | FLIP @1 | FLIP @{last} "
             f"| flicker | ghosting MAE | time @{r['timing_size'][0]}x{r['timing_size'][1]} |",
             "|---" * (len(checkpoints) + 7) + "|"]
    for label, per in r["results"].items():
        maes = [_avg([per[n]["mae_at"][str(k)] for n in names]) for k in checkpoints]
        ssim_last = _avg([per[n]["ssim_at"][last] for n in names])
        flips = [_avg([per[n]["flip_at"][k] for n in names]) for k in ("1", last)]
        lines.append(f"| {label} | " + " | ".join(f"{m:.4f}" for m in maes) + f" | {ssim_last:.4f} | {flips[0]:.4f} | {flips[1]:.4f}"
                     + f" | {_avg([per[n]['flicker'] for n in names]):.4f} | {_avg([per[n]['ghosting_mae'] for n in names]):.4f} | "
                     + f"{r['timing'][label]['median_s'] * 1000:.0f} ms |")
    lines += ["", f"Ground truth's own frame-to-frame change (Monte Carlo noise floor of the flicker measure): "
              f"{_avg(list(r['ground_truth_flicker'].values())):.4f}.", "",
              f"**MAE after {checkpoints[-1]} frames per scene**", "",
              "| configuration | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for label, per in r["results"].items():
        lines.append(f"| {label} | " + " | ".join(f"{per[n]['mae_at'][last]:.4f}" for n in names) + " |")
    drift = r.get("temporal_drift")
    if drift:
        lines += ["", "**The temporal stage fed the ground truth** (MAE of the accumulated truth against the current "
                  "frame's; the truth is the same from every view, so this is the reprojection's own error, on top of the "
                  "current frame's Monte Carlo noise: the flicker floor above is the change between two frames' truths)", "",
                  "| frames | " + " | ".join(names) + " | mean |", "|---" * (len(names) + 2) + "|"]
        for k in checkpoints:
            values = [drift[n][str(k)] for n in names]
            lines.append(f"| {k} | " + " | ".join(f"{v:.4f}" for v in values) + f" | {_avg(values):.4f} |")
    lines += ["", "**Depth downsample** (paper, spatial + temporal, MAE after the last frame)", "",
              "| mode | " + " | ".join(names) + " | mean |", "|---" * (len(names) + 2) + "|"]
    for mode, per in r["downsample"].items():
        lines.append(f"| {mode} | " + " | ".join(f"{per[n]:.4f}" for n in names) + f" | {_avg(list(per.values())):.4f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
