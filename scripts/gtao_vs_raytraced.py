"""GTAO against the mesh ground truth (Embree), and the tuning of torchocc's defaults.

    python scripts/gtao_vs_raytraced.py --out docs/results              # ~15 min on 2 cores
    python scripts/gtao_vs_raytraced.py --quick --out /tmp/gt            # smoke run
    python scripts/gtao_vs_raytraced.py --thickness --out docs/results  # thin and floating geometry, ~25 min

``--thickness``: the occlusion models on every built-in scene and mesh at radii 0.5 and 1 (at
``--size``, 256x192 by default): the horizon model (the paper's), with the paper's thickness
heuristic, the visibility bitmask (the default model) with a constant thickness (a sweep) and with
the tuned default (a fraction of the radius, tuned by search on the procedural scenes only; the meshes held out),
and the bitmask with the second depth layer, at the "high" preset and with more slices and
steps. MAE, RMSE, bias, and the MAE inside the halo mask (pixels whose true AO is above 0.9
while the horizon model at "high" says below 0.8), per scene; and the time of each model at
1920x1080 (eager and ``compile=True``, synthetic inputs). Writes gtao_thickness.json/.md.

Without ``--thickness``, the horizon model (``occlusion="horizon"``; the shared options it tunes are
the bitmask's defaults too):

1. Tunes falloff range and shape, radius scale, thickness and depth sampling for the "high"
   preset by coordinate search, minimising the mean MAE over six procedural scenes (plane,
   corner, spheres, pillars, stairs, box) at two radii (as XeGTAO auto-tuned against its ray
   tracer), on the noise-free estimate (fixed slice directions, no filter). The scenes added
   later for thin geometry (table, slats) and the test meshes (scenes.mesh_dir()), when present,
   are held out: they are only evaluated, never tuned on.
2. Reports MAE / RMSE / PSNR / bias per scene for each preset with the chosen defaults, cosine
   vs uniform weighting, with and without the thickness heuristic, and a row with XeGTAO's
   published defaults (radius multiplier 1.457, falloff range 0.615, sample distribution
   power 2, final power 2.2; XeGTAO.h of GameTechDev/XeGTAO v1.30).

Writes gtao_vs_raytraced.json and gtao_vs_raytraced.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import evaluate, load_frames, machine, mean_metric, write_report
from torchocc.gtao import PRESETS
from torchocc.metrics import error_metrics
from torchocc.options import GTAO_OPTIONS, SILHOUETTE_SLOPE, THICKNESS_PER_RADIUS

TUNING_SCENES = ("plane", "corner", "spheres", "pillars", "stairs", "box")

# XeGTAO v1.30 defaults (GameTechDev/XeGTAO, XeGTAO.h).
XEGTAO = dict(radius_scale=1.457, falloff=0.615, step_power=2.0, final_power=2.2)


def run(frames, radius, final_power=1.0, perceptual=False, **opts):
    opts.setdefault("occlusion", "horizon")  # this study tunes the horizon model (--thickness: the bitmask)

    def fn(g):
        v = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=radius, **opts).visibility
        return v.pow(final_power) if final_power != 1.0 else v

    return evaluate(frames, radius, fn, perceptual=perceptual)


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
    parser.add_argument("--thickness", action="store_true", help="the thin-geometry study (see above)")
    parser.add_argument("--timings-only", action="store_true", help="with --thickness: rerun only the 1080p timings of --out's JSON")
    parser.add_argument("--no-timings", action="store_true",
                        help="with --thickness: skip the 1080p timings (add them later with --timings-only on a quiet machine)")
    args = parser.parse_args()
    if args.thickness and args.timings_only:
        path = os.path.join(args.out, "gtao_thickness.json")
        with open(path) as f:
            result = json.load(f)
        torch.set_grad_enabled(False)
        result["timings_1080p"] = _study_timings(1.0)
        _write(result, thickness_markdown(result), args.out, "gtao_thickness")
        return
    if args.thickness:
        thickness_study(args)
        return
    if args.quick:
        args.size, args.spp = "48x36", 32
    width, height = (int(v) for v in args.size.split("x"))
    radii = [float(r) for r in args.radii.split(",")]
    torch.set_grad_enabled(False)
    log = lambda m: print(m, flush=True)  # noqa: E731

    # The defaults were tuned on the six procedural scenes that existed then; the scenes added
    # since for thin and floating geometry (table, slats) are held out with the meshes.
    tuning = load_frames(TUNING_SCENES, width, height, spp=args.spp, seed=5)
    held_out = load_frames([n for n in scenes.names() if n not in TUNING_SCENES], width, height, spp=args.spp, seed=5)
    # tuned on the noise-free estimate (fixed slice directions, no filter): the presets' noise and
    # filter come on top of these defaults
    base = dict(slices=4, steps=8, noise="none", spatial_filter=False, falloff=0.3, radius_scale=1.0, thickness=0.0, falloff_shape="linear",
                depth_sampling="bilinear_inv", step_power=2.0)  # the starting point ("untuned" row)
    log("tuning on the procedural scenes (mean MAE over scenes and radii):")
    best, history = tune(tuning, radii, base, log)
    defaults = {k: best[k] for k in ("falloff", "radius_scale", "thickness", "falloff_shape", "depth_sampling", "step_power")}

    rows = {}
    all_frames = tuning + held_out

    def add(label, frames=all_frames, **opts):
        rows[label] = {str(r): run(frames, r, perceptual=True, **opts) for r in radii}
        log(f"{label}: " + ", ".join(f"R={r}: {mean_metric(rows[label][str(r)]):.4f}" for r in radii))

    for preset, popts in PRESETS.items():
        if preset == "reference":
            continue
        add(f"{preset}", **{**defaults, **popts})
    add("high, noise none (fixed slices, no filter)", **{**defaults, **PRESETS["high"], "noise": "none", "spatial_filter": False})
    add("high, uniform weighting", **{**defaults, **PRESETS["high"], "weighting": "uniform"})
    add("high, thickness 0", **{**defaults, **PRESETS["high"], "thickness": 0.0})
    add("high, thickness 0.8", **{**defaults, **PRESETS["high"], "thickness": 0.8})
    add("high, untuned (falloff 0.3, scale 1, thickness 0)", **base)
    add("high, XeGTAO defaults", **{**PRESETS["high"], "radius_scale": XEGTAO["radius_scale"], "falloff": XEGTAO["falloff"],
                                    "step_power": XEGTAO["step_power"], "final_power": XEGTAO["final_power"]})

    result = {
        "command": "python scripts/gtao_vs_raytraced.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
        "machine": machine(),
        "size": [width, height], "spp": args.spp, "radii": radii,
        "tuning_scenes": [f.name for f in tuning], "held_out_scenes": [f.name for f in held_out],
        "chosen_defaults": defaults, "tuning_history": history, "rows": rows,
    }
    _write(result, markdown(result), args.out, "gtao_vs_raytraced")


def _write(result: dict, md: str, out_dir: str, stem: str) -> None:
    """``<stem>.json`` and ``<stem>.md`` in ``out_dir``; the markdown is also printed."""
    write_report(out_dir, stem, result, md)


# ------------------------------------------------------------------------------------ thickness study
STUDY_MODELS = {
    "horizon": dict(occlusion="horizon"),
    "horizon + thickness heuristic 0.5": dict(occlusion="horizon", thickness=0.5),
    "bitmask, constant thickness 0.05": dict(occlusion="bitmask", thickness_model="constant", object_thickness=0.05),
    "bitmask, constant thickness 0.1": dict(occlusion="bitmask", thickness_model="constant", object_thickness=0.1),
    "bitmask, constant thickness 0.2": dict(occlusion="bitmask", thickness_model="constant", object_thickness=0.2),
    "bitmask, constant thickness 0.3": dict(occlusion="bitmask", thickness_model="constant", object_thickness=0.3),
    "bitmask, constant thickness 0.5": dict(occlusion="bitmask", thickness_model="constant", object_thickness=0.5),
}


def _study_run(frames, radius: float, opts: dict, halo: dict) -> dict:
    """Metrics per scene of one option set; ``opts["back"]`` passes the second depth layer and
    ``opts["per_radius"]`` sets the thickness to that fraction of the radius."""
    opts = dict(opts)
    back, per_radius = opts.pop("back", False), opts.pop("per_radius", None)
    if per_radius is not None:
        opts["object_thickness"] = per_radius * radius
    out = {}
    for fr in frames:
        g = fr.gbuffer
        est = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=radius, back_depth=g.back_depth if back else None,
                            **opts).visibility
        ref = fr.reference(radius)
        metrics = error_metrics(est, ref, fr.mask, perceptual=True)
        halo_mask = fr.mask & halo[(fr.name, radius)]
        metrics["halo_mae"] = error_metrics(est, ref, halo_mask)["mae"] if bool(halo_mask.any()) else math.nan
        metrics["halo_pixels"] = int(halo_mask.sum())
        out[fr.name] = metrics
    return out


def _study_mean(per: dict, names: list, key: str = "mae") -> float:
    values = [per[n][key] for n in names if not math.isnan(per[n][key])]
    return sum(values) / max(len(values), 1)


def _study_timings(min_time: float) -> dict:
    """Median time of each model at 1920x1080 ("high", synthetic inputs), eager and compiled."""
    import torch.utils.benchmark as tb

    from torchocc.evaluation import synthetic_inputs

    depth, normal, k, back = synthetic_inputs(1920, 1080)
    models = {"horizon": dict(occlusion="horizon"), "bitmask": dict(occlusion="bitmask"), "bitmask + second layer": dict(occlusion="bitmask", back=True)}
    out = {}
    for label, opts in models.items():
        opts = dict(opts)
        layer = back if opts.pop("back", False) else None
        for mode in ("eager", "compiled"):
            def fn(layer=layer, compiled=mode == "compiled", opts=opts):
                return torchocc.gtao(depth, normal, k, slices=4, steps=8, back_depth=layer, compile=compiled, **opts)
            fn()  # warm up (and compile)
            m = tb.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads()).blocked_autorange(min_run_time=min_time)
            out[f"{label}, {mode}"] = m.median
            print(f"time {label} {mode}: {m.median * 1000:.0f} ms", flush=True)
    return out


def thickness_study(args) -> None:
    width, height = (int(v) for v in (args.size if args.size != "128x96" else "256x192").split("x"))
    if args.quick:
        width, height, args.spp = 64, 48, 32
    radii = [float(r) for r in args.radii.split(",")]
    torch.set_grad_enabled(False)
    log = lambda m: print(m, flush=True)  # noqa: E731
    proc = scenes.procedural_names()
    meshes = [n for n in scenes.names() if n.startswith("mesh:")]
    frames = load_frames(proc + meshes, width, height, spp=args.spp, seed=5)
    # the halo mask: true AO above 0.9 where the horizon model says below 0.8
    halo = {}
    for fr in frames:
        g = fr.gbuffer
        for r in radii:
            horizon = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=r, occlusion="horizon").visibility
            halo[(fr.name, r)] = (fr.reference(r) > 0.9) & (horizon < 0.8)

    def score(opts):
        return sum(_study_mean(_study_run([f for f in frames if f.name in proc], r, opts, halo), proc) for r in radii) / len(radii)

    # tune the bitmask's thickness cap as a fraction of the radius (and its radius scale and
    # falloff), with the default extent model, on the procedural scenes only, by coordinate search
    best = dict(occlusion="bitmask", per_radius=0.3, radius_scale=1.2, falloff=0.2)
    best_score, history = score(best), []
    caps = (0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0)
    for key, values in (("per_radius", caps), ("radius_scale", (1.0, 1.1, 1.2, 1.35)),
                        ("falloff", (0.0, 0.1, 0.2, 0.4)), ("per_radius", caps)):
        for v in values:
            cand = {**best, key: v}
            if cand == best:
                continue
            value = score(cand)
            history.append({"options": {k: cand[k] for k in ("per_radius", "radius_scale", "falloff")}, "mean_mae": value})
            log(f"  {value:.5f} {history[-1]['options']}")
            if value < best_score - 1e-6:
                best, best_score = cand, value
    chosen = {k: best[k] for k in ("per_radius", "radius_scale", "falloff")}
    log(f"chosen: {chosen} (mean MAE over the procedural scenes and radii {best_score:.5f})")

    tuned = {k: best[k] for k in ("per_radius", "radius_scale", "falloff")}
    # the rows describe the library as it is (its defaults); where the search prefers other values,
    # a row with those beside it (a default is changed by hand, with the reports that depend on it)
    library = {"per_radius": THICKNESS_PER_RADIUS, "radius_scale": GTAO_OPTIONS["radius_scale"].default,
               "falloff": GTAO_OPTIONS["falloff"].default}
    models = dict(STUDY_MODELS)
    # "high"'s thickness: the faces around each pixel without the silhouette bound (docs/bitmask.md)
    models[f"bitmask, faces thickness without the silhouette bound, capped at {library['per_radius']} x radius (default)"] = dict(
        occlusion="bitmask", **library)
    if tuned != library:
        models[f"bitmask, default thickness, the search's best {tuned}"] = dict(occlusion="bitmask", **tuned)
    models[f"bitmask, extent thickness capped at {library['per_radius']} x radius"] = dict(occlusion="bitmask", thickness_model="extent", **library)
    models[f"bitmask, constant thickness {library['per_radius']} x radius"] = dict(occlusion="bitmask", thickness_model="constant", **library)
    models["bitmask + second layer"] = dict(occlusion="bitmask", back=True, **library)
    # "high" reads the nearest texel's plane; the bilinear 1/z reads it took before (docs/gtao.md, "Depth reads")
    models["bitmask, faces thickness, bilinear 1/z reads"] = dict(occlusion="bitmask", depth_sampling="bilinear_inv", **library)
    models["bitmask + second layer, bilinear 1/z reads"] = dict(occlusion="bitmask", back=True, depth_sampling="bilinear_inv",
                                                                 **library)
    models["horizon, bilinear 1/z reads"] = dict(occlusion="horizon", depth_sampling="bilinear_inv")
    for slices, steps in ((4, 32), (8, 32)):
        models[f"horizon, {slices}x{steps}"] = dict(occlusion="horizon", slices=slices, steps=steps)
        models[f"bitmask, {slices}x{steps}"] = dict(occlusion="bitmask", slices=slices, steps=steps, **library)
        models[f"bitmask + second layer, {slices}x{steps}"] = dict(occlusion="bitmask", back=True, slices=slices, steps=steps, **library)
    # the thickness from the faces around each pixel with the silhouette bound ("ultra"'s; docs/bitmask.md),
    # at "high" and at "ultra"
    bounded = dict(occlusion="bitmask", thickness_model="faces", silhouette_slope=SILHOUETTE_SLOPE, **library)
    models["bitmask, faces thickness with the silhouette bound"] = bounded
    models["bitmask, faces thickness, 4x32 (ultra)"] = dict(bounded, slices=4, steps=32)
    models["bitmask + second layer, faces thickness, 4x32 (ultra)"] = dict(bounded, back=True, slices=4, steps=32)
    rows = {}
    for label, opts in models.items():
        rows[label] = {str(r): _study_run(frames, r, {**PRESETS["high"], **opts}, halo) for r in radii}
        log(f"{label}: " + ", ".join(f"R={r}: {_study_mean(rows[label][str(r)], proc):.4f} / "
                                     f"{_study_mean(rows[label][str(r)], meshes):.4f}" for r in radii))
    result = {
        "command": "python scripts/gtao_vs_raytraced.py --thickness " + ("--quick " if args.quick else "") + ("--no-timings " if args.no_timings else "") + f"--out {args.out}",
        "machine": machine(),
        "size": [width, height], "spp": args.spp, "radii": radii, "tuning_scenes": proc, "held_out_scenes": meshes,
        "chosen": chosen, "tuning_history": history, "rows": rows, "models": models,
        "high": f"{PRESETS['high']['slices']} slices x {PRESETS['high']['steps']} steps",
        "timings_1080p": {} if args.quick or args.no_timings else _study_timings(1.0),
    }
    _write(result, thickness_markdown(result), args.out, "gtao_thickness")


def thickness_markdown(r: dict) -> str:
    proc, meshes = r["tuning_scenes"], r["held_out_scenes"]
    names = proc + meshes
    short = [n.replace("mesh:", "") for n in names]
    r = {"high": "4 slices x 8 steps", **r}  # runs from before the field
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, ground truth {r['spp']} rays/px; machine "
             f"{r['machine']['platform']}, {r['machine']['threads']} threads. Every row is the \"high\" preset ({r['high']}) unless it says "
             "otherwise.", "",
             f"The bitmask's thickness cap, radius scale and falloff searched on the procedural scenes ({', '.join(proc)}; "
             f"meshes held out), best: `{r['chosen']}` (`per_radius`: the cap as a fraction of the radius); the rows "
             "marked default use the library's defaults.", ""]
    for radius in r["radii"]:
        for key, title in (("mae", "MAE"), ("bias", "bias (+ = too bright)"), ("halo_mae", "MAE inside the halo mask"),
                           ("ssim", "SSIM (higher is better)"), ("flip", "FLIP (lower is better)")):
            if not all(key in per_r[str(radius)][n] for per_r in r["rows"].values() for n in names):
                continue  # a run from before the perceptual metrics
            lines += [f"**{title} at radius {radius}** (procedural | held-out meshes)", "",
                      "| model | " + " | ".join(short) + " | mean (procedural) | mean (meshes) | max |", "|---" * (len(short) + 4) + "|"]
            for label, per_r in r["rows"].items():
                per = per_r[str(radius)]
                cells = " | ".join("-" if math.isnan(per[n][key]) else (f"{per[n][key]:+.4f}" if key == "bias" else f"{per[n][key]:.4f}")
                                   for n in names)
                worst = max((abs(per[n][key]) for n in names if not math.isnan(per[n][key])), default=math.nan)
                fmt = "{:+.4f}" if key == "bias" else "{:.4f}"
                lines.append(f"| {label} | {cells} | {fmt.format(_study_mean(per, proc, key))} | "
                             f"{fmt.format(_study_mean(per, meshes, key))} | {worst:.4f} |")
            lines.append("")
    if r.get("timings_1080p"):
        lines += ["**Time at 1920x1080** (\"high\", synthetic scene with boxes, median of torch.utils.benchmark)", "",
                  "| model | time |", "|---|---|"]
        lines += [f"| {k} | {v * 1000:.0f} ms |" for k, v in r["timings_1080p"].items()]
    return "\n".join(lines) + "\n"


def markdown(r: dict) -> str:
    scenes_all = r["tuning_scenes"] + r["held_out_scenes"]
    short = [s.replace("mesh:", "") for s in scenes_all]
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, ground truth {r['spp']} rays/px; "
             f"machine {r['machine']['platform']}, {r['machine']['threads']} threads.", "",
             f"Chosen defaults (tuned on {', '.join(r['tuning_scenes'])}; {', '.join(r['held_out_scenes'])} held out): `{r['chosen_defaults']}`.", ""]
    for radius in r["radii"]:
        lines += [f"**MAE at radius {radius}** (tuning scenes | held-out scenes)", "",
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
        lines += [f"**Means at radius {radius}**: MAE, SSIM (higher is better) and FLIP (lower is better; the AO as a "
                  "grey image), over the tuning scenes | the held-out scenes (table, slats and the meshes)", "",
                  "| configuration | MAE | SSIM | FLIP | MAE (held out) | SSIM (held out) | FLIP (held out) |",
                  "|---|---|---|---|---|---|---|"]
        for label, per_r in r["rows"].items():
            per = per_r[str(radius)]
            cells = []
            for group in (r["tuning_scenes"], r["held_out_scenes"]):
                for key, fmt in (("mae", ".4f"), ("ssim", ".4f"), ("flip", ".4f")):
                    vals = [per[s][key] for s in group if key in per[s]]
                    cells.append(format(sum(vals) / len(vals), fmt) if vals else "-")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    radius = r["radii"][-1]
    lines += [f"**All metrics of the default (\"high\") at radius {radius}**", "",
              "| scene | MAE | RMSE | PSNR | bias | SSIM | FLIP |", "|---|---|---|---|---|---|---|"]
    per = r["rows"]["high"][str(radius)]
    for s in scenes_all:
        m = per[s]
        lines.append(f"| {s} | {m['mae']:.4f} | {m['rmse']:.4f} | {m['psnr']:.1f} | {m['bias']:+.4f} | "
                     f"{m.get('ssim', float('nan')):.4f} | {m.get('flip', float('nan')):.4f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
