"""What lies beyond the image's border: the occlusion models at the "high" preset with
``off_screen="empty"`` (a sample beyond the border reads nothing), ``off_screen="extend"`` (the
default: it reads the surface at the nearest border point, continued as a plane), with the
border's texels repeated beyond it (``clamp``: clamp-to-edge addressing, what XeGTAO's depth reads
do; the frame padded by ``--guard`` pixels) and with a real
guard band (the same view rendered with ``--guard`` more pixels on every side at the same focal
length, the occlusion computed on it with ``"empty"`` and cropped back), against the ray-traced AO of the mesh on
every built-in scene (R = 1).

    python scripts/off_screen_study.py --out docs/results        # ~4 min on 2 cores
    python scripts/off_screen_study.py --quick --out /tmp/os       # smoke run

The guard band is the most a screen-space method can know of the geometry beyond the frame (a
renderer that draws it pays for the extra pixels); the gap between "empty" and the guard band is
the error the border costs, and "extend" says how much of it a plane continued from the border
recovers. The mesh ground truth, like the real camera, sees the whole scene. Each cell is the MAE
over the pixels where the G-buffer and the mesh agree, and the MAE within ``--band`` pixels of the
border. Writes off_screen_study.json and off_screen_study.md.
"""

from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

import torchocc
from torchocc import scenes
from torchocc.evaluation import load_frames, machine, write_report
from torchocc.gtao import PRESETS
from torchocc.metrics import error_metrics

RADIUS = 1.0
MODELS = (("horizon", dict(occlusion="horizon"), False), ("bitmask (the default)", {}, False),
          ("bitmask + second layer", {}, True))
VARIANTS = ("empty", "extend", "clamp", "guard band")


def _guarded(name: str, gbuffer, guard: int, frame: int):
    """The frame's view with ``guard`` more pixels on every side: the same focal length and centre."""
    k = gbuffer.intrinsics.reshape(-1, 3, 3)[0]
    fy = float(k[1, 1])
    yfov = math.degrees(2.0 * math.atan((gbuffer.height / 2 + guard) / fy))
    big, _ = scenes.render(name, gbuffer.width + 2 * guard, gbuffer.height + 2 * guard, frame=frame, yfov_deg=yfov)
    return big


def _clamped(gbuffer, guard: int):
    """The frame with ``guard`` pixels on every side repeating its border texels (clamp-to-edge
    addressing, as XeGTAO's depth reads): depth, normals, second layer and the intrinsics."""
    def pad(x):
        return None if x is None else torch.nn.functional.pad(x, (guard,) * 4, mode="replicate")

    k = gbuffer.intrinsics.reshape(-1, 3, 3).clone()
    k[:, 0, 2] += guard
    k[:, 1, 2] += guard
    return pad(gbuffer.depth), pad(gbuffer.normal), k, pad(gbuffer.back_depth)


def _border_mask(mask: torch.Tensor, band: int) -> torch.Tensor:
    near = torch.zeros_like(mask)
    near[..., :band, :] = near[..., -band:, :] = near[..., :, :band] = near[..., :, -band:] = True
    return mask & near


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--size", default="256x192")
    p.add_argument("--spp", type=int, default=1024)
    p.add_argument("--guard", type=int, default=64, help="guard band per side (pixels)")
    p.add_argument("--band", type=int, default=32, help="the border band of the second figure (pixels)")
    p.add_argument("--quick", action="store_true", help="three scenes at 64x48, 32 rays")
    a = p.parse_args()
    torch.set_grad_enabled(False)
    width, height = (int(v) for v in a.size.split("x"))
    names, spp, guard, band = scenes.names(), a.spp, a.guard, a.band
    if a.quick:
        names, (width, height), spp, guard, band = ["plane", "corner", "shelves"], (64, 48), 32, 16, 8
    frames = load_frames(names, width, height, spp=spp)
    rows = {label: {v: {} for v in VARIANTS} for label, _, _ in MODELS}
    for fr in frames:
        g, ref, mask = fr.gbuffer, fr.reference(RADIUS), fr.mask
        big = _guarded(fr.name, g, guard, fr.frame)
        border = _border_mask(mask, band)
        for label, opts, layer in MODELS:
            for variant in VARIANTS:
                # the padded frames read nothing beyond their own border
                mode = "empty" if variant in ("clamp", "guard band") else variant
                gtao = torchocc.GTAO(radius=RADIUS, off_screen=mode, **{**PRESETS["high"], **opts})
                if variant in ("clamp", "guard band"):
                    z, n, k, zb = ((big.depth, big.normal, big.intrinsics, big.back_depth) if variant == "guard band"
                                   else _clamped(g, guard))
                    v = gtao(z, n, k, back_depth=zb if layer else None).visibility[..., guard:guard + height, guard:guard + width]
                else:
                    v = gtao(g.depth, g.normal, g.intrinsics, back_depth=g.back_depth if layer else None).visibility
                whole, edge = error_metrics(v, ref, mask), error_metrics(v, ref, border)
                rows[label][variant][fr.name] = {"mae": whole["mae"], "bias": whole["bias"], "border_mae": edge["mae"]}
        print(f"{fr.name} done", flush=True)
    result = {"command": "python scripts/off_screen_study.py " + ("--quick " if a.quick else "") + f"--out {a.out}",
              "machine": machine(), "size": [width, height], "spp": spp, "guard": guard, "band": band, "radius": RADIUS,
              "scenes": names, "rows": rows}
    write_report(a.out, "off_screen_study", result, markdown(result))


def markdown(r: dict) -> str:
    names = r["scenes"]

    def mean(cells, key):
        return sum(cells[n][key] for n in names) / len(names)

    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, torch "
             f"{r['machine']['torch']}; {r['size'][0]}x{r['size'][1]}, R = {r['radius']}, the \"high\" preset, against Embree "
             f"({r['spp']} rays per pixel); guard band {r['guard']} pixels per side; border band {r['band']} pixels.", "",
             "| model | off_screen | mean MAE | mean MAE within the border band | worst scene (MAE, bias) |", "|---|---|---|---|---|"]
    for label, variants in r["rows"].items():
        for variant, cells in variants.items():
            worst = max(names, key=lambda n: cells[n]["mae"])
            lines.append(f"| {label} | {variant} | {mean(cells, 'mae'):.4f} | {mean(cells, 'border_mae'):.4f} | "
                         f"{worst} ({cells[worst]['mae']:.4f}, {cells[worst]['bias']:+.4f}) |")
    lines += ["", "MAE (bias) per scene:", "", "| model | off_screen | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    for label, variants in r["rows"].items():
        for variant, cells in variants.items():
            lines.append(f"| {label} | {variant} | " + " | ".join(f"{cells[n]['mae']:.4f} ({cells[n]['bias']:+.4f})" for n in names) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
