"""Export a Blender scene's camera as the JSON that torchocc's ``blender`` layout reads.

Run inside Blender (any version with the Python API, 2.8 or later):

    blender -b scene.blend --python scripts/blender_export_camera.py -- renders/camera.json

Writes ``{"format": "torchocc.camera/1", "width", "height", "fx", "fy", "cx", "cy", "clip_start",
"clip_end", "engine", "frames": {"<frame>": 4x4 camera-to-world}}`` (docs/gbuffers.md). The
intrinsics follow Blender's sensor model: the sensor fit (AUTO picks the larger side of the
image in pixels times pixel aspect), the sensor size along it, the focal length in mm, the pixel
aspect and the lens shift (in units of the fitted side); the principal point is given with pixel
centres at integer coordinates (torchocc's convention, half a pixel less than the corner
convention). The poses are the camera object's world matrix per frame of the scene's range: a
Blender camera looks down its local -z with y up (the OpenGL camera frame), which is what the
layout expects. Render the view layer's Z and Normal passes (and DiffCol for multi-bounce) to a
multilayer OpenEXR beside it.
"""

from __future__ import annotations

import json
import sys


def intrinsics(scene, camera) -> dict:
    """fx, fy, cx, cy (pixels) of Blender's camera model at the scene's render resolution."""
    render = scene.render
    scale = render.resolution_percentage / 100.0
    width, height = int(round(render.resolution_x * scale)), int(round(render.resolution_y * scale))
    data = camera.data
    if data.type != "PERSP":
        raise SystemExit(f"camera {camera.name!r} is {data.type}: only perspective cameras map to a pinhole K")
    aspect_x, aspect_y = render.pixel_aspect_x, render.pixel_aspect_y
    fit = data.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if width * aspect_x >= height * aspect_y else "VERTICAL"
        sensor = data.sensor_width  # AUTO always measures the sensor width along the fitted side
    else:
        sensor = data.sensor_width if fit == "HORIZONTAL" else data.sensor_height
    pixel_aspect = aspect_y / aspect_x
    # pixels spanned by the sensor along its fitted side
    span = width if fit == "HORIZONTAL" else height * pixel_aspect
    fx = data.lens / sensor * span
    fy = fx / pixel_aspect
    # shift moves the image window by a fraction of the fitted side; +y is up in Blender, down in pixels
    cx = width / 2.0 - data.shift_x * span - 0.5
    cy = height / 2.0 + data.shift_y * span / pixel_aspect - 0.5
    return {"width": width, "height": height, "fx": fx, "fy": fy, "cx": cx, "cy": cy,
            "clip_start": data.clip_start, "clip_end": data.clip_end}


def main() -> None:
    import bpy  # only inside Blender

    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if len(argv) != 1:
        raise SystemExit("usage: blender -b scene.blend --python scripts/blender_export_camera.py -- OUT.json")
    scene = bpy.context.scene
    camera = scene.camera
    if camera is None:
        raise SystemExit("the scene has no active camera")
    out = {"format": "torchocc.camera/1", **intrinsics(scene, camera), "engine": scene.render.engine, "frames": {}}
    current = scene.frame_current
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        out["frames"][str(frame)] = [list(row) for row in camera.matrix_world]
    scene.frame_set(current)
    with open(argv[0], "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {argv[0]}: {out['width']}x{out['height']}, fx {out['fx']:.3f}, {len(out['frames'])} frames")


if __name__ == "__main__":
    main()
