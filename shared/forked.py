"""Services forked from a server that has imported their modules once (`zenoh.fork_server`,
on by default; services that do not come up in time are started again as fresh interpreters:
`zenoh_runner.run_zenoh`).

A Zenoh run starts seven services. As fresh interpreters each imports numpy, pydantic, Zenoh,
vmnav's messages and its own libraries (open3d, GTSAM, numba, scipy): some 8 CPU seconds that two
cores share at every start. Python's multiprocessing `forkserver` imports them once, in one
process, and forks every service from it; a fork costs milliseconds and shares the imported
pages.

The server is started without threads of its own (`OMP_NUM_THREADS=1`, no Zenoh session yet:
a session is opened by each service after the fork, so no runtime thread is ever forked), and is
kept for the life of the launcher's process. Each child then behaves as the process
`python -m vmnav.shared.zenoh_service service NAME ...` would: its own session (a Ctrl-C at the
terminal reaches the launcher only), stdout and stderr to the service's log, the environment and
working directory the launcher has when it spawns it, and `vmnav service NAME ...` as its process
title.

`ForkedService` gives the launcher what it uses of `subprocess.Popen`: pid, poll, wait,
terminate, kill.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

_LOCK = threading.Lock()
_CONTEXT: Any = None


def start_server(preload: Iterable[str], env: Mapping[str, str]) -> None:
    """Start the server (once per process) without waiting for its imports."""
    _context(preload, env)


def stop_server() -> None:
    """Stop the server (killed: one that forks no more may not answer a request to stop), so
    that the next forked service starts a fresh one."""
    from multiprocessing import forkserver

    with _LOCK:
        server = forkserver._forkserver
        pid = getattr(server, "_forkserver_pid", None)
        if pid is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        server._stop()


def _context(preload: Iterable[str], env: Mapping[str, str]) -> Any:
    """The forkserver context, its server running with `preload` imported and `env`'s
    import-time settings (OMP_NUM_THREADS, ZENOH_RUNTIME) in its environment. The server starts
    once per process; one that died is started again here, under the same settings (not by
    multiprocessing, which would give it the launcher's environment as it is)."""
    global _CONTEXT
    from multiprocessing import forkserver

    with _LOCK:
        if _CONTEXT is None:
            _CONTEXT = multiprocessing.get_context("forkserver")
            _CONTEXT.set_forkserver_preload(["vmnav.shared.zenoh_service", *preload])
        main = sys.modules.get("__main__")
        saved_env = dict(os.environ)
        # the server would import the launcher's __main__ script (multiprocessing's preload
        # rule); it needs none of it, and a script without a main guard would run again
        main_file = main.__dict__.pop("__file__", None) if main is not None else None
        try:
            os.environ.update({k: v for k, v in env.items() if k not in os.environ})
            forkserver.ensure_running()  # returns at once when it runs already
        finally:
            if main is not None and main_file is not None:
                main.__file__ = main_file
            os.environ.clear()
            os.environ.update(saved_env)
        return _CONTEXT


def _serve(argv: Sequence[str], env: Mapping[str, str], log: str) -> None:
    """The child: what `python -m vmnav.shared.zenoh_service *argv` would do (multiprocessing
    has already moved it to the launcher's working directory of the moment)."""
    import setproctitle

    # first: it rewrites the process's argv in place, which it declines to do once the
    # environment (stored right after argv) has been changed
    setproctitle.setproctitle("vmnav " + " ".join(argv))
    os.setsid()
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.environ.clear()
    os.environ.update(env)
    from vmnav.shared.zenoh_service import service_main

    sys.exit(service_main(argv))


class ForkedService:
    """A forked service process, with the part of `subprocess.Popen`'s interface the launcher
    uses."""

    def __init__(self, argv: Sequence[str], env: Mapping[str, str], log: str,
                 preload: Iterable[str]) -> None:
        ctx = _context(preload, env)
        self._proc = ctx.Process(target=_serve, args=(list(argv), dict(env), log), daemon=False)
        self._proc.start()
        self.pid: int = self._proc.pid
        self.args = list(argv)

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        code = self._proc.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        return code

    def terminate(self) -> None:
        self._proc.terminate()

    def kill(self) -> None:
        self._proc.kill()
