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

from ._checks import frame_problems, validation
from .config import RunConfig
from .gbuffer import GBuffer
from .io import (
    LAYER_CHANNELS,
    EXRError,
    atomic_write_bytes,
    read_exr,
    tonemap,
    write_outputs,
    write_png,
    write_previews,
    written_layers,
)
from .options import SCENE_FRAMES, SCENE_SIZE
from .pipeline import OcclusionPipeline, min_frame_size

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
        from .layouts import Layout, read_source

        # torchocc's own EXRs through the same reader and checks as `torchocc inspect`
        return read_source(self.source, self.layout if self.layout is not None else Layout())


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


def discover(inputs: list, out_dir: str | os.PathLike, *, scene_frames: int = SCENE_FRAMES, scene_size=SCENE_SIZE,
             layout=None) -> list:
    """Turn inputs (folders, globs, ``scene:NAME``) into sequences ordered by name and frame.

    ``layout`` (a :class:`torchocc.layouts.Layout`, from a config's ``input:`` block) says how the
    files are read and grouped into frames: a V-Ray frame is one source (its position pass), a
    nerf input is a folder holding ``transforms.json`` (or the file itself), one frame per entry."""
    from .layouts import frame_stem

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
        named = sorted(((str(f), frame_stem(str(f), layout)) for f in files),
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
    layers = written_layers(header) or list(outputs)
    return all(name in channels for name in _layer_names(layers))


def _write_outputs(item: FrameItem, gbuffer: GBuffer, outputs: dict, config: RunConfig) -> None:
    layers = {}
    for name in config.outputs:
        if name in outputs:
            value = outputs[name][0].detach().float().cpu()
            # (the transfer of bands 0..3 is the layer of sixteen channels)
            layer = "transfer_sh3" if name == "transfer" and value.shape[0] == 16 else name
            layers[layer] = value.half() if config.half_outputs else value
    write_outputs(item.output, layers, gbuffer.intrinsics[0], frame=item.frame)
    shade = config.pipeline.shading
    lit_png = "radiance" in layers and shade is not None and shade["png"]
    if lit_png:
        write_png(item.output.with_name(item.output.stem + "_lit.png"), tonemap(outputs["radiance"][0], shade["exposure"]))
    if config.previews:  # the lit frame's picture is the _lit.png where that is written
        write_previews(str(item.output.with_suffix("")), gbuffer,
                       {k: outputs[k][:1].float().cpu() for k in layers if not (lit_png and k == "radiance")})
    if config.sheets:
        from .sheets import output_sheet

        g = gbuffer[:1].to("cpu")
        output_sheet(g, {k: outputs[k][:1].float().cpu() for k in layers},
                     item.output.with_name(item.output.stem + "_sheet.png"),
                     f"{item.sequence} frame {item.frame}, {g.width}x{g.height}  |  {Path(config.source).name}")


def _write_frame(item: FrameItem, gbuffer: GBuffer, outputs: dict, config: RunConfig, state: Optional[dict],
                 stale: Optional[Path]) -> None:
    """With temporal filtering its lane's checkpoint first, then a frame's outputs: an output on disk
    implies its checkpoint, so a run killed between the two writes (or with another frame's write in
    flight on the second writer thread) resumes after the last complete output instead of further back."""
    if state is not None:
        _write_state(item, state, stale)
    _write_outputs(item, gbuffer, outputs, config)


def _signature(g: GBuffer) -> tuple:
    return (g.height, g.width, g.has_albedo, g.has_roughness, g.has_pose)


class _Lane:
    def __init__(self):
        self.sequence: Optional[Sequence] = None
        self.position = 0
        self.reset = True
        self.restore: Optional[dict] = None  # a checkpointed temporal state to load before the next frame

    def next_item(self) -> Optional[FrameItem]:
        if self.sequence is None or self.position >= len(self.sequence.frames):
            return None
        item = self.sequence.frames[self.position]
        self.position += 1
        return item


# ------------------------------------------------------------------ checkpoints (resume)
# With temporal accumulation a frame's output depends on every earlier frame of its sequence, so
# each output is preceded by a checkpoint of its lane's accumulator (history, depth, pose,
# intrinsics, sample count), written atomically beside the outputs; ``--resume`` loads the
# checkpoint of the frame before the first missing output and goes on from there, which gives
# what the uninterrupted run gives. A frame without temporal filtering (no poses) checkpoints
# ``stateless``. Of a sequence's checkpoints the last two and every KEEP_EVERY-th are kept (a
# 960x540 history is ~12 MB): a resume after outputs were lost further back replays from the
# newest kept checkpoint before them.
KEEP_EVERY = 16
STATE_DIR = ".torchocc-state"


def state_path(item: FrameItem) -> Path:
    return item.output.parent / STATE_DIR / (item.output.stem + ".pt")


def _write_state(item: FrameItem, state: dict, stale: Optional[Path]) -> None:
    import io as _io

    buffer = _io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(state_path(item), buffer.getvalue())
    if stale is not None:
        stale.unlink(missing_ok=True)


def _read_state(item: FrameItem, config_hash: str) -> Optional[dict]:
    path = state_path(item)
    if not path.is_file():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001  (a damaged checkpoint is no checkpoint)
        return None
    if not isinstance(state, dict) or state.get("config_hash") != config_hash or state.get("frame") != item.frame:
        return None
    return state


def _resume_point(seq: Sequence, config: RunConfig, config_hash: str) -> tuple[int, Optional[dict]]:
    """Where a resumed sequence restarts: ``(position, state to restore or None)``. Frames before
    ``position`` are complete and skipped; without temporal filtering that is the first missing
    output; with it, the frame after the newest checkpoint that precedes the first missing output."""
    first_missing = next((i for i, item in enumerate(seq.frames) if not output_complete(item.output, config.outputs)),
                         len(seq.frames))
    if not config.pipeline.temporal or first_missing == 0:
        return first_missing, None
    for position in range(first_missing - 1, -1, -1):
        state = _read_state(seq.frames[position], config_hash)
        if state is not None:
            return position + 1, state
    return 0, None  # no checkpoint: replay the sequence from its start


def _remove_stale_temporaries(seq: Sequence) -> None:
    """The temporary files a killed run left (an atomic write that never reached its rename; SIGKILL
    runs no cleanup): in the sequence's output folders and their checkpoint folders."""
    folders = {item.output.parent for item in seq.frames}
    for folder in folders | {f / STATE_DIR for f in folders}:
        if folder.is_dir():
            for stale in folder.glob(".*.tmp*"):
                stale.unlink(missing_ok=True)


def _restore(pipe: OcclusionPipeline, lane: int, lanes: int, state: dict, device) -> bool:
    """Load a lane's checkpointed accumulator into ``pipe``; False when the checkpoint is stateless."""
    if state.get("stateless") or pipe.temporal is None:
        return False
    pipe.temporal.load_lane_state(lane, lanes, {k: v.to(device) for k, v in state.items() if k in pipe.temporal.STATE})
    return True


def _lane_state(pipe: OcclusionPipeline, lane: int, item: FrameItem, config_hash: str) -> dict:
    """The checkpoint of a lane after ``item``: its accumulator's state, or ``stateless``."""
    acc = pipe.temporal
    kept = acc.lane_state(lane) if acc is not None and "temporal" in pipe.stages else {}
    return {"config_hash": config_hash, "frame": item.frame, **(kept or {"stateless": True})}


def _bad_outputs(outputs: dict, idx: int) -> Optional[str]:
    """Why a lane's outputs are not a result (NaN or inf), or None."""
    for name, value in outputs.items():
        bad = int((~torch.isfinite(value[idx: idx + 1])).sum())
        if bad:
            return f"output {name!r} has {bad} non-finite value(s) of {value[idx: idx + 1].numel()}"
    return None


class _Scheduler:
    """One run: lanes that each play a sequence, a reader pool that loads and checks the next
    step's frames while this one computes, one pipeline per frame signature, a writer pool, and
    the summary. :func:`run_batch` drives it step by step."""

    def __init__(self, config: RunConfig, sequences: list, device: str, batch: int, resume: bool, bar) -> None:
        self.config, self.device, self.resume, self.bar = config, device, resume, bar
        self.config_hash = config.hash()
        self.summary = {"frames": sum(len(s.frames) for s in sequences), "done": 0, "skipped": 0, "failed": [],
                        "seconds": 0.0, "compute_seconds": 0.0, "config_hash": self.config_hash, "device": device,
                        "batch": batch}
        self.queue = list(sequences)
        self.lanes = [_Lane() for _ in range(max(1, batch))]
        self.pipes: dict = {}
        self.pending: list = []  # (item, future of its write)
        self.checkpoints: dict = {}  # sequence -> [(position, checkpoint)] of its newest checkpoints
        self.position_of = {id(item): i for seq in sequences for i, item in enumerate(seq.frames)}
        self.min_size, self.size_reason = min_frame_size(config.pipeline)
        self.loader = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="torchocc-read")
        self.writer = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="torchocc-write")

    # -------------------------------------------------------------------- bookkeeping
    def tick(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def fail(self, item: FrameItem, reason: str) -> None:
        self.summary["failed"].append({"sequence": item.sequence, "frame": item.frame, "source": item.source,
                                       "reason": reason})
        self.tick()

    def finish(self, item: FrameItem, fut) -> None:
        exc = fut.exception()  # waits for the write
        if exc is not None:
            self.fail(item, f"write failed: {type(exc).__name__}: {exc}")
        else:
            self.summary["done"] += 1
            self.tick()

    # -------------------------------------------------------------------- reading
    def load(self, item: FrameItem):
        """The frame and None, or None and why it cannot be computed (any error: a bad frame never stops a run)."""
        try:
            g = item.load()  # the layout's reader runs the frame checks unless `input: {checks: false}`
            if min(g.height, g.width) < self.min_size:  # the size, always
                problem = frame_problems(g.depth, None, g.intrinsics, min_size=self.min_size,
                                         min_size_reason=self.size_reason)
                return None, f"InputError: {item.source}: " + "; ".join(problem)
            return g, None
        except Exception as exc:  # noqa: BLE001
            return None, f"{type(exc).__name__}: {exc}"

    def plan(self) -> list:
        """Advance each lane to its next frame (a lane that ends its sequence takes the next one from
        the queue, resumed where its outputs stop); return ``[(lane, item, future of its load)]``."""
        work = []
        for i, lane in enumerate(self.lanes):
            while True:
                item = lane.next_item()
                if item is not None:
                    work.append((i, item, self.loader.submit(self.load, item)))
                    break
                if not self.queue:
                    lane.sequence = None
                    break
                lane.sequence, lane.position, lane.reset, lane.restore = self.queue.pop(0), 0, True, None
                if self.resume:
                    _remove_stale_temporaries(lane.sequence)
                    start_at, lane.restore = _resume_point(lane.sequence, self.config, self.config_hash)
                    lane.position = start_at
                    self.summary["skipped"] += start_at
                    self.tick(start_at)
        return work

    # -------------------------------------------------------------------- computing
    def compute(self, members: list) -> None:
        """Run the frames of one signature as one batch: one pipeline per signature holds one history
        slot per lane; lanes without such a frame this step get a placeholder (reset, output dropped)."""
        sig = _signature(members[0][2])
        pipe = self.pipes.get(sig)
        if pipe is None:
            pipe = self.pipes[sig] = OcclusionPipeline(self.config.pipeline).to(self.device)
        lanes, device = self.lanes, self.device
        by_lane = {idx: (item, g) for idx, item, g in members}
        frames = [by_lane[i][1] if i in by_lane else members[0][2] for i in range(len(lanes))]
        reset = torch.tensor([lanes[i].reset if i in by_lane else True for i in range(len(lanes))], device=device)
        numbers = torch.tensor([by_lane[i][0].frame if i in by_lane else 0 for i in range(len(lanes))], device=device)
        t0 = time.perf_counter()
        try:
            stacked = GBuffer.stack(frames).to(device)
            for i in by_lane:
                if lanes[i].restore is not None:
                    if _restore(pipe, i, len(lanes), lanes[i].restore, device):
                        reset[i] = False
                    lanes[i].restore = None
            # the reader threads checked every frame (or `checks: false` said not to)
            with torch.no_grad(), validation(False):
                outputs = pipe(stacked, frame=numbers, reset=reset)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
        except Exception as exc:  # noqa: BLE001  (the frames fail, the run goes on)
            for i, (item, _) in by_lane.items():
                self.fail(item, f"compute failed: {type(exc).__name__}: {exc}")
                lanes[i].reset = True
            return
        finally:
            self.summary["compute_seconds"] += time.perf_counter() - t0
        for idx, (item, gbuffer) in by_lane.items():
            self.emit(pipe, idx, item, gbuffer, outputs)

    def emit(self, pipe: OcclusionPipeline, idx: int, item: FrameItem, gbuffer: GBuffer, outputs: dict) -> None:
        """Queue a lane's outputs (and its checkpoint) for writing, or fail it for a non-finite output."""
        bad = _bad_outputs(outputs, idx)
        if bad is not None:
            self.fail(item, f"{item.source}: {bad}")
            self.lanes[idx].reset = True
            return
        self.lanes[idx].reset = False
        per = {k: v[idx: idx + 1] for k, v in outputs.items()}
        state = stale = None
        if self.config.pipeline.temporal:
            state = _lane_state(pipe, idx, item, self.config_hash)
            written = self.checkpoints.setdefault(item.sequence, [])
            written.append((self.position_of[id(item)], state_path(item)))
            if len(written) > 2:  # keep the last two, and every KEEP_EVERY-th for a resume further back
                old_position, old_path = written.pop(0)
                stale = None if old_position % KEEP_EVERY == 0 else old_path
        self.pending.append((item, self.writer.submit(_write_frame, item, gbuffer, per, self.config, state, stale)))

    def step(self, work: list) -> list:
        """Compute one step's frames (prefetching the next step's); return the next step's work."""
        loaded = [(idx, item, *fut.result()) for idx, item, fut in work]
        upcoming = self.plan()
        groups: dict = {}  # lanes of one batch must agree in size and fields; others run on their own
        for idx, item, gbuffer, error in loaded:
            if error is not None:
                self.fail(item, error)
                self.lanes[idx].reset = True
            else:
                groups.setdefault(_signature(gbuffer), []).append((idx, item, gbuffer))
        for members in groups.values():
            self.compute(members)
        self.collect(wait=False)
        return upcoming

    def collect(self, wait: bool) -> None:
        """Record the writes that ended (all of them, waiting, with ``wait``)."""
        finished = [wait or fut.done() for _, fut in self.pending]  # one snapshot: a write may end meanwhile
        for (item, fut), ended in zip(self.pending, finished):
            if ended:
                self.finish(item, fut)
        self.pending = [w for w, ended in zip(self.pending, finished) if not ended]

    def close(self) -> None:
        self.loader.shutdown(wait=True, cancel_futures=True)
        self.writer.shutdown(wait=True)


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
    bar = None
    if progress or (progress is None and sys.stderr.isatty()):
        try:
            from tqdm.auto import tqdm

            bar = tqdm(total=sum(len(s.frames) for s in sequences), unit="frame", desc="torchocc run")
        except ImportError:
            bar = None
    start = time.perf_counter()
    run = _Scheduler(config, sequences, device, batch, resume, bar)
    try:
        work = run.plan()
        while work:
            work = run.step(work)
        run.collect(wait=True)
    except KeyboardInterrupt:
        run.summary["interrupted"] = True
        for _, fut in run.pending:
            fut.cancel()
        raise
    finally:
        run.close()
        if bar is not None:
            bar.close()
        run.summary["seconds"] = time.perf_counter() - start
        run.summary["seconds_per_frame"] = run.summary["compute_seconds"] / max(run.summary["done"], 1)
    return run.summary


def write_summary(path: Path, summary: dict) -> None:
    atomic_write_bytes(path, json.dumps(summary, indent=2, default=str).encode())
