"""``sher-teleop monitor``: the rerun monitor of ``bridge.monitor`` as a command.

Where the data goes (any combination): ``--save FILE.rrd`` (headless), ``--spawn`` (a
local viewer), ``--connect-viewer URL`` (a viewer already running on another PC, e.g.
``rerun+http://192.168.1.30:9876/proxy``), ``--web`` (serves the web viewer; open the URL
it prints).
"""

from __future__ import annotations

import logging
import uuid
from pathlib import Path

import rerun as rr

from bridge.monitor import MonitorLogger, attach, blueprint
from common.config import Config
from common.errors import SherTeleopError
from common.keys import Keys
from common.kinematics import SherModel
from common.phantom import eye_and_vessels

log = logging.getLogger("sher.monitor")
VIEWER_PORT = 9876
WEB_PORT = 9090


def open_recording(
    save: Path | None = None,
    spawn: bool = False,
    connect_viewer: str | None = None,
    web: bool = False,
    application: str = "sher-teleop",
) -> tuple[rr.RecordingStream, list[str]]:
    """A recording stream with the asked sinks, and lines telling the user where to look."""
    if not (save or spawn or connect_viewer or web):
        raise SherTeleopError("say where to send the data: --save FILE.rrd, --spawn, --connect-viewer URL or --web.")
    rec = rr.RecordingStream(application, recording_id=str(uuid.uuid4()))
    sinks, told = [], []
    if save is not None:
        if not Path(save).parent.is_dir():
            raise SherTeleopError(f"cannot write {save}: the directory {Path(save).parent} does not exist.")
        sinks.append(rr.FileSink(str(save)))
        told.append(f"recording to {save}")
    if spawn:
        try:
            rec.spawn(port=VIEWER_PORT, connect=False)
        except Exception as exc:
            raise SherTeleopError(
                f"could not start the rerun viewer ({exc}); use --save or --web on a headless PC."
            ) from exc
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy"))
        told.append("viewer spawned")
    if connect_viewer:
        if not connect_viewer.startswith(("rerun+http://", "rerun+https://", "rerun://")):
            raise SherTeleopError(
                f"--connect-viewer {connect_viewer!r}: write it as rerun+http://HOST:9876/proxy "
                "(start the viewer there with `rerun`)."
            )
        sinks.append(rr.GrpcSink(connect_viewer))
        told.append(f"streaming to the viewer at {connect_viewer}")
    if web:
        server = rr.GrpcServerSink(port=VIEWER_PORT)
        sinks.append(server)
    try:
        rec.set_sinks(*sinks, default_blueprint=blueprint())
    except Exception as exc:
        raise SherTeleopError(f"could not open the rerun outputs: {exc}") from exc
    if web:
        rr.serve_web_viewer(web_port=WEB_PORT, open_browser=False, connect_to=server.uri)
        uri = server.uri.replace("0.0.0.0", "localhost")  # where this PC's browser finds it
        told.append(f"web viewer at http://localhost:{WEB_PORT}/?url={uri}")
    return rec, told


def make_logger(rec: rr.RecordingStream, config: Config, series_hz: float, scene_hz: float) -> MonitorLogger:
    model = SherModel()
    eye, vessels = eye_and_vessels(config.sim.eye, config.sim.start, model)
    logger = MonitorLogger(rec, model, eye, vessels, series_hz=series_hz, scene_hz=scene_hz)
    logger.log_static()
    return logger


def run_monitor(args, config: Config) -> int:
    from sher_teleop.process import session_for, stop_on_signals

    keys = Keys(args.robot_id)
    rec, told = open_recording(args.save, args.spawn, args.connect_viewer, args.web)
    logger = make_logger(rec, config, args.series_hz, args.scene_hz)
    try:
        with session_for(args, wait=True) as session:
            sub = attach(session, keys, logger)
            for line in told:
                log.info("%s", line)
            log.info("monitoring sher/%s/**; Ctrl-C to stop", keys.robot)
            with stop_on_signals() as stop:
                stop.wait(args.duration)
            sub.undeclare()
    finally:
        logger.close()
        rec.flush()
        rec.disconnect()
    c = logger.counts
    print(
        f"monitor: {c['measured']} follower samples, {c['leader_measured']} leader samples, "
        f"{c['servo_cr']} servo_cr, {c['rejected']} rejected"
    )
    return 0
