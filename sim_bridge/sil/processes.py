"""Child processes the launcher owns: started tied to its life, always stopped.

Each child runs in its own process group, so a Ctrl-C reaches only the launcher,
which then stops the children in order (companions first, so they can put their
vehicles in hold, then the simulator). Each child also gets PR_SET_PDEATHSIG, so even
a launcher killed with SIGKILL leaves no orphans. A stop is SIGTERM, a grace period,
then SIGKILL. A child may be started at another scheduling priority (`nice`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _child_setup(nice: int) -> Callable[[], None]:
    def setup() -> None:
        _die_with_parent()
        if nice:
            try:  # raising priority (nice < 0) needs CAP_SYS_NICE; without it the child runs as usual
                os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) + nice)
            except OSError:
                pass

    return setup


class ProcessGroup:
    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self._logs: list[IO[bytes]] = []
        self._log_paths: dict[str, Path] = {}

    def start(
        self,
        name: str,
        module: str,
        args: list[str],
        log_path: Path | None,
        stdout_pipe: bool = False,
        nice: int = 0,
    ) -> subprocess.Popen:
        """`python -m module args`; `nice` is added to the child's niceness (negative: more CPU, if allowed)."""
        return self.start_program(
            name, [sys.executable, "-m", module, *args], log_path, stdout_pipe=stdout_pipe, nice=nice
        )

    def start_program(
        self,
        name: str,
        argv: list[str],
        log_path: Path | None,
        stdout_pipe: bool = False,
        nice: int = 0,
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> subprocess.Popen:
        """Any program (PX4 SITL's binary, in its working directory with its environment), owned as `start`'s."""
        out: int | IO[bytes] | None = subprocess.PIPE if stdout_pipe else None
        err: IO[bytes] | None = None
        if log_path is not None:
            f = log_path.open("ab")
            self._logs.append(f)
            self._log_paths[name] = log_path
            err = f
            out = subprocess.PIPE if stdout_pipe else f
        proc = subprocess.Popen(
            argv,
            stdout=out,
            stderr=err,
            preexec_fn=_child_setup(nice),
            process_group=0,
            cwd=cwd,
            env=env,
        )
        self.procs.append((name, proc))
        return proc

    def log_tail(self, name: str) -> str:
        """Where child `name` logs and its last line, for a report of its death."""
        path = self._log_paths.get(name)
        if path is None:
            return "no log"
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()] if path.exists() else []
        return f"log {path}: {lines[-1].strip() if lines else 'no output'}"

    def kill(self, name: str) -> None:
        """SIGKILL the child `name` (a fault-injection flight's crash of a process) and forget it."""
        for entry in [e for e in self.procs if e[0] == name]:
            entry[1].kill()
            entry[1].wait()
            self.procs.remove(entry)

    def dead(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs if p.poll() is not None]

    def stop(self, grace_s: float = 8.0, names: list[str] | None = None) -> None:
        """SIGTERM every (named) child, wait for them together, SIGKILL what is left."""
        chosen = [(n, p) for n, p in self.procs if names is None or n in names]
        for _, p in chosen:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace_s
        for _, p in chosen:
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if names is None:
            for f in self._logs:
                f.close()
