"""Render the thin-geometry picture of docs/results/README.md: per scene (rows), the Embree ground truth, the
horizon model, the bitmask with its default thickness and the bitmask with the second depth
layer (columns), all the "high" preset (its rotated slices and steps, the 4x4 filter) at AO radius 1.

    python scripts/make_thin_figure.py --out docs/thin.png
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

import torchocc
from torchocc import io, scenes
from torchocc.evaluation import load_frame
from torchocc.gtao import PRESETS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs/thin.png")
    parser.add_argument("--size", default="192x144")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--scenes", nargs="*", default=["pillars", "table", "slats", "mesh:spot"])
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    names = [n for n in args.scenes if n in scenes.names()]
    radius = 1.0
    rows = []
    torch.set_grad_enabled(False)
    for name in names:
        frame = load_frame(name, w, h, spp=args.spp)
        g = frame.gbuffer
        images = [frame.reference(radius)]
        for opts in (dict(occlusion="horizon"), dict(occlusion="bitmask"), dict(occlusion="bitmask", back_depth=g.back_depth)):
            images.append(torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=radius, **{**PRESETS["high"], **opts}).visibility)
        # background (no surface) shows white in every column, as the estimators return 1 there
        tiles = [io.visibility_preview(torch.where(g.depth > 0, v, torch.ones_like(v))) for v in images]
        rows.append(np.concatenate(tiles, axis=1))
        print(name, flush=True)
    sheet = np.repeat(np.concatenate(rows, axis=0)[..., None], 3, axis=2)
    io.write_png(args.out, sheet)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
