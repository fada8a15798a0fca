"""Agent processes forked from a process that has imported and designed what they share.

A fresh interpreter per agent process imports numpy, scipy and rclpy and synthesizes the design
on its own (~1.7 CPU s and ~45 MB private memory each). The launcher (one-host runs) and
``deltasync host`` (runs across hosts) instead load all of it once (``preload``) and fork every
agent process from themselves (~0.15 CPU s and ~15 MB private each). A forked process runs
``agent_node.main`` as the ``-m deltasync_ros.ros.agent_node`` command would, with its own
environment, stdout/stderr log and file descriptors, and dies with its parent. It keeps its
parent's command line, so it names itself in ``/proc/<pid>/comm`` (``ds-agents-<first id>``),
and the launcher publishes every process's pid and agents in the run registry.
"""

from __future__ import annotations

import ctypes
import faulthandler
import gc
import os
import signal
import sys
import time

from deltasync_ros.errors import EXIT_FAILED

PR_SET_NAME = 15
PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int | None = None) -> None:
    """In a child (between fork and exec, or after a fork): SIGTERM when the parent dies, and
    a session of its own (a Ctrl-C of the terminal reaches the launcher, which forwards it).
    ``parent``: the pid of the parent before the fork; if it died before the death signal was
    set, the child exits at once (it would never get that signal)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass
    if parent is not None and os.getppid() != parent:
        os._exit(EXIT_FAILED)
    os.setsid()


def _set_name(name: str) -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
    except OSError:
        pass


class Forked:
    """A forked agent process, with the ``Popen`` calls the launcher and the host use."""

    stdin = stdout = None  # no pipes: the log file holds its output

    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self):
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.returncode = EXIT_FAILED  # reaped elsewhere: its status is lost
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                import subprocess

                raise subprocess.TimeoutExpired(f"agent process {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, signum) -> None:
        if self.poll() is None:
            os.kill(self.pid, signum)


class _TracerFork:
    """LTTng-UST's fork protocol, for a process that forks without exec.

    ``import rclpy`` loads ros2_tracing's liblttng-ust (and with it Fast DDS), whose
    constructor starts two listener threads (they wait for an LTTng session daemon) and whose
    tracepoints (rcl, rmw) run under its userspace RCU. A plain fork copies its locks and RCU
    registry in whatever state those threads left them, with the threads gone; LTTng supports a
    fork without exec only through liblttng-ust-fork.so, an LD_PRELOAD that wraps fork() in
    ``ust_before_fork`` / ``ust_after_fork_parent`` / ``ust_after_fork_child`` (quiesce the
    listeners and RCU, then rebuild them in the child). The ROS wheels do not ship it, so we
    make the same calls around ``os.fork``. No-op where liblttng-ust is not loaded."""

    def __init__(self):
        self.lib = None
        for name in _loaded_libraries("liblttng-ust"):
            try:
                lib = ctypes.CDLL(name)
            except OSError:
                continue
            names = ("ust_before_fork", "ust_after_fork_parent", "ust_after_fork_child")
            if not all(hasattr(lib, n) for n in names):
                names = tuple(f"lttng_{n}" for n in names)  # lttng-ust >= 2.13
            if all(hasattr(lib, n) for n in names):
                self.lib = lib
                self.before, self.parent, self.child = (getattr(lib, n) for n in names)
                break

    def fork(self) -> tuple:
        """(pid, finish): ``os.fork()``'s pid, and in the child the call that completes the
        protocol (rebuilds the tracer's threads; until then every signal is blocked), to make
        once the child has closed the descriptors it does not keep."""
        if self.lib is None:
            return os.fork(), _nothing
        saved = ctypes.create_string_buffer(128)  # a sigset_t: the signal mask to restore
        self.before(saved)
        try:
            pid = os.fork()
        except BaseException:
            self.parent(saved)
            raise
        if pid:
            self.parent(saved)
            return pid, _nothing
        return 0, lambda: self.child(saved)


def _nothing() -> None:
    pass


def _loaded_libraries(stem: str) -> list:
    """The paths of this process's mapped shared libraries whose file name starts with stem."""
    found = []
    try:
        with open("/proc/self/maps", encoding="utf-8") as handle:
            for line in handle:
                path = line.rstrip("\n").split(maxsplit=5)[-1]
                name = os.path.basename(path)
                if name.startswith(stem + "-") or name.startswith(stem + ".so"):
                    if path not in found:
                        found.append(path)
    except OSError:
        pass
    return found


_TRACER = None


def _fork() -> tuple:
    global _TRACER
    if _TRACER is None:
        _TRACER = _TracerFork()
    return _TRACER.fork()


def preload(scenario: str) -> str | None:
    """Load what every agent process of the scenario file needs, here, once (imports, the
    design, the message type supports); None when done, else why not (each agent process is
    then started afresh and reports what is wrong itself). Call it before any thread starts."""
    try:
        from deltasync_ros.ros import agent_node

        agent_node.preload(scenario)
    except Exception as exc:  # noqa: BLE001 - bad input: the agents' own errors say what
        return str(exc) or type(exc).__name__
    gc.collect()
    gc.freeze()  # what the forks share stays shared: no collection touches those pages
    return None


def fork_agent(argv: list, env: dict, log: str, nice: int = 0) -> Forked:
    """Fork an agent process (``agent_node.main(argv)``) from this one, which has called
    ``preload``: its stdout and stderr go to ``log``, its environment is ``env``, its stdin is
    /dev/null, it keeps no descriptor of ours and dies with this process, as a ``Popen`` child
    with ``close_fds`` would. ``argv[argv.index('--agents') + 1]`` names it."""
    out = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    parent = os.getpid()
    sys.stdout.flush()
    sys.stderr.flush()
    pid, finish = _fork()
    if pid:
        os.close(out)
        return Forked(pid)
    code = EXIT_FAILED
    try:  # the child: never returns into the caller
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_DFL)
        die_with_parent(parent)
        if nice:
            os.nice(nice)
        if "--agents" in argv:
            _set_name(f"ds-agents-{argv[argv.index('--agents') + 1].split(',')[0]}")
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(out, 1)
        os.dup2(out, 2)
        os.closerange(3, 65536)  # the parent's pipes, locks (domain, run claim) and sockets
        os.environ.clear()
        os.environ.update(env)
        finish()  # the tracer's threads: after the close (they open descriptors), in our env
        sys.stdin = open(0, encoding="utf-8", closefd=False)
        sys.stdout = open(1, "w", encoding="utf-8", buffering=1, closefd=False)
        sys.stderr = open(2, "w", encoding="utf-8", buffering=1, closefd=False)
        faulthandler.enable()  # a crash leaves its Python stack in the log
        faulthandler.register(signal.SIGUSR1)  # and SIGUSR1 a hung one's, from the start on
        from deltasync_ros.ros import agent_node

        code = agent_node.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else EXIT_FAILED
    except BaseException:  # noqa: BLE001 - the child reports anything, then exits
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)
