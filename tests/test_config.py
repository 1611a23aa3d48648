from __future__ import annotations

import pytest

from common.config import load_config, parse_override
from common.errors import ConfigError


def test_defaults_load_and_carry_the_papers_thresholds(config):
    assert config.control.adaptive.activation_N == pytest.approx(0.100)
    assert config.control.adaptive.safety_N == pytest.approx(0.120)
    assert config.qp.tip_speed_max_m_s == pytest.approx(0.005)
    assert config.qp.weight_roll == 0.0
    assert config.control.watchdog_ms <= 50
    assert config.sim.start.depth_m == pytest.approx(0.015)
    assert 100 <= config.sim.eye.sclera_stiffness_N_m <= 300


def test_override_changes_one_value():
    cfg = load_config(
        ["sim.eye.sclera_stiffness_N_m=400", "control.adaptive.tau_s=0.5", "sim.start.stages_m=[0.001, 0, 0]"]
    )
    assert cfg.sim.eye.sclera_stiffness_N_m == 400.0
    assert cfg.control.adaptive.tau_s == 0.5
    assert cfg.sim.start.stages_m == (0.001, 0.0, 0.0)


@pytest.mark.parametrize(
    "override, message",
    [
        ("control.adaptive.tua=1", "unknown configuration key 'control.adaptive.tua'"),
        ("nosection.x=1", "unknown configuration key"),
        ("control=1", "is a section"),
        ("control.rate_hz=fast", "must be a number"),
        ("control.sensor_fault_cycles=1.5", "must be an integer"),
        ("control.rate_hz=-5", "positive"),
        ("control.adaptive.release_N=0.06", "release_N must be below"),
        ("sim.eye.trocar_polar_deg=120", "trocar_polar_deg"),
        ("control.phase_lock_lead_ms=-0.1", "phase_lock_lead_ms must be a finite number >= 0"),
        ("control.phase_lock_lead_ms=1.0", "phase_lock_lead_ms .* must be shorter than the cycle period"),
        ("noequals", "dotted.key=value"),
    ],
)
def test_bad_overrides_are_refused_with_the_key_named(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config([override])


def test_override_values_are_read_as_toml_else_string():
    assert parse_override("a.b=1e-3") == ("a.b", 1e-3)
    assert parse_override("a.b=true") == ("a.b", True)
    assert parse_override("a.b=hello") == ("a.b", "hello")
