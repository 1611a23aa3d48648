"""``sher-teleop monitor``: a tap on the bus that logs everything to rerun.

``MonitorLogger`` turns decoded samples into rerun entities (and is what the tests drive);
``attach`` subscribes it to ``sher/<robot>/**``. Nothing here is on a control thread: the
monitor is its own process (or, in the demo, a subscriber of the demo's watcher process).

Logging is decimated so that a 1 kHz stream costs little: time series at ``series_hz``
(100 Hz by default), buffered and sent as columns every ``flush_s`` (0.2 s; one
``send_columns`` per entity costs what about five ``log`` calls do), the 3D scene at
``scene_hz`` (20 Hz), events (mode, state, adaptive activation, faults) at once. Every
sample is decoded, so events and counters miss nothing.

Timelines: ``time`` is the monitor's receive time (s since it started), common to the
follower's and the leader's streams, whose clocks differ; ``follower_time`` is the
follower's own clock on its samples. Forces are logged in mN, times in ms (display units,
named in the entity paths); the 3D scene is in metres in the follower's frame {S}.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb
import zenoh

from common.codec import decode_leader_measured, decode_measured, decode_mode, decode_scale
from common.errors import InvalidInput
from common.keys import Keys
from common.kinematics import SherModel
from common.lru import LruDict
from common.messages import MEASURED, FollowerMeasured, LeaderMeasured, ServoCr
from common.phantom import EyeGeometry

SERIES = MEASURED.series()  # (field, element, entity path, scale to the plotted unit)
ACTIVATION_mN = 100.0  # adaptive control activation threshold (paper)
SAFETY_mN = 120.0  # safety threshold (paper)
ARROW_M_PER_N = 0.02  # sclera force arrow: 100 mN is drawn 2 mm long
TRAIL = 600  # tip trail points (30 s at 20 Hz)
TRAIL_EVERY = 5  # the trail is redrawn every 5th scene frame (it is the heaviest entity)
VESSEL_RGB = {"red": (220, 40, 40), "green": (40, 170, 60), "blue": (50, 90, 230), "yellow": (230, 200, 30)}


def blueprint() -> rrb.Blueprint:
    """The layout on first open: the scene on the left, the forces and the link on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="Robot, tool and eye"),
                rrb.TextLogView(origin="events", name="Events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="forces/sclera_mN", name="Sclera force (mN)"),
                rrb.TimeSeriesView(origin="adaptive", name="Adaptive controller"),
                rrb.TimeSeriesView(origin="forces/tip_mN", name="Tip force (mN)"),
                rrb.TimeSeriesView(origin="depth_mm", name="Insertion depth (mm)"),
                rrb.TimeSeriesView(origin="latency", name="Latency and loss"),
                rrb.TimeSeriesView(origin="follower", name="Follower loop"),
                rrb.TimeSeriesView(origin="leader", name="Leader: scale and haptic force"),
            ),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=False,
    )


class MonitorLogger:
    """Decoded samples -> rerun entities, decimated (see the module docstring). Thread-safe."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        model: SherModel,
        eye: EyeGeometry | None = None,
        vessels: dict | None = None,
        series_hz: float = 100.0,
        scene_hz: float = 20.0,
        flush_s: float = 0.2,
        clock=time.monotonic,
    ) -> None:
        self.rec = rec
        self.model = model
        self.eye = eye
        self.vessels = vessels or {}
        self.series_period = 1.0 / series_hz
        self.scene_period = 1.0 / scene_hz
        self._clock = clock
        self._t0 = clock()
        self._lock = threading.Lock()
        self._last_series = -math.inf
        self._last_scene = -math.inf
        self._last_leader = -math.inf
        self._last_flush = -math.inf
        self.flush_s = flush_s
        self._buffers: dict[str, tuple[list, list, list]] = {}  # scalar entity: times, follower times, values
        self._transforms: dict[str, tuple[list, list, list]] = {}  # link: times, translations, rotations
        self._frames = 0
        self._last: FollowerMeasured | None = None
        self._trail: deque[tuple[float, float, float]] = deque(maxlen=TRAIL)
        self._leader_state: LruDict[str, tuple] = LruDict(16)  # per leader id (the senders' choice): bounded
        self.counts = {"measured": 0, "servo_cr": 0, "leader_measured": 0, "rejected": 0}

    # ------------------------------------------------------------------ static
    def log_static(self) -> None:
        rec = self.rec
        sclera = [
            ("x", (230, 120, 30)),
            ("y", (40, 140, 220)),
            ("norm", (20, 20, 20)),
            ("activation_100mN", (150, 150, 150)),
            ("safety_120mN", (220, 30, 30)),
        ]
        for name, color in sclera:
            rec.log(f"forces/sclera_mN/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)
        for name in ("f_des_x_mN", "f_des_y_mN", "alpha_x_mm_per_N", "alpha_y_mm_per_N"):
            rec.log(f"adaptive/{name}", rr.SeriesLines(names=[name]), static=True)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for entity, color, radius in (
            ("world/robot/chain", (120, 120, 140), 0.0008),
            ("world/tool", (200, 200, 210), 0.0003),
            ("world/tip_trail", (250, 120, 0), 0.00006),
        ):
            rec.log(entity, rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)
        rec.log("world/sclera_force", rr.Arrows3D.from_fields(radii=[0.0002]), static=True)
        if self.eye is not None:
            eye = self.eye
            rec.log(
                "world/eye/sclera",
                rr.Ellipsoids3D(
                    centers=[eye.center_spatial], half_sizes=[[eye.radius] * 3], colors=[(240, 230, 220, 60)]
                ),
                static=True,
            )
            rec.log(
                "world/eye/trocar",
                rr.Points3D([eye.trocar_spatial], radii=[0.0006], colors=[(90, 90, 90)], labels=["trocar"]),
                static=True,
            )
            for color, line in self.vessels.items():
                rec.log(
                    f"world/eye/vessels/{color}",
                    rr.LineStrips3D([line], colors=[VESSEL_RGB.get(color, (200, 0, 0))], radii=[0.00012]),
                    static=True,
                )

    # ------------------------------------------------------------------ samples
    def _time(self, follower_t_ns: int | None = None) -> float:
        t = self._clock() - self._t0
        self.rec.set_time("time", duration=t)
        if follower_t_ns is not None:
            self.rec.set_time("follower_time", duration=follower_t_ns / 1e9)
        return t

    def on_measured(self, m: FollowerMeasured) -> None:
        with self._lock:
            self.counts["measured"] += 1
            prev, self._last = self._last, m
            t = self._time(m.t)
            self._events(prev, m)
            if t - self._last_series >= self.series_period:
                self._last_series = t
                self._series(m, t)
            if t - self._last_scene >= self.scene_period:
                self._last_scene = t
                self._scene(m, t)
            self._maybe_flush(t)

    def _maybe_flush(self, t: float) -> None:
        if t - self._last_flush >= self.flush_s:
            self._last_flush = t
            self.flush_columns()

    def close(self) -> None:
        """Send what is buffered (call before disconnecting the recording)."""
        with self._lock:
            self.flush_columns()

    def _events(self, prev: FollowerMeasured | None, m: FollowerMeasured) -> None:
        log = self.rec.log
        if prev is None:
            log("events", rr.TextLog(f"follower seen: mode {m.mode}, state {m.state}", level="INFO"))
            return
        if m.mode != prev.mode:
            log("events", rr.TextLog(f"mode {prev.mode} -> {m.mode}", level="INFO"))
        if m.state != prev.state:
            level = "ERROR" if m.state == "fault" else "WARN" if m.state == "hold" else "INFO"
            log("events", rr.TextLog(f"state {prev.state} -> {m.state}", level=level))
        for axis, now, before in zip("xy", m.adaptive, prev.adaptive):
            if now != before:
                log("events", rr.TextLog(f"adaptive {axis} {'on' if now else 'off'}", level="INFO"))
        if m.fault and m.fault != prev.fault:
            log("events", rr.TextLog(f"fault: {m.fault}", level="ERROR"))

    def _put(self, entity: str, value: float, t: float, follower_t: float | None = None) -> None:
        """Buffer one scalar; ``flush_columns`` sends the buffers as columns (much cheaper than a log call each)."""
        if not math.isfinite(value):
            return
        times, ftimes, values = self._buffers.setdefault(entity, ([], [], []))
        times.append(t)
        ftimes.append(follower_t)
        values.append(value)

    def flush_columns(self) -> None:
        """Send the buffered time series (called every ``flush_s`` of monitor time, and at the end)."""
        for entity, (times, ftimes, values) in self._buffers.items():
            if not times:
                continue
            indexes = [rr.TimeColumn("time", duration=np.array(times))]
            if ftimes[0] is not None:
                indexes.append(rr.TimeColumn("follower_time", duration=np.array(ftimes)))
            self.rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.array(values)))
            times.clear()
            ftimes.clear()
            values.clear()
        for link, (times, translations, rotations) in self._transforms.items():
            if not times:
                continue
            self.rec.send_columns(
                f"world/robot/{link}",
                indexes=[rr.TimeColumn("time", duration=np.array(times))],
                columns=rr.Transform3D.columns(translation=np.array(translations), mat3x3=np.array(rotations)),
            )
            times.clear()
            translations.clear()
            rotations.clear()

    def _series(self, m: FollowerMeasured, t: float) -> None:
        """The plotted fields, as their declarations name them (``MEASURED.series``); a null reading
        (refused that cycle) is a gap."""
        ft = m.t / 1e9
        put = self._put
        for name, i, path, scale in SERIES:
            value = getattr(m, name)
            if value is not None:
                put(path, scale * (value if i is None else value[i]), t, ft)
        put("forces/sclera_mN/activation_100mN", ACTIVATION_mN, t, ft)
        put("forces/sclera_mN/safety_120mN", SAFETY_mN, t, ft)

    def _scene(self, m: FollowerMeasured, t: float) -> None:
        """Link transforms are buffered and sent as columns; the strips and the arrow are logged."""
        log = self.rec.log
        if m.q is None:  # the joint reading was refused: nothing to draw
            return
        placements = self.model.link_placements(np.array(m.q))
        for link, g in placements.items():
            times, translations, rotations = self._transforms.setdefault(link, ([], [], []))
            times.append(t)
            translations.append(g[:3, 3])
            rotations.append(g[:3, :3])
        origins = np.array([g[:3, 3] for g in placements.values()])
        log("world/robot/chain", rr.LineStrips3D.from_fields(strips=[origins]))
        log("world/tool", rr.LineStrips3D.from_fields(strips=[[placements["handle"][:3, 3], m.tip]]))
        self._trail.append(tuple(m.tip))
        self._frames += 1
        if len(self._trail) > 1 and self._frames % TRAIL_EVERY == 0:
            log("world/tip_trail", rr.LineStrips3D.from_fields(strips=[np.array(self._trail)]))
        if self.eye is not None and m.fs is not None:
            R = pin.exp3(np.array(m.rot))
            f_spatial = R @ np.array([m.fs[0], m.fs[1], 0.0])
            color = (220, 30, 30) if 1e3 * m.fs_norm > SAFETY_mN else (240, 160, 20)
            log(
                "world/sclera_force",
                rr.Arrows3D.from_fields(origins=[self.eye.trocar_spatial], vectors=[ARROW_M_PER_N * f_spatial],
                                        colors=[color]),
            )  # fmt: skip

    def on_leader(self, lm: LeaderMeasured) -> None:
        with self._lock:
            self.counts["leader_measured"] += 1
            t = self._time()
            state = (lm.engaged, lm.clutch, lm.scale)
            before = self._leader_state.get(lm.leader)
            if before is not None and before != state:
                self.rec.log(
                    "events",
                    rr.TextLog(
                        f"leader {lm.leader}: engaged {lm.engaged}, clutch {lm.clutch}, scale {lm.scale:g}",
                        level="INFO",
                    ),
                )
            self._leader_state[lm.leader] = state
            if t - self._last_leader < self.series_period:
                return
            self._last_leader = t
            lat = lm.latency
            self._put("leader/scale", lm.scale, t)
            self._put("leader/haptic_N", float(np.linalg.norm(lm.haptic)), t)
            self._put("latency/rtt_p50_ms", lat.rtt_p50, t)
            self._put("latency/rtt_p99_ms", lat.rtt_p99, t)
            self._put("latency/one_way_p50_ms", lat.one_way_p50, t)
            self._put("latency/measured_loss_pct", lat.loss_pct, t)
            self._maybe_flush(t)

    def on_servo(self, s: ServoCr | None) -> None:
        with self._lock:
            self.counts["servo_cr"] += 1

    def request(self, what: str, value: str) -> None:
        """A ``leader/scale`` or ``follower/mode`` request seen on the bus."""
        with self._lock:
            self._time()
            self.rec.log("events", rr.TextLog(f"{what} {value} requested", level="INFO"))

    def rejected(self) -> None:
        with self._lock:
            self.counts["rejected"] += 1


def attach(session: zenoh.Session, keys: Keys, logger: MonitorLogger | None, also_measured=()):
    """Subscribe ``logger`` to everything under ``sher/<robot>/**``; undeclare the result to stop.

    ``also_measured``: more callables that take each decoded ``measured`` sample (the demo's
    summary), so that a sample is decoded once. ``logger`` may be None (only those run).
    """
    root = keys.root + "/"
    sinks = [f for f in (logger.on_measured if logger else None, *also_measured) if f is not None]

    def measured(m: FollowerMeasured) -> None:
        for f in sinks:
            f(m)

    handlers = {"measured": (decode_measured, measured)}
    if logger is not None:
        handlers.update(
            {
                "leader/measured": (decode_leader_measured, logger.on_leader),
                "servo_cr": (None, logger.on_servo),  # counted, not decoded: nothing of it is drawn
                "leader/scale": (decode_scale, None),  # (per leader: worded below with the key's id)
                "follower/mode": (decode_mode, None),  # (per sender: worded below with the key's sender)
            }
        )

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        name = key[len(root) :] if key.startswith(root) else ""
        if name in ("servo_cr", "leader/measured", "leader/scale"):  # these are per leader: <stream>/<leader id>
            name = ""
        key_leader = None
        for stream in ("servo_cr", "leader/measured", "leader/scale"):  # per-leader keys: <stream>/<leader id>
            key_leader = keys.leader_of(key, root + stream)
            if key_leader is not None:
                name = stream
                break
        sender = keys.sender_of(key, "mode")
        if sender is not None:
            name = "follower/mode"
        elif name.startswith("follower/mode"):
            name = ""  # not a sender's own key
        handler = handlers.get(name)
        if handler is None:  # liveliness, status replies and other keys: not logged
            return
        decode, handle = handler
        if name == "leader/scale":
            handle = lambda v: logger.request("scale", f"{v:g} for leader {key_leader}")  # noqa: E731
        elif name == "follower/mode":
            handle = lambda v: logger.request("mode", f"{v} from {sender}")  # noqa: E731
        if decode is None:
            handle(None)
            return
        try:
            value = decode(sample.payload.to_bytes())
        except InvalidInput:
            if logger is not None:
                logger.rejected()
            return
        if key_leader is not None and name != "leader/scale" and value.leader != key_leader:  # the key's (ACL's)
            if logger is not None:
                logger.rejected()
            return
        handle(value)

    return session.declare_subscriber(keys.everything if logger is not None else keys.measured, callback)
