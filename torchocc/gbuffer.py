"""``GBuffer``: the frozen, validated bundle of per-pixel inputs every stage consumes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from ._checks import (
    InputError,
    check_depth_values,
    check_device,
    check_finite,
    check_same,
    check_shape,
    check_tensor,
)
from .camera import batch_intrinsics

__all__ = ["GBuffer"]

_OPTIONAL = ("albedo", "roughness", "world_from_view", "back_depth")


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel inputs in the conventions of docs/conventions.md.

    Fields:
        depth: ``(B,1,H,W)`` view-space z > 0; 0 or +inf for background.
        normal: ``(B,3,H,W)`` view-space (OpenCV frame) normals facing the camera.
        intrinsics: ``(B,3,3)`` (a ``(3,3)`` matrix is broadcast to the batch).
        albedo: optional ``(B,3,H,W)`` linear albedo in [0,1].
        roughness: optional ``(B,1,H,W)`` perceptual roughness in [0,1] (GGX alpha = r**2).
        world_from_view: optional ``(B,4,4)`` camera-to-world pose (OpenCV frame).
        back_depth: optional ``(B,1,H,W)`` view-space z of the second surface along each pixel ray
            (a closed object's back face: the layer behind ``depth``); 0 or +inf where there is
            none. GTAO's bitmask model uses it as the back of each depth sample.

    Construction validates shapes, dtypes (floating point), devices, and the depth policy (NaN
    or negative depth raise); every error names the field, the expected and the actual value.
    """

    depth: torch.Tensor
    normal: torch.Tensor
    intrinsics: torch.Tensor
    albedo: Optional[torch.Tensor] = None
    roughness: Optional[torch.Tensor] = None
    world_from_view: Optional[torch.Tensor] = None
    back_depth: Optional[torch.Tensor] = None

    def __post_init__(self) -> None:
        depth = check_tensor(self.depth, "GBuffer.depth")
        sizes = check_shape(depth, ["B", "1", "H", "W"], "GBuffer.depth")
        device = depth.device
        normal = check_tensor(self.normal, "GBuffer.normal")
        check_same(sizes, check_shape(normal, ["B", "3", "H", "W"], "GBuffer.normal"), "GBuffer.normal", "depth")
        check_device(normal, device, "GBuffer.normal", "depth")
        k = check_tensor(self.intrinsics, "GBuffer.intrinsics")
        check_device(k, device, "GBuffer.intrinsics", "depth")
        k = batch_intrinsics(k, sizes["B"], "GBuffer.intrinsics")
        object.__setattr__(self, "intrinsics", k)
        check_finite(k, "GBuffer.intrinsics")
        if self.albedo is not None:
            a = check_tensor(self.albedo, "GBuffer.albedo")
            check_same(sizes, check_shape(a, ["B", "3", "H", "W"], "GBuffer.albedo"), "GBuffer.albedo", "depth")
            check_device(a, device, "GBuffer.albedo", "depth")
        if self.roughness is not None:
            r = check_tensor(self.roughness, "GBuffer.roughness")
            check_same(
                sizes, check_shape(r, ["B", "1", "H", "W"], "GBuffer.roughness"), "GBuffer.roughness", "depth"
            )
            check_device(r, device, "GBuffer.roughness", "depth")
        if self.world_from_view is not None:
            p = check_tensor(self.world_from_view, "GBuffer.world_from_view")
            if p.dim() == 2:
                p = p.unsqueeze(0)
            ps = check_shape(p, ["B", "4", "4"], "GBuffer.world_from_view")
            if ps["B"] == 1 and sizes["B"] != 1:
                p = p.expand(sizes["B"], 4, 4)
            elif ps["B"] != sizes["B"]:
                raise InputError(
                    f"GBuffer.world_from_view: batch size {ps['B']} does not match depth (B={sizes['B']})"
                )
            check_device(p, device, "GBuffer.world_from_view", "depth")
            check_finite(p, "GBuffer.world_from_view")
            object.__setattr__(self, "world_from_view", p)
        check_depth_values(depth, "GBuffer.depth")
        if self.back_depth is not None:
            d2 = check_tensor(self.back_depth, "GBuffer.back_depth")
            check_same(sizes, check_shape(d2, ["B", "1", "H", "W"], "GBuffer.back_depth"), "GBuffer.back_depth", "depth")
            check_device(d2, device, "GBuffer.back_depth", "depth")
            check_depth_values(d2, "GBuffer.back_depth")

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        return int(self.depth.shape[0])

    @property
    def height(self) -> int:
        return int(self.depth.shape[2])

    @property
    def width(self) -> int:
        return int(self.depth.shape[3])

    @property
    def device(self) -> torch.device:
        return self.depth.device

    @property
    def dtype(self) -> torch.dtype:
        return self.depth.dtype

    @property
    def has_albedo(self) -> bool:
        return self.albedo is not None

    @property
    def has_roughness(self) -> bool:
        return self.roughness is not None

    @property
    def has_pose(self) -> bool:
        return self.world_from_view is not None

    @property
    def has_back_depth(self) -> bool:
        return self.back_depth is not None

    # ------------------------------------------------------------------ transforms
    def _map(self, fn) -> "GBuffer":
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return GBuffer(**{k: (fn(v) if v is not None else None) for k, v in values.items()})

    def to(self, *args, **kwargs) -> "GBuffer":
        """Move/cast every tensor, like ``torch.Tensor.to``."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def __getitem__(self, index) -> "GBuffer":
        """Select batch elements (an int keeps the batch dimension)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return self._map(lambda t: t[index])

    def __len__(self) -> int:
        return self.batch_size

    def replace(self, **changes) -> "GBuffer":
        return dataclasses.replace(self, **changes)

    @staticmethod
    def stack(buffers: Sequence["GBuffer"]) -> "GBuffer":
        """Concatenate G-buffers along the batch dimension.

        Optional fields must be present in all or none of them.
        """
        if len(buffers) == 0:
            raise InputError("GBuffer.stack: expected at least one GBuffer")
        out = {}
        for f in dataclasses.fields(GBuffer):
            values = [getattr(g, f.name) for g in buffers]
            present = [v is not None for v in values]
            if all(present):
                out[f.name] = torch.cat(values, dim=0)
            elif any(present):
                missing = [i for i, p in enumerate(present) if not p]
                raise InputError(
                    f"GBuffer.stack: field '{f.name}' is missing in buffer(s) {missing} but present in others"
                )
            else:
                out[f.name] = None
        return GBuffer(**out)
