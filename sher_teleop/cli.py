"""The ``sher-teleop`` command line.

Every subcommand takes ``--params FILE`` (a TOML file of settings) and ``--set dotted.key=value``
(repeatable, over it) to override any value of ``common/defaults.toml``, and ``--zenoh FILE`` for a
Zenoh configuration file (``--config FILE``, its old name, for one release); the network
commands also take ``--connect EP`` / ``--listen EP`` (repeatable), ``--robot-id ID`` and
``--no-multicast``. Errors are one sentence on stderr, exit status 2 (bad usage or
configuration) or 1 (the nodes did not do what was asked).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from pathlib import Path

from common import jsonout
from common.clock import REALTIME_PRIORITY
from common.config import SIM_FAULT_KINDS, Config, load_config, params_overrides
from common.errors import ConfigError, SherTeleopError
from common.modes import MODE_NAMES, Mode
from sher_teleop import __version__
from study.modes import DEFAULT_SEED, HAPTIC, PAPER_MODES, STUDY_MODES

DEFAULT_MODE = Mode.ADAPTIVE_TELEOPERATION.value


class _ZenohFileOldName(argparse.Action):
    """``--config FILE``, the old name of ``--zenoh FILE``: still taken, with a warning, for one release."""

    def __call__(self, parser, namespace, values, option_string=None):
        print("sher-teleop: warning: --config FILE is now --zenoh FILE (the Zenoh configuration); "
              "--config goes in the next release", file=sys.stderr)  # fmt: skip
        setattr(namespace, self.dest, values)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="a TOML file of settings (any values of common/defaults.toml, in its sections) over the defaults",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration value, e.g. --set sim.eye.sclera_stiffness_N_m=400 (repeatable; over --params)",
    )
    parser.add_argument(
        "--zenoh",
        dest="config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh configuration file (JSON5); default: the project's zenoh.json5",
    )
    parser.add_argument(
        "--config", dest="config", type=Path, action=_ZenohFileOldName, metavar="FILE",
        help="the old name of --zenoh (taken, with a warning, until the next release)",
    )  # fmt: skip


def _network(parser: argparse.ArgumentParser, robot_only: bool = False) -> None:
    parser.add_argument(
        "--robot-id", default="sher21", metavar="ID", help="robot id in the key space (default: %(default)s)"
    )
    if robot_only:
        return
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="EP",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    parser.add_argument("--no-multicast", action="store_true", help="turn multicast scouting off (then use --connect)")
    parser.add_argument(
        "--client", action="store_true", help="be a Zenoh client of the router or peer given by --connect"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _insecure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="allow non-loopback endpoints and multicast scouting without TLS certificates: anyone on the "
        "network can then command the robot (use `sher-teleop certs` instead)",
    )


def _realtime(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--realtime",
        type=int,
        default=REALTIME_PRIORITY,
        metavar="PRIO",
        help="SCHED_FIFO priority of the node's threads (default %(default)s; falls back to the normal "
        "scheduler, with a warning, without rtprio rights)",
    )
    group.add_argument(
        "--no-realtime", dest="realtime", action="store_const", const=None, help="use the normal scheduler"
    )


def _drop(text: str) -> tuple[str, float, float]:
    """``DEVICE:AT:FOR`` of ``demo --drop``."""
    parts = text.split(":")
    try:
        device, at, span = parts[0], float(parts[1]), float(parts[2])
    except (IndexError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r}: expected DEVICE:AT:FOR, e.g. hyperion:3:0.5") from None
    if len(parts) != 3 or device not in ("galil", "hyperion", "netft") or not (at >= 0 and span > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: DEVICE is galil, hyperion or netft; AT >= 0 and FOR > 0 seconds")
    return device, at, span


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


def _leader_id(text: str) -> str:
    from common.keys import check_id

    try:
        return check_id("leader id", text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def load_zenoh_config(path: Path | None):
    """Parse a Zenoh configuration file, with a clear error if it is missing or invalid."""
    from bridge.session import build_config

    return build_config(path)


def _sub(sub, name: str, help: str, description: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help, description=description)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sher-teleop",
        description="Teleoperation of the Steady-Hand Eye Robot (SHER 2.1) with adaptive sclera force control.",
    )
    parser.add_argument("--version", action="version", version=f"sher-teleop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = _sub(
        sub,
        "demo",
        "follower and leader as two processes on loopback with the simulated devices; prints a summary",
        "Start the follower and the leader as two processes over Zenoh on loopback with the simulated SHER "
        "and Omni (its simulated surgeon follows a vessel), watch them, and print a latency and sclera force "
        "summary.",
    )
    p.add_argument(
        "--duration", type=_positive, default=20.0, metavar="S", help="seconds to run (default: %(default)s)"
    )
    p.add_argument("--mode", choices=MODE_NAMES, default=DEFAULT_MODE, help="control mode (default: %(default)s)")
    p.add_argument("--scale", type=float, default=None, metavar="S", help="leader motion scale in [0.01, 1]")
    p.add_argument("--port", type=int, default=None, help="loopback port of the follower (default: a free one)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--rrd", type=Path, default=Path("demo.rrd"), metavar="FILE", help="rerun recording (default: "
                   "%(default)s)")  # fmt: skip
    p.add_argument("--no-rrd", dest="rrd", action="store_const", const=None, help="do not write a rerun recording")
    p.add_argument("--viewer", action="store_true", help="open a rerun viewer and watch live")
    p.add_argument(
        "--emulated-hardware", action="store_true",
        help="run the follower through the real Galil, HYPERION and Net F/T drivers against their emulators",
    )  # fmt: skip
    p.add_argument(
        "--drop", action="append", type=_drop, default=[], metavar="DEVICE:AT:FOR",
        help="with --emulated-hardware: cut a device's link (galil, hyperion or netft) AT s into the run for FOR s, "
        "then reset as an operator would once it is back (repeatable), e.g. hyperion:3:0.5",
    )  # fmt: skip
    _network(p, robot_only=True)
    _common(p)

    p = _sub(
        sub,
        "follower",
        "the SHER side: the follower node on the (simulated) robot",
        "Run the follower node: the control stack on the simulated SHER 2.1, eye phantom and FBG tool, over Zenoh.",
    )
    p.add_argument("--mode", choices=MODE_NAMES, default=DEFAULT_MODE, help="control mode (default: %(default)s)")
    p.add_argument("--rate", type=_positive, default=None, metavar="HZ", help="control rate (default 1000)")
    p.add_argument(
        "--watchdog-ms", type=_positive, default=None, metavar="MS", help="leader sample age that stops motion (50)"
    )
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--robot", choices=("sim", "galil"), default="sim", help="joint backend (default: sim)")
    p.add_argument("--fbg", choices=("sim", "hyperion"), default="sim", help="FBG tool backend (default: sim)")
    p.add_argument(
        "--handle", choices=("sim", "netft", "galil-analog"), default="sim", help="handle sensor backend (default: sim)"
    )
    _realtime(p)
    _network(p)
    _insecure(p)
    _common(p)

    p = _sub(
        sub,
        "fbg-tare",
        "average the FBG tool's base wavelengths (tool free of contact) into its calibration file",
        "Connect to the HYPERION interrogator ([hardware.hyperion]), average the peak wavelengths of the tool "
        "held free of any contact, and write them as the base wavelengths of its calibration file.",
    )
    p.add_argument("--calibration", default=None, metavar="FILE", help="calibration to start from "
                   "(default: hardware.hyperion.calibration_file)")  # fmt: skip
    p.add_argument("--out", default=None, metavar="FILE", help="where to write (default: the calibration file)")
    p.add_argument("--samples", type=int, default=200, help="peak frames averaged (default: %(default)s)")
    _common(p)

    p = _sub(
        sub,
        "emulate",
        "the emulated lab: Galil, HYPERION and Net F/T emulators on the simulated world, on loopback",
        "Run emulators of the Galil controller, the HYPERION interrogator and the Net F/T box, driven by the "
        "simulated SHER, eye phantom and sensors; prints the follower options that connect to them.",
    )
    devices = ("galil", "hyperion", "netft")
    p.add_argument("--devices", nargs="+", choices=devices, default=list(devices), help="devices to emulate (all)")
    p.add_argument("--galil-port", type=int, default=0, help="TCP and UDP port of the Galil (default: a free one)")
    p.add_argument("--hyperion-port", type=int, default=0, help="HYPERION command port (default: a free one)")
    p.add_argument("--hyperion-peaks-port", type=int, default=0, help="HYPERION peak stream port (default: a free one)")
    p.add_argument("--netft-port", type=int, default=0, help="Net F/T RDT port (default: a free one)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--commands", action="store_true", help="read 'drop DEVICE' and 'restore DEVICE' lines on "
                   "standard input: scripted outages of a device's link")  # fmt: skip
    _common(p)

    p = _sub(
        sub,
        "leader",
        "the Omni side: the leader node with an input device",
        "Run the leader node: input device, clutch and engage, motion scaling, haptic feedback.",
    )
    p.add_argument(
        "--device",
        choices=("sim", "keyboard", "omni", "crtk"),
        default="sim",
        help="input device (default: sim; crtk: a ROS 2 CRTK device over rmw_zenoh, docs/ros2.md)",
    )
    p.add_argument(
        "--ros-topic",
        default=None,
        metavar="NS",
        help="--device crtk: the device's topics' namespace, e.g. /MTMR (measured_cp, operating_state, servo_cf)",
    )
    p.add_argument("--ros-domain", type=int, default=None, metavar="N", help="--device crtk: ROS domain id "
                   "(default: $ROS_DOMAIN_ID, else ros.domain_id = 0)")  # fmt: skip
    p.add_argument("--scale", type=float, default=None, metavar="S", help="motion scale in [0.01, 1] (default 0.2)")
    p.add_argument("--leader-id", default=None, metavar="ID", help="this leader's id (default: host-pid)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    _realtime(p)
    _network(p)
    _insecure(p)
    _common(p)

    p = _sub(sub, "scale", "set the leader's motion scale live", "Set the leader's motion scale; waits for it.")
    p.add_argument("value", type=float, metavar="S", help="new motion scale in [0.01, 1]")
    p.add_argument(
        "--leader", type=_leader_id, default=None, metavar="ID",
        help="whose scale (default: the leader whose certificate --zenoh holds, else the one leader running)",
    )  # fmt: skip
    p.add_argument("--timeout", type=_positive, default=2.0, metavar="S", help="seconds to wait (default: %(default)s)")
    _network(p)
    _common(p)

    p = _sub(sub, "mode", "switch the follower's mode", "Switch the follower's mode (refused while engaged).")
    p.add_argument("value", choices=MODE_NAMES, metavar="MODE", help=", ".join(MODE_NAMES))
    p.add_argument("--timeout", type=_positive, default=2.0, metavar="S", help="seconds to wait (default: %(default)s)")
    _network(p)
    _common(p)

    p = _sub(sub, "reset", "clear the follower's fault", "Clear the follower's fault (then idle: engage anew).")
    p.add_argument("--note", default="", metavar="TEXT", help="why it is safe to reset (logged by the follower)")
    p.add_argument("--rebias", action="store_true", help="first take a new bias of the handle's Net F/T (in fault "
                   "only; the handle must be free), e.g. after the box rebooted")  # fmt: skip
    p.add_argument("--timeout", type=_positive, default=2.0, metavar="S", help="seconds to wait (default: %(default)s)")
    _network(p)
    _common(p)

    p = _sub(sub, "status", "query both nodes' status", "Query the status queryables of the follower and leaders.")
    p.add_argument("--json", action="store_true", help="print the status documents as JSON")
    p.add_argument("--timeout", type=_positive, default=2.0, metavar="S", help="seconds to wait (default: %(default)s)")
    _network(p)
    _common(p)

    p = _sub(
        sub,
        "monitor",
        "live rerun monitor: forces, adaptive controller, latency, loop health, the 3D scene",
        "Subscribe to everything of the robot and log it to rerun: sclera force with the 100/120 mN thresholds, "
        "the adaptive controller's desired force and compliance estimate, tip force, insertion depth, latency and "
        "loss, follower cycle time and deadline misses, scale, haptic force, events, and the robot, tool, eye, "
        "trocar, vessels, tip trail and sclera force arrow in 3D.",
    )
    p.add_argument("--spawn", action="store_true", help="start a local rerun viewer")
    p.add_argument("--connect-viewer", default=None, metavar="URL", help="a viewer on another PC, "
                   "e.g. rerun+http://192.168.1.30:9876/proxy")  # fmt: skip
    p.add_argument("--web", action="store_true", help="serve the web viewer (port 9090, data on port 9876)")
    p.add_argument("--save", type=Path, default=None, metavar="FILE.rrd", help="write a recording (headless)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--series-hz", type=_positive, default=100.0, metavar="HZ", help="time series rate (100)")
    p.add_argument("--scene-hz", type=_positive, default=20.0, metavar="HZ", help="3D scene rate (20)")
    _network(p)
    _common(p)

    p = _sub(
        sub,
        "record",
        "record every follower sample (with the newest leader fields) to CSV or a rosbag2 MCAP bag",
        "Record every measured sample of the follower, one CSV row each with the newest servo_cr and "
        "leader/measured fields, SI units in the column names; counts sequence gaps. Crash-safe: the file "
        "holds everything up to the last 100 ms even after a kill. --format mcap writes the same samples as "
        "a rosbag2 bag (MCAP storage) with CRTK topic names, for ros2 bag, PlotJuggler and Foxglove "
        "(docs/ros2.md).",
    )
    p.add_argument("--out", type=Path, required=True, metavar="PATH", help="the CSV file, or the bag's directory")
    p.add_argument("--format", choices=("csv", "mcap"), default="csv", help="csv (default) or mcap (rosbag2)")
    p.add_argument(
        "--ros-namespace", default=None, metavar="NS",
        help="namespace of the bag's topics (default: the robot id upper-cased, e.g. SHER21)",
    )  # fmt: skip
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--trial", default="1", metavar="LABEL", help="trial marker written in every row (default 1)")
    p.add_argument("--fsync-s", type=_positive, default=1.0, metavar="S",
                   help="confirm the rows on the disk (fsync) at least this often: what a power loss can take "
                   "(default %(default)s s)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _network(p)
    _common(p)

    p = _sub(
        sub,
        "ros",
        "a live ROS 2 view of the follower over rmw_zenoh (no ROS installed): /SHER21/measured_cp and the rest",
        "Publish the follower's state as ROS 2 topics in rmw_zenoh's format (keys, CDR, attachments, liveliness "
        "tokens), the same topics as record --format mcap, at --rate HZ (the newest sample). A separate process "
        "beside the nodes: connect it to the ROS 2 system's rmw_zenoh router (docs/ros2.md).",
    )
    p.add_argument("--rate", type=_positive, default=None, metavar="HZ", help="samples per second (default 100, "
                   "at most 1000)")  # fmt: skip
    p.add_argument(
        "--ros-namespace", default=None, metavar="NS",
        help="namespace of the topics (default: the robot id upper-cased, e.g. SHER21)",
    )  # fmt: skip
    p.add_argument("--ros-domain", type=int, default=None, metavar="N", help="ROS domain id (default: "
                   "$ROS_DOMAIN_ID, else ros.domain_id = 0)")  # fmt: skip
    p.add_argument("--node-name", default="sher_teleop", metavar="NAME", help="ROS node name (default: %(default)s)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _network(p)
    _common(p)

    p = _sub(
        sub,
        "analyze",
        "recordings -> the paper's Table I and Table II (Markdown and CSV)",
        "Split recordings into trials (by the trial and mode columns), compute the per-trial metrics of "
        "Table I (and the tip's tracking error) and the t-test p-values of Table II (equal variance, as "
        "MATLAB ttest2).",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE.csv", help="recordings")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write trials.csv and table1/2.csv|md here")
    _common(p)

    p = _sub(
        sub,
        "router",
        "run a Zenoh router for PCs that cannot reach each other directly",
        "Run a Zenoh router; the nodes connect to it. With --zenoh DIR/router.json5 (sher-teleop certs "
        "--router HOST) and --listen tls/0.0.0.0:7447 it takes mutual-TLS links only and enforces every "
        "role's rules; without certificates it stays on loopback (default listen tcp/127.0.0.1:7447) "
        "unless --insecure.",
    )
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S seconds")
    _network(p)
    _insecure(p)
    _common(p)

    p = _sub(
        sub,
        "certs",
        "make a CA, certificates and mutual-TLS Zenoh configurations for follower, leaders and monitor",
        "Write DIR/ca.pem, and DIR/<name>.pem, .key and .json5 for follower, monitor and each leader (mutual "
        "TLS; access control that starts from deny: the follower alone publishes measured, each leader only "
        "its own servo_cr/<name> stream, the monitor only subscribes and queries; docs/security.md).",
    )
    p.add_argument("directory", type=Path, metavar="DIR", help="where to write them")
    p.add_argument("--leader", action="append", default=[], metavar="NAME",
                   help="a leader (repeatable; default one named 'leader'): run it with --leader-id NAME")  # fmt: skip
    p.add_argument("--operator", action="append", default=[], metavar="NAME",
                   help="an operator (repeatable): may change the mode and reset in any leader's session; "
                   "use DIR/NAME.json5 with `sher-teleop mode` and `reset`")  # fmt: skip
    p.add_argument("--robot-id", default="sher21", metavar="ID", help="robot id the rules name (default: %(default)s)")
    p.add_argument("--host", action="append", default=[], metavar="NAME", help="robot PC name or address (repeatable)")
    p.add_argument("--router", action="append", default=[], metavar="HOST",
                   help="also a router's certificate and DIR/router.json5, for PCs that cannot reach each other: "
                   "the router's name or address (repeatable)")  # fmt: skip
    p.add_argument("--days", type=int, default=825, help="validity (default: %(default)s days)")
    _common(p)

    p = _sub(
        sub,
        "simulate",
        "the follower on the simulated SHER in virtual time with a scripted operator",
        "Run the follower control stack on the simulated SHER 2.1, eye phantom and FBG tool, in one process "
        "and in virtual time. A scripted operator sweeps the tool laterally (increments in the teleoperation "
        "modes, a hand on the handle in the cooperative modes); prints the sclera force summary.",
    )
    p.add_argument("--mode", choices=MODE_NAMES, default=DEFAULT_MODE, help="control mode (default: %(default)s)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="simulated seconds (default: %(default)s)")
    p.add_argument("--all-modes", action="store_true", help="run every mode in turn and print a comparison")
    p.add_argument(
        "--scenario", metavar="NAME", default=None,
        help="run one of the control-law scenarios instead (hold-eye-drift, roll-then-tilt, fast-lateral, "
        "relief-large-error, diagonal-load; parameters sim.scenario.NAME.*); last line JSON",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _common(p)

    p = _sub(
        sub,
        "study",
        "the paper's comparative study in simulation: trials, recordings, Table I/II, figures",
        "Run the vessel-following study in simulation: a simulated surgeon follows the phantom's vessels in "
        "random order, TRIALS times per mode, with the live follower node (and in teleoperation the live "
        "leader node) on a virtual clock. "
        "Writes DIR/trials.csv, DIR/recordings/, DIR/table1.md|csv, DIR/table2.md|csv and DIR/figures/*.png.",
    )
    p.add_argument("--trials", type=int, default=25, metavar="N", help="trials per mode (default: %(default)s)")
    p.add_argument(
        "--modes", nargs="+", default=list(PAPER_MODES), choices=STUDY_MODES, metavar="MODE",
        help=f"modes to compare (default: the paper's four; also {HAPTIC})",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="study seed (default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("study-results"), metavar="DIR", help="output (default: "
                   "%(default)s)")  # fmt: skip
    p.add_argument("--jobs", type=int, default=None, metavar="J", help="worker processes (default: every core)")
    p.add_argument(
        "--scheduler", metavar="ADDRESS", default=None,
        help="run the trials on a Dask distributed cluster, e.g. tcp://10.0.0.5:8786 (workers need the same "
        "sher-teleop installed; results are those of a local run, bit for bit)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _common(p)

    p = _sub(sub, "config", "print the effective configuration", "Print the configuration after --set, as JSON.")
    _common(p)

    p = _sub(sub, "bench", "benchmarks (ratios against a baseline in the same run)", "Benchmarks; last line JSON.")
    bench = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    b = bench.add_parser(
        "cycle",
        help="follower cycle compute time against a bare Clarabel solve of the same QP",
        description="Compute time of one follower cycle (sense, control, QP, command) against one bare "
        "Clarabel update+solve of the same QP, measured in the same run.",
    )
    b.add_argument("--cycles", type=int, default=5000, help="cycles to time (default: %(default)s)")
    b.add_argument(
        "--callgrind", action="store_true",
        help="count instructions per call under valgrind's callgrind instead of timing (noise does not move them; "
        "slow: use --cycles 1000)",
    )  # fmt: skip
    b.add_argument(
        "--robot", choices=("sim", "galil"), default="sim",
        help="galil: the real drivers (Galil, HYPERION, Net F/T) against their emulators, beside the simulated backend",
    )  # fmt: skip
    _common(b)
    b = bench.add_parser(
        "latency",
        help="leader -> follower -> leader round trip against a bare Zenoh ping-pong",
        description="Round trip through the real nodes (two processes, loopback) against a bare Zenoh "
        "ping-pong with the same QoS and payload sizes, in the same run.",
    )
    b.add_argument("--duration", type=_positive, default=20.0, metavar="S", help="seconds (default: %(default)s)")
    b.add_argument(
        "--no-realtime", dest="realtime", action="store_false", help="nodes and baseline on the normal scheduler"
    )
    _common(b)
    b = bench.add_parser(
        "faults",
        help="fault injection with real processes and a TCP relay: network, sensor, drive and internal faults",
        description="Inject leader killed, leader frozen, link stalled, link cut, delay spike and follower restarted "
        "(each must hold within the watchdog plus two cycles, hold still and resume without a jump), then the "
        f"simulated sensor, drive and internal faults of sim.fault.kind ({', '.join(SIM_FAULT_KINDS)}: each must "
        "fault with its reason within its bound, the true tip moving under 0.1 mm beyond a runaway's and the "
        "operator's own motion until the fault is found). Prints a line per injection; the last line is JSON with "
        "the worst figure per kind. About 17 minutes at 20 injections.",
    )
    b.add_argument("--injections", type=int, default=20, help="injections per fault kind (default: %(default)s)")
    _common(b)
    b = bench.add_parser(
        "attacks",
        help="the attacks of docs/security.md against running nodes, with and without certificates",
        description="Wildcard puts, hijack, lockout, another leader id, a cp jump and spoofed measured samples "
        "against a real follower and leader, over mutual TLS (every other certificate attacks) and in the open "
        "configuration; counts the tries that moved the robot, changed a setting, pushed the stylus or locked the "
        "leader out (target 0). Last line JSON.",
    )
    b.add_argument("--tries", type=int, default=20, help="tries per attack kind and attacker (default: %(default)s)")
    b.add_argument("--setup", dest="setups", action="append", choices=("tls", "open"), default=None,
                   help="only this setup (repeatable; default: both)")  # fmt: skip
    _common(b)
    b = bench.add_parser(
        "fuzz",
        help="hypothesis fuzzing of every key the nodes listen on, through the real decoder and core",
        description="Fuzz servo_cr, leader/scale, follower/mode, measured and status payloads through the real "
        "decoders (and servo_cr through a real follower core); reports examples and crashes per key.",
    )
    b.add_argument("--examples", type=int, default=10_000, help="examples per key (default: %(default)s)")
    _common(b)
    b = bench.add_parser(
        "codec",
        help="decode and encode time of each payload kind against a bare msgpack unpackb / packb",
        description="Decode and encode time of each payload kind of the wire codec (validation included) against "
        "a bare msgpack.unpackb / packb of the same bytes in the same run; us per call and ratios. Last line JSON.",
    )
    b.add_argument("--calls", type=int, default=20_000, help="calls per round (default: %(default)s)")
    b.add_argument("--rounds", type=int, default=7, help="rounds, the best is kept (default: %(default)s)")
    _common(b)
    b = bench.add_parser(
        "study",
        help="simulated seconds per wall second of the full default study",
        description="Run the full default study (25 trials x 4 modes, every core) into a temporary directory "
        "and report simulated seconds per wall second (speedup), in all and per core; first, where a simulated "
        "millisecond of one adaptive teleoperation trial goes.",
    )
    b.add_argument("--trials", type=int, default=25, help="trials per mode (default: %(default)s)")
    b.add_argument("--jobs", type=int, default=None, help="worker processes (default: every core)")
    b.add_argument("--breakdown-s", type=float, default=5.0,
                   help="simulated seconds of the per-part breakdown (default: %(default)s)")  # fmt: skip
    _common(b)
    b = bench.add_parser(
        "record",
        help="a recorder's cost per follower sample: rosbag2 MCAP against CSV",
        description="The same rows of a simulated run through the rosbag2 MCAP writer and the CSV writer "
        "(the baseline): us per row, their ratio, the share of a core at 1 kHz.",
    )
    b.add_argument("--rows", type=int, default=5000, help="rows to write (default: %(default)s)")
    _common(b)
    b = bench.add_parser(
        "demo",
        help="the demo through the emulated hardware against the simulated demo (Welch's t-test per figure)",
        description="Pairs of `sher-teleop demo --json` runs, simulated and --emulated-hardware, alternating; per "
        "summary figure the mean and standard deviation of each and Welch's t-test; the sclera force figures are "
        "within noise when no test rejects equality at 5 %; latency as the ratio of round-trip medians. "
        "Last line JSON.",
    )
    b.add_argument("--runs", type=int, default=4, help="runs of each (at least 2; default: %(default)s)")
    b.add_argument("--duration", type=_positive, default=20.0, metavar="S",
                   help="seconds per run (default: %(default)s)")  # fmt: skip
    _common(b)
    b = bench.add_parser(
        "loop",
        help="deadline misses of the follower's 1 kHz loop against a bare sleep loop",
        description="Deadline misses of the follower's loop with the leader running, against a bare sleep "
        "loop of the same period running at the same time.",
    )
    b.add_argument("--duration", type=_positive, default=30.0, metavar="S", help="seconds (default: %(default)s)")
    b.add_argument(
        "--no-realtime", dest="realtime", action="store_false", help="nodes and baseline on the normal scheduler"
    )
    b.add_argument("--ros-view", type=_positive, default=None, metavar="HZ", help="alternate windows of --duration "
                   "with a ROS view at HZ (`sher-teleop ros --rate HZ`'s) switched off and on beside the nodes; "
                   "report the miss rate on / off")  # fmt: skip
    b.add_argument(
        "--rounds",
        type=int,
        default=6,
        help="--ros-view: pairs of windows of --duration, off and on (default: %(default)s)",
    )
    _common(b)
    return parser


def _cmd_simulate(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.simulate import format_summary, run

    if args.scenario is not None:
        from sher_teleop.scenarios import format_scenario, run_scenario

        result = run_scenario(config, args.scenario)
        if not args.json:
            print(format_scenario(result))
        print(jsonout.dumps({k: v for k, v in result.items() if k != "words"}))
        return 0
    if not args.duration > 0:
        raise SherTeleopError("--duration must be a positive number of seconds.")
    modes = list(Mode) if args.all_modes else [Mode(args.mode)]
    summaries = [run(config, mode, args.duration, progress=not args.json) for mode in modes]
    if args.json:
        print(jsonout.dumps(summaries if args.all_modes else summaries[0]))
    else:
        print("\n\n".join(format_summary(s) for s in summaries))
    return 0


def _cmd_config(args: argparse.Namespace, config: Config) -> int:
    import dataclasses
    import json

    # (Python's json: an override of inf is a setting, printed as Infinity so that it reads back, as JSON5 does)
    print(json.dumps(dataclasses.asdict(config), indent=2))
    return 0


def _bench_cycle(args: argparse.Namespace, config: Config) -> None:
    if args.cycles < 100:
        raise SherTeleopError("--cycles must be at least 100 for a meaningful median.")
    if args.callgrind:
        if args.robot != "sim":
            raise SherTeleopError("--callgrind counts the simulated robot's cycle only.")
        from bench import cycle

        try:
            cycle.instructions(list(args.overrides), args.cycles)
        except RuntimeError as exc:
            raise SherTeleopError(str(exc)) from exc
    elif args.robot == "galil":
        from bench import hardware

        hardware.main(config, args.cycles, args.overrides)
    else:
        from bench import cycle

        cycle.main(config, args.cycles)


def _bench(module: str, run) -> Callable[[argparse.Namespace, Config], None]:
    """A benchmark that imports ``bench.<module>`` only when it runs."""

    def start(args: argparse.Namespace, config: Config) -> None:
        run(importlib.import_module(f"bench.{module}"), args, config)

    return start


BENCHES: dict[str, Callable[[argparse.Namespace, Config], None]] = {
    "cycle": _bench_cycle,
    "latency": _bench("latency", lambda m, a, c: m.main(a.duration, a.realtime, a.overrides)),
    "faults": _bench("faults", lambda m, a, c: m.main(a.injections)),
    "attacks": _bench("attacks", lambda m, a, c: m.main(a.tries, tuple(a.setups or ("tls", "open")))),
    "fuzz": _bench("fuzz", lambda m, a, c: m.main(a.examples)),
    "codec": _bench("codec", lambda m, a, c: m.main(a.calls, a.rounds)),
    "demo": _bench("demo", lambda m, a, c: m.main(a.runs, a.duration, a.overrides)),
    "loop": _bench("loop", lambda m, a, c: m.main(a.duration, a.realtime, a.overrides, a.ros_view, a.rounds)),
    "record": _bench("record", lambda m, a, c: m.main(a.rows)),
    "study": _bench("study", lambda m, a, c: m.main(a.trials, a.jobs, a.overrides, a.breakdown_s)),
}


def _cmd_bench(args: argparse.Namespace, config: Config) -> int:
    BENCHES[args.bench](args, config)
    return 0


def _cmd_emulate(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.emulate import run_emulate
    from sher_teleop.process import setup_logging

    setup_logging(getattr(args, "verbose", False))
    return run_emulate(args, config)


def _cmd_fbg_tare(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.fbg_tare import run_fbg_tare

    if args.samples < 1:
        raise SherTeleopError("--samples must be at least 1.")
    return run_fbg_tare(args, config)


def _cmd_demo(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.demo import run_demo

    if args.scale is not None and not 0.01 <= args.scale <= 1.0:
        raise SherTeleopError(f"--scale {args.scale} is outside [0.01, 1].")
    return run_demo(args, args.overrides)


def _cmd_network(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop import tools
    from sher_teleop.process import setup_logging

    setup_logging(args.verbose)
    handlers = {
        "follower": lambda: _nodes().run_follower(args, config),
        "leader": lambda: _nodes().run_leader(args, config),
        "scale": lambda: tools.run_scale(args),
        "mode": lambda: tools.run_mode(args),
        "reset": lambda: tools.run_reset(args),
        "status": lambda: tools.run_status(args),
        "router": lambda: tools.run_router(args),
        "record": lambda: tools.run_record(args),
        "ros": lambda: tools.run_ros(args, config),
        "monitor": lambda: _monitor(args, config),
    }
    try:
        return handlers[args.command]()
    except tools.CommandFailed as exc:
        print(f"sher-teleop {args.command}: {exc}", file=sys.stderr)
        return 1


def _nodes():
    """The nodes' wiring, imported by the two node commands only (the control code's imports)."""
    from sher_teleop import nodes

    return nodes


def _monitor(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.monitor import run_monitor  # rerun is imported by the commands that use it only

    return run_monitor(args, config)


def _option_overrides(args: argparse.Namespace) -> list[str]:
    """Command-line options that are configuration values, as overrides."""
    extra = []
    if getattr(args, "rate", None) is not None:
        extra.append(f"control.rate_hz={args.rate}")
    if getattr(args, "watchdog_ms", None) is not None:
        extra.append(f"control.watchdog_ms={args.watchdog_ms}")
    if args.command == "leader" and args.scale is not None:
        extra.append(f"leader.scale={args.scale}")
    if args.command == "ros" and args.rate is not None:
        extra.append(f"ros.view_rate_hz={args.rate}")
    return extra


def _cmd_study(args: argparse.Namespace, config: Config) -> int:
    from study.runner import format_summary, run_study

    where = f" on the cluster at {args.scheduler}" if args.scheduler else ""
    print(
        f"study: seed {args.seed}, {args.trials} trials x {len(args.modes)} modes{where} -> {args.out}", file=sys.stderr
    )
    summary = run_study(
        args.trials, args.modes, args.seed, args.overrides, args.out, args.jobs, progress=True, scheduler=args.scheduler
    )
    if args.json:
        print(jsonout.dumps({k: v for k, v in summary.items() if k != "results"}, indent=2))
    else:
        print(format_summary(summary))
    return 0 if summary["incomplete"] == 0 else 1


def _cmd_analyze(args: argparse.Namespace, config: Config) -> int:
    from study.analyze import run

    print(run(args.files, args.out, config), end="")
    return 0


def _cmd_certs(args: argparse.Namespace, config: Config) -> int:
    from bridge.certs import make_certs

    for path in make_certs(args.directory, args.host, args.days, leaders=args.leader, robot=args.robot_id,
                           operators=args.operator, router_hosts=args.router):  # fmt: skip
        print(path)
    return 0


HANDLERS = {
    "simulate": _cmd_simulate,
    "config": _cmd_config,
    "bench": _cmd_bench,
    "demo": _cmd_demo,
    "emulate": _cmd_emulate,
    "fbg-tare": _cmd_fbg_tare,
    "certs": _cmd_certs,
    "analyze": _cmd_analyze,
    "study": _cmd_study,
}


QUICK_COMMANDS = frozenset({"scale", "mode", "reset", "status", "router", "certs", "config"})  # no control math


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        given = [*args.overrides, *_option_overrides(args)]
        if args.params is None:
            config = load_config(given)
        else:
            params = params_overrides(args.params)
            try:
                config = load_config([*params, *given])
            except ConfigError as exc:
                load_config(given)  # (a fault of --set's own is said as such; else it is the file's)
                raise ConfigError(f"{args.params}: {exc}") from None
            args.overrides = [*params, *args.overrides]  # (handed on, as --set is, to children and workers)
        if args.config is not None:
            load_zenoh_config(args.config)
        if args.command not in QUICK_COMMANDS:
            from common.threads import single_threaded_math

            single_threaded_math()
        return HANDLERS.get(args.command, _cmd_network)(args, config)
    except SherTeleopError as exc:
        print(f"sher-teleop {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sher-teleop {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
