"""Comparison sheets for people to look at: one labelled PNG per scene.

Panels: normals, albedo, GTAO visibility, multi-bounce (albedo x multi-bounce visibility, sRGB),
GTSO specular occlusion, the lit frame (where the config has a ``shading`` block), then, where the scene's mesh is known and the ``reference`` extra is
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

__all__ = ["comparison_sheet", "comparison_grid", "output_sheet", "palette_png", "PANELS"]

ERROR_SCALE = 0.25  # the error map's colour bar spans |error| 0 .. 0.25


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img


PANELS = ("normals", "albedo", "gtao", "bent_normal", "multibounce", "gtso", "lit", "ground_truth", "error")


def _row(scene: str, g, geometry, layers: dict, *, radius: float, spp: int, ground_truth: bool, panels=PANELS,
         label_scene: bool = False):
    """``(panels, error, scores)`` of one scene: the chosen panels as ``(title, HxWx3 image)``, the
    error map (or ``None``) and the MAE / FLIP text of the GTAO panel."""
    vis = layers.get("visibility")
    gtao_title = f"{scene}: GTAO visibility" if label_scene else "GTAO visibility"
    shown = []
    if "normals" in panels:
        shown.append(("normals (view space)", io.normal_preview(g.normal, g.depth)))
    if "albedo" in panels and g.albedo is not None:
        shown.append(("albedo", io.linear_to_srgb(io._as_hwc(g.albedo))))
    if "gtao" in panels and vis is not None:
        shown.append((gtao_title, _rgb(io.visibility_preview(vis))))
    if "bent_normal" in panels and "bent_normal" in layers:
        shown.append(("bent normal (view space)", io.normal_preview(layers["bent_normal"], g.depth)))
    if "multibounce" in panels and "multibounce" in layers and g.albedo is not None:
        shown.append(("multi-bounce x albedo", io.linear_to_srgb(io._as_hwc(layers["multibounce"] * g.albedo))))
    if "gtso" in panels and "specular_occlusion" in layers:
        shown.append(("GTSO specular occlusion", _rgb(io.visibility_preview(layers["specular_occlusion"]))))
    if "lit" in panels and "radiance" in layers:
        lit = layers["radiance"][0]
        surface = (g.depth[0, 0] > 0) & (g.depth[0, 0].isfinite())
        mean = float(lit[:, surface].mean()) if bool(surface.any()) else 1.0
        shown.append(("lit frame (exposure: surface mean 0.6)", io.tonemap(lit, 0.6 / max(mean, 1e-6))))
    error = None
    scores = ""
    if ground_truth and vis is not None and ("ground_truth" in panels or "error" in panels):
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
            if "error" in panels:
                error = (vis - ref).abs()[0, 0].numpy()
            if "ground_truth" in panels:
                shown.append((f"ground truth (Embree, {spp} rays/px)", _rgb(io.visibility_preview(ref))))
        except ImportError:
            pass
    return shown, error, scores, gtao_title


def comparison_sheet(scene: str, exr_path, width: int, height: int, *, radius: float = 1.0, ground_truth: bool = True,
                     spp: int = 128, config: str = "") -> Path:
    """Write ``<exr stem>_sheet.png`` beside ``exr_path`` (the outputs of one frame of ``scene``) and
    return its path. ``config`` names what produced the outputs (shown in the sheet's title)."""
    from . import scenes

    exr_path = Path(exr_path)
    g, geometry = scenes.render(scene, width, height)
    layers = io.read_layers(exr_path, ("visibility", "multibounce", "specular_occlusion", "radiance"), missing_ok=True)
    row = _row(scene, g, geometry, layers, radius=radius, spp=spp, ground_truth=ground_truth)
    out = exr_path.with_name(exr_path.stem + "_sheet.png")
    title = f"{scene}, {width}x{height}, AO radius {radius:g}" + (f"  |  {config}" if config else "")
    _write(out, [row], title, width, height)
    return out


def palette_png(path) -> Path:
    """Rewrite a PNG with a 256-colour palette (median cut) to keep a figure small: greys and one
    colour map survive it. Without Pillow the file is left as it is."""
    path = Path(path)
    try:
        from PIL import Image
    except ImportError:
        return path
    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)
    return path


def output_sheet(gbuffer, outputs: dict, out, title: str) -> Path:
    """A labelled sheet of one frame of any G-buffer and its outputs (``{"visibility": (1,1,H,W),
    ...}``), without ground truth: for files, whose mesh is not known."""
    row = _row("", gbuffer, None, outputs, radius=0.0, spp=0, ground_truth=False)
    out = Path(out)
    _write(out, [row], title, gbuffer.width, gbuffer.height)
    return out


def comparison_grid(rows, out, title: str, width: int, height: int, *, radius: float = 1.0, spp: int = 256,
                    panels=("gtao", "ground_truth", "error")) -> Path:
    """One labelled PNG with a row per scene: ``rows`` holds ``(scene, gbuffer, geometry, layers)``
    (``layers["visibility"]`` the GTAO output; ``"multibounce"`` / ``"specular_occlusion"``
    where those panels are asked for), ``panels`` names the columns (of :data:`PANELS`)."""
    drawn = [_row(scene, g, geometry, layers, radius=radius, spp=spp, ground_truth=True, panels=panels, label_scene=True)
             for scene, g, geometry, layers in rows]
    out = Path(out)
    _write(out, drawn, title, width, height)
    return out


def _write(out: Path, rows, title: str, width: int, height: int) -> None:
    try:
        data = _draw(rows, title, width, height)
    except ImportError:
        warnings.warn("comparison_sheet: matplotlib is missing (the 'plot' extra): writing the panels without labels",
                      RuntimeWarning, stacklevel=3)
        lines = []
        for shown, error, _, _ in rows:
            images = [p for _, p in shown]
            if error is not None:
                images.append(np.stack([np.clip(error / ERROR_SCALE, 0, 1), np.zeros_like(error), np.zeros_like(error)], -1))
            lines.append(np.concatenate(images, axis=1))
        io.write_png(out, np.concatenate(lines, axis=0))
        return
    io.atomic_write_bytes(out, data)


def _draw(rows, title: str, width: int, height: int) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    count = max(len(shown) + (error is not None) for shown, error, _, _ in rows)
    # one panel per 320 pixels of width at 100 dpi (readable at 320x240 per panel), whatever the render size
    panel_w = 3.2
    panel_h = panel_w * height / width
    fig, axes = plt.subplots(len(rows), count, figsize=(panel_w * count, (panel_h + 0.3) * len(rows) + 0.45), dpi=100,
                             squeeze=False)
    for line, (shown, error, scores, gtao_title) in zip(axes, rows):
        for ax, (label, image) in zip(line, shown):
            ax.imshow(np.clip(image, 0, 1), interpolation="nearest")
            ax.set_title(label, fontsize=9)
            if label == gtao_title and scores:
                ax.text(0.02, 0.03, scores, transform=ax.transAxes, fontsize=8, color="white",
                        bbox=dict(facecolor="black", alpha=0.6, pad=2, edgecolor="none"))
        if error is not None:
            ax = line[len(shown)]
            image = ax.imshow(error, cmap="magma", vmin=0.0, vmax=ERROR_SCALE, interpolation="nearest")
            ax.set_title("|GTAO - ground truth|", fontsize=9)
            bar = fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02)
            bar.ax.tick_params(labelsize=7)
            bar.set_ticks([0, ERROR_SCALE / 2, ERROR_SCALE])
            bar.set_ticklabels(["0", f"{ERROR_SCALE / 2:g}", f">= {ERROR_SCALE:g}"])
        for ax in line[len(shown) + (error is not None):]:
            ax.axis("off")
        for ax in line:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buffer = _bytes_io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()
