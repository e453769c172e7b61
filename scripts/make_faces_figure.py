"""Render the picture of docs/bitmask.md, "Thickness from the faces around it": per scene (rows),
the Embree ground truth, "ultra" with the visible-extent thickness and with the faces' thickness
(no second layer), then each one's error against the truth (red: too bright, blue: too dark, full
colour at 0.2), at AO radius 1.

    python scripts/make_faces_figure.py --out docs/faces.png
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
import torch

from torchocc import GTAO, io, scenes
from torchocc.evaluation import load_frame


def signed(error: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """``(H,W,3)``: red where ``error`` > 0, blue where < 0, saturated at 0.2; black off ``mask``."""
    e = (error * mask)[0, 0].numpy() * 5.0
    return np.stack([np.clip(e, 0, 1), np.zeros_like(e), np.clip(-e, 0, 1)], axis=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/faces.png")
    parser.add_argument("--size", default="192x144")
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--scenes", nargs="*", default=["table", "slats", "shelves"])
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    radius = 1.0
    torch.set_grad_enabled(False)
    rows = []
    for name in [n for n in args.scenes if n in scenes.names()]:
        frame = load_frame(name, w, h, spp=args.spp)
        g, truth, mask = frame.gbuffer, frame.reference(radius), frame.mask.to(torch.float32)
        est = [GTAO.preset("ultra", radius=radius, thickness_model=m)(g.depth, g.normal, g.intrinsics).visibility
               for m in ("extent", "faces")]
        # background (no surface) white in every grey column, as the estimators return 1 there
        grey = [np.repeat(io.visibility_preview(torch.where(g.depth > 0, v, torch.ones_like(v)))[..., None], 3, axis=2)
                for v in [truth, *est]]
        rows.append(np.concatenate(grey + [signed(v - truth, mask) for v in est], axis=1))
        print(name, flush=True)
    sheet = np.concatenate(rows, axis=0)
    io.write_png(args.out, sheet)
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
