"""The command line: --help everywhere, overrides, clear errors, the simulate job."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sher_teleop.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent


def subcommands(parser):
    for action in parser._subparsers._group_actions:
        yield from action.choices.items()


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    names = []
    for name, _ in subcommands(parser):
        names.append(name)
        with pytest.raises(SystemExit) as info:
            main([name, "--help"] if name != "bench" else [name, "cycle", "--help"])
        assert info.value.code == 0
        out = capsys.readouterr().out
        assert "--set" in out and "--params" in out and "--zenoh" in out
    assert {"simulate", "config", "bench"} <= set(names)


def test_simulate_prints_a_json_summary(capsys):
    assert main(["simulate", "--mode", "adaptive-teleoperation", "--duration", "1.5", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["mode"] == "adaptive-teleoperation"
    assert summary["cycles"] == 1500
    assert summary["max_fs_mN"] > 0


def test_config_applies_overrides(capsys):
    assert main(["config", "--set", "sim.eye.sclera_stiffness_N_m=300"]) == 0
    assert json.loads(capsys.readouterr().out)["sim"]["eye"]["sclera_stiffness_N_m"] == 300.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["config", "--set", "sim.eye.nope=1"], "unknown configuration key"),
        (["config", "--zenoh", "/nonexistent.json5"], "does not exist"),
        (["simulate", "--duration", "-1"], "--duration"),
    ],
)
def test_errors_are_one_clear_sentence_and_exit_2(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_invalid_zenoh_config_is_reported(tmp_path, capsys):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 42 ")
    assert main(["config", "--zenoh", str(bad)]) == 2
    assert "is not valid" in capsys.readouterr().err


def test_config_its_old_name_is_still_taken_with_a_warning(tmp_path, capsys):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 42 ")
    assert main(["config", "--config", str(bad)]) == 2  # still read (and refused) under its old name
    err = capsys.readouterr().err
    assert "--config FILE is now --zenoh FILE" in err and "is not valid" in err
    assert main(["config", "--zenoh", str(bad)]) == 2
    assert "now --zenoh" not in capsys.readouterr().err


def test_a_settings_file_sets_any_value_under_set_and_is_handed_on(tmp_path, capsys, monkeypatch):
    mine = tmp_path / "lab.toml"
    mine.write_text('[sim.eye]\nsclera_stiffness_N_m = 400\n[leader]\nscale = 0.3\nregistration_rpy_deg = [0, 0, 5]\n'
                    '[study]\nvessels = 2\n')  # fmt: skip
    assert main(["config", "--params", str(mine), "--set", "leader.scale=0.25"]) == 0
    c = json.loads(capsys.readouterr().out)
    assert c["sim"]["eye"]["sclera_stiffness_N_m"] == 400.0 and c["leader"]["registration_rpy_deg"] == [0, 0, 5]
    assert c["leader"]["scale"] == 0.25  # --set over the file
    import study.runner

    seen = {}
    monkeypatch.setattr(
        study.runner, "run_study", lambda *a, **k: seen.setdefault("overrides", a[3]) and {"incomplete": 0}
    )
    monkeypatch.setattr(study.runner, "format_summary", lambda summary: "")
    main(["study", "--params", str(mine), "--trials", "1", "--out", str(tmp_path / "s")])
    assert {"study.vessels=2", "sim.eye.sclera_stiffness_N_m=400"} <= set(seen["overrides"])  # to every worker


@pytest.mark.parametrize(
    "text, message",
    [
        ("[sim.eye]\nsclera_stifness = 3\n", "unknown configuration key 'sim.eye.sclera_stifness'"),
        ("[sim.operator]\nline_m = [1.0, 2.0]\n", "sim.operator.line_m must hold 3 values, got 2"),
        ("[sim.operator]\ntremor_band_hz = [1.0, 2.0, 3.0]\n", "tremor_band_hz must hold 2 values, got 3"),
        ("[leader]\nscale = 'big'\n", "leader.scale must be a number"),
        ("[leader]\nscale = 5.0\n", "leader.scale must lie in"),
        ("[sim]\neye = 3\n", "'sim.eye' is a section"),
        ("[sim.eye\n", "could not read the settings file"),
        # found by review: these passed, or were said without the file or the key
        ("[study]\nvessels = 1979-05-27T07:32:00Z\n", "study.vessels: a value of type datetime"),
        ('[leader]\n"scale=0.5 #" = 1\n', "is not a setting's name"),
        ('[sim]\n"operator.task" = "line"\n', "is not a setting's name"),
        ("[control.readings]\nhandle_saturation_N = [nan, 100.0, 100.0]\n", "must be a finite number"),
        ("[sim.operator]\nline_m = [inf, 0.0, 0.0]\n", "must be a finite number"),
    ],
)
def test_a_wrong_settings_file_is_one_line_naming_the_file_and_key_and_exit_2(tmp_path, capsys, text, message):
    mine = tmp_path / "lab.toml"
    mine.write_text(text)
    assert main(["config", "--params", str(mine)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(mine) in err and len(err.strip().splitlines()) == 1, err


def test_console_script_runs_as_a_module():
    out = subprocess.run([sys.executable, "-m", "sher_teleop", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "sher-teleop" in out.stdout


@pytest.mark.parametrize("argv", ["scale 0.5 --timeout 0.2", "mode teleoperation --timeout 0.2", "reset --timeout 0.2",
                                  "status"])  # fmt: skip
def test_the_small_clients_do_not_load_the_control_code(argv):
    """On a robot PC whose cores the real-time nodes fill, a client's start-up is mostly its imports
    (numpy, scipy and Pinocchio were most of a second of CPU), so they stay out of it, and so does the
    compiler of the control kernels (numba)."""
    HEAVY = ("numpy", "scipy", "pinocchio", "clarabel", "numba", "llvmlite", "follower", "leader", "sim")
    code = (
        "import sys\nfrom sher_teleop.cli import main\n"
        f"rc = main({argv.split()!r} + ['--connect', 'tcp/127.0.0.1:9', '--no-multicast'])\n"
        f"print(rc, sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r} or m == 'sher_teleop.nodes'))"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.stdout.split("\n")[-2] == "1 []", (result.stdout, result.stderr)  # nothing answered: exit 1


def test_status_names_the_watchdog_trips_and_a_stall_of_the_follower_itself():
    from sher_teleop.tools import status_lines

    def follower(**watchdog):
        return {"mode": "teleoperation", "state": "hold", "leader": None, "scale": 0.2, "sclera_force_mN": 12.0,
                "latency": {}, "rejected": {}, "loop": {"deadline_misses": 3},
                "watchdog": {"timeout_ms": 50.0, "trips": 0, "last_trip_age_ms": None,
                             "last_trip_cycle_gap_ms": None, **watchdog}}  # fmt: skip

    quiet = status_lines({"follower": follower(), "leaders": []}, "sher21")
    assert not any("watchdog" in line for line in quiet)
    silent_leader = status_lines({"follower": follower(trips=2, last_trip_age_ms=50.9, last_trip_cycle_gap_ms=1.0),
                                  "leaders": []}, "sher21")  # fmt: skip
    expected = "  watchdog trips 2; the last: newest leader sample 50.9 ms old, 1.0 ms since the cycle before"
    assert expected in silent_leader
    stalled = status_lines({"follower": follower(trips=4, last_trip_age_ms=51.0, last_trip_cycle_gap_ms=52.0),
                            "leaders": []}, "sher21")  # fmt: skip
    assert any("trips 4" in line and "own loop had stopped" in line for line in stalled)


def test_a_settings_file_hands_on_any_string_intact_and_a_fault_of_set_is_said_as_such(tmp_path, capsys):
    """Found by review: a character outside the BMP came back as its JSON escape, quotes and all; and
    a --set value that conflicts was blamed on the file."""
    mine = tmp_path / "lab.toml"
    topic = '/pedals/\U0001f600 "quoted" back\\slash\tand\x7f'
    text = json.dumps(topic, ensure_ascii=False).replace("\x7f", "\\u007f")  # (TOML: UTF-8 as is, DEL escaped)
    mine.write_text(f"[ros]\noperator_present_topic = {text}\n", encoding="utf-8")
    assert main(["config", "--params", str(mine)]) == 0
    assert json.loads(capsys.readouterr().out)["ros"]["operator_present_topic"] == topic
    combo = tmp_path / "combo.toml"
    combo.write_text("[control.readings]\njoint_stale_ms = 30\n")
    assert main(["config", "--params", str(combo), "--set", "control.readings.resync_gap_ms=40"]) == 0
    capsys.readouterr()
    assert main(["config", "--params", str(combo), "--set", "leader.scale=7"]) == 2
    err = capsys.readouterr().err
    assert "leader.scale must lie in" in err and str(combo) not in err
    assert main(["config", "--set", 'ros.clutch_topic="/a']) == 2  # meant as a string, and not one
    assert "not a valid TOML value" in capsys.readouterr().err


def test_an_option_that_is_a_setting_sets_only_its_own_key():
    """Found when the command line became a table: ``ros --rate HZ`` also set the control rate."""
    from sher_teleop.cli import _option_overrides

    parse = build_parser().parse_args
    assert _option_overrides(parse(["ros", "--rate", "50"])) == ["ros.view_rate_hz=50.0"]
    assert _option_overrides(parse(["follower", "--rate", "500", "--watchdog-ms", "40"])) == [
        "control.rate_hz=500.0", "control.watchdog_ms=40.0"]  # fmt: skip
    assert _option_overrides(parse(["leader", "--scale", "0.1"])) == ["leader.scale=0.1"]
    assert _option_overrides(parse(["demo", "--scale", "0.1"])) == []  # (the demo hands it to its leader)
    assert main(["config", "--set", "control.rate_hz=250"]) == 0


def test_the_table_declares_each_command_once_and_the_attack_setups_are_the_benchs():
    from bench import attacks
    from sher_teleop import cli

    with pytest.raises(ValueError, match="declared twice"):
        cli.command("status", "again", "again")(lambda args, config: 0)
    assert cli.ATTACK_SETUPS == attacks.SETUPS
    assert set(cli.QUICK) == {"scale", "mode", "reset", "status", "router", "certs", "config"}


@pytest.mark.parametrize("command", ["follower", "leader", "router"])
@pytest.mark.parametrize("value", ["0", "-5", "1", "100", "high"])
def test_a_realtime_priority_outside_what_linux_takes_is_refused_in_one_line(command, value, capsys):
    """(Before: 0 and -5 ran every thread at FIFO 1 silently, 100 crashed the follower with a traceback
    after its Zenoh threads had been set to FIFO 99, and a router at 100 would have run above the loop.)"""
    with pytest.raises(SystemExit) as exc:
        main([command, "--realtime", value, "--duration", "0.1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --realtime" in err and "Traceback" not in err
