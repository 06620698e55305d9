#!/usr/bin/env python3
"""The documentation's screenshots, taken by the Rerun viewer itself from real recordings.

Usage::

    python docs/screenshots.py [--recordings DIR] [--offline RRD] [--out docs/img]
                               [--agent VA] [--only NAME,...] [--jobs N] [--scale S] [--layouts DIR]

``--recordings DIR`` (default ``out/demo/rerun``, which ``odvs-sim demo`` / ``make demo`` writes) holds one
``.rrd`` per process (world.rrd, bridge.rrd, agent-va1.rrd, ...), all of one recording id; they are opened
together, as ``rerun DIR/*.rrd`` would. ``--offline RRD`` is an experiments recording
(``odvs-agent experiment --rerun save:RRD``, entities under ``/train``). Agents, robots, whether there is a
world and a bridge, the experiment rows and the path groups are all found from the entity paths in the
files (``viewer.recording``'s layout); ``--agent`` picks the agent of camera.png and learning.png
(default: the agent with the most learning points, i.e. the one that learned most).

Pictures (``--out``, default ``docs/img``; ``--only overview,camera`` makes a subset):

* ``overview.png``   the default layout, ``viewer.recording.system_blueprint(agents, robots)``
* ``camera.png``     one agent's camera view (``/agents/<va>/camera``: image, ring, detection, heading,
                     track, target, gates, policy arrows)
* ``world.png``      the top-down world map (``/world/top``)
* ``drives.png``     who drives (state timeline of ``/robots``) and the accepted commands; only when the
                     recordings hold a bridge (``/robots/...``)
* ``learning.png``   one agent's learning curves (``/agents/<va>/learning``, one plot per series over the
                     whole time range, ``viewer.recording.whole_time_axis()``)
* ``events.png``     the text log of all events (``/``)
* ``offline_curves.png``  (with ``--offline``) first-agent and transfer success curves (``episode`` timeline)
* ``offline_paths.png``   (with ``--offline``) one group of sample paths (first agent's if there is one)

How: every picture is one run of the native viewer under Xvfb::

    xvfb-run -a -n N -s "-screen 0 (4W+64)x(2H+64)x24" rerun --persist-state --bind 127.0.0.1 --port P \\
        --hide-welcome-screen --screenshot-to RAW.png --window-size WxH LAYOUT.rbl DATA.rrd

LAYOUT.rbl is the picture's blueprint, written by this script
(``rerun.blueprint.Blueprint(...).save("odvs", path)``); ``--layouts DIR`` keeps them
(``rerun DIR/camera.rbl out/demo/rerun/*.rrd`` opens the same view by hand, unless world.rrd's own
blueprint wins the race described below). DATA.rrd is a copy of the recordings made first
(``recordings_only``: ``rerun.chunk``, then ``rerun rrd optimize``; about a second for a demo's 50 MB)
holding one recording (per recording id), no blueprint, only the entities the picture shows, in
few large chunks. The viewer saves
the screenshot at 2 pixels per point; it is scaled to ``--scale`` (default 1: the PNG is W x H points)
with Lanczos. A run takes 3-9 s on an idle 2-core machine (3x that when the machine is busy);
``--jobs`` (default 2) run side by side, each bounded by ``--timeout`` (default 90 s); a run that has
to be stopped is stopped as its own process group (xvfb-run, Xvfb, rerun), by its id.

Problems met, and what is done about them:

* Time cursor: a loaded recording starts with the cursor at the START, so 2D views show nothing yet.
  Every layout has ``TimePanel(play_state="following")``: the cursor goes to the newest data, so the
  pictures show the END of the run (``timeline="wall"`` for the live recordings, ``"episode"`` offline;
  the camera picture ends where that agent's own data ends, the overview where the world's does).
* Which blueprint wins: world.rrd and the offline recording carry their own blueprint, and with
  ``FILES... LAYOUT.rbl`` the viewer showed whichever finished loading last (the files' order and the
  machine's load decided: sorted files put world.rrd last and its layout won every time). The copies
  have no blueprint (``recordings_only``), so the .rbl is the only one.
* Screenshot before the layout: ``--screenshot-to`` does not wait for everything to load; on a busy
  machine it sometimes shot the viewer's automatic layout before the .rbl had been read. The .rbl is
  given FIRST (never failed again in 11 runs at 3-4 viewers side by side on 2 cores).
* Still loading: ``--screenshot-to`` shot a demo's overview with the views' loading dots showing, two of
  three camera images and the world's path missing: the demo's files hold ~4500 small chunks (one per
  JPEG frame, ...), fetched one by one. Compacted (``rerun rrd optimize``: ~110 chunks) they load in time.
* Images missing at the end: the viewer opens files through its "viewer catalog" and fetches chunks
  lazily, near the time cursor; a camera whose last frame is older than the time shown (an agent that
  stopped logging before the world) had no image when the screenshot was taken. Prefetching
  everything (app option ``max_fetch_stage: Everything``) fixes it. Turning the catalog off
  (``use_viewer_catalog: false``) loads each file whole before showing it: 3-4x slower, and the
  screenshot came while data was still arriving; it is used only for events.png, whose data is a few
  small chunks, because only then the text log's columns fit their text (with the catalog, the time
  and entity columns stay as narrow as their headers: "11...", "/age...").
* Hover: the X pointer sits at the centre of the Xvfb screen and the window at its top-left. The
  viewer draws at 2 pixels per point under ``--screenshot-to`` (a 1600x1000 window is 3200x2000
  pixels), so a 3840x2400 screen still put the pointer inside wide windows: a highlighted help
  button, a highlighted plot line (its legend entry hovered). Each run's screen is
  ``(4 W + 64) x (2 H + 64)`` pixels (``xvfb_screen``), so that its centre is right of the window.
* Toasts ("running inside a Docker container", "Software rasterizer detected", "wgpu adapter ..."),
  top right, over the layout: every run gets a fresh HOME (temporary) with the viewer's persisted
  settings written beforehand, ``~/.local/share/rerun/app.ron`` holding the app option
  ``show_notification_toasts: false`` (the viewer's own setting; ``--persist-state`` makes it read the
  file), plus ``check_for_updates_on_startup: false``; and ``~/.config/rerun/analytics.json`` with
  analytics off (what ``rerun analytics disable`` writes). No toast is drawn; the bell icon in the top
  bar of the overview keeps its dot (the notifications exist, unshown). A fresh HOME also keeps the
  user's own viewer state and remembered blueprints out of the pictures.
* The menu bar: hidden (``TopPanel(state="hidden")``) in the single-view pictures, kept in the
  overview, which shows the viewer as a user sees it (with the time panel collapsed to its bar).
* Ports: each viewer listens on a free port of 127.0.0.1 picked here (with the default, 9876, a
  viewer the user already has open would be handed the files instead of a new one starting).

Exit status 0 when every picture asked for was made; 2 when an input or a tool is missing (the message
says what to do: ``make demo``, ``apt-get install xvfb xauth``, ...); 1 when a viewer run failed.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from viewer import recording as rv  # noqa: E402

DEFAULT_RECORDINGS = "out/demo/rerun"
DEFAULT_OUT = "docs/img"
SHOT_TIMEOUT_S = 90.0
ANSI = re.compile(r"\x1b\[[0-9;]*m")
VIEWER_PPP = 2  # the viewer's pixels per point under --screenshot-to (the PNG is 2W x 2H, so is the window)
CAMERA_PX = (640, 480)
NAMES = ("overview", "camera", "world", "drives", "learning", "events", "offline_curves", "offline_paths")

# The viewer's persisted settings for every run (a RON map of RON strings, as the viewer writes it;
# fields left out keep their defaults).
APP_OPTIONS = ("show_notification_toasts:false,check_for_updates_on_startup:false,"
               "max_fetch_stage:Everything")


class Missing(RuntimeError):
    """An input or a tool is missing; the message says what to do."""


# --- what the recordings hold ---------------------------------------------------------------------------
@dataclass
class Inputs:
    files: list[Path]
    agents: list[str] = field(default_factory=list)
    robots: list[str] = field(default_factory=list)
    world: bool = False
    bridge: bool = False
    learning_points: dict[str, int] = field(default_factory=dict)  # agent -> rows under learning/
    recording_ids: set[str] = field(default_factory=set)
    entities: set[str] = field(default_factory=set)


def entity_rows(path: Path) -> tuple[dict[str, int], set[str]]:
    """({entity path: rows}, {recording ids}) of the recordings in one .rrd file (no data decoded)."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    ids: set[str] = set()
    reader = RrdReader(str(path))
    for entry in reader.recordings():
        ids.add(entry.recording_id)
        for ch in reader.stream(store=entry).to_chunks():
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    return rows, ids


def scan(files: Sequence[Path]) -> Inputs:
    """Agents, robots, world and bridge of live recordings, from their entity paths."""
    inp = Inputs(files=list(files))
    agents: set[str] = set()
    robots: set[str] = set()
    for f in files:
        rows, ids = entity_rows(f)
        inp.recording_ids |= ids
        inp.entities |= set(rows)
        for ent, n in rows.items():
            parts = ent.strip("/").split("/")
            if parts[0] == "agents" and len(parts) >= 2:
                agents.add(parts[1])
                if len(parts) >= 3 and parts[2] == "learning":
                    inp.learning_points[parts[1]] = inp.learning_points.get(parts[1], 0) + n
            elif parts[0] == "robots" and len(parts) >= 2:
                robots.add(parts[1])
                inp.bridge = True
            elif ent.startswith(rv.WORLD + "/"):
                inp.world = True
                if len(parts) >= 4 and parts[2] in ("robot", "path"):
                    robots.add(parts[3])
    inp.agents = sorted(agents)
    inp.robots = sorted(robots)
    return inp


def main_agent(inp: Inputs, wanted: str | None = None) -> str | None:
    """The agent of camera.png and learning.png: ``wanted``, else the one with most learning points."""
    if wanted:
        if wanted not in inp.agents:
            raise Missing(f"agent {wanted!r} is not in the recordings (agents: {', '.join(inp.agents) or 'none'})")
        return wanted
    if not inp.agents:
        return None
    return max(inp.agents, key=lambda a: (inp.learning_points.get(a, 0), -inp.agents.index(a)))


@dataclass
class Offline:
    file: Path
    runs: list[str]  # /train/<run> ids with a success_rate series, e.g. first-agent/first/paper
    path_groups: list[str]  # entity paths of path groups, e.g. /train/first-agent/first/paper/paths
    last_episode: dict[str, int] = field(default_factory=dict)  # run -> last episode of its curve


def scan_offline(path: Path) -> Offline:
    from rerun.chunk import RrdReader

    runs: set[str] = set()
    groups: set[str] = set()
    last: dict[str, int] = {}
    reader = RrdReader(str(path))
    for entry in reader.recordings():
        for ch in reader.stream(store=entry).to_chunks():
            e = ch.entity_path
            if not e.startswith("/train/"):
                continue
            if e.endswith("/ring"):
                groups.add(e[:-len("/ring")])
            elif e.endswith("/success_rate"):
                run = e[len("/train/"):-len("/success_rate")]
                runs.add(run)
                if rv.EPISODE_TIMELINE in ch.timeline_names:
                    eps = [x for x in ch.to_record_batch().column(rv.EPISODE_TIMELINE).to_pylist() if x is not None]
                    if eps:
                        last[run] = max(last.get(run, 0), int(max(eps)))
    return Offline(path, sorted(runs), sorted(groups), last)


# --- the layouts ------------------------------------------------------------------------------------------
def _panels(timeline: str, *, top: bool = False, time: str = "collapsed") -> list:
    import rerun.blueprint as rrb

    return [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
            rrb.TopPanel(state="expanded" if top else "hidden"),
            rrb.TimePanel(state=time, timeline=timeline, play_state="following")]


def _camera_view(agent: str):
    import rerun.blueprint as rrb

    return rrb.Spatial2DView(origin=rv.camera(agent), name=f"{agent} camera",
                             visual_bounds=rrb.VisualBounds2D(x_range=[0, CAMERA_PX[0]], y_range=[0, CAMERA_PX[1]]))


def overview_blueprint(agents: Sequence[str], robots: Sequence[str], world: bool = True):
    """The default layout as the processes send it, with the time cursor following the newest data."""
    import rerun.blueprint as rrb

    bp = rv.system_blueprint(agents, robots or ("r1",), world)
    return rrb.Blueprint(bp.root_container, *_panels(rv.WALL_TIMELINE, top=True, time="collapsed"))


def camera_blueprint(agent: str):
    import rerun.blueprint as rrb

    return rrb.Blueprint(_camera_view(agent), *_panels(rv.WALL_TIMELINE))


def world_blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Spatial2DView(origin=rv.WORLD, name="world (top-down, truth)"),
                         *_panels(rv.WALL_TIMELINE))


def drives_blueprint(robots: Sequence[str]):
    import rerun.blueprint as rrb

    lanes = rrb.Vertical(
        rrb.StateTimelineView(origin="/robots", name="who drives", time_view=rv.whole_time_axis()),
        rrb.TimeSeriesView(origin="/robots", contents=[f"/robots/{r}/command/**" for r in robots],
                           name="accepted command", axis_x=rv.whole_time_axis()),
        row_shares=[1, 2])
    return rrb.Blueprint(lanes, *_panels(rv.WALL_TIMELINE, time="hidden"))


def learning_blueprint(agent: str, series: Sequence[str] = rv.LEARNING_SERIES):
    """One plot per series (their scales differ: episodes in the tens, epsilon and success in 0..1)."""
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(origin=rv.learning(agent, s), name=f"{agent} {s}", axis_x=rv.whole_time_axis(),
                                plot_legend=rrb.PlotLegend(visible=False)) for s in series]
    return rrb.Blueprint(rrb.Grid(*plots, grid_columns=3), *_panels(rv.WALL_TIMELINE, time="hidden"))


def events_blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.TextLogView(origin="/", name="all events"), *_panels(rv.WALL_TIMELINE, time="hidden"))


def episode_axis(last: int | None):
    """An x axis from episode 0 to ``last`` (None: everything logged)."""
    import rerun.blueprint as rrb

    if not last:
        return rv.whole_time_axis()
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seq=0),
                                                 end=rrb.TimeRangeBoundary.absolute(seq=int(last))))


def offline_curves_blueprint(runs: Sequence[str], last_episode: dict[str, int] | None = None):
    """Success curves side by side: the first-agent rows, then the transfer rows, one plot per preset
    (``transfer/<scenario>/<preset>``; a legend of a dozen long names would not fit in one plot), each
    over its own episodes (``last_episode``: run -> its last episode; short runs would be squeezed to
    the left of an axis as long as the longest run)."""
    import rerun.blueprint as rrb

    groups: dict[str, list[str]] = {}
    for r in runs:
        parts = r.split("/")
        if parts[0] == "first-agent":
            groups.setdefault("first-agent", []).append(r)
        elif parts[0] == "transfer":
            groups.setdefault(f"transfer, {parts[2] if len(parts) > 2 else '?'}", []).append(r)
    if not groups:  # other experiments only: show what there is
        groups["curves"] = list(runs)
    last_episode = last_episode or {}
    views = [rrb.TimeSeriesView(origin="/train", name=name, contents=[rv.train(r, "success_rate") for r in mine],
                                axis_x=episode_axis(max((last_episode.get(r, 0) for r in mine), default=0)),
                                plot_legend=rrb.PlotLegend(rrb.Corner2D.RightBottom))
             for name, mine in groups.items()]
    root = views[0] if len(views) == 1 else rrb.Horizontal(*views)
    return rrb.Blueprint(root, *_panels(rv.EPISODE_TIMELINE, time="hidden"))


def paths_group(groups: Sequence[str]) -> str | None:
    """The path group of offline_paths.png: the first agent's, else the first one."""
    for g in groups:
        if g.startswith("/train/first-agent/"):
            return g
    return groups[0] if groups else None


def offline_paths_blueprint(group: str):
    import rerun.blueprint as rrb

    view = rrb.Spatial2DView(origin=group, name=group.removeprefix("/train/"),
                             visual_bounds=rrb.VisualBounds2D(x_range=[0, CAMERA_PX[0]], y_range=[0, CAMERA_PX[1]]))
    return rrb.Blueprint(view, *_panels(rv.EPISODE_TIMELINE, time="hidden"))


@dataclass
class Shot:
    name: str
    blueprint: Any
    files: list[Path]
    size: tuple[int, int]  # window, logical points
    what: str
    content: tuple[str, ...] | None = None  # entity path filters of the data it needs (None: all)
    catalog: bool = True  # open the files through the viewer catalog (lazy chunks, see the docstring)


def event_entities(inp: Inputs) -> list[str]:
    """The text logs of the live recordings (``/agents/<va>/events``, ``/robots/<r>/events``, ...)."""
    return sorted(e for e in inp.entities if e.endswith("/events"))


def plan(inp: Inputs | None, offline: Offline | None = None, agent: str | None = None) -> tuple[list[Shot], list[str]]:
    """The pictures to take and the notes on those that cannot be (e.g. no bridge)."""
    shots: list[Shot] = []
    notes: list[str] = []
    if inp is not None:
        files = inp.files
        va = main_agent(inp, agent)
        shots.append(Shot("overview", overview_blueprint(inp.agents, inp.robots, inp.world), files, (1600, 1000),
                          f"the default layout ({', '.join(inp.agents) or 'no agents'}; "
                          f"{', '.join(inp.robots) or 'no robots'})"))
        if va:
            shots.append(Shot("camera", camera_blueprint(va), files, (800, 600), f"{va}'s camera view",
                              content=(rv.camera(va) + "/**",)))
        else:
            notes.append("camera: no agent in the recordings")
        if inp.world:
            shots.append(Shot("world", world_blueprint(), files, (1200, 600), "the top-down world map",
                              content=(rv.WORLD + "/**",)))
        else:
            notes.append("world: no /world/top in the recordings (no world.rrd?)")
        if inp.bridge:
            shots.append(Shot("drives", drives_blueprint(inp.robots), files, (1200, 600),
                              "who drives and the accepted commands", content=("/robots/**",)))
        else:
            notes.append("drives: no bridge recording (/robots/...): skipped")
        if va and inp.learning_points.get(va):
            series = [s for s in rv.LEARNING_SERIES if rv.learning(va, s) in inp.entities]
            shots.append(Shot("learning", learning_blueprint(va, series), files, (1200, 640),
                              f"{va}'s learning curves", content=(f"/agents/{va}/learning/**",)))
        elif va:
            notes.append(f"learning: {va} logged no learning curves")
        logs = event_entities(inp)
        if logs:
            # a few small chunks: loaded whole (no catalog), the table's columns fit their text
            shots.append(Shot("events", events_blueprint(), files, (1400, 560), "all events",
                              content=tuple(logs), catalog=False))
        else:
            notes.append("events: no text log (/.../events) in the recordings")
    if offline is not None:
        if offline.runs:
            shots.append(Shot("offline_curves", offline_curves_blueprint(offline.runs, offline.last_episode),
                              [offline.file], (1500, 640), "first-agent and transfer success curves",
                              content=("/train/first-agent/**", "/train/transfer/**")))
        else:
            notes.append(f"offline_curves: no /train/.../success_rate in {offline.file}")
        g = paths_group(offline.path_groups)
        if g:
            shots.append(Shot("offline_paths", offline_paths_blueprint(g), [offline.file], (800, 640),
                              f"sample paths {g.removeprefix('/train/')}", content=(g + "/**",)))
        else:
            notes.append(f"offline_paths: no path group in {offline.file}")
    return shots, notes


# --- taking a picture -------------------------------------------------------------------------------------
def recordings_only(files: Sequence[Path], where: Path, tag: str, content: Sequence[str] | None = None,
                    rerun: str | None = None, timeout: float = 60.0) -> list[Path]:
    """The recordings of ``files`` copied without their blueprints, and only the entities a picture
    shows (``content``: entity path filters, None for all): one file per (application id, recording
    id), written with ``rerun.chunk`` (chunks untouched), then compacted by ``rerun rrd optimize``
    when the viewer binary ``rerun`` is given (a demo's ~4500 small chunks become ~100; under a
    second for 50 MB). Without the copy, the layout the viewer shows is whichever blueprint finished
    loading last, the .rbl or world.rrd's own; without the compaction, the viewer was still fetching
    chunks (camera images, the robot's path) when it took the screenshot."""
    from rerun.chunk import LazyChunkStream, RrdReader

    groups: dict[tuple[str, str], list] = {}
    for f in files:
        reader = RrdReader(str(f))
        for entry in reader.recordings():
            stream = reader.stream(store=entry)
            if content is not None:
                stream = stream.filter(content=list(content))
            groups.setdefault((entry.application_id, entry.recording_id), []).append(stream)
    where.mkdir(parents=True, exist_ok=True)
    out = []
    for k, ((app, rec), streams) in enumerate(sorted(groups.items())):
        path = where / f"{tag}-{k}.rrd"
        raw = path.with_suffix(".raw.rrd") if rerun else path
        LazyChunkStream.merge(*streams).write_rrd(raw, application_id=app, recording_id=rec)
        if rerun:
            try:
                r = subprocess.run([rerun, "rrd", "optimize", str(raw), "-o", str(path)], stdin=subprocess.DEVNULL,
                                   capture_output=True, text=True, timeout=timeout)
                ok = r.returncode == 0 and path.is_file()
            except subprocess.TimeoutExpired:
                ok = False
            if ok:
                raw.unlink()
            else:
                print(f"screenshots: warning: `rerun rrd optimize` failed on {raw}; using it as it is",
                      file=sys.stderr)
                path.unlink(missing_ok=True)
                raw.rename(path)
        out.append(path)
    return out


def rerun_binary() -> str:
    try:
        import rerun_cli
    except ImportError:
        raise Missing("the Rerun viewer is not installed (rerun_cli): pip install rerun-sdk") from None
    exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    if not os.access(exe, os.X_OK):
        raise Missing(f"the Rerun viewer binary is missing ({exe}): reinstall rerun-sdk")
    return exe


def xvfb_run() -> str:
    exe = shutil.which("xvfb-run")
    if exe is None:
        raise Missing("xvfb-run is not installed (the viewer needs an X server): apt-get install xvfb xauth")
    return exe


def xvfb_screen(w: int, h: int) -> str:
    """An Xvfb screen for a window of w x h points at the top-left: twice as wide as the window (in
    pixels) plus a margin, so that the X pointer, which starts at the screen's centre, is outside it."""
    return f"{2 * VIEWER_PPP * w + 64}x{VIEWER_PPP * h + 64}x24"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_home(where: Path, catalog: bool = True) -> dict[str, str]:
    """A fresh HOME with the viewer's settings (no toasts, no update check, prefetch all, no analytics);
    returns the environment for the viewer."""
    home = where / "home"
    data, config, cache, run = (home / ".local/share", home / ".config", home / ".cache", where / "run")
    (data / "rerun").mkdir(parents=True, exist_ok=True)
    (config / "rerun").mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    run.mkdir(mode=0o700, parents=True, exist_ok=True)
    options = APP_OPTIONS + ("" if catalog else ",use_viewer_catalog:false")
    (data / "rerun" / "app.ron").write_text('{\n    "app": "(app_options:(%s))",\n}\n' % options)
    (config / "rerun" / "analytics.json").write_text(json.dumps({
        "analytics_enabled": False, "analytics_id": uuid.uuid4().hex, "metadata": {},
        "config_file_path": str(config / "rerun" / "analytics.json"),
        "data_dir_path": str(data / "rerun" / "analytics")}))
    env = dict(os.environ, HOME=str(home), XDG_DATA_HOME=str(data), XDG_CONFIG_HOME=str(config),
               XDG_CACHE_HOME=str(cache), XDG_RUNTIME_DIR=str(run), RUST_LOG="warn")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _stop_group(proc: subprocess.Popen) -> None:
    """Stop the process group this script started for one picture (xvfb-run, Xvfb, rerun), by its id."""
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def take(shot: Shot, out: Path, work: Path, *, rerun: str, xvfb: str, server: int, scale: float = 1.0,
         timeout: float = SHOT_TIMEOUT_S, layouts: Path | None = None) -> float:
    """One picture: write the layout, run the viewer under Xvfb, scale the PNG to ``out/<name>.png``.
    Returns the seconds it took; raises RuntimeError with the viewer's last words if it failed."""
    from PIL import Image

    t0 = time.monotonic()
    where = work / shot.name
    where.mkdir(parents=True, exist_ok=True)
    rbl = (layouts or where) / f"{shot.name}.rbl"
    rbl.parent.mkdir(parents=True, exist_ok=True)
    shot.blueprint.save(rv.APP_ID, str(rbl))
    raw = where / "raw.png"
    w, h = shot.size
    cmd = [xvfb, "-a", "-n", str(server), "-s", f"-screen 0 {xvfb_screen(w, h)}",
           rerun, "--persist-state", "--bind", "127.0.0.1", "--port", str(free_port()), "--hide-welcome-screen",
           "--screenshot-to", str(raw), "--window-size", f"{w}x{h}", str(rbl), *map(str, shot.files)]
    log = where / "viewer.log"

    def last_words() -> str:
        lines = ANSI.sub("", log.read_text(errors="replace")).strip().splitlines()[-5:]
        return "".join("\n    " + line for line in lines)

    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=viewer_home(where, shot.catalog), stdin=subprocess.DEVNULL, stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait(timeout)
        except subprocess.TimeoutExpired:
            _stop_group(proc)
            raise RuntimeError(f"{shot.name}: the viewer took more than {timeout:.0f} s, stopped:{last_words()}") \
                from None
    if rc != 0 or not raw.exists():
        raise RuntimeError(f"{shot.name}: the viewer exited with {rc} and no screenshot:{last_words()}")
    img = Image.open(raw).convert("RGB")
    size = (round(w * scale), round(h * scale))
    if img.size != size:
        img = img.resize(size, Image.LANCZOS)
    out.mkdir(parents=True, exist_ok=True)
    img.save(out / f"{shot.name}.png", optimize=True)
    return time.monotonic() - t0


# --- command line -------------------------------------------------------------------------------------------
def find_recordings(directory: Path) -> list[Path]:
    files = sorted(directory.glob("*.rrd")) if directory.is_dir() else []
    if not files:
        raise Missing(f"no recordings (*.rrd) in {directory}: run `make demo` first "
                      f"(or pass --recordings DIR with the .rrd files of one run)")
    return files


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Take the documentation's screenshots with the Rerun viewer.",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--recordings", default=None,
                    help=f"directory of one run's .rrd files (default: {DEFAULT_RECORDINGS} in the repository)")
    ap.add_argument("--offline", default=None, help="an offline experiments recording (.rrd)")
    ap.add_argument("--out", default=None, help=f"where the PNGs go (default: {DEFAULT_OUT} in the repository)")
    ap.add_argument("--agent", default=None, help="agent of camera.png and learning.png (default: most learning)")
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(NAMES)}")
    ap.add_argument("--jobs", type=int, default=2, help="viewers run side by side")
    ap.add_argument("--scale", type=float, default=1.0, help="PNG pixels per window point (the viewer renders 2)")
    ap.add_argument("--timeout", type=float, default=SHOT_TIMEOUT_S, help="seconds per picture at most")
    ap.add_argument("--layouts", default=None, help="also keep the .rbl layouts in this directory")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    recordings = Path(args.recordings) if args.recordings else ROOT / DEFAULT_RECORDINGS
    out = Path(args.out) if args.out else ROOT / DEFAULT_OUT
    only = None
    if args.only:
        only = {n.strip() for n in args.only.split(",") if n.strip()}
        bad = only - set(NAMES)
        if bad:
            print(f"screenshots: unknown picture(s) {', '.join(sorted(bad))}; choose from {', '.join(NAMES)}",
                  file=sys.stderr)
            return 2
    live_wanted = only is None or bool(only - {"offline_curves", "offline_paths"})
    notes: list[str] = []
    try:
        inp = scan(find_recordings(recordings)) if live_wanted else None
        offline = None
        if args.offline:
            p = Path(args.offline)
            if not p.is_file():
                raise Missing(f"no offline recording at {p}: make one with "
                              f"`odvs-agent experiment --size demo --out out/exp --rerun save:{p}`")
            offline = scan_offline(p)
        shots, notes = plan(inp, offline, args.agent)
        if only is not None:
            shots = [s for s in shots if s.name in only]
        if not shots:
            raise Missing("nothing to take (see the notes above)" if notes else "nothing to take")
        rerun, xvfb = rerun_binary(), xvfb_run()
    except Missing as exc:
        for n in notes:
            print(f"screenshots: {n}", file=sys.stderr)
        print(f"screenshots: {exc}", file=sys.stderr)
        return 2
    if inp is not None:
        print(f"recordings: {len(inp.files)} files in {recordings} (agents {', '.join(inp.agents) or '-'}; "
              f"robots {', '.join(inp.robots) or '-'}; world {'yes' if inp.world else 'no'}; "
              f"bridge {'yes' if inp.bridge else 'no'})")
        if len(inp.recording_ids) > 1:
            print(f"screenshots: warning: the files hold {len(inp.recording_ids)} recording ids "
                  f"({', '.join(sorted(inp.recording_ids))}); the viewer shows them as separate recordings",
                  file=sys.stderr)
    for n in notes:
        print(f"note: {n}")
    layouts = Path(args.layouts) if args.layouts else None
    failures = 0
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="odvs-shots-") as tmp:
        clean: dict[tuple, list[Path]] = {}
        for shot in shots:  # the data each picture needs, without blueprints (see recordings_only)
            key = (tuple(shot.files), shot.content)
            if key not in clean:
                clean[key] = recordings_only(shot.files, Path(tmp) / "data", f"rec{len(clean)}", shot.content,
                                             rerun=rerun)
            shot.files = clean[key]

        def one(k_shot):
            k, shot = k_shot
            if k and k < args.jobs:
                time.sleep(0.5 * k)  # stagger the first starts a little
            kw = dict(rerun=rerun, xvfb=xvfb, scale=args.scale, timeout=args.timeout, layouts=layouts)
            try:
                return shot, take(shot, out, Path(tmp) / "try1", server=100 + 10 * k, **kw)
            except RuntimeError as exc:  # once more (e.g. an X display taken meanwhile), then give up
                print(f"screenshots: {exc}\n    trying {shot.name} once more", file=sys.stderr)
                return shot, take(shot, out, Path(tmp) / "try2", server=105 + 10 * k, **kw)

        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            futures = [pool.submit(one, ks) for ks in enumerate(shots)]
            for fut, shot in zip(futures, shots):
                try:
                    _, dt = fut.result()
                    print(f"{out / (shot.name + '.png')}: {shot.what} ({dt:.1f} s)")
                except Exception as exc:  # noqa: BLE001 - report each failed picture, go on with the others
                    failures += 1
                    print(f"screenshots: {exc}", file=sys.stderr)
    print(f"{len(shots) - failures} of {len(shots)} pictures in {time.monotonic() - t0:.0f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
