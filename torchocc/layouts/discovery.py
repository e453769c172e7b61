"""The frames of a folder, a glob or a transforms.json in a layout: one source per frame."""

from __future__ import annotations

import json
from pathlib import Path

from .conventions import Layout, LayoutError
from .readers import _VRAY_POSITION, _vray_base

__all__ = ["frame_files", "frame_sources", "frame_stem"]


def frame_files(folder_or_file, layout="torchocc") -> list:
    """The frames of a folder (or one transforms.json) in ``layout``: one source per frame, multi-file
    frames grouped (a V-Ray frame is named by its position pass; a nerf frame as ``json#index``)."""
    layout = Layout.of(layout)
    p = Path(folder_or_file)
    if layout.layout == "nerf":
        json_path = p if p.suffix.lower() == ".json" else p / "transforms.json"
        if not json_path.is_file():
            raise LayoutError(f"{p}: nerf: no transforms.json")
        try:
            count = len(json.loads(json_path.read_text())["frames"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise LayoutError(f"{json_path}: not a readable transforms.json with 'frames' ({exc})") from exc
        return [f"{json_path}#{i}" for i in range(count)]
    return frame_sources(p.rglob("*.exr") if p.is_dir() else [p], layout)


def frame_sources(files, layout) -> list:
    """EXR files as frame sources, sorted: every file, except that a V-Ray frame is its position pass
    alone (its other passes are found beside it when it is read)."""
    layout = Layout.of(layout)
    files = sorted(Path(f) for f in files if not Path(f).name.startswith("."))
    if layout.layout == "vray":
        files = [f for f in files if any(f.stem.lower().endswith(x) for x in _VRAY_POSITION)]
    return [str(f) for f in files]


def frame_stem(source: str, layout=None) -> str:
    """The name a frame's outputs take: the file stem, a V-Ray frame's base name (its pass suffix
    dropped), a nerf frame's index (``frame_0003``)."""
    if "#" in source and source.rsplit("#", 1)[0].lower().endswith(".json"):
        return f"frame_{int(source.rsplit('#', 1)[1]):04d}"
    stem = Path(source).stem
    if layout is not None and Layout.of(layout).layout == "vray":
        return _vray_base(stem)
    return stem
