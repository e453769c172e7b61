"""Typed run configuration loaded from YAML, mapped onto :class:`~torchocc.PipelineConfig`.

Every key is optional; docs/options.md lists them all, with their defaults and ranges (generated
from torchocc/options.py, the declaration that the library validates with too). For example::

    gtao:                 # torchocc.gtao options, on top of an optional preset
      preset: high        # low | medium | high | ultra | paper | reference
      radius: 1.0
      occlusion: bitmask  # the default; reads the files' Z.back layer when present (horizon: the paper's model)
    resolution: 2         # integer downsample factor for GTAO
    spatial: true         # 4x4 edge-aware filter
    temporal: true        # reprojection (sequences with poses only)
    outputs: [visibility, multibounce, specular_occlusion]
    previews: false       # PNG previews next to the EXRs
    input:                # how the input files are read (docs/gbuffers.md); absent: torchocc EXRs
      layout: vray        # torchocc | vray | blender | opengl | nerf, plus convention overrides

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
from typing import Optional

from ._checks import InputError
from .layouts import Layout
from .options import (
    GTAO_OPTIONS,
    INPUT_OPTIONS,
    LIGHTS,
    PER_CALL,
    PIPELINE_OPTIONS,
    PRESET_OPTION,
    PRESETS,
    RUN_OPTIONS,
    Option,
    check_gtao_options,
    check_shading_options,
)
from .pipeline import PipelineConfig

__all__ = ["ConfigError", "RunConfig", "load_config", "config_from_dict"]


class ConfigError(InputError):
    """A configuration value is invalid: the message names the key, the file and what is allowed."""


# The keys of a config file: every option of torchocc/options.py (the estimator's under ``gtao:``,
# less those the pipeline sets per call), and the config-only ``gtao.preset``.
_PRESET = PRESET_OPTION
_GTAO_KEYS: dict[str, Option] = {"preset": _PRESET, **{k: o for k, o in GTAO_OPTIONS.items() if k not in PER_CALL}}
_TOP_KEYS: dict[str, Option | None] = {"gtao": None, **PIPELINE_OPTIONS, **RUN_OPTIONS, "input": None, "shading": None}


def _unknown(source: str, key: str, allowed: list) -> ConfigError:
    import difflib

    name = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(name, [a.rsplit(".", 1)[-1] for a in allowed], n=1)
    hint = f" (did you mean '{key[: len(key) - len(name)]}{close[0]}'?)" if close else ""
    return ConfigError(f"{source}: unknown key '{key}'{hint}; allowed keys: {', '.join(allowed)}")


@dataclass
class RunConfig:
    """What ``torchocc run`` does: the pipeline plus the output options."""

    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    previews: bool = RUN_OPTIONS["previews"].default
    half_outputs: bool = RUN_OPTIONS["half_outputs"].default
    sheets: bool = RUN_OPTIONS["sheets"].default
    source: str = "<defaults>"
    raw: dict = field(default_factory=dict)
    input: Optional[Layout] = None  # how input files are read (the `input:` block); None: torchocc EXRs as they are

    @property
    def outputs(self) -> tuple:
        return tuple(self.pipeline.outputs)

    def resolved(self) -> dict:
        """The fully resolved configuration (every value explicit), as plain data."""
        p = dataclasses.asdict(self.pipeline)
        p["outputs"] = list(p["outputs"])
        out = {**p, "previews": self.previews, "half_outputs": self.half_outputs, "sheets": self.sheets}
        if self.input is not None:
            out["input"] = {k: (list(map(list, v)) if k == "intrinsics" and v is not None else v)
                            for k, v in dataclasses.asdict(self.input).items()}
        return out

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.resolved(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_from_dict(data: dict | None, source: str = "<dict>") -> RunConfig:
    """Validate a configuration mapping and build the :class:`RunConfig`.

    Example:
        >>> cfg = config_from_dict({"gtao": {"preset": "paper", "radius": 0.5}, "resolution": 2}, "my.yaml")
        >>> cfg.pipeline.gtao == {"slices": 1, "steps": 6, "noise": "paper", "spatial_filter": True,
        ...                       "occlusion": "horizon", "radius": 0.5}
        True
        >>> config_from_dict({"gtao": {"slises": 2}}, "my.yaml")
        Traceback (most recent call last):
        ...
        torchocc.config.ConfigError: my.yaml: unknown key 'gtao.slises' (did you mean 'gtao.slices'?); allowed keys: ...
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the configuration must be a mapping of keys, got {type(data).__name__}")
    data = dict(data)
    errors: list[str] = []  # every bad key of the file, reported together

    def check(option, value, key):
        try:
            option.check(value, f"key '{key}'", f"{source}: ")
        except InputError as exc:
            errors.append(str(exc))

    for key, value in data.items():
        if key not in _TOP_KEYS:
            errors.append(str(_unknown(source, key, list(_TOP_KEYS))))
        elif key not in ("gtao", "input", "shading"):
            check(_TOP_KEYS[key], value, key)
    input_in = data.get("input")
    if input_in is not None and not isinstance(input_in, dict):
        errors.append(f"{source}: key 'input' = {input_in!r}: expected a mapping of input options")
        input_in = None
    for key, value in (input_in or {}).items():
        if key not in INPUT_OPTIONS:
            errors.append(str(_unknown(source, f"input.{key}", [f"input.{k}" for k in INPUT_OPTIONS])))
        else:
            check(INPUT_OPTIONS[key], value, f"input.{key}")
    gtao_in = data.get("gtao") or {}
    if not isinstance(gtao_in, dict):
        errors.append(f"{source}: key 'gtao' = {gtao_in!r}: expected a mapping of estimator options")
        gtao_in = {}
    gtao_in = dict(gtao_in)
    for key, value in gtao_in.items():
        if key not in _GTAO_KEYS:
            errors.append(str(_unknown(source, f"gtao.{key}", [f"gtao.{k}" for k in _GTAO_KEYS])))
        else:
            check(_GTAO_KEYS[key], value, f"gtao.{key}")
    shading_in = None
    if "shading" in data:  # `shading:` with nothing under it is the block at its defaults
        try:
            shading_in = check_shading_options({} if data["shading"] is None else data["shading"], f"{source}: ",
                                               as_key=True)
        except InputError as exc:
            errors.append(str(exc))
    if errors:
        raise ConfigError("\n".join(errors))
    if shading_in is not None and shading_in["light"] not in LIGHTS and not Path(shading_in["light"]).is_absolute() \
            and Path(source).is_file():
        shading_in["light"] = str(Path(source).parent / shading_in["light"])  # relative to the config's folder
    preset = gtao_in.pop("preset", None)
    gtao_opts = {**(PRESETS[preset] if preset else {}), **gtao_in}
    try:
        check_gtao_options(gtao_opts, f"{source}: ", "gtao.")
    except InputError as exc:
        raise ConfigError(str(exc)) from exc
    pipe_kwargs = {k: v for k, v in data.items() if k in PIPELINE_OPTIONS}
    if "outputs" in pipe_kwargs:
        pipe_kwargs["outputs"] = tuple(pipe_kwargs["outputs"])
    try:
        pipeline = PipelineConfig(gtao=gtao_opts, shading=shading_in, **pipe_kwargs)
    except InputError as exc:
        raise ConfigError(f"{source}: {exc}") from exc
    run = {k: data.get(k, o.default) for k, o in RUN_OPTIONS.items()}
    layout = None if input_in is None else Layout(**input_in)
    return RunConfig(pipeline=pipeline, source=source, raw=data, input=layout, **run)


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
