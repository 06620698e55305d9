"""The one thin door to Rerun: every process logs through a ``Viewer``, which costs nothing when off.

Modes (``--rerun MODE`` on every process; several joined by commas, e.g.
``save:out/va1.rrd,connect:rerun+http://10.0.0.5:9876/proxy`` for a file *and* a live hub):

* ``off`` (default): every call returns at once (one cached-bool test; rerun is never imported).
* ``save:PATH``: log into the file PATH (``.rrd``).
* ``connect[:URL]``: send to a running hub (default ``rerun+http://127.0.0.1:9876/proxy``; rerun 0.47
  names the path ``/relay`` and takes both).
* ``serve[:PORT]``: start a hub on this machine (``viewer.hub``; gRPC on PORT, default 9876,
  web viewer on 9090, or on PORT + 1 for another PORT) and send to it; the process logs the URL to open. The hub
  lives as long as the process.

Processes that use the same application id (``odvs``) and recording id (``--rerun-id``, chosen by
whoever launches the run) form one recording: live through one hub, or by opening their files
together (``rerun out/demo/rerun/*.rrd``). The entity layout, defined here and only here:

    /world/top/...                    the simulator's ground truth seen from above (world metres,
                                      x right, y up: logged as (x, -y) so that the 2D view shows a map)
        cameras                       Points2D + labels: camera positions (static)
        views                         LineStrips2D: each camera's view on the floor (static)
        tripods                       Points2D: tripod legs with their radius (static)
        robot/<r>                     Points2D + label: the robot now
        robot/<r>/heading             Arrows2D: its heading
        path/<r>                      LineStrips2D: where it went (the last ``path_points`` poses)
        odom/<r>                      Points2D + label: the robot's own odometry, as its bridge's
                                      driver reads it (the robot's odometry frame, logged as (x, -y)
                                      like the map: it matches the map where the robot's odometry
                                      origin is the map's)
        odom/<r>/heading              Arrows2D: the odometry's heading
    /agents/<va>/camera/...           one camera's image space (pixels, origin top-left, 640x480)
        image                         EncodedImage: the JPEG frame (every ``rerun_image_every``-th)
        ring                          LineStrips2D: the mirror's rim and the zone circles (static)
        detection                     Points2D: where the agent sees the robot
        heading                       Arrows2D: the robot's heading in the image
        path                          LineStrips2D: the robot's recent track in this image
        target                        Points2D + label: the current target (goal, gate, practice)
        gates                         Points2D + labels: gates to neighbours found so far
        policy                        Arrows2D: the greedy action over the image for the current
                                      target (arrow = heading turned by w * dt, length ~ v)
    /agents/<va>/learning/<name>      Scalars, one series each: episodes, return, success_rate,
                                      epsilon, mission, td_error
    /agents/<va>/events               TextLog: claims, hand-overs, adoptions, refusals, goals
    /robots/<r>/driver                StateChange: which agent drives, over time (from the bridge)
    /robots/<r>/events                TextLog: grants, releases, fenced commands, watchdog, e-stop
    /robots/<r>/command/<v|w>         Scalars: the accepted velocity command (m/s, rad/s)
    /train/<run>/...                  offline training and experiments (agent.offline_view)

Time: two timelines. ``wall`` (Unix time) is set by every process, so the world, the bridge and the
agents line up in one recording (across machines this assumes synced clocks, as command staleness
does). ``sim`` (simulated seconds of the world's clock) is set where a process knows it: the world, and
the agents from each frame's time. Rerun's own log-time is off. Offline runs use ``episode``.
"""
from __future__ import annotations

import time as _time
from typing import Any, NamedTuple, Sequence

APP_ID = "odvs"
TIMELINE = "sim"
WALL_TIMELINE = "wall"
EPISODE_TIMELINE = "episode"
DEFAULT_PORT = 9876
DEFAULT_WEB_PORT = 9090  # rerun's own defaults: gRPC 9876, web viewer 9090


def web_port_for(port: int) -> int:
    """The web viewer's port beside a hub's gRPC port: 9090 for 9876 (rerun's defaults), else port + 1."""
    return DEFAULT_WEB_PORT if port == DEFAULT_PORT else port + 1


def default_url(port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{port}/proxy"


# --- the entity layout --------------------------------------------------------------------------------
def camera(agent: str) -> str:
    return f"/agents/{agent}/camera"


def image(agent: str) -> str:
    return f"/agents/{agent}/camera/image"


def ring(agent: str) -> str:
    return f"/agents/{agent}/camera/ring"


def detection(agent: str) -> str:
    return f"/agents/{agent}/camera/detection"


def heading(agent: str) -> str:
    return f"/agents/{agent}/camera/heading"


def track(agent: str) -> str:
    return f"/agents/{agent}/camera/path"


def target(agent: str) -> str:
    return f"/agents/{agent}/camera/target"


def gates(agent: str) -> str:
    return f"/agents/{agent}/camera/gates"


def policy(agent: str) -> str:
    return f"/agents/{agent}/camera/policy"


def learning(agent: str, name: str) -> str:
    return f"/agents/{agent}/learning/{name}"


def events(agent: str) -> str:
    return f"/agents/{agent}/events"


def odometry(robot: str) -> str:
    return f"{WORLD}/odom/{robot}"


def odometry_heading(robot: str) -> str:
    return f"{WORLD}/odom/{robot}/heading"


def driver(robot: str) -> str:
    return f"/robots/{robot}/driver"


def robot_events(robot: str) -> str:
    return f"/robots/{robot}/events"


def command(robot: str, name: str) -> str:
    return f"/robots/{robot}/command/{name}"


WORLD = "/world/top"


def world(name: str) -> str:
    return f"{WORLD}/{name}"


def train(run: str, name: str) -> str:
    return f"/train/{run}/{name}"


LEARNING_SERIES = ("episodes", "return", "success_rate", "epsilon", "mission", "td_error")

# colours (RGB) used by every process, so one thing looks the same in every view
COLOURS = {
    "robot": (230, 60, 40), "target": (40, 200, 80), "gate": (250, 200, 30), "path": (255, 140, 0),
    "ring": (120, 120, 255), "zone": (90, 90, 160), "camera": (60, 140, 255), "view": (60, 140, 255),
    "tripod": (110, 110, 110), "policy": (200, 200, 255), "odom": (170, 70, 230),
}


# --- modes ----------------------------------------------------------------------------------------------
class ViewerModeError(ValueError):
    """A ``--rerun`` value that is not off, save:PATH, connect[:URL] or serve[:PORT]."""


_FORMS = "use off, save:PATH, connect[:rerun+http://HOST:9876/proxy] or serve[:PORT] (several joined by commas)"


def parse_mode(mode: str) -> list[tuple[str, str]]:
    """The sinks of a mode string: [] for off, else [(kind, argument), ...]."""
    if not isinstance(mode, str) or not mode.strip():
        raise ViewerModeError(f"rerun mode {mode!r}: empty; {_FORMS}")
    if mode.strip() == "off":
        return []
    sinks: list[tuple[str, str]] = []
    for part in mode.split(","):
        part = part.strip()
        kind, sep, arg = part.partition(":")
        if kind == "save" and sep and arg:
            sinks.append(("save", arg))
        elif kind == "connect":
            url = arg if sep else default_url()
            if not (url.startswith(("rerun://", "rerun+http://", "rerun+https://")) and url.endswith(("/proxy", "/relay"))):
                raise ViewerModeError(f"rerun mode {part!r}: a hub URL looks like rerun+http://HOST:9876/proxy "
                                      f"(or /relay)")
            sinks.append(("connect", url))
        elif kind == "serve":
            port = arg if sep else str(DEFAULT_PORT)
            if not port.isdigit() or not 0 < int(port) < 65535:
                raise ViewerModeError(f"rerun mode {part!r}: serve:PORT needs a TCP port number")
            sinks.append(("serve", port))
        else:
            raise ViewerModeError(f"rerun mode {part!r}: {_FORMS}")
    if sum(1 for k, _ in sinks if k == "serve") > 1:
        raise ViewerModeError(f"rerun mode {mode!r}: one serve per process")
    return sinks


def check_mode(mode: str, where: str = "--rerun") -> str:
    """``mode`` if it parses; ValueError naming ``where`` otherwise (for configuration loaders)."""
    try:
        parse_mode(mode)
    except ViewerModeError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return mode


def save_path(mode: str) -> str | None:
    """The file a mode saves to, if any."""
    for kind, arg in parse_mode(mode):
        if kind == "save":
            return arg
    return None


# --- the viewer -------------------------------------------------------------------------------------------
class Viewer:
    """Logging calls for one process. ``enabled`` is fixed at construction: when off no archetype is
    ever built and rerun is never imported. Callers test ``viewer.enabled`` before building anything
    costly (a JPEG, a policy field)."""

    def __init__(self, mode: str = "off", recording_id: str = "odvs", process: str = "") -> None:
        sinks = parse_mode(mode)
        self.mode = mode
        self.process = process
        self.enabled = bool(sinks)
        self.hub = None
        self.urls: dict[str, str] = {}
        self._rec: Any = None
        if not self.enabled:
            return
        import rerun as rr

        self._rr = rr
        self._rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self._rec.set_log_time_enabled(False)
        out = []
        for kind, arg in sinks:
            if kind == "save":
                from pathlib import Path

                Path(arg).parent.mkdir(parents=True, exist_ok=True)
                out.append(rr.FileSink(arg))
            elif kind == "connect":
                out.append(rr.GrpcSink(arg))
            else:
                from .hub import Hub

                self.hub = Hub(port=int(arg)).start()
                self.urls = self.hub.urls()
                out.append(rr.GrpcSink(self.hub.grpc_url))
        self._rec.set_sinks(*out)

    # time ------------------------------------------------------------------------------------------------
    def time(self, sim_s: float | None = None, wall_s: float | None = None) -> None:
        """Set the time of what follows: ``sim`` (simulated seconds of the world's clock, when this
        process knows it) and ``wall`` (Unix time, always; the one timeline every process shares)."""
        if self.enabled:
            if sim_s is not None:
                self._rec.set_time(TIMELINE, duration=float(sim_s))
            self._rec.set_time(WALL_TIMELINE, timestamp=_time.time() if wall_s is None else float(wall_s))

    def step(self, timeline: str, i: int) -> None:
        if self.enabled:
            self._rec.set_time(timeline, sequence=int(i))

    # archetypes --------------------------------------------------------------------------------------------
    def _log(self, path: str, arch: Any, static: bool) -> None:
        self._rec.log(path, arch, static=static)

    def point(self, path: str, u: float, v: float, radius: float = 4.0, colour=None, label: str | None = None) -> None:
        if self.enabled:
            self._log(path, self._rr.Points2D([[u, v]], radii=[radius], colors=[colour] if colour else None,
                                              labels=[label] if label else None), False)

    def points(self, path: str, xy: Sequence, radii=None, colours=None, labels=None, static: bool = False) -> None:
        if self.enabled:
            self._log(path, self._rr.Points2D(xy, radii=radii, colors=colours, labels=labels), static)

    def arrow(self, path: str, u: float, v: float, du: float, dv: float, colour=None) -> None:
        if self.enabled:
            self._log(path, self._rr.Arrows2D(origins=[[u, v]], vectors=[[du, dv]],
                                              colors=[colour] if colour else None), False)

    def arrows(self, path: str, origins: Sequence, vectors: Sequence, colours=None, static: bool = False) -> None:
        if self.enabled:
            self._log(path, self._rr.Arrows2D(origins=origins, vectors=vectors, colors=colours), static)

    def strips(self, path: str, strips: Sequence, colours=None, labels=None, radius: float | None = None,
               static: bool = False) -> None:
        if self.enabled:
            radii = None if radius is None else [radius] * len(strips)
            self._log(path, self._rr.LineStrips2D(strips, colors=colours, labels=labels, radii=radii), static)

    _KINDS = {"points": "Points2D", "arrows": "Arrows2D", "strips": "LineStrips2D"}

    def fields(self, path: str, kind: str, static: bool = False, **fields: Any) -> None:
        """Only the given components of an archetype (``kind`` points | arrows | strips), e.g. the
        styling once as static and then only positions per frame: half the cost of a full log."""
        if self.enabled:
            self._log(path, getattr(self._rr, self._KINDS[kind]).from_fields(**fields), static)

    def jpeg(self, path: str, data: bytes) -> None:
        if self.enabled:
            self._log(path, self._rr.EncodedImage(contents=bytes(data), media_type="image/jpeg"), False)

    def clear(self, path: str) -> None:
        """Remove what ``path`` shows now (e.g. the target once an episode is over)."""
        if self.enabled:
            self._log(path, self._rr.Clear(recursive=False), False)

    def scalar(self, path: str, value: float) -> None:
        if self.enabled:
            self._log(path, self._rr.Scalars(float(value)), False)

    def series_names(self, paths_names: dict[str, str]) -> None:
        """Static names for scalar series (the legend of a time-series view)."""
        if self.enabled:
            for path, name in paths_names.items():
                self._log(path, self._rr.SeriesLines(names=[name]), True)

    def text(self, path: str, message: str, level: str = "INFO") -> None:
        if self.enabled:
            self._log(path, self._rr.TextLog(message, level=level), False)

    def state(self, path: str, value: str | None) -> None:
        """A state timeline lane (e.g. who drives); None or "" is the "nobody" state."""
        if self.enabled:
            self._log(path, self._rr.StateChange(state=[value or "-"]), False)

    def blueprint(self, agents: Sequence[str], robots: Sequence[str] = ("r1",), world: bool = True) -> None:
        """Send the default layout (``system_blueprint``). Only one process per run should."""
        if self.enabled:
            self._rec.send_blueprint(system_blueprint(agents, robots, world))

    def send_blueprint(self, bp: Any) -> None:
        """Send another layout (a ``rerun.blueprint.Blueprint``; e.g. the offline runs' own)."""
        if self.enabled:
            self._rec.send_blueprint(bp)

    def flush(self) -> None:
        if self.enabled:
            self._rec.flush()

    def close(self) -> None:
        if self._rec is not None:
            self._rec.disconnect()
            self._rec = None
        self.enabled = False
        if self.hub is not None:
            self.hub.stop()
            self.hub = None


def whole_time_axis():
    """A time-series x axis showing everything logged, not a window around the time cursor."""
    import rerun.blueprint as rrb

    every = rrb.TimeRangeBoundary.infinite()
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=every, end=every))


def _log_columns():
    """Level and text only: every message already names its agent, and the entity path column
    would take the width the text needs."""
    import rerun.blueprint as rrb
    from rerun.blueprint.encodings import TextLogColumn, TextLogColumnKind

    return rrb.archetypes.TextLogColumns(text_log_columns=[
        TextLogColumn(TextLogColumnKind.EntityPath, visible=False), TextLogColumn(TextLogColumnKind.LogLevel),
        TextLogColumn(TextLogColumnKind.Body)])


def system_blueprint(agents: Sequence[str], robots: Sequence[str] = ("r1",), world: bool = True):
    """The layout a new user sees: the camera images in a row on top; under them the top-down world,
    who drives (state timeline), the learning curves and the event logs."""
    import rerun.blueprint as rrb

    cams = [rrb.Spatial2DView(origin=camera(a), name=f"{a} camera",
                              visual_bounds=rrb.VisualBounds2D(x_range=[0, 640], y_range=[0, 480])) for a in agents]
    top = rrb.Horizontal(*cams) if cams else rrb.TextDocumentView(name="no agents")
    lower = []
    if world:
        lower.append(rrb.Spatial2DView(origin=WORLD, name="world (top-down, truth)"))
    lanes = rrb.Vertical(
        rrb.StateTimelineView(origin="/robots", name="who drives", time_view=whole_time_axis()),
        rrb.TimeSeriesView(origin="/robots", contents=[f"/robots/{r}/command/**" for r in robots],
                           name="accepted command", axis_x=whole_time_axis()),
        row_shares=[1, 2],
    )
    lower.append(lanes)
    # one small plot per series: their scales differ too much for one plot (returns to -60, rates 0..1)
    curves = rrb.Tabs(*[rrb.Grid(*[rrb.TimeSeriesView(origin=learning(a, s), name=s, axis_x=whole_time_axis(),
                                                      plot_legend=rrb.PlotLegend(visible=False))
                                   for s in LEARNING_SERIES], name=f"{a} learning", grid_columns=2)
                        for a in agents]) if agents else rrb.TextDocumentView(name="no learning")
    lower.append(curves)
    logs = rrb.Tabs(rrb.TextLogView(origin="/", name="all events", columns=_log_columns()),
                    *[rrb.TextLogView(origin=f"/agents/{a}/events", name=f"{a} events", columns=_log_columns())
                      for a in agents],
                    *[rrb.TextLogView(origin=f"/robots/{r}/events", name=f"{r} bridge", columns=_log_columns())
                      for r in robots])
    lower.append(logs)
    return rrb.Blueprint(rrb.Vertical(top, rrb.Horizontal(*lower), row_shares=[3, 2]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="expanded", timeline=WALL_TIMELINE))


# --- reading a recording back (tests, scripts; no viewer) -------------------------------------------------
class Row(NamedTuple):
    sim: float | None  # the ``sim`` timeline, seconds (None: not logged on it)
    wall: float | None  # the ``wall`` timeline, Unix seconds
    step: int | None  # the ``episode`` timeline
    component: str  # e.g. "Points2D:positions", "TextLog:text", "StateChange:state"
    value: Any


def read_rrd(*paths) -> dict[str, list[Row]]:
    """{entity path: rows} of every recording in the given .rrd files, each entity's rows in the
    order they were logged (by row id); static data has no times. Uses ``rerun.chunk.RrdReader``
    and pyarrow, no viewer."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    keyed: dict[str, list] = {}
    scale = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
    for path in paths:
        reader = RrdReader(str(path))
        for entry in reader.recordings():
            for ch in reader.stream(store=entry).to_chunks():
                batch = ch.to_record_batch()
                cols: dict[str, list] = {}
                for name, col in zip(batch.schema.names, batch.columns):
                    if name == "rerun.controls.RowId":
                        continue
                    if pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type):
                        k = scale[col.type.unit]
                        cols[name] = [None if x is None else x * k for x in col.cast(pa.int64()).to_pylist()]
                    else:
                        cols[name] = col.to_pylist()
                times = set(ch.timeline_names)
                n = batch.num_rows
                sim = cols.get(TIMELINE, [None] * n)
                wall = cols.get(WALL_TIMELINE, [None] * n)
                step = cols.get(EPISODE_TIMELINE, [None] * n)
                ids = batch.column("rerun.controls.RowId").to_pylist() if "rerun.controls.RowId" in \
                    batch.schema.names else [None] * n
                rows = keyed.setdefault(ch.entity_path, [])
                for i in range(n):
                    for name, values in cols.items():
                        if name not in times and values[i] is not None:
                            rows.append((bytes(ids[i] or b""), len(rows), Row(sim[i], wall[i], step[i], name, values[i])))
    # row ids grow in the order a process logged: within an entity, rows come back in that order
    return {e: [r for _, _, r in sorted(rows, key=lambda x: (x[0], x[1]))] for e, rows in keyed.items()}


def values(data: dict[str, list[Row]], entity: str, component: str) -> list[Row]:
    """The rows of one component of one entity (empty if absent)."""
    return [r for r in data.get(entity, []) if r.component == component]
