"""The control-law scenarios of ``simulate --scenario`` meet their targets, at the default sclera and at
its stiffness halved and doubled, on the simulated world with every imperfection on."""

from __future__ import annotations

import json

import pytest

from common.config import load_config
from sher_teleop.cli import main
from sher_teleop.scenarios import SCENARIOS, run_scenario
from tests.helpers import on_both_cores

TARGETS = {  # figure -> its bound, as the issue sets them
    "hold-eye-drift": ("max_toward_sclera_mm_s", 0.01),
    "roll-then-tilt": ("pointing_error_deg", 0.2),
    "fast-lateral": ("direction_error_deg", 0.5),
    "relief-large-error": ("max_insertion_mm_s", 0.05),
    "diagonal-load": ("max_fs_mN", 125.0),
}


STIFFNESS = [100.0, 200.0, 400.0]


def _scenario(name: str, stiffness: float) -> dict:
    return run_scenario(load_config([f"sim.eye.sclera_stiffness_N_m={stiffness}"]), name)


@pytest.fixture(scope="module")
def results() -> dict:
    return on_both_cores(_scenario, [(n, k) for n in sorted(SCENARIOS) for k in STIFFNESS])


@pytest.mark.slow
@pytest.mark.parametrize("stiffness", STIFFNESS)
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_meets_its_target(name, stiffness, results):
    result = results[(name, stiffness)]
    figure, bound = TARGETS[name]
    assert result[figure] <= bound, result
    if name == "fast-lateral":
        assert result["binding_cycles"] > 100 and result["unasked_insertion_mm_s"] <= 0.05
    if name == "hold-eye-drift":
        assert result["hold_cycles"] > 1000 and result["fs_at_release_mN"] > 50.0
    assert result["pass"]


@pytest.mark.slow
def test_axis_activation_lets_a_diagonal_load_past_the_safety_line():
    """The comparison the norm option is for: per axis, a 45 deg load passes 120 mN before either
    component reaches T_s."""
    result = run_scenario(load_config(["sim.scenario.diagonal-load.activation=axis"]), "diagonal-load")
    assert result["max_fs_mN"] > 130.0 and not result["pass"]


def test_the_command_prints_words_and_ends_with_one_json_object(capsys):
    assert main(["simulate", "--scenario", "roll-then-tilt", "--set", "sim.scenario.roll-then-tilt.after_s=0.5"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("scenario roll-then-tilt") and "target" in lines[1]
    result = json.loads(lines[-1])
    assert result["scenario"] == "roll-then-tilt" and "pointing_error_deg" in result


def test_an_unknown_scenario_is_refused_with_the_list(capsys):
    assert main(["simulate", "--scenario", "nope"]) != 0
    err = capsys.readouterr().err
    assert "hold-eye-drift" in err and "nope" in err
