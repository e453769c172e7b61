"""Comparison sheets for people to look at: one PNG row per scene.

Panels: normals, albedo, GTAO visibility, multi-bounce (albedo x multi-bounce visibility,
sRGB), GTSO specular occlusion, Embree ground-truth AO at the same radius, and the error map
``|GTAO - ground truth|`` (x4, black = 0, red = 0.25+).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import io

__all__ = ["comparison_sheet"]


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img


def comparison_sheet(scene: str, exr_path, width: int, height: int, *, radius: float = 1.0, ground_truth: bool = True,
                     spp: int = 128) -> Path:
    from . import scenes

    exr_path = Path(exr_path)
    g, geometry = scenes.render(scene, width, height)
    layers = io.read_layers(exr_path, ("visibility", "multibounce", "specular_occlusion"), missing_ok=True)
    vis = layers["visibility"]
    panels = [io.normal_preview(g.normal, g.depth), io.linear_to_srgb(io._as_hwc(g.albedo)), _rgb(io.visibility_preview(vis))]
    if "multibounce" in layers:
        panels.append(io.linear_to_srgb(io._as_hwc(layers["multibounce"] * g.albedo)))
    if "specular_occlusion" in layers:
        panels.append(_rgb(io.visibility_preview(layers["specular_occlusion"])))
    if ground_truth:
        try:
            from .reference import raytraced_ao

            ref = raytraced_ao(geometry, g, radius=radius, spp=spp, progress=False)
            err = (vis - ref).abs()[0, 0].numpy()
            heat = np.stack([np.clip(err * 4, 0, 1), np.zeros_like(err), np.zeros_like(err)], axis=-1)
            panels += [_rgb(io.visibility_preview(ref)), heat]
        except ImportError:
            pass
    sheet = np.concatenate(panels, axis=1)
    out = exr_path.with_name(exr_path.stem + "_sheet.png")
    io.write_png(out, sheet)
    return out
