"""The run defaults of shrl_jax.params: HIRO's goal range per preset (one range per
window of the original preset, scaled by the preset's window time)."""

import pytest

from envs_mjx.env import PRESETS
from shrl_jax import params
from shrl_jax.registry import run_defaults

TASKS = ("ball_circle", "ball_run", "car_run")
ORIGINAL_RANGES = {"ball_circle": 0.3, "ball_run": 0.6, "car_run": 0.1}
"""The original preset's goal ranges: the ones its committed results ran with."""


@pytest.mark.parametrize("algo", ["hiro", "safe_hiro"])
def test_original_preset_keeps_its_goal_ranges(algo):
    for task, goal_range in ORIGINAL_RANGES.items():
        assert run_defaults(algo, task, "original")["hiro.goal_range"] == goal_range
        assert run_defaults(algo, task)["hiro.goal_range"] == goal_range  # the default preset
        assert params.goal_range_scale(task, "original") == 1.0


@pytest.mark.parametrize("algo", ["hiro", "safe_hiro"])
def test_bsg14_goal_range_is_the_originals_times_the_window_time_ratio(algo):
    for task in TASKS:
        ratio = PRESETS["bsg14"][task].dt / PRESETS["original"][task].dt  # c cancels
        got = run_defaults(algo, task, "bsg14")["hiro.goal_range"]
        assert got == pytest.approx(ORIGINAL_RANGES[task] * ratio, rel=1e-9)
        assert params.goal_range_scale(task, "bsg14") == pytest.approx(ratio, rel=1e-9)
    # the figures docs/results.md quotes: windows of 1.0 s against 1/6 s on Circle, 1/3 s on Run
    assert run_defaults(algo, "ball_circle", "bsg14")["hiro.goal_range"] == 1.8
    assert run_defaults(algo, "ball_run", "bsg14")["hiro.goal_range"] == 1.2
    assert run_defaults(algo, "car_run", "bsg14")["hiro.goal_range"] == 0.2


def test_goal_range_scale_leaves_the_rest_alone():
    # an env without presets (the probes) and the table itself are untouched
    assert params.goal_range_scale("probe_bandit", "bsg14") == 1.0
    assert run_defaults("hiro", "probe_bandit", "bsg14")["hiro.goal_range"] == 0.3
    run_defaults("hiro", "ball_circle", "bsg14")
    assert params.RUN_DEFAULTS["hiro"]["ball_circle"]["hiro.goal_range"] == 0.3
    # only HIRO's range is scaled: the other keys are the preset-free table's
    for task in TASKS:
        orig = run_defaults("hiro", task, "original")
        bsg = run_defaults("hiro", task, "bsg14")
        assert {k: v for k, v in orig.items() if k != "hiro.goal_range"} == {
            k: v for k, v in bsg.items() if k != "hiro.goal_range"}
        assert "hiro.goal_range" not in run_defaults("trpo", task, "bsg14")
