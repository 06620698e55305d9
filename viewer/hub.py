"""A Rerun hub: the ``rerun`` viewer binary serving gRPC (for the processes that log) and the web
viewer (for browsers), started and stopped by PID. Used by ``--rerun serve`` and ``odvs-sim demo``.

Who opens what (HOST is the machine the hub runs on, as the viewer's machine reaches it):

* native viewer: ``rerun --connect rerun+http://HOST:9876/proxy``
* browser: ``http://HOST:9090/?url=rerun%2Bhttp%3A%2F%2FHOST%3A9876%2Fproxy``. The page comes from
  port 9090 and talks to port 9876, a different origin: the hub allows ``http://HOST:9090`` (and any
  ``cors`` origins given, e.g. when the page is reached under another name) in ``--cors-allow-origin``.

The ``rerun`` console script is a Python wrapper whose SIGTERM orphans the real binary, so the hub
starts the binary itself (shipped in the ``rerun_cli`` package) and stops it with SIGINT, then
SIGTERM, then SIGKILL, each after a bounded wait.
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import quote

from .recording import default_url, web_port_for

log = logging.getLogger("odvs.hub")


class HubError(RuntimeError):
    """The hub could not start (port taken, binary missing); the message says what to do."""


def rerun_binary() -> str:
    try:
        import rerun_cli
    except ImportError as exc:
        raise HubError("rerun-sdk is not installed in this environment: run `make venv` (or pip install the project)") from exc
    path = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    if not os.access(path, os.X_OK):
        raise HubError(f"the rerun viewer binary is missing or not executable: {path}")
    return path


def _port_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


class Hub:
    """``Hub(port=9876).start()`` ... ``hub.stop()``; also a context manager."""

    def __init__(self, port: int = 9876, web_port: int | None = None, bind: str = "0.0.0.0",
                 host: str | None = None, cors: tuple[str, ...] = (), memory_limit: str = "1GiB",
                 web: bool = True, log_path: str | Path | None = None) -> None:
        self.port = int(port)
        self.web_port = int(web_port if web_port is not None else web_port_for(int(port)))
        self.bind = bind
        # the name viewers use to reach this machine; loopback when bound to loopback
        self.host = host or ("127.0.0.1" if bind in ("0.0.0.0", "::", "127.0.0.1") else bind)
        self.cors = tuple(cors)
        self.memory_limit = memory_limit
        self.web = web
        self.log_path = Path(log_path) if log_path else None
        self.proc: subprocess.Popen | None = None

    @property
    def grpc_url(self) -> str:
        return default_url(self.port, self.host)

    @property
    def web_url(self) -> str:
        return f"http://{self.host}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def urls(self) -> dict[str, str]:
        out = {"grpc": self.grpc_url, "native": f"rerun --connect {self.grpc_url}"}
        if self.web:
            out["web"] = self.web_url
        return out

    def command(self) -> list[str]:
        cmd = [rerun_binary(), "--serve-web" if self.web else "--serve-relay", "--bind", self.bind,
               "--port", str(self.port), "--server-memory-limit", self.memory_limit]
        if self.web:
            cmd += ["--web-viewer-port", str(self.web_port)]
            origins = {f"http://{self.host}:{self.web_port}", f"http://localhost:{self.web_port}",
                       f"http://127.0.0.1:{self.web_port}", *self.cors}
            if self.bind not in ("127.0.0.1", "::1", "localhost"):
                # reachable from other machines: the page is served under whatever name they use
                origins.add(f"http://*:{self.web_port}")
            for o in sorted(origins):
                cmd += ["--cors-allow-origin", o]
        return cmd

    def start(self, timeout_s: float = 15.0) -> "Hub":
        probe = "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind
        for p in (self.port, self.web_port) if self.web else (self.port,):
            if _port_open(probe, p):
                raise HubError(f"port {p} on {probe} is already in use: is another hub running? "
                               f"Use it with --rerun connect:{default_url(self.port, probe)}, or pick "
                               f"another port (serve:PORT, --rerun-port)")
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        finally:
            if self.log_path:
                out.close()
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise HubError(f"the rerun hub exited at start with code {self.proc.returncode}"
                               + (f"; see {self.log_path}" if self.log_path else ""))
            if _port_open(probe, self.port) and (not self.web or _port_open(probe, self.web_port)):
                log.info("rerun hub up: %s", self.urls())
                return self
            time.sleep(0.05)
        self.stop()
        raise HubError(f"the rerun hub did not open port {self.port} within {timeout_s:g} s")

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Stop the hub (SIGINT, then SIGTERM, then SIGKILL); its exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if proc.poll() is not None:
                break
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                continue
        return proc.poll()

    def __enter__(self) -> "Hub":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
