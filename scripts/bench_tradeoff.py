"""The speed/accuracy trade: GTAO presets and pipeline configs against Monte Carlo, on one figure.

    python scripts/bench_tradeoff.py --out docs/results          # ~15 min on 2 cores
    python scripts/bench_tradeoff.py --quick --out /tmp/trade    # smoke run (~1 min)

On each built-in procedural scene (one frame, ``--size``, AO radius 1):

* every GTAO preset, the bitmask model at "high" and "ultra" (with its default thickness, at "high" also the
  constant one, and with
  the scene's second depth layer), and pipeline configs over slices x steps x resolution factor x denoising
  (none / the 4x4 spatial filter / spatial + temporal, the temporal ones after ``--frames``
  frames of a static camera, the steady state a still shot converges to);
* Monte Carlo: Embree ray tracing of the real scene at 1, 2, 4 ... ``--mc-spp`` rays per pixel
  (seed 1), and Monte Carlo through the depth buffer (``heightfield_ao``, seed 1) at
  1 ... ``--hf-spp`` (that marcher costs ~1.7 s per ray per pixel at 256x192 on 2 cores, so its
  curve stops earlier).

Errors (MAE, RMSE, PSNR, bias, and SSIM and FLIP against the mesh, over the comparison mask) against the mesh ground truth: Embree at
``--ref-spp`` rays per pixel (seed 0, cached under .cache/ground_truth), and against the
heightfield reference: GTAO's exhaustive quadrature (32 slices, every pixel to the border,
no radius heuristic or falloff), which agrees with the independent Monte Carlo marcher to MAE
0.0045 (docs/results/gtao_report.md). Times per frame: ``torch.utils.benchmark`` (median and
interquartile range of ``blocked_autorange``) for GTAO and the pipeline, with the default
backend, the kernel (``--timing compile`` times the torch path through torch.compile, ``--timing
torch`` the eager torch path; the eager torch path's times are recorded beside the others); one run each for Monte Carlo (its runs are long and their spread is small next to the
differences measured).

Headline: for each GTAO method, the Monte Carlo time that reaches the same mean MAE against
the mesh ground truth (log-log interpolation between measured sample counts), divided by the
method's time. Where Monte Carlo never gets as close at the largest sample count measured the
ratio is a lower bound (">"); where one ray per pixel is already as accurate, an upper bound ("<").

Writes bench_tradeoff.json, bench_tradeoff.md and bench_tradeoff.png to ``--out``.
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
import torch.utils.benchmark as tb

import torchocc
from torchocc import OcclusionPipeline, PipelineConfig, scenes
from torchocc.evaluation import load_frame, machine, write_report
from torchocc.gtao import PRESETS
from torchocc.metrics import error_metrics
from torchocc.reference import heightfield_ao, raytraced_ao

RADIUS = 1.0
# label -> (preset, extra options, pass the second depth layer)
METHODS = {
    "low": ("low", dict(occlusion="horizon"), False), "medium": ("medium", dict(occlusion="horizon"), False),
    "high": ("high", dict(occlusion="horizon"), False), "ultra": ("ultra", dict(occlusion="horizon"), False),
    "paper": ("paper", {}, False),  # the paper's horizon model
    "high, noise none": ("high", dict(occlusion="horizon", noise="none", spatial_filter=False), False),
    "high bitmask": ("high", dict(occlusion="bitmask"), False),
    "high bitmask, constant thickness": ("high", dict(occlusion="bitmask", thickness_model="constant"), False),
    "high bitmask + layer": ("high", dict(occlusion="bitmask"), True),
    "ultra bitmask": ("ultra", dict(occlusion="bitmask"), False),
    "ultra bitmask + layer": ("ultra", dict(occlusion="bitmask"), True),
}


def pipeline_configs(mode: dict | None = None) -> dict:
    """slices x steps x resolution factor x denoising."""
    out = {}
    for slices, steps in ((1, 6), (1, 16), (2, 16), (4, 8)):
        for resolution in (1, 2):
            for denoise in ("none", "spatial", "spatial+temporal"):
                noise = "none" if denoise == "none" else "paper"
                cfg = PipelineConfig(gtao=dict(slices=slices, steps=steps, noise=noise, radius=RADIUS, **(mode or {})),
                                     resolution=resolution,
                                     spatial=denoise != "none", temporal=denoise == "spatial+temporal", outputs=("visibility",))
                out[f"{slices}x{steps} 1/{resolution} {denoise}"] = cfg
    return out


def timed(fn, min_run_time: float) -> dict:
    m = tb.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads()).blocked_autorange(min_run_time=min_run_time)
    return {"median_s": m.median, "iqr_s": m.iqr}


def once(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def summarise(per_scene: dict) -> dict:
    """Mean over scenes of each error metric and of the median time; time spread across scenes."""
    out = {}
    for ref in ("mesh", "heightfield"):
        rows = [s[ref] for s in per_scene.values() if ref in s]
        if rows:
            out[ref] = {k: statistics.fmean(r[k] for r in rows) for k in ("mae", "rmse", "bias", "ssim", "flip")
                        if all(k in r for r in rows)}
            # PSNR of the mean squared error over the scenes (a mean of per-scene PSNRs would be
            # dominated by the near-exact open plane)
            mse = statistics.fmean(r["rmse"] ** 2 for r in rows)
            out[ref]["psnr"] = 10.0 * math.log10(1.0 / mse) if mse > 0 else math.inf
    times = [s["time"]["median_s"] for s in per_scene.values()]
    out["time_s"] = statistics.fmean(times)
    eager = [s["time_eager"]["median_s"] for s in per_scene.values() if s.get("time_eager")]
    if eager:
        out["time_eager_s"] = statistics.fmean(eager)
    out["time_min_s"], out["time_max_s"] = min(times), max(times)
    out["time_iqr_s"] = statistics.fmean(s["time"].get("iqr_s", 0.0) for s in per_scene.values())
    return out


def equal_error_speedup(method_time: float, method_mae: float, curve: list) -> dict:
    """Monte Carlo time at the method's MAE (log-log interpolation over the measured curve)."""
    pts = sorted((c["spp"], c["time_s"], c["mesh"]["mae"]) for c in curve)
    if method_mae >= pts[0][2]:
        return {"bound": "<", "speedup": pts[0][1] / method_time, "mc_spp": pts[0][0]}
    for (s0, t0, e0), (s1, t1, e1) in zip(pts, pts[1:]):
        if e0 > method_mae >= e1:
            a = (math.log(method_mae) - math.log(e0)) / (math.log(e1) - math.log(e0))
            t = math.exp(math.log(t0) + a * (math.log(t1) - math.log(t0)))
            spp = math.exp(math.log(s0) + a * (math.log(s1) - math.log(s0)))
            return {"bound": "=", "speedup": t / method_time, "mc_spp": spp}
    return {"bound": ">", "speedup": pts[-1][1] / method_time, "mc_spp": pts[-1][0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="256x192")
    parser.add_argument("--ref-spp", type=int, default=1024, help="rays per pixel of the Embree mesh ground truth")
    parser.add_argument("--mc-spp", type=int, default=256, help="largest Embree Monte Carlo sample count")
    parser.add_argument("--hf-spp", type=int, default=8, help="largest depth-buffer Monte Carlo sample count")
    parser.add_argument("--frames", type=int, default=8, help="frames accumulated by the temporal configs")
    parser.add_argument("--min-run-time", type=float, default=0.3)
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: the procedural ones)")
    parser.add_argument("--tag", default="", help="suffix of the output files (e.g. _meshes for a run on --scenes mesh:...)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--timing", choices=("kernel", "compile", "torch"), default="kernel",
                        help="what times GTAO and the pipeline: the kernel (the default backend), the torch path through "
                        "torch.compile, or the eager torch path (recorded beside the others as 'eager')")
    parser.add_argument("--eager", action="store_true", help="the same as --timing torch")
    parser.add_argument("--replot", action="store_true", help="rewrite the summaries, table and figure from --out's JSON")
    parser.add_argument("--keep-heightfield", action="store_true",
                        help="take the depth-buffer Monte Carlo curve from --out's JSON instead of measuring it again "
                        "(it does not depend on how GTAO is run, and at 64 rays/px it is most of the run)")
    parser.add_argument("--only-heightfield", action="store_true",
                        help="rerun only the depth-buffer Monte Carlo curve (up to --hf-spp) into --out's JSON")
    args = parser.parse_args()
    if args.replot:
        with open(os.path.join(args.out, f"bench_tradeoff{args.tag}.json")) as f:
            results = json.load(f)
        for group in ("presets", "pipeline"):
            for x in results[group].values():
                x.update(summarise(x["per_scene"]))
        for key in ("mc_embree", "mc_heightfield"):
            for c in results[key]:
                c.update(summarise(c["per_scene"]))
        write(results, args.out, args.tag)
        return
    previous = None
    if args.only_heightfield:
        with open(os.path.join(args.out, f"bench_tradeoff{args.tag}.json")) as f:
            previous = json.load(f)
        setup = previous["setup"]
        args.size, args.ref_spp, args.scenes = setup["size"], setup["ref_spp"], ",".join(setup["scenes"])
    if args.quick:
        args.size, args.ref_spp, args.mc_spp, args.hf_spp, args.frames, args.min_run_time = "48x36", 64, 16, 2, 3, 0.05
        args.scenes = args.scenes or "corner,pillars"
    args.scenes = args.scenes or ",".join(scenes.procedural_names())
    width, height = (int(v) for v in args.size.split("x"))
    torch.set_grad_enabled(False)
    names = args.scenes.split(",")

    frames = {}
    for name in names:
        fr = load_frame(name, width, height, spp=args.ref_spp, seed=0)
        g = fr.gbuffer
        mesh = fr.reference(RADIUS)
        height_ref = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, slices=32, steps="all", falloff=0.0,
                                   radius_scale=1.0).visibility
        frames[name] = (fr, mesh, height_ref)
        print(f"references ready: {name}", flush=True)

    def errors(est, name):
        fr, mesh, height_ref = frames[name]
        return {"mesh": error_metrics(est, mesh, fr.mask, perceptual=True), "heightfield": error_metrics(est, height_ref, fr.mask)}

    def spp_counts(top):
        return [1 << i for i in range(int(math.log2(top)) + 1)]

    def heightfield_curve():
        curve = []
        for spp in spp_counts(args.hf_spp):
            per_scene = {}
            for name in names:
                g = frames[name][0].gbuffer
                est, seconds = once(lambda: heightfield_ao(g.depth, g.normal, g.intrinsics, radius=RADIUS, spp=spp, seed=1,
                                                           progress=False))
                per_scene[name] = {**errors(est, name), "time": {"median_s": seconds}}
            curve.append({"spp": spp, "per_scene": per_scene, **summarise(per_scene)})
            print(f"depth-buffer MC {spp} spp: MAE {curve[-1]['mesh']['mae']:.4f}, {curve[-1]['time_s'] * 1000:.1f} ms",
                  flush=True)
        return curve

    if previous is not None:
        previous["mc_heightfield"] = heightfield_curve()
        previous["setup"]["heightfield_command"] = (f"python scripts/bench_tradeoff.py --only-heightfield --hf-spp {args.hf_spp} "
                                                    + (f"--tag {args.tag} " if args.tag else "") + f"--out {args.out}")
        previous["setup"]["heightfield_machine"] = machine()
        write(previous, args.out, args.tag)
        return

    results = {"presets": {}, "pipeline": {}, "mc_embree": [], "mc_heightfield": []}

    timing = "torch" if args.eager else args.timing
    mode = {"kernel": dict(backend="kernel"), "compile": dict(compile=True), "torch": dict(backend="torch")}[timing]
    time_eager = timing != "torch"  # the eager torch path's time beside a faster mode's
    for label, (preset, extra, layered) in METHODS.items():
        module = torchocc.GTAO.preset(preset, radius=RADIUS, **mode, **extra)
        eager_module = torchocc.GTAO.preset(preset, radius=RADIUS, backend="torch", **extra)
        per_scene = {}
        for name in names:
            g = frames[name][0].gbuffer
            back = g.back_depth if layered else None
            est = module(g.depth, g.normal, g.intrinsics, back_depth=back).visibility
            per_scene[name] = {**errors(est, name),
                               "time": timed(lambda: module(g.depth, g.normal, g.intrinsics, back_depth=back), args.min_run_time),
                               "time_eager": timed(lambda: eager_module(g.depth, g.normal, g.intrinsics, back_depth=back),
                                                   args.min_run_time) if time_eager else None}
        results["presets"][label] = {"per_scene": per_scene, **summarise(per_scene),
                                     "options": {**PRESETS[preset], **extra, "second_layer": layered}}
        print(f"preset {label}: MAE {results['presets'][label]['mesh']['mae']:.4f}, "
              f"{results['presets'][label]['time_s'] * 1000:.1f} ms", flush=True)

    for label, cfg in pipeline_configs(mode).items():
        per_scene = {}
        for name in names:
            g = frames[name][0].gbuffer
            pipe = OcclusionPipeline(cfg)
            count = args.frames if cfg.temporal else 1
            for f in range(count):
                est = pipe(g, frame=f)["visibility"]
            per_scene[name] = {**errors(est, name), "time": timed(lambda: pipe(g), args.min_run_time)}
        results["pipeline"][label] = {"per_scene": per_scene, **summarise(per_scene)}
        print(f"pipeline {label}: MAE {results['pipeline'][label]['mesh']['mae']:.4f}, "
              f"{results['pipeline'][label]['time_s'] * 1000:.1f} ms", flush=True)

    for spp in spp_counts(args.mc_spp):
        per_scene = {}
        for name in names:
            fr = frames[name][0]
            est, seconds = once(lambda: raytraced_ao(fr.geometry, fr.gbuffer, radius=RADIUS, spp=spp, seed=1, progress=False))
            per_scene[name] = {**errors(est, name), "time": {"median_s": seconds}}
        results["mc_embree"].append({"spp": spp, "per_scene": per_scene, **summarise(per_scene)})
        print(f"Embree MC {spp} spp: MAE {results['mc_embree'][-1]['mesh']['mae']:.4f}, "
              f"{results['mc_embree'][-1]['time_s'] * 1000:.1f} ms", flush=True)

    kept = None
    if args.keep_heightfield:
        with open(os.path.join(args.out, f"bench_tradeoff{args.tag}.json")) as f:
            kept = json.load(f)
        if kept.get("setup", {}).get("scenes") != names or kept["setup"].get("size") != args.size:
            # a curve averaged over other scenes or another size is not comparable: measure it
            print("the kept depth-buffer curve was measured on other scenes or another size: measuring it again", flush=True)
            kept = None
    if kept is not None:
        results["mc_heightfield"] = kept["mc_heightfield"]
        kept_setup = kept.get("setup", {})
        heightfield_from = kept_setup.get("heightfield_command", kept_setup.get("command"))
    else:
        results["mc_heightfield"] = heightfield_curve()
        heightfield_from = None

    results["machine"] = machine()
    results["setup"] = {"size": args.size, "radius": RADIUS, "scenes": names, "ref_spp": args.ref_spp, "frames": args.frames,
                        "timing": {"kernel": "backend=kernel", "compile": "compile=True", "torch": "eager (torch path)"}[timing],
                        "command": "python scripts/bench_tradeoff.py " + ("--quick " if args.quick else "")
                                   + (f"--timing {timing} " if timing != "kernel" else "")
                                   + ("--keep-heightfield " if args.keep_heightfield else "")
                                   + (f"--scenes {args.scenes} --tag {args.tag} " if args.tag else "")
                                   + (f"--hf-spp {args.hf_spp} " if args.hf_spp != 8 and not args.quick else "") + f"--out {args.out}"}
    if heightfield_from:
        results["setup"]["heightfield_command"] = heightfield_from
    write(results, args.out, args.tag)


def write(results: dict, out_dir: str, tag: str = "") -> None:
    """Headline speedups, then the JSON, the markdown table and the figure."""
    headline = {}
    for group in ("presets", "pipeline"):
        for label, r in results[group].items():
            headline[label] = {curve: equal_error_speedup(r["time_s"], r["mesh"]["mae"], results[curve])
                               for curve in ("mc_embree", "mc_heightfield")}
    results["headline"] = headline
    write_report(out_dir, f"bench_tradeoff{tag}", results, markdown(results), echo=False)
    plot(results, os.path.join(out_dir, f"bench_tradeoff{tag}.png"))
    print(markdown(results))


def _perc(x: dict, key: str) -> str:
    """A perceptual metric against the mesh, or "-" in a JSON from before they were measured."""
    return f"{x['mesh'][key]:.4f}" if key in x["mesh"] else "-"


def _fmt_speedup(h: dict) -> str:
    return f"{h['bound'] if h['bound'] != '=' else ''}{h['speedup']:.1f}x ({h['mc_spp']:.0f} spp)"


def markdown(r: dict) -> str:
    s, m = r["setup"], r["machine"]
    lines = [f"Command: `{s['command']}`; {m['platform']}, {m['threads']} threads, torch {m['torch']}, CPU. "
             f"{len(s['scenes'])} scenes ({', '.join(s['scenes'])}) at {s['size']}, AO radius {s['radius']}; mesh ground truth: Embree "
             f"{s['ref_spp']} spp. Errors are means over the scenes; time is the mean over scenes of the median time per "
             f"frame, GTAO timed {s.get('timing', 'eager')} (IQR: mean interquartile range of the timing runs; eager: the same "
             "method in eager mode)." + (f" The depth-buffer MC curve was rerun by `{s['heightfield_command']}`."
                                         if "heightfield_command" in s else ""), "",
             "| method | time per frame | IQR | eager | MAE (mesh) | RMSE | PSNR | bias | SSIM | FLIP | MAE (heightfield) | "
             "equal-error speedup vs Embree MC | vs depth-buffer MC |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for group in ("presets", "pipeline"):
        for label, x in r[group].items():
            h = r["headline"][label]
            name = f"preset {label}" if group == "presets" else label
            eager = f"{x['time_eager_s'] * 1000:.1f} ms" if "time_eager_s" in x else ""
            lines.append(f"| {name} | {x['time_s'] * 1000:.1f} ms | {x['time_iqr_s'] * 1000:.1f} ms | {eager} | {x['mesh']['mae']:.4f} | "
                         f"{x['mesh']['rmse']:.4f} | {x['mesh']['psnr']:.1f} | {x['mesh']['bias']:+.4f} | {_perc(x, 'ssim')} | "
                         f"{_perc(x, 'flip')} | {x['heightfield']['mae']:.4f} | {_fmt_speedup(h['mc_embree'])} | {_fmt_speedup(h['mc_heightfield'])} |")
    for key, title in (("mc_embree", "Embree MC (real scene)"), ("mc_heightfield", "depth-buffer MC (heightfield_ao)")):
        lines += ["", f"{title}:", "", "| spp | time per frame | MAE (mesh) | RMSE | PSNR | bias | SSIM | FLIP | MAE (heightfield) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for c in r[key]:
            lines.append(f"| {c['spp']} | {c['time_s'] * 1000:.1f} ms | {c['mesh']['mae']:.4f} | {c['mesh']['rmse']:.4f} | "
                         f"{c['mesh']['psnr']:.1f} | {c['mesh']['bias']:+.4f} | {_perc(c, 'ssim')} | {_perc(c, 'flip')} | "
                         f"{c['heightfield']['mae']:.4f} |")
    lines += ["", "Speedup: Monte Carlo time at the method's mean MAE against the mesh ground truth (log-log interpolation; "
              "in brackets the equivalent rays per pixel) over the method's time. `>`: Monte Carlo does not get that close "
              "at its largest measured count (a lower bound); `<`: one ray per pixel is already as close (an upper bound)."]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed (extra 'plot'): no figure")
        return
    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=110)
    for key, label, style in (("mc_embree", "Embree MC (real scene)", "-o"), ("mc_heightfield", "depth-buffer MC", "-s")):
        xs = [c["time_s"] * 1000 for c in r[key]]
        ys = [c["mesh"]["mae"] for c in r[key]]
        ax.plot(xs, ys, style, ms=4, label=label, color=None if key == "mc_heightfield" else "k")
        for c, x, y in zip(r[key], xs, ys):
            if c["spp"] in (1, 16, 256):
                ax.annotate(f"{c['spp']} spp", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    pts = [(x["time_s"] * 1000, x["mesh"]["mae"]) for x in r["pipeline"].values()]
    ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=14, c="tab:green", alpha=0.6, label="pipeline configs")
    # a label goes to the first side (right below, right above, left below, left above) whose
    # strip next to its marker holds no other preset's marker nor a label placed before it
    marks = [(math.log10(x["time_s"] * 1000), math.log10(x["mesh"]["mae"])) for x in r["presets"].values()]
    sides = (((5, -10), "left", 1, -1), ((5, 6), "left", 1, 1), ((-6, -10), "right", -1, -1), ((-6, 6), "right", -1, 1))
    taken = []
    for index, (name, x) in enumerate(r["presets"].items()):
        bitmask = "bitmask" in name
        color = "tab:purple" if bitmask else "tab:red"
        t, e = x["time_s"] * 1000, x["mesh"]["mae"]
        ax.scatter([t], [e], s=40, c=color, marker="s" if bitmask else "D")
        lt, le = marks[index]

        def clear(side):
            _, _, dx, dy = side
            box = (lt, lt + dx * 0.45) if dx > 0 else (lt - 0.45, lt)
            ys = (le, le + dy * 0.07) if dy > 0 else (le - 0.07, le)
            others = [m for k, m in enumerate(marks) if k != index] + taken
            return not any(min(box) <= mt <= max(box) and min(ys) <= me <= max(ys) for mt, me in others)

        side = next((sd for sd in sides if clear(sd)), sides[0])
        ax.annotate(name, (t, e), textcoords="offset points", xytext=side[0], fontsize=7, color=color, ha=side[1])
        taken.append((lt + side[2] * 0.2, le + side[3] * 0.035))
    ax.scatter([], [], s=40, c="tab:red", marker="D", label="GTAO presets (horizon)")
    ax.scatter([], [], s=40, c="tab:purple", marker="s", label="GTAO bitmask")
    every = [(x["time_s"] * 1000, x["mesh"]["mae"]) for group in ("presets", "pipeline") for x in r[group].values()]
    every += [(c["time_s"] * 1000, c["mesh"]["mae"]) for key in ("mc_embree", "mc_heightfield") for c in r[key]]
    front, best = [], math.inf
    for t, e in sorted(every):
        if e < best:
            front.append((t, e))
            best = e
    ax.step([p[0] for p in front], [p[1] for p in front], where="post", color="0.6", lw=1, ls="--", label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"time per frame (ms, CPU, 2 cores; GTAO {r['setup'].get('timing', 'eager')})")
    ax.set_ylabel("MAE vs Embree mesh ground truth")
    ax.set_title(f"Speed vs accuracy, {r['setup']['size']}, mean of {len(r['setup']['scenes'])} scenes"
                 + (" (meshes)" if all(n.startswith("mesh:") for n in r["setup"]["scenes"]) else ""))
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
