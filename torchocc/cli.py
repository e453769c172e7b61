"""``torchocc`` command line: ``render-scenes`` and ``demo``."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .options import GTAO_OPTIONS, LAYOUTS, SCENE_FRAMES, SCENE_SIZE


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

    names = _scene_list(args.scenes)  # before anything is written
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    width, height = args.size
    for name in names:
        tag = name.replace(":", "_")
        for frame in range(args.frames):
            gbuffer, _ = scenes.render(name, width, height, frame=frame)
            stem = out / tag / f"frame_{frame:04d}"
            io.write_gbuffer(stem.with_suffix(".exr"), gbuffer, frame=frame)
            if frame == 0 or args.previews_all:
                io.write_previews(str(stem), gbuffer)
        print(f"{name}: {args.frames} frame(s) -> {out / tag}")
    return 0


# The demo config: configs/demo.yaml of a checkout is a link to this packaged file.
_DEMO_CONFIG = Path(__file__).resolve().parent / "data" / "demo.yaml"


def _distributed():
    """(rank, world_size, initialised) under torchrun; (0, 1, False) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world <= 1:
        return 0, 1, False
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if os.environ.get("TORCHOCC_DEVICE", "cpu").startswith("cuda") else "gloo"
        dist.init_process_group(backend=backend)
    return rank, world, True


def _merge(summaries: list[dict]) -> dict:
    merged = {"frames": 0, "done": 0, "skipped": 0, "failed": [], "compute_seconds": 0.0, "seconds": 0.0}
    for s in summaries:
        for k in ("frames", "done", "skipped"):
            merged[k] += s[k]
        merged["failed"].extend(s["failed"])
        merged["compute_seconds"] += s["compute_seconds"]
        merged["seconds"] = max(merged["seconds"], s["seconds"])
    merged["seconds_per_frame"] = merged["compute_seconds"] / max(merged["done"], 1)
    merged["config_hash"] = summaries[0]["config_hash"]
    merged["ranks"] = [{k: s[k] for k in ("frames", "done", "skipped", "sequences")} for s in summaries]
    return merged


def cmd_run(args: argparse.Namespace) -> int:
    from .batch import discover, run_batch, shard, write_summary
    from .config import ConfigError, load_config

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"torchocc run: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    os.environ["TORCHOCC_DEVICE"] = args.device
    rank, world, dist_on = _distributed()
    if not args.input:
        print("torchocc run: give at least one --input (a folder, a glob or scene:NAME)", file=sys.stderr)
        return 2
    try:
        sequences = discover(args.input, out, scene_frames=args.scene_frames, scene_size=args.scene_size,
                             layout=config.input)
    except ValueError as exc:
        print(f"torchocc run: {exc}", file=sys.stderr)
        return 2
    mine = shard(sequences, rank, world)
    if rank == 0:
        import yaml

        from .io import atomic_write_bytes

        atomic_write_bytes(out / "config.resolved.yaml", yaml.safe_dump(
            {"source": str(args.config), "config_hash": config.hash(), **config.resolved()}, sort_keys=False).encode())
    summary = {}
    interrupted = False
    try:
        summary = run_batch(config, mine, device=args.device, batch=args.batch, resume=args.resume,
                            progress=None if args.progress is None else args.progress)
    except KeyboardInterrupt:
        interrupted = True
        print("torchocc run: interrupted; finished frames are complete, rerun with --resume", file=sys.stderr)
    summary.setdefault("frames", sum(len(s.frames) for s in mine))
    summary["sequences"] = [s.name for s in mine]
    summary["rank"], summary["world_size"] = rank, world
    if interrupted:
        summary["interrupted"] = True
        return 130
    if dist_on:
        import torch.distributed as dist

        gathered = [None] * world
        dist.all_gather_object(gathered, summary)
        write_summary(out / f"summary.rank{rank}.json", summary)
        if rank == 0:
            merged = _merge(gathered)
            merged["world_size"] = world
            write_summary(out / "summary.json", merged)
        failed = sum(len(s["failed"]) for s in gathered)
        dist.barrier()
        dist.destroy_process_group()
    else:
        write_summary(out / "summary.json", summary)
        failed = len(summary["failed"])
    if rank == 0:
        print(f"torchocc run: {summary['done']} done, {summary['skipped']} skipped, {len(summary['failed'])} failed"
              + (f" on rank 0 of {world}" if world > 1 else "") + f"; outputs in {out}")
        for f in summary["failed"]:
            print(f"  failed: {f['source']} ({f['reason']})", file=sys.stderr)
    return 1 if failed else 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Render the built-in scenes, run configs/demo.yaml on them, write outputs and comparison sheets."""
    from .batch import FrameItem, Sequence, run_batch, write_summary
    from .config import load_config

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = load_config(_DEMO_CONFIG)
    width, height = args.size
    names = _scene_list(args.scenes)
    from . import io, scenes

    if not args.scenes and scenes.mesh_dir() is None:
        print("demo: the mesh scenes are left out: no test meshes found (set TORCHOCC_MESH_DIR to a folder of .obj "
              "files, or pass --scenes)")
    # the G-buffers first, as files: `torchocc inspect` and `torchocc run` can be tried on them
    sequences = []
    for n in names:
        tag = n.replace(":", "_")
        source = out / "gbuffers" / tag / "frame_0000.exr"
        gbuffer, _ = scenes.render(n, width, height)
        io.write_gbuffer(source, gbuffer, frame=0)
        sequences.append(Sequence(tag, [FrameItem(tag, 0, str(source), out / tag / "frame_0000.exr")]))
    summary = run_batch(config, sequences, batch=1, progress=False)
    write_summary(out / "summary.json", summary)
    from .sheets import comparison_sheet

    g_opts = config.pipeline.gtao
    label = (f"{Path(config.source).name}: GTAO {g_opts.get('slices')}x{g_opts.get('steps')}, "
             f"{g_opts.get('occlusion', GTAO_OPTIONS['occlusion'].default)}, "
             f"noise {g_opts.get('noise', GTAO_OPTIONS['noise'].default)}"
             f"{', 4x4 filter' if config.pipeline.spatial or g_opts.get('spatial_filter') else ''}")

    for name in names:
        tag = name.replace(":", "_")
        sheet = comparison_sheet(name, out / tag / "frame_0000.exr", width, height, ground_truth=not args.no_ground_truth,
                                 radius=float(config.pipeline.gtao.get("radius", GTAO_OPTIONS["radius"].default)),
                                 config=label)
        print(f"{name:24s} {sheet}")
    print(f"demo: {summary['done']} frames, {summary['seconds_per_frame'] * 1000:.0f} ms per frame; outputs in {out}")
    print(f"demo: the G-buffers are in {out / 'gbuffers'}: try `torchocc inspect {out / 'gbuffers' / names[0].replace(':', '_')}"
          f"/frame_0000.exr` or `torchocc run configs/demo.yaml --input {out / 'gbuffers'} --out out/run`")
    return 1 if summary["failed"] else 0


def cmd_inspect(args: argparse.Namespace) -> int:
    """Channels, header, the guessed layout and the consistency checks of G-buffer files."""
    from .layouts import Layout, describe, guess_layout

    options = {"layout": args.layout} if args.layout else {}
    for item in args.option:
        key, _, value = item.partition("=")
        try:
            import yaml

            options[key.strip()] = yaml.safe_load(value)
        except Exception:  # noqa: BLE001  (a plain string)
            options[key.strip()] = value
    try:  # a bad option is the command's error, before any file
        Layout.of({"layout": "torchocc", **options})
    except ValueError as exc:
        print(f"torchocc inspect: {exc}", file=sys.stderr)
        return 2
    status = 0
    for path in args.files:
        try:
            # the options apply to the given layout, else to the one the file looks like
            layout = Layout.of({"layout": guess_layout(path), **options}) if options else None
            text = describe(path, layout, checks=not args.no_checks)
        except (OSError, ValueError) as exc:
            text, status = f"{path}\n  unreadable: {exc}", 1
        if "\n  refused:" in text:
            status = 1
        print(text)
    return status


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchocc", description="Accurate indirect occlusion in PyTorch")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render-scenes", help="render the built-in scenes' G-buffers to EXR and PNG")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--size", type=_size, default=SCENE_SIZE, help=f"WIDTHxHEIGHT (default {SCENE_SIZE[0]}x{SCENE_SIZE[1]})")
    p.add_argument("--frames", type=int, default=1, help="frames of each scene's camera path (default 1)")
    p.add_argument("--scenes", nargs="*", help="scene names (default: all, see torchocc.scenes.names())")
    p.add_argument("--previews-all", action="store_true", help="PNG previews for every frame, not only the first")
    p.set_defaults(func=cmd_render_scenes)

    p = sub.add_parser("run", help="run a YAML config over G-buffer EXR sequences or built-in scenes")
    p.add_argument("config", help="YAML configuration (see configs/)")
    p.add_argument("--input", action="append", default=[], help="folder, glob or scene:NAME (repeatable)")
    p.add_argument("--out", default="out/run", help="output folder (default out/run)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    p.add_argument("--batch", type=int, default=1, help="sequences processed together on the device (default 1)")
    p.add_argument("--resume", action="store_true", help="skip frames whose outputs exist and are complete")
    p.add_argument("--scene-frames", type=int, default=SCENE_FRAMES,
                   help=f"frames rendered for each scene:NAME input (default {SCENE_FRAMES})")
    p.add_argument("--scene-size", type=_size, default=SCENE_SIZE,
                   help=f"size of scene:NAME renders (default {SCENE_SIZE[0]}x{SCENE_SIZE[1]})")
    p.add_argument("--progress", dest="progress", action="store_true", default=None, help="force the progress bar")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("inspect", help="channels, header, guessed layout and consistency checks of G-buffer files")
    p.add_argument("files", nargs="+", help="EXR files (any pass file of a frame) or a transforms.json")
    p.add_argument("--layout", choices=LAYOUTS, help="read as this layout (default: the guessed one)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="an input option (docs/options.md), e.g. normal_frame=view_opengl (repeatable)")
    p.add_argument("--no-checks", action="store_true", help="show the figures' inputs without refusing the file")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("demo", help="render the built-in scenes, run configs/demo.yaml, write comparison sheets")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--size", type=_size, default=SCENE_SIZE, help=f"WIDTHxHEIGHT (default {SCENE_SIZE[0]}x{SCENE_SIZE[1]})")
    p.add_argument("--scenes", nargs="*", help="scene names (default: all)")
    p.add_argument("--no-ground-truth", action="store_true", help="skip the Embree ground truth in the sheets")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    args = build_parser().parse_args(argv)
    from ._checks import set_audience

    # the errors say how to turn a check off in the reader's terms (a config key, a flag)
    set_audience({"inspect": "inspect", "run": "run"}.get(args.command, "python"))
    try:
        return int(args.func(args) or 0)
    finally:
        set_audience("python")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
