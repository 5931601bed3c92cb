"""Output directories that never lose a file dbsynth did not write.

Rules (``dbsynth run/design --out DIR``):

* DIR is refused, before any work, when it is a file, a symbolic link, under ``/proc``, ``/sys`` or
  ``/dev``, inside a path whose ancestor is a file, not writable, or non-empty without being a
  previous dbsynth output.
* A previous output is recognized by its marker ``DIR/.dbsynth``: a manifest of every file dbsynth
  wrote there with its sha256 (also what ``dbsynth verify`` checks first).  It is replaced only with
  ``--force``, and only when DIR holds nothing but the files its manifest lists.
* The new output is built in a staging directory beside DIR and swapped in when complete; on any
  failure, Ctrl-C, SIGTERM or SIGHUP the staging directory is removed and DIR is left as it was.
  Directories are created with the usual permissions (0777 minus the umask).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from designer.errors import UserError

from .integrity import IntegrityError, file_sha256

__all__ = ["MARKER", "OutputDirError", "Interrupted", "check_out_dir", "staged_output", "read_manifest",
           "check_manifest"]

MARKER = ".dbsynth"
_STAGING_TAG = ".dbsynth-staging"
_SYSTEM_DIRS = ("/proc", "/sys", "/dev")


class OutputDirError(UserError, ValueError):
    """``--out`` cannot be used; nothing was written or removed."""


class Interrupted(BaseException):
    """SIGTERM or SIGHUP arrived (SIGINT raises KeyboardInterrupt); staging is cleaned on the way out."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name}")


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def read_manifest(out: Path) -> dict:
    """The marker's manifest (``{"files": {relpath: sha256}, ...}``); :class:`IntegrityError` if unreadable."""
    try:
        man = json.loads((out / MARKER).read_text())
        if not isinstance(man, dict) or not isinstance(man.get("files"), dict):
            raise ValueError("no file list")
    except (OSError, ValueError) as exc:
        raise IntegrityError(f"{out / MARKER}: unreadable dbsynth marker ({exc}) — rerun `dbsynth run`") from None
    return man


def _listing(d: Path) -> set[str]:
    """Every file and directory under ``d`` as paths relative to it (directories end with '/')."""
    out = set()
    for root, dirs, files in os.walk(d, followlinks=False):
        rel = Path(root).relative_to(d)
        out.update(str(rel / f) for f in files)
        out.update(str(rel / x) + "/" for x in dirs)
    return {p[2:] if p.startswith("./") else p for p in out}


def check_manifest(out: Path, *, hashes: bool = True) -> dict:
    """Every file the manifest lists exists and (``hashes``) matches its sha256; returns the manifest.

    Raises :class:`IntegrityError` naming the first file that is missing or differs.
    """
    man = read_manifest(out)
    for rel, digest in sorted(man["files"].items()):
        p = out / rel
        if not p.is_file():
            raise IntegrityError(f"{p}: listed in {MARKER} but missing — the output is incomplete; rerun `dbsynth run`")
        if hashes and file_sha256(p) != digest:
            raise IntegrityError(f"{p}: content differs from the sha256 recorded when dbsynth wrote it (modified "
                                 "afterwards) — rerun `dbsynth run`")
    return man


def _foreign(out: Path, man: dict) -> list[str]:
    """Entries of a previous output that its manifest does not list (the user's own files)."""
    ours = set(man["files"]) | {MARKER}
    ours |= {str(Path(f).parent) + "/" for f in man["files"] if str(Path(f).parent) != "."}
    return sorted(p for p in _listing(out) if p not in ours)


def check_out_dir(out: Path, *, force: bool = False) -> Path:
    """Validate ``--out`` without touching anything; returns the absolute path."""
    raw = out
    out = Path(os.path.abspath(os.path.expanduser(str(out))))
    real = os.path.realpath(out)
    for sysdir in _SYSTEM_DIRS:
        if real == sysdir or real.startswith(sysdir + "/"):
            raise OutputDirError(f"--out {raw}: lies under {sysdir}, a system directory — choose a directory of yours")
    if out == Path(out.anchor):
        raise OutputDirError(f"--out {raw}: is the filesystem root — choose a new or empty directory")
    if out.is_symlink():
        raise OutputDirError(f"--out {raw}: is a symbolic link — give the directory it points to, or a new path")
    if out.exists():
        if not out.is_dir():
            raise OutputDirError(f"--out {raw}: is an existing file, not a directory — choose a new or empty "
                                 "directory")
        entries = list(out.iterdir())
        if entries:
            if not (out / MARKER).is_file():
                raise OutputDirError(f"--out {raw}: is not empty and holds no dbsynth output (no {MARKER} marker); "
                                     "nothing was touched — choose a new or empty directory")
            if not force:
                raise OutputDirError(f"--out {raw}: holds a previous dbsynth output — pass --force to replace it, "
                                     "or choose another directory")
            try:
                man = read_manifest(out)
            except IntegrityError as exc:
                raise OutputDirError(f"--out {raw}: {exc}; nothing was touched") from None
            extra = _foreign(out, man)
            if extra:
                shown = ", ".join(extra[:3]) + (f" (+{len(extra) - 3} more)" if len(extra) > 3 else "")
                raise OutputDirError(f"--out {raw}: holds files dbsynth did not write ({shown}); --force replaces "
                                     "only a previous output — move them away or choose another directory")
        parent = out.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputDirError(f"--out {raw}: its parent {parent} is not writable")
        return out
    anc = out.parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise OutputDirError(f"--out {raw}: {anc} is a file, not a directory — choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputDirError(f"--out {raw}: {anc} is not writable")
    return out


def _clean_stale(out: Path) -> int:
    """Remove staging directories of earlier runs that were killed outright (SIGKILL, power loss);
    returns how many (the supervisor reports it when its child was killed)."""
    from ._launch import _alive

    removed = 0
    for d in out.parent.glob(f".{out.name}.tmp-*"):
        tag = d / _STAGING_TAG
        try:
            pid = int(tag.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue  # not ours
        if pid != os.getpid() and not _alive(pid):
            shutil.rmtree(d, ignore_errors=True)
            removed += 1
    return removed


def _write_manifest(stage: Path, extra: dict) -> None:
    files = {}
    for rel in sorted(_listing(stage)):
        if rel.endswith("/") or rel in (MARKER, _STAGING_TAG):
            continue
        files[rel] = file_sha256(stage / rel)
    man = {"dbsynth": 1, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **extra, "files": files}
    (stage / MARKER).write_text(json.dumps(man, indent=1) + "\n")


def _remove_previous(old: Path, man: dict) -> bool:
    """Delete exactly the files a previous output's manifest lists (then its empty directories)."""
    for rel in man["files"]:
        try:
            (old / rel).unlink()
        except FileNotFoundError:
            pass
    (old / MARKER).unlink(missing_ok=True)
    for root, _dirs, _files in sorted(os.walk(old), key=lambda t: -len(t[0])):
        try:
            os.rmdir(root)
        except OSError:
            return False
    return True


@contextmanager
def _signals_raise() -> Iterator[None]:
    """SIGTERM/SIGHUP raise :class:`Interrupted` so that ``finally`` clauses run (main thread only)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    raised: list[int] = []

    def handler(signum, _frame):
        # once: a second copy must not break the cleanup.  Not by switching to SIG_IGN: a copy already
        # pending then makes Python raise "OSError: Signal N ignored due to race condition" mid-cleanup
        if not raised:
            raised.append(signum)
            raise Interrupted(signum)

    # the CLI's own handler (abstraction.cli._interrupt_once) raises Interrupted already, and knows
    # whether the command is over: it stays
    mine = [s for s in (signal.SIGTERM, signal.SIGHUP)
            if not getattr(signal.getsignal(s), "raises_interrupted", False)]
    old = {s: signal.signal(s, handler) for s in mine}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


COMMITTED: list[Path] = []   # outputs this process has put in place (the CLI's interrupt line names them)


@contextmanager
def staged_output(out: Path, *, force: bool = False, manifest: dict | None = None) -> Iterator[Path]:
    """Yield a staging directory; on normal exit it becomes ``out`` (with its manifest), else it vanishes.

    ``out`` is re-validated first (:func:`check_out_dir`).  Missing parents are created and, on
    failure, removed again if still empty.
    """
    out = check_out_dir(out, force=force)
    mode = 0o777 & ~_umask()
    created: list[Path] = []
    p = out.parent
    while not p.exists():
        created.append(p)
        p = p.parent
    stage: Path | None = None
    with _signals_raise():
        try:
            for d in reversed(created):
                d.mkdir(mode=mode)
            _clean_stale(out)
            try:
                stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
            except OSError as exc:
                raise OutputDirError(f"--out {out}: cannot create a directory in {out.parent} "
                                     f"({exc.strerror})") from None
            os.chmod(stage, mode)
            (stage / _STAGING_TAG).write_text(f"{os.getpid()}\n")
            yield stage
            (stage / _STAGING_TAG).unlink()
            _write_manifest(stage, manifest or {})
            _swap_in(stage, out, force=force)
            stage = None
            COMMITTED.append(out)
        finally:
            if stage is not None:
                shutil.rmtree(stage, ignore_errors=True)
                for d in created:
                    try:
                        d.rmdir()
                    except OSError:
                        break


def _swap_in(stage: Path, out: Path, *, force: bool) -> None:
    """Replace ``out`` (absent, empty, or a previous output when ``force``) by ``stage``."""
    if not out.exists():
        stage.rename(out)
        return
    check_out_dir(out, force=force)  # nothing foreign appeared while we worked
    if not any(out.iterdir()):
        out.rmdir()
        stage.rename(out)
        return
    man = read_manifest(out)
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    old.rmdir()
    out.rename(old)           # two renames: DIR is briefly absent, never half-written
    try:
        stage.rename(out)
    except OSError:
        old.rename(out)
        raise
    if not _remove_previous(old, man):
        import warnings

        warnings.warn(f"--out {out}: the new output is in place; files that appeared in the previous one while "
                      f"this run worked were kept in {old}", stacklevel=2)
