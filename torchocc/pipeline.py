"""The occlusion pipeline: the paper's production path as composable stages.

``[downsample] -> gtao -> [spatial 4x4 filter] -> [temporal] -> [upsample] -> [multibounce] -> [gtso] -> [shading]``

Multi-bounce runs last, at full resolution with the full-resolution albedo: the cubic is
nonlinear, so applying it to single-slice noise before the filters average it would bias the
result (E[f(x)] != f(E[x])). GTAO runs unclamped inside the pipeline for the same reason and the
visibility is clamped to [0,1] at the end.

Only the stages the config asks for and the scene supports are built and run:
no albedo -> no multi-bounce; no roughness -> no specular occlusion; no poses -> no temporal (an
error when the config requires it); bent normals are computed only when they are an output or
the GTSO stage consumes them; the SH transfer only when it is an output or the shading reads it.
With a ``shading`` block the last stage lights the G-buffer (:class:`torchocc.shading.DeferredShading`)
with the pipeline's own outputs: the ``radiance`` output. ``pipe.stages`` names the stages of the
last call.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.nn as nn

from . import _kernel_frame
from ._checks import InputError, check_frame, validation
from .camera import channel_norm, valid_depth
from .gbuffer import GBuffer
from .gtao import _filter_shift, gtao
from .gtso import GTSO
from .multibounce import MultiBounce
from .options import (
    GTAO_OPTIONS,
    PER_CALL,
    PIPELINE_OPTIONS,
    PRESETS,
    TRANSFER_ORDER,
    check_gtao_options,
    check_shading_options,
    defaults,
)
from .resample import (
    depth_aware_upsample,
    downsample_back_depth,
    downsample_gbuffer_tensors,
    downsample_roughness,
    tile_filter,
)
from .sh import coefficient_count
from .temporal import TemporalAccumulator

__all__ = ["PipelineConfig", "OcclusionPipeline"]

_P = defaults(PIPELINE_OPTIONS)


@dataclass
class PipelineConfig:
    """Stages and their parameters (plain data; see :class:`OcclusionPipeline`).

    ``gtao`` holds :func:`torchocc.gtao` options (default: the "high" preset); every other field is
    declared, with its type, range, default and meaning, in ``torchocc.options.PIPELINE_OPTIONS``
    (docs/options.md), and checked against it on construction and by :meth:`validate`.
    """

    gtao: dict = field(default_factory=lambda: dict(PRESETS["high"]))
    resolution: int = _P["resolution"]
    downsample: str = _P["downsample"]
    spatial: bool = _P["spatial"]
    spatial_depth_sigma: float = _P["spatial_depth_sigma"]
    spatial_normal_power: float = _P["spatial_normal_power"]
    temporal: bool = _P["temporal"]
    temporal_max_frames: int = _P["temporal_max_frames"]
    temporal_depth_tolerance: float = _P["temporal_depth_tolerance"]
    temporal_cut_rotation_deg: float = _P["temporal_cut_rotation_deg"]
    temporal_cut_translation: float = _P["temporal_cut_translation"]
    temporal_normal_tolerance_deg: float = _P["temporal_normal_tolerance_deg"]
    upsample_depth_sigma: float = _P["upsample_depth_sigma"]
    multibounce: bool = _P["multibounce"]
    gtso_method: str = _P["gtso_method"]
    gtso_cone_aperture: str = _P["gtso_cone_aperture"]
    gtso_normalize: bool = _P["gtso_normalize"]
    gtso_lobe_samples: int = _P["gtso_lobe_samples"]
    outputs: tuple = _P["outputs"]
    temporal_required: bool = _P["temporal_required"]
    shading: Optional[dict] = None  # the lit frame's options (torchocc.options.SHADING_OPTIONS); None: no lit frame

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every field against its declaration (torchocc/options.py); raise
        :class:`~torchocc.InputError` naming the first bad one."""
        if not isinstance(self.gtao, dict):
            raise InputError(f"PipelineConfig.gtao = {self.gtao!r}: expected a dict of torchocc.gtao options")
        per_call = [k for k in self.gtao if k in PER_CALL]
        if per_call:
            raise InputError(f"PipelineConfig.gtao: {per_call} are set by the pipeline (from its outputs), not by the config")
        check_gtao_options(self.gtao, where="PipelineConfig.", prefix="gtao.")
        for name, option in PIPELINE_OPTIONS.items():
            option.check(getattr(self, name), name, "PipelineConfig.")
        if self.shading is not None:
            self.shading = check_shading_options(self.shading, "PipelineConfig: ")
            if "radiance" not in self.outputs:
                self.outputs = tuple(self.outputs) + ("radiance",)
        elif "radiance" in self.outputs:
            raise InputError("PipelineConfig.outputs: 'radiance' (the lit frame) needs a shading block "
                             "(PipelineConfig(shading={...}), `shading:` in a config)")

    @classmethod
    def paper(cls, **overrides) -> "PipelineConfig":
        """The paper's production path: half resolution, 1 slice x 6 steps per side with the
        spatio-temporal noise, the 4x4 spatial filter and temporal reprojection."""
        base = dict(gtao=dict(PRESETS["paper"]), resolution=2, spatial=True, temporal=True)
        return cls(**{**base, **overrides})

    @classmethod
    def quality(cls, **overrides) -> "PipelineConfig":
        """Full resolution, the "high" preset (its noise and 4x4 filter), no temporal accumulation."""
        return cls(**{**dict(gtao=dict(PRESETS["high"])), **overrides})

    def replace(self, **changes) -> "PipelineConfig":
        return dataclasses.replace(self, **changes)


def min_frame_size(config: PipelineConfig) -> tuple[int, str]:
    """The smallest frame side ``config`` computes on (one pixel at the estimator's resolution) and
    why, for the error that refuses a smaller frame."""
    factor = max(1, int(config.resolution))
    return factor, (f"resolution: {factor} computes at 1/{factor} of each side" if factor > 1 else "")


class OcclusionPipeline(nn.Module):
    """``nn.Module`` running a :class:`PipelineConfig` over :class:`~torchocc.GBuffer` batches.

    ``forward(gbuffer, frame=None)`` returns a dict of tensors: ``"visibility" (B,1,H,W)`` and,
    when asked and supported, ``"bent_normal" (B,3,H,W)`` and ``"multibounce" (B,3,H,W)``.
    ``frame`` indexes the noise (defaults to an internal counter, advanced every call); the
    temporal state lives in ``self.temporal`` and is cleared by :meth:`reset`.
    """

    def __init__(self, config: Optional[PipelineConfig] = None) -> None:
        super().__init__()
        self.config = config or PipelineConfig()
        self.config.validate()
        self.temporal = TemporalAccumulator(self.config.temporal_max_frames, self.config.temporal_depth_tolerance,
                                            self.config.temporal_cut_translation, self.config.temporal_cut_rotation_deg,
                                            self.config.temporal_normal_tolerance_deg) \
            if self.config.temporal else None
        self.multibounce_stage = MultiBounce() if self.config.multibounce else None
        shade = self.config.shading
        self.gtso_stage = GTSO(self.config.gtso_method, self.config.gtso_cone_aperture, self.config.gtso_normalize,
                               lobe_samples=self.config.gtso_lobe_samples,
                               backend=self.config.gtao.get("backend", GTAO_OPTIONS["backend"].default)) \
            if "specular_occlusion" in self.config.outputs or (shade is not None and shade["specular"] == "gtso") else None
        self.shading_stage, self.light, self._lights = None, None, {}
        if shade is not None:
            from .shading import DeferredShading, EnvironmentLight

            self.shading_stage = DeferredShading(shade["diffuse"], "none", metalness=shade["metalness"],
                                                 roughness=shade["roughness"], transfer=shade["transfer"])
            try:
                self.light = EnvironmentLight.procedural(shade["light"]) if shade["light"] in EnvironmentLight.names() \
                    else EnvironmentLight.from_exr(shade["light"])
            except OSError as exc:  # a missing or unreadable file: say which key named it
                raise InputError(f"shading.light = {shade['light']!r}: {exc}") from exc
        self.stages: list[str] = []
        self._frame = 0

    @property
    def spatial(self) -> bool:
        """Whether the 4x4 spatial filter runs: asked for by ``spatial`` or by the estimator
        options' ``spatial_filter`` (set by the presets)."""
        return bool(self.config.spatial or self.config.gtao.get("spatial_filter", False))

    def reset(self) -> None:
        """Forget temporal history and restart the frame counter."""
        if self.temporal is not None:
            self.temporal.reset()
        self._frame = 0

    def plan(self, gbuffer: GBuffer) -> list[str]:
        """The stages this config runs on this G-buffer, in order."""
        cfg = self.config
        stages = []
        if cfg.resolution > 1:
            stages.append("downsample")
        stages.append("gtao")
        if self.spatial:
            stages.append("spatial")
        if cfg.temporal:
            if gbuffer.has_pose:
                stages.append("temporal")
            elif cfg.temporal_required:
                raise InputError("OcclusionPipeline: temporal filtering was asked for but the GBuffer has no world_from_view")
        if cfg.resolution > 1:
            stages.append("upsample")
        if self.multibounce_stage is not None and gbuffer.has_albedo and "multibounce" in cfg.outputs:
            stages.append("multibounce")
        if self.gtso_stage is not None and gbuffer.has_roughness:
            stages.append("gtso")
        if self.shading_stage is not None:
            missing = [name for name, ok in (("albedo", gbuffer.has_albedo), ("world_from_view", gbuffer.has_pose)) if not ok]
            if missing:
                raise InputError(f"OcclusionPipeline: the shading stage (the lit frame) needs GBuffer.{' and GBuffer.'.join(missing)}")
            stages.append("shading")
        return stages

    @property
    def min_size(self) -> int:
        """The smallest frame side this config computes on: one pixel at the estimator's resolution."""
        return min_frame_size(self.config)[0]

    def check(self, gbuffer: GBuffer) -> None:
        """Raise :class:`~torchocc.InputError` naming every problem of ``gbuffer`` for this config
        (the frame checks of docs/gbuffers.md and the minimum size)."""
        size, reason = min_frame_size(self.config)
        backend = self.config.gtao.get("backend", GTAO_OPTIONS["backend"].default)
        fast = _kernel_frame.runs(backend, gbuffer.depth)  # (check_frame takes no figures without normals)
        check_frame(gbuffer.depth, gbuffer.normal, gbuffer.intrinsics,
                    names=("GBuffer.depth", "GBuffer.normal", "GBuffer.intrinsics"), min_size=size, min_size_reason=reason,
                    prechecked=_kernel_frame.frame_check if fast else None)

    def forward(self, gbuffer: GBuffer, frame=None, reset: Optional[torch.Tensor] = None) -> dict:
        cfg = self.config
        self.check(gbuffer)
        stages = self.plan(gbuffer)
        self.stages = stages
        if frame is None:
            frame = self._frame
        self._frame = (frame if isinstance(frame, int) else int(torch.as_tensor(frame).max())) + 1
        # GTSO from the slices reads no bent normal; the cone methods do
        from_slices = "gtso" in stages and cfg.gtso_method == "bitmask"
        mode = cfg.shading["diffuse"] if cfg.shading is not None else None
        want_bent = "bent_normal" in cfg.outputs or ("gtso" in stages and not from_slices) or mode == "bent_normal"
        want_transfer = "transfer" in cfg.outputs or mode == "sh_transfer"
        transfer_kind = cfg.shading["transfer"] if cfg.shading is not None else "sh2"
        count = coefficient_count(TRANSFER_ORDER[transfer_kind])  # the transfer's channels
        depth, normal, k = gbuffer.depth, gbuffer.normal, gbuffer.intrinsics
        # the bitmask model takes the second depth layer where the G-buffer has one
        back = gbuffer.back_depth if cfg.gtao.get("occlusion", GTAO_OPTIONS["occlusion"].default) == "bitmask" else None
        if "downsample" in stages:
            depth, normal, k = downsample_gbuffer_tensors(depth, normal, k, cfg.resolution, cfg.downsample)
            if back is not None:
                back = downsample_back_depth(back, cfg.resolution, cfg.downsample)
        # a preset's `spatial_filter` runs as this pipeline's spatial stage (with its sigma and power)
        options = {**cfg.gtao, "spatial_filter": False}
        with validation(False):  # checked above, at full resolution
            result = gtao(depth, normal, k, frame=frame, bent_normals=want_bent, clamp=False, back_depth=back,
                          return_slices=from_slices, transfer=transfer_kind if want_transfer else "none", **options)
        channels = [result.visibility] + ([result.bent_normal] if want_bent else [])
        if want_transfer:
            channels.append(result.transfer)
        at = 1 + 3 * want_bent  # where the transfer's channels start
        if from_slices:
            # the lobe over the slices, where they are (at the estimator's resolution, with the
            # roughness averaged over each block), then filtered and upsampled like the AO
            rough = gbuffer.roughness if cfg.resolution == 1 else downsample_roughness(gbuffer.roughness, gbuffer.depth,
                                                                                          cfg.resolution)
            channels.append(self.gtso_stage(None, None, normal, rough, depth, k, slices=result.slices))
        values = torch.cat(channels, dim=1)
        if "spatial" in stages:
            # the window alternates every other frame, per batch element
            shift = _filter_shift(frame, values.device)
            values = tile_filter(values, depth, normal, size=4, depth_sigma=cfg.spatial_depth_sigma,
                                 normal_power=cfg.spatial_normal_power, shift=shift,
                                 backend=cfg.gtao.get("backend", GTAO_OPTIONS["backend"].default))
        if "temporal" in stages:
            pose = gbuffer.world_from_view
            if want_transfer:  # accumulated in world space: the view-space coefficients turn with the camera
                values = _turn_transfer(values, at, pose[:, :3, :3], count)
            values = self.temporal(values, depth, k, pose, reset=reset, normal=normal)
            if want_transfer:
                values = _turn_transfer(values, at, pose[:, :3, :3].transpose(1, 2), count)
        if "upsample" in stages:
            values = depth_aware_upsample(values, depth, gbuffer.depth, cfg.resolution, depth_sigma=cfg.upsample_depth_sigma)
        visibility = values[:, :1].clamp(0.0, 1.0)
        out = {}
        if "visibility" in cfg.outputs or "multibounce" in cfg.outputs:
            out["visibility"] = visibility
        if want_bent:
            bent = values[:, 1:4]
            length = channel_norm(bent)  # (a length under 0.5e-12 normalised to under 0.5: the normal)
            bent = torch.where(length > 0.5e-12, bent / length.clamp_min(1e-12), gbuffer.normal)
            if "bent_normal" in cfg.outputs:
                out["bent_normal"] = bent
        transfer = None
        if want_transfer:
            part = values[:, at:at + count]
            transfer = torch.where(valid_depth(gbuffer.depth), part, torch.zeros_like(part))
            if "transfer" in cfg.outputs:
                out["transfer"] = transfer
        if "multibounce" in stages:
            out["multibounce"] = self.multibounce_stage(visibility, gbuffer.albedo)
        if "gtso" in stages:
            if from_slices:
                so = values[:, -1:]  # the last channel
                out["specular_occlusion"] = torch.where(valid_depth(gbuffer.depth), so.clamp(0.0, 1.0), torch.ones_like(so))
            else:
                out["specular_occlusion"] = self.gtso_stage(visibility, bent, gbuffer.normal, gbuffer.roughness,
                                                            gbuffer.depth, gbuffer.intrinsics)
        if "shading" in stages:
            from .gtao import GTAOResult

            occ = GTAOResult(visibility, bent if want_bent else None, None, transfer)
            so = out.get("specular_occlusion") if cfg.shading["specular"] == "gtso" else None
            key = (gbuffer.depth.device, visibility.dtype)
            if key not in self._lights:  # each converted light keeps its SH and prefiltered maps
                self._lights[key] = self.light.to(device=key[0], dtype=key[1])
            light = self._lights[key]
            lit = self.shading_stage(gbuffer, light, occ, specular_occlusion=so)
            out["radiance"] = lit.radiance
        if "specular_occlusion" not in cfg.outputs:
            out.pop("specular_occlusion", None)
        return out


def _turn_transfer(values: torch.Tensor, at: int, rotation: torch.Tensor, count: int = 9) -> torch.Tensor:
    """The ``count`` (9 or 16) SH channels from ``at`` rotated by ``rotation (B,3,3)`` (torchocc.sh.rotate)."""
    from .sh import rotate

    turned = rotate(values[:, at:at + count], rotation.to(values.dtype))
    return torch.cat([values[:, :at], turned, values[:, at + count:]], dim=1)
