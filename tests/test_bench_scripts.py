"""The benchmark scripts' own arithmetic (their timings are never asserted)."""

import importlib.util
import math
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tradeoff():
    return _load("bench_tradeoff")


def _curve(spps, time_per_ray=0.01, error_at_one=0.2):
    # A Monte Carlo curve with time = spp * time_per_ray and MAE = error_at_one / sqrt(spp).
    return [{"spp": s, "time_s": s * time_per_ray, "mesh": {"mae": error_at_one / math.sqrt(s)}} for s in spps]


def test_equal_error_speedup_interpolates_a_power_law_exactly(tradeoff):
    curve = _curve([1, 2, 4, 8, 16, 32, 64])
    # MAE 0.2/sqrt(spp) = 0.05 at spp 16 (a measured point), 0.2/sqrt(10) between 8 and 16:
    # log-log interpolation is exact for a power law.
    at16 = tradeoff.equal_error_speedup(0.02, 0.05, curve)
    assert at16["bound"] == "=" and at16["mc_spp"] == pytest.approx(16) and at16["speedup"] == pytest.approx(0.16 / 0.02)
    at10 = tradeoff.equal_error_speedup(0.05, 0.2 / math.sqrt(10), curve)
    assert at10["bound"] == "=" and at10["mc_spp"] == pytest.approx(10) and at10["speedup"] == pytest.approx(0.1 / 0.05)


def test_equal_error_speedup_bounds_outside_the_curve(tradeoff):
    curve = _curve([1, 2, 4])
    better = tradeoff.equal_error_speedup(0.01, 0.001, curve)  # MC never that close: a lower bound
    assert better["bound"] == ">" and better["speedup"] == pytest.approx(0.04 / 0.01) and better["mc_spp"] == 4
    worse = tradeoff.equal_error_speedup(0.01, 0.5, curve)  # one ray per pixel is already better
    assert worse["bound"] == "<" and worse["speedup"] == pytest.approx(0.01 / 0.01)


def test_summary_psnr_comes_from_the_mean_squared_error(tradeoff):
    per_scene = {
        "a": {"mesh": {"mae": 0.1, "rmse": 0.1, "bias": 0.0}, "time": {"median_s": 1.0, "iqr_s": 0.1}},
        "b": {"mesh": {"mae": 0.0, "rmse": 0.0, "bias": 0.0}, "time": {"median_s": 3.0, "iqr_s": 0.3}},
    }
    s = tradeoff.summarise(per_scene)
    assert s["mesh"]["psnr"] == pytest.approx(10 * math.log10(1 / 0.005))  # mean MSE (0.01 + 0) / 2
    assert s["mesh"]["mae"] == pytest.approx(0.05)
    assert (s["time_s"], s["time_min_s"], s["time_max_s"]) == (2.0, 1.0, 3.0)


def test_gather_floor_reads_one_sample_per_step_and_side():
    speed = _load("bench_speed")
    import torch

    depth = torch.ones(1, 1, 5, 7)
    # every read of an all-ones buffer adds 1: slices x steps x 2 sides reads per pixel
    assert torch.equal(speed.gather_floor(depth, 3, 4), torch.full((1, 35), 24.0))


def test_sequential_gather_reads_the_requested_count_wrapping():
    speed = _load("bench_speed")
    import torch

    depth = torch.arange(6.0).view(1, 1, 2, 3)
    # 8 reads at consecutive addresses wrap after the 6 values: 0+1+2+3+4+5 + 0+1
    assert float(speed.sequential_gather(depth, 8)) == 16.0
    assert float(speed.sequential_gather(depth, 8, torch.arange(6))) == 16.0
    assert float(speed.sequential_gather_fused(depth, 8)) == 16.0
    assert float(speed.sequential_gather(depth, 3)) == 3.0
