"""``torchocc`` command line: ``render-scenes`` and ``demo``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _scene_list(requested: list[str] | None) -> list[str]:
    from . import scenes

    available = scenes.names()
    if not requested:
        return available
    unknown = [s for s in requested if s not in available]
    if unknown:
        raise SystemExit(f"torchocc: unknown scene(s) {', '.join(unknown)}; available: {', '.join(available)}")
    return requested


def cmd_render_scenes(args: argparse.Namespace) -> int:
    from . import io, scenes

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = args.size
    for name in _scene_list(args.scenes):
        tag = name.replace(":", "_")
        for frame in range(args.frames):
            gbuffer, _ = scenes.render(name, width, height, frame=frame)
            stem = out / tag / f"frame_{frame:04d}"
            io.write_gbuffer(stem.with_suffix(".exr"), gbuffer, frame=frame)
            if frame == 0 or args.previews_all:
                io.write_previews(str(stem), gbuffer)
        print(f"{name}: {args.frames} frame(s) -> {out / tag}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Render the built-in scenes, run GTAO on them and write EXRs plus previews."""
    import torch

    from . import io, scenes
    from .gtao import GTAO

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = args.size
    module = GTAO.preset(args.preset, radius=args.radius, bent_normals=True)
    summary = {"preset": args.preset, "radius": args.radius, "size": [width, height], "scenes": {}}
    for name in _scene_list(args.scenes):
        tag = name.replace(":", "_")
        gbuffer, _ = scenes.render(name, width, height)
        start = time.perf_counter()
        with torch.no_grad():
            result = module(gbuffer.depth, gbuffer.normal, gbuffer.intrinsics)
        seconds = time.perf_counter() - start
        outputs = {"visibility": result.visibility, "bent_normal": result.bent_normal}
        io.write_gbuffer(out / f"{tag}.exr", gbuffer, outputs=outputs)
        io.write_previews(str(out / tag), gbuffer, outputs)
        mean_vis = float(result.visibility[gbuffer.depth > 0].mean())
        summary["scenes"][name] = {"seconds": round(seconds, 3), "mean_visibility": round(mean_vis, 4)}
        print(f"{name:24s} GTAO {args.preset} {seconds * 1000:8.1f} ms   mean visibility {mean_vis:.3f}")
    io.atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    print(f"outputs in {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchocc", description="Accurate indirect occlusion in PyTorch")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render-scenes", help="render the built-in scenes' G-buffers to EXR and PNG")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--size", type=_size, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    p.add_argument("--frames", type=int, default=1, help="frames of each scene's camera path (default 1)")
    p.add_argument("--scenes", nargs="*", help="scene names (default: all, see torchocc.scenes.names())")
    p.add_argument("--previews-all", action="store_true", help="PNG previews for every frame, not only the first")
    p.set_defaults(func=cmd_render_scenes)

    p = sub.add_parser("demo", help="render the built-in scenes and run GTAO on them")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--size", type=_size, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    p.add_argument("--preset", default="high", help="GTAO preset (default high)")
    p.add_argument("--radius", type=float, default=1.0, help="GTAO radius in scene units (default 1.0)")
    p.add_argument("--scenes", nargs="*", help="scene names (default: all)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
