"""The ``sher-teleop`` command line.

Every subcommand takes ``--set dotted.key=value`` (repeatable) to override any value of
``common/defaults.toml`` and ``--config FILE`` for a Zenoh configuration file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common.config import Config, load_config
from common.errors import SherTeleopError
from common.modes import MODE_NAMES, Mode
from sher_teleop import __version__

DEFAULT_ZENOH_CONFIG = Path(__file__).resolve().parent.parent / "zenoh.json5"


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration value, e.g. --set sim.eye.sclera_stiffness_N_m=400 (repeatable)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh configuration file (JSON5); default: the project's zenoh.json5",
    )


def load_zenoh_config(path: Path | None):
    """Parse a Zenoh configuration file, with a clear error if it is missing or invalid."""
    import zenoh

    path = path or DEFAULT_ZENOH_CONFIG
    if not path.is_file():
        raise SherTeleopError(f"Zenoh configuration {path} does not exist; pass --config FILE with a JSON5 file.")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError
        raise SherTeleopError(f"Zenoh configuration {path} is not valid: {exc}") from exc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sher-teleop",
        description="Teleoperation of the Steady-Hand Eye Robot (SHER 2.1) with adaptive sclera force control.",
    )
    parser.add_argument("--version", action="version", version=f"sher-teleop {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "simulate",
        help="run the follower on the simulated SHER in virtual time with a scripted operator",
        description=(
            "Run the follower control stack on the simulated SHER 2.1, eye phantom and FBG tool, "
            "in one process and in virtual time. A scripted operator sweeps the tool laterally "
            "(increments in the teleoperation modes, a hand on the handle in the cooperative "
            "modes); prints the sclera force summary."
        ),
    )
    p.add_argument(
        "--mode",
        choices=MODE_NAMES,
        default=Mode.ADAPTIVE_TELEOPERATION.value,
        help="control mode (default: %(default)s)",
    )
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="simulated seconds (default: %(default)s)")
    p.add_argument("--all-modes", action="store_true", help="run every mode in turn and print a comparison")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _common(p)

    p = sub.add_parser(
        "config",
        help="print the effective configuration",
        description="Print the configuration after --set overrides, as JSON.",
    )
    _common(p)

    p = sub.add_parser(
        "bench",
        help="benchmarks (ratios against a baseline measured in the same run)",
        description="Benchmarks. The last line printed is a JSON object.",
    )
    bench = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    b = bench.add_parser(
        "cycle",
        help="follower cycle compute time against a bare Clarabel solve of the same QP",
        description=(
            "Compute time of one follower cycle (sense, control, QP, command) against one bare "
            "Clarabel update+solve of the same QP, measured in the same run."
        ),
    )
    b.add_argument("--cycles", type=int, default=5000, help="cycles to time (default: %(default)s)")
    _common(b)
    return parser


def _cmd_simulate(args: argparse.Namespace, config: Config) -> int:
    from sher_teleop.simulate import format_summary, run

    if not args.duration > 0:
        raise SherTeleopError("--duration must be a positive number of seconds.")
    modes = list(Mode) if args.all_modes else [Mode(args.mode)]
    summaries = [run(config, mode, args.duration, progress=not args.json) for mode in modes]
    if args.json:
        print(json.dumps(summaries if args.all_modes else summaries[0]))
    else:
        print("\n\n".join(format_summary(s) for s in summaries))
    return 0


def _cmd_config(args: argparse.Namespace, config: Config) -> int:
    import dataclasses

    print(json.dumps(dataclasses.asdict(config), indent=2))
    return 0


def _cmd_bench(args: argparse.Namespace, config: Config) -> int:
    from bench import cycle

    if args.bench == "cycle":
        if args.cycles < 100:
            raise SherTeleopError("--cycles must be at least 100 for a meaningful median.")
        cycle.main(config, args.cycles)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = load_config(args.overrides)
        if args.config is not None:
            load_zenoh_config(args.config)
        handler = {"simulate": _cmd_simulate, "config": _cmd_config, "bench": _cmd_bench}[args.command]
        return handler(args, config)
    except SherTeleopError as exc:
        print(f"sher-teleop {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sher-teleop {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
