"""Temporal accumulation with reprojection (paper §6: 16 spatial x 6 temporal = 96 directions).

The previous frame's accumulated visibility is reprojected into the current frame through the
current depth, both poses and the intrinsics (kornia's ``transform_points`` and
``project_points``, :func:`torchocc.camera.reproject`) and blended by a running average whose
length is capped at ``max_frames``. The history is read at the four texels around the reprojected
point with bilinear weights, and a texel counts only where its stored depth is the depth the point
should have there, so that a read beside a depth edge takes the point's own surface and never
blends in the one across the edge (docs/gtao.md, "Temporal accumulation"). Where no texel passes
(the point was hidden, out of view or behind the camera: a disocclusion) the history restarts
instead of being smeared.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from ._checks import InputError
from ._scan import one_sided_differences
from .camera import reproject, valid_depth
from .options import PIPELINE_OPTIONS, defaults

_P = defaults(PIPELINE_OPTIONS)

__all__ = ["TemporalAccumulator", "reproject", "warp_previous"]  # reproject: torchocc.camera's


def warp_previous(prev_values, prev_depth, prev_world_from_view, prev_intrinsics, depth, intrinsics, world_from_view,
                  depth_tolerance: float = 0.02, prev_count: Optional[torch.Tensor] = None,
                  prev_normal: Optional[torch.Tensor] = None, normal: Optional[torch.Tensor] = None,
                  normal_tolerance_deg: float = 30.0):
    """The previous frame's ``values (B,C,h,w)`` warped into the current frame, and where they are valid.

    Each current pixel's surface point is projected into the previous image (coordinates ``u, v``,
    texel centres at integers) and read at the four texels around it, with bilinear weights. A
    texel counts only where it is inside the previous image, holds a surface (previous depth > 0)
    and its ``1/z`` continues the point's surface to it: the point's ``1/z`` in the previous view
    plus the current frame's ``1/z`` slope at the pixel (:func:`_slope`) times the texel's offset,
    within ``depth_tolerance`` of the point's ``1/z``; the weights of the texels that count are
    renormalised. On one surface this is the
    bilinear read; beside a depth edge it reads the point's own side only (a plain bilinear read
    would blend the two surfaces' values, and every frame would smear them a little further). A pixel
    is valid where its point is in front of the previous camera and at least one texel counts (else
    it was hidden or out of view: a disocclusion).

    With both frames' view-space normals (``prev_normal (B,3,h,w)``, ``normal (B,3,H,W)``) a texel
    also counts only where its normal is within ``normal_tolerance_deg`` of the point's (both turned
    into world space by their poses): the two faces of a crease, whose depths meet at the edge, are
    then two surfaces too.

    Returns ``(warped (B,C,H,W), valid (B,1,H,W), (u, v))``; with ``prev_count (B,1,h,w)``, also the
    count of the texel that counts with the largest weight, ``(B,1,H,W)`` (0 where none does), as a
    fourth element.
    """
    ph, pw = prev_depth.shape[-2:]
    b, c = prev_values.shape[:2]
    u, v, z_pred, ok = reproject(depth, intrinsics, world_from_view, prev_world_from_view, prev_intrinsics, ph, pw)
    h, w = u.shape[-2:]
    # The previous depth, values and counts inside a frame of one texel with no surface, so that a
    # texel beyond the image never counts; coordinates beyond it are clamped onto the frame first
    # (a point far outside, or a NaN, then reads only the frame), so that no index overflows.
    framed = [F.pad(x, (1, 1, 1, 1)).reshape(x.shape[0], x.shape[1], -1) for x in
              (prev_depth, prev_values) + (() if prev_count is None else (prev_count,))]
    with_normals = prev_normal is not None and normal is not None
    if with_normals:
        # the current normals turned into the previous view (the previous pose's inverse rotation
        # after the current one's), to compare with the previous frame's view-space normals
        turn = prev_world_from_view[:, :3, :3].transpose(1, 2).to(normal.dtype) @ world_from_view[:, :3, :3].to(normal.dtype)
        normal_then = torch.einsum("bij,bjhw->bihw", turn, normal)
        framed_normal = F.pad(prev_normal, (1, 1, 1, 1)).reshape(b, 3, -1)
        min_cos = math.cos(math.radians(normal_tolerance_deg))
    wp = pw + 2
    # Each texel is tested against the point's own surface continued to that texel: 1/z is affine in
    # the image on a plane, so the prediction is the point's 1/z plus its surface's 1/z gradient (the
    # current frame's, per pixel: _slope) times the texel's offset. A slope of any steepness then
    # keeps all four texels; a depth step between them drops those across it.
    valid_now = valid_depth(depth)
    inv_now = torch.where(valid_now, 1.0 / torch.where(valid_now, depth, torch.ones_like(depth)), torch.zeros_like(depth))
    grad_u, grad_v = _slope(inv_now, valid_now, 3), _slope(inv_now, valid_now, 2)
    del inv_now, valid_now

    def rows(r0: int, r1: int):
        """The read for current rows ``r0:r1``: the four texels of every pixel at once, ``(B,4,R,W)``."""
        uu = torch.nan_to_num(u[:, :, r0:r1], nan=-1.0).clamp(-1.0, float(pw))
        vv = torch.nan_to_num(v[:, :, r0:r1], nan=-1.0).clamp(-1.0, float(ph))
        x0, y0 = torch.floor(uu).clamp_(max=pw - 1), torch.floor(vv).clamp_(max=ph - 1)
        fu, fv = uu - x0, vv - y0
        corner = ((y0 + 1) * wp + (x0 + 1)).long().reshape(b, 1, -1)
        index = torch.cat([corner, corner + 1, corner + wp, corner + wp + 1], dim=2)  # (B,1,4P): the 2x2 texels
        shape = (b, 4, r1 - r0, w)
        seen = framed[0].gather(2, index).reshape(shape)
        gu, gv = grad_u[:, :, r0:r1], grad_v[:, :, r0:r1]
        inv_pred = 1.0 / torch.where(z_pred[:, :, r0:r1].abs() > 0, z_pred[:, :, r0:r1], 1.0)
        base = inv_pred - gu * fu - gv * fv  # the surface's 1/z continued to the texel at (x0, y0)
        predicted = torch.cat([base, base + gu, base + gv, base + gu + gv], dim=1)
        # |1/seen - predicted| <= tolerance |1/z|, multiplied through by seen > 0 (no division)
        counts = (seen > 0) & ((1.0 - seen * predicted).abs() <= (depth_tolerance * inv_pred.abs()) * seen)
        if with_normals:
            tap_normals = framed_normal.gather(2, index.expand(b, 3, -1)).reshape(b, 3, 4, r1 - r0, w)
            counts &= (tap_normals * normal_then[:, :, None, r0:r1]).sum(1) > min_cos
        weight = torch.cat([(1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv], dim=1)
        weight = torch.where(counts, weight, 0.0)
        total = weight.sum(1, keepdim=True)
        taps = framed[1].gather(2, index.expand(b, c, -1)).reshape(b, c, 4, r1 - r0, w)
        warped = (taps * weight[:, None]).sum(2) / torch.where(total > 0, total, 1.0)
        out = [warped, total]
        if prev_count is not None:  # the count of the counting texel of largest weight (the first of equals)
            counts_at = framed[2].gather(2, index).reshape(shape)
            best, count = weight[:, 0:1], counts_at[:, 0:1]
            for k in range(1, 4):  # (argmax over four channels is far slower than three selects)
                larger = weight[:, k:k + 1] > best
                best, count = torch.where(larger, weight[:, k:k + 1], best), torch.where(larger, counts_at[:, k:k + 1], count)
            out.append(torch.where(total > 0, count, 0.0))
        return torch.cat(out, dim=1)

    # in blocks of rows: the (B,4,R,W) temporaries stay small at any size
    step = max(1, _WARP_BLOCK // max(b * w, 1))
    parts = torch.cat([rows(r0, min(h, r0 + step)) for r0 in range(0, h, step)], dim=2)
    warped, total = parts[:, :c], parts[:, c:c + 1]
    valid = ok & (total > 0)
    warped = torch.where(valid, warped, 0.0)
    if prev_count is not None:
        return warped, valid, (u, v), parts[:, c + 1:c + 2].to(prev_count.dtype)
    return warped, valid, (u, v)


# current pixels (of the whole batch) per block of rows of warp_previous
_WARP_BLOCK = 1 << 18


def _slope(iz: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Per pixel, the slope of ``iz`` along image dimension ``dim`` (3: u, 2: v) for
    :func:`warp_previous`'s texel test: of the two one-sided differences to surface neighbours the one
    of smaller magnitude where they have the same sign, 0 where their signs differ (the minmod slope
    limiter of numerical schemes), the one there is where a side has no surface neighbour. A pixel on
    a slope gets the slope; a pixel beside a depth step the slope of its own side; a thin object one
    or two pixels across, whose differences to the surface behind point opposite ways, none (a slope
    would continue it onto that surface, whose texels would then count)."""
    if iz.shape[dim] < 2:
        return torch.zeros_like(iz)
    ahead, behind, has_ahead, has_behind = one_sided_differences(iz, valid, dim)
    smaller = torch.where(ahead.abs() <= behind.abs(), ahead, behind)
    out = torch.where(has_ahead & has_behind & (ahead * behind > 0), smaller, torch.zeros_like(iz))
    out = torch.where(has_ahead & ~has_behind, ahead, out)
    return torch.where(has_behind & ~has_ahead, behind, out)


class TemporalAccumulator(nn.Module):
    """Stateful running average of per-pixel visibility across frames, with reprojection.

    State (buffers, so ``.to()`` moves it; ``reset()`` clears it): the accumulated
    ``history (B,C,H,W)``, its ``depth (B,1,H,W)``, ``pose (B,4,4)``, ``intrinsics (B,3,3)``, the
    per-pixel sample ``count (B,1,H,W)`` and, where the frames come with normals, the view-space
    ``normal (B,3,H,W)``. Each batch element is its own sequence.

    Args:
        max_frames: cap of the running average (24 = the paper's noise cycle).
        depth_tolerance: relative depth difference above which a reprojected sample is rejected.
        cut_translation: camera translation (scene units) between frames treated as a cut.
        cut_rotation_deg: camera rotation between frames treated as a cut.
        normal_tolerance_deg: where frames come with normals, the angle between a history texel's
            normal and the point's above which the texel does not count (:func:`warp_previous`).
    """

    def __init__(self, max_frames: int = _P["temporal_max_frames"],
                 depth_tolerance: float = _P["temporal_depth_tolerance"],
                 cut_translation: float = _P["temporal_cut_translation"],
                 cut_rotation_deg: float = _P["temporal_cut_rotation_deg"],
                 normal_tolerance_deg: float = _P["temporal_normal_tolerance_deg"]) -> None:
        super().__init__()
        PIPELINE_OPTIONS["temporal_max_frames"].check(max_frames, "max_frames", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_depth_tolerance"].check(depth_tolerance, "depth_tolerance", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_cut_translation"].check(cut_translation, "cut_translation", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_cut_rotation_deg"].check(cut_rotation_deg, "cut_rotation_deg", "TemporalAccumulator: ")
        PIPELINE_OPTIONS["temporal_normal_tolerance_deg"].check(normal_tolerance_deg, "normal_tolerance_deg",
                                                                "TemporalAccumulator: ")
        self.max_frames = max_frames
        self.depth_tolerance = depth_tolerance
        self.cut_translation = cut_translation
        self.cut_rotation_deg = cut_rotation_deg
        self.normal_tolerance_deg = normal_tolerance_deg
        for name in self.STATE:
            self.register_buffer(name, None, persistent=False)

    STATE = ("history", "depth", "pose", "intrinsics", "count", "normal")  # the buffers that carry a sequence on

    @property
    def has_history(self) -> bool:
        return self.history is not None

    def lane_state(self, lane: int) -> dict:
        """Batch element ``lane``'s state, ``{buffer: (1,...) CPU tensor}`` (a checkpoint), or ``{}``
        without history."""
        if self.history is None:
            return {}
        return {name: getattr(self, name)[lane: lane + 1].detach().cpu().clone() for name in self.STATE
                if getattr(self, name) is not None}  # (no normal where the frames had none)

    def load_lane_state(self, lane: int, batch: int, state: dict) -> None:
        """Put a :meth:`lane_state` back into batch element ``lane`` of a ``batch``-element history
        (the other elements, where there is no history of this shape yet, are empty: they restart)."""
        for name in self.STATE:
            if name == "normal" and name not in state:
                # a frame without normals, or a checkpoint written before they were kept: the next
                # frame's history test uses the depth alone, for every element
                self.normal = None
                continue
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
        return (f"max_frames={self.max_frames}, depth_tolerance={self.depth_tolerance}, "
                f"normal_tolerance_deg={self.normal_tolerance_deg}")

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
        normal: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Blend ``values (B,C,H,W)`` into the history and return the accumulated values.

        ``reset`` (``(B,)`` bool, optional) restarts the history of chosen batch elements (a
        sequence whose previous frame was skipped, say). ``normal`` (``(B,3,H,W)`` view space,
        optional): with it, and with the previous frame's, history texels on another face of a
        crease do not count (:func:`warp_previous`).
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
            now_normal = None if normal is None or self.normal is None or self.normal.shape[2:] != normal.shape[2:] \
                else normal.to(values.dtype)
            hist, ok, _, hist_count = warp_previous(self.history, self.depth, self.pose, self.intrinsics,
                                                    depth.to(values.dtype), k, pose, self.depth_tolerance, self.count,
                                                    None if now_normal is None else self.normal, now_normal,
                                                    self.normal_tolerance_deg)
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
        self.normal = None if normal is None else normal.to(values.dtype).detach().clone()
        return accumulated
