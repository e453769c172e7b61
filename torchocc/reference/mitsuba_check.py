"""Independent cross-check of the Embree reference with Mitsuba 3 (optional ``mitsuba`` extra).

Mitsuba's ``path`` integrator under a ``constant`` emitter of radiance 1 with diffuse BSDFs
renders ``albedo * AO`` (unbounded radius) at ``max_depth=2`` and the multi-bounce radiance
``albedo * V_multi`` at ``max_depth=-1``. Mitsuba integrates over each
pixel's area (box filter), torchocc's references sample the pixel centre, so comparisons are
made on pixels away from silhouettes and on block means.

The llvm variant needs LLVM >= 16 at run time: Debian's ``libllvm19`` and
``DRJIT_LIBLLVM_PATH`` pointing at it (set here when the file exists); ``scalar_rgb`` works
without it.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["mitsuba_available", "mitsuba_render"]

_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM-19.so"


def _import_mitsuba(variant: str | None):
    if "DRJIT_LIBLLVM_PATH" not in os.environ and os.path.exists(_LLVM):
        os.environ["DRJIT_LIBLLVM_PATH"] = _LLVM
    try:
        import mitsuba as mi
    except ImportError as exc:
        raise ImportError("the Mitsuba cross-check needs mitsuba: install the 'mitsuba' extra") from exc
    for v in ([variant] if variant else ["llvm_ad_rgb", "scalar_rgb"]):
        try:
            mi.set_variant(v)
            return mi
        except Exception:  # variant missing or its backend (LLVM) unusable
            continue
    raise ImportError(f"no usable Mitsuba variant among {variant or 'llvm_ad_rgb, scalar_rgb'}")


def mitsuba_available() -> bool:
    try:
        _import_mitsuba(None)
        return True
    except ImportError:
        return False


def mitsuba_render(geometry, gbuffer, *, spp: int = 256, max_depth: int = 2, seed: int = 0, variant: str | None = None):
    """Render the G-buffer's view of ``geometry`` with Mitsuba: ``(1,3,H,W)`` float32 radiance."""
    mi = _import_mitsuba(variant)
    import trimesh

    if gbuffer.batch_size != 1 or gbuffer.world_from_view is None:
        raise ValueError("mitsuba_render: expects a batch-1 GBuffer with world_from_view")
    k = gbuffer.intrinsics[0].double()
    h, w = gbuffer.height, gbuffer.width
    if abs(float(k[0, 0] - k[1, 1])) > 1e-6 * float(k[0, 0]) or abs(float(k[0, 2]) - (w / 2 - 0.5)) > 1e-6:
        raise ValueError("mitsuba_render: only square pixels with a centred principal point are supported")
    yfov = math.degrees(2 * math.atan((h / 2) / float(k[1, 1])))
    pose = gbuffer.world_from_view[0].double().numpy()
    eye, forward, down = pose[:3, 3], pose[:3, 2], pose[:3, 1]
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth)},
        "emitter": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "sensor": {
            "type": "perspective",
            "fov_axis": "y",
            "fov": yfov,
            "near_clip": 1e-3,
            "far_clip": 1e4,
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[float(v) for v in eye], target=[float(v) for v in eye + forward], up=[float(v) for v in -down]
            ),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
        },
    }
    with tempfile.TemporaryDirectory() as tmp:
        for obj in np.unique(geometry.face_object):
            faces = geometry.faces[geometry.face_object == obj]
            mesh = trimesh.Trimesh(geometry.vertices, faces, process=False)
            mesh.remove_unreferenced_vertices()
            path = Path(tmp) / f"obj{obj}.ply"
            mesh.export(path)
            albedo = geometry.face_albedo[geometry.face_object == obj][0]
            scene[f"obj{obj}"] = {
                "type": "ply",
                "filename": str(path),
                "face_normals": True,
                "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [float(a) for a in albedo]}}},
            }
        image = mi.render(mi.load_dict(scene), spp=int(spp), seed=int(seed))
    arr = np.array(image, dtype=np.float32)[..., :3]
    return torch.from_numpy(arr).permute(2, 0, 1)[None].contiguous()
