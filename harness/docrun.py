"""Docs that run: read the commands and outputs a Markdown page shows, run them, compare.

The format (what a page gives; nothing here guesses from prose):

- A fenced block is run when it has lines that start with ``$ ``: each such line is a command
  (a line ending in ``\\`` goes on in the next line), and the lines after it, up to the next
  ``$ `` line or the end of the block, are what the command prints (stdout and stderr together,
  in the order written). Blank lines at the end of a command's output are not compared. Blocks
  without ``$ `` lines (``sh`` setup blocks) are not run.
- Hints are HTML comments, invisible in the rendered page. One alone on a line anywhere,
  ``<!-- docrun: ports 7447 9876 -->``, names the fixed ports of the page: each is replaced by a
  free port, in the commands and in the outputs alike. One on the line before a fence (blank lines
  between are allowed) applies to that block, its directives separated by ``;``:

  - ``background``: each command keeps running (a server); its shown lines are the first lines it
    prints, and the run goes on once it has printed them (that is its readiness);
  - ``stop``: a block without commands: stop every background process (latest first, each by its
    PID: ``stop_signal``, then SIGTERM, then SIGKILL, each after a bound); each shown line is the
    last line of the process whose last line starts with the same label (the text before its
    first ``:``), and every process must exit 0;
  - ``vary WORD ...``: in this block the figure after each WORD (``accepted 164``, ``policy v3``)
    varies from run to run, and is not compared;
  - ``columns NAME ...``: in a table whose header has all these names, their cells vary;
  - ``exit N``: the block's commands exit N (default 0);
  - ``skip``: the block is not run (the caller may check it otherwise).

Compared loosely: ``MASKS`` (times, rates, ms, digests, goal ids, the ``...`` in place of a log
line's date and time, sizes) and the block's ``vary`` and ``columns`` are masked on both sides, and
runs of spaces count as one, and so does a line printed again right after itself (a step reported
twice, as on a busy machine); every other word and figure must be as shown, line for line (the
whole output of a command that ends, the first lines of a background one). What differs is
reported as ``Mismatch``es: the page, the line, the command, a diff of shown and printed lines
(printed lines with the page's own ports, so they can be copied into the page).

Commands run as programs (``shlex``, no shell) in ``workdir`` with the caller's ``env``; every
wait is bounded (``runtime.wait.wait_until``) by what it waits for. Standard library, ``runtime``.
"""
from __future__ import annotations

import difflib
import os
import re
import shlex
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from runtime.session import free_port
from runtime.wait import WaitTimeout, wait_until

HINT = re.compile(r"^\s*<!--\s*docrun:(.*?)-->\s*$")
FENCE = re.compile(r"^\s*```")
DIRECTIVES = {"ports", "background", "stop", "vary", "columns", "exit", "skip"}
MASK = "#"
# (pattern, replacement) on both sides of a comparison, in this order
MASKS: list[tuple[re.Pattern, str]] = [
    (re.compile(r"^\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d(?:[.,]\d+)? "), "... "),  # a log line's date and time
    (re.compile(r"(?<![0-9A-Za-z])[0-9a-f]{12,64}(?![0-9A-Za-z])"), MASK),  # digests (sha256:..., pushed-...)
    (re.compile(r"\bg\d{4,}\b"), "g" + MASK),  # goal ids
    (re.compile(r"\d[\d,]*(?:\.\d+)?(?= ?[\w-]+/s\b)"), MASK),  # rates: 491,723 steps/s
    (re.compile(r"\d+(?:\.\d+)?(?= ?ms\b)"), MASK),  # milliseconds
    (re.compile(r"\d+\.\d+(?= ?s\b)"), MASK),  # seconds with a fraction (whole seconds are settings)
    (re.compile(r"\d+(?:\.\d+)?(?= ?(?:[KMGT]i?B|bytes)\b)"), MASK),  # sizes
]


class DocError(ValueError):
    """The page breaks the format (an unknown hint, a hint on nothing, a command without end)."""


@dataclass(frozen=True)
class Shown:
    line: int  # 1-based line of the page
    text: str


@dataclass
class Command:
    line: int
    text: str  # as on the page, continuation lines joined
    shown: list[Shown] = field(default_factory=list)


@dataclass
class Block:
    line: int  # the opening fence
    hints: dict[str, list[str]]
    commands: list[Command]
    lines: list[Shown]  # every line inside the fences (the shown lines of a ``stop`` block)

    @property
    def background(self) -> bool:
        return "background" in self.hints


@dataclass
class Doc:
    path: Path
    name: str  # as reports name it (relative to the repository)
    ports: list[int]
    blocks: list[Block]


@dataclass
class Mismatch:
    where: str  # "docs/tutorial.md:85"
    command: str
    what: str
    diff: list[str]

    def __str__(self) -> str:
        return "\n".join([f"{self.where}: `{self.command}`: {self.what}", *("    " + d for d in self.diff)])


def parse_hint(text: str, where: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in text.split(";"):
        words = part.split()
        if not words:
            continue
        if words[0] not in DIRECTIVES:
            raise DocError(f"{where}: unknown docrun directive {words[0]!r}; known: {', '.join(sorted(DIRECTIVES))}")
        out.setdefault(words[0], []).extend(words[1:])
    return out


def parse(path: str | Path, name: str | None = None) -> Doc:
    """The runnable blocks of a Markdown page, with their hints and shown lines."""
    path = Path(path)
    name = name or str(path)
    lines = path.read_text().splitlines()
    ports: list[int] = []
    blocks: list[Block] = []
    pending: tuple[int, dict] | None = None
    i = 0
    while i < len(lines):
        m = HINT.match(lines[i])
        if m:
            hints = parse_hint(m.group(1), f"{name}:{i + 1}")
            if "ports" in hints:
                if len(hints) > 1:
                    raise DocError(f"{name}:{i + 1}: the ports hint stands alone")
                try:
                    ports += [int(p) for p in hints["ports"]]
                except ValueError:
                    raise DocError(f"{name}:{i + 1}: ports are numbers: {hints['ports']}") from None
            else:
                if pending is not None:
                    raise DocError(f"{name}:{pending[0]}: a docrun hint before no block")
                pending = (i + 1, hints)
            i += 1
            continue
        if FENCE.match(lines[i]):
            start = i + 1
            j = i + 1
            while j < len(lines) and not FENCE.match(lines[j]):
                j += 1
            if j == len(lines):
                raise DocError(f"{name}:{start}: a fenced block without its closing fence")
            inner = [Shown(k + 1, lines[k]) for k in range(i + 1, j)]
            hints = pending[1] if pending else {}
            pending = None
            commands = _commands(inner, name)
            if commands or hints:
                if "stop" in hints and commands:
                    raise DocError(f"{name}:{start}: a stop block shows lines, not commands")
                if not commands and "stop" not in hints and "skip" not in hints:
                    raise DocError(f"{name}:{start}: a docrun hint on a block without `$ ` commands")
                blocks.append(Block(start, hints, commands, inner))
            i = j + 1
            continue
        if pending is not None and lines[i].strip():
            raise DocError(f"{name}:{pending[0]}: a docrun hint must come right before its block")
        i += 1
    if pending is not None:
        raise DocError(f"{name}:{pending[0]}: a docrun hint before no block")
    return Doc(path, name, ports, blocks)


def _commands(inner: list[Shown], name: str) -> list[Command]:
    out: list[Command] = []
    if not any(s.text.startswith("$ ") for s in inner):
        return out  # a setup block, or the lines of a stop block
    k = 0
    while k < len(inner):
        s = inner[k]
        if s.text.startswith("$ "):
            text = s.text[2:].rstrip()
            while text.endswith("\\"):
                k += 1
                if k == len(inner):
                    raise DocError(f"{name}:{s.line}: the command goes on past the end of its block")
                text = text[:-1].rstrip() + " " + inner[k].text.strip()
            out.append(Command(s.line, text))
        elif out:
            out[-1].shown.append(s)
        elif s.text.strip():
            raise DocError(f"{name}:{s.line}: a line before the block's first `$ ` command")
        k += 1
    for c in out:
        while c.shown and not c.shown[-1].text.strip():
            c.shown.pop()
    return out


# --- comparing -----------------------------------------------------------------------------------------
def mask_lines(lines: list[str], vary: list[str] = (), columns: list[str] = ()) -> list[str]:
    """The lines as compared: ``columns`` cells, ``MASKS`` and ``vary`` figures masked, spaces runs as one."""
    out = list(lines)
    if columns:
        want = set(columns)
        k = 0
        while k < len(out):
            head = out[k].split()
            if want <= set(head):
                idx = [n for n, h in enumerate(head) if h in want]
                k += 1
                while k < len(out) and len(out[k].split()) == len(head):
                    cells = out[k].split()
                    out[k] = " ".join(MASK if n in idx else c for n, c in enumerate(cells))
                    k += 1
            else:
                k += 1
    vary_re = [re.compile(rf"(?<![\w-]){re.escape(w)}( v?)\d[\d,]*(?:\.\d+)?%?") for w in vary]
    masked = []
    for line in out:
        for pat, rep in MASKS:
            line = pat.sub(rep, line)
        for w, pat in zip(vary, vary_re):
            line = pat.sub(lambda m, w=w: f"{w}{m.group(1)}{MASK}", line)
        masked.append(" ".join(line.split()))
    return masked


def diff(shown: list[Shown], printed: list[str], where: str, vary=(), columns=(),
         display: Callable[[str], str] = lambda s: s, expect: Callable[[str], str] = lambda s: s) -> list[str]:
    """Diff lines (empty when they agree): ``- page:line: shown`` and ``+ printed: text``.
    ``expect`` maps a shown line before comparing (the ports); ``display`` a printed one for the report."""
    a, shown = _once(mask_lines([expect(s.text) for s in shown], vary, columns), shown)
    b, printed = _once(mask_lines(printed, vary, columns), printed)
    out: list[str] = []
    for op, i1, i2, j1, j2 in difflib.SequenceMatcher(None, a, b, autojunk=False).get_opcodes():
        if op == "equal":
            continue
        out += [f"- {where}:{s.line}: {s.text}" for s in shown[i1:i2]]
        out += [f"+ printed: {display(t)}" for t in printed[j1:j2]]
    return out


def _once(masked: list[str], raw: list) -> tuple[list[str], list]:
    """A line printed again right after itself (the same step reported twice) counts once."""
    keep = [k for k in range(len(masked)) if k == 0 or masked[k] != masked[k - 1]]
    return [masked[k] for k in keep], [raw[k] for k in keep]


# --- running ------------------------------------------------------------------------------------------
@dataclass
class Proc:
    command: Command
    argv: list[str]
    popen: subprocess.Popen
    log: Path

    def lines(self, complete: bool = True) -> list[str]:
        """What it printed so far (only finished lines while it runs, when ``complete``)."""
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return []
        if complete and self.popen.poll() is None and not text.endswith("\n"):
            text = text.rsplit("\n", 1)[0] if "\n" in text else ""
        lines = text.splitlines()
        while lines and not lines[-1].strip():
            lines.pop()
        return lines


def end_process(p: subprocess.Popen, first: int = signal.SIGTERM, bound_s: float = 30.0) -> int | None:
    """End ``p`` by its PID: ``first``, then SIGTERM, then SIGKILL, each after ``bound_s``; its exit
    code (None: it had to be killed)."""
    for sig in dict.fromkeys((first, signal.SIGTERM)):
        if p.poll() is not None:
            return p.returncode
        try:
            os.kill(p.pid, sig)
        except ProcessLookupError:
            break
        try:
            return p.wait(timeout=bound_s)
        except subprocess.TimeoutExpired:
            continue
    if p.poll() is None:
        p.kill()
        p.wait(timeout=10)
        return None
    return p.returncode


class DocRun:
    """Runs a ``Doc`` block by block in ``workdir``; ``with DocRun(...) as run: mismatches = run.run()``.

    ``rewrite(argv)``: the argv a page's command runs as (before the ports are mapped), e.g. to give a
    default port explicitly so that it can be moved. ``stop_signal(argv)``: the first signal of a
    ``stop`` (default SIGINT, Ctrl-C). Bounds: ``command_timeout_s`` for a command that ends,
    ``ready_timeout_s`` for a background one's shown lines, ``stop_timeout_s`` per signal of a stop.
    Leaving the block ends every process still running, by its PID."""

    def __init__(self, doc: Doc, workdir: str | Path, env: dict[str, str], *,
                 rewrite: Callable[[list[str]], list[str]] = lambda a: a,
                 stop_signal: Callable[[list[str]], int] = lambda a: signal.SIGINT,
                 command_timeout_s: float = 300.0, ready_timeout_s: float = 120.0, stop_timeout_s: float = 60.0,
                 ports: dict[int, int] | None = None) -> None:
        self.doc = doc
        self.workdir = Path(workdir)
        self.env = dict(env)
        self.rewrite, self.stop_signal = rewrite, stop_signal
        self.command_timeout_s, self.ready_timeout_s, self.stop_timeout_s = \
            command_timeout_s, ready_timeout_s, stop_timeout_s
        self.ports = dict(ports) if ports is not None else free_ports(doc.ports)
        self.background: list[Proc] = []
        self.done: list[tuple[Proc, int | None]] = []  # every process that ended, with its code
        self.timings: list[tuple[str, float]] = []  # (page:line, wall seconds)
        self._n = 0
        (self.workdir / "logs").mkdir(parents=True, exist_ok=True)
        self._to = _replacer(self.ports)
        self._back = _replacer({v: k for k, v in self.ports.items()})

    def __enter__(self) -> "DocRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End every background process still running (after a failure: the page's stop did not come),
        latest first, by its PID."""
        for p in reversed(self.background):
            self.done.append((p, end_process(p.popen, self.stop_signal(p.argv), min(self.stop_timeout_s, 15.0))))
        self.background = []

    def where(self, line: int) -> str:
        return f"{self.doc.name}:{line}"

    def argv(self, c: Command) -> list[str]:
        try:
            argv = shlex.split(c.text, comments=True)
        except ValueError as exc:
            raise DocError(f"{self.where(c.line)}: {exc}") from None
        return [self._to(a) for a in self.rewrite(argv)]

    def _start(self, c: Command) -> Proc:
        self._n += 1
        argv = self.argv(c)
        log = self.workdir / "logs" / f"{self._n:02d}-{Path(argv[0]).name}.log"
        f = open(log, "wb")
        try:
            popen = subprocess.Popen(argv, cwd=self.workdir, env=self.env, stdin=subprocess.DEVNULL,
                                     stdout=f, stderr=subprocess.STDOUT)
        except OSError as exc:
            raise DocError(f"{self.where(c.line)}: `{c.text}` cannot start: {exc}") from None
        finally:
            f.close()
        return Proc(c, argv, popen, log)

    def _diff(self, shown, printed, block) -> list[str]:
        return diff(shown, printed, self.doc.name, block.hints.get("vary", ()), block.hints.get("columns", ()),
                    display=self._back, expect=self._to)

    def run(self) -> list[Mismatch]:
        """Every block in order; the mismatches found. A process that does not print what the
        page shows in time, or ends too early, ends the run with ``WaitTimeout``/``RuntimeError``."""
        out: list[Mismatch] = []
        for b in self.doc.blocks:
            if "skip" in b.hints:
                continue
            t0 = time.monotonic()
            if "stop" in b.hints:
                out += self._stop(b)
            else:
                for c in b.commands:
                    out += self._background(b, c) if b.background else self._foreground(b, c)
            self.timings.append((self.where(b.line), time.monotonic() - t0))
        return out

    def _foreground(self, b: Block, c: Command) -> list[Mismatch]:
        p = self._start(c)
        try:
            code = p.popen.wait(timeout=self.command_timeout_s)
        except subprocess.TimeoutExpired:
            end_process(p.popen, signal.SIGTERM, 10.0)
            raise WaitTimeout(f"{self.where(c.line)}: `{c.text}` did not end within {self.command_timeout_s:g} s; "
                              f"it printed:\n" + "\n".join(p.lines(False))) from None
        self.done.append((p, code))
        printed = p.lines(False)
        out = []
        d = self._diff(c.shown, printed, b)
        if d:
            out.append(Mismatch(self.where(c.line), c.text, "printed what the page does not show", d))
        want = int((b.hints.get("exit") or ["0"])[0])
        if code != want:
            out.append(Mismatch(self.where(c.line), c.text, f"exited {code}, not {want}",
                                [f"+ printed: {self._back(t)}" for t in printed[-20:]]))
        return out

    def _background(self, b: Block, c: Command) -> list[Mismatch]:
        p = self._start(c)
        self.background.append(p)
        n = len(c.shown)

        def ready():
            lines = p.lines()
            if len(lines) >= n:
                return lines[:n]
            if p.popen.poll() is not None:
                raise RuntimeError(f"{self.where(c.line)}: `{c.text}` exited with {p.popen.returncode} before it "
                                   f"printed the {n} lines the page shows; it printed:\n" + "\n".join(lines))
            if lines and self._diff(c.shown[:len(lines)], lines, b):
                return lines  # already not what the page shows: no need to wait for more
            return None
        printed = wait_until(ready, self.ready_timeout_s, f"{self.where(c.line)}: the {n} lines the page shows "
                             f"from `{c.text}`", 0.05,
                             detail=lambda: "printed so far: " + " | ".join(p.lines()[-n:]))
        d = self._diff(c.shown, printed, b)
        if not d:
            return []
        try:  # not what the page shows: the rest of its first lines, for a whole diff
            wait_until(lambda: len(p.lines()) >= n or p.popen.poll() is not None, 10.0, "more lines", 0.05)
        except WaitTimeout:
            pass
        lines = p.lines()
        d = self._diff(c.shown, lines[:n], b)
        after = [f"  then: {self._back(t)}" for t in lines[n:n + 3]]
        return [Mismatch(self.where(c.line), c.text, "began with what the page does not show", d + after)]

    def _stop(self, b: Block) -> list[Mismatch]:
        out: list[Mismatch] = []
        last: dict[str, tuple[Proc, str]] = {}
        for p in reversed(self.background):
            sig = self.stop_signal(p.argv)
            code = end_process(p.popen, sig, self.stop_timeout_s)
            self.done.append((p, code))
            printed = p.lines(False)
            if code != 0:
                out.append(Mismatch(self.where(p.command.line), p.command.text,
                                    f"exited {code} after {signal.Signals(sig).name}, not 0",
                                    [f"+ printed: {self._back(t)}" for t in printed[-10:]]))
            if printed:
                last.setdefault(_label(printed[-1]), (p, printed[-1]))
        self.background = []
        for s in b.lines:
            if not s.text.strip():
                continue
            got = last.get(_label(s.text))
            if got is None:
                out.append(Mismatch(f"{self.where(s.line)}", "(stop)", f"no process ended with a line "
                                    f"labelled {_label(s.text)!r}",
                                    [f"- {self.where(s.line)}: {s.text}",
                                     *(f"+ last line of `{p.command.text[:40]}...`: {self._back(t)}"
                                       for p, t in last.values())]))
                continue
            d = self._diff([s], [got[1]], b)
            if d:
                out.append(Mismatch(self.where(s.line), got[0].command.text, "ended with what the page does not "
                                    "show", d))
        return out


def _label(line: str) -> str:
    return line.split(":", 1)[0].strip() if ":" in line else line.strip()


def _replacer(mapping: dict[int, int]) -> Callable[[str], str]:
    if not mapping:
        return lambda s: s
    pat = re.compile(r"(?<!\d)(" + "|".join(str(k) for k in sorted(mapping, reverse=True)) + r")(?!\d)")
    return lambda s: pat.sub(lambda m: str(mapping[int(m.group(1))]), s)


def free_ports(ports: list[int], tries: int = 100) -> dict[int, int]:
    """A distinct free port for each of ``ports`` (none of them one of ``ports``)."""
    out: dict[int, int] = {}
    for port in ports:
        for _ in range(tries):
            p = free_port()
            if p not in out.values() and p not in ports:
                out[port] = p
                break
        else:
            raise RuntimeError(f"no free port for {port} in {tries} tries")
    return out
