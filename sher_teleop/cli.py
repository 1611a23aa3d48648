"""The ``sher-teleop`` command line, built from a table: each command is declared once, beside its
handler, with ``@command`` (its help, description, options and the option groups it shares), and
each benchmark with ``@benchmark``; ``build_parser`` only reads the table.

Every subcommand takes ``--params FILE`` (a TOML file of settings) and ``--set dotted.key=value``
(repeatable, over it) to override any value of ``common/defaults.toml``, and ``--zenoh FILE`` for a
Zenoh configuration file (``--config FILE``, its old name, for one release); the network
commands also take ``--connect EP`` / ``--listen EP`` (repeatable), ``--robot-id ID`` and
``--no-multicast``. Errors are one sentence on stderr, exit status 2 (bad usage or
configuration) or 1 (the nodes did not do what was asked). A handler imports what it needs when
it runs, so that the light commands (``QUICK``) start without the control code or the compiler.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common import jsonout
from common.clock import REALTIME_PRIORITY
from common.config import SIM_FAULT_KINDS, Config, load_config, params_overrides
from common.errors import ConfigError, SherTeleopError
from common.modes import MODE_NAMES, Mode
from sher_teleop import __version__
from study.modes import DEFAULT_SEED, HAPTIC, PAPER_MODES, STUDY_MODES

DEFAULT_MODE = Mode.ADAPTIVE_TELEOPERATION.value

Handler = Callable[[argparse.Namespace, Config], int]


# --- argument types -----------------------------------------------------------------------------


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


# --- options, one at a time and in the groups that commands share -------------------------------


@dataclass(frozen=True)
class Arg:
    """One ``add_argument`` call; ``setting``: the configuration key the option sets when given
    (as ``--set KEY=VALUE`` would, under the overrides of ``--set`` itself)."""

    flags: tuple[str, ...]
    options: dict
    setting: str | None = None

    def add(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(*self.flags, **self.options)


def arg(*flags: str, setting: str | None = None, **options) -> Arg:
    return Arg(flags, options, setting)


def duration(default: float | None = None, what: str = "stop after S seconds") -> Arg:
    return arg("--duration", type=_positive, default=default, metavar="S", help=what)


def as_json(what: str) -> Arg:
    return arg("--json", action="store_true", help=f"print the {what} as JSON")


MODE = arg("--mode", choices=MODE_NAMES, default=DEFAULT_MODE, help="control mode (default: %(default)s)")
TIMEOUT = arg("--timeout", type=_positive, default=2.0, metavar="S", help="seconds to wait (default: %(default)s)")
ROBOT_ID = arg("--robot-id", default="sher21", metavar="ID", help="robot id in the key space (default: %(default)s)")
ROS_NAMESPACE = "namespace of the {} (default: the robot id upper-cased, e.g. SHER21)"
ROS_DOMAIN = "ROS domain id (default: $ROS_DOMAIN_ID, else ros.domain_id = 0)"
NO_REALTIME = arg("--no-realtime", dest="realtime", action="store_false", help="nodes and baseline on the normal "
                  "scheduler")  # fmt: skip


class _ZenohFileOldName(argparse.Action):
    """``--config FILE``, the old name of ``--zenoh FILE``: still taken, with a warning, for one release."""

    def __call__(self, parser, namespace, values, option_string=None):
        print("sher-teleop: warning: --config FILE is now --zenoh FILE (the Zenoh configuration); "
              "--config goes in the next release", file=sys.stderr)  # fmt: skip
        setattr(namespace, self.dest, values)


COMMON = (
    arg("--params", type=Path, default=None, metavar="FILE",
        help="a TOML file of settings (any values of common/defaults.toml, in its sections) over the defaults"),
    arg("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override a configuration value, e.g. --set sim.eye.sclera_stiffness_N_m=400 (repeatable; over --params)"),
    arg("--zenoh", dest="config", type=Path, default=None, metavar="FILE",
        help="Zenoh configuration file (JSON5); default: the project's zenoh.json5"),
    arg("--config", dest="config", type=Path, action=_ZenohFileOldName, metavar="FILE",
        help="the old name of --zenoh (taken, with a warning, until the next release)"),
)  # fmt: skip
NETWORK = (
    ROBOT_ID,
    arg("--connect", action="append", default=[], metavar="EP",
        help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable)"),
    arg("--listen", action="append", default=[], metavar="EP",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)"),
    arg("--no-multicast", action="store_true", help="turn multicast scouting off (then use --connect)"),
    arg("--client", action="store_true", help="be a Zenoh client of the router or peer given by --connect"),
    arg("-v", "--verbose", action="store_true", help="debug logging"),
)  # fmt: skip
INSECURE = (
    arg("--insecure", action="store_true",
        help="allow non-loopback endpoints and multicast scouting without TLS certificates: anyone on the "
        "network can then command the robot (use `sher-teleop certs` instead)"),
)  # fmt: skip


def realtime_priority(text: str) -> int:
    """A SCHED_FIFO priority for ``--realtime``: 2-99 (the node's other threads run one below; Linux
    takes 1-99)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 2 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} is outside 2-99 (SCHED_FIFO priorities are 1-99, and the "
                                         "node's other threads run one below it)")  # fmt: skip
    return value


class _Realtime(Arg):
    """``--realtime PRIO`` and ``--no-realtime``, one excluding the other."""

    def add(self, parser: argparse.ArgumentParser) -> None:
        group = parser.add_mutually_exclusive_group()
        group.add_argument(
            "--realtime",
            type=realtime_priority,
            default=REALTIME_PRIORITY,
            metavar="PRIO",
            help="SCHED_FIFO priority of the node's threads (default %(default)s; falls back to the normal "
            "scheduler, with a warning, without rtprio rights)",
        )
        group.add_argument(
            "--no-realtime", dest="realtime", action="store_const", const=None, help="use the normal scheduler"
        )


REALTIME = _Realtime((), {})


# --- the table ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """A subcommand: what ``--help`` says of it, its options in order, and what runs it.

    ``quick``: no control math (the numeric libraries' threads are left alone). ``network``: a
    Zenoh command, which logs and says a ``CommandFailed`` as exit status 1."""

    name: str
    help: str
    description: str
    args: tuple[Arg, ...]
    run: Handler
    quick: bool = False
    network: bool = False

    def settings(self) -> dict[str, str]:
        """Option dest -> the configuration key it sets."""
        return {a.options.get("dest", a.flags[-1].lstrip("-").replace("-", "_")): a.setting
                for a in self.args if a.setting is not None}  # fmt: skip


COMMANDS: dict[str, Command] = {}
BENCHES: dict[str, Command] = {}


def command(name: str, help: str, description: str, *args: Arg, quick: bool = False, network: bool = False,
            table: dict[str, Command] = COMMANDS):  # fmt: skip
    """Declare the decorated handler as the subcommand ``name`` (in ``--help``, in this order)."""

    def register(run: Handler) -> Handler:
        if name in table:
            raise ValueError(f"the command {name!r} is declared twice")
        table[name] = Command(name, help, description, args, run, quick, network)
        return run

    return register


def benchmark(name: str, help: str, description: str, *args: Arg):
    """Declare the decorated function as ``sher-teleop bench name``."""
    return command(name, help, description, *args, *COMMON, table=BENCHES)


def _tools():
    """The network tools (scale, mode, reset, status, router, record, ros)."""
    from sher_teleop import tools

    return tools


def _nodes():
    """The nodes' wiring, imported by the two node commands only (the control code's imports)."""
    from sher_teleop import nodes

    return nodes


@command(
    "demo",
    "follower and leader as two processes on loopback with the simulated devices; prints a summary",
    "Start the follower and the leader as two processes over Zenoh on loopback with the simulated SHER "
    "and Omni (its simulated surgeon follows a vessel), watch them, and print a latency and sclera force "
    "summary.",
    duration(20.0, "seconds to run (default: %(default)s)"),
    MODE,
    arg("--scale", type=float, default=None, metavar="S", help="leader motion scale in [0.01, 1]"),
    arg("--port", type=int, default=None, help="loopback port of the follower (default: a free one)"),
    as_json("summary"),
    arg("--rrd", type=Path, default=Path("demo.rrd"), metavar="FILE", help="rerun recording (default: %(default)s)"),
    arg("--no-rrd", dest="rrd", action="store_const", const=None, help="do not write a rerun recording"),
    arg("--viewer", action="store_true", help="open a rerun viewer and watch live"),
    arg("--emulated-hardware", action="store_true",
        help="run the follower through the real Galil, HYPERION and Net F/T drivers against their emulators"),
    arg("--drop", action="append", type=_drop, default=[], metavar="DEVICE:AT:FOR",
        help="with --emulated-hardware: cut a device's link (galil, hyperion or netft) AT s into the run for FOR s, "
        "then reset as an operator would once it is back (repeatable), e.g. hyperion:3:0.5"),
    ROBOT_ID,
    *COMMON,
)  # fmt: skip
def _cmd_demo(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.demo import run_demo

    if args.scale is not None and not 0.01 <= args.scale <= 1.0:
        raise SherTeleopError(f"--scale {args.scale} is outside [0.01, 1].")
    return run_demo(args, args.overrides)


@command(
    "follower",
    "the SHER side: the follower node on the (simulated) robot",
    "Run the follower node: the control stack on the simulated SHER 2.1, eye phantom and FBG tool, over Zenoh.",
    MODE,
    arg("--rate", type=_positive, default=None, metavar="HZ", help="control rate (default 1000)",
        setting="control.rate_hz"),
    arg("--watchdog-ms", type=_positive, default=None, metavar="MS", help="leader sample age that stops motion (50)",
        setting="control.watchdog_ms"),
    duration(),
    arg("--robot", choices=("sim", "galil"), default="sim", help="joint backend (default: sim)"),
    arg("--fbg", choices=("sim", "hyperion"), default="sim", help="FBG tool backend (default: sim)"),
    arg("--handle", choices=("sim", "netft", "galil-analog"), default="sim",
        help="handle sensor backend (default: sim)"),
    REALTIME, *NETWORK, *INSECURE, *COMMON,
    network=True,
)  # fmt: skip
def _cmd_follower(args: argparse.Namespace, config: Config) -> int:
    return _nodes().run_follower(args, config)


@command(
    "fbg-tare",
    "average the FBG tool's base wavelengths (tool free of contact) into its calibration file",
    "Connect to the HYPERION interrogator ([hardware.hyperion]), average the peak wavelengths of the tool "
    "held free of any contact, and write them as the base wavelengths of its calibration file.",
    arg("--calibration", default=None, metavar="FILE",
        help="calibration to start from (default: hardware.hyperion.calibration_file)"),
    arg("--out", default=None, metavar="FILE", help="where to write (default: the calibration file)"),
    arg("--samples", type=int, default=200, help="peak frames averaged (default: %(default)s)"),
    *COMMON,
)  # fmt: skip
def _cmd_fbg_tare(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.fbg_tare import run_fbg_tare

    if args.samples < 1:
        raise SherTeleopError("--samples must be at least 1.")
    return run_fbg_tare(args, config)


@command(
    "emulate",
    "the emulated lab: Galil, HYPERION and Net F/T emulators on the simulated world, on loopback",
    "Run emulators of the Galil controller, the HYPERION interrogator and the Net F/T box, driven by the "
    "simulated SHER, eye phantom and sensors; prints the follower options that connect to them.",
    arg("--devices", nargs="+", choices=("galil", "hyperion", "netft"), default=["galil", "hyperion", "netft"],
        help="devices to emulate (all)"),
    arg("--galil-port", type=int, default=0, help="TCP and UDP port of the Galil (default: a free one)"),
    arg("--hyperion-port", type=int, default=0, help="HYPERION command port (default: a free one)"),
    arg("--hyperion-peaks-port", type=int, default=0, help="HYPERION peak stream port (default: a free one)"),
    arg("--netft-port", type=int, default=0, help="Net F/T RDT port (default: a free one)"),
    duration(),
    arg("--commands", action="store_true",
        help="read 'drop DEVICE' and 'restore DEVICE' lines on standard input: scripted outages of a device's link"),
    *COMMON,
)  # fmt: skip
def _cmd_emulate(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.emulate import run_emulate
    from sher_teleop.process import setup_logging

    setup_logging(getattr(args, "verbose", False))
    return run_emulate(args, config)


@command(
    "leader",
    "the Omni side: the leader node with an input device",
    "Run the leader node: input device, clutch and engage, motion scaling, haptic feedback.",
    arg("--device", choices=("sim", "keyboard", "omni", "crtk"), default="sim",
        help="input device (default: sim; crtk: a ROS 2 CRTK device over rmw_zenoh, docs/ros2.md)"),
    arg("--ros-topic", default=None, metavar="NS",
        help="--device crtk: the device's topics' namespace, e.g. /MTMR (measured_cp, operating_state, servo_cf)"),
    arg("--ros-domain", type=int, default=None, metavar="N", help="--device crtk: " + ROS_DOMAIN),
    arg("--scale", type=float, default=None, metavar="S", help="motion scale in [0.01, 1] (default 0.2)",
        setting="leader.scale"),
    arg("--leader-id", default=None, metavar="ID", help="this leader's id (default: host-pid)"),
    duration(),
    REALTIME, *NETWORK, *INSECURE, *COMMON,
    network=True,
)  # fmt: skip
def _cmd_leader(args: argparse.Namespace, config: Config) -> int:
    return _nodes().run_leader(args, config)


@command(
    "scale",
    "set the leader's motion scale live",
    "Set the leader's motion scale; waits for it.",
    arg("value", type=float, metavar="S", help="new motion scale in [0.01, 1]"),
    arg("--leader", type=_leader_id, default=None, metavar="ID",
        help="whose scale (default: the leader whose certificate --zenoh holds, else the one leader running)"),
    TIMEOUT, *NETWORK, *COMMON,
    quick=True, network=True,
)  # fmt: skip
def _cmd_scale(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_scale(args)


@command(
    "mode",
    "switch the follower's mode",
    "Switch the follower's mode (refused while engaged).",
    arg("value", choices=MODE_NAMES, metavar="MODE", help=", ".join(MODE_NAMES)),
    TIMEOUT, *NETWORK, *COMMON,
    quick=True, network=True,
)  # fmt: skip
def _cmd_mode(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_mode(args)


@command(
    "reset",
    "clear the follower's fault",
    "Clear the follower's fault (then idle: engage anew).",
    arg("--note", default="", metavar="TEXT", help="why it is safe to reset (logged by the follower)"),
    arg("--rebias", action="store_true", help="first take a new bias of the handle's Net F/T (in fault only; the "
        "handle must be free), e.g. after the box rebooted"),
    TIMEOUT, *NETWORK, *COMMON,
    quick=True, network=True,
)  # fmt: skip
def _cmd_reset(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_reset(args)


@command(
    "status",
    "query both nodes' status",
    "Query the status queryables of the follower and leaders.",
    as_json("status documents"), TIMEOUT, *NETWORK, *COMMON,
    quick=True, network=True,
)  # fmt: skip
def _cmd_status(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_status(args)


@command(
    "monitor",
    "live rerun monitor: forces, adaptive controller, latency, loop health, the 3D scene",
    "Subscribe to everything of the robot and log it to rerun: sclera force with the 100/120 mN thresholds, "
    "the adaptive controller's desired force and compliance estimate, tip force, insertion depth, latency and "
    "loss, follower cycle time and deadline misses, scale, haptic force, events, and the robot, tool, eye, "
    "trocar, vessels, tip trail and sclera force arrow in 3D.",
    arg("--spawn", action="store_true", help="start a local rerun viewer"),
    arg("--connect-viewer", default=None, metavar="URL",
        help="a viewer on another PC, e.g. rerun+http://192.168.1.30:9876/proxy"),
    arg("--web", action="store_true", help="serve the web viewer (port 9090, data on port 9876)"),
    arg("--save", type=Path, default=None, metavar="FILE.rrd", help="write a recording (headless)"),
    duration(),
    arg("--series-hz", type=_positive, default=100.0, metavar="HZ", help="time series rate (100)"),
    arg("--scene-hz", type=_positive, default=20.0, metavar="HZ", help="3D scene rate (20)"),
    *NETWORK, *COMMON,
    network=True,
)  # fmt: skip
def _cmd_monitor(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.monitor import run_monitor  # rerun is imported by the commands that use it only

    return run_monitor(args, config)


@command(
    "record",
    "record every follower sample (with the newest leader fields) to CSV or a rosbag2 MCAP bag",
    "Record every measured sample of the follower, one CSV row each with the newest servo_cr and "
    "leader/measured fields, SI units in the column names; counts sequence gaps. Crash-safe: the file "
    "holds everything up to the last 100 ms even after a kill. --format mcap writes the same samples as "
    "a rosbag2 bag (MCAP storage) with CRTK topic names, for ros2 bag, PlotJuggler and Foxglove "
    "(docs/ros2.md).",
    arg("--out", type=Path, required=True, metavar="PATH", help="the CSV file, or the bag's directory"),
    arg("--format", choices=("csv", "mcap"), default="csv", help="csv (default) or mcap (rosbag2)"),
    arg("--ros-namespace", default=None, metavar="NS", help=ROS_NAMESPACE.format("bag's topics")),
    duration(),
    arg("--trial", default="1", metavar="LABEL", help="trial marker written in every row (default 1)"),
    arg("--fsync-s", type=_positive, default=1.0, metavar="S",
        help="confirm the rows on the disk (fsync) at least this often: what a power loss can take "
        "(default %(default)s s)"),
    as_json("summary"), *NETWORK, *COMMON,
    network=True,
)  # fmt: skip
def _cmd_record(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_record(args)


@command(
    "ros",
    "a live ROS 2 view of the follower over rmw_zenoh (no ROS installed): /SHER21/measured_cp and the rest",
    "Publish the follower's state as ROS 2 topics in rmw_zenoh's format (keys, CDR, attachments, liveliness "
    "tokens), the same topics as record --format mcap, at --rate HZ (the newest sample). A separate process "
    "beside the nodes: connect it to the ROS 2 system's rmw_zenoh router (docs/ros2.md).",
    arg("--rate", type=_positive, default=None, metavar="HZ", help="samples per second (default 100, at most 1000)",
        setting="ros.view_rate_hz"),
    arg("--ros-namespace", default=None, metavar="NS", help=ROS_NAMESPACE.format("topics")),
    arg("--ros-domain", type=int, default=None, metavar="N", help=ROS_DOMAIN),
    arg("--node-name", default="sher_teleop", metavar="NAME", help="ROS node name (default: %(default)s)"),
    duration(),
    as_json("summary"), *NETWORK, *COMMON,
    network=True,
)  # fmt: skip
def _cmd_ros(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_ros(args, config)


@command(
    "analyze",
    "recordings -> the paper's Table I and Table II (Markdown and CSV)",
    "Split recordings into trials (by the trial and mode columns), compute the per-trial metrics of "
    "Table I (and the tip's tracking error) and the t-test p-values of Table II (equal variance, as "
    "MATLAB ttest2).",
    arg("files", nargs="+", type=Path, metavar="FILE.csv", help="recordings"),
    arg("--out", type=Path, default=None, metavar="DIR", help="write trials.csv and table1/2.csv|md here"),
    *COMMON,
)  # fmt: skip
def _cmd_analyze(args: argparse.Namespace, config: Config) -> int:
    from study.analyze import run

    print(run(args.files, args.out, config), end="")
    return 0


@command(
    "router",
    "run a Zenoh router for PCs that cannot reach each other directly",
    "Run a Zenoh router; the nodes connect to it. With --zenoh DIR/router.json5 (sher-teleop certs "
    "--router HOST) and --listen tls/0.0.0.0:7447 it takes mutual-TLS links only and enforces every "
    "role's rules; without certificates it stays on loopback (default listen tcp/127.0.0.1:7447) "
    "unless --insecure.",
    duration(), *NETWORK, *INSECURE,
    arg("--realtime", type=realtime_priority, default=None, metavar="PRIO",
        help="run the router's threads at SCHED_FIFO PRIO-1, as the nodes' Zenoh threads (for a router on a PC "
        "of its own; on the robot PC it adds to the real-time load whose throttling stalls the control loop; "
        "default: the normal scheduler)"),
    *COMMON,
    quick=True, network=True,
)  # fmt: skip
def _cmd_router(args: argparse.Namespace, config: Config) -> int:
    return _tools().run_router(args)


@command(
    "certs",
    "make a CA, certificates and mutual-TLS Zenoh configurations for follower, leaders and monitor",
    "Write DIR/ca.pem, and DIR/<name>.pem, .key and .json5 for follower, monitor and each leader (mutual "
    "TLS; access control that starts from deny: the follower alone publishes measured, each leader only "
    "its own servo_cr/<name> stream, the monitor only subscribes and queries; docs/security.md).",
    arg("directory", type=Path, metavar="DIR", help="where to write them"),
    arg("--leader", action="append", default=[], metavar="NAME",
        help="a leader (repeatable; default one named 'leader'): run it with --leader-id NAME"),
    arg("--operator", action="append", default=[], metavar="NAME",
        help="an operator (repeatable): may change the mode and reset in any leader's session; "
        "use DIR/NAME.json5 with `sher-teleop mode` and `reset`"),
    arg("--robot-id", default="sher21", metavar="ID", help="robot id the rules name (default: %(default)s)"),
    arg("--host", action="append", default=[], metavar="NAME", help="robot PC name or address (repeatable)"),
    arg("--router", action="append", default=[], metavar="HOST",
        help="also a router's certificate and DIR/router.json5, for PCs that cannot reach each other: "
        "the router's name or address (repeatable)"),
    arg("--days", type=int, default=825, help="validity (default: %(default)s days)"),
    *COMMON,
    quick=True,
)  # fmt: skip
def _cmd_certs(args: argparse.Namespace, config: Config) -> int:
    from bridge.certs import make_certs

    for path in make_certs(args.directory, args.host, args.days, leaders=args.leader, robot=args.robot_id,
                           operators=args.operator, router_hosts=args.router):  # fmt: skip
        print(path)
    return 0


@command(
    "simulate",
    "the follower on the simulated SHER in virtual time with a scripted operator",
    "Run the follower control stack on the simulated SHER 2.1, eye phantom and FBG tool, in one process "
    "and in virtual time. A scripted operator sweeps the tool laterally (increments in the teleoperation "
    "modes, a hand on the handle in the cooperative modes); prints the sclera force summary.",
    MODE,
    arg("--duration", type=float, default=10.0, metavar="S", help="simulated seconds (default: %(default)s)"),
    arg("--all-modes", action="store_true", help="run every mode in turn and print a comparison"),
    arg("--scenario", metavar="NAME", default=None,
        help="run one of the control-law scenarios instead (hold-eye-drift, roll-then-tilt, fast-lateral, "
        "relief-large-error, diagonal-load; parameters sim.scenario.NAME.*); last line JSON"),
    as_json("summary"), *COMMON,
)  # fmt: skip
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


@command(
    "study",
    "the paper's comparative study in simulation: trials, recordings, Table I/II, figures",
    "Run the vessel-following study in simulation: a simulated surgeon follows the phantom's vessels in "
    "random order, TRIALS times per mode, with the live follower node (and in teleoperation the live "
    "leader node) on a virtual clock. "
    "Writes DIR/trials.csv, DIR/recordings/, DIR/table1.md|csv, DIR/table2.md|csv and DIR/figures/*.png.",
    arg("--trials", type=int, default=25, metavar="N", help="trials per mode (default: %(default)s)"),
    arg("--modes", nargs="+", default=list(PAPER_MODES), choices=STUDY_MODES, metavar="MODE",
        help=f"modes to compare (default: the paper's four; also {HAPTIC})"),
    arg("--seed", type=int, default=DEFAULT_SEED, help="study seed (default: %(default)s)"),
    arg("--out", type=Path, default=Path("study-results"), metavar="DIR", help="output (default: %(default)s)"),
    arg("--jobs", type=int, default=None, metavar="J", help="worker processes (default: every core)"),
    arg("--scheduler", metavar="ADDRESS", default=None,
        help="run the trials on a Dask distributed cluster, e.g. tcp://10.0.0.5:8786 (workers need the same "
        "sher-teleop installed; results are those of a local run, bit for bit)"),
    as_json("summary"), *COMMON,
)  # fmt: skip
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


@command("config", "print the effective configuration", "Print the configuration after --set, as JSON.", *COMMON,
         quick=True)  # fmt: skip
def _cmd_config(args: argparse.Namespace, config: Config) -> int:
    import dataclasses
    import json

    # (Python's json: an override of inf is a setting, printed as Infinity so that it reads back, as JSON5 does)
    print(json.dumps(dataclasses.asdict(config), indent=2))
    return 0


@command("bench", "benchmarks (ratios against a baseline in the same run)", "Benchmarks; last line JSON.")
def _cmd_bench(args: argparse.Namespace, config: Config) -> int:
    BENCHES[args.bench].run(args, config)
    return 0


def _bench(module: str) -> object:
    """``bench.<module>``, imported only when its benchmark runs."""
    return importlib.import_module(f"bench.{module}")


@benchmark(
    "cycle",
    "follower cycle compute time against a bare Clarabel solve of the same QP",
    "Compute time of one follower cycle (sense, control, QP, command) against one bare "
    "Clarabel update+solve of the same QP, measured in the same run.",
    arg("--cycles", type=int, default=5000, help="cycles to time (default: %(default)s)"),
    arg("--callgrind", action="store_true",
        help="count instructions per call under valgrind's callgrind instead of timing (noise does not move them; "
        "slow: use --cycles 1000)"),
    arg("--robot", choices=("sim", "galil"), default="sim",
        help="galil: the real drivers (Galil, HYPERION, Net F/T) against their emulators, beside the simulated "
        "backend"),
)  # fmt: skip
def _bench_cycle(args: argparse.Namespace, config: Config) -> None:
    if args.cycles < 100:
        raise SherTeleopError("--cycles must be at least 100 for a meaningful median.")
    if args.callgrind:
        if args.robot != "sim":
            raise SherTeleopError("--callgrind counts the simulated robot's cycle only.")
        try:
            _bench("cycle").instructions(list(args.overrides), args.cycles)
        except RuntimeError as exc:
            raise SherTeleopError(str(exc)) from exc
    elif args.robot == "galil":
        _bench("hardware").main(config, args.cycles, args.overrides)
    else:
        _bench("cycle").main(config, args.cycles)


@benchmark(
    "latency",
    "leader -> follower -> leader round trip against a bare Zenoh ping-pong",
    "Round trip through the real nodes (two processes, loopback) against a bare Zenoh "
    "ping-pong with the same QoS and payload sizes, in the same run.",
    duration(20.0, "seconds (default: %(default)s)"),
    NO_REALTIME,
)
def _bench_latency(args: argparse.Namespace, config: Config) -> None:
    _bench("latency").main(args.duration, args.realtime, args.overrides)


@benchmark(
    "faults",
    "fault injection with real processes and a TCP relay: network, sensor, drive and internal faults",
    "Inject leader killed, leader frozen, link stalled, link cut, delay spike and follower restarted "
    "(each must hold within the watchdog plus two cycles, hold still and resume without a jump), then the "
    f"simulated sensor, drive and internal faults of sim.fault.kind ({', '.join(SIM_FAULT_KINDS)}: each must "
    "fault with its reason within its bound, the true tip moving under 0.1 mm beyond a runaway's and the "
    "operator's own motion until the fault is found). Prints a line per injection; the last line is JSON with "
    "the worst figure per kind. About 17 minutes at 20 injections.",
    arg("--injections", type=int, default=20, help="injections per fault kind (default: %(default)s)"),
)
def _bench_faults(args: argparse.Namespace, config: Config) -> None:
    _bench("faults").main(args.injections)


ATTACK_SETUPS = ("tls", "open", "tls-router", "open-router")  # (bench.attacks.SETUPS: tests/test_cli.py checks)


@benchmark(
    "attacks",
    "the attacks of docs/security.md against running nodes, with and without certificates",
    "Wildcard puts, hijack, lockout, another leader id, a cp jump and spoofed measured samples "
    "against a real follower and leader, over mutual TLS (every other certificate attacks) and in the open "
    "configuration, each directly and through a router; counts the tries that moved the robot, changed a "
    "setting, pushed the stylus or locked the leader out (target 0). Then floods of mode and reset requests, "
    "status queries and a second stream, against quiet slices: the follower's rate (target >= 990 Hz) and "
    "missed deadlines (target <= 2x the quiet ones). Last line JSON.",
    arg("--tries", type=int, default=20, help="tries per attack kind and attacker (default: %(default)s)"),
    arg("--setup", dest="setups", action="append", choices=ATTACK_SETUPS, default=None,
        help="only this setup (repeatable; default: all four)"),
)  # fmt: skip
def _bench_attacks(args: argparse.Namespace, config: Config) -> None:
    attacks = _bench("attacks")
    attacks.main(args.tries, tuple(args.setups or attacks.SETUPS))


@benchmark(
    "fuzz",
    "hypothesis fuzzing of every key the nodes listen on, through the real decoder and core",
    "Fuzz servo_cr, leader/scale, follower/mode, measured and status payloads through the real "
    "decoders (and servo_cr through a real follower core); reports examples and crashes per key.",
    arg("--examples", type=int, default=10_000, help="examples per key (default: %(default)s)"),
)
def _bench_fuzz(args: argparse.Namespace, config: Config) -> None:
    _bench("fuzz").main(args.examples)


@benchmark(
    "codec",
    "decode and encode time of each payload kind against a bare msgpack unpackb / packb",
    "Decode and encode time of each payload kind of the wire codec (validation included) against "
    "a bare msgpack.unpackb / packb of the same bytes in the same run; us per call and ratios. Last line JSON.",
    arg("--calls", type=int, default=20_000, help="calls per round (default: %(default)s)"),
    arg("--rounds", type=int, default=7, help="rounds, the best is kept (default: %(default)s)"),
)
def _bench_codec(args: argparse.Namespace, config: Config) -> None:
    _bench("codec").main(args.calls, args.rounds)


@benchmark(
    "study",
    "simulated seconds per wall second of the full default study",
    "Run the full default study (25 trials x 4 modes, every core) into a temporary directory "
    "and report simulated seconds per wall second (speedup), in all and per core; first, where a simulated "
    "millisecond of one adaptive teleoperation trial goes.",
    arg("--trials", type=int, default=25, help="trials per mode (default: %(default)s)"),
    arg("--jobs", type=int, default=None, help="worker processes (default: every core)"),
    arg("--breakdown-s", type=float, default=5.0,
        help="simulated seconds of the per-part breakdown (default: %(default)s)"),
)  # fmt: skip
def _bench_study(args: argparse.Namespace, config: Config) -> None:
    _bench("study").main(args.trials, args.jobs, args.overrides, args.breakdown_s)


@benchmark(
    "record",
    "a recorder's cost per follower sample: rosbag2 MCAP against CSV",
    "The same rows of a simulated run through the rosbag2 MCAP writer and the CSV writer "
    "(the baseline): us per row, their ratio, the share of a core at 1 kHz.",
    arg("--rows", type=int, default=5000, help="rows to write (default: %(default)s)"),
)
def _bench_record(args: argparse.Namespace, config: Config) -> None:
    _bench("record").main(args.rows)


@benchmark(
    "demo",
    "the demo through the emulated hardware against the simulated demo (Welch's t-test per figure)",
    "Pairs of `sher-teleop demo --json` runs, simulated and --emulated-hardware, alternating; per "
    "summary figure the mean and standard deviation of each and Welch's t-test; the sclera force figures are "
    "within noise when no test rejects equality at 5 %; latency as the ratio of round-trip medians. "
    "Last line JSON.",
    arg("--runs", type=int, default=4, help="runs of each (at least 2; default: %(default)s)"),
    duration(20.0, "seconds per run (default: %(default)s)"),
)
def _bench_demo(args: argparse.Namespace, config: Config) -> None:
    _bench("demo").main(args.runs, args.duration, args.overrides)


@benchmark(
    "loop",
    "deadline misses of the follower's 1 kHz loop against a bare sleep loop",
    "Deadline misses of the follower's loop with the leader running, against a bare sleep "
    "loop of the same period running at the same time.",
    duration(30.0, "seconds (default: %(default)s)"),
    NO_REALTIME,
    arg("--ros-view", type=_positive, default=None, metavar="HZ",
        help="alternate windows of --duration with a ROS view at HZ (`sher-teleop ros --rate HZ`'s) switched off "
        "and on beside the nodes; report the miss rate on / off"),
    arg("--rounds", type=int, default=6, help="--ros-view: pairs of windows of --duration, off and on "
        "(default: %(default)s)"),
)  # fmt: skip
def _bench_loop(args: argparse.Namespace, config: Config) -> None:
    _bench("loop").main(args.duration, args.realtime, args.overrides, args.ros_view, args.rounds)


QUICK = frozenset(name for name, c in COMMANDS.items() if c.quick)  # no control math


def build_parser() -> argparse.ArgumentParser:
    """The parser of the table: ``COMMANDS`` in their order, ``bench``'s from ``BENCHES``."""
    parser = argparse.ArgumentParser(
        prog="sher-teleop",
        description="Teleoperation of the Steady-Hand Eye Robot (SHER 2.1) with adaptive sclera force control.",
    )
    parser.add_argument("--version", action="version", version=f"sher-teleop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for c in COMMANDS.values():
        p = sub.add_parser(c.name, help=c.help, description=c.description)
        for a in c.args:
            a.add(p)
        if c.name == "bench":
            benches = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
            for b in BENCHES.values():
                bp = benches.add_parser(b.name, help=b.help, description=b.description)
                for a in b.args:
                    a.add(bp)
    return parser


def load_zenoh_config(path: Path | None):
    """Parse a Zenoh configuration file, with a clear error if it is missing or invalid."""
    from bridge.session import build_config

    return build_config(path)


def _option_overrides(args: argparse.Namespace) -> list[str]:
    """The options given that are configuration values (``Arg.setting``), as overrides."""
    return [f"{key}={getattr(args, dest)}" for dest, key in COMMANDS[args.command].settings().items()
            if getattr(args, dest) is not None]  # fmt: skip


def _run(c: Command, args: argparse.Namespace, config: Config) -> int:
    if not c.network:
        return c.run(args, config)
    from sher_teleop.process import setup_logging
    from sher_teleop.tools import CommandFailed

    setup_logging(args.verbose)
    try:
        return c.run(args, config)
    except CommandFailed as exc:
        print(f"sher-teleop {c.name}: {exc}", file=sys.stderr)
        return 1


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
        if args.command not in QUICK:
            from common.threads import single_threaded_math

            single_threaded_math()
        return _run(COMMANDS[args.command], args, config)
    except SherTeleopError as exc:
        print(f"sher-teleop {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sher-teleop {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
