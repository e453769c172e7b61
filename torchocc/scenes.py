"""Procedural test scenes, rendered headless with pyrender on EGL into exact G-buffers.

``render(name, width, height, frame=0)`` returns ``(GBuffer, SceneGeometry)``: the G-buffer in
the conventions of docs/conventions.md and the same triangles in world space for a ray tracer.

How the G-buffer is made (pyrender by default renders into RGBA8 buffers with 4x MSAA, which would
quantise and blend the values; both are replaced):

* MSAA is disabled and the colour buffer is RGBA32F, so every value is the pixel centre's.
* A custom shader (``shaders/gbuffer.*``), swapped in through pyrender's shader cache, writes
  the view-space normal and the view-space z in one float pass and (albedo, roughness) in a
  second pass. Depth therefore comes straight from the interpolated view-space position in
  float32, not from the 24-bit depth buffer.
* A third pass keeps only back-facing fragments: the nearest back face along each pixel ray,
  which for the closed, outward-wound objects of these scenes is where the ray leaves the first
  object it enters (``GBuffer.back_depth``; 0 where the first surface has no back, e.g. the floor).
* Faceted objects (planes, boxes, stairs) carry their face normals; spheres and scanned meshes
  carry smooth vertex normals. Normals are oriented toward the camera.

World space is y-up (OpenGL). pyrender is pinned at 0.1.45 because this reaches into
``OffscreenRenderer._renderer`` internals.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .camera import gl_from_cv, intrinsics_from_fov
from .gbuffer import GBuffer

__all__ = ["SceneGeometry", "CameraPath", "names", "procedural_names", "mesh_dir", "render", "geometry", "render_filtered",
           "FILTERS"]


def _require(module: str, extra: str):
    try:
        return __import__(module)
    except ImportError as exc:
        raise ImportError(
            f"torchocc.scenes needs {module}: install the '{extra}' extra (pip install 'torchocc[{extra}]')"
        ) from exc


@dataclass(frozen=True)
class SceneGeometry:
    """A scene's triangles in world space (y-up), exactly as rendered.

    Attributes:
        vertices: ``(V,3)`` float64 world positions.
        faces: ``(F,3)`` int64 vertex indices.
        face_albedo: ``(F,3)`` float32 linear albedo per face.
        face_roughness: ``(F,)`` float32 perceptual roughness per face.
        face_object: ``(F,)`` int32 index of the object each face belongs to.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_albedo: np.ndarray
    face_roughness: np.ndarray
    face_object: np.ndarray
    name: str = ""

    @property
    def triangles(self) -> np.ndarray:
        """``(F,3,3)`` corner positions."""
        return self.vertices[self.faces]

    def face_normals(self) -> np.ndarray:
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def with_albedo(self, albedo) -> "SceneGeometry":
        """The same geometry with one albedo (scalar or RGB) on every face."""
        a = np.broadcast_to(np.asarray(albedo, dtype=np.float32), (len(self.faces), 3)).copy()
        return SceneGeometry(self.vertices, self.faces, a, self.face_roughness, self.face_object, self.name)


@dataclass(frozen=True)
class CameraPath:
    """A look-at camera orbiting ``target``; angles in degrees, oscillating with the frame index."""

    target: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float
    yfov_deg: float = 60.0
    azimuth_swing: float = 12.0  # degrees of azimuth swing over the path
    elevation_swing: float = 3.0
    period: int = 64  # frames per full azimuth oscillation

    def pose(self, frame: int) -> np.ndarray:
        """OpenGL camera-to-world pose (4x4) at ``frame``."""
        az = math.radians(self.azimuth + self.azimuth_swing * math.sin(2 * math.pi * frame / self.period))
        el = math.radians(self.elevation + self.elevation_swing * math.sin(2 * math.pi * frame / (0.75 * self.period)))
        t = np.asarray(self.target, dtype=np.float64)
        eye = t + self.distance * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        return _look_at(eye, t)


def _look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, true_up, -forward, eye
    return pose


@dataclass
class _Object:
    mesh: object  # trimesh.Trimesh in world space
    albedo: tuple[float, float, float]
    roughness: float
    smooth: bool = False


@dataclass
class _SceneDef:
    objects: list[_Object]
    camera: CameraPath
    description: str = ""
    extra: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- building blocks
def _box(extents, center, rotation_y_deg: float = 0.0):
    trimesh = _require("trimesh", "render")
    m = trimesh.creation.box(extents=extents)
    if rotation_y_deg:
        m.apply_transform(trimesh.transformations.rotation_matrix(math.radians(rotation_y_deg), [0, 1, 0]))
    m.apply_translation(center)
    return m


def _floor(size: float = 40.0, y: float = 0.0):
    trimesh = _require("trimesh", "render")
    h = size / 2
    v = np.array([[-h, y, -h], [h, y, -h], [h, y, h], [-h, y, h]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 3, 2]])
    return trimesh.Trimesh(v, f, process=False)


def _sphere(radius: float, center, subdivisions: int = 4):
    trimesh = _require("trimesh", "render")
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m


def _scene_plane() -> _SceneDef:
    # An open plane filling the view, seen obliquely: every pixel's visibility is exactly 1.
    floor = _floor(200.0)
    cam = CameraPath(target=(0.0, 0.0, 0.0), distance=4.0, azimuth=20.0, elevation=55.0, azimuth_swing=15.0)
    return _SceneDef([_Object(floor, (0.6, 0.6, 0.6), 0.5)], cam, "open tilted plane (AO = 1)")


def _scene_corner() -> _SceneDef:
    # Floor and two walls meeting at 90 degrees (a room corner), thick walls.
    objs = [
        _Object(_floor(20.0), (0.7, 0.7, 0.7), 0.6),
        _Object(_box((6.0, 3.0, 0.2), (1.0, 1.5, -2.1)), (0.8, 0.5, 0.4), 0.4),
        _Object(_box((0.2, 3.0, 6.0), (-2.1, 1.5, 1.0)), (0.4, 0.6, 0.8), 0.3),
    ]
    cam = CameraPath(target=(-1.0, 0.6, -1.0), distance=4.2, azimuth=45.0, elevation=28.0)
    return _SceneDef(objs, cam, "90-degree room corner")


def _scene_spheres() -> _SceneDef:
    objs = [_Object(_floor(30.0), (0.75, 0.75, 0.75), 0.7)]
    spec = [
        (0.6, (0.0, 0.6, 0.0), (0.9, 0.3, 0.2), 0.2),
        (0.35, (1.1, 0.35, 0.4), (0.2, 0.7, 0.3), 0.5),
        (0.45, (-1.0, 0.45, 0.5), (0.2, 0.3, 0.9), 0.8),
        (0.25, (0.4, 0.25, 1.1), (0.9, 0.9, 0.2), 0.1),
    ]
    for r, c, a, rough in spec:
        objs.append(_Object(_sphere(r, c), a, rough, smooth=True))
    cam = CameraPath(target=(0.0, 0.35, 0.3), distance=4.0, azimuth=25.0, elevation=30.0)
    return _SceneDef(objs, cam, "spheres resting on a floor")


def _scene_pillars() -> _SceneDef:
    # A slab on thin pillars: the heightfield sees the pillars as infinitely thick walls.
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6), _Object(_box((2.4, 0.12, 1.6), (0.0, 1.0, 0.0)), (0.6, 0.5, 0.4), 0.4)]
    for x in (-1.0, -0.33, 0.33, 1.0):
        for z in (-0.65, 0.65):
            objs.append(_Object(_box((0.07, 0.94, 0.07), (x, 0.47, z)), (0.8, 0.8, 0.8), 0.3))
    cam = CameraPath(target=(0.0, 0.45, 0.0), distance=3.4, azimuth=30.0, elevation=17.0)
    return _SceneDef(objs, cam, "thin pillars under a slab (heightfield assumption fails)")


def _scene_stairs() -> _SceneDef:
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6)]
    steps, rise, run, width = 6, 0.2, 0.3, 2.0
    for i in range(steps):
        height = rise * (i + 1)
        objs.append(_Object(_box((width, height, run), (0.0, height / 2, -i * run)), (0.65, 0.6, 0.55), 0.5))
    objs.append(_Object(_box((0.15, 1.6, steps * run), (width / 2 + 0.075, 0.8, -(steps - 1) * run / 2)), (0.5, 0.55, 0.7), 0.4))
    cam = CameraPath(target=(0.0, 0.5, -0.7), distance=4.0, azimuth=-35.0, elevation=25.0)
    return _SceneDef(objs, cam, "stairs beside a wall")


def _scene_box() -> _SceneDef:
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6)]
    size, wall, height = 1.6, 0.08, 0.8
    h = size / 2
    color = (0.8, 0.6, 0.3)
    objs += [
        _Object(_box((size, wall, size), (0.0, wall / 2, 0.0)), color, 0.5),
        _Object(_box((size, height, wall), (0.0, height / 2, -h + wall / 2)), color, 0.5),
        _Object(_box((size, height, wall), (0.0, height / 2, h - wall / 2)), color, 0.5),
        _Object(_box((wall, height, size - 2 * wall), (-h + wall / 2, height / 2, 0.0)), color, 0.5),
        _Object(_box((wall, height, size - 2 * wall), (h - wall / 2, height / 2, 0.0)), color, 0.5),
    ]
    cam = CameraPath(target=(0.0, 0.25, 0.0), distance=2.8, azimuth=20.0, elevation=52.0)
    return _SceneDef(objs, cam, "open-topped box")


def _scene_table() -> _SceneDef:
    # A thin table top on thin legs over a floor, a thin shelf board below it: floating geometry
    # whose floor below is lit from the sides (the heightfield fills the space under the boards).
    wood, legs = (0.7, 0.5, 0.35), (0.75, 0.75, 0.75)
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6),
            _Object(_box((1.4, 0.04, 0.8), (0.0, 0.72, 0.0)), wood, 0.4),
            _Object(_box((1.2, 0.03, 0.6), (0.0, 0.3, 0.0)), wood, 0.4)]
    for x in (-0.65, 0.65):
        for z in (-0.35, 0.35):
            objs.append(_Object(_box((0.04, 0.70, 0.04), (x, 0.35, z)), legs, 0.3))
    cam = CameraPath(target=(0.0, 0.3, 0.0), distance=2.3, azimuth=35.0, elevation=24.0)
    return _SceneDef(objs, cam, "a thin table top and shelf on thin legs (floating geometry)")


def _scene_slats() -> _SceneDef:
    # Horizontal slats held in front of a wall with gaps between them (a louvre, a bench back):
    # light reaches the wall between and behind the slats.
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6),
            _Object(_box((4.0, 2.4, 0.2), (0.0, 1.2, -0.6)), (0.6, 0.65, 0.7), 0.5)]
    for i in range(6):
        objs.append(_Object(_box((2.2, 0.05, 0.14), (0.0, 0.35 + 0.24 * i, -0.15)), (0.8, 0.6, 0.4), 0.4))
    for x in (-1.12, 1.12):
        objs.append(_Object(_box((0.05, 1.7, 0.05), (x, 0.85, -0.15)), (0.8, 0.6, 0.4), 0.4))
    cam = CameraPath(target=(0.0, 0.9, -0.3), distance=3.0, azimuth=-30.0, elevation=12.0)
    return _SceneDef(objs, cam, "slats in front of a wall (thin occluders with gaps)")


def _scene_shelves() -> _SceneDef:
    # A wall of thin shelf boards (3 cm) seen nearly edge-on, with boxes standing on them: sparse
    # steps skip the boards and the box edges (the boards are a pixel or two tall on screen).
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6),
            _Object(_box((3.2, 2.4, 0.1), (0.0, 1.2, -0.45)), (0.65, 0.65, 0.62), 0.5)]
    wood = (0.72, 0.55, 0.38)
    for i, y in enumerate((0.45, 0.9, 1.35, 1.8)):
        objs.append(_Object(_box((2.6, 0.03, 0.36), (0.0, y, -0.22)), wood, 0.4))
        for j, (x, w, h, d) in enumerate(((-0.9, 0.3, 0.25, 0.25), (-0.3, 0.18, 0.32, 0.2), (0.35, 0.4, 0.2, 0.3),
                                          (0.95, 0.22, 0.28, 0.22))):
            x = x + 0.15 * ((i + j) % 3 - 1)
            objs.append(_Object(_box((w, h, d), (x, y + 0.015 + h / 2, -0.38 + d / 2)), (0.55 + 0.1 * (j % 2), 0.5, 0.45 + 0.1 * (i % 2)), 0.5))
    for x in (-1.3, 1.3):
        objs.append(_Object(_box((0.03, 2.0, 0.36), (x, 1.0, -0.22)), wood, 0.4))
    cam = CameraPath(target=(0.0, 1.1, -0.3), distance=2.9, azimuth=-38.0, elevation=9.0)
    return _SceneDef(objs, cam, "thin shelf boards seen nearly edge-on, with boxes on them")


_PROCEDURAL: dict[str, Callable[[], _SceneDef]] = {
    "plane": _scene_plane,
    "corner": _scene_corner,
    "spheres": _scene_spheres,
    "pillars": _scene_pillars,
    "stairs": _scene_stairs,
    "box": _scene_box,
    "table": _scene_table,
    "slats": _scene_slats,
    "shelves": _scene_shelves,
}

# Up axis of the shared test meshes whose files are not y-up (checked by rendering them).
_MESH_UP = {"nefertiti": "z"}
_MESH_ALBEDO = (0.7, 0.7, 0.7)


def mesh_dir() -> Path | None:
    """Folder of test meshes: ``$TORCHOCC_MESH_DIR``, else ``../shared/meshes`` beside the checkout."""
    env = os.environ.get("TORCHOCC_MESH_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parent.parent.parent / "shared" / "meshes")
    for c in candidates:
        if c.is_dir():
            return c
    return None


def _mesh_files() -> dict[str, Path]:
    d = mesh_dir()
    if d is None:
        return {}
    return {f"mesh:{p.stem}": p for p in sorted(d.glob("*.obj"))}


def procedural_names() -> list[str]:
    """The built-in procedural scenes (always available)."""
    return list(_PROCEDURAL)


def names() -> list[str]:
    """Every scene :func:`render` accepts: the procedural ones, then ``mesh:<stem>`` for each mesh found."""
    return procedural_names() + list(_mesh_files())


def _scene_mesh(path: Path) -> _SceneDef:
    trimesh = _require("trimesh", "render")
    m = trimesh.load(str(path), force="mesh")
    m = trimesh.Trimesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces), process=True)
    if m.volume < 0:  # wound inward: the back-face pass needs outward-facing triangles
        m.invert()
    if _MESH_UP.get(path.stem) == "z":
        m.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2)
    m.apply_scale(1.0 / float(np.max(hi - lo)))
    lo, _ = m.bounds
    m.apply_translation([0.0, -lo[1], 0.0])
    objs = [_Object(_floor(30.0), (0.7, 0.7, 0.7), 0.6), _Object(m, _MESH_ALBEDO, 0.4, smooth=True)]
    cam = CameraPath(target=(0.0, 0.4, 0.0), distance=1.7, azimuth=30.0, elevation=22.0)
    return _SceneDef(objs, cam, f"mesh {path.name} on a ground plane")


@lru_cache(maxsize=32)
def _definition(name: str) -> _SceneDef:
    if name in _PROCEDURAL:
        return _PROCEDURAL[name]()
    files = _mesh_files()
    if name in files:
        return _scene_mesh(files[name])
    raise KeyError(f"unknown scene {name!r}; available: {', '.join(names())}")


def camera_path(name: str) -> CameraPath:
    return _definition(name).camera


def geometry(name: str) -> SceneGeometry:
    """World-space triangles of a scene (what :func:`render` rasterises)."""
    d = _definition(name)
    verts, faces, alb, rough, obj = [], [], [], [], []
    offset = 0
    for i, o in enumerate(d.objects):
        v = np.asarray(o.mesh.vertices, dtype=np.float64)
        f = np.asarray(o.mesh.faces, dtype=np.int64)
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
        alb.append(np.tile(np.asarray(o.albedo, dtype=np.float32), (len(f), 1)))
        rough.append(np.full(len(f), o.roughness, dtype=np.float32))
        obj.append(np.full(len(f), i, dtype=np.int32))
    return SceneGeometry(
        np.concatenate(verts), np.concatenate(faces), np.concatenate(alb), np.concatenate(rough), np.concatenate(obj), name
    )


# ---------------------------------------------------------------------------- pyrender on EGL
class _Renderer:
    """One EGL offscreen renderer per size, with float buffers and the G-buffer shader."""

    _patched = False

    def __init__(self, width: int, height: int):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        pyrender = _require("pyrender", "render")
        self._patch_framebuffers()
        self.pyrender = pyrender
        self.width, self.height = width, height
        self.renderer = pyrender.OffscreenRenderer(width, height)
        shader_dir = str(Path(__file__).resolve().parent / "shaders")
        base = pyrender.shader_program.ShaderProgramCache

        class _GBufferCache(base):
            pass_name = "geometry"  # or "material", "back"

            def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
                if vertex_shader in ("mesh.vert", "flat.vert"):
                    d = dict(defines or {})
                    if self.pass_name == "material":
                        d["TORCHOCC_MATERIAL_PASS"] = 1
                    elif self.pass_name == "back":
                        d["TORCHOCC_BACK_PASS"] = 1
                    return super().get_program("gbuffer.vert", "gbuffer.frag", None, d)
                return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

        self.cache = _GBufferCache(shader_dir=shader_dir)

    @classmethod
    def _patch_framebuffers(cls) -> None:
        # RGBA32F colour renderbuffers and no MSAA, so depth, normals and
        # albedo are the pixel centre's exact float values. Applied once, process-wide.
        if cls._patched:
            return
        import pyrender.renderer as pr
        from OpenGL.GL import GL_RGBA, GL_RGBA32F

        storage, storage_ms = pr.glRenderbufferStorage, pr.glRenderbufferStorageMultisample

        def float_storage(target, fmt, w, h):
            return storage(target, GL_RGBA32F if fmt == GL_RGBA else fmt, w, h)

        def float_storage_no_msaa(target, samples, fmt, w, h):
            return storage_ms(target, 0, GL_RGBA32F if fmt == GL_RGBA else fmt, w, h)

        pr.glRenderbufferStorage = float_storage
        pr.glRenderbufferStorageMultisample = float_storage_no_msaa
        cls._patched = True

    def _read_float(self) -> np.ndarray:
        from OpenGL.GL import GL_FLOAT, GL_RGBA, glReadPixels

        buf = glReadPixels(0, 0, self.width, self.height, GL_RGBA, GL_FLOAT)
        img = np.frombuffer(buf, dtype=np.float32).reshape(self.height, self.width, 4)
        return np.flip(img, axis=0).copy()

    def render(self, scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        flags = self.pyrender.RenderFlags.FLAT | self.pyrender.RenderFlags.SKIP_CULL_FACES
        inner = self.renderer._renderer
        default = inner._program_cache
        inner._program_cache = self.cache
        images = []
        try:
            for name in ("geometry", "material", "back"):
                self.cache.pass_name = name
                self.renderer.render(scene, flags=flags)
                images.append(self._read_float())
        finally:
            inner._program_cache = default
        return tuple(images)


_RENDERERS: dict[tuple[int, int], _Renderer] = {}


def _renderer(width: int, height: int) -> _Renderer:
    key = (width, height)
    if key not in _RENDERERS:
        for old in list(_RENDERERS.values()):
            old.renderer.delete()
        _RENDERERS.clear()
        _RENDERERS[key] = _Renderer(width, height)
    return _RENDERERS[key]


@lru_cache(maxsize=8)
def _pyrender_scene(name: str):
    pyrender = _require("pyrender", "render")
    d = _definition(name)
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    for o in d.objects:
        mat = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[*o.albedo, 1.0], roughnessFactor=float(o.roughness), metallicFactor=0.0, doubleSided=True
        )
        scene.add(pyrender.Mesh.from_trimesh(o.mesh, material=mat, smooth=o.smooth))
    return scene


_GL_THREAD = None


def render(
    name: str,
    width: int = 320,
    height: int = 240,
    frame: int = 0,
    *,
    yfov_deg: float | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[GBuffer, SceneGeometry]:
    """Render scene ``name`` at ``frame`` of its camera path into a batch-1 G-buffer.

    Returns the G-buffer (depth, normals, albedo, roughness, intrinsics, ``world_from_view``) and
    the scene's world-space :class:`SceneGeometry`. Safe to call from any thread: an EGL context
    and pyrender's GPU buffers belong to one thread, so all rendering runs on a dedicated one.
    """
    global _GL_THREAD
    _require("pyrender", "render")
    if _GL_THREAD is None:
        import concurrent.futures

        _GL_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="torchocc-gl")
    return _GL_THREAD.submit(_render, name, width, height, frame, yfov_deg, dtype).result()


def _render(name, width, height, frame, yfov_deg, dtype):
    pyrender = _require("pyrender", "render")
    d = _definition(name)
    yfov = math.radians(yfov_deg if yfov_deg is not None else d.camera.yfov_deg)
    scene = _pyrender_scene(name)
    pose_gl = d.camera.pose(frame)
    cam = pyrender.PerspectiveCamera(yfov=yfov, aspectRatio=width / height, znear=0.01, zfar=1000.0)
    node = scene.add(cam, pose=pose_gl)
    try:
        geom, mat, back = _renderer(width, height).render(scene)
    finally:
        scene.remove_node(node)
    z = geom[..., 3]
    valid = z > 0
    # OpenGL camera frame (x right, y up, -z forward) -> OpenCV (x right, y down, z forward).
    n = geom[..., :3] * np.array([1.0, -1.0, -1.0], dtype=np.float32)
    n = np.where(valid[..., None], n, 0.0).astype(np.float32)
    depth = np.where(valid, z, 0.0).astype(np.float32)
    back_z = back[..., 3]
    back_depth = np.where(valid & (back_z > z), back_z, 0.0).astype(np.float32)
    k = intrinsics_from_fov(yfov, width, height, dtype=torch.float64)
    # Orient toward the camera (double-sided faces seen from behind carry the far side's normal).
    rays = np.stack(np.meshgrid((np.arange(width) - k[0, 2].item()) / k[0, 0].item(),
                                (np.arange(height) - k[1, 2].item()) / k[1, 1].item()), axis=-1)
    view = -np.concatenate([rays, np.ones((height, width, 1))], axis=-1)
    flip = (n * view).sum(-1, keepdims=True) < 0
    n = np.where(flip, -n, n).astype(np.float32)
    albedo = np.where(valid[..., None], mat[..., :3], 0.0).astype(np.float32)
    rough = np.where(valid, mat[..., 3], 0.0).astype(np.float32)
    pose_cv = gl_from_cv(torch.from_numpy(pose_gl))

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)

    gbuffer = GBuffer(
        depth=t(depth)[None, None],
        normal=t(n).permute(2, 0, 1)[None].contiguous(),
        intrinsics=k.to(dtype)[None],
        albedo=t(albedo).permute(2, 0, 1)[None].contiguous(),
        roughness=t(rough)[None, None],
        world_from_view=pose_cv.to(dtype)[None],
        back_depth=t(back_depth)[None, None],
    )
    return gbuffer, geometry(name)


# --------------------------------------------------------------- passes as renderers write them
FILTERS = ("box", "gaussian", "jitter")


def render_filtered(name: str, width: int, height: int, factor: int = 4, filter: str = "box", *, frame: int = 0,
                    bump_deg: float = 0.0, bump_period: float = 4.0, seed: int = 0) -> dict:
    """A frame's passes as a production renderer writes them: rendered at ``factor`` x ``factor``
    samples per pixel and filtered down to ``width x height``, for testing what the layout checks
    must accept (docs/gbuffers.md, "What is checked").

    ``filter``: ``"box"`` (the mean of the pixel's samples), ``"gaussian"`` (sigma 0.5 px, 3x3 px
    support: neighbouring pixels' samples mix in) or ``"jitter"`` (one sample per pixel at a random
    sub-pixel position, as a low-sample or adaptive render leaves it). The position pass averages
    every sample, background ones as 0 (V-Ray's convention); depth and normals average the samples
    on a surface (normals not renormalised), a pixel is background where fewer than half of its
    weight is on one. ``bump_deg`` tilts the shading normals by a checker of sine bumps of that
    amplitude and ``bump_period`` output pixels. Returns ``{"depth" (H,W), "normal" (3,H,W), "position" (3,H,W), "K", "pose"}``
    as float64 numpy arrays in torchocc's conventions (OpenCV view frame, view z, pixel centres at
    integers), ``pose`` the OpenCV camera-to-world matrix.
    """
    if filter not in FILTERS:
        raise ValueError(f"filter = {filter!r}: expected one of {FILTERS}")
    if factor < 1:
        raise ValueError(f"factor = {factor}: expected >= 1")
    from .camera import pixel_rays, scale_intrinsics

    g, _ = render(name, width * factor, height * factor, frame=frame, dtype=torch.float64)
    z = g.depth.double()
    surface = (z > 0).double()
    n = g.normal.double() * surface
    position = pixel_rays(g.intrinsics.double(), z.shape[-2], z.shape[-1]) * z * surface
    if bump_deg > 0:
        n = _bump(n, g.intrinsics.double(), math.radians(bump_deg), bump_period * factor) * surface
    if filter == "jitter":
        gen = np.random.default_rng(seed)
        di = torch.from_numpy(gen.integers(0, factor, (height, width)))
        dj = torch.from_numpy(gen.integers(0, factor, (height, width)))
        rows = (torch.arange(height).view(-1, 1) * factor + di).view(-1)
        cols = (torch.arange(width).view(1, -1) * factor + dj).view(-1)

        def pick(x):
            return x[0][:, rows, cols].view(x.shape[1], height, width)

        depth, normal, pos = pick(z)[0], pick(n), pick(position)
    else:
        if filter == "box":
            kernel = torch.ones(factor, factor, dtype=torch.float64)
            pad = 0
        else:  # a Gaussian of sigma 0.5 output pixel over the 3x3 output pixels around the pixel
            taps = torch.arange(3 * factor, dtype=torch.float64) - (3 * factor - 1) / 2.0
            w1 = torch.exp(-0.5 * (taps / (0.5 * factor)) ** 2)
            kernel = w1[:, None] * w1[None, :]
            pad = factor
        kernel = kernel / kernel.sum()

        def conv(x):
            c = x.shape[1]
            weight = kernel.expand(c, 1, *kernel.shape).contiguous()
            return torch.nn.functional.conv2d(x, weight, stride=factor, padding=pad, groups=c)[0]

        cover = conv(surface)[0]
        safe = cover.clamp_min(1e-12)
        keep = cover >= 0.5
        depth = torch.where(keep, conv(z * surface)[0] / safe, torch.zeros_like(cover))
        normal = torch.where(keep, conv(n) / safe, torch.zeros_like(n[0, :, ::factor, ::factor]))
        pos = conv(position)
    k = scale_intrinsics(g.intrinsics.double(), factor)[0]
    return {"depth": depth.numpy(), "normal": normal.numpy(), "position": pos.numpy(), "K": k.numpy(),
            "pose": g.world_from_view[0].double().numpy()}


def _bump(n: torch.Tensor, k: torch.Tensor, amplitude: float, period: float) -> torch.Tensor:
    """Normals tilted by ``amplitude`` radians along a checker of sine bumps of ``period`` pixels."""
    from .camera import pixel_rays

    _, _, h, w = n.shape
    jj = torch.arange(w, dtype=n.dtype).view(1, 1, 1, w)
    ii = torch.arange(h, dtype=n.dtype).view(1, 1, h, 1)
    a = amplitude * torch.sin(2 * math.pi * jj / period)
    b = amplitude * torch.sin(2 * math.pi * ii / period)
    ray = pixel_rays(k, h, w)
    t1 = torch.linalg.cross(n, ray, dim=1)
    t1 = t1 / t1.norm(dim=1, keepdim=True).clamp_min(1e-12)
    t2 = torch.linalg.cross(n, t1, dim=1)
    tilted = n * torch.cos(a) * torch.cos(b) + t1 * torch.sin(a) + t2 * torch.sin(b) * torch.cos(a)
    return tilted / tilted.norm(dim=1, keepdim=True).clamp_min(1e-12)
