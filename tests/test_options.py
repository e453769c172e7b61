"""The option tables (torchocc/options.py) are the one declaration: every entry point takes its
defaults from them and rejects the same values with the same message."""

import dataclasses
import inspect
import math

import pytest
import torch
from conftest import ROOT

import torchocc
from torchocc import GTAO, InputError, PipelineConfig, gtao
from torchocc.config import ConfigError, RunConfig, config_from_dict
from torchocc.options import GTAO_OPTIONS, PER_CALL, PIPELINE_OPTIONS, RUN_OPTIONS, SHADING_OPTIONS, markdown

_INPUTS = ("frame", "back_depth")  # per-frame inputs of gtao(), not options


def _keyword_defaults(fn) -> dict:
    return {n: p.default for n, p in inspect.signature(fn).parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}


@pytest.mark.parametrize("entry", ["gtao", "GTAO"])
def test_estimator_signatures_are_the_table(entry):
    """An option added to gtao() or GTAO without a declaration would go unvalidated and undocumented."""
    params = _keyword_defaults(gtao if entry == "gtao" else GTAO.__init__)
    for name in _INPUTS:
        params.pop(name, None)
    assert list(params) == list(GTAO_OPTIONS)
    assert params == {n: o.default for n, o in GTAO_OPTIONS.items()}


def test_pipeline_and_run_configs_are_the_table():
    fields = {f.name: f.default for f in dataclasses.fields(PipelineConfig) if f.name not in ("gtao", "shading")}
    assert fields == {n: o.default for n, o in PIPELINE_OPTIONS.items()}
    # the shading block is a table of its own, absent by default, filled from SHADING_OPTIONS when given
    assert PipelineConfig().shading is None
    assert PipelineConfig(shading={}).shading == {n: o.default for n, o in SHADING_OPTIONS.items()}
    run = {f.name: f.default for f in dataclasses.fields(RunConfig) if f.name in RUN_OPTIONS}
    assert run == {n: o.default for n, o in RUN_OPTIONS.items()}


def _bad_values(option) -> list:
    """Values just outside what the declaration accepts."""
    if option.kind == "bool":
        return [1, "yes"]
    if option.kind == "choice":
        return ["nope", 3]
    if option.kind == "subset":
        return [["nope"], "visibility"]
    bad = ["3", float("nan"), True]
    if option.low is not None:
        bad.append(option.low if option.low_open else option.low - (1 if option.kind == "int" else 1e-9))
    if option.high is not None and math.isfinite(option.high):
        bad.append(option.high if option.high_open else option.high + (1 if option.kind == "int" else 1e-6))
    if option.kind == "int":
        bad.append(2.5)
    return bad


_Z = torch.full((1, 1, 4, 4), 2.0)
_N = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, 4, 4)
_K = torchocc.camera.intrinsics_from_fov(1.0, 4, 4)


@pytest.mark.parametrize("name", list(GTAO_OPTIONS))
def test_every_estimator_option_is_checked_by_every_entry_point(name):
    option = GTAO_OPTIONS[name]
    assert option.ok(option.default)
    for value in _bad_values(option):
        expected = f"{name} = {value!r}: expected {option.expected()}"
        with pytest.raises(InputError) as info:
            gtao(_Z, _N, _K, **{name: value})
        assert str(info.value) == expected
        with pytest.raises(InputError) as info:
            GTAO(**{name: value})
        assert str(info.value) == "GTAO: " + expected
        if name in PER_CALL:  # set by the pipeline: a config that sets them is refused
            with pytest.raises(InputError, match="set by the pipeline"):
                PipelineConfig(gtao={name: option.default})
            continue
        with pytest.raises(InputError) as info:
            PipelineConfig(gtao={name: value})
        assert str(info.value) == "PipelineConfig.gtao." + expected
        with pytest.raises(ConfigError) as info:
            config_from_dict({"gtao": {name: value}}, "c.yaml")
        assert str(info.value) == f"c.yaml: key 'gtao.{name}' = {value!r}: expected {option.expected()}"


@pytest.mark.parametrize("name", list(PIPELINE_OPTIONS))
def test_every_pipeline_option_is_checked_by_every_entry_point(name):
    option = PIPELINE_OPTIONS[name]
    for value in _bad_values(option):
        expected = f"{name} = {value!r}: expected {option.expected()}"
        with pytest.raises(InputError) as info:
            PipelineConfig(**{name: value})
        assert str(info.value) == "PipelineConfig." + expected
        with pytest.raises(ConfigError) as info:
            config_from_dict({name: value}, "c.yaml")
        assert str(info.value) == f"c.yaml: key '{name}' = {value!r}: expected {option.expected()}"


def test_bounds_are_accepted_where_closed():
    """The ends of each range: a closed end is a valid value, an open end is not (the bad values above)."""
    for option in (*GTAO_OPTIONS.values(), *PIPELINE_OPTIONS.values()):
        for end, is_open in ((option.low, option.low_open), (option.high, option.high_open)):
            if end is not None and not is_open:
                assert option.ok(int(end) if option.kind == "int" and math.isfinite(end) else end), (option.name, end)


def test_the_rule_between_options():
    for opts in (dict(occlusion="bitmask"), {}):  # the bitmask is the default model
        with pytest.raises(InputError, match=r"thickness = 0.3: the horizon model's heuristic, which needs occlusion = 'horizon'"):
            gtao(_Z, _N, _K, thickness=0.3, **opts)
    assert gtao(_Z, _N, _K, occlusion="horizon", thickness=0.3).visibility.shape == _Z.shape


def test_docs_options_md_is_current():
    """docs/options.md is generated from the tables: regenerate with `python scripts/make_options_md.py`."""
    assert (ROOT / "docs" / "options.md").read_text() == markdown()


# every other public callable whose parameter is an option: (callable, {parameter: (table, key)})
def _pins():
    from torchocc import GTSO, TemporalAccumulator, gtso
    from torchocc.layouts import Layout
    from torchocc.options import INPUT_OPTIONS
    from torchocc.resample import (
        depth_aware_upsample,
        downsample_back_depth,
        downsample_gbuffer_tensors,
        tile_filter,
    )

    p = PIPELINE_OPTIONS
    return {
        "tile_filter": (tile_filter, {"depth_sigma": p["spatial_depth_sigma"], "normal_power": p["spatial_normal_power"],
                                      "backend": GTAO_OPTIONS["backend"]}),
        "depth_aware_upsample": (depth_aware_upsample, {"depth_sigma": p["upsample_depth_sigma"]}),
        "downsample_gbuffer_tensors": (downsample_gbuffer_tensors, {"mode": p["downsample"]}),
        "downsample_back_depth": (downsample_back_depth, {"mode": p["downsample"]}),
        "TemporalAccumulator": (TemporalAccumulator.__init__, {
            "max_frames": p["temporal_max_frames"], "depth_tolerance": p["temporal_depth_tolerance"],
            "cut_translation": p["temporal_cut_translation"], "cut_rotation_deg": p["temporal_cut_rotation_deg"]}),
        "gtso": (gtso, {"method": p["gtso_method"], "cone_aperture": p["gtso_cone_aperture"],
                        "normalize": p["gtso_normalize"], "lobe_samples": p["gtso_lobe_samples"]}),
        "GTSO": (GTSO.__init__, {"method": p["gtso_method"], "cone_aperture": p["gtso_cone_aperture"],
                                 "normalize": p["gtso_normalize"], "lobe_samples": p["gtso_lobe_samples"]}),
        "Layout": (Layout, {name: option for name, option in INPUT_OPTIONS.items()}),
    }


@pytest.mark.parametrize("name", ["tile_filter", "depth_aware_upsample", "downsample_gbuffer_tensors",
                                  "downsample_back_depth", "TemporalAccumulator", "gtso", "GTSO", "Layout"])
def test_every_public_signature_takes_its_defaults_from_the_table(name):
    """A default written again in a signature drifts from the table (the downsample functions said
    'mean_inv' while the table said 'nearest'): each of these parameters' default is its option's."""
    fn, pins = _pins()[name]
    params = inspect.signature(fn).parameters
    got = {param: params[param].default for param in pins}
    assert got == {param: option.default for param, option in pins.items()}
    if name == "Layout":  # and the dataclass has exactly the table's fields
        assert [f.name for f in dataclasses.fields(fn)] == list(pins)


def test_the_pipeline_passes_every_stage_option_on():
    """Each pipeline option reaches the stage it configures (a stage built with its own default would
    ignore the config): the temporal accumulator's history, tolerance and cuts, GTSO's method,
    aperture and lobe samples."""
    cfg = PipelineConfig(temporal=True, temporal_max_frames=7, temporal_depth_tolerance=0.05,
                         temporal_cut_translation=2.5, temporal_cut_rotation_deg=12.0, gtso_method="cone_cone",
                         gtso_cone_aperture="uludag", gtso_normalize=False, gtso_lobe_samples=8,
                         outputs=("visibility", "specular_occlusion"))
    pipe = torchocc.OcclusionPipeline(cfg)
    t, s = pipe.temporal, pipe.gtso_stage
    assert (t.max_frames, t.depth_tolerance, t.cut_translation, t.cut_rotation_deg) == (7, 0.05, 2.5, 12.0)
    assert (s.method, s.cone_aperture, s.normalize, s.lobe_samples) == ("cone_cone", "uludag", False, 8)
