"""How much the occlusion moves when the depth buffer moves by float rounding: each model's decisions.

    python scripts/stability_report.py --out docs/results     # ~2 min on 2 cores
    python scripts/stability_report.py --quick --out /tmp/st   # smoke run

The horizon model is continuous in the depth; the visibility bitmask decides by thresholds (which
sectors a slab covers, whether two samples are one surface, whether a slab reaches the tangent
plane), so a change of the depth far below anything a renderer means can flip a decision and move
a pixel by a sector's measure. In a sequence that is flicker that no temporal filter was asked to
hide. Per built-in scene (and test mesh, when the folder is present) and model, at the "high"
preset (rotated slices + 4x4 filter, as it runs) and AO radius 1, the depth is multiplied by
``1 + eps * n`` with ``n`` standard normal per pixel (``eps`` = 1e-6 and 1e-7, four draws each), and
the script reports the share of the pixels that move by more than 0.005 and the largest move.
Writes stability.json/.md.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import machine, write_report
from torchocc.gtao import PRESETS

MODELS = {
    "horizon": dict(occlusion="horizon"),
    "bitmask (default: faces thickness without the silhouette bound)": dict(occlusion="bitmask"),
    "bitmask, extent thickness": dict(occlusion="bitmask", thickness_model="extent"),
    "bitmask, constant thickness": dict(occlusion="bitmask", thickness_model="constant"),
    "bitmask + second layer": dict(occlusion="bitmask", back=True),
}
THRESHOLD = 0.005


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="two scenes at 64x48, one draw")
    args = ap.parse_args()
    width, height = map(int, args.size.split("x"))
    names = scenes.names()
    if args.quick:
        width, height, args.draws, names = 64, 48, 1, ["box", "slats"]
    torch.set_grad_enabled(False)
    rows = {}
    for name in names:
        g, _ = scenes.render(name, width, height)
        valid = g.depth > 0
        for label, opts in MODELS.items():
            opts = dict(opts)
            back = g.back_depth if opts.pop("back", False) else None
            options = dict(PRESETS["high"], radius=1.0, **opts)
            base = torchocc.gtao(g.depth, g.normal, g.intrinsics, back_depth=back, **options).visibility
            for eps in (1e-6, 1e-7):
                shares, largest = [], 0.0
                for draw in range(args.draws):
                    gen = torch.Generator().manual_seed(1000 * draw + 7)
                    noise = torch.randn(g.depth.shape, generator=gen, dtype=torch.float64)
                    depth = (g.depth.double() * (1.0 + eps * noise)).to(g.depth.dtype)
                    layer = None if back is None else (back.double() * (1.0 + eps * noise)).to(back.dtype)
                    moved = (torchocc.gtao(depth, g.normal, g.intrinsics, back_depth=layer, **options).visibility - base).abs()
                    shares.append(float((moved > THRESHOLD)[valid].double().mean()))
                    largest = max(largest, float(moved[valid].max()))
                rows.setdefault(label, {}).setdefault(str(eps), {})[name] = {
                    "share_moved": sum(shares) / len(shares), "max_move": largest}
            print(f"{name} {label}: " + ", ".join(f"eps {e}: {rows[label][e][name]['share_moved']:.4%} "
                                                  f"(max {rows[label][e][name]['max_move']:.4f})" for e in rows[label]),
                  flush=True)
    result = {"command": "python scripts/stability_report.py " + ("--quick " if args.quick else "") + f"--out {args.out}",
              "machine": machine(), "size": [width, height], "draws": args.draws, "threshold": THRESHOLD,
              "scenes": names, "rows": rows}
    write_report(args.out, "stability", result, markdown(result))


def markdown(r: dict) -> str:
    names = r["scenes"]
    lines = [f"Command: `{r['command']}`; {r['size'][0]}x{r['size'][1]}, \"high\" preset (rotated slices + 4x4 filter), "
             f"AO radius 1, {r['draws']} draws of the depth noise per figure; machine {r['machine']['platform']}, "
             f"{r['machine']['threads']} threads.", "",
             f"Share of the pixels whose visibility moves by more than {r['threshold']} when the depth is multiplied by "
             "`1 + eps n` (n standard normal per pixel), and the largest move (mean share over the draws | max move).", ""]
    for eps in ("1e-06", "1e-07"):
        lines += [f"**eps = {eps}**", "",
                  "| model | " + " | ".join(n.replace("mesh:", "") for n in names) + " | mean share | worst share | max move |",
                  "|---|" + "---|" * (len(names) + 3)]
        for label, per_eps in r["rows"].items():
            per = per_eps[eps]
            shares = [per[n]["share_moved"] for n in names]
            lines.append(f"| {label} | " + " | ".join(f"{per[n]['share_moved']:.2%}" for n in names)
                         + f" | {sum(shares) / len(shares):.2%} | {max(shares):.2%} | {max(per[n]['max_move'] for n in names):.4f} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
