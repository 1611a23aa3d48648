"""Every ``sher-teleop`` command the README and docs/ give runs as written, as far as the command line
can tell without running it: a command in a shell block parses (its options exist, its values are
of their types and choices) and each of its ``--set`` keys is a setting; a synopsis in running text
(``sher-teleop scale S [--leader ID]``) names a real command and only options it has."""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from common.config import DEFAULTS_PATH, ConfigError, _apply
from sher_teleop.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"```(?:sh|bash|shell|console)?\n(.*?)```", re.S)
SPAN = re.compile(r"`(sher-teleop [^`]+)`")


def shell_commands(text: str) -> list[str]:
    """The ``sher-teleop`` lines of the fenced blocks (continuations joined, comments and ``&`` off)."""
    out = []
    for block in BLOCK.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            for part in re.split(r"&&|;|\|\|", re.split(r"\s+#", line)[0]):
                part = part.strip().removeprefix("$ ").rstrip("&").strip()
                if part.startswith("sher-teleop "):
                    out.append(part)
    return out


def documented(find) -> list[tuple[str, str]]:
    return [(page.relative_to(ROOT).as_posix(), cmd) for page in PAGES for cmd in find(page.read_text())]


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return {name: p for action in parser._actions if isinstance(action, argparse._SubParsersAction)
            for name, p in action.choices.items()}  # fmt: skip


def options(parser: argparse.ArgumentParser) -> set[str]:
    return {flag for action in parser._actions for flag in action.option_strings}


def a_setting(key: str) -> str | None:
    """Why ``key`` is not a setting of defaults.toml, or None."""
    tree = tomllib.loads(DEFAULTS_PATH.read_text())
    try:
        _apply(tree, key, None)
    except ConfigError as exc:
        return str(exc)
    return None


def test_the_pages_give_commands_at_all():  # (a regex gone wrong would pass everything below)
    assert len(documented(shell_commands)) >= 25 and len(documented(SPAN.findall)) >= 30
    assert ("README.md", "sher-teleop demo") in documented(shell_commands)


@pytest.mark.parametrize("page, command", documented(shell_commands))
def test_a_documented_command_parses_as_written(page, command):
    argv = shlex.split(command)[1:]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 0, f"{page}: `{command}`: {err.getvalue().strip()}"
            return  # (--help, --version)
    for override in getattr(args, "overrides", []):
        key = override.partition("=")[0]
        assert a_setting(key) is None, f"{page}: `{command}`: {a_setting(key)}"


@pytest.mark.parametrize("page, synopsis", documented(SPAN.findall))
def test_a_synopsis_in_the_text_names_a_command_and_its_options(page, synopsis):
    words = synopsis.split()[1:]
    commands = subparsers(build_parser())
    parser = commands.get(words[0])
    assert parser is not None or words[0].startswith("-"), f"{page}: `{synopsis}`: no command {words[0]!r}"
    if parser is None:
        parser = build_parser()
    inner = subparsers(parser)
    if inner and len(words) > 1:  # bench's: one name, or a list of them (cycle|latency|...)
        names = words[1].replace("\\|", "|").split("|")
        assert names == ["..."] or set(names) <= set(inner), f"{page}: `{synopsis}`: {words[1]!r}"
        if len(names) == 1 and names[0] in inner:
            parser = inner[names[0]]
    known = options(parser)
    for word in words:
        flag = re.match(r"\[?(--?[a-zA-Z][\w-]*)", word)
        if flag:
            assert flag.group(1) in known, f"{page}: `{synopsis}`: no option {flag.group(1)} of {words[0]}"


def test_the_readme_starts_with_the_demo_and_the_ci_test_command():
    """The README's first block: one command that sets up and runs the demo, one that sets up and
    runs the tests, and that test command is the one .ci/run runs."""
    first = BLOCK.findall((ROOT / "README.md").read_text())[0]
    commands = [line for line in first.splitlines() if line and not line.startswith("#")]
    assert len(commands) == 2 and commands[0].endswith("&& sher-teleop demo"), commands
    test_command = commands[1].rsplit("&&", 1)[1].strip()
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines() if line.strip()]
    assert ci[-1] == test_command, (ci[-1], test_command)
    assert commands[0].rsplit("&&", 1)[0] == commands[1].rsplit("&&", 1)[0]  # the same set-up
