"""Comparison sheets for people to look at: one labelled PNG per scene.

Panels: normals, albedo, GTAO visibility, multi-bounce (albedo x multi-bounce visibility, sRGB),
GTSO specular occlusion, then, where the scene's mesh is known and the ``reference`` extra is
installed, the Embree ground-truth AO at the same radius and the error map ``|GTAO - ground
truth|`` with its colour bar. Each panel has a title; the GTAO panel carries its MAE and FLIP
against the ground truth (over the comparison mask); the sheet's title names the scene and the
config. Drawn with matplotlib (the ``plot`` extra); without it, the panels are written side by
side without labels.
"""

from __future__ import annotations

import io as _bytes_io
import warnings
from pathlib import Path

import numpy as np

from . import io

__all__ = ["comparison_sheet"]

ERROR_SCALE = 0.25  # the error map's colour bar spans |error| 0 .. 0.25


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img


def comparison_sheet(scene: str, exr_path, width: int, height: int, *, radius: float = 1.0, ground_truth: bool = True,
                     spp: int = 128, config: str = "") -> Path:
    """Write ``<exr stem>_sheet.png`` beside ``exr_path`` (the outputs of one frame of ``scene``) and
    return its path. ``config`` names what produced the outputs (shown in the sheet's title)."""
    from . import scenes

    exr_path = Path(exr_path)
    g, geometry = scenes.render(scene, width, height)
    layers = io.read_layers(exr_path, ("visibility", "multibounce", "specular_occlusion"), missing_ok=True)
    vis = layers["visibility"]
    panels = [("normals (view space)", io.normal_preview(g.normal, g.depth)),
              ("albedo", io.linear_to_srgb(io._as_hwc(g.albedo))),
              ("GTAO visibility", _rgb(io.visibility_preview(vis)))]
    if "multibounce" in layers:
        panels.append(("multi-bounce x albedo", io.linear_to_srgb(io._as_hwc(layers["multibounce"] * g.albedo))))
    if "specular_occlusion" in layers:
        panels.append(("GTSO specular occlusion", _rgb(io.visibility_preview(layers["specular_occlusion"]))))
    error = None
    scores = ""
    if ground_truth:
        try:
            from .metrics import error_metrics
            from .reference import comparison_mask, raytraced_ao

            ref = raytraced_ao(geometry, g, radius=radius, spp=spp, progress=False)
            mask = comparison_mask(geometry, g)
            try:
                m = error_metrics(vis, ref, mask, perceptual=True)
                scores = f"MAE {m['mae']:.3f}  FLIP {m['flip']:.3f}"
            except ImportError:  # no flip-evaluator: MAE alone
                scores = f"MAE {error_metrics(vis, ref, mask)['mae']:.3f}"
            error = (vis - ref).abs()[0, 0].numpy()
            panels.append((f"ground truth (Embree, {spp} rays/px)", _rgb(io.visibility_preview(ref))))
        except ImportError:
            pass
    out = exr_path.with_name(exr_path.stem + "_sheet.png")
    title = f"{scene}, {width}x{height}, AO radius {radius:g}" + (f"  |  {config}" if config else "")
    try:
        data = _draw(panels, error, scores, title, width, height)
    except ImportError:
        warnings.warn("comparison_sheet: matplotlib is missing (the 'plot' extra): writing the panels without labels",
                      RuntimeWarning, stacklevel=2)
        images = [p for _, p in panels]
        if error is not None:
            images.append(np.stack([np.clip(error / ERROR_SCALE, 0, 1), np.zeros_like(error), np.zeros_like(error)], -1))
        io.write_png(out, np.concatenate(images, axis=1))
        return out
    io.atomic_write_bytes(out, data)
    return out


def _draw(panels, error, scores: str, title: str, width: int, height: int) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    count = len(panels) + (error is not None)
    # one panel per 320 pixels of width at 100 dpi (readable at 320x240 per panel), whatever the render size
    panel_w = 3.2
    panel_h = panel_w * height / width
    fig, axes = plt.subplots(1, count, figsize=(panel_w * count, panel_h + 0.75), dpi=100, squeeze=False)
    axes = axes[0]
    for ax, (label, image) in zip(axes, panels):
        ax.imshow(np.clip(image, 0, 1), interpolation="nearest")
        ax.set_title(label, fontsize=9)
        if label == "GTAO visibility" and scores:
            ax.text(0.02, 0.03, scores, transform=ax.transAxes, fontsize=8, color="white",
                    bbox=dict(facecolor="black", alpha=0.6, pad=2, edgecolor="none"))
    if error is not None:
        ax = axes[len(panels)]
        shown = ax.imshow(error, cmap="magma", vmin=0.0, vmax=ERROR_SCALE, interpolation="nearest")
        ax.set_title("|GTAO - ground truth|", fontsize=9)
        bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02)
        bar.ax.tick_params(labelsize=7)
        bar.set_ticks([0, ERROR_SCALE / 2, ERROR_SCALE])
        bar.set_ticklabels(["0", f"{ERROR_SCALE / 2:g}", f">= {ERROR_SCALE:g}"])
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buffer = _bytes_io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()
