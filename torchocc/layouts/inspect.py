"""What ``torchocc inspect`` prints of a file: every part's channels and header, the layout it
looks like, the frame as read and the checks' figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .._checks import InputError
from .checks import check_gbuffer
from .conventions import Layout, LayoutError, convert, fov_of
from .readers import _VRAY_NORMAL, _VRAY_POSITION, _exr, read_raw

__all__ = ["guess_layout", "describe"]


def guess_layout(path) -> str:
    """The layout a file most likely follows (by its name, channels and header)."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        return "nerf"
    channels, header = _exr(path)
    if "torchocc.intrinsics" in header:
        return "torchocc"
    if any(n.endswith("Depth.Z") for n in channels):
        return "blender"
    if "cameraFov" in header or any(path.stem.lower().endswith(x) for x in _VRAY_POSITION + _VRAY_NORMAL):
        return "vray"
    return "opengl"


def _short(value) -> str:
    a = np.asarray(value) if isinstance(value, (list, tuple, np.ndarray)) else None
    if a is not None and a.dtype != object and a.size > 1:
        return np.array2string(a, precision=4, suppress_small=True, max_line_width=200).replace("\n", "")
    text = repr(value)
    return text if len(text) < 100 else text[:97] + "..."


# the attributes every EXR part has (listed once for a single-part file, left out per part of a multi-part one)
_STANDARD_ATTRIBUTES = {"channels", "chunkCount", "compression", "dataWindow", "displayWindow", "lineOrder", "name",
                        "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "tiles", "type", "version",
                        "colorInteropID"}


def describe(path, layout=None, checks: bool = True) -> str:
    """What ``torchocc inspect`` prints for one file: channels, header, the guessed layout and the checks."""
    path = Path(path)
    lines = [f"{path}"]
    if path.suffix.lower() != ".json":
        from ..io import read_exr_parts

        parts = read_exr_parts(path)
        for part in parts:
            if len(parts) > 1:
                lines.append(f"  part {part['name']!r} ({part['type']}, {part['size'][0]}x{part['size'][1]}):")
            lines.append("  channels:" if len(parts) == 1 else "    channels:")
            indent = "    " if len(parts) == 1 else "      "
            for name in sorted(part["channels"]):
                a = part["channels"][name]
                finite = a[np.isfinite(a)]
                low, high = (f"{finite.min():.4g}", f"{finite.max():.4g}") if finite.size else ("-", "-")
                extra = f"  {a.size - finite.size} non-finite" if finite.size != a.size else ""
                lines.append(f"{indent}{name:28s} {str(a.dtype):8s} {a.shape[1]}x{a.shape[0]}  min {low}  max {high}{extra}")
            lines.append("  header:" if len(parts) == 1 else "    header:")
            for key in sorted(part["header"]):
                if len(parts) == 1 or key not in _STANDARD_ATTRIBUTES:  # a part's own attributes only
                    lines.append(f"{indent}{key}: {_short(part['header'][key])}")
    guessed = guess_layout(path)
    chosen = Layout.of(layout) if layout is not None else Layout(layout=guessed)
    lines.append(f"  layout: {guessed} (guessed)" + (f"; reading as {chosen.layout}" if chosen.layout != guessed else ""))
    try:
        raw = read_raw(path, chosen, 0 if path.suffix.lower() == ".json" else None)
        g = convert(raw, chosen, dtype=torch.float64)
        h, w = raw.size
        k = g.intrinsics[0].numpy()
        valid = float((g.depth > 0).double().mean())
        lines.append(f"  frame: {w}x{h}, depth ({chosen.depth_kind or raw.depth_kind}) {100 * valid:.1f}% surface, "
                     f"K fx {k[0, 0]:.3f} fy {k[1, 1]:.3f} cx {k[0, 2]:.3f} cy {k[1, 2]:.3f} "
                     f"(horizontal fov {fov_of(k, 'x', w, h):.2f} deg, from {raw.k_source or 'the input options'}), "
                     f"normals {'none (rebuilt from depth)' if raw.normal is None else (chosen.normal_frame or raw.normal_frame)}, "
                     f"pose {'yes' if raw.world_from_view is not None else 'no'}")
        figures = check_gbuffer(raw, chosen, g) if checks else {}
        if checks:
            measured = ", ".join(f"{k} {v:.4g}" for k, v in figures.items())
            lines.append("  checks passed: " + (measured or "nothing to measure (no normals, no position pass)"))
    except (LayoutError, InputError) as exc:
        lines.append(f"  refused: {exc}")
    return "\n".join(lines)
