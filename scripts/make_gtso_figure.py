"""Render docs/gtso.png: specular occlusion end to end against the Embree ground truth.

    python scripts/make_gtso_figure.py --out docs/gtso.png        # ~2 min on 2 cores

One row per scene at one roughness: the ray-traced specular occlusion (GGX visible-normal rays,
radius 1), ``gtso(cone_lobe)`` on the paper's horizon GTAO ("high" preset), the same on the
bitmask GTAO, ``gtso(method="bitmask")`` on the bitmask GTAO's slices, and Lagarde's formula on
the bitmask AO; each estimate with its MAE over the comparison mask, and below it
``|estimate - ground truth|`` (0 to 0.5).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

import torchocc
from torchocc import scenes
from torchocc.gtao import PRESETS
from torchocc.reference import comparison_mask, raytraced_specular_occlusion
from torchocc.sheets import palette_png

ERROR_SCALE = 0.5


def columns(g, back: bool):
    """The estimates of one G-buffer: ``[(label, (1,1,H,W)), ...]``."""
    horizon = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=1.0, bent_normals=True, **PRESETS["high"])
    bitmask = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=1.0, bent_normals=True, return_slices=True,
                            back_depth=g.back_depth if back else None, **dict(PRESETS["high"], occlusion="bitmask"))
    args = (g.normal, g.roughness, g.depth, g.intrinsics)
    return [
        ("cone_lobe, horizon GTAO", torchocc.gtso(horizon.visibility, horizon.bent_normal, *args)),
        ("cone_lobe, bitmask GTAO", torchocc.gtso(bitmask.visibility, bitmask.bent_normal, *args)),
        ("bitmask method (slices)", torchocc.gtso(None, None, *args, method="bitmask", slices=bitmask.slices)),
        ("Lagarde, bitmask AO", torchocc.gtso(bitmask.visibility, bitmask.bent_normal, *args, method="lagarde")),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/gtso.png")
    parser.add_argument("--size", default="240x180")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--roughness", type=float, default=0.3)
    parser.add_argument("--scenes", nargs="*", default=["table", "slats", "spheres", "corner"])
    parser.add_argument("--back-layer", action="store_true", help="give the bitmask GTAO the second depth layer")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = (int(x) for x in args.size.split("x"))
    torch.set_grad_enabled(False)
    rows = []
    for name in args.scenes:
        g, geo = scenes.render(name, w, h)
        g = g.replace(roughness=torch.full_like(g.roughness, args.roughness))
        truth = raytraced_specular_occlusion(geo, g, spp=args.spp, radius=1.0, seed=37, roughness=args.roughness)
        mask = comparison_mask(geo, g)
        rows.append((name, truth, mask, columns(g, args.back_layer)))
        print(f"{name}: done", flush=True)
    n_cols = 1 + len(rows[0][3])
    panel = 1.9  # inches per panel's width
    fig, axes = plt.subplots(2 * len(rows), n_cols, figsize=(panel * n_cols, 2 * len(rows) * (panel * h / w + 0.32) + 0.9))
    fig.subplots_adjust(left=0.01, right=0.99, top=1 - 0.75 / fig.get_figheight(), bottom=0.7 / fig.get_figheight(),
                        wspace=0.04, hspace=0.35)
    for r, (name, truth, mask, estimates) in enumerate(rows):
        top, bottom = axes[2 * r], axes[2 * r + 1]
        top[0].imshow(truth[0, 0].numpy(), cmap="gray", vmin=0, vmax=1)
        top[0].set_title(f"{name}: Embree", fontsize=7)
        bottom[0].axis("off")
        bottom[0].text(0.5, 0.5, "error:", ha="center", va="center", fontsize=7, transform=bottom[0].transAxes)
        for c, (label, so) in enumerate(estimates, start=1):
            mae = float((so - truth)[mask].abs().mean())
            top[c].imshow(so[0, 0].numpy(), cmap="gray", vmin=0, vmax=1)
            top[c].set_title(f"{label}\nMAE {mae:.3f}", fontsize=7)
            error = np.where(mask[0, 0].numpy(), (so - truth).abs()[0, 0].numpy(), 0.0)
            image = bottom[c].imshow(error, cmap="inferno", vmin=0, vmax=ERROR_SCALE)
        for ax in (*top, *bottom[1:]):
            ax.set_xticks([])
            ax.set_yticks([])
    bar = fig.add_axes([0.3, 0.25 / fig.get_figheight(), 0.4, 0.12 / fig.get_figheight()])
    fig.colorbar(image, cax=bar, orientation="horizontal", label="|estimate - ground truth|")
    layer = ", bitmask with the back layer" if args.back_layer else ""
    fig.suptitle(f"Specular occlusion, roughness {args.roughness:g}, radius 1, {w}x{h}, GTAO \"high\"{layer}", fontsize=9)
    out = Path(args.out)
    fig.savefig(out, dpi=95)
    palette_png(out)  # a 256-colour palette keeps the figure small
    print(f"wrote {out} ({out.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
