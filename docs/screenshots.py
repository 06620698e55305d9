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

How: every picture is one run of the viewer without a window (``rerun --headless``, new in rerun 0.47),
driven through its control API (``rerun.Viewer``)::

    rerun --headless --bind 127.0.0.1 --port P --hide-welcome-screen --window-size WxH
    viewer = rerun.Viewer.connect("rerun+http://127.0.0.1:P/proxy")
    viewer.set_settings(VIEWER_SETTINGS); viewer.open([LAYOUT.rbl, DATA.rrd])
    ... wait until the layout's views are shown and nothing is loading ...
    viewer.set_time(TIMELINE, play_state="following"); ... wait until the cursor is at the end ...
    PNG = viewer.take_screenshot()

LAYOUT.rbl is the picture's blueprint, written by this script
(``rerun.blueprint.Blueprint(...).save("odvs", path)``); ``--layouts DIR`` keeps them
(``rerun DIR/camera.rbl out/demo/rerun/*.rrd`` opens the same view by hand, unless world.rrd's own
blueprint wins: with 0.41 the viewer showed whichever finished loading last). DATA.rrd is a copy of the
recordings made first (``recordings_only``: ``rerun.chunk``, then ``rerun rrd optimize``; 1.7 s for a
one-goal demo's 36 MB, 5320 chunks -> 103) holding one recording (per recording id), no blueprint, only
the entities the picture shows, in few large chunks. The viewer renders at one pixel per point: the PNG
is W x H, scaled to ``--scale`` (default 1) with Lanczos. A run took 2-10 s on a busy 2-core machine
(load 7; the overview is the slowest), all eight pictures 28 s (``odvs-sim demo --goals 1``, then
``odvs-agent experiment --size smoke --rerun save:RRD``, then this script with ``--offline RRD``);
``--jobs`` (default 2) run side by side, each bounded by ``--timeout`` (default 90 s); each viewer is
stopped by its process id (SIGINT, then SIGKILL for its process group).

The headless viewer needs a graphics adapter: on a machine without a GPU, Mesa's software Vulkan driver
(Debian: ``apt-get install mesa-vulkan-drivers``). Without one it exits at once ("No graphics adapter
was found"; with only OpenGL's llvmpipe: "Failed to get render context"), and the script says what to
install (exit status 2).

Problems met, and what is done about them:

* Time cursor: a loaded recording starts playing from its START, so 2D views show little or nothing.
  Rerun 0.41 let a blueprint say ``TimePanel(play_state="following")``; 0.47 removed that field (the
  play state belongs to the viewer now), so every picture asks the viewer itself, once the data is in,
  to follow the newest data on its timeline (``wall`` for the live recordings, ``episode`` offline) and
  waits until the cursor is at the timeline's end: the pictures show the END of the run (the camera
  picture ends where that agent's own data ends, the overview where the world's does).
* Which blueprint wins: world.rrd and the offline recording carry their own blueprint; the copies have
  none (``recordings_only``), so the .rbl is the only one. The script checks that the views the viewer
  reports are the layout's before it takes the picture.
* Still loading: through its "viewer catalog" the viewer fetches chunks lazily, near the time cursor,
  and a picture showed the views' loading dots, the camera image and the robot's path missing. Every
  run turns the catalog off (``use_viewer_catalog: false``: each file is loaded whole) and waits until
  the viewer reports nothing loading; the copies are compacted (``rerun rrd optimize``), so they load
  in about a second. With the catalog off, the text log's columns also fit their text.
* Following takes frames: right after the cursor moved, a text log still showed its first rows (it
  scrolls to the cursor's row over the next frames). Screenshots are taken until two in a row are the
  same (``SETTLE_SHOTS`` at most).
* Settings: the viewer's settings (toasts off, no update check, no window decorations, no welcome
  screen, catalog off) are set through the API before anything is opened (``VIEWER_SETTINGS``; the
  0.47 headless viewer did not apply the ``app.ron`` file the 0.41 runs wrote). Every run gets a fresh HOME (temporary)
  with ``~/.config/rerun/analytics.json`` turning analytics off (what ``rerun analytics disable``
  writes); it also keeps the user's own viewer state and remembered blueprints out of the pictures.
* The menu bar: hidden (``TopPanel(state="hidden")``) in the single-view pictures, kept in the
  overview, which shows the viewer as a user sees it (with the time panel collapsed to its bar). On a
  software rasterizer the menu bar carries the viewer's own "Software rasterizer" warning (and
  "Docker" in a container).
* Ports: each viewer listens on a free port of 127.0.0.1 picked here (with the default, 9876, a
  viewer or hub the user already runs would be asked instead).

Exit status 0 when every picture asked for was made; 2 when an input or a tool is missing (the message
says what to do: ``make demo``, ``apt-get install mesa-vulkan-drivers``, ...); 1 when a viewer run failed.
"""
from __future__ import annotations

import argparse
import json
import os
import re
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
from typing import Any, NamedTuple, Sequence

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from viewer import recording as rv  # noqa: E402

DEFAULT_RECORDINGS = "out/demo/rerun"
DEFAULT_OUT = "docs/img"
SHOT_TIMEOUT_S = 90.0
SETTLE_SHOTS = 8  # screenshots at most until two in a row are the same (the views have followed the cursor)
ANSI = re.compile(r"\x1b\[[0-9;]*m")
CAMERA_PX = (640, 480)
NAMES = ("overview", "camera", "world", "drives", "learning", "events", "offline_curves", "offline_paths")

# The viewer's settings for every run, set through its API before anything is opened (the keys of
# rerun.Viewer.get_settings(); those left out keep their defaults).
VIEWER_SETTINGS = {"show_notification_toasts": False, "check_for_updates_on_startup": False,
                   "custom_window_decorations": False, "enable_welcome_screen": False,
                   "use_viewer_catalog": False, "max_fetch_stage": "Everything"}
NO_GRAPHICS = ("No graphics adapter was found", "Failed to get render context", "Failed to create render state")


class Missing(RuntimeError):
    """An input or a tool is missing; the message says what to do."""


class ShotFailed(RuntimeError):
    """A viewer run did not give its picture; the message has the viewer's last words."""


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
            rrb.TimePanel(state=time, timeline=timeline)]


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
    timeline: str = rv.WALL_TIMELINE  # the timeline whose end the picture shows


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
            shots.append(Shot("events", events_blueprint(), files, (1400, 560), "all events", content=tuple(logs)))
        else:
            notes.append("events: no text log (/.../events) in the recordings")
    if offline is not None:
        if offline.runs:
            shots.append(Shot("offline_curves", offline_curves_blueprint(offline.runs, offline.last_episode),
                              [offline.file], (1500, 640), "first-agent and transfer success curves",
                              content=("/train/first-agent/**", "/train/transfer/**"), timeline=rv.EPISODE_TIMELINE))
        else:
            notes.append(f"offline_curves: no /train/.../success_rate in {offline.file}")
        g = paths_group(offline.path_groups)
        if g:
            shots.append(Shot("offline_paths", offline_paths_blueprint(g), [offline.file], (800, 640),
                              f"sample paths {g.removeprefix('/train/')}", content=(g + "/**",),
                              timeline=rv.EPISODE_TIMELINE))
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


def vulkan_drivers() -> list[str]:
    """The Vulkan driver manifests the loader would find (``VK_DRIVER_FILES`` / ``VK_ICD_FILENAMES``,
    else the ``vulkan/icd.d`` folders); empty: the headless viewer will find no adapter (on a machine
    without a GPU, ``apt-get install mesa-vulkan-drivers`` brings the software one)."""
    given = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if given:
        return [f for f in given.split(os.pathsep) if os.path.isfile(f)]
    dirs = [os.environ.get("XDG_CONFIG_HOME", ""), "/etc/xdg", "/etc", *os.environ.get(
        "XDG_DATA_DIRS", "/usr/local/share:/usr/share").split(os.pathsep), "/usr/local/share", "/usr/share"]
    return sorted({str(f) for d in dirs if d for f in Path(d, "vulkan", "icd.d").glob("*.json")})


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def viewer_home(where: Path) -> dict[str, str]:
    """A fresh HOME (analytics off, none of the user's viewer state); returns the environment for the viewer."""
    home = where / "home"
    data, config, cache, run = (home / ".local/share", home / ".config", home / ".cache", where / "run")
    (data / "rerun").mkdir(parents=True, exist_ok=True)
    (config / "rerun").mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    run.mkdir(mode=0o700, parents=True, exist_ok=True)
    (config / "rerun" / "analytics.json").write_text(json.dumps({
        "analytics_enabled": False, "analytics_id": uuid.uuid4().hex, "metadata": {},
        "config_file_path": str(config / "rerun" / "analytics.json"),
        "data_dir_path": str(data / "rerun" / "analytics")}))
    env = dict(os.environ, HOME=str(home), XDG_DATA_HOME=str(data), XDG_CONFIG_HOME=str(config),
               XDG_CACHE_HOME=str(cache), XDG_RUNTIME_DIR=str(run), RUST_LOG="warn")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _stop(proc: subprocess.Popen) -> int | None:
    """Stop one viewer this script started, by its id: SIGINT (it exits cleanly), then SIGKILL to its
    process group (it is the leader of its own), each after a bounded wait. Its exit code."""
    for sig in (signal.SIGINT, signal.SIGKILL):
        if proc.poll() is not None:
            break
        try:
            if sig == signal.SIGKILL:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            continue
    return proc.poll()


def layout_views(bp) -> list[tuple[str, str]]:
    """(view class, origin) of every view of a blueprint, depth first, as the viewer reports them (it
    reports ``/train/x/`` as ``/train/x``)."""
    def walk(part):
        if hasattr(part, "class_identifier"):
            yield str(part.class_identifier), "/" + str(part.origin).strip("/")
        else:
            for child in getattr(part, "contents", ()) or ():
                yield from walk(child)

    return list(walk(getattr(bp, "root_container", bp)))


class Taken(NamedTuple):
    seconds: float
    timeline: str
    cursor: int | None  # where the time cursor was when the picture was taken (None: static data only)
    end: int | None  # the end of the timeline in the picture's data
    views: list  # (view class, origin) of the views the viewer showed


def _active(state):
    for rec in state.recordings:
        if rec.store_id == state.active_recording:
            return rec
    return None


def _failed(proc: subprocess.Popen, died, step: str, name: str, exc: Exception) -> Exception:
    """The error for a viewer API call that failed: the viewer's own end if it died (give it a moment),
    else the call's error."""
    try:
        proc.wait(2.0)
    except subprocess.TimeoutExpired:
        return ShotFailed(f"{name}: the viewer failed at {step}: {exc}")
    return died(step)


def take(shot: Shot, out: Path, work: Path, *, rerun: str, scale: float = 1.0, timeout: float = SHOT_TIMEOUT_S,
         layouts: Path | None = None) -> Taken:
    """One picture: write the layout, start a headless viewer, open the layout and the data through its
    API, put the time cursor at the end, take the screenshot, stop the viewer, and scale the PNG to
    ``out/<name>.png``. Raises Missing when the viewer has no graphics adapter, ShotFailed with the
    viewer's last words when it failed otherwise."""
    import io

    import rerun as rr
    from PIL import Image

    t0 = time.monotonic()
    deadline = t0 + timeout
    where = work / shot.name
    where.mkdir(parents=True, exist_ok=True)
    rbl = (layouts or where) / f"{shot.name}.rbl"
    rbl.parent.mkdir(parents=True, exist_ok=True)
    shot.blueprint.save(rv.APP_ID, str(rbl))
    w, h = shot.size
    port = free_port()
    cmd = [rerun, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
           "--window-size", f"{w}x{h}"]
    log = where / "viewer.log"
    expected = layout_views(shot.blueprint)

    def last_words() -> str:
        lines = ANSI.sub("", log.read_text(errors="replace")).strip().splitlines() if log.exists() else []
        return "".join("\n    " + line for line in lines[-5:])

    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=viewer_home(where), stdin=subprocess.DEVNULL, stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)

    def died(what: str) -> Exception:
        text = log.read_text(errors="replace")
        if any(s in text for s in NO_GRAPHICS):
            return Missing(f"{shot.name}: the headless viewer found no graphics adapter; without a GPU install "
                           f"Mesa's software Vulkan driver: apt-get install mesa-vulkan-drivers")
        return ShotFailed(f"{shot.name}: the viewer exited with {proc.returncode} before {what}:{last_words()}")

    def until(what: str, check):
        """check()'s first true answer, polled until the deadline; the viewer must stay up."""
        while True:
            if proc.poll() is not None:
                raise died(what)
            got = check()
            if got:
                return got
            if time.monotonic() > deadline:
                raise ShotFailed(f"{shot.name}: no {what} within {timeout:.0f} s:{last_words()}")
            time.sleep(0.1)

    step = "its port open"
    try:
        until(step, lambda: _port_open(port))
        step = "its settings set"
        viewer = rr.Viewer.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        viewer.set_settings(VIEWER_SETTINGS)
        step = "the files opened"
        opened = viewer.open([str(rbl), *map(str, shot.files)])

        def shown():  # the data's recording active, nothing loading, the layout's views on screen
            state = viewer.get_state()
            rec = _active(state)
            views = [(v.view_class, v.origin) for v in state.views]
            if rec is None or rec.store_id not in opened.store_ids or state.loading or \
                    sorted(views) != sorted(expected):
                return None
            return rec, views

        step = "the layout and the data shown"
        rec, views = until(step, shown)
        end = {t.name: t.end for t in rec.timelines}.get(shot.timeline)
        viewer.set_time(shot.timeline, play_state="following")
        cursor = None
        if end is not None:  # else static data only: no time to put the cursor at

            def at_end():
                r = _active(viewer.get_state())
                return r is not None and r.current_timeline == shot.timeline and r.current_time == end

            step = "the time cursor at the end"
            until(step, at_end)
            cursor = end
        # the views follow the cursor over the next frames (a text log scrolls to its row): take
        # pictures until two in a row are the same
        step = "the screenshot"
        png, last = viewer.take_screenshot(), None
        for _ in range(SETTLE_SHOTS):
            if png == last or time.monotonic() > deadline:
                break
            last, png = png, viewer.take_screenshot()
    except (Missing, ShotFailed):
        raise
    except Exception as exc:  # noqa: BLE001 - the viewer API's errors (a transport error when it died)
        raise _failed(proc, died, step, shot.name, exc) from None
    finally:
        _stop(proc)
    img = Image.open(io.BytesIO(png)).convert("RGB")
    size = (round(w * scale), round(h * scale))
    if img.size != size:
        img = img.resize(size, Image.LANCZOS)
    out.mkdir(parents=True, exist_ok=True)
    img.save(out / f"{shot.name}.png", optimize=True)
    return Taken(time.monotonic() - t0, shot.timeline, cursor, end, views)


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
        rerun = rerun_binary()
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
    failures = missing = 0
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
            kw = dict(rerun=rerun, scale=args.scale, timeout=args.timeout, layouts=layouts)
            try:
                return shot, take(shot, out, Path(tmp) / "try1", **kw)
            except Missing:
                raise
            except RuntimeError as exc:  # once more (e.g. its free port taken meanwhile), then give up
                print(f"screenshots: {exc}\n    trying {shot.name} once more", file=sys.stderr)
                return shot, take(shot, out, Path(tmp) / "try2", **kw)

        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            futures = [pool.submit(one, ks) for ks in enumerate(shots)]
            for fut, shot in zip(futures, shots):
                try:
                    _, got = fut.result()
                    at = "static data" if got.cursor is None else f"cursor at the end of {got.timeline}"
                    print(f"{out / (shot.name + '.png')}: {shot.what} ({at}; {got.seconds:.1f} s)")
                except Exception as exc:  # noqa: BLE001 - report each failed picture, go on with the others
                    failures += 1
                    missing += isinstance(exc, Missing)
                    print(f"screenshots: {exc}", file=sys.stderr)
    print(f"{len(shots) - failures} of {len(shots)} pictures in {time.monotonic() - t0:.0f} s")
    return 2 if missing else 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
