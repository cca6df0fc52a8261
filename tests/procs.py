"""Helpers for tests that run real OS processes (router, world, robots).

Every process is spawned in its own process group (``start_new_session``), its stdout and stderr
are read by two threads into line lists (so a chatty child never blocks on a full pipe), and it is
stopped with SIGINT, then SIGTERM, then SIGKILL to the whole group after bounded waits.
:class:`ProcGroup` reaps everything it spawned on exit, even when the test failed; the
:func:`procs` fixture wraps one per test::

    from procs import ProcGroup, omniform_cmd, free_ports

    @pytest.fixture
    def group() -> Iterator[ProcGroup]:
        with ProcGroup() as g:
            yield g

    def test_x(group: ProcGroup) -> None:
        (port,) = free_ports(1)
        router = group.spawn(omniform_cmd("router", "--listen", f"tcp/127.0.0.1:{port}"))
        router.wait_for_line("listening on", timeout=10)

(or import the ready-made fixture: ``from procs import procs  # noqa: F401``).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType

import pytest

__all__ = [
    "Proc",
    "ProcError",
    "ProcGroup",
    "free_ports",
    "omniform_cmd",
    "procs",
    "python_cmd",
]

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


class ProcError(RuntimeError):
    """A child process did not do what a test waited for (its output is in the message)."""


def omniform_cmd(*args: str) -> list[str]:
    """``python -m omniform ARGS`` with this interpreter."""
    return [sys.executable, "-m", "omniform", *args]


def python_cmd(script: str | Path, *args: str) -> list[str]:
    """``python SCRIPT ARGS`` with this interpreter (``script`` relative to ``tests/``)."""
    p = Path(script)
    if not p.is_absolute():
        p = TESTS / p
    return [sys.executable, str(p), *args]


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct TCP ports free on ``host`` now (all sockets held open while choosing)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


class Proc:
    """One spawned child process with its output captured line by line."""

    def __init__(
        self,
        args: Sequence[str],
        env: Mapping[str, str] | None = None,
        cwd: str | Path | None = None,
        name: str | None = None,
    ) -> None:
        self.args = list(args)
        self.name = name or Path(self.args[0]).name
        full_env = dict(os.environ)
        full_env["PYTHONUNBUFFERED"] = "1"
        if env:
            full_env.update(env)
        self._cond = threading.Condition()
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self.popen = subprocess.Popen(
            self.args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=str(cwd) if cwd is not None else str(REPO),
            env=full_env,
            text=True,
            encoding="utf-8",
            errors="replace",
            bufsize=1,
            start_new_session=True,
        )
        self._threads = [
            threading.Thread(target=self._read, args=(self.popen.stdout, self.stdout), daemon=True),
            threading.Thread(target=self._read, args=(self.popen.stderr, self.stderr), daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _read(self, stream: object, sink: list[str]) -> None:
        if stream is None:
            return
        for line in stream:  # type: ignore[attr-defined]
            with self._cond:
                sink.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        return int(self.popen.pid)

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def output(self) -> str:
        """Everything captured so far (for failure messages)."""
        with self._cond:
            out, err = list(self.stdout), list(self.stderr)
        return (
            f"--- {self.name} (pid {self.pid}, rc {self.popen.poll()}) stdout:\n"
            + "\n".join(out[-60:])
            + "\n--- stderr:\n"
            + "\n".join(err[-60:])
        )

    def wait_for_line(
        self, pattern: str, timeout: float, stream: str = "stdout", start: int = 0
    ) -> str:
        """The first line (from index ``start``) matching the regex ``pattern``; raises
        :class:`ProcError` after ``timeout`` seconds or if the process exits first."""
        rx = re.compile(pattern)
        sink = self.stdout if stream == "stdout" else self.stderr
        deadline = time.monotonic() + timeout
        i = start
        with self._cond:
            while True:
                while i < len(sink):
                    if rx.search(sink[i]):
                        return sink[i]
                    i += 1
                if self.popen.poll() is not None and not any(t.is_alive() for t in self._threads):
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.1))
        raise ProcError(f"no line matching {pattern!r} within {timeout} s\n{self.output()}")

    def wait(self, timeout: float) -> int:
        """The exit code; raises :class:`ProcError` if still running after ``timeout`` s."""
        try:
            rc = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise ProcError(f"still running after {timeout} s\n{self.output()}") from None
        for t in self._threads:
            t.join(2.0)
        return int(rc)

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child's process group (no error if it is gone)."""
        if self.popen.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pid, sig)

    def stop(self, int_wait: float = 10.0, term_wait: float = 3.0) -> int:
        """SIGINT, wait; SIGTERM, wait; SIGKILL the group. Returns the exit code."""
        for sig, wait in ((signal.SIGINT, int_wait), (signal.SIGTERM, term_wait)):
            if self.popen.poll() is not None:
                break
            self.signal(sig)
            try:
                self.popen.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if self.popen.poll() is None:
            self.kill()
        rc = self.popen.wait(10.0)
        self._reap_group()
        for t in self._threads:
            t.join(2.0)
        return int(rc)

    def kill(self) -> None:
        """SIGKILL the whole process group."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pid, signal.SIGKILL)
        self.popen.wait(10.0)

    def _reap_group(self) -> None:
        # the leader is gone; kill anything it left behind in its group
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)


_LIVE: set[Proc] = set()


def _reap_all_at_exit() -> None:
    for p in list(_LIVE):
        p.kill()


atexit.register(_reap_all_at_exit)


class ProcGroup:
    """Spawns processes and reaps every one of them on exit (reverse order)."""

    def __init__(self, int_wait: float = 10.0, term_wait: float = 3.0) -> None:
        self.procs: list[Proc] = []
        self.int_wait = int_wait
        self.term_wait = term_wait

    def spawn(
        self,
        args: Sequence[str],
        env: Mapping[str, str] | None = None,
        cwd: str | Path | None = None,
        name: str | None = None,
    ) -> Proc:
        p = Proc(args, env=env, cwd=cwd, name=name)
        self.procs.append(p)
        _LIVE.add(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            try:
                p.stop(self.int_wait, self.term_wait)
            finally:
                _LIVE.discard(p)

    def __enter__(self) -> ProcGroup:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop_all()


@pytest.fixture
def procs() -> Iterator[ProcGroup]:
    """A :class:`ProcGroup` whose processes are all reaped after the test, pass or fail."""
    with ProcGroup() as g:
        yield g
