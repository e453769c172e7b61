"""Render the README's picture: normals and GTAO visibility of the built-in scenes.

    python scripts/make_readme_figure.py --out docs/scenes.png
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

from torchocc import GTAO, io, scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="docs/scenes.png")
    parser.add_argument("--size", default="192x144")
    parser.add_argument("--scenes", nargs="*", default=["corner", "spheres", "pillars", "stairs", "box", "mesh:stanford-bunny"])
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    names = [n for n in args.scenes if n in scenes.names()]
    module = GTAO.preset("ultra", radius=1.0)
    top, bottom = [], []
    for name in names:
        g, _ = scenes.render(name, w, h)
        with torch.no_grad():
            vis = module(g.depth, g.normal, g.intrinsics).visibility
        top.append(io.normal_preview(g.normal, g.depth))
        bottom.append(np.repeat(io.visibility_preview(vis)[..., None], 3, axis=2))
    sheet = np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)
    io.write_png(args.out, sheet)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
