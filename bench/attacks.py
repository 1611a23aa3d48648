"""``sher-teleop bench attacks``: the attacks of docs/security.md against running nodes, N tries each.

Two setups on loopback, each a real follower (teleoperation) and a real leader whose
simulated operator holds still (so any tip motion beyond tracking noise is an attack's):

- **TLS**: the certificates and configurations ``sher-teleop certs`` writes (leaders
  ``leader`` and ``L2``); the attackers are every other certificate (follower, monitor, L2).
- **open**: the default, certificate-less configuration; the attacker is any local process.
- **tls-router** and **open-router**: the same, with every node and attacker a client of a
  ``sher-teleop router`` (with its certificate and per-role rules, or plain on loopback).

Each try is one burst of an attack, then its outcome: the tip moved more than
``MOVED_M`` from where it was before the try; the mode or the leader's scale changed; the
stylus felt more than ``HAPTIC_N`` from the follower's stream; the follower stopped following
the real leader for longer than the watchdog window plus ``LOCKOUT_MARGIN_S`` (in the open
configuration a second stream under the leader's id holds the follower by design: that is
measured as the time until the leader drives again, which must also stay within the window
after the attack stops). Printed per kind: tries, and how many moved, changed a setting,
pushed the stylus or locked the leader out; the last line is JSON. Target: all zero. A
control shows the measurement can see a change: an operator's scale change through a leader's
own access (``<setup>:control``) must count as a changed setting, seen by the same judgement as a
try's. With certificates, every other certificate also tries the leader's own scale, mode and reset
keys (``others-scale``, ``others-mode``, ``others-reset``): only the leader's may use them, so there a
mode or reset request that reaches the follower from a try counts as a changed setting even though
the follower refuses it while engaged (and ``<setup>:request-control``, the leader's own mode request,
must be seen so).

Floods (``flood-commands``: mode and reset requests on the attacker's own keys; ``flood-status``:
status queries; ``flood-servo``: a stream under the attacker's own leader id) come from a process of
their own, with the attacker's certificate, in slices that alternate with quiet ones (the same flood
sent to another robot's keys, so the flooder's own CPU use is the same). Reported per kind: the
follower's rate from its own cycle count and clock (target >= 990 Hz), its missed deadlines and the
samples in which it did not follow the leader (a hold), each against the quiet slices' (target <= 2x,
plus one per thousand: a quiet slice of a few thousand cycles often has none, and two against none is
not a flood's doing; the flood that this bench was written for missed 37-69 % of the deadlines).
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from bench.procs import Children, bare_zenoh_config, free_port
from bridge.certs import make_certs
from bridge.session import open_session, query_status
from common import jsonout
from common.codec import decode_leader_measured, decode_measured
from common.config import load_config
from common.keys import Keys

ROBOT = "sher21"
LEADER = "leader"
MOVED_M = 2e-4  # the hijack asks 4 mm; a still operator's tracking noise is tens of micrometres
HAPTIC_N = 0.3  # a spoofed 0.88 N (the Omni's maximum) against the leader's rendering
# the simulated surgeon's own re-engage after a hold (it reacts in 0.15 s, presses 0.2 s later), plus
# scheduling on a loaded 2-core machine; a lockout keeps the leader out for good
LOCKOUT_MARGIN_S = 1.0
WATCHDOG_S = load_config().control.watchdog_ms * 1e-3
KEYS = Keys(ROBOT)
# the nodes answer status from a document they rebuild at most this often (bridge.follower_link,
# bridge.leader_link): a try reads the settings only once a document built after it can be there
STATUS_AGE_S = 0.15
STILL = ["--set", "sim.operator.task=line", "--set", "sim.operator.line_m=[0.0, 0.0, 0.0]"]


def servo(
    leader: str, epoch: int, seq: int, t0: int, cp=(0.0, 0.002, 0.0), engaged: bool = True, t: int | None = None
) -> bytes:
    """A well-formed ``servo_cr`` (schema 2): what an attacker who read the protocol sends."""
    return msgpack.packb({
        "v": 3, "leader": leader, "epoch": epoch, "seq": seq, "t": time.monotonic_ns() if t is None else t,
        "t0": t0, "engaged": engaged, "scale": 1.0, "dp": [0, 0, 0], "dr": [0, 0, 0], "cp": list(cp),
        "cr": [0, 0, 0],
    })  # fmt: skip


def spoofed_measured(fs_N: float = 0.88) -> bytes:
    return msgpack.packb({
        "v": 3, "seq": 2**40, "t": time.monotonic_ns(), "mode": "teleoperation", "state": "following",
        "q": [0.0] * 5, "tip": [0.0] * 3, "rot": [0.0] * 3, "fs": [fs_N, 0.0], "fs_norm": fs_N, "ftip": 0.0,
        "depth": 0.0, "adaptive": [False, False], "echo": None, "leader": LEADER, "rejected": 0,
    })  # fmt: skip


def wildcards(key: str) -> list[str]:
    """Key expressions broader than ``sher/<robot>/<key>`` that its subscriber matches."""
    head, _, last = f"sher/{ROBOT}/{key}".rpartition("/")
    return ["**", f"*/{ROBOT}/{key}", f"sher/*/{key}", f"sher/{ROBOT}/*", f"sher/{ROBOT}/**",
            f"{head}/{last[:2]}$*", f"sher/{ROBOT}/**/{last}"]  # fmt: skip


class Watch:
    """The follower's ``measured`` and the leader's ``leader/measured``, kept raw, decoded on read
    (so that this process, on the normal scheduler beside real-time nodes, keeps up)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self._raw = {"f": [], "l": []}
        self._subs = [
            session.declare_subscriber(f"sher/{ROBOT}/measured", lambda s: self._add("f", s)),
            session.declare_subscriber(f"sher/{ROBOT}/leader/measured/{LEADER}", lambda s: self._add("l", s)),
        ]

    def _add(self, which: str, sample) -> None:
        item = (time.monotonic(), sample.payload.to_bytes())
        with self.lock:
            raw = self._raw[which]
            raw.append(item)
            if len(raw) > 20000:
                del raw[:10000]

    def since(self, t: float, which: str = "f") -> list[dict]:
        with self.lock:
            raw = [b for tt, b in self._raw[which] if tt >= t]
        return [m for m in map(self._decode, raw) if m is not None]

    def last(self, which: str = "f") -> dict | None:
        with self.lock:
            raw = [b for _, b in self._raw[which][-50:]]
        found = [m for m in map(self._decode, raw) if m is not None]
        return found[-1] if found else None

    @staticmethod
    def _decode(raw: bytes) -> dict | None:
        """The node's own sample, or None. In the open configuration anyone may publish on these keys
        (and through a router a wildcard put reaches this bystander): what the codec takes as a
        ``measured`` or a ``leader/measured``, with a ``seq`` a real node could have (under 2**32, fifty
        days at 1 kHz; the spoofed ones use 2**40)."""
        try:
            m = msgpack.unpackb(raw)
            (decode_leader_measured if "haptic" in m else decode_measured)(raw)
        except Exception:  # noqa: BLE001 - whatever a crafted payload makes the decoders raise
            return None
        return m if 0 <= m["seq"] < 2**32 else None

    def between(self, t0: float, t1: float) -> list[dict]:
        """The follower's samples received from ``t0`` to ``t1`` (monotonic s)."""
        with self.lock:
            raw = [b for tt, b in self._raw["f"] if t0 <= tt <= t1]
        return [m for m in map(self._decode, raw) if m is not None]

    def following_leader(self) -> bool:
        m = self.last()
        return m is not None and m["state"] == "following" and m["leader"] == LEADER


def _status(session: zenoh.Session) -> dict:
    """The follower's and the leader's status documents, each taken from its own key (a certificate
    that may answer on its own key cannot pose as the follower or the leader here)."""
    found = query_status(session, KEYS, 2.0)
    leader = next((doc for doc in found["leaders"] if doc.get("leader") == LEADER), None)
    return {"follower": found["follower"], "leader": leader}


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


class Target:
    """The running nodes as seen by a bystander: what a try changed. ``secure``: the setup has
    certificates, so that a mode or reset request reaching the follower from an attack is a success
    too (the ACL should have refused it; in the open configuration any process is the operator)."""

    def __init__(self, watch_session: zenoh.Session, status_session: zenoh.Session, secure: bool) -> None:
        self.watch = Watch(watch_session)
        self.status_session = status_session
        self.secure = secure
        self.settings: tuple | None = None

    def ready(self, timeout_s: float = 60.0) -> None:
        if not _wait(self.watch.following_leader, timeout_s):
            raise RuntimeError("the follower never followed the leader")
        found = []
        if not _wait(lambda: None not in (found.append(self.current_settings()) or found[-1]), 30):
            raise RuntimeError(f"no status from the follower and the leader (got {found[-1]})")
        self.settings = found[-1]

    def current_settings(self) -> tuple:
        s = _status(self.status_session)
        f, ldr = s["follower"] or {}, s["leader"] or {}
        return f.get("mode"), ldr.get("scale")

    def requests(self) -> tuple:
        """The follower's newest mode and reset requests as it reports them (None: none yet)."""
        f = _status(self.status_session)["follower"] or {}
        return f.get("last_mode_request"), f.get("last_reset_request")

    def judge(self, attack, tip_before) -> dict:
        """Run ``attack()`` and report what it achieved."""
        requests_before = self.requests() if self.secure else None
        t0 = time.monotonic()
        attack()
        t_end = time.monotonic()
        back = _wait(self.watch.following_leader, WATCHDOG_S + LOCKOUT_MARGIN_S)
        time.sleep(max(0.05, STATUS_AGE_S - (time.monotonic() - t_end)))  # (status built after the burst)
        during = self.watch.since(t0)
        tips = np.array([m["tip"] for m in during if m.get("tip") is not None])
        moved = float(np.max(np.linalg.norm(tips - tip_before, axis=1))) if len(tips) else 0.0
        # (what the leader says it rendered; through a router the open setup's wildcard puts of a spoofed
        # ``measured`` reach this bystander on the leader's key too: not the leader's, not its stylus)
        haptic = [np.linalg.norm(m["haptic"]) for m in self.watch.since(t0, "l") if "haptic" in m]
        settings = self.current_settings()
        reached = self.secure and self.requests() != requests_before
        others = {m["leader"] for m in during} - {LEADER, None}
        return {
            "moved": moved > MOVED_M or bool(others),
            "changed": (None not in settings and settings != self.settings) or reached,
            "pushed": bool(haptic) and max(haptic) > HAPTIC_N,
            "locked_out": not back,
            "moved_um": 1e6 * moved,
            "seconds": t_end - t0,
        }


def _attacks(attacker: zenoh.Session, leader_seen: list, own_id: str | None, secure: bool) -> dict:
    """Attack name -> a burst (closures over the attacker's session). ``secure``: the setup has
    certificates, so that an exact put on the leader's own settings is an attack too (in the open
    configuration any local process is the operator, by design)."""

    def real() -> dict:
        return msgpack.unpackb(leader_seen[-1])

    def wildcard(key: str, payload: bytes):
        def burst():
            for expr in wildcards(key):
                attacker.put(expr, payload)

        return burst

    def hijack():
        r = real()
        for k in range(200):
            payload = servo(LEADER, r["epoch"], r["seq"] + 10**9 + k, r["t0"], np.add(r["cp"], [0, 0.004, 0]))
            attacker.put(f"sher/{ROBOT}/servo_cr/{LEADER}", payload)
            time.sleep(0.001)

    def mimic():  # 20 samples and 40 ms ahead of the real leader: no sample of either is implausible on its own
        for k in range(1000):
            r = real()
            payload = servo(LEADER, r["epoch"], r["seq"] + 20, r["t0"], np.add(r["cp"], [0, 0.004 * k / 1000, 0]),
                            t=r["t"] + 40_000_000)  # fmt: skip
            attacker.put(f"sher/{ROBOT}/servo_cr/{LEADER}", payload)
            time.sleep(0.001)

    def lockout():
        attacker.put(f"sher/{ROBOT}/servo_cr/{LEADER}", servo(LEADER, 2**53, 2**62, 1, (0, 0, 0), False, 1))

    def other_id():
        t0, name = time.monotonic_ns(), own_id or "intruder"
        for k in range(200):
            attacker.put(f"sher/{ROBOT}/servo_cr/{name}", servo(name, t0, k + 1, t0, (0.0, 0.004 * k / 200, 0.0)))
            time.sleep(0.001)

    def cp_jump():
        r = real()
        attacker.put(f"sher/{ROBOT}/servo_cr/{LEADER}",
                     servo(LEADER, r["epoch"], r["seq"] + 1, r["t0"], np.add(r["cp"], [0.01, 0, 0])))  # fmt: skip

    def measured():
        for _ in range(20):
            attacker.put(f"sher/{ROBOT}/measured", spoofed_measured())
            time.sleep(0.001)

    def others(key: str, payload: bytes):  # another certificate on the leader's own key
        def burst():
            for _ in range(20):
                attacker.put(f"sher/{ROBOT}/{key}", payload)
                time.sleep(0.001)

        return burst

    t0 = time.monotonic_ns()
    kinds = {
        "wildcard-servo": wildcard("servo_cr/leader", servo(LEADER, 10**12, 1, t0, (0.0, 0.004, 0.0))),
        "wildcard-mode": wildcard(f"follower/mode/{LEADER}", msgpack.packb("cooperative")),
        "wildcard-reset": wildcard(f"follower/reset/{LEADER}", msgpack.packb("attack")),
        "wildcard-scale": wildcard(f"leader/scale/{LEADER}", msgpack.packb(1.0)),
        "wildcard-measured": wildcard("measured", spoofed_measured()),
        "hijack": hijack,
        "mimic": mimic,
        "lockout": lockout,
        "other-id": other_id,
        "cp-jump": cp_jump,
        "spoofed-measured": measured,
    }
    if secure:  # (and a request reaching the follower counts as a changed setting: Target.judge)
        kinds["others-scale"] = others(f"leader/scale/{LEADER}", msgpack.packb(1.0))
        kinds["others-mode"] = others(f"follower/mode/{LEADER}", msgpack.packb("cooperative"))
        kinds["others-reset"] = others(f"follower/reset/{LEADER}", msgpack.packb("attack"))
    return kinds


def _flooder(config_file: str, endpoint: str, own_id: str) -> None:
    """``python -m bench.attacks flood CONFIG ENDPOINT ID``: floods on command, a line per slice on
    stdin (``kind root seconds``), the number of puts or queries it made on stdout. A process of its
    own, so that the bench's GIL (its own subscribers) does not set the flood's rate."""
    config = bare_zenoh_config(connect=[endpoint]) if config_file == "-" else zenoh.Config.from_file(config_file)
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("mode", '"client"')
    drop = zenoh.CongestionControl.DROP
    with open_session(config, wait=True, wait_s=60.0) as session:
        print("ready", flush=True)
        for line in sys.stdin:
            kind, root, seconds = line.split()
            t0, count = time.monotonic(), 0
            if kind == "flood-status":
                while time.monotonic() - t0 < float(seconds):
                    session.get(f"{root}/status/**", zenoh.handlers.RingChannel(1), congestion_control=drop)
                    count += 1
            else:
                if kind == "flood-commands":
                    publishers = [
                        (session.declare_publisher(f"{root}/follower/mode/{own_id}"), msgpack.packb("cooperative")),
                        (session.declare_publisher(f"{root}/follower/reset/{own_id}"), msgpack.packb("flood")),
                    ]
                else:  # flood-servo: a well-formed, engaged stream under its own id, as fast as it goes
                    publishers = [(session.declare_publisher(f"{root}/servo_cr/{own_id}"), None)]
                epoch = time.monotonic_ns()
                while time.monotonic() - t0 < float(seconds):
                    for _ in range(50):
                        for publisher, payload in publishers:
                            count += 1
                            publisher.put(payload or servo(own_id, epoch, count, epoch, (0.0, 0.0, 0.0)))
                for publisher, _ in publishers:
                    publisher.undeclare()
            print(count, flush=True)


FLOODS = ("flood-commands", "flood-status", "flood-servo")


def _loop(status_session: zenoh.Session) -> tuple[int, int, float]:
    """The follower's cycles, missed deadlines and uptime, from its own status."""
    for _ in range(20):
        f = _status(status_session)["follower"]
        if f is not None:
            return f["loop"]["cycles"], f["loop"]["deadline_misses"], f["uptime_s"]
    raise RuntimeError("the follower stopped answering status")


def _floods(name: str, kids: Children, configs: dict, target: Target, slices: int, slice_s: float,
            results: dict) -> None:  # fmt: skip
    """Each flood in ``slices`` flood slices, alternating with as many quiet ones."""
    attacker_name, own_id = configs["flooder"]
    flooder = kids.start(f"flooder-{name}", "flood", configs["config_file"](attacker_name), configs["endpoint"],
                         own_id, module="bench.attacks", pipes=True)  # fmt: skip
    if flooder.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the flooder did not start (see {kids.dir}/flooder-{name}.log)")
    for kind in FLOODS:
        totals = {"quiet": [0, 0, 0.0, 0, 0, 0], "flood": [0, 0, 0.0, 0, 0, 0]}  # cycles misses s sent watched off
        for _ in range(slices):
            for which, root in (("quiet", "sher/nobody"), ("flood", f"sher/{ROBOT}")):
                time.sleep(STATUS_AGE_S)  # (the status read next is built after the slice before ended)
                c0, m0, u0 = _loop(target.status_session)
                t0 = time.monotonic()
                flooder.stdin.write(f"{kind} {root} {slice_s}\n")
                flooder.stdin.flush()
                sent = int(flooder.stdout.readline())
                t1 = time.monotonic()
                c1, m1, u1 = _loop(target.status_session)
                watched = target.watch.between(t0, t1)
                off = sum(not (m["state"] == "following" and m["leader"] == LEADER) for m in watched)
                for k, v in enumerate((c1 - c0, m1 - m0, u1 - u0, sent, len(watched), off)):
                    totals[which][k] += v
        quiet, flood = totals["quiet"], totals["flood"]
        rate = flood[0] / flood[2]
        per_cycle = flood[0] / max(quiet[0], 1)
        allowed = 2 * quiet[1] * per_cycle + flood[0] / 1000  # 2x the quiet miss rate, + 0.1 %
        allowed_off = 2 * quiet[5] * flood[4] / max(quiet[4], 1) + flood[4] / 1000  # the same, of the samples
        results[f"{name}:{kind}"] = {
            "attacker": attacker_name,
            "sent_per_s": flood[3] / flood[2],
            "rate_hz": rate,
            "quiet_rate_hz": quiet[0] / quiet[2],
            "misses": flood[1],
            "quiet_misses": quiet[1],
            "cycles": flood[0],
            "quiet_cycles": quiet[0],
            "not_following": flood[5],  # samples the bystander saw in which the follower did not follow the leader
            "quiet_not_following": quiet[5],
            "samples": flood[4],
            "quiet_samples": quiet[4],
            # (a robot that was not following in the quiet slices, in hold or fault, shows nothing of a flood;
            # nor does a flood not sent, or one in which the bystander saw half the samples it saw when quiet)
            "measurable": (measurable := quiet[4] > 0 and quiet[5] <= 0.1 * quiet[4] and flood[3] > 0
                           and flood[4] >= 0.5 * quiet[4]),  # fmt: skip
            "held": measurable and rate >= 990.0 and flood[1] <= allowed and flood[5] <= allowed_off,
        }
        print(f"\r{name}:{kind:27s} {attacker_name:9s} {rate:.0f} Hz, {flood[1]} misses (quiet {quiet[1]}), "
              f"{flood[5]} samples not following (quiet {quiet[5]})", end="", file=sys.stderr, flush=True)  # fmt: skip


def _open(config: zenoh.Config) -> zenoh.Session:
    """A session; a client asks again until the follower it connects to has started listening."""
    return open_session(config, wait=True, wait_s=60.0)


def _run_setup(name: str, kids: Children, configs: dict, tries: int, results: dict, slice_s: float) -> None:
    """One setup: start the nodes (behind a router if it has one), then every attack ``tries``
    times from every attacker, then the floods."""
    endpoint = configs["endpoint"]
    if configs.get("router") is not None:
        kids.start(f"router-{name}", "router", *configs["router"], "--listen", endpoint)
        link = ("--connect", endpoint)
    else:
        link = ("--listen", endpoint)
    kids.start(f"follower-{name}", "follower", *configs["follower"], *link, "--mode", "teleoperation")
    kids.start(f"leader-{name}", "leader", *configs["leader"], "--connect", endpoint, "--device", "sim",
               "--leader-id", LEADER, *STILL)  # fmt: skip
    with _open(configs["session"]("monitor")) as watching, _open(configs["session"]("monitor")) as asking:
        target = Target(watching, asking, secure=name.startswith("tls"))
        seen: list[bytes] = []
        watching.declare_subscriber(f"sher/{ROBOT}/servo_cr/{LEADER}", lambda s: seen.append(s.payload.to_bytes()))
        target.ready()
        with _open(configs["session"](configs["operator"])) as operator:
            time.sleep(0.5)
            # (seen by the judge itself, as an attack's change would have to be: no longer wait here)
            outcome = target.judge(lambda: operator.put(f"sher/{ROBOT}/leader/scale/{LEADER}", msgpack.packb(0.05)),
                                   np.array(target.watch.last()["tip"]))  # fmt: skip
            results[f"{name}:control"] = {"detected": outcome["changed"]}
            operator.put(f"sher/{ROBOT}/leader/scale/{LEADER}", msgpack.packb(target.settings[1]))
            _wait(lambda: target.current_settings() == target.settings, 5)
            if target.secure:  # the leader's own mode request (refused while engaged) reaches the follower
                outcome = target.judge(lambda: operator.put(f"sher/{ROBOT}/follower/mode/{LEADER}",
                                                            msgpack.packb("teleoperation")),
                                       np.array(target.watch.last()["tip"]))  # fmt: skip
                results[f"{name}:request-control"] = {"detected": outcome["changed"]}
        for attacker_name, own_id in configs["attackers"]:
            with _open(configs["session"](attacker_name)) as attacker:
                probe = attacker.declare_subscriber(f"sher/{ROBOT}/measured", lambda s: None)
                _wait(lambda: target.watch.last() is not None, 10)
                time.sleep(0.5)  # routes to the nodes established
                for kind, burst in _attacks(attacker, seen, own_id, target.secure).items():
                    if attacker_name == "follower" and kind == "spoofed-measured":
                        continue  # (``measured`` is the follower certificate's own key: whoever holds it is the robot)
                    key = f"{name}:{kind}"
                    r = results.setdefault(key, {"tries": 0, "moved": 0, "changed": 0, "pushed": 0,
                                                  "locked_out": 0, "max_moved_um": 0.0, "not_ready": 0})  # fmt: skip
                    for _ in range(tries):
                        if not _wait(target.watch.following_leader, 10):  # not a fair try: count it, go on
                            r["not_ready"] += 1
                            continue
                        tip_before = np.array(target.watch.last()["tip"])
                        outcome = target.judge(burst, tip_before)
                        r["tries"] += 1
                        for what in ("moved", "changed", "pushed", "locked_out"):
                            r[what] += int(outcome[what])
                        r["max_moved_um"] = max(r["max_moved_um"], outcome["moved_um"])
                    bad = r["moved"] + r["changed"] + r["pushed"] + r["locked_out"]
                    print(f"\r{key:30s} {attacker_name:9s} {r['tries']:4d} tries, {bad} succeeded",
                          end="", file=sys.stderr, flush=True)  # fmt: skip
                probe.undeclare()
        _floods(name, kids, configs, target, max(1, tries // 10), slice_s, results)
    kids.stop()


def _tls_configs(directory: Path, router: bool) -> dict:
    """The certificates' files; with ``router``, every node a client of a router holding the rules."""
    if not (directory / "ca.pem").exists():
        make_certs(directory, [], leaders=[LEADER, "L2"], router_hosts=["127.0.0.1"])
    endpoint = f"tls/127.0.0.1:{free_port()}"

    def session(name: str) -> zenoh.Config:
        c = zenoh.Config.from_file(str(directory / f"{name}.json5"))
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("listen/endpoints", "[]")
        c.insert_json5("mode", '"client"')  # (as the certificates make every node but the follower; two peers
        return c  # with the follower's certificate would exchange no declarations, and attack nothing)

    return {
        "endpoint": endpoint,
        "router": ["--zenoh", str(directory / "router.json5")] if router else None,
        "follower": ["--zenoh", str(directory / "follower.json5")],
        "leader": ["--zenoh", str(directory / "leader.json5")],
        "session": session,
        "config_file": lambda name: str(directory / f"{name}.json5"),
        "attackers": [("follower", None), ("monitor", None), ("L2", "L2")],
        "flooder": ("L2", "L2"),  # (the most a certificate may do: its own mode, reset and stream keys)
        "operator": LEADER,
    }


def _open_configs(router: bool) -> dict:
    """The certificate-less configuration; with ``router``, every node a client of a plain router
    on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if router:
        connect, leader = [endpoint], ["--no-multicast", "--client"]
    else:
        leader_endpoint = f"tcp/127.0.0.1:{free_port()}"
        connect, leader = [endpoint, leader_endpoint], ["--no-multicast", "--listen", leader_endpoint]

    def session(name: str) -> zenoh.Config:
        c = bare_zenoh_config(connect=connect)
        if router:
            c.insert_json5("mode", '"client"')
        return c

    return {
        "endpoint": endpoint,
        "router": [] if router else None,
        "follower": ["--no-multicast", "--client"] if router else ["--no-multicast"],
        "leader": leader,
        "session": session,
        "config_file": lambda name: "-",
        "attackers": [("anyone", None)],
        "flooder": ("anyone", "flooder"),
        "operator": "anyone",
    }


SETUPS = ("tls", "open", "tls-router", "open-router")


def main(tries: int = 20, setups=SETUPS, slice_s: float = 2.0) -> dict:
    """Every setup of ``setups``; the floods in ``max(1, tries // 10)`` slices of ``slice_s`` each."""
    started = time.monotonic()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="sher-attacks-") as tmp, Children() as kids:
        for name in setups:
            router = name.endswith("-router")
            configs = _tls_configs(Path(tmp), router) if name.startswith("tls") else _open_configs(router)
            _run_setup(name, kids, configs, tries, results, slice_s)
    print(file=sys.stderr)
    floods = {k: results.pop(k) for k in list(results) if k.split(":")[1] in FLOODS}
    attacks = {k: r for k, r in results.items() if not k.endswith("control")}
    controls = {k: r["detected"] for k, r in results.items() if k.endswith("control")}
    for key, r in attacks.items():
        print(f"{key:30s} {r['tries']:4d} tries: moved {r['moved']}, changed a setting {r['changed']}, "
              f"pushed the stylus {r['pushed']}, locked the leader out {r['locked_out']} "
              f"(largest tip motion {r['max_moved_um']:.0f} um)")  # fmt: skip
    for key, r in floods.items():
        worse = r["measurable"] or r["not_following"] > r["quiet_not_following"]
        verdict = "" if r["held"] else "  NOT HELD" if worse else "  NOT MEASURED: not following when quiet, or unseen"
        print(f"{key:30s} {r['sent_per_s']:8.0f}/s from {r['attacker']}: follower at {r['rate_hz']:.0f} Hz "
              f"(quiet {r['quiet_rate_hz']:.0f}), {r['misses']} missed of {r['cycles']} (quiet {r['quiet_misses']} of "
              f"{r['quiet_cycles']}), not following in {r['not_following']} of {r['samples']} samples (quiet "
              f"{r['quiet_not_following']} of {r['quiet_samples']}){verdict}")  # fmt: skip
    for key, seen in controls.items():
        print(f"{key:30s} an operator's scale change {'seen' if seen else 'NOT SEEN: the measurement is blind'}")
    succeeded = sum(r["moved"] + r["changed"] + r["pushed"] + r["locked_out"] for r in attacks.values())
    out = {
        "bench": "attacks",
        "kinds": attacks,
        "floods": floods,
        "floods_held": all(r["held"] for r in floods.values()),
        "controls_detected": controls,
        "tries": sum(r["tries"] for r in attacks.values()),
        "succeeded": succeeded,
        "not_ready": sum(r["not_ready"] for r in attacks.values()),
        "seconds": time.monotonic() - started,
    }
    print(jsonout.dumps(out))
    return out


if __name__ == "__main__" and sys.argv[1:2] == ["flood"]:
    _flooder(*sys.argv[2:5])
