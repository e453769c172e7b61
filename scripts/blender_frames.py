"""Real Blender 5 frames of the built-in scenes (Cycles), and GTAO against Cycles' own AO pass.

Blender installs from PyPI as ``bpy`` (about 1 GB, in a virtual environment of its own: it pins
numpy 1.26): ``bash scripts/dev.sh blender`` makes ``.venv-blender``. This script runs in the
project's environment; it exports each scene's triangles and camera, renders them in Blender
(Cycles on the CPU) through ``.venv-blender/bin/python`` and this same file, and reads the frames
back:

    python scripts/blender_frames.py --out out/blender --report-dir docs/results   # render + report (~8 min)
    python scripts/blender_frames.py --out out/blender --report-only               # report on frames made before

Each frame is what Blender 5 writes by itself: ``<scene>/render_0001.exr``, a multi-part
multilayer EXR (one part per pass: Combined, Depth, Normal, Position, Ambient Occlusion) and
``<scene>/camera.json`` from ``scripts/blender_export_camera.py``'s intrinsics and the camera's
world matrix. The world's ``light_settings.distance`` is the AO radius, so Cycles' AO pass is a
production renderer's reference at the radius GTAO uses; the report puts it beside the Embree
ray-traced truth of the same triangles and GTAO read from the Blender G-buffer with
``layout="blender"`` and the checks on. Written: ``cycles_report.md`` / ``.json`` in ``--report-dir``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = ROOT / ".venv-blender" / "bin" / "python"


# ------------------------------------------------------------------------------ inside Blender
def _inside(job_path: str) -> None:
    """Build the job's scenes in bpy and render them (runs in Blender's Python)."""
    import bpy
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from blender_export_camera import intrinsics

    job = json.loads(Path(job_path).read_text())
    for item in job["scenes"]:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = int(job["samples"])
        scene.cycles.use_denoising = False
        scene.render.resolution_x, scene.render.resolution_y = job["width"], job["height"]
        scene.render.resolution_percentage = 100
        data = np.load(item["mesh"])
        for i in range(int(data["count"])):
            mesh = bpy.data.meshes.new(f"object{i}")
            mesh.from_pydata(data[f"v{i}"].tolist(), [], data[f"f{i}"].tolist())
            mesh.update()
            if bool(data[f"smooth{i}"]):
                mesh.shade_smooth()
            obj = bpy.data.objects.new(f"object{i}", mesh)
            scene.collection.objects.link(obj)
        # the camera: OpenGL camera-to-world (a Blender camera looks down its -z with y up, the
        # OpenGL frame), a vertical field of view on a vertically fitted sensor
        cam_data = bpy.data.cameras.new("Camera")
        cam_data.sensor_fit = "VERTICAL"
        cam_data.sensor_height = 24.0
        cam_data.lens = cam_data.sensor_height / 2.0 / math.tan(math.radians(item["yfov_deg"]) / 2.0)
        cam_data.clip_start, cam_data.clip_end = 0.01, 1000.0
        cam = bpy.data.objects.new("Camera", cam_data)
        scene.collection.objects.link(cam)
        import mathutils

        cam.matrix_world = mathutils.Matrix(item["pose_gl"])
        scene.camera = cam
        world = bpy.data.worlds.new("World")
        world.light_settings.distance = float(job["radius"])  # the AO pass's ray length
        scene.world = world
        layer = scene.view_layers[0]
        layer.use_pass_z = layer.use_pass_normal = layer.use_pass_position = True
        layer.use_pass_ambient_occlusion = True
        settings = scene.render.image_settings
        settings.media_type = "MULTI_LAYER_IMAGE"
        settings.file_format = "OPEN_EXR_MULTILAYER"
        settings.color_depth = "32"
        out = Path(item["out"])
        out.mkdir(parents=True, exist_ok=True)
        scene.frame_set(1)
        scene.render.filepath = str(out / "render_0001.exr")
        bpy.ops.render.render(write_still=True)
        camera = {"format": "torchocc.camera/1", **intrinsics(scene, cam), "engine": scene.render.engine,
                  "frames": {"1": [list(row) for row in cam.matrix_world]}}
        (out / "camera.json").write_text(json.dumps(camera, indent=1))
        print(f"rendered {item['name']} -> {out}")


# ----------------------------------------------------------------------------- in the project
def render(names, out: Path, width: int, height: int, radius: float, samples: int, blender_python: Path) -> None:
    import numpy as np

    from torchocc import scenes

    if not blender_python.is_file():
        raise SystemExit(f"{blender_python}: no Blender Python; `bash scripts/dev.sh blender` installs bpy there")
    with tempfile.TemporaryDirectory() as tmp:
        job = {"width": width, "height": height, "radius": radius, "samples": samples, "scenes": []}
        for name in names:
            definition = scenes._definition(name)
            arrays = {"count": len(definition.objects)}
            for i, o in enumerate(definition.objects):
                arrays[f"v{i}"] = np.asarray(o.mesh.vertices, dtype=np.float64)
                arrays[f"f{i}"] = np.asarray(o.mesh.faces, dtype=np.int64)
                arrays[f"smooth{i}"] = bool(o.smooth)
            mesh = Path(tmp) / f"{name.replace(':', '_')}.npz"
            np.savez(mesh, **arrays)
            camera = scenes.camera_path(name)
            job["scenes"].append({"name": name, "mesh": str(mesh), "pose_gl": camera.pose(0).tolist(),
                                  "yfov_deg": camera.yfov_deg, "out": str(out / name.replace(":", "_"))})
        (Path(tmp) / "job.json").write_text(json.dumps(job))
        subprocess.run([str(blender_python), __file__, "--inside", str(Path(tmp) / "job.json")], check=True)


def report(names, out: Path, width: int, height: int, radius: float, rays: int, report_dir: Path | None = None) -> dict:
    import numpy as np
    import torch

    import torchocc
    from torchocc import io, scenes
    from torchocc.gtao import PRESETS
    from torchocc.reference import raytraced_ao

    rows = []
    for name in names:
        folder = out / name.replace(":", "_")
        path = folder / "render_0001.exr"
        g = torchocc.read_gbuffer(path, layout="blender")  # checks on
        channels, _ = io.read_exr(path)
        cycles = torch.from_numpy(np.stack([channels[f"ViewLayer.Ambient Occlusion.{c}"] for c in "RGB"]).mean(0)
                                  .astype(np.float32))[None, None]
        ours, geometry = scenes.render(name, width, height)
        truth = raytraced_ao(geometry, ours, radius=radius, spp=rays, seed=1)
        valid = (g.depth > 0) & (ours.depth > 0)
        row = {"scene": name, "pixels": int(valid.sum()),
               "depth_rel_diff_median": float(((g.depth - ours.depth).abs() / ours.depth.clamp_min(1e-6))[valid].median()),
               "cycles_vs_embree": _mae(cycles, truth, valid), "cycles_vs_embree_bias": _bias(cycles, truth, valid)}
        for label, options in (("high", {**PRESETS["high"], "occlusion": "horizon"}), ("high_bitmask", {**PRESETS["high"], "occlusion": "bitmask"})):
            t0 = time.perf_counter()
            vis = torchocc.gtao(g.depth, g.normal, g.intrinsics, radius=radius, **options).visibility
            row[f"{label}_seconds"] = time.perf_counter() - t0
            row[f"{label}_vs_cycles"] = _mae(vis, cycles, valid)
            row[f"{label}_vs_cycles_bias"] = _bias(vis, cycles, valid)
            row[f"{label}_vs_embree"] = _mae(vis, truth, valid)
        rows.append(row)
        print(json.dumps(row))
    # the command that renders the frames and writes this report (``--report-only`` repeats the report alone)
    argv = [a for a in sys.argv[1:] if a != "--report-only"]
    result = {"command": "python scripts/blender_frames.py " + " ".join(argv), "size": [width, height],
              "radius": radius, "embree_rays": rays, "rows": rows}
    report_dir = out if report_dir is None else report_dir
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "cycles_report.json").write_text(json.dumps(result, indent=1))
    lines = [f"# GTAO on Blender 5 frames against Cycles' AO pass ({width}x{height}, radius {radius})", "",
             f"`{result['command']}`; Cycles' AO pass (world distance = {radius}) beside the Embree ray-traced "
             f"truth of the same triangles ({rays} rays/px); GTAO read from Blender's multi-part EXR with "
             "`layout=\"blender\"`, checks on. MAE over the pixels both renderers see.", "",
             "| scene | depth vs pyrender (median rel.) | Cycles vs Embree (bias) | high horizon vs Cycles (bias) | high horizon vs Embree "
             "| high bitmask (the default) vs Cycles (bias) | high bitmask vs Embree |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['depth_rel_diff_median']:.1e} | {r['cycles_vs_embree']:.4f} "
                     f"({r['cycles_vs_embree_bias']:+.4f}) | {r['high_vs_cycles']:.4f} ({r['high_vs_cycles_bias']:+.4f}) | "
                     f"{r['high_vs_embree']:.4f} | {r['high_bitmask_vs_cycles']:.4f} ({r['high_bitmask_vs_cycles_bias']:+.4f}) | "
                     f"{r['high_bitmask_vs_embree']:.4f} |")
    (report_dir / "cycles_report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def _mae(a, b, mask) -> float:
    return float((a - b).abs()[mask].mean())


def _bias(a, b, mask) -> float:
    return float((a - b)[mask].mean())


def main() -> None:
    if "--inside" in sys.argv:
        _inside(sys.argv[sys.argv.index("--inside") + 1])
        return
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scenes", nargs="*", default=None, help="default: the procedural scenes")
    parser.add_argument("--size", default="256x192")
    parser.add_argument("--radius", type=float, default=1.0)
    parser.add_argument("--samples", type=int, default=256, help="Cycles samples per pixel")
    parser.add_argument("--rays", type=int, default=256, help="Embree rays per pixel of the reference")
    parser.add_argument("--report-only", action="store_true", help="report on frames rendered before")
    parser.add_argument("--no-report", action="store_true", help="render only")
    parser.add_argument("--blender-python", type=Path, default=BLENDER_PYTHON)
    parser.add_argument("--report-dir", type=Path, default=None, help="where the report goes (default: --out)")
    args = parser.parse_args()
    from torchocc import scenes

    names = args.scenes or scenes.procedural_names()
    width, height = (int(x) for x in args.size.split("x"))
    if not args.report_only:
        render(names, args.out, width, height, args.radius, args.samples, args.blender_python)
    if not args.no_report:
        report(names, args.out, width, height, args.radius, args.rays, args.report_dir)


if __name__ == "__main__":
    main()
