"""The lease epoch store: every grant's epoch is strictly greater than every epoch ever granted
for this robot, also across a crash and restart of the bridge.

The highest granted epoch is written durably (temporary file, fsync, rename over the store,
fsync of the directory) **before** the grant is returned, so a command fenced under epoch N can
never become valid again under a reused N. A store file that cannot be read or parsed is an error
naming the file: silently restarting at 0 would re-issue old epochs, which is exactly what the
store exists to prevent. ``path=None`` keeps the counter in memory (tests).

One bridge per store: the store takes an exclusive ``flock`` on ``<file>.lock`` for as long as it
is open, so a second bridge started by mistake on the same state directory is refused.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

SCHEMA = "odvs-bridge-epoch/1"


class EpochStoreError(RuntimeError):
    """The store file is unreadable, corrupt, held by another bridge, or cannot be written."""


class EpochStore:
    """``highest``: the highest epoch ever granted (0 if none). ``next_epoch()`` reserves and
    persists the next one and returns it."""

    def __init__(self, path: str | Path | None, robot: str | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self.robot = robot
        self._lock_fd: int | None = None
        self._highest = 0
        if self.path is None:
            return
        self._lock()
        try:
            self._highest = self._load()
        except BaseException:
            self.close()
            raise

    @classmethod
    def in_dir(cls, state_dir: str | Path | None, robot: str) -> "EpochStore":
        """The store of ``robot`` in ``state_dir`` (``<dir>/<robot>.epoch.json``); None: in memory."""
        if state_dir is None:
            return cls(None, robot)
        d = Path(state_dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise EpochStoreError(f"{d}: cannot create the state directory: {exc.strerror or exc}") from None
        return cls(d / f"{robot}.epoch.json", robot)

    @property
    def highest(self) -> int:
        return self._highest

    def next_epoch(self) -> int:
        """Persist highest + 1 durably, then return it. On a write failure nothing is granted."""
        epoch = self._highest + 1
        if self.path is not None:
            self._write(epoch)
        self._highest = epoch
        return epoch

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing releases the flock
            self._lock_fd = None

    def __enter__(self) -> "EpochStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- file handling --------------------------------------------------------------------------
    def _lock(self) -> None:
        import fcntl

        assert self.path is not None
        lock_path = self.path.with_name(self.path.name + ".lock")
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise EpochStoreError(f"{lock_path}: cannot open the lock file: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise EpochStoreError(f"{self.path}: held by another running bridge (lock {lock_path})") from None
        self._lock_fd = fd

    def _load(self) -> int:
        assert self.path is not None
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as exc:
            raise EpochStoreError(f"{self.path}: cannot read the epoch store: {exc}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise EpochStoreError(f"{self.path}: corrupt epoch store (not JSON: {exc}); "
                                  "refusing to restart epochs; restore it or set a higher epoch by hand") from None
        if not isinstance(data, dict) or data.get("schema") != SCHEMA:
            raise EpochStoreError(f"{self.path}: corrupt epoch store (expected schema {SCHEMA!r})")
        epoch = data.get("highest_epoch")
        if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
            raise EpochStoreError(f"{self.path}: corrupt epoch store (highest_epoch {epoch!r} is not an int >= 0)")
        if self.robot is not None and data.get("robot") != self.robot:
            raise EpochStoreError(f"{self.path}: epoch store of robot {data.get('robot')!r}, not {self.robot!r}")
        return epoch

    def _write(self, epoch: int) -> None:
        assert self.path is not None
        tmp = self.path.with_name(self.path.name + ".tmp")
        body = json.dumps({"schema": SCHEMA, "robot": self.robot, "highest_epoch": epoch}) + "\n"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                data = body.encode()
                while data:  # os.write may write less than asked
                    data = data[os.write(fd, data):]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError as exc:
            raise EpochStoreError(f"{self.path}: cannot persist epoch {epoch}: {exc.strerror or exc}") from None
