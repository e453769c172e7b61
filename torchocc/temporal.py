"""Temporal accumulation with reprojection (paper §6: 16 spatial x 6 temporal = 96 directions).

The previous frame's accumulated visibility is reprojected into the current frame through the
current depth, both poses and the intrinsics (kornia's ``transform_points`` and
``project_points``), sampled with ``kornia.geometry.transform.remap``, and blended by a running
average whose length is capped at ``max_frames``. kornia returns no validity mask for such
warps, so one is built here: the reprojected point must be in front
of the previous camera, inside its image, on a surface there, and at a consistent depth;
rejected pixels (disocclusions) restart their history instead of being smeared.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from ._checks import InputError
from .camera import reproject, valid_depth
from .options import PIPELINE_OPTIONS, defaults

_P = defaults(PIPELINE_OPTIONS)

__all__ = ["TemporalAccumulator", "reproject", "warp_previous"]  # reproject: torchocc.camera's


def warp_previous(prev_values, prev_depth, prev_world_from_view, prev_intrinsics, depth, intrinsics, world_from_view,
                  depth_tolerance: float = 0.02, padding_mode: str = "border"):
    """The previous frame's ``values (B,C,h,w)`` warped into the current frame, and where they are valid.

    A current pixel takes the previous frame's value where its surface point lands inside the
    previous image (within half a pixel of its border), in front of that camera, on a surface
    (previous depth > 0) and at the depth the previous frame saw there, within
    ``depth_tolerance`` relative (else it was hidden: a disocclusion). Values are read bilinearly,
    depths at the nearest texel. Returns ``(warped (B,C,H,W), valid (B,1,H,W), (u, v))`` with
    ``u, v`` the previous-image coordinates.
    """
    from kornia.geometry.transform import remap

    ph, pw = prev_depth.shape[-2:]
    u, v, z_pred, ok = reproject(depth, intrinsics, world_from_view, prev_world_from_view, prev_intrinsics, ph, pw)
    warped = remap(prev_values, u[:, 0], v[:, 0], mode="bilinear", padding_mode=padding_mode, align_corners=True)
    seen = remap(prev_depth, u[:, 0], v[:, 0], mode="nearest", padding_mode="zeros", align_corners=True)
    inside = (u >= -0.5) & (u <= pw - 0.5) & (v >= -0.5) & (v <= ph - 0.5)
    consistent = (seen - z_pred).abs() <= depth_tolerance * z_pred.abs()
    return warped, ok & inside & (seen > 0) & consistent, (u, v)


class TemporalAccumulator(nn.Module):
    """Stateful running average of per-pixel visibility across frames, with reprojection.

    State (buffers, so ``.to()`` moves it; ``reset()`` clears it): the accumulated
    ``history (B,C,H,W)``, its ``depth (B,1,H,W)``, ``pose (B,4,4)``, ``intrinsics (B,3,3)`` and
    per-pixel sample ``count (B,1,H,W)``. Each batch element is its own sequence.

    Args:
        max_frames: cap of the running average (24 = the paper's noise cycle).
        depth_tolerance: relative depth difference above which a reprojected sample is rejected.
        cut_translation: camera translation (scene units) between frames treated as a cut.
        cut_rotation_deg: camera rotation between frames treated as a cut.
    """

    def __init__(self, max_frames: int = _P["temporal_max_frames"],
                 depth_tolerance: float = _P["temporal_depth_tolerance"],
                 cut_translation: float = _P["temporal_cut_translation"],
                 cut_rotation_deg: float = _P["temporal_cut_rotation_deg"]) -> None:
        super().__init__()
        PIPELINE_OPTIONS["temporal_max_frames"].check(max_frames, "max_frames", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_depth_tolerance"].check(depth_tolerance, "depth_tolerance", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_cut_translation"].check(cut_translation, "cut_translation", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_cut_rotation_deg"].check(cut_rotation_deg, "cut_rotation_deg", "TemporalAccumulator: ")
        self.max_frames = max_frames
        self.depth_tolerance = depth_tolerance
        self.cut_translation = cut_translation
        self.cut_rotation_deg = cut_rotation_deg
        for name in self.STATE:
            self.register_buffer(name, None, persistent=False)

    STATE = ("history", "depth", "pose", "intrinsics", "count")  # the buffers that carry a sequence on

    @property
    def has_history(self) -> bool:
        return self.history is not None

    def lane_state(self, lane: int) -> dict:
        """Batch element ``lane``'s state, ``{buffer: (1,...) CPU tensor}`` (a checkpoint), or ``{}``
        without history."""
        if self.history is None:
            return {}
        return {name: getattr(self, name)[lane: lane + 1].detach().cpu().clone() for name in self.STATE}

    def load_lane_state(self, lane: int, batch: int, state: dict) -> None:
        """Put a :meth:`lane_state` back into batch element ``lane`` of a ``batch``-element history
        (the other elements, where there is no history of this shape yet, are empty: they restart)."""
        for name in self.STATE:
            value = state[name]
            current = getattr(self, name)
            if current is None or current.shape[0] != batch or current.shape[1:] != value.shape[1:]:
                if name == "pose":
                    current = torch.eye(4, dtype=value.dtype, device=value.device).expand(batch, 4, 4).clone()
                elif name == "intrinsics":
                    current = value.expand(batch, 3, 3).clone()
                else:
                    current = torch.zeros((batch,) + tuple(value.shape[1:]), dtype=value.dtype, device=value.device)
            current[lane: lane + 1] = value
            setattr(self, name, current)

    def reset(self) -> None:
        """Forget all history."""
        for name in self.STATE:
            setattr(self, name, None)

    def extra_repr(self) -> str:
        return f"max_frames={self.max_frames}, depth_tolerance={self.depth_tolerance}"

    def _cuts(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) bool: elements whose camera jumped since the last frame."""
        rel = torch.linalg.inv(self.pose) @ pose
        trans = rel[:, :3, 3].norm(dim=1)
        cos = ((rel[:, 0, 0] + rel[:, 1, 1] + rel[:, 2, 2] - 1) / 2).clamp(-1, 1)
        angle = torch.rad2deg(torch.acos(cos))
        return (trans > self.cut_translation) | (angle > self.cut_rotation_deg)

    def forward(
        self,
        values: torch.Tensor,
        depth: torch.Tensor,
        intrinsics: torch.Tensor,
        world_from_view: Optional[torch.Tensor],
        reset: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Blend ``values (B,C,H,W)`` into the history and return the accumulated values.

        ``reset`` (``(B,)`` bool, optional) restarts the history of chosen batch elements (a
        sequence whose previous frame was skipped, say).
        """
        if world_from_view is None:
            raise InputError("TemporalAccumulator: world_from_view (camera poses) is required for temporal filtering")
        b, c, h, w = values.shape
        k = intrinsics if intrinsics.dim() == 3 else intrinsics.unsqueeze(0).expand(b, 3, 3)
        pose = world_from_view.to(values.dtype)
        k = k.to(values.dtype)
        fresh = (
            self.history is None
            or self.history.shape != values.shape
            or self.history.device != values.device
        )
        if fresh:
            accumulated, count = values, torch.ones_like(depth, dtype=values.dtype)
        else:
            from kornia.geometry.transform import remap

            hist, ok, (u, v) = warp_previous(self.history, self.depth, self.pose, self.intrinsics, depth.to(values.dtype), k,
                                             pose, self.depth_tolerance)
            hist_count = remap(self.count, u[:, 0], v[:, 0], mode="nearest", padding_mode="zeros", align_corners=True)
            cut = self._cuts(pose)
            if reset is not None:
                cut = cut | reset.to(cut.device)
            ok = ok & ~cut.view(b, 1, 1, 1)
            count = torch.where(ok, (hist_count + 1).clamp(max=self.max_frames), torch.ones_like(hist_count))
            prev = torch.where(ok, hist, values)
            accumulated = prev + (values - prev) / count
        valid = valid_depth(depth)
        self.history = accumulated.detach()
        self.depth = torch.where(valid, depth, torch.zeros_like(depth)).to(values.dtype).detach()
        self.pose = pose.detach().clone()
        self.intrinsics = k.detach().clone()
        self.count = count.detach()
        return accumulated
