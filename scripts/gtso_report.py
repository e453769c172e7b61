"""GTSO against the Embree specular-occlusion ground truth.

    python scripts/gtso_report.py --out docs/results         # ~3 min on 2 cores
    python scripts/gtso_report.py --quick --out /tmp/gtso     # smoke run

Per procedural scene and roughness 0.1 / 0.3 / 0.5 / 0.8 (set on every face and in the G-buffer),
the MAE, SSIM and FLIP of each method against ``raytraced_specular_occlusion`` (GGX visible-normal rays,
radius 1), fed (a) by the ray-traced AO and bent normal, (b) by GTAO's ("high" preset: noise and the 4x4 filter).
Writes gtso_report.json and gtso_report.md.
"""

from __future__ import annotations

import argparse
import os
import statistics

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import machine, write_report
from torchocc.gtao import PRESETS
from torchocc.metrics import error_metrics
from torchocc.reference import comparison_mask, raytraced_ao, raytraced_specular_occlusion

RADIUS = 1.0
ROUGHNESS = (0.1, 0.3, 0.5, 0.8)
VARIANTS = {
    "cone_lobe": dict(method="cone_lobe"),
    "cone_cone": dict(method="cone_cone", cone_aperture="filament"),
    "cone_cone (Uludag aperture)": dict(method="cone_cone", cone_aperture="uludag"),
    "cone_cone_exact": dict(method="cone_cone_exact", cone_aperture="filament"),
    "cone_lobe, not normalised": dict(method="cone_lobe", normalize=False),
    "lagarde": dict(method="lagarde"),
    "ao": dict(method="ao"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="96x72")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp = "32x24", 32
    width, height = (int(v) for v in args.size.split("x"))
    torch.set_grad_enabled(False)
    names = scenes.procedural_names()
    results = {"a": {}, "b": {}}  # MAE
    perceptual = {"ssim": {"a": {}, "b": {}}, "flip": {"a": {}, "b": {}}}
    for name in names:
        g, geo = scenes.render(name, width, height)
        mask = comparison_mask(geo, g)
        ao_rt, bent_rt = raytraced_ao(geo, g, radius=RADIUS, spp=args.spp, seed=31, return_bent_normal=True, progress=False)
        est = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=RADIUS, bent_normals=True, **PRESETS["high"])
        for rough in ROUGHNESS:
            gr = g.replace(roughness=torch.full_like(g.roughness, rough))
            truth = raytraced_specular_occlusion(geo, gr, spp=args.spp, radius=RADIUS, seed=37, roughness=rough)
            for feed, (ao, bent) in (("a", (ao_rt, bent_rt)), ("b", (est.visibility, est.bent_normal))):
                for label, opts in VARIANTS.items():
                    so = torchocc.gtso(ao, bent, gr.normal, gr.roughness, gr.depth, gr.intrinsics, **opts)
                    m = error_metrics(so, truth, mask, perceptual=True)
                    results[feed].setdefault(label, {}).setdefault(name, {})[str(rough)] = m["mae"]
                    for key in ("ssim", "flip"):
                        perceptual[key][feed].setdefault(label, {}).setdefault(name, {})[str(rough)] = m[key]
        print(f"{name}: done", flush=True)
    report = {
        "command": "python scripts/gtso_report.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
        "machine": machine(),
        "size": [width, height], "spp": args.spp, "radius": RADIUS, "roughness": ROUGHNESS, "results": results,
        "ssim": perceptual["ssim"], "flip": perceptual["flip"],
    }
    write_report(args.out, "gtso_report", report, markdown(report, names))


def markdown(r: dict, names: list) -> str:
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, {r['spp']} rays/px, radius {r['radius']}; "
             f"machine {r['machine']['platform']}, {r['machine']['threads']} threads.", ""]
    titles = {"a": "(a) fed by the ray-traced AO and bent normal", "b": "(b) fed by GTAO (\"high\" preset)"}
    for feed in ("a", "b"):
        lines += [f"**MAE {titles[feed]}**, per roughness averaged over scenes, then per scene averaged over roughness", "",
                  "| method | " + " | ".join(f"r={x}" for x in r["roughness"]) + " | " + " | ".join(names) + " |",
                  "|---" * (1 + len(r["roughness"]) + len(names)) + "|"]
        for label, per in r["results"][feed].items():
            by_r = [statistics.mean(per[n][str(x)] for n in names) for x in r["roughness"]]
            by_n = [statistics.mean(per[n].values()) for n in names]
            lines.append(f"| {label} | " + " | ".join(f"{v:.4f}" for v in by_r) + " | " + " | ".join(f"{v:.4f}" for v in by_n) + " |")
        lines.append("")
    if "flip" in r:
        for feed in ("a", "b"):
            lines += [f"**FLIP and SSIM {titles[feed]}**, per roughness averaged over scenes", "",
                      "| method | " + " | ".join(f"FLIP r={x}" for x in r["roughness"]) + " | "
                      + " | ".join(f"SSIM r={x}" for x in r["roughness"]) + " | SSIM, mean |",
                      "|---" * (2 + 2 * len(r["roughness"])) + "|"]
            for label in r["results"][feed]:
                cells = [statistics.mean(r[key][feed][label][n][str(x)] for n in names) for key in ("flip", "ssim")
                         for x in r["roughness"]]
                cells.append(statistics.mean(cells[len(r["roughness"]):]))
                lines.append(f"| {label} | " + " | ".join(f"{v:.4f}" for v in cells) + " |")
            lines.append("")
    for feed in ("a", "b"):
        lines += [f"**Every scene and roughness, {titles[feed]}**", "",
                  "| scene | roughness | " + " | ".join(r["results"][feed]) + " |", "|---" * (2 + len(r["results"][feed])) + "|"]
        for n in names:
            for x in r["roughness"]:
                lines.append(f"| {n} | {x} | " + " | ".join(f"{per[n][str(x)]:.4f}" for per in r["results"][feed].values()) + " |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
