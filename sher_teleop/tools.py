"""``scale``, ``mode``, ``status``, ``router``, ``record``, ``ros``: small clients of the running nodes."""

from __future__ import annotations

import json
import logging
import os
import threading
import time

import zenoh

from bridge.session import query_status
from common import jsonout
from common.clock import stalled_for_the_watchdog
from common.codec import decode_leader_measured, encode_mode, encode_reset, encode_scale
from common.errors import InvalidInput, SherTeleopError
from common.keys import LEADER, OPERATOR, Keys, Sender
from common.messages import SCALE_MAX, SCALE_MIN
from common.modes import Mode
from sher_teleop.process import session_for, setup_realtime, stop_on_signals

log = logging.getLogger("sher")


class CommandFailed(SherTeleopError):
    """The nodes did not do what was asked (exit status 1)."""


def run_scale(args) -> int:
    """``sher-teleop scale S``: set one leader's motion scale on its own key; waits for that leader's
    ``leader/measured`` to carry it."""
    if not SCALE_MIN <= args.value <= SCALE_MAX:
        raise CommandFailed(f"scale {args.value:g} is outside [{SCALE_MIN:g}, {SCALE_MAX:g}]; nothing was sent.")
    keys = Keys(args.robot_id)
    confirmed = threading.Event()
    with session_for(args) as session:
        target = _scale_target(args, session, keys)

        own_key = keys.leader_measured_of(target)  # the ACL lets only the target's certificate put there

        def on_measured(sample: zenoh.Sample) -> None:
            if str(sample.key_expr) != own_key:
                return
            try:
                m = decode_leader_measured(sample.payload.to_bytes())
            except InvalidInput:
                return
            if m.leader == target and abs(m.scale - args.value) < 1e-9:
                confirmed.set()

        sub = session.declare_subscriber(own_key, on_measured)
        deadline = time.monotonic() + args.timeout
        while not confirmed.is_set() and time.monotonic() < deadline:
            session.put(keys.leader_scale_of(target), encode_scale(args.value))  # repeated: a late joiner gets it
            confirmed.wait(0.25)
        sub.undeclare()
    if not confirmed.is_set():
        raise CommandFailed(
            f"leader {target} of robot {keys.robot} did not confirm scale {args.value:g} within {args.timeout:g} s; "
            "is it running and reachable (--connect), and is this its certificate's configuration?"
        )
    print(f"scale {args.value:g} in effect (leader {target})")
    return 0


def certificate_name(config: zenoh.Config) -> str | None:
    """The common name of the certificate a Zenoh configuration connects with (None without one)."""
    try:
        path = json.loads(config.get_json("transport/link/tls/connect_certificate"))
    except Exception:  # noqa: BLE001 - no TLS section: no certificate
        return None
    if not path:
        return None
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        cert = x509.load_pem_x509_certificate(open(path, "rb").read())
    except (OSError, ValueError) as exc:
        raise CommandFailed(f"the configuration's certificate {path} cannot be read: {exc}") from exc
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else None


def certificate_identity(args) -> tuple[str | None, Sender | None]:
    """(the common name of the certificate ``args.config`` connects with, the leader or operator it names):
    (None, None) without certificates."""
    from bridge.certs import sender_of_common_name
    from bridge.session import build_config

    name = certificate_name(build_config(getattr(args, "config", None)))
    return name, None if name is None else sender_of_common_name(name)


def _scale_target(args, session: zenoh.Session, keys: Keys) -> str:
    """Whose scale to set: ``--leader``; else the leader whose certificate this configuration holds (only
    that certificate may put on that leader's scale key); else the one leader running."""
    asked = getattr(args, "leader", None)
    name, sender = certificate_identity(args)
    if name is not None:
        if sender is None or sender.role != LEADER:
            raise CommandFailed(
                f"this configuration's certificate is {name!r}'s: only a leader's own certificate may set its scale "
                "(run this with that leader's configuration, DIR/<leader>.json5)"
            )
        own = sender.name
        if asked is not None and asked != own:
            raise CommandFailed(
                f"this certificate is leader {own}'s: it may set only that leader's scale, not {asked}'s"
            )
        return own
    if asked is not None:
        return asked
    leaders = sorted(d["leader"] for d in query_status(session, keys, 1.0)["leaders"])
    if len(leaders) == 1:
        return leaders[0]
    if not leaders:
        raise CommandFailed(f"no leader of robot {keys.robot} answered; is one running and reachable (--connect)?")
    raise CommandFailed(f"several leaders are running ({', '.join(leaders)}): say which with --leader ID")


DEFAULT_OPERATOR = Sender(OPERATOR, "cli")  # who asks without a certificate (the open configuration)


def command_sender(args) -> Sender:
    """Who this command speaks as, for ``follower/mode`` and ``follower/reset``: the leader or the
    operator whose certificate its configuration holds (only that certificate may put on that key);
    without certificates, the operator ``cli``."""
    name, sender = certificate_identity(args)
    if name is None:
        return DEFAULT_OPERATOR
    if sender is not None:
        return sender
    raise CommandFailed(f"this configuration's certificate is {name!r}'s: only a leader's or an operator's may change "
                        "the mode or reset (sher-teleop certs --operator NAME makes an operator's)")  # fmt: skip


def run_mode(args) -> int:
    keys = Keys(args.robot_id)
    mode = Mode(args.value)
    sender = command_sender(args)
    with session_for(args) as session:
        deadline = time.monotonic() + args.timeout
        sent = False
        while time.monotonic() < deadline:
            status = query_status(session, keys, 0.5)["follower"]
            if status is None:
                time.sleep(0.1)
                continue
            if status.get("mode") == mode.value and sent:
                print(f"mode {mode} in effect (follower {keys.robot}, state {status.get('state')})")
                return 0
            request = status.get("last_mode_request") or {}
            ours = request.get("from") == str(sender)  # (another sender's answer is not this command's)
            if sent and ours and request.get("mode") == mode.value and not request.get("accepted"):
                raise CommandFailed(f"the follower refused mode {mode}: {request.get('reason')}")
            if not sent:
                session.put(keys.follower_mode_of(sender), encode_mode(mode))
                sent = True
            time.sleep(0.05)
    raise CommandFailed(
        f"no follower of robot {keys.robot} confirmed mode {mode} within {args.timeout:g} s; "
        "is it running and reachable (--connect)?"
    )


REBIAS_TIMEOUT_S = 10.0  # a re-bias (bias_samples records of the Net F/T) must be done within this


def run_reset(args) -> int:
    """``sher-teleop reset``: clear the follower's fault; waits for its status to confirm.
    ``--rebias``: first a new bias of the devices that hold one (the Net F/T, the handle free)."""
    keys = Keys(args.robot_id)
    sender = command_sender(args)
    key = keys.follower_reset_of(sender)
    with session_for(args) as session:
        deadline = time.monotonic() + args.timeout
        if getattr(args, "rebias", False):
            first, _, request = _answered_reset(session, keys, key, sender, encode_reset(args.note, rebias=True),
                                                deadline)  # fmt: skip
            if not request.get("rebias"):
                raise CommandFailed(f"the follower refused the re-bias: {request['reason']}")
            print(f"follower {keys.robot}: {request['reason']}")
            _wait_rebiased(session, keys, _rebiases(first), time.monotonic() + REBIAS_TIMEOUT_S)
            deadline = time.monotonic() + args.timeout
        _, status, request = _answered_reset(session, keys, key, sender, encode_reset(args.note), deadline)
        if request["accepted"]:
            print(f"follower {keys.robot}: {request['reason']}; state {status.get('state')}")
            return 0
        raise CommandFailed(f"the follower refused the reset: {request['reason']}")


def _answered_reset(
    session, keys: Keys, key: str, sender: Sender, payload: bytes, deadline: float
) -> tuple[dict, dict, dict]:
    """Put a reset on ``key`` and wait for the follower's answer to ``sender``: (its status before, its
    status then, and ``last_reset_request``)."""
    before, sent, first = 0, False, None
    while time.monotonic() < deadline:
        status = query_status(session, keys, 0.5)["follower"]
        if status is None:
            time.sleep(0.1)
            continue
        request = status.get("last_reset_request") or {"n": 0}
        if not sent:
            before, first = request["n"], status
            session.put(key, payload)
            sent = True
        elif request["n"] > before and request.get("from") == str(sender):  # (not another sender's answer)
            return first, status, request
        time.sleep(0.05)
    raise CommandFailed(
        f"no follower of robot {keys.robot} confirmed the reset in time; is it running and reachable (--connect)?"
    )


def _rebiases(status: dict) -> int:
    return sum(d.get("rebiases", 0) for d in (status.get("devices") or {}).values() if isinstance(d, dict))


def _wait_rebiased(session, keys: Keys, before: int, deadline: float) -> None:
    """Until the devices' re-bias count rises past ``before`` (the count before the request)."""
    while time.monotonic() < deadline:
        now = query_status(session, keys, 0.5)["follower"]
        if now is not None and _rebiases(now) > before:
            print(f"follower {keys.robot}: re-biased")
            return
        refused = [d.get("rebias_refused") for d in ((now or {}).get("devices") or {}).values() if isinstance(d, dict)]
        if any(refused):
            raise CommandFailed(f"the re-bias was not taken: {next(r for r in refused if r)}")
        time.sleep(0.05)
    raise CommandFailed(f"the re-bias was not done within {REBIAS_TIMEOUT_S:g} s; is the Net F/T streaming?")


def _fmt(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def run_status(args) -> int:
    keys = Keys(args.robot_id)
    with session_for(args) as session:
        time.sleep(min(0.3, args.timeout / 2))  # let the scouting find the nodes
        found = query_status(session, keys, args.timeout)
    print(jsonout.dumps(found, indent=2) if args.json else "\n".join(status_lines(found, keys.robot)))
    return 0 if found["follower"] or found["leaders"] else 1


def status_lines(found: dict, robot: str) -> list[str]:
    """``sher-teleop status`` for a person: the follower's and each leader's status documents
    (``bridge.session.query_status``) in a few lines."""
    lines = []
    f = found["follower"]
    if f is None:
        lines.append(f"follower {robot}: not answering")
    else:
        lat = f.get("latency", {})
        lines.append(
            f"follower {robot}: mode {f['mode']}, state {f['state']}, leader {f.get('leader') or '-'}, "
            f"scale {_fmt(f.get('scale'))}, sclera force {_fmt(f.get('sclera_force_mN'), ' mN', 1)}"
        )
        if f.get("fault"):
            lines.append(f"  FAULT: {f['fault']} (clear it with `sher-teleop reset`)")
        for name, device in (f.get("devices") or {}).items():
            if device.get("fault"):
                now = device.get("now", device["fault"])
                lines.append(f"  {name}: " + (f"still in fault: {now}" if now else "good again; a reset is taken now"))
        rtt = f"RTT p50 {_fmt(lat.get('rtt_p50_ms'), ' ms', 3)}, p99 {_fmt(lat.get('rtt_p99_ms'), ' ms', 3)}"
        lines.append(
            f"  latency {rtt}, "
            f"loss {_fmt(lat.get('loss_pct'), ' %')}; rejected {sum(f.get('rejected', {}).values())}; "
            f"loop misses {f.get('loop', {}).get('deadline_misses')}"
        )
        lines.extend(_watchdog_lines(f.get("watchdog") or {}))
    for leader in found["leaders"]:
        lat = leader.get("latency", {})
        lines.append(
            f"leader {leader['leader']}: device {leader['device']}, engaged {leader['engaged']}, "
            f"scale {_fmt(leader['scale'], '', 3)}, RTT p50 {_fmt(lat.get('rtt_p50_ms'), ' ms', 3)}"
            + (f", REFUSED: {leader['refused']}" if leader.get("refused") else "")
            + (f", follower FAULT: {leader['follower_fault']}" if leader.get("follower_fault") else "")
        )
    if not found["leaders"]:
        lines.append("no leader answering")
    for key, why in found.get("refused") or ():
        lines.append(f"refused an answer on {key}: {why} (roles and leader ids are taken from the key only)")
    return lines


def _watchdog_lines(w: dict) -> list[str]:
    """The watchdog's trips, if any, and whether the last one was the follower's own stall."""
    trips = w.get("trips") or 0
    if not trips:
        return []
    age, gap, timeout = w.get("last_trip_age_ms"), w.get("last_trip_cycle_gap_ms"), w.get("timeout_ms")
    line = (f"  watchdog trips {trips}; the last: newest leader sample {_fmt(age, ' ms', 1)} old, "
            f"{_fmt(gap, ' ms', 1)} since the cycle before")  # fmt: skip
    if isinstance(gap, (int, float)) and isinstance(timeout, (int, float)) and stalled_for_the_watchdog(gap, timeout):
        line += " (the follower's own loop had stopped: its computer overloaded? docs/performance.md)"
    return [line]


ROUTER_PORT = 7447


def run_router(args) -> int:
    """A Zenoh router. With ``--zenoh DIR/router.json5`` (``sher-teleop certs --router HOST``) it
    takes mutual-TLS links only and enforces the per-role rules for every node behind it; without
    certificates it refuses a network endpoint unless ``--insecure``, as the nodes do."""
    from bridge.session import build_config

    setup_realtime(args.realtime, loop=False)  # before the session's threads exist: they inherit it
    if not args.listen:  # the router's default port, on loopback: over TLS when the file allows only TLS
        tls_only = build_config(args.config).get_json("transport/link/protocols") == '["tls"]'
        args.listen = [f"{'tls' if tls_only else 'tcp'}/127.0.0.1:{ROUTER_PORT}"]
        args.replace_listen = True  # (instead of the file's: the project's listens on a free loopback port)
    with session_for(args, mode="router", protected=True) as session:
        log.info("zenoh router up (id %s) listening on %s; Ctrl-C to stop", session.zid(), ", ".join(args.listen))
        with stop_on_signals() as stop:
            stop.wait(args.duration)
    return 0


def run_record(args) -> int:
    """``sher-teleop record``: every follower sample to CSV until --duration or Ctrl-C."""
    from bridge import recorder
    from bridge.recording import RecordingWriteError, RowWriter

    keys = Keys(args.robot_id)
    try:
        if args.format == "mcap":
            from bridge.rosbag import BagWriter, default_namespace

            namespace = args.ros_namespace or default_namespace(keys.robot)
            offset_ns = time.time_ns() - time.monotonic_ns()  # the bag's stamps in wall-clock time
            writer = BagWriter(args.out, namespace=namespace, clock_offset_ns=offset_ns)
        else:
            writer = RowWriter(args.out, fsync_s=args.fsync_s)
    except RecordingWriteError as exc:
        raise CommandFailed(str(exc)) from None
    failed = None
    rec = recorder.Recorder(writer, trial=args.trial)
    try:
        with session_for(args, wait=True) as session:
            subs = recorder.attach(session, keys, rec)
            log.info("recording sher/%s to %s; Ctrl-C to stop", keys.robot, args.out)
            with stop_on_signals() as stop:
                try:
                    recorder.wait(stop, args.duration, rec)
                except RecordingWriteError as exc:
                    failed = exc
            for s in subs:  # no sample is taken after this ...
                s.undeclare()
    finally:
        rec.stop()
        try:
            writer.close()  # ... and everything received is written, synced and the file closed
        except RecordingWriteError as exc:
            failed = failed or exc
    summary = rec.summary()
    print(jsonout.dumps(summary) if args.json else recorder.format_summary(summary))
    error = failed or getattr(writer, "error", None)
    if error is not None:
        raise CommandFailed(str(error))
    if summary["rows"] == 0:
        raise CommandFailed(f"no follower samples of robot {keys.robot} arrived; is it running and reachable?")
    return 0


def ros_domain(args, config) -> int:
    """--ros-domain, else $ROS_DOMAIN_ID (as ROS 2 tools read it), else ros.domain_id."""
    if getattr(args, "ros_domain", None) is not None:
        return args.ros_domain
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if env:
        try:
            return int(env)
        except ValueError:
            raise CommandFailed(f"ROS_DOMAIN_ID={env!r} is not an integer; unset it or pass --ros-domain N.") from None
    return config.ros.domain_id


def run_ros(args, config) -> int:
    """``sher-teleop ros``: the follower's state as ROS 2 topics over rmw_zenoh until --duration or Ctrl-C."""
    from bridge.ros_messages import default_namespace
    from bridge.ros_view import RosView

    keys = Keys(args.robot_id)
    namespace = args.ros_namespace or default_namespace(keys.robot)
    domain = ros_domain(args, config)
    if config.ros.view_nice:
        os.nice(config.ros.view_nice)  # before the session: Zenoh's threads inherit it
    offset_ns = time.time_ns() - time.monotonic_ns()  # stamps in wall-clock time, as ROS 2 nodes stamp
    with session_for(args) as session:
        view = RosView(session, keys, namespace, domain, config.ros.view_rate_hz, offset_ns, args.node_name)
        try:
            log.info(
                "ROS 2 view of sher/%s: node %s, domain %d, %d topics under /%s at %g Hz, zenoh id %s; Ctrl-C to stop",
                keys.robot, view.node.fully_qualified_name, domain, len(view.publishers), view.mapping.namespace,
                config.ros.view_rate_hz, session.zid(),
            )  # fmt: skip
            with stop_on_signals() as stop:
                view.run(stop, args.duration)
        finally:
            summary = view.summary()
            view.close()
    if args.json:
        print(jsonout.dumps(summary))
    else:
        rejected = f"; rejected {summary['rejected']}" if summary["rejected"] else ""
        print(f"ros: {summary['rows']} follower samples published as {summary['node']}'s topics{rejected}")
    if summary["rows"] == 0:
        raise CommandFailed(f"no follower samples of robot {keys.robot} arrived; is it running and reachable?")
    return 0
