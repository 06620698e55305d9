"""``odvs-agent``: the Vision Agent's command line.

    odvs-agent train      learn from zero (or from --init FILE) on one camera, save a policy file
    odvs-agent evaluate   greedy success of a policy file on a camera
    odvs-agent transfer   copy a policy to another camera or robot (SPEC section 6) and re-learn
    odvs-agent experiment the paper's experiments: results.json, results.md, figures
    odvs-agent show       the header of a policy file
    odvs-agent run | status | policy push/list/pull | goal   the live system (agent.live_cli)

Every command takes --json for scripting (one JSON object on stdout); progress goes to stderr.

train, transfer and experiment also take --rerun MODE (off, save:PATH, connect[:URL], serve[:PORT]) and
--rerun-id ID: after the run its learning curves (and the experiments' sample paths) are logged to a
Rerun recording under /train/... (agent.offline_view), e.g.

    odvs-agent train --max-episodes 20000 --curve-every 1000 --rerun save:out/train/run.rrd
    odvs-agent experiment --out out/exp --render-only --rerun save:out/exp/run.rrd
    rerun out/exp/run.rrd
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from .config import PRESETS, SCENARIOS, LearningConfig, preset, scenario_config
from .sizes import SIZES

EXIT_USAGE = 2
EXIT_BAD_INPUT = 3


# --- helpers shared by the commands -----------------------------------------------------------------
def _config(args, default_preset: str = "paper") -> LearningConfig:
    """The learning configuration of an offline command: --preset, then --config (whose ``preset``
    wins), --scenario (the camera and robot of a SPEC scenario), --set and the camera/robot flags;
    through the one loader, so a bad value is a ``ConfigError`` naming its flag and key."""
    from runtime.config import file_layer, flag_layer, set_layer

    from .config import load_learning

    base = preset(args.preset or default_preset) if getattr(args, "preset", None) or not getattr(args, "config", None) \
        else None
    cfg, _ = load_learning([file_layer(args.config)] if getattr(args, "config", None) else [], base)
    if getattr(args, "scenario", None):
        cfg = scenario_config(cfg, args.scenario)
    named = {"camera.height_m": args.height, "camera.xi": args.xi, "camera.g_px": args.g,
             "camera.mirrored": True if args.mirrored else None, "robot.linear_gain": args.linear_gain,
             "robot.angular_gain": args.angular_gain, "robot.noise": True if args.noise else None}
    flags = {"camera.height_m": "--height", "camera.xi": "--xi", "camera.g_px": "--g", "camera.mirrored": "--mirrored",
             "robot.linear_gain": "--linear-gain", "robot.angular_gain": "--angular-gain", "robot.noise": "--noise"}
    layers = [set_layer(getattr(args, "set", None) or []), flag_layer(named, flags)]
    return load_learning(layers, cfg)[0]


def _add_world_options(p: argparse.ArgumentParser, presets: bool = True) -> None:
    if presets:
        p.add_argument("--preset", choices=sorted(PRESETS), help="learning preset (default: paper)")
        p.add_argument("--config", metavar="TOML", help="configuration file (overrides --preset)")
        p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="set any key of the learning configuration, e.g. --set sarsa.lam=0.5 (repeatable)")
    g = p.add_argument_group("camera and robot (default: the first agent's, 1.8 m)")
    g.add_argument("--scenario", choices=list(SCENARIOS),
                   help="a camera/robot of SPEC section 6 (replaces the configuration's camera and robot)")
    g.add_argument("--height", type=float, metavar="M", help="camera height above the floor (m)")
    g.add_argument("--xi", type=float, help="mirror parameter xi")
    g.add_argument("--g", type=float, metavar="PX", help="mirror scale g (px)")
    g.add_argument("--mirrored", action="store_true", help="image flipped left-right")
    g.add_argument("--linear-gain", type=float, help="robot's real v / commanded v")
    g.add_argument("--angular-gain", type=float, help="robot's real w / commanded w")
    g.add_argument("--noise", action="store_true", help="actuation noise on")


def _emit(args, data: dict, lines: list[str]) -> None:
    if args.json:
        print(json.dumps(data, sort_keys=True))
    else:
        print("\n".join(lines))


@contextmanager
def _mission_progress(label: str, enabled: bool = True):
    """A progress bar over LEM missions on stderr; yields the trainer's on_mission callback."""
    if not enabled or not sys.stderr.isatty():
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn("missions"),
                  TextColumn("{task.fields[episodes]} episodes"), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True) as prog:
        task = prog.add_task(label, total=None, episodes=0)

        def on_mission(done, total, episodes):
            prog.update(task, completed=done, total=total, episodes=episodes)

        yield on_mission


def _record(q, cfg: LearningConfig, *, episodes, episodes_total, success, tests, seed, parent=None,
            lineage=(), notes=None):
    from protocol.policy_record import make_record
    return make_record(q, cfg.layout_id, parent=parent, lineage=tuple(lineage), episodes=episodes,
                       episodes_total=episodes_total, success=success, success_tests=tests,
                       camera_height_m=cfg.camera.height_m, preset=cfg.name, seed=seed,
                       notes={"test_heading": cfg.evaluation.test_heading, **(notes or {})})  # what success measures


def _save(path, rec, data: dict, lines: list[str]) -> None:
    from .policy_file import save_policy
    save_policy(path, rec)
    data.update(out=str(path), policy_id=rec.policy_id)
    lines.append(f"wrote {path} ({rec.policy_id[:19]}...)")


def _world(cfg: LearningConfig) -> dict:
    c, r = cfg.camera, cfg.robot
    return {"height_m": c.height_m, "xi": c.xi, "g_px": c.g_px, "mirrored": c.mirrored,
            "linear_gain": r.linear_gain, "angular_gain": r.angular_gain, "noise": r.noise}


def _add_rerun_options(p: argparse.ArgumentParser, run_name: bool = True) -> None:
    g = p.add_argument_group("rerun (logged after the run, from its results; agent.offline_view)")
    g.add_argument("--rerun", default="off", metavar="MODE",
                   help="off (default), save:PATH (.rrd; open with: rerun PATH), connect[:URL] or serve[:PORT]")
    g.add_argument("--rerun-id", default="odvs", metavar="ID", help="recording id (default odvs)")
    if run_name:
        g.add_argument("--rerun-run", metavar="NAME",
                       help="the run's name under /train (default <preset>-seed<seed>[-<scenario>])")


def _curve_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--curve-every", type=int, metavar="N",
                   help="validation checkpoints (the learning curve) every N episodes (default: the preset's; "
                        "paper has none). Changes what is learned only for presets that keep the best checkpoint")
    p.add_argument("--curve-tests", type=int, metavar="N", help="validation episodes per checkpoint (default: the preset's)")


def _with_curve_options(cfg: LearningConfig, args) -> LearningConfig:
    ev = {k: v for k, v in (("checkpoint_every", getattr(args, "curve_every", None)),
                            ("checkpoint_tests", getattr(args, "curve_tests", None))) if v is not None}
    return replace(cfg, evaluation=replace(cfg.evaluation, **ev)) if ev else cfg


def _run_name(args, cfg: LearningConfig, prefix: str = "") -> str:
    if getattr(args, "rerun_run", None):
        return args.rerun_run
    return prefix + f"{cfg.name}-seed{args.seed}" + (f"-{args.scenario}" if getattr(args, "scenario", None) else "")


def _rerun_on(args) -> bool:
    from viewer.recording import parse_mode
    return bool(parse_mode(args.rerun))


def _rerun_log(args, data: dict, lines: list[str], log) -> None:
    """Open the recording of --rerun, call log(viewer), close it, and say where it went."""
    if not _rerun_on(args):
        return
    from viewer.recording import Viewer

    from .offline_view import report
    t0 = time.perf_counter()
    viewer = Viewer(args.rerun, args.rerun_id, f"odvs-agent {args.command}")
    try:
        log(viewer)
        viewer.flush()
        seconds = time.perf_counter() - t0
        line = f"{report(viewer)} in {seconds:.2f} s"
        if viewer.hub is not None and sys.stdin.isatty():  # serve: keep the hub up while someone looks
            print(f"{line}\nrerun: press Enter (or Ctrl-C) to stop the hub", file=sys.stderr, flush=True)
            try:
                sys.stdin.readline()
            except KeyboardInterrupt:
                pass
    finally:
        viewer.close()
    data["rerun"] = {"mode": args.rerun, "recording_id": args.rerun_id, "seconds": round(seconds, 4)}
    if args.json:  # stdout carries only the JSON object
        print(line, file=sys.stderr)
    else:
        lines.append(line)


# --- commands ---------------------------------------------------------------------------------------
def cmd_train(args) -> int:
    from .policy_file import load_policy
    from .train import evaluate, train, warm_up
    from .offline_view import MissionLog
    cfg = _with_curve_options(_config(args), args)
    ready_s, compiled = warm_up(cfg)  # not counted in the steps/s (a first run compiles for seconds)
    if compiled:
        print(f"odvs-agent: note: compiled the learning kernel in {ready_s:.1f} s (numba caches it: later runs "
              "load it in about a second); not counted in the training time below", file=sys.stderr)
    q0, parent, lineage, prior = None, None, (), 0
    if args.init:
        src = load_policy(args.init, expected_layout=cfg.layout_id)
        q0, parent, lineage, prior = src.q, src.policy_id, src.lineage + (src.policy_id,), src.episodes_total
    if _rerun_on(args) and not (cfg.evaluation.checkpoint_every or cfg.evaluation.keep_best):
        print(f"odvs-agent: note: preset {cfg.name} records no learning curve; add --curve-every N for one "
              "in the recording", file=sys.stderr)
    with _mission_progress(f"train {cfg.name}", not args.json) as cb:
        missions = MissionLog(cb)
        tr = train(cfg, args.seed, q0=q0, max_episodes=args.max_episodes, on_mission=missions)
    ev = evaluate(tr.q, cfg, args.tests)
    data = {"command": "train", "preset": cfg.name, "overrides": _overrides(cfg), "seed": args.seed, **_world(cfg),
            "episodes": tr.episodes, "steps": tr.steps, "seconds": round(tr.seconds, 4),
            "steps_per_second": round(tr.steps / tr.seconds) if tr.seconds else None,
            "success_rate": ev.success_rate, "tests": ev.tests, "success_200": ev.success_200,
            "outcomes": ev.outcomes, "missions_total": tr.missions_total, "missions_run": tr.missions_run,
            "missions_empty_skipped": tr.missions_empty_skipped,
            "missions_unsampleable": tr.missions_unsampleable, "missions_capped": tr.missions_capped}
    lines = [
        f"trained preset={cfg.name}{_overrides_text(cfg)} camera={cfg.camera.height_m:g} m seed={args.seed}: "
        f"{tr.episodes} episodes, "
        f"{tr.steps} steps in {tr.seconds:.2f} s ({tr.steps / max(tr.seconds, 1e-9):,.0f} steps/s)",
        f"missions: {tr.missions_total} ({tr.missions_empty_skipped} empty skipped, "
        f"{tr.missions_unsampleable} unsampleable, {tr.missions_capped} ended by the safeguard cap)",
        f"greedy success: {ev.success_rate:.1%} on {ev.tests} tests (first {ev.first_200_tests}: {ev.success_200:.1%}); "
        f"failures: {ev.outcomes['left_view']} left the view, {ev.outcomes['hit_tripod']} hit the tripod, "
        f"{ev.outcomes['timeout']} timed out",
    ]
    if args.out:
        rec = _record(tr.q, cfg, episodes=tr.episodes, episodes_total=prior + tr.episodes,
                      success=ev.success_rate, tests=ev.tests, seed=args.seed, parent=parent, lineage=lineage)
        _save(args.out, rec, data, lines)
    from .offline_view import log_training, training_blueprint
    run = _run_name(args, cfg)
    _rerun_log(args, data, lines, lambda v: (log_training(v, run, tr, missions=missions.points, evaluation=ev),
                                             v.send_blueprint(training_blueprint(run))))
    _emit(args, data, lines)
    return 0


def _overrides(cfg: LearningConfig) -> dict[str, object]:
    """The keys where ``cfg`` differs from its preset (``section.key`` -> value), so that what a
    command reports says what was changed (the camera and robot are reported on their own)."""
    from runtime.config import to_toml

    from .config import SCHEMA
    if cfg.name not in PRESETS:
        return {}
    mine, base = to_toml(cfg, SCHEMA), to_toml(preset(cfg.name), SCHEMA)
    return {f"{sec}.{k}": v for sec, table in mine.items() if isinstance(table, dict) and sec not in ("camera", "robot")
            for k, v in table.items() if base[sec].get(k) != v}


def _overrides_text(cfg: LearningConfig) -> str:
    changed = _overrides(cfg)
    return f" (+ {', '.join(f'{k}={v}' for k, v in changed.items())})" if changed else ""


def _file_preset(path) -> str | None:
    """The preset a policy file was trained with (its header), when it is one this build knows."""
    from .policy_file import load_policy
    rec = load_policy(path)
    return rec.preset if rec.preset in PRESETS else None


def cmd_evaluate(args) -> int:
    from .policy_file import load_policy
    from .train import evaluate
    if not args.preset and not args.config:  # the file names the preset it was trained with
        args.preset = _file_preset(args.policy)
    cfg = _config(args)
    rec = load_policy(args.policy, expected_layout=cfg.layout_id)
    t0 = time.perf_counter()
    ev = evaluate(rec.q, cfg, args.tests)
    seconds = time.perf_counter() - t0
    data = {"command": "evaluate", "policy": str(args.policy), "policy_id": rec.policy_id, **_world(cfg),
            "episodes": ev.tests, "steps": ev.steps, "seconds": round(seconds, 4),
            "success_rate": ev.success_rate, "successes": ev.successes, "success_200": ev.success_200,
            "outcomes": ev.outcomes, "mean_steps": ev.steps / ev.tests}
    _emit(args, data, [
        f"policy {args.policy} ({rec.policy_id[:19]}..., preset {rec.preset}, {rec.episodes_total} episodes, "
        f"learned at {rec.camera_height_m} m)",
        f"on camera {cfg.camera.height_m:g} m: greedy success {ev.success_rate:.1%} "
        f"({ev.successes}/{ev.tests} test episodes, {ev.steps} steps, {seconds:.2f} s; first 200: {ev.success_200:.1%})",
        f"failures: {ev.outcomes['left_view']} left the view, {ev.outcomes['hit_tripod']} hit the tripod, "
        f"{ev.outcomes['timeout']} timed out",
    ])
    return 0


def cmd_transfer(args) -> int:
    from .policy_file import load_policy
    from .train import evaluate
    from .transfer import relearn
    from .offline_view import MissionLog
    cfg = _with_curve_options(_config(args, default_preset="short-relearn"), args)
    src = load_policy(args.policy, expected_layout=cfg.layout_id)
    with _mission_progress(f"re-learn {cfg.name}", not args.json) as cb:
        missions = MissionLog(cb)
        res = relearn(src.q, cfg, args.seed, jumpstart_tests=args.tests, on_mission=missions)
    ev = evaluate(res.train.q, cfg, args.tests)
    tr = res.train
    data = {"command": "transfer", "source": src.policy_id, "preset": cfg.name, "seed": args.seed,
            "scenario": args.scenario, **_world(cfg), "adopted": res.adoption.choice,
            "probe_success": res.adoption.probe_success, "probe_episodes": res.adoption.probe_episodes,
            "jumpstart_success": res.jumpstart, "episodes": res.episodes_total,
            "learning_episodes": tr.episodes, "steps": tr.steps, "seconds": round(tr.seconds, 4),
            "success_rate": ev.success_rate, "tests": ev.tests, "success_200": ev.success_200,
            "best_episode": tr.best_episode}
    lines = [
        f"source {args.policy} ({src.policy_id[:19]}...) onto camera {cfg.camera.height_m:g} m"
        + (" mirrored" if cfg.camera.mirrored else "") + f", robot gains {cfg.robot.linear_gain:g}/{cfg.robot.angular_gain:g}",
        f"jumpstart (copy as it is): {res.jumpstart:.1%} on {args.tests} tests",
        f"adopted: {res.adoption.choice} (probe: " + ", ".join(
            f"{k} {v:.0%}" for k, v in res.adoption.probe_success.items()) + f", {res.adoption.probe_episodes} episodes)",
        f"re-learned with {cfg.name}: {tr.episodes} episodes in {tr.seconds:.2f} s"
        + (f", kept the table of episode {tr.best_episode}" if tr.best_episode is not None else ""),
        f"greedy success after re-learning: {ev.success_rate:.1%} on {ev.tests} tests",
    ]
    if args.out:
        copied = res.adoption.choice != "zero"  # a table learned from zero has no parent
        rec = _record(tr.q, cfg, episodes=res.episodes_total,
                      episodes_total=(src.episodes_total if copied else 0) + res.episodes_total,
                      success=ev.success_rate, tests=ev.tests, seed=args.seed,
                      parent=src.policy_id if copied else None,
                      lineage=(src.lineage + (src.policy_id,)) if copied else (),
                      notes={"adopted": res.adoption.choice, "scenario": args.scenario or ""})
        _save(args.out, rec, data, lines)
    from .offline_view import log_training, training_blueprint
    run = _run_name(args, cfg, "transfer-")
    _rerun_log(args, data, lines, lambda v: (log_training(v, run, tr, missions=missions.points, evaluation=ev),
                                             v.send_blueprint(training_blueprint(run))))
    _emit(args, data, lines)
    return 0


def cmd_show(args) -> int:
    from .policy_file import load_policy, policy_summary
    rec = load_policy(args.policy)
    s = policy_summary(rec)
    _emit(args, s, [f"{k}: {v}" for k, v in s.items()])
    return 0


def cmd_experiment(args) -> int:
    from .experiments import render, run_experiments
    if args.render_only:
        path = Path(args.out) / "results.json"
        try:
            results = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: cannot read results ({e})") from None
        summary = render(results, Path(args.out))
    else:
        summary = run_experiments(SIZES[args.size], Path(args.out), workers=args.workers,
                                  progress=not args.json, command=" ".join(["odvs-agent"] + sys.argv[1:]))
        if _rerun_on(args):
            results = json.loads((Path(args.out) / "results.json").read_text())
    lines: list[str] = []
    if _rerun_on(args):
        from .offline_view import log_experiments
        _rerun_log(args, summary, lines, lambda v: log_experiments(v, results))
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        print(summary["table"])
        print(f"\nwrote {', '.join(summary['files'])}")
        for line in lines:
            print(line)
    return 0


# --- argument parsing -------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="odvs-agent", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="odvs-agent: the Vision Agent.\n"
                    "  run                        the live Vision Agent process (one per camera machine); "
                    "config: what it would use\n"
                    "  train, evaluate, transfer, show, experiment   offline learning on a simulated camera\n"
                    "  status, policy, goal, hub  operator tools on a running site")
    from runtime.options import add_version
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="learn with SARSA(lambda) + LEM and save a policy file")
    _add_world_options(t)
    t.add_argument("--seed", type=int, default=0, help="random seed of the run (default 0)")
    t.add_argument("--init", metavar="FILE", help="start from this policy instead of zero knowledge")
    t.add_argument("--max-episodes", type=int, help="stop after this many learning episodes")
    t.add_argument("--tests", type=int, default=2000, help="greedy test episodes after training (default 2000)")
    t.add_argument("--out", metavar="FILE", help="write the policy file here (.npz)")
    _curve_options(t)
    t.add_argument("--json", action="store_true", help="one JSON object on stdout")
    _add_rerun_options(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="greedy success of a policy file")
    e.add_argument("policy", metavar="FILE", help="the policy file (.npz) to evaluate")
    _add_world_options(e)
    e.add_argument("--tests", type=int, default=2000, help="test episodes (default 2000)")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.set_defaults(func=cmd_evaluate)

    x = sub.add_parser("transfer", help="copy a policy to another camera or robot and re-learn")
    x.add_argument("policy", metavar="FILE", help="the policy file (.npz) to copy")
    _add_world_options(x)
    x.add_argument("--seed", type=int, default=0, help="random seed of the re-learning (default 0)")
    x.add_argument("--tests", type=int, default=2000, help="greedy test episodes before and after (default 2000)")
    x.add_argument("--out", metavar="FILE", help="write the re-learned policy file here (.npz)")
    _curve_options(x)
    x.add_argument("--json", action="store_true", help="one JSON object on stdout")
    _add_rerun_options(x)
    x.set_defaults(func=cmd_transfer)

    s = sub.add_parser("show", help="print a policy file's header")
    s.add_argument("policy", metavar="FILE", help="the policy file (.npz)")
    s.add_argument("--json", action="store_true", help="one JSON object on stdout")
    s.set_defaults(func=cmd_show)

    r = sub.add_parser("experiment", help="run the paper's experiments, write results and figures")
    r.add_argument("--size", default="demo", choices=list(SIZES), help="demo (minutes; the default) or paper (full scale)")
    r.add_argument("--out", default="out/experiment", metavar="DIR",
                   help="results.json, results.md and the figures go here (default out/experiment)")
    r.add_argument("--workers", type=int, default=2, help="parallel trainings (threads; default 2)")
    r.add_argument("--render-only", action="store_true",
                   help="redraw results.md and the figures from DIR/results.json without training "
                        "(with --rerun: log the stored results)")
    r.add_argument("--json", action="store_true", help="one JSON object on stdout")
    _add_rerun_options(r, run_name=False)
    r.set_defaults(func=cmd_experiment)

    from .live_cli import add_live_commands
    add_live_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for key in ("tests", "max_episodes", "workers", "curve_every", "curve_tests"):
        v = getattr(args, key, None)
        if v is not None and v < 1:
            print(f"odvs-agent: error: --{key.replace('_', '-')} must be >= 1, got {v}", file=sys.stderr)
            return EXIT_USAGE
    if args.func in (cmd_train, cmd_transfer, cmd_experiment):  # before a long run, not after it
        from viewer.recording import check_mode
        try:
            check_mode(args.rerun, "--rerun")
        except ValueError as e:
            print(f"odvs-agent: error: {e}", file=sys.stderr)
            return EXIT_USAGE
    from runtime.options import UsageError
    try:
        return args.func(args)
    except UsageError as e:  # something the command needs was not given
        print(f"odvs-agent: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as e:  # bad configuration, bad or mismatched policy file: say what, no traceback
        print(f"odvs-agent: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RuntimeError as e:  # the live system could not do it (a Zenoh session refused: a taken port)
        if "cannot open a Zenoh session" not in str(e):
            raise
        print(f"odvs-agent: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # e.g. --out in a directory that does not exist or is not writable
        print(f"odvs-agent: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("odvs-agent: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
