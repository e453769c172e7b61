"""One reader per renderer: each finds a frame's passes and says what they hold (a ``_Raw``);
then :func:`read_frame` converts and checks it, and :func:`read_gbuffer` is the public entry."""

from __future__ import annotations

import functools
import json
import math
import re
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..camera import gl_from_cv
from ..gbuffer import GBuffer
from .checks import check_gbuffer
from .conventions import Layout, LayoutError, _Raw, convert, k_from_fov

__all__ = ["read_raw", "read_frame", "read_source", "read_gbuffer"]


def _exr(path: Path):
    from ..io import read_exr

    return read_exr(path)


def _half(channels: dict, name: str) -> bool:
    return channels[name].dtype == np.float16


def _pick(channels: dict, candidates, path: Path, what: str, required: bool = True):
    """The first candidate tuple of channel names that the file holds entirely."""
    for names in candidates:
        if all(n in channels for n in names):
            return names
    if required:
        raise LayoutError(f"{path}: no {what} channels (looked for {', '.join('/'.join(c) for c in candidates)}; "
                          f"the file has {', '.join(sorted(channels)) or 'none'})")
    return None


def _stack(channels: dict, names) -> np.ndarray:
    return np.stack([channels[n].astype(np.float64) for n in names], axis=0)


def _header_matrix(header: dict, key: str, shape) -> Optional[np.ndarray]:
    if key not in header:
        return None
    m = np.asarray(header[key], dtype=np.float64)
    return m if m.shape == shape else None


def _pose_cv(gl_camera_to_world) -> np.ndarray:
    """An OpenGL-frame camera-to-world matrix (Blender, 3ds Max, NeRF datasets) as torchocc's OpenCV-frame pose."""
    return gl_from_cv(torch.as_tensor(np.asarray(gl_camera_to_world, dtype=np.float64))).numpy()


def _frame_number(path: Path) -> Optional[int]:
    numbers = re.findall(r"(\d+)", path.stem)
    return int(numbers[-1]) if numbers else None


def _read_torchocc(path: Path, layout: Layout) -> _Raw:
    from ..io import read_torchocc

    f = read_torchocc(path)
    k = f["intrinsics"]
    return _Raw(str(path), f["depth"], "z", f["normal"], "view_opencv", "signed", k=k,
                k_source="header 'torchocc.intrinsics'" if k is not None else "no 'torchocc.intrinsics' header",
                world_from_view=f["world_from_view"], albedo=f["albedo"], roughness=f["roughness"],
                back_depth=f["back_depth"], half_depth=f["half_depth"])


# V-Ray: pass suffixes, matched case-insensitively
_VRAY_POSITION = ("_vraysamplerinfo", "_position")
_VRAY_NORMAL = ("_normal", "_normals", "_vraynormals")
_RGB = [("R", "G", "B"), ("r", "g", "b"), ("X", "Y", "Z"), ("x", "y", "z")]


def _vray_base(stem: str) -> str:
    """A V-Ray frame's base name: the file stem without its pass suffix."""
    for suffix in _VRAY_POSITION + _VRAY_NORMAL:
        if stem.lower().endswith(suffix):
            return stem[: -len(suffix)]
    return stem


@functools.lru_cache(maxsize=64)
def _listing(folder: str, mtime_ns: int) -> dict:
    """``{lower-case stem: path}`` of a folder's EXR files (cached per folder and modification time,
    so that reading each frame of a large sequence does not list the folder again)."""
    return {f.stem.lower(): f for f in sorted(Path(folder).glob("*.exr"))}


def _vray_files(path: Path) -> tuple[str, dict]:
    """The frame's base name and its pass files: ``{"position"|"normal"|"beauty": path}``."""
    base = _vray_base(path.stem)
    listing = _listing(str(path.parent), path.parent.stat().st_mtime_ns)
    found = {}
    key = base.lower()
    if key in listing:
        found["beauty"] = listing[key]
    for role, suffixes in (("position", _VRAY_POSITION), ("normal", _VRAY_NORMAL)):
        for suffix in suffixes:
            if key + suffix in listing:
                found[role] = listing[key + suffix]
                break
    return base, found


def _rgb(channels: dict, path: Path, what: str) -> np.ndarray:
    names = _pick(channels, _RGB, path, what)
    return _stack(channels, names)


def _read_vray(path: Path, layout: Layout) -> _Raw:
    base, files = _vray_files(path)
    if "position" not in files:
        raise LayoutError(f"{path}: vray: no position pass beside it (looked for {base}_Position.exr or "
                          f"{base}_VRaySamplerInfo.exr, any case, in {path.parent})")
    pos_channels, pos_header = _exr(files["position"])
    position = _rgb(pos_channels, files["position"], "position (RGB)")
    normal = None
    if "normal" in files:
        n_channels, _ = _exr(files["normal"])
        normal = _rgb(n_channels, files["normal"], "normal (RGB)")
    headers = [(files["position"], pos_header)] + ([(files["beauty"], _exr(files["beauty"])[1])] if "beauty" in files else [])
    k, k_source, pose = None, "no 'cameraFov' header in " + ", ".join(str(f) for f in files.values()), None
    h, w = position.shape[1:]
    for f, header in headers:
        if "cameraFov" in header:
            fov = float(np.asarray(header["cameraFov"]).reshape(-1)[0])
            k, k_source = k_from_fov(fov, "x", w, h), f"header 'cameraFov' = {fov:g} deg of {f.name}"
            m = _header_matrix(header, "cameraTransform", (4, 4))
            if m is not None:
                # OpenEXR stores M44f for row vectors (translation in the last row); 3ds Max cameras
                # look down their local -z with y up, the OpenGL frame
                if np.allclose(m[:3, 3], 0) and not np.allclose(m[3, :3], 0):
                    m = m.T
                pose = _pose_cv(m)
            break
    return _Raw(str(files["position"]), position, "position", normal, "view_opengl", "unit", position_frame="view_opengl",
                k=k, k_source=k_source, world_from_view=pose)


def _blender_camera(path: Path, layout: Layout) -> tuple[Path, dict]:
    if layout.camera:
        candidates = [Path(layout.camera)]
    else:
        candidates = [path.with_suffix(".json"), path.parent / "camera.json"]
    for c in candidates:
        if c.is_file():
            try:
                return c, json.loads(c.read_text())
            except (OSError, ValueError) as exc:
                raise LayoutError(f"{c}: not a readable camera JSON ({exc})") from exc
    raise LayoutError(f"{path}: blender: no camera JSON (looked for {', '.join(str(c) for c in candidates)}; write one "
                      "with scripts/blender_export_camera.py or set `camera`)")


def _read_blender(path: Path, layout: Layout) -> _Raw:
    channels, header = _exr(path)
    layers = sorted({n[: -len("Depth.Z")].rstrip(".") for n in channels if n.endswith("Depth.Z")})
    if not layers:
        raise LayoutError(f"{path}: blender: no '<ViewLayer>.Depth.Z' channel (enable the Z pass; the file has "
                          f"{', '.join(sorted(channels)[:12])})")
    if layout.view_layer is not None:
        if layout.view_layer not in layers:
            raise LayoutError(f"{path}: blender: no view layer {layout.view_layer!r}; the file has {layers}")
        layer = layout.view_layer
    elif len(layers) > 1:
        raise LayoutError(f"{path}: blender: several view layers {layers}; set `view_layer`")
    else:
        layer = layers[0]
    pre = f"{layer}." if layer else ""
    depth_name = pre + "Depth.Z"
    normal_names = _pick(channels, [tuple(pre + f"Normal.{c}" for c in "XYZ")], path, "normal", required=False)
    albedo_names = _pick(channels, [tuple(pre + f"DiffCol.{c}" for c in "RGB")], path, "albedo", required=False)
    cam_path, cam = _blender_camera(path, layout)
    try:
        k = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
        size = (int(cam["height"]), int(cam["width"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise LayoutError(f"{cam_path}: camera JSON lacks {exc} (schema: docs/gbuffers.md)") from exc
    depth = channels[depth_name].astype(np.float64)
    if depth.shape != size:
        raise LayoutError(f"{path}: the EXR is {depth.shape[1]}x{depth.shape[0]} but {cam_path} describes a "
                          f"{size[1]}x{size[0]} camera")
    pose = None
    frames = cam.get("frames") or {}
    number = _frame_number(path)
    key = str(number) if number is not None else None
    if key in frames:
        pose = _pose_cv(frames[key])
    elif len(frames) == 1:
        pose = _pose_cv(next(iter(frames.values())))
    elif normal_names is not None and (layout.normal_frame or "world") == "world":
        raise LayoutError(f"{path}: frame {number}: {cam_path} has no pose for it (its frames: "
                          f"{', '.join(list(frames)[:8]) or 'none'}), and world-space normals need one")
    return _Raw(f"{path}", depth, "z", None if normal_names is None else _stack(channels, normal_names), "world", "signed",
                k=k, k_source=f"{cam_path.name}", world_from_view=pose,
                albedo=None if albedo_names is None else _stack(channels, albedo_names), half_depth=_half(channels, depth_name))


_DEPTH_NAMES = [("Z",), ("depth",), ("Depth",), ("depth.Z",), ("Depth.Z",), ("D",)]
_NORMAL_NAMES = [("N.x", "N.y", "N.z"), ("N.X", "N.Y", "N.Z"), ("normal.x", "normal.y", "normal.z"),
                 ("Normal.X", "Normal.Y", "Normal.Z"), ("normal.R", "normal.G", "normal.B"), ("N.R", "N.G", "N.B")]


def _read_opengl(path: Path, layout: Layout) -> _Raw:
    channels, header = _exr(path)
    names = _pick(channels, _DEPTH_NAMES, path, "depth")
    normal = _pick(channels, _NORMAL_NAMES, path, "normal", required=False)
    k = _header_matrix(header, "torchocc.intrinsics", (3, 3))
    return _Raw(str(path), channels[names[0]].astype(np.float64), "z", None if normal is None else _stack(channels, normal),
                "view_opengl", "signed", k=k, k_source="header 'torchocc.intrinsics'" if k is not None else
                "no intrinsics header", half_depth=_half(channels, names[0]))


def _image(path: Path, what: str) -> tuple[np.ndarray, bool]:
    """``((C,H,W) float64, integer-valued)`` of an EXR or PNG image."""
    if path.suffix.lower() == ".exr":
        channels, _ = _exr(path)
        for names in [("Z",), ("depth",), ("Y",)] + _RGB + [("R",)]:
            if all(n in channels for n in names):
                return _stack(channels, names), False
        first = sorted(channels)[0]
        return channels[first].astype(np.float64)[None], False
    if path.suffix.lower() == ".png":
        try:
            from PIL import Image
        except ImportError as exc:
            raise LayoutError(f"{path}: reading PNG {what} needs Pillow (pip install pillow)") from exc
        with Image.open(path) as im:
            a = np.asarray(im)
        a = a.astype(np.float64)
        return (a[None] if a.ndim == 2 else np.moveaxis(a[..., :3], -1, 0)), True
    raise LayoutError(f"{path}: {what}: expected an .exr or .png image")


def _nerf_json(path: Path, layout: Layout) -> Path:
    if path.suffix.lower() == ".json":
        return path
    if layout.camera:
        return Path(layout.camera)
    for folder in (path.parent, path.parent.parent, path.parent.parent.parent):
        if (folder / "transforms.json").is_file():
            return folder / "transforms.json"
    raise LayoutError(f"{path}: nerf: no transforms.json beside it or up to two folders above; set `camera`")


def _read_nerf(path: Path, layout: Layout, frame: Optional[int] = None) -> _Raw:
    json_path = _nerf_json(path, layout)
    try:
        meta = json.loads(json_path.read_text())
        frames = meta["frames"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LayoutError(f"{json_path}: not a readable transforms.json with 'frames' ({exc})") from exc
    root = json_path.parent
    if path.suffix.lower() == ".json":
        if frame is None:
            raise LayoutError(f"{json_path}: name a frame (read_gbuffer(..., frame=i)) or a depth image of one")
        if not 0 <= frame < len(frames):
            raise LayoutError(f"{json_path}: frame {frame} out of range (it has {len(frames)})")
        index = frame
    else:
        target = path.resolve()
        matches = [i for i, f in enumerate(frames) if "depth_file_path" in f and (root / f["depth_file_path"]).resolve() == target]
        if not matches:
            raise LayoutError(f"{path}: no frame of {json_path} has it as its depth_file_path")
        index = matches[0]
    fr = frames[index]
    source = f"{json_path} frame {index}"
    if "depth_file_path" not in fr:
        raise LayoutError(f"{source}: no 'depth_file_path'")
    depth, integer = _image(root / fr["depth_file_path"], "depth")
    depth = depth[0]
    if integer:
        scale = layout.depth_scale if layout.depth_scale is not None else meta.get("depth_unit_scale_factor")
        if scale is None:
            raise LayoutError(f"{root / fr['depth_file_path']}: an integer depth image needs a scale: set `depth_scale` "
                              "(world units per stored unit) or 'depth_unit_scale_factor' in transforms.json")
        depth = depth * float(scale)
    h, w = depth.shape

    def get(key):
        return fr.get(key, meta.get(key))

    if get("fl_x") is not None:
        fx = float(get("fl_x"))
        fy = float(get("fl_y") if get("fl_y") is not None else fx)
        # transforms.json puts pixel centres at j + 0.5 (instant-ngp, nerfstudio); torchocc at j
        cx = float(get("cx") if get("cx") is not None else w / 2.0) - 0.5
        cy = float(get("cy") if get("cy") is not None else h / 2.0) - 0.5
        k, k_source = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), f"{json_path.name} fl_x/fl_y/cx/cy"
    elif get("camera_angle_x") is not None:
        k = k_from_fov(math.degrees(float(get("camera_angle_x"))), "x", w, h)
        if get("camera_angle_y") is not None:
            k[1, 1] = (h / 2.0) / math.tan(float(get("camera_angle_y")) / 2.0)
        k_source = f"{json_path.name} camera_angle_x"
    else:
        k, k_source = None, f"{json_path.name} has neither fl_x nor camera_angle_x"
    try:
        c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0, 0, 0, 1.0]])
        pose = _pose_cv(c2w)  # OpenGL camera-to-world -> OpenCV
    except (KeyError, ValueError) as exc:
        raise LayoutError(f"{source}: no usable 'transform_matrix' ({exc})") from exc
    normal, frame_name, encoding = None, "world", "signed"
    if "normal_file_path" in fr:
        if layout.normal_frame is None:
            raise LayoutError(f"{source}: the normal images' frame is not stated: set `normal_frame` (world, "
                              "view_opengl or view_opencv) in the input options")
        normal, integer = _image(root / fr["normal_file_path"], "normals")
        if integer:  # 8- or 16-bit PNG: unit-encoded
            normal = normal / (65535.0 if normal.max() > 255 else 255.0)
            encoding = "unit"
        frame_name = layout.normal_frame
    return _Raw(source, depth, "z", normal, frame_name, encoding, k=k, k_source=k_source, world_from_view=pose)


_READERS = {"torchocc": _read_torchocc, "vray": _read_vray, "blender": _read_blender, "opengl": _read_opengl}


def read_raw(path, layout="torchocc", frame: Optional[int] = None) -> _Raw:
    layout = Layout.of(layout)
    path = Path(path)
    if not path.is_file():
        if path.suffix.lower() == ".exr":
            from ..io import EXRError

            raise EXRError(f"{path}: no such file")
        raise LayoutError(f"{path}: no such file")
    if layout.layout == "nerf":
        return _read_nerf(path, layout, frame)
    return _READERS[layout.layout](path, layout)


def read_frame(path, layout="torchocc", *, frame: Optional[int] = None, dtype=torch.float32, device=None,
               checks: Optional[bool] = None) -> GBuffer:
    """Read one frame in ``layout`` (a name, a mapping of input options or a :class:`Layout`) into
    a batch-1 :class:`~torchocc.GBuffer`, running the consistency checks unless ``checks=False`` (or
    the layout's ``checks: false``). ``path`` names any pass file of the frame (nerf: a depth
    image, or the transforms.json with ``frame``)."""
    layout = Layout.of(layout)
    raw = read_raw(path, layout, frame)
    g = convert(raw, layout, dtype=torch.float64)
    if layout.checks if checks is None else checks:
        check_gbuffer(raw, layout, g)
    return g.to(dtype=dtype, device=device) if device is not None else g.to(dtype)


def read_source(source: str, layout) -> GBuffer:
    """Read a source of :func:`frame_files` (``json#index`` for nerf)."""
    if "#" in source and source.rsplit("#", 1)[0].lower().endswith(".json"):
        path, index = source.rsplit("#", 1)
        return read_frame(path, layout, frame=int(index))
    return read_frame(source, layout)


def read_gbuffer(path, *, dtype: torch.dtype = torch.float32, device=None, layout=None, checks: Optional[bool] = None,
                 frame: Optional[int] = None) -> GBuffer:
    """Read a G-buffer into a batch-1 :class:`~torchocc.GBuffer` (also ``torchocc.read_gbuffer``).

    Without ``layout``: a torchocc EXR (:func:`torchocc.io.write_gbuffer`), as it is unless
    ``checks=True``. With ``layout`` (a name of ``torchocc.options.LAYOUTS``, a mapping of input
    options or a :class:`Layout`): the files of one frame in that renderer's convention, converted
    and checked (docs/gbuffers.md) unless ``checks=False``; ``path`` names any pass file of the
    frame (nerf: a depth image, or the transforms.json with ``frame``).
    """
    if layout is None:
        return read_frame(path, Layout(), frame=frame, dtype=dtype, device=device, checks=bool(checks))
    return read_frame(path, layout, frame=frame, dtype=dtype, device=device, checks=checks)
