"""The Zenoh key space of one robot (DESIGN.md, "The wire"; docs/protocol.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import NamedTuple

from common.errors import ConfigError

ID_PATTERN = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")  # robot and leader ids, in keys and in payloads


def check_id(kind: str, value: str) -> str:
    """A robot or leader id: 1-64 of letters, digits, '-' and '_' (safe inside a key)."""
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise ConfigError(f"{kind} {value!r} must be 1-64 letters, digits, '-' or '_'.")
    return value


LEADER, OPERATOR = "leader", "operator"  # who may put a command: the roles of ``Sender``


class Sender(NamedTuple):
    """Who put a command (``follower/mode``, ``follower/reset``): a leader by its id, or an operator
    (a certificate of its own, ``sher-teleop certs --operator NAME``) by name. Taken from the key it
    was put on, which under TLS only that certificate may put on."""

    role: str  # LEADER or OPERATOR
    name: str

    def __str__(self) -> str:
        return f"{self.role} {self.name}"


@dataclass(frozen=True)
class Keys:
    robot: str = "sher21"

    def __post_init__(self) -> None:
        check_id("robot id", self.robot)

    @property
    def root(self) -> str:
        return f"sher/{self.robot}"

    def servo_cr_of(self, leader_id: str) -> str:
        """The command stream of one leader: its id is the last key segment (the access
        control lets each leader certificate put only under its own id)."""
        return f"{self.root}/servo_cr/{check_id('leader id', leader_id)}"

    @property
    def servo_cr_all(self) -> str:
        return f"{self.root}/servo_cr/*"

    @property
    def measured(self) -> str:
        return f"{self.root}/measured"

    def leader_measured_of(self, leader_id: str) -> str:
        return f"{self.root}/leader/measured/{check_id('leader id', leader_id)}"

    @property
    def leader_measured_all(self) -> str:
        return f"{self.root}/leader/measured/*"

    def leader_scale_of(self, leader_id: str) -> str:
        """One leader's motion scale: its own key, so that the access control lets only that leader's
        certificate set it (a leader takes its scale from this key alone)."""
        return f"{self.root}/leader/scale/{check_id('leader id', leader_id)}"

    @property
    def leader_scale_all(self) -> str:
        return f"{self.root}/leader/scale/*"

    def follower_mode_of(self, sender: Sender) -> str:
        """Where ``sender`` puts a mode request: ``follower/mode/<leader-id>`` for a leader,
        ``follower/mode/operator/<name>`` for an operator."""
        return self._command("mode", sender)

    def follower_reset_of(self, sender: Sender) -> str:
        """Where ``sender`` puts a reset request (as ``follower_mode_of``)."""
        return self._command("reset", sender)

    def _command(self, what: str, sender: Sender) -> str:
        name = check_id(f"{sender.role} name", sender.name)
        if sender.role == LEADER:
            return f"{self.root}/follower/{what}/{name}"
        if sender.role == OPERATOR:
            return f"{self.root}/follower/{what}/{OPERATOR}/{name}"
        raise ConfigError(f"a command's sender is a {LEADER} or an {OPERATOR}, not {sender.role!r}")

    @property
    def follower_mode_all(self) -> str:
        return f"{self.root}/follower/mode/**"

    @property
    def follower_reset_all(self) -> str:
        return f"{self.root}/follower/reset/**"

    def sender_of(self, key: str, what: str) -> Sender | None:
        """The sender of a command put on ``key`` (``what``: "mode" or "reset"), if ``key`` is exactly
        a leader's or an operator's key for it (``follower_mode_of``); else None."""
        prefix = f"{self.root}/follower/{what}"
        leader = self.leader_of(key, prefix)
        if leader is not None:
            return Sender(LEADER, leader)
        name = self.leader_of(key, f"{prefix}/{OPERATOR}")
        return None if name is None else Sender(OPERATOR, name)

    @property
    def status_follower(self) -> str:
        return f"{self.root}/status/follower"

    def status_leader_of(self, leader_id: str) -> str:
        return f"{self.root}/status/leader/{check_id('leader id', leader_id)}"

    @property
    def status_all(self) -> str:
        return f"{self.root}/status/**"

    @property
    def alive_follower(self) -> str:
        return f"{self.root}/alive/follower"

    def alive_leader(self, leader_id: str) -> str:
        return f"{self.root}/alive/leader/{check_id('leader id', leader_id)}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    def leader_of(self, key: str, prefix: str) -> str | None:
        """The leader id of ``key`` if it is exactly ``<prefix>/<valid id>`` (e.g. ``prefix`` =
        ``self.root + "/servo_cr"``), else None: a wildcard, a ``$*`` chunk or a longer key is
        never taken for a leader's stream."""
        if not key.startswith(prefix) or key[len(prefix) : len(prefix) + 1] != "/":
            return None
        leader = key[len(prefix) + 1 :]
        return leader if ID_PATTERN.fullmatch(leader) else None
