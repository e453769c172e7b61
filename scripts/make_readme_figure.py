"""Render the README's picture: the demo config's GTAO beside the Embree ground truth and the error.

    python scripts/make_readme_figure.py --out docs/demo_sheet.png

One row per scene: the visibility that ``configs/demo.yaml`` produces (the pipeline, as
``torchocc demo`` runs it), the ground truth at the same radius and ``|GTAO - ground truth|``
with its colour bar; each GTAO panel carries its MAE and FLIP. The same drawing code as the
demo's per-scene sheets (torchocc.sheets).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import OcclusionPipeline, scenes
from torchocc.config import load_config
from torchocc.options import GTAO_OPTIONS
from torchocc.sheets import comparison_grid, palette_png

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/demo_sheet.png")
    parser.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--spp", type=int, default=256, help="ground-truth rays per pixel")
    parser.add_argument("--scenes", nargs="*", default=["spheres", "table", "mesh:stanford-bunny"])
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    names = [n for n in args.scenes if n in scenes.names()]
    config = load_config(args.config)
    cfg = config.pipeline.replace(outputs=("visibility",))
    radius = float(cfg.gtao.get("radius", 1.0))
    rows = []
    for name in names:
        g, geometry = scenes.render(name, w, h)
        with torch.no_grad():
            vis = OcclusionPipeline(cfg)(g, frame=0)["visibility"]
        rows.append((name, g, geometry, {"visibility": vis}))
    g_opts = cfg.gtao
    title = (f"{Path(args.config).name}: GTAO {g_opts.get('slices')}x{g_opts.get('steps')}, "
             f"{g_opts.get('occlusion', GTAO_OPTIONS['occlusion'].default)}, noise {g_opts.get('noise', 'none')}"
             f"{', 4x4 filter' if OcclusionPipeline(cfg).spatial else ''}; {w}x{h}, AO radius {radius:g}")
    out = comparison_grid(rows, args.out, title, w, h, radius=radius, spp=args.spp)
    palette_png(out)  # a 256-colour palette keeps the figure small
    print(f"wrote {out} ({out.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
