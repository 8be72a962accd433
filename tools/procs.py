"""Child processes of the swarm tools (the launcher, the live benchmarks): start swarm programs with
their output in a log each, and stop exactly those, by PID."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent


class ChildError(RuntimeError):
    """A child could not run or died early; the text says which, with the end of its log."""


def child_env() -> dict[str, str]:
    """The environment of a child: ours, with the project root first on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@dataclass
class Children:
    """The processes one tool started, by name.  `stop` ends only these, by PID.

    Use it as a context manager (``with Children(log_dir) as kids:``): the children are stopped on the
    way out whatever happens, Ctrl-C included."""

    log_dir: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    _specs: dict[str, tuple[list[str], str, int]] = field(default_factory=dict)  # how each was started
    _restarted: set[str] = field(default_factory=set)

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def spawn(
        self, name: str, argv: list[str], module: str = "tools.cli", nice: int = 0
    ) -> subprocess.Popen[bytes]:
        """Start ``python -m MODULE ARGV...`` with its output in ``LOG_DIR/NAME.log``.

        A `nice` other than 0 runs it through nice(1), which execs Python in place (same PID), so every
        thread the child creates inherits the priority; a negative value needs root.  The child runs in
        its own session, which with the kernel's autogroup scheduling (sched(7)) is its own scheduling
        group that the machine's CPU is shared between equally whatever the threads' nice values, so
        the group's nice is set too (``/proc/PID/autogroup``)."""
        if name in self.procs:
            raise ValueError(f"a child named {name!r} is already running")
        self._specs[name] = (argv, module, nice)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        prefix: list[str] = []
        if nice:
            tool = shutil.which("nice")
            if tool is None:
                raise ChildError("nice(1) is not installed; run without a priority change")
            prefix = [tool, "-n", str(nice)]
        mode = "ab" if self.log_path(name).exists() and name in self._restarted else "wb"
        with self.log_path(name).open(mode) as handle:
            proc = subprocess.Popen(
                [*prefix, sys.executable, "-m", module, *argv],
                stdout=handle,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=child_env(),
                cwd=ROOT,
                start_new_session=True,  # Ctrl-C reaches the bench only; it stops the children itself
            )
        self.procs[name] = proc
        if nice:
            with suppress(OSError):  # no autogroup support: nice(1) alone is what counts then
                Path(f"/proc/{proc.pid}/autogroup").write_text(str(nice), encoding="ascii")
        return proc

    def kill(self, name: str) -> int:
        """SIGKILL child `name` (as a crash would end it), reap it and forget it; its exit code."""
        proc = self.procs.pop(name)
        with suppress(ProcessLookupError):
            proc.kill()
        return proc.wait()

    def restart(self, name: str) -> subprocess.Popen[bytes]:
        """Start a child that `kill` ended again, as it was started (its log goes on)."""
        argv, module, nice = self._specs[name]
        self._restarted.add(name)
        return self.spawn(name, argv, module, nice)

    def freeze(self, name: str, frozen: bool) -> None:
        """SIGSTOP (or SIGCONT) child `name`: its program stops where it is, network and all."""
        with suppress(ProcessLookupError):
            self.procs[name].send_signal(signal.SIGSTOP if frozen else signal.SIGCONT)

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name.replace(' ', '_')}.log"

    def pid(self, name: str) -> int:
        return self.procs[name].pid

    def check(self) -> None:
        """Raise BenchError if any child has exited, quoting the end of its log."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                tail = self.log_tail(name)
                raise ChildError(f"{name} (pid {proc.pid}) exited with code {proc.returncode}:\n{tail}")

    def log_tail(self, name: str, lines: int = 8) -> str:
        try:
            text = self.log_path(name).read_text(encoding="utf-8", errors="replace")
        except OSError:
            return "(no log)"
        return "\n".join("    " + line for line in text.splitlines()[-lines:]) or "    (empty log)"

    def stop(self, timeout_s: float = 5.0) -> dict[str, int]:
        """SIGTERM every child still running, then SIGKILL those that outlast `timeout_s`.

        Returns each child's exit code.  Only the PIDs this object started are signalled."""
        for proc in self.procs.values():
            if proc.poll() is None:
                with suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGCONT)  # a frozen child takes SIGTERM only once running
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int] = {}
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored SIGTERM; killing it", name, proc.pid)
                proc.kill()
                codes[name] = proc.wait()
        self.procs.clear()
        return codes
