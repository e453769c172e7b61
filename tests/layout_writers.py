"""Writers of G-buffer files in each renderer's convention, for the layout tests and
scripts/check_calibration.py.

They are independent of the readers: they take the native G-buffer (OpenCV view frame, view z,
torchocc's K) and apply each convention's definition (OpenGL frame = y and z negated, ray
distance = z |r|, NDC from near/far, world normals = R n, unit encoding n/2 + 1/2, fov from K),
so a reader that inverts a convention wrongly fails the round trip. ``half=True`` stores every
pass as 16-bit floats, as renderers do to save space.
"""

import json
import math

import numpy as np

from torchocc import io

GL = np.diag([1.0, -1.0, -1.0])


def _hfov(k, w):
    return math.degrees(2 * math.atan(w / 2 / k[0, 0]))


def _points(z, k):
    h, w = z.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])


def _f32(a, half=False):
    with np.errstate(over="ignore"):  # Blender's 1e10 background is +inf in half, as Blender writes it
        return np.ascontiguousarray(a, dtype=np.float16 if half else np.float32)


def write_vray(folder, z, n, k, name="shot_0007", fov=None, position_suffix="_Position", normal_suffix="_normal",
               signed_normals=False, position=None, half=False):
    """``position``: a (3,H,W) camera-space (OpenCV) position pass to write instead of z's points
    (a filtered one, say)."""
    points = _points(z, k) * (z > 0) if position is None else position
    p_gl = np.einsum("ij,jhw->ihw", GL, points)
    n_gl = np.einsum("ij,jhw->ihw", GL, n)
    enc = n_gl if signed_normals else n_gl * 0.5 + 0.5
    header = {"cameraFov": float(fov if fov is not None else _hfov(k, z.shape[1])), "cameraAperture": 36.0}
    io.write_exr(folder / f"{name}{position_suffix}.exr", {c: _f32(p_gl[i], half) for i, c in enumerate("RGB")}, header)
    io.write_exr(folder / f"{name}{normal_suffix}.exr", {c: _f32(enc[i], half) for i, c in enumerate("RGB")})
    io.write_exr(folder / f"{name}.exr", {c: _f32(np.full_like(z, 0.5), half) for c in "RGBA"}, header)
    return folder / f"{name}{position_suffix}.exr"


def write_blender(folder, z, n, k, pose, name="render_0001", layer="ViewLayer", half=False):
    n_world = np.einsum("ij,jhw->ihw", pose[:3, :3], n)
    depth = np.where(z > 0, z, 1e10)
    channels = {f"{layer}.Depth.Z": _f32(depth, half)}
    channels.update({f"{layer}.Normal.{c}": _f32(n_world[i], half) for i, c in enumerate("XYZ")})
    channels.update({f"{layer}.DiffCol.{c}": _f32(np.full_like(z, 0.8), half) for c in "RGB"})
    io.write_exr(folder / f"{name}.exr", channels)
    h, w = z.shape
    c2w_gl = pose @ np.diag([1.0, -1.0, -1.0, 1.0])
    (folder / "camera.json").write_text(json.dumps({
        "format": "torchocc.camera/1", "width": w, "height": h, "fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2],
        "cy": k[1, 2], "frames": {"1": c2w_gl.tolist()}}))
    return folder / f"{name}.exr"


def write_opengl(folder, z, n, name="frame_0003", depth=None, half=False):
    n_gl = np.einsum("ij,jhw->ihw", GL, n)
    channels = {"Z": _f32(z if depth is None else depth, half)}
    channels.update({f"N.{c}": _f32(n_gl[i], half) for i, c in enumerate("xyz")})
    io.write_exr(folder / f"{name}.exr", channels)
    return folder / f"{name}.exr"


def write_nerf(folder, z, n, k, pose, png_scale=None, half=False):
    h, w = z.shape
    c2w_gl = pose @ np.diag([1.0, -1.0, -1.0, 1.0])
    n_world = np.einsum("ij,jhw->ihw", pose[:3, :3], n)
    if png_scale is None:
        io.write_exr(folder / "depth_0000.exr", {"Z": _f32(z, half)})
        depth_name = "depth_0000.exr"
    else:
        from PIL import Image

        Image.fromarray(np.round(z / png_scale).astype(np.uint16)).save(folder / "depth_0000.png")
        depth_name = "depth_0000.png"
    io.write_exr(folder / "normal_0000.exr", {c: _f32(n_world[i], half) for i, c in enumerate("RGB")})
    meta = {"fl_x": k[0, 0], "fl_y": k[1, 1], "cx": k[0, 2] + 0.5, "cy": k[1, 2] + 0.5, "w": w, "h": h,
            "frames": [{"file_path": "images/0000.png", "depth_file_path": depth_name, "normal_file_path": "normal_0000.exr",
                        "transform_matrix": c2w_gl.tolist()}]}
    if png_scale is not None:
        meta["depth_unit_scale_factor"] = png_scale
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder / depth_name




def write_torchocc(folder, z, n, k, pose, name="frame_0000", half=False):
    """torchocc's own G-buffer EXR (``Z``, ``N.x/y/z``, the intrinsics and pose in the header)."""
    channels = {"Z": _f32(z, half)}
    channels.update({f"N.{c}": _f32(n[i], half) for i, c in enumerate("xyz")})
    io.write_exr(folder / f"{name}.exr", channels, {"torchocc.layout": io.LAYOUT_VERSION,
                                                   "torchocc.intrinsics": np.asarray(k, dtype=np.float64),
                                                   "torchocc.world_from_view": np.asarray(pose, dtype=np.float64)})
    return folder / f"{name}.exr"


def write_layout(layout, folder, frame, half=False):
    """A frame (``torchocc.scenes.render_filtered``'s dict) in ``layout``'s files; returns
    ``(path, input options)``."""
    z, n, k, pose = frame["depth"], frame["normal"], frame["K"], frame["pose"]
    folder.mkdir(parents=True, exist_ok=True)
    if layout == "torchocc":
        return write_torchocc(folder, z, n, k, pose, half=half), {"layout": "torchocc"}
    if layout == "vray":
        return write_vray(folder, z, n, k, position=frame.get("position"), half=half), {"layout": "vray"}
    if layout == "blender":
        return write_blender(folder, z, n, k, pose, half=half), {"layout": "blender"}
    if layout == "opengl":
        return write_opengl(folder, z, n, half=half), {"layout": "opengl", "fov": _hfov(k, z.shape[1])}
    if layout == "nerf":
        return write_nerf(folder, z, n, k, pose, half=half), {"layout": "nerf", "normal_frame": "world"}
    raise ValueError(layout)
