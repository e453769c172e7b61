"""A layout's conventions: the options that say what a frame's files hold (:class:`Layout`), what
a reader found in them (:class:`_Raw`) and the one conversion into torchocc's view z, OpenCV-frame
view normals and ``K`` (docs/gbuffers.md, "The conversions"). Every convention of the camera comes
from :mod:`torchocc.camera`."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional

import numpy as np
import torch

from .._checks import InputError
from ..camera import (
    OPENGL_FROM_OPENCV,
    field_of_view,
    intrinsics_from_field_of_view,
    normals_from_depth,
    pixel_rays,
)
from ..gbuffer import GBuffer
from ..options import INPUT_OPTIONS, LAYOUTS

__all__ = ["LayoutError", "Layout", "convert", "k_from_fov", "fov_of"]

# a Layout field's default is its option's (torchocc/options.py); None: the layout's own convention
_D = {name: option.default for name, option in INPUT_OPTIONS.items()}


class LayoutError(InputError):
    """A G-buffer that its layout cannot read, or that fails a consistency check."""


LayoutError.__module__ = "torchocc.layouts"  # its public name


@dataclass(frozen=True)
class Layout:
    """How to read a frame's files: the layout and any conventions that override its defaults
    (``None``: the layout's). Every field is declared in ``torchocc.options.INPUT_OPTIONS``."""

    layout: str = "torchocc"
    depth_kind: Optional[str] = None
    normal_frame: Optional[str] = None
    normal_encoding: Optional[str] = None
    position_frame: Optional[str] = None
    intrinsics: Optional[tuple] = None
    fov: Optional[float] = None
    fov_axis: str = _D["fov_axis"]
    near: Optional[float] = None
    far: Optional[float] = None
    depth_scale: Optional[float] = None
    max_depth: float = _D["max_depth"]
    camera: Optional[str] = None
    view_layer: Optional[str] = None
    checks: bool = _D["checks"]

    def __post_init__(self) -> None:
        for f in fields(self):
            INPUT_OPTIONS[f.name].check(getattr(self, f.name), f.name, "Layout: ")
        if self.intrinsics is not None:
            object.__setattr__(self, "intrinsics", tuple(tuple(float(x) for x in row) for row in self.intrinsics))

    @classmethod
    def of(cls, layout) -> "Layout":
        """A :class:`Layout` from a layout name, a mapping of options or a layout."""
        if isinstance(layout, Layout):
            return layout
        if isinstance(layout, str):
            return cls(layout=layout)
        if isinstance(layout, dict):
            unknown = [k for k in layout if k not in INPUT_OPTIONS]
            if unknown:
                raise InputError(f"Layout: unknown option(s) {unknown}; expected {', '.join(INPUT_OPTIONS)}")
            return cls(**layout)
        raise InputError(f"layout = {layout!r}: expected one of {LAYOUTS}, a mapping of input options or a Layout")

    def options(self) -> dict:
        """The fields that differ from their defaults."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}


@dataclass
class _Raw:
    """What a frame's files hold, before any conversion (arrays are float64 numpy)."""

    source: str  # the file (and frame) named by every message
    depth: np.ndarray  # (H,W), or (3,H,W) for a position pass
    depth_kind: str
    normal: Optional[np.ndarray]  # (3,H,W) or None
    normal_frame: str
    normal_encoding: str
    position_frame: str = "view_opengl"
    k: Optional[np.ndarray] = None  # 3x3, torchocc's pixel convention
    k_source: str = ""
    world_from_view: Optional[np.ndarray] = None  # 4x4 OpenCV camera-to-world
    albedo: Optional[np.ndarray] = None
    roughness: Optional[np.ndarray] = None
    back_depth: Optional[np.ndarray] = None
    half_depth: bool = False  # the depth was stored as half floats (65504 = background)
    near: Optional[float] = None
    far: Optional[float] = None

    @property
    def size(self) -> tuple:
        return self.depth.shape[-2:]


# ------------------------------------------------------------------------------- conversion
_GL = OPENGL_FROM_OPENCV.numpy()  # OpenGL camera frame <-> OpenCV (y and z negated): torchocc.camera's


def _position_cv(raw: _Raw, frame: str) -> np.ndarray:
    """The position pass ``(3,H,W)`` in the OpenCV view frame (``frame``: the pass's own)."""
    return np.einsum("ij,jhw->ihw", _GL, raw.depth) if frame == "view_opengl" else raw.depth


def k_from_fov(fov_deg: float, axis: str, width: int, height: int) -> np.ndarray:
    """Square-pixel intrinsics with a centred principal point and a field of view along ``axis``
    (numpy; :func:`torchocc.camera.intrinsics_from_field_of_view`)."""
    return intrinsics_from_field_of_view(fov_deg, width, height, axis).numpy()


def fov_of(k: np.ndarray, axis: str, width: int, height: int) -> float:
    """The field of view (degrees) of ``K`` along ``axis`` (:func:`torchocc.camera.field_of_view`)."""
    return field_of_view(k, width, height, axis)


def _intrinsics(raw: _Raw, layout: Layout) -> np.ndarray:
    h, w = raw.size
    if layout.intrinsics is not None:
        return np.asarray(layout.intrinsics, dtype=np.float64)
    if layout.fov is not None:
        return k_from_fov(layout.fov, layout.fov_axis, w, h)
    if raw.k is None:
        raise LayoutError(f"{raw.source}: no camera intrinsics in the files ({raw.k_source or 'nothing found'}); "
                          "give `fov` (degrees, with `fov_axis`) or `intrinsics` in the input options")
    return raw.k


def _view_z(raw: _Raw, layout: Layout, k: np.ndarray) -> np.ndarray:
    """View z of every pixel as the files give it, before background is set aside (NaN and
    negative values kept: the checks count them)."""
    kind = layout.depth_kind or raw.depth_kind
    h, w = raw.size
    with np.errstate(invalid="ignore", divide="ignore"):
        if kind == "position":
            if raw.depth.ndim != 3:
                raise LayoutError(f"{raw.source}: depth_kind 'position' needs a 3-channel position pass")
            z = _position_cv(raw, layout.position_frame or raw.position_frame)[2].copy()
        else:
            d = raw.depth if raw.depth.ndim == 2 else raw.depth[0]
            if kind == "z":
                z = d.copy()
            elif kind == "ray_distance":
                rays = pixel_rays(torch.from_numpy(k)[None], h, w)[0].numpy()  # (3,H,W), unit z
                z = d / np.sqrt((rays * rays).sum(0))
            else:  # ndc: an OpenGL depth buffer in [0,1]
                near = layout.near if layout.near is not None else raw.near
                far = layout.far if layout.far is not None else raw.far
                if near is None or far is None:
                    raise LayoutError(f"{raw.source}: an NDC depth buffer needs `near` and `far` in the input options")
                ndc = 2.0 * d - 1.0
                z = 2.0 * near * far / ((far + near) - ndc * (far - near))
                z = np.where(d >= 1.0, 0.0, z)
    return z


def convert(raw: _Raw, layout: Layout, dtype=torch.float32, device=None, **overrides) -> GBuffer:
    """The GBuffer that ``raw`` holds under ``layout`` (``overrides`` replace layout fields: the
    checks use them to try other conventions)."""
    if overrides:
        layout = replace(layout, **overrides)
    k = _intrinsics(raw, layout)
    h, w = raw.size
    with np.errstate(invalid="ignore", divide="ignore"):
        z = _view_z(raw, layout, k)
        # 0, +inf and beyond max_depth (65504 in half) are background; NaN and negative depths stay,
        # for the checks (and the GBuffer) to refuse
        background = (z == 0) | np.isposinf(z) | (np.isfinite(z) & (z >= layout.max_depth))
        if raw.half_depth:
            background |= np.isfinite(z) & (z >= 65504.0)
        z = np.where(background, 0.0, z)
    normal = None if raw.normal is None else raw.normal.astype(np.float64)
    if raw.normal is not None:
        if (layout.normal_encoding or raw.normal_encoding) == "unit":
            normal = normal * 2.0 - 1.0
        frame = layout.normal_frame or raw.normal_frame
        if frame == "view_opengl":
            normal = np.einsum("ij,jhw->ihw", _GL, normal)
        elif frame == "world":
            if raw.world_from_view is None:
                raise LayoutError(f"{raw.source}: world-space normals need the camera pose, and the files give none")
            rotation = raw.world_from_view[:3, :3]
            normal = np.einsum("ji,jhw->ihw", rotation, normal)  # R^T n: world -> view
        normal = np.where(background[None], 0.0, normal)  # non-finite normals on a surface stay (the checks count them)

    def t(a):
        return None if a is None else torch.from_numpy(np.ascontiguousarray(a)).to(dtype=dtype, device=device)[None]

    back = None if raw.back_depth is None else np.where(np.isfinite(raw.back_depth) & (raw.back_depth > 0),
                                                         raw.back_depth, 0.0)
    if normal is None:  # no normal pass: the normals of the depth
        normal_t = normals_from_depth(t(z[None]).double(), torch.from_numpy(k)[None]).to(dtype=dtype, device=device)
    else:
        normal_t = t(normal)
    try:
        return GBuffer(depth=t(z[None]), normal=normal_t, intrinsics=t(k), albedo=t(raw.albedo),
                       roughness=t(raw.roughness), world_from_view=t(raw.world_from_view), back_depth=t(back))
    except ValueError as exc:
        raise LayoutError(f"{raw.source}: {exc}") from exc
