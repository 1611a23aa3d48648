"""The follower node: the thin shell binding ``FollowerCore`` to a clock, a backend and a link.

One ``common.clock.PeriodicLoop`` at ``rate_hz``: sync and read the backend, take mode
requests and the newest leader samples, step the core, send the command, publish
``measured``; deadline misses are counted by the loop. While a leader is engaged, the loop
is phase-locked to its samples (``common.clock.PhaseLock``, ``control.phase_lock_lead_ms``):
they arrive that long before a cycle starts, so each cycle takes a sample of a known age,
and, with the lead shorter than the period minus a cycle's computation, the Zenoh callback
does not wait for that computation. Stopping (``stop`` event,
SIGINT/SIGTERM in the CLI) commands zero velocity and puts the core in hold before the link
is closed.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Mapping
from contextlib import contextmanager, nullcontext
from typing import Protocol

import numpy as np
import pinocchio as pin

from common import events as ev
from common.clock import MONOTONIC, Clock, LoopCounts, PeriodicLoop, PhaseLock
from common.codec import encode_measured
from common.keys import Sender
from common.latency import LatencyWindow, RingBuffer, SequenceLoss, order_statistics
from common.lru import LruDict
from common.messages import Echo, FollowerMeasured, OutOfOrder, ServoCr, bounded_fault
from common.modes import Mode
from follower.core import CycleInput, CycleOutput, FollowerCore
from follower.interfaces import FbgBackend, HandleSensorBackend, RobotBackend
from follower.state_machine import State

log = logging.getLogger("sher.follower")
REJECTS_PERIOD_S = 0.1  # measured carries the rejections table when it changes, and at least this often
REQUEST_LOG_S = 1.0  # mode and reset answers: the same one again logged at most this often (a flood is counted) ...
REQUEST_LOG_LINES = 10  # ... and at most this many lines of a kind in one such window


@contextmanager
def collect_in_slack(every: int = 200, min_slack_s: float = 4e-4):
    """Run the garbage collector ourselves, in the slack before a deadline.

    Automatic collections start whenever allocations pass a threshold, in the middle of a
    cycle, and a full one can take milliseconds. Here the startup objects are frozen out of
    the collector's sight and the young generation is collected every ``every`` cycles when
    at least ``min_slack_s`` is left before the next deadline. The loops allocate no
    reference cycles of their own (everything is freed by reference counting); this only
    bounds what a library might leave behind.
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    count = 0

    def collect(slack_s: float) -> None:
        nonlocal count
        count += 1
        if count >= every and slack_s >= min_slack_s:
            count = 0
            gc.collect(0)

    try:
        yield collect
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


class LoopGuard:
    """Watches the control loop from a thread of its own, on the monotonic clock: if no cycle
    has completed for ``bound_s`` once the loop runs, calls ``on_stall(seconds)`` (once per
    stall). It needs the interpreter lock to run: a stall inside C code that holds it is seen
    only when the lock is released (the drive's own command timeout covers that)."""

    def __init__(self, bound_s: float, on_stall, clock: Clock = MONOTONIC) -> None:
        self.bound_s = bound_s
        self.on_stall = on_stall
        self.clock = clock
        self.trips = 0
        self.longest_s = 0.0  # longest time without a completed cycle seen while armed
        self._t_beat: float | None = None
        self._tripped = False

    def beat(self) -> None:
        """A cycle completed."""
        self._t_beat = self.clock.now()
        self._tripped = False

    @contextmanager
    def running(self):
        """The guard thread while the loop runs; armed by the loop's first completed cycle."""
        self._t_beat, self._tripped = None, False
        stop = threading.Event()
        thread = threading.Thread(target=self._watch, args=(stop,), name="loop-guard", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            stop.set()
            thread.join(1.0)

    def _watch(self, stop: threading.Event) -> None:
        tick = self.bound_s / 4
        while not stop.wait(tick):
            t_beat = self._t_beat
            if t_beat is None:
                continue
            gap = self.clock.now() - t_beat
            if gap > self.longest_s:
                self.longest_s = gap
            if gap > self.bound_s and not self._tripped and not stop.is_set():
                self._tripped = True
                self.trips += 1
                try:
                    self.on_stall(gap)
                except Exception:
                    log.exception("loop guard: handling the stall failed")


class Backend(RobotBackend, FbgBackend, HandleSensorBackend, Protocol):
    name: str

    def sync(self, t: float) -> None: ...

    def pedal(self) -> bool: ...

    def close(self) -> None: ...


class Counts(Protocol):
    """A link's rejection counts (``bridge.receivers.Rejections``)."""

    def snapshot(self) -> dict[str, int]: ...

    def as_dict(self) -> dict: ...


class Link(Protocol):
    """What the follower node uses of its link (``bridge.follower_link.ZenohFollowerLink``, or
    ``bridge.simlink.SimFollowerLink`` on a virtual clock)."""

    rejections: Counts  # samples the link refused before the core saw them, by kind
    loss: Mapping[str, SequenceLoss]  # per leader, counted on every sample received

    def servo(self) -> tuple[tuple[tuple[ServoCr, Echo | None], int], ...]:
        """The newest sample of each leader heard, with its receive time (ns, the node's clock)."""
        ...

    def follow(self, stream: tuple[str, int] | None) -> None:
        """The node, every cycle: the stream its core follows (leader id, epoch), or None. The
        engaged leader's ring is never dropped, and every sample of that stream is ordered."""
        ...

    def out_of_order(self) -> OutOfOrder | None:
        """The followed stream's samples that arrived out of order (``bridge.intake.StreamOrder``)."""
        ...

    def mode_requests(self) -> list[tuple[Mode, Sender | None]]:
        """(mode, who asked: the key's sender, ``Keys.sender_of``; None for the node's own rig)."""
        ...

    def reset_requests(self) -> list[tuple[str, Sender | None]]:
        """(note, who asked)."""
        ...

    def rebias_requested(self) -> bool:
        """Whether a reset of the last ``reset_requests`` asked for a re-bias (optional)."""
        ...

    def publish_measured(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


def measured_sample(
    out: CycleOutput, core: FollowerCore, seq: int, t_ns: int, echo: Echo | None = None,
    rejects: dict | None = None, lost: int = 0, cycle_us: float = 0.0, misses: int = 0, fault: str | None = None,
    applied: np.ndarray | None = None, rejected: int | None = None,
) -> FollowerMeasured:  # fmt: skip
    """The ``measured`` sample of one cycle (None, null on the wire, where a reading was
    refused this cycle). ``rejects``: the table this sample carries (None: not carried);
    ``rejected``: the total (default: the core's)."""
    kin, fbg, handle, adaptive = out.kin, out.fbg, out.handle, out.adaptive
    fs = tuple(fbg.fs_body.tolist()) if fbg is not None else None
    return FollowerMeasured(
        seq=seq,
        t=t_ns,
        mode=str(out.mode),
        state=str(out.state),
        q=tuple(kin.q.tolist()) if kin is not None else None,
        q_dot=tuple(out.q_dot.tolist()),
        tip=tuple(kin.p_spatial_tip.tolist()) if kin is not None else None,
        rot=tuple(pin.log3(kin.R_spatial_body).tolist()) if kin is not None else None,
        fs=fs,
        fs_norm=math.hypot(*fs) if fs is not None else None,
        ftip=float(fbg.ftip) if fbg is not None else None,
        depth=float(fbg.depth) if fbg is not None else None,
        wrench=tuple(handle.wrench_body.tolist()) if handle is not None else None,
        adaptive=adaptive.active if adaptive is not None else (False, False),
        f_des=adaptive.f_des if adaptive is not None else (0.0, 0.0),
        alpha=core.compliance,
        echo=echo,
        leader=core.leader,
        rejected=sum(core.rejected.values()) if rejected is None else rejected,
        rejects=rejects,
        lost=lost,
        cycle_us=cycle_us,
        misses=misses,
        active=out.qp.active if out.qp is not None else (),
        fault=bounded_fault(fault or core.fault_reason),
        q_dot_applied=None if applied is None else tuple(np.asarray(applied, dtype=float).tolist()),
    )


def _p50_p99(window: RingBuffer) -> tuple[float, float]:
    """Median and 99th percentile of a status window (NaN while it is empty)."""
    if not len(window):
        return math.nan, math.nan
    p50, p99 = order_statistics(window.values(), (50, 99))
    return p50, p99


def _refused_resets(resets_in) -> tuple:
    """``FollowerNode._replies``' form of (note, sender) requests refused before the core saw them."""
    return tuple((note, False, None, None, None, sender) for note, sender in resets_in)


class FollowerNode(LoopCounts):
    def __init__(
        self, core: FollowerCore, backend: Backend, rate_hz: float, robot_id: str = "sher21", clock: Clock = MONOTONIC
    ) -> None:
        """``clock``: the host's (live) or a ``VirtualClock`` (the study, tests: ``run`` then takes
        the time the cycles compute, and no loop guard thread runs: virtual time cannot stall)."""
        self.core = core
        self.clock = clock
        self.backend = backend
        self.rate_hz = rate_hz
        self.robot_id = robot_id
        self.link: Link | None = None
        self.rejections = None  # the link's wire rejections, once attached
        self._rejects_sent = (-1, -math.inf)  # (total, cycle time) of the last sample that carried the table
        self.latency = LatencyWindow(core.config.leader.latency_window)
        self.loop = PeriodicLoop(rate_hz, name="follower", rate_key="control.rate_hz")
        lead_ms = core.config.control.phase_lock_lead_ms
        self.phase_lock = PhaseLock(self.loop.period, lead_ms * 1e-3) if lead_ms > 0 else None
        self._sample_age_us = RingBuffer(2000)  # engaged leader's sample, at the cycle using it
        self._fresh = RingBuffer(2000)  # engaged cycles: 1.0 if a new leader sample came
        self._fresh_key: tuple[str, int, int] | None = None
        self.last_mode_request: dict | None = None
        self.last_output: CycleOutput | None = None
        self.last_input: CycleInput | None = None  # the cycle's whole input: it replays the cycle
        self._applied: np.ndarray | None = None  # what the backend applied of the cycle's command
        self.last_measured: FollowerMeasured | None = None  # the cycle's measured sample, as published
        self.started = clock.now()
        self._cycle_us = RingBuffer(2000)
        self._seq = 0
        senders = core.config.security.max_senders  # per-sender tables: bounded, the engaged leader kept
        self._echo_of: LruDict[str, tuple[int, int, int]] = LruDict(senders, lambda: core.leader)  # (seq, t, t_rx)
        self._scale_of: LruDict[str, float] = LruDict(senders, lambda: core.leader)
        self._loss_leader: str | None = None
        self._powered = True
        self.last_reset_request: dict | None = None
        self._request_logged: dict[str, tuple] = {}  # kind -> (window start, lines in it, last text, answers unsaid)
        self._unanswered: tuple[tuple, tuple] = ((), ())  # requests a cycle took and the core has not answered yet
        self._t_in = 0.0  # the time the core was given in the cycle under way (its fault sample is stamped no earlier)
        self._answers: tuple[tuple, tuple] = ((), ())  # the core's answers, given once the cycle has ended
        self._latches_given: tuple[int, ...] | None = None  # the devices' latch counts handed on with the last input
        self.exceptions = 0  # cycles that raised since start
        self.guard = LoopGuard(core.config.control.loop_guard_ms * 1e-3, self._loop_stalled, clock)
        self._guard_fault: str | None = None  # set by the guard thread, applied by the next cycle
        self._publish_lock = threading.Lock()
        self._guard_lock = threading.Lock()

    def attach(self, link: Link) -> None:
        self.link = link
        self.rejections = link.rejections

    # ----------------------------------------------------------------- loop
    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        assert self.link is not None, "attach a link first"
        with collect_in_slack() as collect, self.guard.running() if self.clock.real else nullcontext():
            try:
                self.loop.run(self.cycle, stop, duration_s, slack=collect, clock=self.clock)
            finally:
                self.shutdown()

    def cycle(self, now: float) -> CycleOutput | None:
        """One cycle at node time ``now`` (s). An exception in it faults the follower (zero
        velocity, drives off, the fault published, the traceback logged once); the loop goes on
        and only a reset clears the fault."""
        self._t_in = now
        try:
            return self._cycle(now)
        except Exception as exc:
            self._cycle_failed(self._t_in, exc)  # (the time the core was given: ``measured`` never goes back)
            return None
        finally:
            self.guard.beat()

    def _cycle(self, now: float) -> CycleOutput:
        link, core, backend = self.link, self.core, self.backend
        t0, t_entry = self.clock.perf_counter(), self.clock.now()
        # the loop guard's fault is taken by the core in this cycle's input; it is cleared only once the core
        # has it (a cycle that raises before leaves it for _cycle_failed, which applies it first)
        # (the requests with their senders, which the core's rules on who may ask need: Keys.sender_of)
        resets_in, guard_fault, modes_in = tuple(link.reset_requests()), self._guard_fault, tuple(link.mode_requests())
        rebias = bool(resets_in) and getattr(link, "rebias_requested", bool)()
        resets_in, rebias = self._refuse_others_resets(resets_in, rebias)
        self._unanswered = (resets_in, modes_in)  # answered by _replies, or refused by _cycle_failed
        resets = tuple(note for note, _ in resets_in)
        backend.sync(now)
        # a device's fault latched since the last cycle reaches the core even if this cycle's reset clears it
        # (counted by latch, not by text: the same fault again, or a second device's behind a first one's)
        counts = backend.latches() if hasattr(backend, "latches") else None
        unseen = backend.fault() if counts is not None and counts != self._latches_given else None
        if resets and rebias:  # a re-bias first: the reset that clears the fault comes once it is done
            refused, started = self._start_rebias()
            self._replies(_refused_resets(resets_in), (), refused, rebias=started)
            resets, resets_in, self._unanswered = (), (), ((), modes_in)
        if resets:
            still = self._backend_still_faulted(counts)
            if still is not None:  # the core stays in fault: a reset is taken only with every device good again
                self._replies(_refused_resets(resets_in), (), f"refused: {still}")
                resets, resets_in, self._unanswered = (), (), ((), modes_in)
        received = link.servo()
        servo = tuple((s, t_rx * 1e-9) for (s, _), t_rx in received)
        joints, fbg, handle = backend.read_joints(), backend.read_fbg(), backend.read_wrench()
        inp = CycleInput(
            # the readings' ages as of when they are in hand: a driver's thread may have stamped one after this
            # cycle began (the cycle waiting for a lock or the interpreter lock), which is not a stamp from the
            # future (the elapsed time on the node's clock, added to ``now``, whatever time base it is in)
            t=(t_in := now + max(0.0, self.clock.now() - t_entry)),
            joints=joints,
            fbg=fbg,
            handle=handle,
            servo=servo,
            pedal=backend.pedal(),
            backend_fault=unseen or (backend.fault() if hasattr(backend, "fault") else None),
            reset_requests=resets,
            reset_senders=tuple(s for _, s in resets_in),
            fault=guard_fault,
            mode_requests=tuple(mode for mode, _ in modes_in),
            mode_senders=tuple(s for _, s in modes_in),
            out_of_order=link.out_of_order(),
        )
        self.last_input, self._t_in = inp, t_in
        self._latches_given = counts
        out = core.step(inp)
        self._unanswered = ((), ())  # the core's answers, with each request's sender, are given at the cycle's end
        self._answers = (tuple((*r, s) for r, (_, s) in zip(out.reset_replies, resets_in, strict=True)),
                         tuple((*m, s) for m, (_, s) in zip(out.mode_replies, modes_in, strict=True)))  # fmt: skip
        with self._guard_lock:  # the guard cannot trip between this check and the command (see _loop_stalled)
            if guard_fault is not None and self._guard_fault == guard_fault:
                self._guard_fault = None  # the core took it
            tripped = self._guard_fault is not None
            self._applied = None
            if not tripped:
                self._power(out.state != State.FAULT)
                self._applied = backend.command_joint_velocity(out.q_dot)
        if tripped and self._take_guard_fault():  # the guard tripped while this cycle was stalled: nothing sent
            out = out._replace(state=core.state, q_dot=np.zeros(5))
        link.follow(core.followed)  # the link never drops the engaged leader's ring, and orders its stream
        self._cycle_us.append(1e6 * (self.clock.perf_counter() - t0))
        self._track_leaders(received)
        self._lock_phase(now, received)
        self.last_output = out
        with self._publish_lock:
            measured = self.measured(out)
            link.publish_measured(encode_measured(measured, t_send=self.clock.now_ns()))
        self.last_measured = measured
        for event in out.events:
            log.log(event.level, "%s", event)
        self._answer()
        return out

    def _refuse_others_resets(self, resets_in: tuple, rebias: bool) -> tuple[tuple, bool]:
        """Resets from a sender the fault's session does not take (``FollowerCore.refusal_of``), refused
        here, before anything acts on them: a device's reset or a re-bias are the session's (found by
        review: another leader's refused reset still cleared a device's latched fault and started a
        re-bias). A re-bias asked in the same cycle as such a reset cannot be told apart from it: then
        every reset of the cycle is refused, to be asked again. Returns the resets left, and the re-bias."""
        core = self.core
        if not resets_in or core.state != State.FAULT:
            return resets_in, rebias
        whys = [core.refusal_of(sender) for _, sender in resets_in]
        if all(why is None for why in whys):
            return resets_in, rebias
        unclear = "refused: a re-bias was asked in the same cycle as a reset this session does not take; ask again"
        self._replies(tuple((note, False, None, None, why or (unclear if rebias else None), sender)
                            for (note, sender), why in zip(resets_in, whys) if why is not None or rebias), ())
        if rebias:
            return (), False
        return tuple(r for r, why in zip(resets_in, whys) if why is None), False

    def _backend_still_faulted(self, latches: tuple[int, ...] | None = None) -> str | None:
        """The operator's reset, given to the backend first: what still faults it (None: nothing).
        A device that lost its connection and made it anew stays in fault until this reset, which
        it refuses while it is not streaming good readings again."""
        backend = self.backend
        reset = getattr(backend, "reset_fault", None)
        still = (reset() if latches is None else reset(latches)) if reset is not None else None
        if still is None and hasattr(backend, "fault"):
            still = backend.fault()
        return None if still is None else f"{still} (the device is still in fault)"

    def _start_rebias(self) -> tuple[str, bool]:
        """The operator's re-bias of the devices that hold a bias (the Net F/T): taken only in fault,
        where the drives are off and nobody holds the handle. (The reply's reason, whether it began.)"""
        if self.core.state != State.FAULT:
            return "refused: a re-bias is taken only while the follower is in fault (drives off, handle free)", False
        if self.backend.pedal():
            return "refused: the pedal is pressed, so a hand is on the handle; re-bias with the hand off it", False
        start = getattr(self.backend, "rebias", None)
        why = start() if start is not None else "this backend has no device that holds a bias"
        if why is not None:
            return f"refused: {why}", False
        return "re-biasing (keep the handle free); reset again once it is done", True

    def _take_guard_fault(self) -> bool:
        """Fault the core now with what the loop guard found (if it did): the guard tripped while a
        cycle was stalled, after its inputs were taken, or before a cycle that raised."""
        if self._guard_fault is None:
            return False
        with self._guard_lock:
            reason, self._guard_fault = self._guard_fault, None
        if reason is None:
            return False
        for event in self.core.fault(reason, ev.LOOP_STALL):
            log.error("%s", event)
        return True

    def _replies(self, resets, modes, refused: str = "refused: the follower was not in fault",
                 rebias: bool | None = None) -> None:  # fmt: skip
        """The core's answers to this cycle's requests: status and the log (the drives are powered
        on again by the cycle after a reset, off in fault). ``resets``: (note, accepted, the fault cleared,
        a fault found again, why the sender may not, sender); ``modes``: (mode, accepted, reason, sender)."""
        self._unanswered = ((), ())
        for note, ok, was, again, why, sender in resets:
            reason = f"fault cleared ({was})" if ok else (why or refused)
            if again is not None:  # taken, but the follower is in fault again: not a reset the operator can act on
                ok, reason = False, f"fault cleared ({was}), then the same cycle faulted again: {again}"
            n = 1 + (self.last_reset_request or {"n": 0})["n"]
            self.last_reset_request = {"n": n, "accepted": ok, "reason": reason, "note": note, "rebias": rebias,
                                       "from": None if sender is None else str(sender)}  # fmt: skip
            by = "" if sender is None else f" from {sender}"
            self._request_log("reset", logging.WARNING, f"reset request{by}{f' ({note})' if note else ''}: {reason}")
        for mode, ok, reason, sender in modes:
            self.last_mode_request = {"mode": str(mode), "accepted": ok, "reason": reason,
                                      "from": None if sender is None else str(sender)}  # fmt: skip
            by = "" if sender is None else f" from {sender}"
            self._request_log("mode", logging.INFO, f"mode request {mode}{by}: {reason}")

    def _request_log(self, kind: str, level: int, text: str) -> None:
        """A request's answer in the log: each new answer, but the same answer again (a flood) at
        most once a ``REQUEST_LOG_S`` of a kind, and at most ``REQUEST_LOG_LINES`` lines in one, saying
        how many were answered meanwhile."""
        now = time.monotonic()
        start, lines, last_text, unsaid = self._request_logged.get(kind, (-math.inf, 0, None, 0))
        if now - start >= REQUEST_LOG_S:
            start, lines = now, 0
        elif text == last_text or lines >= REQUEST_LOG_LINES:
            self._request_logged[kind] = (start, lines, last_text, unsaid + 1)
            return
        self._request_logged[kind] = (start, lines + 1, text, 0)
        log.log(level, "%s%s", text, f" ({unsaid} more {kind} requests answered since the last line)"
                if unsaid else "")  # fmt: skip

    def _answer(self) -> None:
        """The core's answers to this cycle's requests, once the cycle has ended (or raised): a reset
        the core took is not accepted if the follower ends the cycle in fault (a device's fault in
        the same cycle, a stall the loop guard found after the core's step, an exception after it)."""
        (resets, modes), self._answers = self._answers, ((), ())
        if resets or modes:
            core = self.core
            now = core.fault_reason if core.state == State.FAULT else self._guard_fault
            self._replies(tuple((note, ok, was, again or (now if ok else None), why, sender)
                                for note, ok, was, again, why, sender in resets), modes)  # fmt: skip

    def _refuse_unanswered(self) -> None:
        """Requests taken by a cycle that raised before the core answered them: refused, and
        said so (the follower is in fault; the operator asks again after a reset)."""
        resets, modes = self._unanswered
        self._unanswered = ((), ())
        why = "refused: the cycle that took it raised (the follower is in fault; ask again after a reset)"
        self._replies(_refused_resets(resets), tuple((mode, False, why, s) for mode, s in modes), why)

    def _stop_drives(self) -> None:
        """Zero velocity and drives off; never raises (it runs when something already went wrong)."""
        self._applied = None  # unknown until the zero command is taken
        try:
            self._applied = self.backend.command_joint_velocity(np.zeros(5))
        except Exception:
            log.exception("could not command zero joint velocity")
        try:
            self._power(False)
        except Exception:
            log.exception("could not power the drives off")

    def _fault_sample(self, now: float, reason: str | None = None) -> None:
        """Publish a ``measured`` sample saying fault (``reason``: one the core has not taken
        yet), with no readings (none is known valid)."""
        core = self.core
        state = State.FAULT if reason is not None else core.state
        base = self.last_output
        out = CycleOutput.still(now, state, core.mode) if base is None else base._replace(
            t=now, q_dot=np.zeros(5), state=state, kin=None, fbg=None, handle=None, adaptive=None, qp=None,
            events=(),
        )  # fmt: skip
        if reason is None:
            self.last_output = out
        self.link.publish_measured(encode_measured(self.measured(out, reason), t_send=self.clock.now_ns()))

    def _cycle_failed(self, now: float, exc: Exception) -> None:
        self._stop_drives()
        self._take_guard_fault()  # a stall the guard found before this cycle failed is the first reason
        self._refuse_unanswered()
        self.exceptions += 1
        reason = f"exception: {type(exc).__name__}: {exc}"[:400]
        for event in self.core.fault(reason, ev.EXCEPTION):
            log.error("%s", event)
        self._answer()  # what the core answered before the cycle raised: a reset it took is not accepted
        if self.exceptions == 1:
            log.exception("the control cycle raised; the follower is in fault until reset (only the first "
                          "traceback is logged, later ones are counted in status)")  # fmt: skip
        try:
            with self._publish_lock:
                self._fault_sample(now)
        except Exception:
            if self.exceptions == 1:
                log.exception("could not publish the fault")

    def _loop_stalled(self, stalled_s: float) -> None:
        """The loop guard (its own thread): no cycle completed for ``stalled_s``: stop, say so.

        The fault is set before the drives stop, under the lock a cycle holds from its check of
        the fault to its command: a cycle that resumes now either commanded already (and is
        stopped here) or sees the fault and commands nothing. If the cycle is stuck inside the
        backend holding the lock, the drives are stopped without it after a bounded wait."""
        reason = (
            f"loop_stalled: no control cycle completed for {1e3 * stalled_s:.1f} ms "
            f"(bound {self.core.config.control.loop_guard_ms:g} ms)"
        )
        self._guard_fault = reason  # a single assignment: seen by the cycle's check even without the lock
        locked = self._guard_lock.acquire(timeout=0.01)
        try:
            self._stop_drives()
        finally:
            if locked:
                self._guard_lock.release()
        log.error("%s; zero velocity commanded, drives off", reason)
        if self._publish_lock.acquire(timeout=0.1):  # the stalled cycle may be publishing
            try:
                self._fault_sample(self.clock.now(), reason)
            except Exception:
                log.exception("the loop guard could not publish the fault")
            finally:
                self._publish_lock.release()

    def _power(self, on: bool) -> None:
        """Drives powered off in fault (as the dVRK does: a runaway drive stops too), on again after a reset."""
        if on != self._powered:
            self._powered = on
            power = getattr(self.backend, "power", None)
            if power is not None:
                power(on)
            log.warning("drives powered %s", "on" if on else "off")

    def _track_leaders(self, received) -> None:
        """Latency (from the echo each leader sample carries) and loss of the engaged leader's
        stream (or, while none is engaged, of the leader heard)."""
        for (s, echo), t_rx in received:
            newest = self._echo_of.get(s.leader)
            if newest is not None and newest[0] == s.seq:
                continue
            self._echo_of[s.leader] = (s.seq, s.t, t_rx)
            self._scale_of[s.leader] = s.scale
            if s.leader != (self.core.leader or s.leader):
                continue
            if self._loss_leader != s.leader:
                self._loss_leader = s.leader
                self.latency = LatencyWindow(self.core.config.leader.latency_window, self._link_loss(s.leader))
            if echo is not None:
                self.latency.add_echo(echo, t_rx)

    def _lock_phase(self, now: float, received) -> None:
        """Age of the engaged leader's sample this cycle took, and the phase lock to it."""
        leader = self.core.leader
        if leader is None:
            return
        newest = next(((s, t_rx) for (s, _), t_rx in received if s.leader == leader), None)
        key = None if newest is None else (leader, newest[0].epoch, newest[0].seq)
        fresh = key is not None and key != self._fresh_key
        self._fresh.append(1.0 if fresh else 0.0)
        if not fresh:
            return
        previous, self._fresh_key = self._fresh_key, key
        arrival = newest[1] * 1e-9
        self._sample_age_us.append(1e6 * (now - arrival))
        # lock only to a stream at this loop's rate: the next sample after the previous cycle's
        # (a leader sending faster would otherwise drag every period to the bound)
        in_step = previous is not None and previous[:2] == key[:2] and key[2] == previous[2] + 1
        if self.phase_lock is not None and in_step:
            self.loop.shift_next(self.phase_lock.correction(now, arrival))

    def _link_loss(self, leader: str) -> SequenceLoss | None:
        return self.link.loss.get(leader)

    def measured(self, out: CycleOutput, fault: str | None = None, table: bool = False) -> FollowerMeasured:
        """The cycle's ``measured`` sample; it carries the rejections table when it changed, at most
        ``REJECTS_PERIOD_S`` after the last that did, and with ``table`` (docs/protocol.md)."""
        self._seq += 1
        echo = None
        holder = self.core.leader or next(iter(self._echo_of), None)
        if holder is not None and holder in self._echo_of:
            seq, t_leader, t_rx = self._echo_of.peek(holder)
            echo = Echo(seq=seq, t_origin=t_leader, t_rx=t_rx, t_tx=self.clock.now_ns())
        wire = self.rejections
        rejected = sum(self.core.rejected.values()) + (wire.total if wire is not None else 0)
        rejects = None
        if table or rejected != self._rejects_sent[0] or not 0.0 <= out.t - self._rejects_sent[1] < REJECTS_PERIOD_S:
            rejects = dict(self.core.rejected)
            if wire is not None:
                rejects.update({f"wire:{k}": v for k, v in wire.snapshot().items()})
            rejected = sum(rejects.values())  # (the table and its total of one moment)
            self._rejects_sent = (rejected, out.t)
        return measured_sample(
            out, self.core, self._seq, int(out.t * 1e9),  # when the readings were taken (the node's clock, ns)
            echo=echo, rejects=rejects, lost=self.latency.loss.lost, cycle_us=self._cycle_us.newest(),
            misses=self.misses, fault=fault, applied=self._applied, rejected=rejected,
        )  # fmt: skip

    def shutdown(self) -> None:
        """Hold: zero velocity, core out of following, a last ``measured``, then let go."""
        self._applied = self.backend.command_joint_velocity(np.zeros(5))
        events = self.core.stop("the follower node is stopping")
        for event in events:
            log.info("%s", event)
        if self.link is not None and self.last_output is not None:
            try:
                final = self.last_output._replace(state=self.core.state, q_dot=np.zeros(5))
                self.link.publish_measured(encode_measured(self.measured(final, table=True)))
            except Exception:  # the session may already be closing
                pass

    # ----------------------------------------------------------------- status
    def status(self) -> dict:
        core = self.core
        out = self.last_output
        cycle_p50, cycle_p99 = _p50_p99(self._cycle_us)
        age_p50, age_p99 = _p50_p99(self._sample_age_us)
        fresh = 100.0 * float(self._fresh.values().mean()) if len(self._fresh) else math.nan
        return {
            "role": "follower",
            "robot": self.robot_id,
            "backend": self.backend.name,
            "mode": str(core.mode),
            "state": "fault" if self._guard_fault is not None else str(core.state),
            "leader": core.leader,
            "session_leader": core.session_leader,  # whose session it is (only it or an operator changes mode, resets)
            "scale": self._scale_of.peek(core.leader or self._loss_leader),  # engaged (else last heard) leader
            "fault": core.fault_reason or self._guard_fault,
            "uptime_s": self.clock.now() - self.started,
            "rejected": dict(core.rejected),
            "wire_rejected": self.rejections.as_dict() if self.rejections is not None else {},
            "latency": self.latency.as_dict(),
            "loop": {
                "rate_hz": self.rate_hz,
                "cycles": self.cycles,
                "deadline_misses": self.misses,
                "cycle_us_p50": cycle_p50,
                "cycle_us_p99": cycle_p99,
                "phase_lock_lead_us": None if self.phase_lock is None else 1e6 * self.phase_lock.lead,
                "leader_sample_age_us_p50": age_p50,
                "leader_sample_age_us_p99": age_p99,
                "fresh_sample_pct": fresh,
            },
            "last_mode_request": self.last_mode_request,
            "last_reset_request": self.last_reset_request,
            "exceptions": self.exceptions,
            "loop_guard": {
                "bound_ms": 1e3 * self.guard.bound_s,
                "trips": self.guard.trips,
                "longest_gap_ms": 1e3 * self.guard.longest_s,
            },  # fmt: skip
            "drives_powered": self._powered,
            "qp": {"fallbacks": core.qp_fallbacks, "failures": core.qp_failures_total},
            "reading_checks_peak": dict(core._health.peaks),  # largest value / bound of the joint checks so far
            "watchdog": {
                "timeout_ms": core.config.control.watchdog_ms,
                "trips": core.watchdog_trips,
                "last_trip_age_ms": None if core.last_trip_age_s is None else 1e3 * core.last_trip_age_s,
                "last_trip_cycle_gap_ms": None if core.last_trip_gap_s is None else 1e3 * core.last_trip_gap_s,
            },
            "sclera_force_mN": None if out is None or out.fbg is None else 1e3 * float(np.hypot(*out.fbg.fs_body)),
            "adaptive": None if out is None or out.adaptive is None else list(out.adaptive.active),
            "leaders_seen": sorted(self._echo_of),
            "sim_fault": self.backend.fault_report() if hasattr(self.backend, "fault_report") else None,
            "devices": self.backend.device_status() if hasattr(self.backend, "device_status") else None,
        }
