"""GTSO against the Embree specular-occlusion ground truth: every method x input x roughness x scene.

    python scripts/gtso_report.py --out docs/results         # ~10 min on 2 cores (7 compiling one timing row)
    python scripts/gtso_report.py --quick --out /tmp/gtso     # smoke run

Per procedural scene and roughness 0.1 / 0.3 / 0.5 / 0.8 (set on every face and in the G-buffer),
the MAE, mean signed bias, SSIM and FLIP of each method against ``raytraced_specular_occlusion``
(GGX visible-normal rays, radius 1), fed by three inputs:

* ``ray-traced``: the ray-traced AO and bent normal (the method's own error; no slices, so no
  ``bitmask`` method);
* ``GTAO horizon``: the "high" preset (rotated slices, the 4x4 filter), the paper's horizon model;
* ``GTAO bitmask``: the same with ``occlusion="bitmask"`` (the thin-occluder model);
* ``GTAO bitmask + back layer``: the same given the G-buffer's second depth layer (``back_depth``).

The ``bitmask`` method integrates the GGX lobe over each pixel's slices (``return_slices=True``);
the cone methods read the AO and bent normal of the same call. With the ray-traced input, also the cone
model evaluated exactly per pixel (the lobe masked by the cone, 256 samples: the floor of any cone
table). Also: the bitmask method's MAE
against its lobe samples per pixel, and the time of each method at 320x240. Writes
gtso_report.json and gtso_report.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import machine, write_report
from torchocc.gtao import PRESETS
from torchocc.gtso import LOBE_SAMPLES
from torchocc.metrics import error_metrics
from torchocc.reference import comparison_mask, raytraced_ao, raytraced_specular_occlusion

RADIUS = 1.0
ROUGHNESS = (0.1, 0.3, 0.5, 0.8)
VARIANTS = {
    "bitmask": dict(method="bitmask"),
    "cone_lobe": dict(method="cone_lobe"),
    "cone_lobe_3d (normal incidence)": dict(method="cone_lobe_3d"),
    "cone_cone": dict(method="cone_cone", cone_aperture="filament"),
    "cone_cone (Uludag aperture)": dict(method="cone_cone", cone_aperture="uludag"),
    "cone_cone_exact": dict(method="cone_cone_exact", cone_aperture="filament"),
    "cone_lobe, not normalised": dict(method="cone_lobe", normalize=False),
    "lagarde": dict(method="lagarde"),
    "ao": dict(method="ao"),
}
FEEDS = {  # GTAO options, and whether the call gets the G-buffer's second depth layer
    "ray-traced": None,
    "GTAO horizon": (dict(PRESETS["high"], occlusion="horizon"), False),
    "GTAO bitmask": (dict(PRESETS["high"], occlusion="bitmask"), False),
    "GTAO bitmask + back layer": (dict(PRESETS["high"], occlusion="bitmask"), True),
}
END_TO_END = [feed for feed in FEEDS if FEEDS[feed] is not None]
EXACT_CONE = "cone, exact lobe integral (256 samples)"
LOBE_STUDY = (8, 16, 32, 64, 128)
# the incidence slice's steps per side as multiples of the preset's (the labels follow the preset)
_STEPS = PRESETS["high"]["steps"]
INCIDENCE_STUDY = {"no incidence slice": dict(incidence_slice=False),
                   f"incidence slice, 1x steps ({_STEPS}, the default)": dict(),
                   f"incidence slice, 2x steps ({2 * _STEPS})": dict(incidence_steps=2 * _STEPS),
                   f"incidence slice, 4x steps ({4 * _STEPS})": dict(incidence_steps=4 * _STEPS)}
THIN = ("pillars", "table", "slats")  # where visibility is not a cone


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="96x72")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-meshes", action="store_true", help="the procedural scenes only")
    parser.add_argument("--no-timing", action="store_true", help="skip the timing table")
    parser.add_argument("--stem", default="gtso_report", help="output file names (<stem>.json, <stem>.md)")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp = "32x24", 32
    width, height = (int(v) for v in args.size.split("x"))
    torch.set_grad_enabled(False)
    names = scenes.procedural_names()
    # the test meshes, when present, were held out: no choice of the GTSO methods was made on them
    held_out = [] if args.no_meshes else [n for n in scenes.names() if n.startswith("mesh:")]
    names = names + held_out
    metrics = {key: {feed: {} for feed in FEEDS} for key in ("mae", "bias", "ssim", "flip")}
    lobe_study, incidence_study = {}, {}
    for name in names:
        g, geo = scenes.render(name, width, height)
        mask = comparison_mask(geo, g)
        inputs = {}
        for feed, spec in FEEDS.items():
            if spec is None:
                ao, bent = raytraced_ao(geo, g, radius=RADIUS, spp=args.spp, seed=31, return_bent_normal=True, progress=False)
                inputs[feed] = (ao, bent, None)
            else:
                options, layered = spec
                est = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, bent_normals=True, return_slices=True,
                                    back_depth=g.back_depth if layered else None, **options)
                inputs[feed] = (est.visibility, est.bent_normal, est.slices)
        variants = {label: torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, return_slices=True,
                                         **FEEDS["GTAO bitmask"][0], **extra).slices for label, extra in INCIDENCE_STUDY.items()}
        for rough in ROUGHNESS:
            gr = g.replace(roughness=torch.full_like(g.roughness, rough))
            truth = raytraced_specular_occlusion(geo, gr, spp=args.spp, radius=RADIUS, seed=37, roughness=rough)
            for label, variant in variants.items():
                so = torchocc.gtso(None, None, gr.normal, gr.roughness, gr.depth, gr.intrinsics, method="bitmask", slices=variant)
                incidence_study.setdefault(label, {}).setdefault(name, {})[str(rough)] = error_metrics(so, truth, mask)["mae"]
            for feed, (ao, bent, slices) in inputs.items():
                if slices is None:  # the cone model's floor: the lobe masked by the cone, integrated per pixel
                    m = error_metrics(exact_cone(ao, bent, gr), truth, mask, perceptual=True)
                    for key in metrics:
                        metrics[key][feed].setdefault(EXACT_CONE, {}).setdefault(name, {})[str(rough)] = m[key]
                for label, opts in VARIANTS.items():
                    if opts["method"] == "bitmask" and slices is None:
                        continue
                    so = torchocc.gtso(ao, bent, gr.normal, gr.roughness, gr.depth, gr.intrinsics, slices=slices, **opts)
                    m = error_metrics(so, truth, mask, perceptual=True)
                    for key in metrics:
                        metrics[key][feed].setdefault(label, {}).setdefault(name, {})[str(rough)] = m[key]
            slices = inputs["GTAO bitmask"][2]
            for count in LOBE_STUDY:
                so = torchocc.gtso(None, None, gr.normal, gr.roughness, gr.depth, gr.intrinsics, method="bitmask",
                                   slices=slices, lobe_samples=count)
                lobe_study.setdefault(str(count), {}).setdefault(name, {})[str(rough)] = error_metrics(so, truth, mask)["mae"]
        print(f"{name}: done", flush=True)
    report = {
        "command": "python scripts/gtso_report.py " + ("--quick " if args.quick else "")
                   + (f"--size {args.size} " if args.size != "96x72" and not args.quick else "")
                   + ("--no-timing " if args.no_timing else "") + ("--no-meshes " if args.no_meshes else "")
                   + (f"--stem {args.stem} " if args.stem != "gtso_report" else "") + f"--out {args.out}",
        "machine": machine(),
        "size": [width, height], "spp": args.spp, "radius": RADIUS, "roughness": ROUGHNESS, "scenes": names,
        "held_out": held_out,
        "feeds": {k: (None if v is None else {**v[0], "back_depth": v[1]}) for k, v in FEEDS.items()},
        "lobe_samples": LOBE_SAMPLES,
        **metrics, "lobe_study": lobe_study,
        "incidence_study": incidence_study, "timing_ms": None if args.no_timing else timing(),
    }
    write_report(args.out, args.stem, report, markdown(report), indent=None)  # one line: a third of the size


def exact_cone(ao: torch.Tensor, bent: torch.Tensor, g, samples: int = 256) -> torch.Tensor:
    """What any cone table approximates: ``Σ w 1[l·b >= cos α_v] / Σ w`` over ``samples`` GGX
    visible-normal samples per pixel for the pixel's own view, normal and bent normal (no table,
    no placement of the cone's axis)."""
    from torchocc.camera import batch_intrinsics, prepare_normals, valid_depth, view_vectors
    from torchocc.ggx import alpha_from_roughness, orthonormal_basis, reflected_samples

    b, _, h, w = g.depth.shape
    k = batch_intrinsics(g.intrinsics, b).double()
    n = prepare_normals(g.normal.double(), g.depth.double(), k).permute(0, 2, 3, 1)
    view = view_vectors(k, h, w).permute(0, 2, 3, 1)
    u = torch.quasirandom.SobolEngine(2, scramble=True, seed=5).draw(samples, dtype=torch.float64)
    t1, t2 = orthonormal_basis(n)
    v_local = torch.stack([(view * t1).sum(-1), (view * t2).sum(-1), (view * n).sum(-1).clamp_min(1e-4)], -1)
    v_local = (v_local / v_local.norm(dim=-1, keepdim=True))[..., None, :].expand(b, h, w, samples, 3)
    alpha = alpha_from_roughness(g.roughness.double()[:, 0])[..., None]
    light, wgt = reflected_samples(v_local, alpha, u[:, 0], u[:, 1])
    axis = bent.double().permute(0, 2, 3, 1)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    along = light[..., 0] * (t1 * axis).sum(-1)[..., None] + light[..., 1] * (t2 * axis).sum(-1)[..., None] \
        + light[..., 2] * (n * axis).sum(-1)[..., None]
    cos_av = torch.sqrt((1.0 - ao.double()[:, 0]).clamp_min(0.0))[..., None]
    so = (wgt * (along >= cos_av)).sum(-1) / wgt.sum(-1).clamp_min(1e-30)
    return torch.where(valid_depth(g.depth), so[:, None].float(), torch.ones_like(g.depth))


def timing(width: int = 320, height: int = 240, repeat: int = 3) -> dict:
    """Milliseconds per call of each method at ``width x height`` (spheres, roughness 0.3, eager,
    best of ``repeat``), and of the GTAO call that feeds it (eager, and compiled once)."""
    g, _ = scenes.render("spheres", width, height)
    gr = g.replace(roughness=torch.full_like(g.roughness, 0.3))
    out = {}

    def best(fn):
        times = []
        for _ in range(repeat):
            start = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - start))
        return min(times)

    horizon = dict(FEEDS["GTAO horizon"][0], radius=RADIUS, bent_normals=True)
    out["gtao (horizon, high)"] = best(lambda: torchocc.gtao(gr.depth, gr.normal, gr.intrinsics, **horizon))
    options = dict(FEEDS["GTAO bitmask"][0], radius=RADIUS, bent_normals=True)
    out["gtao (bitmask, high)"] = best(lambda: torchocc.gtao(gr.depth, gr.normal, gr.intrinsics, **options))
    out["gtao (bitmask, high), with slices"] = best(lambda: torchocc.gtao(gr.depth, gr.normal, gr.intrinsics, return_slices=True,
                                                                        **options))
    compiled = dict(options, compile=True)
    torchocc.gtao(gr.depth, gr.normal, gr.intrinsics, return_slices=True, **compiled)  # compiles, once per process
    out["gtao (bitmask, high), with slices, compiled"] = best(lambda: torchocc.gtao(gr.depth, gr.normal, gr.intrinsics,
                                                                                  return_slices=True, **compiled))
    out["gtao (bitmask, high), with slices, no incidence slice"] = best(lambda: torchocc.gtao(
        gr.depth, gr.normal, gr.intrinsics, return_slices=True, incidence_slice=False, **options))
    est = torchocc.gtao(gr.depth, gr.normal, gr.intrinsics, return_slices=True, **options)
    for label, opts in VARIANTS.items():
        out[label] = best(lambda opts=opts: torchocc.gtso(est.visibility, est.bent_normal, gr.normal, gr.roughness, gr.depth,
                                                           gr.intrinsics, slices=est.slices, **opts))
    return {"size": [width, height], "threads": torch.get_num_threads(), "ms": out}


def _mean(per: dict, names, rough) -> float:
    return statistics.mean(per[n][str(x)] for n in names for x in rough)


def markdown(r: dict) -> str:
    names, rough = r["scenes"], r["roughness"]
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, {r['spp']} rays/px, radius {r['radius']}; "
             f"machine {r['machine']['platform']}, {r['machine']['threads']} threads. Inputs: ray-traced AO + bent "
             "normal; GTAO \"high\" (horizon model); GTAO \"high\" with `occlusion=\"bitmask\"`, without and with the "
             "G-buffer's second depth layer. "
             f"`bitmask` method: {r['lobe_samples']} lobe samples per pixel.", ""]
    for feed in r["mae"]:
        lines += [f"**{feed}**: MAE per roughness (mean over scenes), mean bias, FLIP and SSIM (means over scenes and "
                  "roughness), MAE per scene (mean over roughness)", "",
                  "| method | " + " | ".join(f"r={x}" for x in rough) + " | bias | FLIP | SSIM | " + " | ".join(names) + " |",
                  "|---" * (4 + len(rough) + len(names)) + "|"]
        for label, per in r["mae"][feed].items():
            cells = [_mean(per, names, [x]) for x in rough]
            cells += [_mean(r[key][feed][label], names, rough) for key in ("bias", "flip", "ssim")]
            cells += [_mean(per, [n], rough) for n in names]
            lines.append(f"| {label} | " + " | ".join(f"{v:+.4f}" if i == len(rough) else f"{v:.4f}"
                                                      for i, v in enumerate(cells)) + " |")
        lines.append("")
    held_out = r.get("held_out", [])
    if held_out:
        tuned = [n for n in names if n not in held_out]
        lines += ["**Procedural scenes and the held-out test meshes**: mean MAE per roughness over each group", "",
                  "| input | method | " + " | ".join(f"scenes r={x}" for x in rough) + " | " + " | ".join(f"meshes r={x}" for x in rough)
                  + " |", "|---" * (2 + 2 * len(rough)) + "|"]
        for feed, per_label in r["mae"].items():
            for label in ("bitmask", "cone_lobe", "cone_lobe_3d (normal incidence)", "lagarde", "ao"):
                if label in per_label:
                    cells = [_mean(per_label[label], group, [x]) for group in (tuned, held_out) for x in rough]
                    lines.append(f"| {feed} | {label} | " + " | ".join(f"{v:.4f}" for v in cells) + " |")
        lines.append("")
    lines += targets(r)
    lines += ["**The bitmask method's lobe samples per pixel** (GTAO bitmask input): MAE per roughness, mean over scenes", "",
              "| samples | " + " | ".join(f"r={x}" for x in rough) + " |", "|---" * (1 + len(rough)) + "|"]
    for count, per in r["lobe_study"].items():
        lines.append(f"| {count} | " + " | ".join(f"{_mean(per, names, [x]):.4f}" for x in rough) + " |")
    if "incidence_study" in r:
        lines += ["", "**The incidence slice** (one more slice per pixel in the plane of V and N, GTAO bitmask input, "
                  f"{PRESETS['high']['steps']} steps per side for the others): MAE of the bitmask method per roughness, mean "
                  "over scenes (largest)", "",
                  "| variant | " + " | ".join(f"r={x}" for x in rough) + " |", "|---" * (1 + len(rough)) + "|"]
        for label, per in r["incidence_study"].items():
            cells = [f"{_mean(per, names, [x]):.4f} ({max(per[n][str(x)] for n in names):.4f})" for x in rough]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    t = r["timing_ms"]
    if t:
        lines += ["", f"**Time per call**, {t['size'][0]}x{t['size'][1]}, eager unless marked, {t['threads']} threads, "
                  "best of 3 (ms)", "", "| call | ms |", "|---|---|"]
        lines += [f"| {label} | {ms:.1f} |" for label, ms in t["ms"].items()]
    columns = [*VARIANTS, EXACT_CONE]
    lines += ["", "**Every scene and roughness, MAE**", "",
              "| input | scene | roughness | " + " | ".join(columns) + " |", "|---" * (3 + len(columns)) + "|"]
    for feed, per_label in r["mae"].items():
        for n in names:
            for x in rough:
                cells = [f"{per_label[label][n][str(x)]:.4f}" if label in per_label else "" for label in columns]
                lines.append(f"| {feed} | {n} | {x} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def targets(r: dict) -> list:
    """Issue 14's targets, checked on this run's numbers."""
    names, rough, mae = r["scenes"], r["roughness"], r["mae"]
    rt = mae["ray-traced"]["cone_lobe"]
    worst_rt = max(rt[n][str(x)] for n in names for x in rough)
    above = sum(rt[n][str(x)] > 0.03 for n in names for x in rough)
    lines = ["**Targets**", "",
             f"- Fed by ray tracing, cone_lobe's largest MAE over every scene and roughness: {worst_rt:.4f} (target <= 0.03); "
             f"above 0.03 on {above} of {len(names) * len(rough)} scene x roughness cells.",
             ]
    best_feed, best_method, best_worst = None, None, None
    for feed in END_TO_END:
        for label, per in mae[feed].items():
            worst = max(per[n][str(x)] for n in names for x in rough)
            if best_worst is None or worst < best_worst:
                best_feed, best_method, best_worst = feed, label, worst
    lines.append(f"- End to end, the smallest largest-MAE over every scene and roughness: {best_method} on {best_feed}, "
                 f"{best_worst:.4f} (target <= 0.05).")
    for feed in END_TO_END:
        per = mae[feed]
        losses = []
        for n in names:
            for x in rough:
                if x > 0.5:
                    continue
                best = min((per[label][n][str(x)], label) for label in per if label not in ("lagarde", "ao"))
                rival = min(per["lagarde"][n][str(x)], per["ao"][n][str(x)])
                if best[0] > rival:
                    losses.append(f"{n} r={x} ({best[1]} {best[0]:.4f} vs {rival:.4f})")
        lines.append(f"- {feed}, roughness <= 0.5: the best GTSO method beats Lagarde and AO-as-SO on "
                     f"{len(names) * sum(x <= 0.5 for x in rough) - len(losses)} of {len(names) * sum(x <= 0.5 for x in rough)} "
                     f"scene x roughness cells" + (f"; loses on {', '.join(losses)}" if losses else "") + ".")
    for feed in ("GTAO bitmask", "GTAO bitmask + back layer"):
        per = mae[feed]
        for group, members in (("thin scenes " + "/".join(THIN), THIN), ("the others", [n for n in names if n not in THIN])):
            members = [n for n in members if n in names]
            worse = [f"{n} r={x}" for n in members for x in rough if per["bitmask"][n][str(x)] > per["cone_lobe"][n][str(x)]]
            if members:
                lines.append(f"- {feed} input, {group}: bitmask method MAE {_mean(per['bitmask'], members, rough):.4f} "
                             f"vs cone_lobe {_mean(per['cone_lobe'], members, rough):.4f}; worse than cone_lobe on "
                             + (", ".join(worse) if worse else "no cell") + ".")
    return lines + [""]


if __name__ == "__main__":
    main()
