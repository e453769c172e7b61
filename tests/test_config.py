"""Loading YAML run configurations: every key applied, every bad value reported with the key and the file."""

import pytest
from conftest import ROOT


def test_every_config_in_configs_loads_with_every_key_applied():
    """Each file's keys reach the pipeline (a loader that dropped or renamed one would fail here), and
    a preset expands into its slices and steps unless the file overrides them."""
    import yaml

    from torchocc.config import load_config
    from torchocc.gtao import PRESETS

    files = sorted((ROOT / "configs").glob("*.yaml"))
    assert {f.stem for f in files} >= {"demo", "paper", "quality", "reference"}
    for f in files:
        raw = yaml.safe_load(f.read_text()) or {}
        cfg = load_config(f)
        resolved = cfg.resolved()
        for key, value in raw.items():
            if key == "shading":  # the block's keys, the rest at their defaults
                assert {k: resolved[key][k] for k in value} == value, (f.name, key)
            elif key != "gtao":
                assert resolved[key] == value, (f.name, key)
        gtao = dict(raw.get("gtao") or {})
        expected = {**PRESETS.get(gtao.pop("preset", None), {}), **gtao}
        assert {k: cfg.pipeline.gtao[k] for k in expected} == expected, f.name
    paper = load_config(ROOT / "configs" / "paper.yaml").pipeline
    assert (paper.resolution, paper.spatial, paper.temporal, paper.gtao["noise"]) == (2, True, True, "paper")


@pytest.mark.parametrize(
    "text,match",
    [
        ("gtao:\n  slises: 3\n", r"unknown key 'gtao.slises' \(did you mean 'gtao.slices'\?\); allowed keys: gtao.preset"),
        ("resolutoin: 2\n", r"unknown key 'resolutoin' \(did you mean 'resolution'\?\); allowed keys: gtao, resolution"),
        ("resolution: two\n", r"key 'resolution' = 'two': expected an integer in \[1, 16\]"),
        ("spatial: 1\n", r"key 'spatial' = 1: expected true or false"),
        ("resolution: 0\n", r"key 'resolution' = 0: expected an integer in \[1, 16\]"),
        ("gtao:\n  falloff: 1.5\n", r"key 'gtao.falloff' = 1.5: expected a number in \[0, 1\]"),
        ("gtao:\n  noise: blue\n", r"key 'gtao.noise' = 'blue': expected one of 'none', 'paper', 'r2'"),
        ("gtao:\n  preset: fast\n", r"key 'gtao.preset' = 'fast': expected one of 'low', 'medium'"),
        ("outputs: [visibility, ssr]\n", r"key 'outputs' = \['visibility', 'ssr'\]: expected a list of 'visibility'"),
        ("gtao:\n  steps: many\n", r"key 'gtao.steps' = 'many': expected an integer in \[1, 4096\] or 'all'"),
        ("gtao:\n  clamp: false\n", r"unknown key 'gtao.clamp'"),
        ("gtao:\n  occlusion: bitmask\n  thickness: 0.3\n", r"gtao.thickness = 0.3: the horizon model's heuristic"),
        ("gtao: 3\n", r"key 'gtao' = 3: expected a mapping"),
        ("- a\n- b\n", r"must be a mapping"),
    ],
)
def test_bad_config_values_name_key_file_and_allowed(tmp_path, text, match):
    from torchocc.config import ConfigError, load_config

    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_every_error_of_a_file_is_reported_at_once(tmp_path):
    from torchocc.config import ConfigError, load_config

    path = tmp_path / "two.yaml"
    path.write_text("resolution: 0\ngtao:\n  slises: 3\n  noise: blue\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    lines = str(info.value).splitlines()
    assert len(lines) == 3 and all(line.startswith(f"{path}: ") for line in lines)
    assert "key 'resolution' = 0" in lines[0] and "'gtao.slises' (did you mean 'gtao.slices'?)" in lines[1]
    assert "key 'gtao.noise' = 'blue'" in lines[2]
