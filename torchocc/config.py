"""Typed run configuration loaded from YAML, mapped onto :class:`~torchocc.PipelineConfig`.

Schema (every key optional; see ``configs/*.yaml``)::

    gtao:                 # torchocc.gtao keyword arguments, on top of an optional preset
      preset: high        # low | medium | high | ultra | paper | reference
      radius: 1.0
      slices: 4
      occlusion: bitmask  # horizon (default) | bitmask (uses the files' Z.back layer when present)
      object_thickness: 0.2
      compile: false      # torch.compile the estimator (once per process)
      ...
    resolution: 1         # integer downsample factor for GTAO
    downsample: nearest   # nearest | mean_inv | min | max
    spatial: false        # 4x4 edge-aware filter
    temporal: false       # reprojection (sequences with poses only)
    temporal_max_frames: 24
    multibounce: true     # when the G-buffer has albedo
    gtso_method: cone_lobe  # cone_lobe | cone_cone | cone_cone_exact | lagarde | ao
    outputs: [visibility, multibounce]    # also: bent_normal, specular_occlusion (needs roughness)
    previews: false       # PNG previews next to the EXRs
    half_outputs: true    # write output layers as half floats

An unknown key, a wrong type or an out-of-range value raises :class:`ConfigError` naming the
key, the file and the allowed values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._checks import InputError
from .gtao import DEPTH_SAMPLING, FALLOFF_SHAPES, MAX_SECTORS, NOISE, OCCLUSION, PRESETS, WEIGHTING
from .gtso import APERTURES, METHODS
from .pipeline import PipelineConfig
from .resample import DOWNSAMPLE_MODES

__all__ = ["ConfigError", "RunConfig", "load_config", "config_from_dict"]


class ConfigError(InputError):
    """A configuration value is invalid: the message names the key, the file and what is allowed."""


# key -> (type(s), allowed values or (min, max) range or None)
_GTAO_SCHEMA: dict[str, tuple] = {
    "preset": (str, tuple(PRESETS)),
    "radius": ((int, float), (0.0, float("inf"))),
    "slices": (int, (1, 1024)),
    "steps": ((int, str), None),
    "falloff": ((int, float), (0.0, 1.0)),
    "thickness": ((int, float), (0.0, 0.999999)),
    "weighting": (str, WEIGHTING),
    "noise": (str, NOISE),
    "max_radius_px": ((int, float), (1e-6, float("inf"))),
    "depth_sampling": (str, DEPTH_SAMPLING),
    "step_power": ((int, float), (1.0, 16.0)),
    "radius_scale": ((int, float), (1e-6, 100.0)),
    "falloff_shape": (str, FALLOFF_SHAPES),
    "occlusion": (str, OCCLUSION),
    "object_thickness": ((int, float), (1e-12, float("inf"))),
    "sectors": (int, (1, MAX_SECTORS)),
    "compile": (bool, None),
}
_TOP_SCHEMA: dict[str, tuple] = {
    "gtao": (dict, None),
    "resolution": (int, (1, 16)),
    "downsample": (str, DOWNSAMPLE_MODES),
    "spatial": (bool, None),
    "spatial_depth_sigma": ((int, float), (1e-6, 10.0)),
    "spatial_normal_power": ((int, float), (0.0, 1000.0)),
    "temporal": (bool, None),
    "temporal_max_frames": (int, (1, 100000)),
    "temporal_depth_tolerance": ((int, float), (1e-6, 10.0)),
    "upsample_depth_sigma": ((int, float), (1e-6, 10.0)),
    "multibounce": (bool, None),
    "gtso_method": (str, METHODS),
    "gtso_cone_aperture": (str, APERTURES),
    "outputs": (list, ("visibility", "bent_normal", "multibounce", "specular_occlusion")),
    "previews": (bool, None),
    "half_outputs": (bool, None),
}


@dataclass
class RunConfig:
    """What ``torchocc run`` does: the pipeline plus the output options."""

    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    previews: bool = False
    half_outputs: bool = True
    source: str = "<defaults>"
    raw: dict = field(default_factory=dict)

    @property
    def outputs(self) -> tuple:
        return tuple(self.pipeline.outputs)

    def resolved(self) -> dict:
        """The fully resolved configuration (every value explicit), as plain data."""
        p = dataclasses.asdict(self.pipeline)
        p["outputs"] = list(p["outputs"])
        return {**p, "previews": self.previews, "half_outputs": self.half_outputs}

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.resolved(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _type_name(t) -> str:
    if isinstance(t, tuple):
        return " or ".join(x.__name__ for x in t)
    return t.__name__


def _check(key: str, value: Any, spec: tuple, source: str) -> None:
    types, allowed = spec
    ok_type = isinstance(value, types) and not (isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)))
    if not ok_type:
        raise ConfigError(f"{source}: key '{key}' must be {_type_name(types)}, got {type(value).__name__} {value!r}")
    if allowed is None:
        if key == "gtao.steps" and isinstance(value, str) and value != "all":
            raise ConfigError(f"{source}: key '{key}' must be an integer >= 1 or 'all', got {value!r}")
        if key == "gtao.steps" and isinstance(value, int) and value < 1:
            raise ConfigError(f"{source}: key '{key}' must be an integer >= 1 or 'all', got {value!r}")
        return
    if isinstance(allowed, tuple) and len(allowed) == 2 and all(isinstance(a, (int, float)) for a in allowed):
        lo, hi = allowed
        if not (lo <= value <= hi):
            raise ConfigError(f"{source}: key '{key}' = {value!r} is out of range; allowed {lo} to {hi}")
        return
    values = value if isinstance(value, list) else [value]
    bad = [v for v in values if v not in allowed]
    if bad:
        raise ConfigError(f"{source}: key '{key}' has {bad[0]!r}; allowed values: {', '.join(map(str, allowed))}")


def config_from_dict(data: dict | None, source: str = "<dict>") -> RunConfig:
    """Validate a configuration mapping and build the :class:`RunConfig`."""
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the configuration must be a mapping of keys, got {type(data).__name__}")
    for key, value in data.items():
        if key not in _TOP_SCHEMA:
            raise ConfigError(f"{source}: unknown key '{key}'; allowed keys: {', '.join(_TOP_SCHEMA)}")
        _check(key, value, _TOP_SCHEMA[key], source)
    gtao_in = dict(data.get("gtao") or {})
    for key, value in gtao_in.items():
        if key not in _GTAO_SCHEMA:
            raise ConfigError(f"{source}: unknown key 'gtao.{key}'; allowed keys: {', '.join('gtao.' + k for k in _GTAO_SCHEMA)}")
        _check(f"gtao.{key}", value, _GTAO_SCHEMA[key], source)
    preset = gtao_in.pop("preset", None)
    gtao_opts = {**(PRESETS[preset] if preset else {}), **gtao_in}
    pipe_kwargs = {k: v for k, v in data.items() if k not in ("gtao", "previews", "half_outputs")}
    if "outputs" in pipe_kwargs:
        pipe_kwargs["outputs"] = tuple(pipe_kwargs["outputs"])
    try:
        pipeline = PipelineConfig(gtao=gtao_opts, **pipe_kwargs)
    except InputError as exc:
        raise ConfigError(f"{source}: {exc}") from exc
    return RunConfig(pipeline=pipeline, previews=bool(data.get("previews", False)),
                     half_outputs=bool(data.get("half_outputs", True)), source=source, raw=data)


def load_config(path: str | os.PathLike) -> RunConfig:
    """Load and validate a YAML configuration file."""
    try:
        import yaml
    except ImportError as exc:  # pragma: no cover
        raise ImportError("torchocc run needs PyYAML: install the 'cli' extra (pip install 'torchocc[cli]')") from exc
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such configuration file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{path}: the configuration must be a mapping of keys, got {type(data).__name__}")
    return config_from_dict(data, str(path))
