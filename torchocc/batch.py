"""Batch processing of G-buffer sequences: ``torchocc run``.

Inputs are folders or globs of G-buffer EXRs (the :mod:`torchocc.io` layout), grouped into
sequences by folder and ordered by the frame number in their names, or built-in scenes
(``scene:NAME``, rendered on demand). Each sequence runs through one lane of a batched
:class:`~torchocc.OcclusionPipeline`: a sequence with poses gets temporal filtering, one without
runs per frame.

Robustness: every write is atomic; a frame that cannot be read or fails validation is recorded
in the summary with its reason and skipped (its lane's temporal history restarts after it);
``resume`` skips frames whose outputs exist and are complete; Ctrl-C leaves no partial file.
Under ``torchrun`` (``RANK`` / ``WORLD_SIZE``) sequences are sharded deterministically across
ranks and the summaries are merged by rank 0.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from glob import glob
from pathlib import Path
from typing import Optional

import torch

from .config import RunConfig
from .gbuffer import GBuffer
from .io import (
    LAYER_CHANNELS,
    EXRError,
    atomic_write_bytes,
    read_exr,
    read_gbuffer,
    write_exr,
    write_previews,
)
from .pipeline import OcclusionPipeline

__all__ = ["FrameItem", "Sequence", "discover", "shard", "run_batch", "output_complete"]

_NUMBER = re.compile(r"(\d+)")


@dataclass
class FrameItem:
    """One input frame: an EXR path, or a built-in scene frame rendered on demand."""

    sequence: str
    frame: int
    source: str  # file path, or "scene:NAME"
    output: Path
    size: Optional[tuple] = None  # (width, height) for scene frames
    layout: Optional[object] = None  # torchocc.layouts.Layout of the files; None: torchocc EXRs as they are

    def load(self) -> GBuffer:
        if self.source.startswith("scene:"):
            from . import scenes

            gbuffer, _ = scenes.render(self.source[len("scene:"):], self.size[0], self.size[1], frame=self.frame)
            return gbuffer
        if self.layout is not None:
            from .layouts import read_source

            return read_source(self.source, self.layout)
        return read_gbuffer(self.source)


@dataclass
class Sequence:
    name: str
    frames: list = field(default_factory=list)


def _frame_number(stem: str, fallback: int) -> int:
    """The last number in a file stem (the frame), else ``fallback``."""
    numbers = _NUMBER.findall(stem)
    return int(numbers[-1]) if numbers else fallback


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "sequence"


def _output_stem(source: str, layout) -> str:
    """The output file name of a frame: a V-Ray frame's base name, a nerf frame's index."""
    if "#" in source and source.rsplit("#", 1)[0].lower().endswith(".json"):
        return f"frame_{int(source.rsplit('#', 1)[1]):04d}"
    stem = Path(source).stem
    if layout is not None and layout.layout == "vray":
        from .layouts import _vray_base

        return _vray_base(stem)
    return stem


def discover(inputs: list, out_dir: str | os.PathLike, *, scene_frames: int = 8, scene_size=(320, 240),
             layout=None) -> list:
    """Turn inputs (folders, globs, ``scene:NAME``) into sequences ordered by name and frame.

    ``layout`` (a :class:`torchocc.layouts.Layout`, from a config's ``input:`` block) says how the
    files are read and grouped into frames: a V-Ray frame is one source (its position pass), a
    nerf input is a folder holding ``transforms.json`` (or the file itself), one frame per entry."""
    out_dir = Path(out_dir)
    by_folder: dict[Path, list[Path]] = {}
    sequences: list[Sequence] = []
    for item in inputs:
        if item.startswith("scene:"):
            name = item[len("scene:"):]
            from . import scenes

            if name not in scenes.names():
                raise ValueError(f"--input {item}: unknown scene; available: {', '.join(scenes.names())}")
            seq_name = _safe_name("scene_" + name)
            seq = Sequence(seq_name, [FrameItem(seq_name, f, item, out_dir / seq_name / f"frame_{f:04d}.exr", tuple(scene_size))
                                      for f in range(scene_frames)])
            sequences.append(seq)
            continue
        path = Path(item)
        if layout is not None and layout.layout == "nerf":
            if not (path.is_dir() or path.suffix.lower() == ".json"):
                raise ValueError(f"--input {item}: the nerf layout reads a folder holding transforms.json, or the file")
            from .layouts import frame_files

            try:
                sources = frame_files(path, layout)
            except ValueError as exc:
                raise ValueError(f"--input {item}: {exc}") from exc
            if not sources:
                raise ValueError(f"--input {item}: transforms.json lists no frames")
            folder = (path if path.is_dir() else path.parent).resolve()
            by_folder.setdefault(folder, []).extend(sources)
            continue
        if path.is_dir():
            files = sorted(p for p in path.rglob("*.exr") if not p.name.startswith("."))
            if not files:
                raise ValueError(f"--input {item}: the folder holds no G-buffer frames (looked for *.exr in it and "
                                 "its subfolders)")
        else:
            files = sorted(Path(p) for p in glob(item, recursive=True) if p.endswith(".exr"))
            if not files and not any(ch in item for ch in "*?["):
                raise ValueError(f"--input {item}: no such file or folder")
            if not files:
                raise ValueError(f"--input {item}: the pattern matches no .exr file")
        if layout is not None:  # one source per frame (a V-Ray frame by its position pass)
            from .layouts import frame_sources

            files = [Path(f) for f in frame_sources(files, layout)]
            if not files:
                raise ValueError(f"--input {item}: no {layout.layout} frames there (looked for *_Position.exr / "
                                 "*_VRaySamplerInfo.exr)")
        for f in files:
            by_folder.setdefault(f.parent.resolve(), []).append(f)
    common = os.path.commonpath([str(p) for p in by_folder]) if by_folder else ""
    for folder, files in sorted(by_folder.items()):
        rel = os.path.relpath(folder, common) if common else folder.name
        seq_name = _safe_name(folder.name if rel == "." else rel)
        # each source with its output stem (a V-Ray frame's base name, a nerf frame's index)
        named = sorted(((str(f), _output_stem(str(f), layout)) for f in files),
                       key=lambda sn: (_frame_number(sn[1], 0), sn[1], sn[0]))
        seq = Sequence(seq_name, [FrameItem(seq_name, _frame_number(stem, i), source, out_dir / seq_name / (stem + ".exr"),
                                            layout=layout) for i, (source, stem) in enumerate(named)])
        sequences.append(seq)
    names = [s.name for s in sequences]
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise ValueError(f"two input sequences map to the same output folder name(s): {sorted(dupes)}")
    return sorted(sequences, key=lambda s: s.name)


def shard(sequences: list, rank: int, world_size: int) -> list:
    """Deterministic round-robin of sequences (sorted by name) over ranks."""
    return [s for i, s in enumerate(sorted(sequences, key=lambda s: s.name)) if i % world_size == rank]


def _layer_names(outputs) -> list:
    names = []
    for layer in outputs:
        names.extend(LAYER_CHANNELS[layer])
    return names


def output_complete(path: Path, outputs) -> bool:
    """True when ``path`` is a readable EXR holding every channel of the layers it was written
    with (its ``torchocc.layers`` header: the requested layers the frame supports)."""
    if not path.is_file():
        return False
    try:
        channels, header = read_exr(path)
    except EXRError:
        return False
    written = str(header.get("torchocc.layers", "")).split(",")
    layers = [w for w in written if w in LAYER_CHANNELS] or list(outputs)
    return all(name in channels for name in _layer_names(layers))


def _write_outputs(item: FrameItem, gbuffer: GBuffer, outputs: dict, config: RunConfig) -> None:
    layers = {}
    for name in config.outputs:
        if name in outputs:
            value = outputs[name][0].detach().float().cpu()
            layers[name] = value.half() if config.half_outputs else value
    header = {"torchocc.layout": 1, "torchocc.frame": int(item.frame), "torchocc.layers": ",".join(layers),
              "torchocc.intrinsics": gbuffer.intrinsics[0].detach().cpu().double().numpy().copy()}
    write_exr(item.output, layers, header)
    if config.previews:
        write_previews(str(item.output.with_suffix("")), gbuffer, {k: outputs[k][:1].float().cpu() for k in layers})
    if config.sheets:
        from .sheets import output_sheet

        g = gbuffer[:1].to("cpu")
        output_sheet(g, {k: outputs[k][:1].float().cpu() for k in layers},
                     item.output.with_name(item.output.stem + "_sheet.png"),
                     f"{item.sequence} frame {item.frame}, {g.width}x{g.height}  |  {Path(config.source).name}")


def _signature(g: GBuffer) -> tuple:
    return (g.height, g.width, g.has_albedo, g.has_roughness, g.has_pose)


class _Lane:
    def __init__(self):
        self.sequence: Optional[Sequence] = None
        self.position = 0
        self.reset = True

    def next_item(self) -> Optional[FrameItem]:
        if self.sequence is None or self.position >= len(self.sequence.frames):
            return None
        item = self.sequence.frames[self.position]
        self.position += 1
        return item


def run_batch(
    config: RunConfig,
    sequences: list,
    *,
    device: str = "cpu",
    batch: int = 1,
    resume: bool = False,
    progress: Optional[bool] = None,
) -> dict:
    """Process sequences; return the summary dict (also the caller's to write)."""
    total = sum(len(s.frames) for s in sequences)
    summary = {"frames": total, "done": 0, "skipped": 0, "failed": [], "seconds": 0.0, "compute_seconds": 0.0,
               "config_hash": config.hash(), "device": device, "batch": batch}
    bar = None
    if progress or (progress is None and sys.stderr.isatty()):
        try:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, unit="frame", desc="torchocc run")
        except ImportError:
            bar = None
    start = time.perf_counter()
    queue = list(sequences)
    lanes = [_Lane() for _ in range(max(1, batch))]
    pipes: dict = {}
    loader = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="torchocc-read")
    writer = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="torchocc-write")
    pending_writes: list = []

    def tick(n=1):
        if bar is not None:
            bar.update(n)

    def fail(item: FrameItem, reason: str):
        summary["failed"].append({"sequence": item.sequence, "frame": item.frame, "source": item.source, "reason": reason})
        tick()

    def finish(item: FrameItem, fut) -> None:
        exc = fut.exception()  # waits for the write
        if exc is not None:
            fail(item, f"write failed: {type(exc).__name__}: {exc}")
        else:
            summary["done"] += 1
            tick()

    def load(item: FrameItem):
        try:
            return item.load(), None
        except (EXRError, ValueError, OSError) as exc:
            return None, f"{type(exc).__name__}: {exc}"

    def plan_step():
        """Advance each lane; return [(lane_index, item)] to compute this step."""
        work = []
        for i, lane in enumerate(lanes):
            while True:
                item = lane.next_item()
                if item is None:
                    if not queue:
                        lane.sequence = None
                        break
                    lane.sequence, lane.position, lane.reset = queue.pop(0), 0, True
                    continue
                if resume and output_complete(item.output, config.outputs):
                    summary["skipped"] += 1
                    lane.reset = True  # the next computed frame of this lane has no history
                    tick()
                    continue
                work.append((i, item))
                break
        return work

    try:
        work = plan_step()
        future = {idx: loader.submit(load, item) for idx, item in work}
        while work:
            loaded = [(idx, item, *future[idx].result()) for idx, item in work]
            next_work = plan_step()  # prefetch the next step while this one computes
            next_future = {idx: loader.submit(load, item) for idx, item in next_work}
            good = []
            for idx, item, gbuffer, error in loaded:
                if error is not None:
                    fail(item, error)
                    lanes[idx].reset = True
                else:
                    good.append((idx, item, gbuffer))
            # lanes of one batch must agree in size and fields; others run on their own
            groups: dict = {}
            for idx, item, gbuffer in good:
                groups.setdefault(_signature(gbuffer), []).append((idx, item, gbuffer))
            for sig, members in groups.items():
                # One pipeline per signature holds one history slot per lane; lanes without a
                # frame of this signature this step get a placeholder (reset, output dropped).
                pipe = pipes.get(sig)
                if pipe is None:
                    pipe = pipes[sig] = OcclusionPipeline(config.pipeline).to(device)
                by_lane = {idx: (item, g) for idx, item, g in members}
                filler = members[0][2]
                batch_g = [by_lane[i][1] if i in by_lane else filler for i in range(len(lanes))]
                reset = torch.tensor([lanes[i].reset if i in by_lane else True for i in range(len(lanes))], device=device)
                frames = torch.tensor([by_lane[i][0].frame if i in by_lane else 0 for i in range(len(lanes))], device=device)
                stacked = GBuffer.stack(batch_g).to(device)
                t0 = time.perf_counter()
                with torch.no_grad():
                    outputs = pipe(stacked, frame=frames, reset=reset)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                summary["compute_seconds"] += time.perf_counter() - t0
                for idx, (item, gbuffer) in by_lane.items():
                    lanes[idx].reset = False
                    per = {k: v[idx : idx + 1] for k, v in outputs.items()}
                    pending_writes.append((item, writer.submit(_write_outputs, item, gbuffer, per, config)))
            # collect finished writes
            finished = [w[1].done() for w in pending_writes]  # one snapshot: a write may end meanwhile
            for (item, fut), ended in zip(pending_writes, finished):
                if ended:
                    finish(item, fut)
            pending_writes = [w for w, ended in zip(pending_writes, finished) if not ended]
            work, future = next_work, next_future
        for item, fut in pending_writes:
            finish(item, fut)
        pending_writes = []
    except KeyboardInterrupt:
        summary["interrupted"] = True
        for _, fut in pending_writes:
            fut.cancel()
        raise
    finally:
        loader.shutdown(wait=True, cancel_futures=True)
        writer.shutdown(wait=True)
        if bar is not None:
            bar.close()
        summary["seconds"] = time.perf_counter() - start
        summary["seconds_per_frame"] = summary["compute_seconds"] / max(summary["done"], 1)
    return summary


def write_summary(path: Path, summary: dict) -> None:
    atomic_write_bytes(path, json.dumps(summary, indent=2, default=str).encode())
