"""The ``dbsynth`` console script: a light launcher in front of :mod:`abstraction.cli`.

Ctrl-C during an SDP/LP solve: Clarabel installs its own SIGINT handler (libc ``signal``) for the
length of each solve and restores Python's afterwards, so a SIGINT that lands inside a solve is
swallowed — the run goes on and exits 0 (tuning solves hundreds of small programs, so this is most of
a short run's SIGINTs).  SIGTERM, SIGHUP and SIGUSR1 are not touched.  So the commands that solve
programs (``run``, ``design``, ``verify --rebuild``) run in a child process under a supervisor that
holds no solver: it turns SIGINT into SIGUSR1 for the child (which raises KeyboardInterrupt there: the
usual one line, exit 130, staging removed), forwards SIGTERM and SIGHUP, and exits with the child's
status.

Why a module of its own: the supervisor only waits, so it imports nothing of the CLI (typer, rich,
numpy).  When it was :func:`abstraction.cli.main` itself, every supervised command paid that import
twice — 0.22 s and 35 MB of a ``dbsynth run``'s start-up (measured: ``import abstraction.cli`` 0.26 s,
this module 0.04 s, the interpreter alone 0.04 s).
"""

from __future__ import annotations

import os
import sys

_SUPERVISED = "DBSYNTH_SUPERVISED"
_COMMANDS = {"run", "design", "verify", "cache", "--help", "-h"}


def normalize_argv(argv: list[str]) -> list[str]:
    """``dbsynth`` alone is ``--help``; ``dbsynth MODEL [...]`` is ``dbsynth run MODEL [...]``."""
    if not argv:
        return ["--help"]
    if argv[0] in ("--version", "-V") or argv[0] in _COMMANDS:
        return list(argv)
    return ["run", *argv]


def _needs_supervisor(argv: list[str]) -> bool:
    # only as the console process itself: an in-process caller that redirected sys.stdout/sys.stderr
    # (tests, notebooks) keeps the run in its own process, where its streams are
    return (os.name == "posix" and os.environ.get(_SUPERVISED) != "1" and bool(argv)   # SIGUSR1, prctl: POSIX
            and sys.stdout is sys.__stdout__ and sys.stderr is sys.__stderr__
            and (argv[0] in ("run", "design") or (argv[0] == "verify" and "--rebuild" in argv))
            and not any(a in ("--help", "-h") for a in argv))


# multiprocessing's resource tracker (a process of its own, started by the child for Dask's LocalCluster)
# warns "There appear to be N leaked semaphore objects" when the child is killed outright — after the
# supervisor's own line, on the user's terminal, about objects it then removes.  The filter travels
# in the environment (the tracker is a fresh interpreter) and matches that message only.
_TRACKER_FILTER = "ignore:resource_tracker:UserWarning"


def _child_env() -> dict:
    env = {**os.environ, _SUPERVISED: "1"}
    env["PYTHONWARNINGS"] = ",".join(w for w in (env.get("PYTHONWARNINGS"), _TRACKER_FILTER) if w)
    return env


def _supervise(argv: list[str]) -> int:
    """Run ``dbsynth ARGV`` in a child process (module docstring) and return its exit status."""
    import signal
    import subprocess

    def _die_with_parent():  # Linux: the child gets SIGTERM if the supervisor is killed outright
        try:
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
        except Exception:  # pragma: no cover - not Linux
            pass

    started: list = []      # the child, once it exists
    early: list[int] = []   # signals that arrived before it did

    def send(signum):
        try:
            started[0].send_signal(signal.SIGUSR1 if signum == signal.SIGINT else signum)
        except ProcessLookupError:  # pragma: no cover - it has just exited
            pass

    def forward(signum, _frame):
        if started:
            send(signum)
        else:
            early.append(signum)

    # the handlers first: a Ctrl-C while the child starts must not become this process's traceback
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, forward)
    try:
        started.append(subprocess.Popen([sys.executable, "-m", "abstraction.cli", *argv],
                                        env=_child_env(), preexec_fn=_die_with_parent))
    except OSError as exc:   # e.g. the interpreter is not executable by this user
        sys.stderr.write(f"error: cannot start the dbsynth process ({type(exc).__name__}: {exc.strerror or exc}: "
                         f"{sys.executable}) — run dbsynth as a user who may execute that Python, or reinstall "
                         "it in a virtual environment of your own\n")
        return 2
    for signum in early:
        send(signum)
    rc = started[0].wait()
    if rc == -signal.SIGUSR1:   # the Ctrl-C came before the child's handler existed: it had done nothing yet
        sys.stderr.write("error: interrupted (SIGINT); nothing was written\n")
        sys.stderr.flush()
        return 128 + signal.SIGINT
    if rc < 0 and -rc not in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        # killed by a signal it could not handle (SIGKILL: the OOM killer or kill -9; a crash): it left
        # its staging directory and its tmpfs spool behind, and said nothing.  (The signals it handles
        # — forwarded ones included — it reports and cleans up itself, and may still end by them.)
        removed = _clean_after(started[0].pid, argv)
        try:
            name = signal.Signals(-rc).name
        except ValueError:  # pragma: no cover - an unknown signal number
            name = f"signal {-rc}"
        hint = (" (out of memory? see `dmesg`; --memory-budget lowers the predicted peak)"
                if -rc == signal.SIGKILL else "")
        sys.stderr.write(f"error: the dbsynth process was killed by {name}{hint}; output is published only when "
                         f"complete, so --out holds no partial run{' (its staging was removed)' if removed else ''}\n")
        sys.stderr.flush()
        return 128 - rc
    sweep_spools()
    return 128 - rc if rc < 0 else rc


def _out_dir(argv: list[str]) -> str:
    """The ``--out``/``-o`` of a command line (the CLI's default otherwise)."""
    for k, a in enumerate(argv):
        if a in ("--out", "-o") and k + 1 < len(argv):
            return argv[k + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return "dbsynth_out"


def _clean_after(pid: int, argv: list[str]) -> int:
    """Remove what the dead child ``pid`` left: its staging directory next to ``--out`` (by
    :func:`abstraction.outdir._clean_stale`, which removes those of every dead run) and its tmpfs
    spools.  Returns how many were removed."""
    from pathlib import Path

    from .outdir import _clean_stale  # imports numpy: only on this error path

    return _clean_stale(Path(os.path.abspath(_out_dir(argv)))) + sweep_spools(pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # someone else's process
        return True
    return True


def sweep_spools(pid: int | None = None) -> int:
    """Remove the tmpfs spools (:mod:`abstraction.executor`) of ``pid``, or of every process that is
    gone: ``/dev/shm/dbsynth-spool-<pid>-*`` holding a ``token`` — tmpfs files hold memory until
    deleted.  Returns how many were removed."""
    import shutil

    try:
        names = os.listdir("/dev/shm")
    except OSError:
        return 0
    removed = 0
    for old in names:
        parts = old.split("-")
        if not (old.startswith("dbsynth-spool-") and len(parts) == 4 and parts[2].isdigit()):
            continue
        owner = int(parts[2])
        if (owner == pid if pid is not None else not _alive(owner)) and os.path.isfile(
                os.path.join("/dev/shm", old, "token")):
            shutil.rmtree(os.path.join("/dev/shm", old), ignore_errors=True)
            removed += 1
    return removed


def main() -> None:  # console-script entry point
    """``dbsynth``: supervise the solving commands, hand everything else to :func:`abstraction.cli.main`."""
    argv = normalize_argv(sys.argv[1:])
    if _needs_supervisor(argv):
        sys.exit(_supervise(argv))
    from .cli import main as cli_main

    cli_main()
