"""Evaluation helpers shared by the measurement scripts: scenes with their mesh ground truth,
cached on disk, and the error of an estimator configuration against it.

Ground truth is :func:`torchocc.reference.raytraced_ao` (Embree) over the comparison mask of
:func:`torchocc.reference.comparison_mask`. Results are cached under ``.cache/ground_truth``
(``$TORCHOCC_CACHE``), keyed by scene, size, frame, radius, samples and a hash of the scene code.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import torch

from .metrics import error_metrics

__all__ = ["EvalFrame", "cache_dir", "load_frame", "load_frames", "ground_truth", "evaluate", "synthetic_inputs",
           "code_hash", "scene_code_hash", "machine", "write_report", "mae_bias_cells", "mean_and_worst"]


def cache_dir() -> Path:
    env = os.environ.get("TORCHOCC_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / ".cache"


_PKG = Path(__file__).resolve().parent


def code_hash(paths: Iterable[Path]) -> str:
    """12 hex digits of the SHA-256 of the files' bytes, in order: a cache key that changes with the code."""
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:12]


def scene_code_hash() -> str:
    """The hash of the code that renders the built-in scenes (a cache key of rendered G-buffers)."""
    return code_hash([_PKG / "scenes.py", _PKG / "camera.py", *sorted((_PKG / "shaders").glob("*"))])


def _code_hash() -> str:
    """The hash of the scenes and the ray tracer (a cache key of ground truth)."""
    return code_hash([_PKG / "scenes.py", _PKG / "camera.py", _PKG / "reference" / "raytrace.py", _PKG / "reference" / "ggx.py",
                      _PKG / "reference" / "sampling.py", *sorted((_PKG / "shaders").glob("*"))])


def machine(device: str = "cpu") -> dict:
    """What a measurement ran on: platform, processor, threads, torch and the device."""
    import platform

    if device.startswith("cuda") and torch.cuda.is_available():
        device = f"{device} ({torch.cuda.get_device_name(device)})"
    return {"platform": platform.platform(), "processor": platform.processor(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": device}


def write_report(out_dir, stem: str, result: dict, markdown: Optional[str] = None, echo: bool = True,
                 indent: Optional[int] = 2) -> None:
    """``<stem>.json`` (and ``<stem>.md``) in ``out_dir``, each written atomically; the markdown is
    printed. ``indent=None`` writes the JSON on one line (large reports)."""
    import json

    from .io import atomic_write_bytes

    out = Path(out_dir)
    atomic_write_bytes(out / f"{stem}.json", json.dumps(result, indent=indent, default=str).encode())
    if markdown is not None:
        atomic_write_bytes(out / f"{stem}.md", markdown.encode())
    if echo and markdown is not None:
        print(markdown)


@dataclass
class EvalFrame:
    """One rendered frame with its comparison mask and cached references."""

    name: str
    frame: int
    gbuffer: object
    geometry: object
    mask: torch.Tensor
    spp: int
    seed: int
    _refs: dict = field(default_factory=dict)

    def reference(self, radius: float, bounces: int = 0, albedo: Optional[float] = None) -> torch.Tensor:
        key = (radius, bounces, albedo)
        if key not in self._refs:
            self._refs[key] = ground_truth(self, radius, bounces, albedo)
        return self._refs[key]


def ground_truth(frame: EvalFrame, radius: float, bounces: int = 0, albedo: Optional[float] = None) -> torch.Tensor:
    """Embree reference for a frame, from the disk cache when available."""
    from .reference import raytraced_ao

    g = frame.gbuffer
    tag = f"{frame.name.replace(':', '_')}_{g.width}x{g.height}_f{frame.frame}_r{radius}_b{bounces}_a{albedo}_s{frame.spp}_{frame.seed}"
    path = cache_dir() / "ground_truth" / _code_hash() / f"{tag}.pt"
    if path.is_file():
        try:
            return torch.load(path)
        except Exception:
            pass
    geometry = frame.geometry if albedo is None else frame.geometry.with_albedo(albedo)
    ref = raytraced_ao(geometry, g, radius=radius, spp=frame.spp, bounces=bounces, seed=frame.seed, progress=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(ref, tmp)
    os.replace(tmp, path)
    return ref


def load_frame(name: str, width: int, height: int, frame: int = 0, *, spp: int = 256, seed: int = 0) -> EvalFrame:
    from . import scenes
    from .reference import comparison_mask

    g, geo = scenes.render(name, width, height, frame=frame)
    return EvalFrame(name, frame, g, geo, comparison_mask(geo, g), spp, seed)


def load_frames(names: Iterable[str], width: int, height: int, frames: Iterable[int] = (0,), **kwargs) -> list[EvalFrame]:
    return [load_frame(n, width, height, f, **kwargs) for n in names for f in frames]


def evaluate(frames: list[EvalFrame], radius: float, estimate_fn, perceptual: bool = False) -> dict:
    """Metrics per frame name of ``estimate_fn(gbuffer) -> (B,1,H,W)`` against the radius-``radius`` AO
    (``perceptual``: with SSIM and FLIP, :func:`torchocc.metrics.error_metrics`)."""
    out = {}
    for fr in frames:
        est = estimate_fn(fr.gbuffer)
        out[f"{fr.name}" if fr.frame == 0 else f"{fr.name}@{fr.frame}"] = error_metrics(est, fr.reference(radius), fr.mask,
                                                                                       perceptual=perceptual)
    return out


def mean_metric(per_scene: dict, key: str = "mae") -> float:
    values = [v[key] for v in per_scene.values() if not math.isnan(v[key])]
    return sum(values) / max(len(values), 1)


def mae_bias_cells(per_scene: dict, names: Iterable[str], digits: int = 3) -> str:
    """Markdown cells ``MAE (bias) | ...`` of ``names`` from ``{name: {"mae", "bias"}}`` ("-" for a
    name without an entry)."""
    return " | ".join(f"{per_scene[n]['mae']:.{digits}f} ({per_scene[n]['bias']:+.{digits}f})" if n in per_scene else "-"
                      for n in names)


def mean_and_worst(per_scene: dict, names: list, digits: int = 3) -> str:
    """Markdown cells ``mean MAE | worst scene (MAE, bias)`` over ``names``."""
    worst = max(names, key=lambda n: per_scene[n]["mae"])
    mean = sum(per_scene[n]["mae"] for n in names) / len(names)
    return f"{mean:.4f} | {worst} ({per_scene[worst]['mae']:.{digits}f}, {per_scene[worst]['bias']:+.{digits}f})"


def synthetic_inputs(width: int, height: int, batch: int = 1, dtype=torch.float32, device: str = "cpu"):
    """A benchmark G-buffer that needs no renderer (nor kornia): the plane ``0.3 y + z = 3`` seen
    by a 60-degree camera with boxes in front of it (every other of 8 column bands and 6 row
    bands, at 0.8 of its depth: parallel planes), ``batch`` copies, on ``device``. Returns
    ``(depth, normal, K, back_depth)``; the boxes are 0.1 of their depth thick."""
    from .camera import intrinsics_from_fov, pixel_rays

    k = intrinsics_from_fov(math.radians(60), width, height)
    rays = pixel_rays(k[None], height, width)
    depth = 3.0 / (0.3 * rays[:, 1:2] + 1.0).clamp_min(0.05)
    u = torch.arange(width).view(1, 1, 1, width)
    v = torch.arange(height).view(1, 1, height, 1)
    boxes = ((u // max(width // 8, 1)) % 2 == 0) & ((v // max(height // 6, 1)) % 2 == 0)
    depth = torch.where(boxes, depth * 0.8, depth)
    back = torch.where(boxes, depth * 1.1, torch.zeros_like(depth))
    normal = (-torch.tensor([0.0, 0.3, 1.0]) / math.sqrt(1.09)).view(1, 3, 1, 1).expand(1, 3, height, width)

    def out(x, channels):
        return x.expand(batch, channels, height, width).to(device=device, dtype=dtype).contiguous()

    return out(depth, 1), out(normal, 3), k.to(device=device, dtype=dtype), out(back, 1)
