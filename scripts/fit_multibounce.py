"""Reproduce the paper's multi-bounce fit (Jimenez et al. 2016, §5) from our own Monte Carlo.

For 7 uniform albedos 0.1..0.9 over the built-in scenes (and the test meshes of scenes.mesh_dir() when present):
single-bounce AO and multi-bounce visibility from the Embree path tracer (unbounded radius,
unbounded bounces with Russian roulette); per albedo a cubic without constant term maps the
first to the second; then a, b, c are fit linearly in albedo, as the paper did.

    python scripts/fit_multibounce.py --out docs/results           # ~5 min on 2 cores
    python scripts/fit_multibounce.py --quick --out /tmp/fit         # smoke run

Writes multibounce_fit.json, multibounce_fit.md and multibounce_fit.png.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import scenes
from torchocc.evaluation import machine, write_report
from torchocc.multibounce import PAPER_COEFFICIENTS, fit_cubic, fit_linear_in_albedo, multibounce
from torchocc.reference import raytraced_ao

ALBEDOS = tuple(round(0.1 + i * 0.8 / 6, 4) for i in range(7))  # 7 albedos, 0.1 to 0.9


def curve(coefficients, x, rho):
    (a1, a0), (b1, b0), (c1, c0) = coefficients
    a, b, c = a1 * rho + a0, b1 * rho + b0, c1 * rho + c0
    return ((a * x + b) * x + c) * x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--size", default="96x72")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--albedos", default=",".join(str(a) for a in ALBEDOS))
    parser.add_argument("--bounces", type=int, default=-1, help="path-tracing bounces (-1: unbounded)")
    parser.add_argument("--tag", default="", help="suffix of the output file names")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.size, args.spp = "32x24", 32
    width, height = (int(v) for v in args.size.split("x"))
    albedos = [float(a) for a in args.albedos.split(",")]
    names = [n for n in scenes.names() if n != "plane"]  # the open plane is all (1, 1)
    torch.set_grad_enabled(False)

    per_scene_ao = {}
    samples = {rho: ([], []) for rho in albedos}
    for name in names:
        g, geo = scenes.render(name, width, height)
        valid = (g.depth > 0)[0, 0]
        ao = raytraced_ao(geo, g, spp=args.spp, seed=11, progress=False)[0, 0]
        per_scene_ao[name] = (g, geo, valid, ao)
        for rho in albedos:
            multi = raytraced_ao(geo.with_albedo(rho), g, spp=args.spp, bounces=args.bounces, seed=13, progress=False)[0, 0]
            samples[rho][0].append(ao[valid])
            samples[rho][1].append(multi[valid])
        print(f"{name}: done", flush=True)

    table = {}
    for rho in albedos:
        x = torch.cat(samples[rho][0])
        y = torch.cat(samples[rho][1])
        table[rho] = fit_cubic(x, y)
    ours = fit_linear_in_albedo(albedos, [table[r] for r in albedos])

    grid_x = torch.linspace(0, 1, 201, dtype=torch.float64)
    grid_rho = torch.linspace(0.1, 0.9, 81, dtype=torch.float64)
    xx, rr = torch.meshgrid(grid_x, grid_rho, indexing="ij")
    max_diff = float((curve(ours, xx, rr) - curve(PAPER_COEFFICIENTS, xx, rr)).abs().max())

    # error of the fit applied to the single-bounce MC against the multi-bounce MC
    errors = {"paper": {}, "ours": {}, "none": {}}
    for rho in albedos:
        x = torch.cat(samples[rho][0]).double()
        y = torch.cat(samples[rho][1]).double()
        grey = torch.full_like(x, rho)
        for label, coeffs in (("paper", PAPER_COEFFICIENTS), ("ours", ours)):
            pred = multibounce(x.view(1, 1, 1, -1), grey.view(1, 1, 1, -1), coeffs)[0, 0, 0]
            errors[label][rho] = float((pred - y).abs().mean())
        errors["none"][rho] = float((x - y).abs().mean())

    result = {
        "command": "python scripts/fit_multibounce.py " + ("--quick " if args.quick else "")
        + (f"--bounces {args.bounces} --tag {args.tag} " if args.bounces != -1 else "") + f"--out {args.out}",
        "bounces": args.bounces,
        "machine": machine(),
        "size": [width, height], "spp": args.spp, "scenes": names, "albedos": albedos,
        "per_albedo": {str(r): dict(zip("abc", table[r])) for r in albedos},
        "linear": {"ours": ours, "paper": PAPER_COEFFICIENTS},
        "max_abs_difference_curves": max_diff,
        "mae_of_multibounce_of_mc_ao": {k: {str(r): v for r, v in d.items()} for k, d in errors.items()},
    }
    md = markdown(result)
    write_report(args.out, f"multibounce_fit{args.tag}", result, md, echo=False)
    plot(ours, table, albedos, os.path.join(args.out, f"multibounce_fit{args.tag}.png"))
    print(md)


def markdown(r: dict) -> str:
    bounces = "unbounded" if r["bounces"] == -1 else f"{r['bounces']}"
    lines = [f"Command: `{r['command']}` ({r['size'][0]}x{r['size'][1]}, {r['spp']} paths/px, {bounces} bounces, "
             f"{len(r['scenes'])} scenes: {', '.join(r['scenes'])}).", "",
             "| albedo | a | b | c | paper a | paper b | paper c | MAE paper fit | MAE our fit | MAE no fit |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    (pa1, pa0), (pb1, pb0), (pc1, pc0) = r["linear"]["paper"]
    for rho in r["albedos"]:
        c = r["per_albedo"][str(rho)]
        e = r["mae_of_multibounce_of_mc_ao"]
        lines.append(f"| {rho} | {c['a']:.4f} | {c['b']:.4f} | {c['c']:.4f} | {pa1 * rho + pa0:.4f} | {pb1 * rho + pb0:.4f} | "
                     f"{pc1 * rho + pc0:.4f} | {e['paper'][str(rho)]:.4f} | {e['ours'][str(rho)]:.4f} | {e['none'][str(rho)]:.4f} |")
    (a1, a0), (b1, b0), (c1, c0) = r["linear"]["ours"]
    lines += ["", "| coefficient | ours | paper |", "|---|---|---|",
              f"| a | {a1:.4f} ρ {a0:+.4f} | 2.0404 ρ − 0.3324 |",
              f"| b | {b1:.4f} ρ {b0:+.4f} | −4.7951 ρ + 0.6417 |",
              f"| c | {c1:.4f} ρ {c0:+.4f} | 2.7552 ρ + 0.6903 |", "",
              f"Maximum over x in [0,1], ρ in [0.1,0.9] of |ours − paper|: {r['max_abs_difference_curves']:.4f}."]
    return "\n".join(lines) + "\n"


def plot(ours, table, albedos, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = torch.linspace(0, 1, 101, dtype=torch.float64)
    fig, ax = plt.subplots(figsize=(5.5, 4.2), dpi=100)
    cmap = plt.get_cmap("viridis")
    for i, rho in enumerate(albedos):
        color = cmap(i / max(len(albedos) - 1, 1))
        ax.plot(x, torch.maximum(x, curve(ours, x, rho)), color=color, lw=2, label=f"ρ={rho}")
        ax.plot(x, torch.maximum(x, curve(PAPER_COEFFICIENTS, x, rho)), color=color, lw=1, ls="--")
    ax.plot(x, x, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("single-bounce visibility (AO)")
    ax.set_ylabel("multi-bounce visibility")
    ax.set_title("multi-bounce fit: ours (solid) vs paper (dashed)")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)


if __name__ == "__main__":
    main()
