"""``dbsynth`` command line: ``run`` (the whole job), ``design`` (stop after tuning), ``verify``.

Contract with the user:

* every argument is validated before any work starts (``--out`` by :mod:`abstraction.outdir`);
* a problem that is the user's to fix (:class:`designer.errors.UserError`: bad model, spec, option,
  infeasible design, tampered output) prints exactly one ``error:`` line and exits with code 2;
* anything else is a bug in dbsynth: one ``internal error: … (details in LOG)`` line, exit code 1,
  the traceback in a log file under ``$DBSYNTH_LOG_DIR`` (default ``~/.cache/dbsynth/logs``);
* Ctrl-C, SIGTERM, SIGHUP: one line, exit code 128 + signal number, nothing left behind;
* outputs are staged beside ``--out`` and swapped in only when complete, so a failed run leaves
  nothing half-written and never removes a file dbsynth did not write.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from designer.errors import UserError
from designer.examples import CASCADE_MODEL as DEFAULT_MODEL

app = typer.Typer(add_completion=False, no_args_is_help=False, pretty_exceptions_enable=False,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Compositional abstraction-based controller synthesis with certificates (dbsynth).")



class CliError(UserError, ValueError):
    """A bad command-line argument or model reference."""


def _log_dir() -> Path:
    base = os.environ.get("DBSYNTH_LOG_DIR")
    if base:
        return Path(base)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dbsynth" / "logs"


def _user_frame(tb) -> str:
    """``file:line (function)`` of the innermost traceback frame outside dbsynth and installed packages."""
    import traceback

    ours = (str(Path(__file__).resolve().parent.parent / "designer"), str(Path(__file__).resolve().parent))
    frames = traceback.extract_tb(tb)
    pick = None
    for fr in frames:
        f = str(Path(fr.filename).resolve()) if fr.filename and not fr.filename.startswith("<") else fr.filename
        if (f.startswith("<") or f.startswith(ours) or "site-packages" in f or f.startswith(sys.prefix)
                or f.startswith(sys.base_prefix)):
            continue  # generated code (dataclass __init__), dbsynth itself, installed packages
        pick = fr
    if pick is None:
        return ""
    return f"{pick.filename}:{pick.lineno} in {pick.name}()"


def load_model(spec: str | None, pairs: int | None):
    """Import ``package.module:function`` and call it (``function(pairs)`` when ``--pairs`` is given).

    An exception raised while the user's function runs is reported as coming from the model, with
    the file and line where it was raised.
    """
    spec = spec or DEFAULT_MODEL
    if spec.count(":") != 1 or not all(spec.split(":")):
        raise CliError(f"MODEL must look like package.module:function or path/to/file.py:function, got {spec!r}")
    mod_name, fn_name = spec.split(":")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)  # models next to where the user runs dbsynth, as `python -m` would find them
    try:
        mod = _import_model_module(mod_name)
    except ImportError as exc:
        raise CliError(f"MODEL {spec!r}: cannot import module {mod_name!r} ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - the user's module failed while importing
        where = _user_frame(exc.__traceback__)
        raise CliError(f"MODEL {spec!r}: importing {mod_name!r} raised {type(exc).__name__}: "
                       f"{_first_line(exc)}{f' (at {where})' if where else ''}") from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise CliError(f"MODEL {spec!r}: module {mod_name!r} has no function {fn_name!r}")
    from designer.model import Network

    args = (pairs,) if pairs is not None else ((3,) if spec == DEFAULT_MODEL else ())
    try:
        inspect.signature(fn).bind(*args)
    except TypeError:
        how = "with one argument (--pairs N)" if args else "without arguments"
        raise CliError(f"MODEL {spec!r}: {fn_name}() cannot be called {how}") from None
    except ValueError:
        pass  # no signature available (builtins); just call it
    try:
        net = fn(*args)
    except UserError as exc:
        where = _user_frame(exc.__traceback__)
        raise CliError(f"MODEL {spec!r} is invalid: {_first_line(exc)}{f' (at {where})' if where else ''}") from None
    except Exception as exc:  # noqa: BLE001 - the user's code raised: say so, and where
        where = _user_frame(exc.__traceback__)
        raise CliError(f"MODEL {spec!r} raised {type(exc).__name__} in the model's own code: {_first_line(exc)}"
                       f"{f' (at {where})' if where else ''}") from None
    if not isinstance(net, Network):
        raise CliError(f"MODEL {spec!r} returned {type(net).__name__}, expected designer.Network")
    return net


def _import_model_module(mod_name: str):
    """``package.module`` from the import path, or ``path/to/file.py`` (its folder joins the path)."""
    import hashlib
    import importlib.util

    if not mod_name.endswith(".py"):
        return importlib.import_module(mod_name)

    path = Path(mod_name).expanduser().resolve()
    if not path.is_file():
        raise ImportError(f"no such file {mod_name}")
    folder = str(path.parent)
    if folder not in sys.path:
        sys.path.insert(0, folder)  # so that the model file can import its siblings
    name = f"_dbsynth_model_{path.stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[name]
        raise
    return mod


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class _Progress:
    """Progress for people: a rich bar on a terminal, timestamped lines otherwise; optional JSON lines.

    Lines are printed when a stage starts, when it finishes, and at most every ``every`` seconds in
    between (with an ETA), so a log of a long run stays readable.
    """

    def __init__(self, *, json_log: Path | None = None, every: float = 10.0):
        self.tty = sys.stderr.isatty()
        self.every = every
        self.json = open(json_log, "w") if json_log is not None else None  # noqa: SIM115 - closed in __exit__
        self.bar = None
        self.tasks: dict[str, int] = {}
        self.last: dict[str, float] = {}
        self.start: dict[str, tuple[float, int]] = {}   # stage -> (time, step) of its first report
        self.done: dict[str, int] = {}                 # stage -> steps reported done

    def __enter__(self):
        if self.tty:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(TextColumn("{task.description:<42}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TimeRemainingColumn(), transient=True,
                                console=Console(stderr=True))
            self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)
        if self.json is not None:
            self.json.close()
        return False

    def __call__(self, stage: str, k: int, n: int) -> None:
        _interrupt_pending()
        try:
            self._show(stage, k, n)
        except BrokenPipeError:   # the reader of the progress went away (`2>&1 | head`): the run goes on
            _silence(sys.stderr)

    def _show(self, stage: str, k: int, n: int) -> None:
        now = time.time()
        key = stage.split(" ")[0]
        if self.json is not None:
            rec = {"time": round(now, 3), "stage": stage, "done": k + 1, "total": n} if n else \
                {"time": round(now, 3), "stage": "message", "message": stage}
            self.json.write(json.dumps(rec) + "\n")
            self.json.flush()
        if n == 0:  # a message (e.g. a retry), shown as it happens
            stamp = time.strftime("%H:%M:%S", time.localtime(now))
            if self.bar is not None:
                self.bar.console.print(f"[{stamp}] {stage}", markup=False, highlight=False)
            else:
                print(f"[{stamp}] {stage}", file=sys.stderr, flush=True)
            return
        if self.bar is not None:
            if key not in self.tasks:
                self.tasks[key] = self.bar.add_task(stage, total=n)
            self.bar.update(self.tasks[key], description=stage, completed=k + 1, total=n)
            return
        # a stage seen again from its start (a retry builds every abstraction again under the same label)
        # starts its clock again: the ETA of a stale start was minutes off (a user's trial: "1/9, ETA 1196 s")
        first = self.start.get(stage) is None or k < self.done.get(stage, 0)
        if first:
            self.start[stage] = (now, k)
        self.done[stage] = k + 1
        done = k + 1 >= n
        if first or done or now - self.last.get(stage, 0) >= self.every:
            self.last[stage] = now
            t0, k0 = self.start[stage]
            el = now - t0
            # the rate over the steps since the first report (its own step's time is unknown)
            eta = f", ETA {el / (k - k0) * (n - k - 1):.0f} s" if k > k0 and k + 1 < n and el > 1 else ""
            stamp = time.strftime("%H:%M:%S", time.localtime(now))
            print(f"[{stamp}] {stage}: {k + 1}/{n}{eta}", file=sys.stderr, flush=True)


def _guard(fn):
    """Turn every failure of a command into one line and an exit code (see the module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from .outdir import Interrupted

        try:
            out = fn(*args, **kwargs)
            _SIGNALS["over"] = True     # the command is over: a late signal is not an interrupt
            return out
        except typer.Exit:
            _SIGNALS["over"] = True
            raise
        except BrokenPipeError:
            # the reader of stdout went away (`dbsynth run … | head -2`) while the summary printed: the
            # output is in place (COMMITTED) and nobody is left to read a line about it
            for stream in (sys.stdout, sys.stderr):
                _silence(stream)
            from .outdir import COMMITTED

            raise typer.Exit(code=0 if COMMITTED else 141) from None
        except UserError as exc:
            typer.echo(f"error: {_first_line(exc)}", err=True)
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt:
            _SIGNALS["delivered"] = True
            typer.echo(f"error: interrupted (SIGINT); {_what_was_written()}", err=True)
            _SAID["interrupted"] = True
            raise typer.Exit(code=130) from None
        except Interrupted as exc:
            _SIGNALS["delivered"] = True
            typer.echo(f"error: {_interrupted_line(exc)}; {_what_was_written()}", err=True)
            raise typer.Exit(code=128 + exc.signum) from None
        except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback in the log
            cause = _interruption(exc)
            if cause is not None:
                _SIGNALS["delivered"] = True
            if isinstance(cause, KeyboardInterrupt):
                typer.echo(f"error: interrupted (SIGINT); {_what_was_written()}", err=True)
                _SAID["interrupted"] = True
                raise typer.Exit(code=130) from None
            if cause is not None:
                typer.echo(f"error: {_interrupted_line(cause)}; {_what_was_written()}", err=True)
                raise typer.Exit(code=128 + cause.signum) from None
            log = _write_log(exc)
            typer.echo(f"internal error: {type(exc).__name__}: {_first_line(exc)} (details in {log})", err=True)
            raise typer.Exit(code=1) from None

    return wrapper


_PARENT = os.getppid()   # the supervisor, for a supervised command (abstraction._launch)


def _what_was_written() -> str:
    """The end of an interrupt's line: nothing was written — unless the output was already in place
    when the signal came (while the summary was printed, or at exit), which must not be denied."""
    from .outdir import COMMITTED

    if not COMMITTED:
        return "nothing was written"
    out = COMMITTED[-1]
    return f"the output was already complete in {out} (`dbsynth verify {out}` checks it)"


def _interrupted_line(exc) -> str:
    """"interrupted by SIGTERM", and why when this process's supervisor is gone: the kernel's
    PR_SET_PDEATHSIG sends SIGTERM when the supervisor dies (e.g. kill -9 of the `dbsynth` process),
    which is not a SIGTERM the user sent to this one."""
    line = str(exc)
    if os.environ.get(_SUPERVISED) == "1" and os.getppid() != _PARENT:
        line += " (the dbsynth supervisor process ended: killed?)"
    return line


def _interruption(exc: BaseException) -> BaseException | None:
    """The KeyboardInterrupt or :class:`abstraction.outdir.Interrupted` behind ``exc``, if any.  A
    signal that lands while a compiled extension initialises comes out as that module's ImportError
    (pybind11: "initialization failed", the interrupt as its ``__cause__``) — seen when Ctrl-C hit
    scipy's HiGHS bindings during cvxpy's first import."""
    from .outdir import Interrupted

    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, (KeyboardInterrupt, Interrupted)):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def _write_log(exc: BaseException) -> str:
    import traceback

    text = (f"dbsynth {' '.join(sys.argv[1:])}\n{time.strftime('%Y-%m-%d %H:%M:%S')}\n\n"
            + "".join(traceback.format_exception(exc)))
    try:
        d = _log_dir()
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"dbsynth-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        path.write_text(text)
        return str(path)
    except OSError:
        return "<no log: the log directory is not writable; set DBSYNTH_LOG_DIR>"


def _check_ranges(**vals) -> None:
    """``name=(value, minimum)``; the first violation is one error naming the option."""
    for name, (v, lo) in vals.items():
        if v is not None and v < lo:
            raise CliError(f"--{name.replace('_', '-')} must be >= {lo}, got {v}")


def _parse_tau(tau: str | None):
    """``--tau 0.1`` (fixed) or ``--tau 0.02:0.25`` (a range to scan) → (lo, hi)."""
    if tau is None:
        return None
    try:
        parts = [float(x) for x in tau.split(":")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2) or not all(0 < x < float("inf") for x in parts) or parts[0] > parts[-1]:
        raise CliError(f"--tau {tau!r}: expected a positive value (0.1) or a range lo:hi with 0 < lo <= hi")
    return (parts[0], parts[-1])


def _scale_out_options(run_opts: dict) -> dict:
    """Pop ``workers``, ``scheduler``, ``cache``, ``no_cache`` from the run options (checked together)."""
    scale = {k: run_opts.pop(k, None) for k in ("workers", "scheduler", "cache", "no_cache")}
    if scale["workers"] is not None and scale["scheduler"] is not None:
        raise CliError("--workers and --scheduler exclude each other: --workers N starts a cluster on this machine, "
                       "--scheduler ADDRESS uses an existing one")
    if scale["cache"] is not None and scale["no_cache"]:
        raise CliError(f"--cache {scale['cache']} and --no-cache exclude each other — give one")
    addr = scale["scheduler"]
    if addr is not None and ("://" not in addr and ":" not in addr or addr.isdigit()):
        raise CliError(f"--scheduler {addr!r}: not a scheduler address — expected e.g. tcp://127.0.0.1:8786 "
                       "(for workers on this machine use --workers N)")
    if addr is not None:
        from .executor import ExecutorError, check_executor

        try:
            check_executor(addr)
        except ExecutorError as exc:   # the same check as RunOptions', under the option's own name
            raise CliError(str(exc).replace(f"executor = {addr!r}", f"--scheduler {addr!r}", 1)) from None
    return scale


def _resolve_scale_out(opts, scale: dict, cfg: dict | None):
    """The executor and cache the run uses: the command line, else the config file, else the defaults
    (``'auto'``: serial unless a LocalCluster on every core pays, :func:`abstraction.executor.auto_workers`;
    the cache under :func:`abstraction.cache.default_cache_dir`).  The cache directory and the scheduler
    are checked here, before any work."""
    from dataclasses import replace

    from .cache import ResultCache
    from .executor import resolve_executor

    given = (cfg or {}).get("run", {})
    executor = scale["scheduler"] or scale["workers"] or given.get("executor") or "auto"
    if scale["no_cache"]:
        cache = None
    else:
        cache = scale["cache"] or given.get("cache")
        rc = ResultCache(cache)
        rc.check()
        cache = str(rc.root)
    if isinstance(executor, str) and executor not in ("auto", "serial"):
        resolve_executor(executor, connect_timeout=5.0)  # connect now (kept for the run): fail before any work
    return replace(opts, executor=executor, cache=cache)


def _run(model, pairs, out, stop_after: str, force: bool, *, config: Path | None = None,
         log_json: Path | None = None, run_opts: dict, tuning_opts: dict, certify_opts: dict | None = None):
    from .config import build_options, load_config, parse_bytes
    from .outdir import check_out_dir, staged_output

    _check_ranges(pairs=(pairs, 1), runs=(run_opts.get("runs"), 1), seed=(run_opts.get("seed"), 0),
                  max_inputs=(tuning_opts.get("max_inputs"), 2), retries=(run_opts.get("retries"), 0),
                  workers=(run_opts.get("workers"), 1))
    scale = _scale_out_options(run_opts)
    for name in ("epsilon_max", "eta_max"):
        v = tuning_opts.get(name)
        if v is not None and not v > 0:
            raise CliError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    if run_opts.get("min_domain_fraction") is not None and not 0 <= run_opts["min_domain_fraction"] < 1:
        raise CliError(f"--min-domain must be in [0, 1), got {run_opts['min_domain_fraction']}")
    if tuning_opts.get("coupling") not in (None, "auto", "grid", "robust"):
        raise CliError(f"--coupling must be auto, grid or robust, got {tuning_opts['coupling']!r}")
    certify_opts = dict(certify_opts or {})
    if certify_opts.get("relation") not in (None, "auto", "bisimulation", "growth"):
        raise CliError(f"--relation must be auto, bisimulation or growth, got {certify_opts['relation']!r} — auto "
                       "uses the growth-bound relation where no δ-ISS certificate exists")
    if run_opts.get("memory_budget") is not None:
        run_opts["memory_budget"] = parse_bytes(run_opts["memory_budget"], what="--memory-budget")
        tuning_opts["memory_budget"] = run_opts["memory_budget"]
    cfg = load_config(config) if config is not None else None
    opts = build_options(cfg, run=run_opts, tuning=tuning_opts, certify=certify_opts)
    opts = _resolve_scale_out(opts, scale, cfg)  # before any work: the cache dir, the scheduler's address
    out_abs = check_out_dir(out, force=force)  # before any work
    if log_json is not None:
        _check_log_json(log_json, out_abs)
    t0 = time.perf_counter()
    net = load_model(model, pairs)
    model_key = net.content_key()
    t_model = time.perf_counter() - t0
    meta = {"model": model or DEFAULT_MODEL, "model_cwd": os.getcwd(), "pairs": pairs, "runs": opts.runs,
            "seed": opts.seed, "relation": opts.certify.relation,  # `verify --rebuild` certifies alike
            "max_inputs": opts.tuning.max_inputs, "config": None if config is None else str(config),
            "command": "run" if stop_after == "verify" else "design", "model_key": model_key}
    with staged_output(out, force=force, manifest={"command": meta["command"], "model": meta["model"]}) as stage:
        import warnings

        from abstraction.pipeline import run
        from abstraction.report import write_outputs

        from .executor import close_executors, import_while_waiting

        import_while_waiting("abstraction.plotting")   # the figures' (write_outputs), if the tasks run on Dask
        try:
            with warnings.catch_warnings(record=True) as caught, _Progress(json_log=log_json) as cb:
                warnings.simplefilter("always", UserWarning)
                res = run(net, options=opts, progress=cb, stop_after=stop_after)
        finally:
            close_executors()  # the LocalCluster this run started (if any)
        if res.controllers is not None:  # where the tasks ran and what the cache gave (report.json meta)
            meta["synthesis"] = {k: res.controllers.stats.get(k) for k in ("executor", "tasks", "cache")}
        for w in {str(w.message): w for w in caught if issubclass(w.category, UserWarning)}.values():
            typer.echo(f"warning: {str(w.message).splitlines()[0]}", err=True)  # one line, no source dump
        meta["seconds"] = time.perf_counter() - t0
        res.times["model_s"] = t_model  # building the Network and its content key (report.json times)
        failed = write_outputs(res, stage, meta=meta, processes=_figure_processes(opts.executor))
    for f, why, tb in failed:
        log = _write_log(RuntimeError(f"figure {f}: {why}\n{tb}"))
        typer.echo(f"warning: figure {f} could not be drawn ({why}); the report is complete otherwise "
                   f"(details in {log})", err=True)
    return res, out_abs


def _figure_processes(executor) -> int:
    """Figures drawn at once (:func:`abstraction.report._draw`): one, in this process, when the run was
    asked to stay in one process (``--workers 1``), else up to one per figure (three)."""
    from .executor import local_processes

    return min(3, local_processes(executor))


def _check_log_json(path: Path, out: Path) -> None:
    """``--log-json FILE``: a new file, or one dbsynth wrote before (its first record says so)."""
    p = Path(os.path.abspath(path))
    if p.is_dir():
        raise CliError(f"--log-json {path}: is a directory")
    if p.exists():
        try:
            first = p.read_text().splitlines()[0] if p.stat().st_size else ""
            ours = '"stage"' in first and '"time"' in first and json.loads(first)
        except (OSError, ValueError, IndexError):
            ours = False
        if not ours:
            raise CliError(f"--log-json {path}: exists and was not written by dbsynth — choose a new file")
    if out in p.parents:
        raise CliError(f"--log-json {path}: lies inside --out, which is replaced as a whole — put it elsewhere")
    if not p.parent.is_dir() or not os.access(p.parent, os.W_OK):
        raise CliError(f"--log-json {path}: {p.parent} is not a writable directory")


_OUT = typer.Option(Path("dbsynth_out"), "--out", "-o", help="output directory (new, empty, or a previous "
                    "dbsynth output with --force)")
_FORCE = typer.Option(False, "--force", help="replace a previous dbsynth output in --out (never other files)")
_CONFIG = typer.Option(None, "--config", help="TOML file mirroring RunOptions (top-level keys and the tables "
                       "tuning and certify); command-line options override it")
_TAU = typer.Option(None, "--tau", help="sampling time: a value (0.1) or a range to scan (0.02:0.25); "
                    "default: derived from the dynamics")
_EPS = typer.Option(None, "--epsilon-max", help="cap on every ε (relation radius)")
_ETA = typer.Option(None, "--eta-max", help="cap on every η (state grid radius)")
_MAXIN = typer.Option(None, "--max-inputs", help="cap on input grid points per input axis (>= 2; sets ω)")
_MEM = typer.Option(None, "--memory-budget", help="largest abstraction allowed, e.g. 4GiB or 512M (default 12GiB)")
_COUPLING = typer.Option(None, "--coupling", help="auto (default), grid (the paper's Cor. 1) or robust")
_RELATION = typer.Option(None, "--relation", help="auto (default: bisimulation where a δ-ISS certificate exists, "
                         "else the growth-bound relation), bisimulation (refuse without a certificate) or growth")
_LOGJSON = typer.Option(None, "--log-json", help="also write progress as JSON lines to this file")


@app.command("run")
@_guard
def run_cmd(model: Optional[str] = typer.Argument(None, help="package.module:function or path/to/file.py:function "
                                                   "returning a Network with specs (default: the paper's cascade)"),
            pairs: Optional[int] = typer.Option(None, "--pairs", "-N",
                                                help="number of pairs for the cascade (default 3)"),
            out: Path = _OUT,
            force: bool = _FORCE,
            config: Optional[Path] = _CONFIG,
            tau: Optional[str] = _TAU,
            epsilon_max: Optional[float] = _EPS,
            eta_max: Optional[float] = _ETA,
            max_inputs: Optional[int] = _MAXIN,
            memory_budget: Optional[str] = _MEM,
            coupling: Optional[str] = _COUPLING,
            relation: Optional[str] = _RELATION,
            min_domain: Optional[float] = typer.Option(None, "--min-domain", help="retry when a winning domain "
                                                       "covers less than this fraction of its safe set (default 0.2)"),
            runs: Optional[int] = typer.Option(None, help="closed-loop simulation runs per subsystem"),
            seed: Optional[int] = typer.Option(None, help="random seed of the initial states (>= 0)"),
            retries: Optional[int] = typer.Option(None, help="re-tunings when a winning domain is too small"),
            log_json: Optional[Path] = _LOGJSON,
            workers: Optional[int] = typer.Option(None, "--workers", help="worker processes for the per-subsystem "
                                                  "abstraction + synthesis + static-check tasks (a Dask LocalCluster; "
                                                  "1 = everything in this process); also the most processes the "
                                                  "closed-loop simulation (affine networks, long enough) and the "
                                                  "figures fork — the results do not depend on it; default: every "
                                                  "core when the predicted work pays for starting them, else 1"),
            scheduler: Optional[str] = typer.Option(None, "--scheduler", help="address of an existing Dask scheduler "
                                                    "(e.g. tcp://10.0.0.5:8786) to run the tasks on"),
            cache: Optional[Path] = typer.Option(None, "--cache", help="result cache directory (default "
                                                 "$DBSYNTH_CACHE_DIR or ~/.cache/dbsynth/results)"),
            no_cache: bool = typer.Option(False, "--no-cache", help="neither read nor write the result cache "
                                          "(compiled kernels are still cached: $DBSYNTH_KERNEL_DIR)"),
            ) -> None:
    """Certify, tune, abstract, synthesize, simulate and verify; write the report."""
    import numpy as np

    res, final = _run(model, pairs, out, "verify", force, config=config, log_json=log_json,
                      run_opts={"runs": runs, "seed": seed, "retries": retries, "min_domain_fraction": min_domain,
                                "memory_budget": memory_budget, "workers": workers, "scheduler": scheduler,
                                "cache": None if cache is None else str(cache), "no_cache": no_cache},
                      tuning_opts={"tau_range": _parse_tau(tau), "epsilon_max": epsilon_max, "eta_max": eta_max,
                                   "max_inputs": max_inputs, "coupling": coupling},
                      certify_opts={"relation": relation})
    cl = res.closed_loop
    typer.echo(res.certification.table())
    sg = res.certification.smallgain
    typer.echo(f"{sg.status}; s = {np.round(sg.s, 4).tolist() if sg.s is not None and sg.s.size <= 12 else '…'}")
    typer.echo(res.design.table())
    typer.echo(res.design.status)
    typer.echo(cl.status)
    typer.echo(res.controllers.status)
    typer.echo(f"report: {final / 'report.md'}  ({res.times['total_s']:.1f} s)")
    if not cl.ok:
        raise typer.Exit(code=1)


@app.command("design")
@_guard
def design_cmd(model: Optional[str] = typer.Argument(None, help="as for `dbsynth run`"),
               pairs: Optional[int] = typer.Option(None, "--pairs", "-N"),
               out: Path = _OUT, force: bool = _FORCE, config: Optional[Path] = _CONFIG,
               tau: Optional[str] = _TAU, epsilon_max: Optional[float] = _EPS, eta_max: Optional[float] = _ETA,
               max_inputs: Optional[int] = _MAXIN, memory_budget: Optional[str] = _MEM,
               coupling: Optional[str] = _COUPLING, relation: Optional[str] = _RELATION,
               log_json: Optional[Path] = _LOGJSON) -> None:
    """Certify and tune only: the Design (τ, ε, ω, η, predicted sizes) and its report; nothing is built.

    `run` may still lower τ afterwards, when a winning domain comes out too small.
    """
    res, final = _run(model, pairs, out, "tune", force, config=config, log_json=log_json,
                      run_opts={"memory_budget": memory_budget, "no_cache": True},
                      tuning_opts={"tau_range": _parse_tau(tau), "epsilon_max": epsilon_max, "eta_max": eta_max,
                                   "max_inputs": max_inputs, "coupling": coupling},
                      certify_opts={"relation": relation})
    typer.echo(res.certification.table())
    typer.echo(res.design.table())
    typer.echo(res.design.status)
    typer.echo(f"report: {final / 'report.md'}")


@app.command("verify")
@_guard
def verify_cmd(out: Path = typer.Argument(..., help="directory written by `dbsynth run`"),
               rebuild: bool = typer.Option(False, "--rebuild", help="also rebuild the abstractions from the model, "
                                            "compare the controllers' keys and re-simulate the closed loop"),
               runs: Optional[int] = typer.Option(None, help="closed-loop runs with --rebuild (default: as many as "
                                                  "the run had)"),
               seed: int = typer.Option(1, help="random seed of the re-simulation's starts (with --rebuild, "
                                        ">= 0); the default 1 draws other starts than `dbsynth run`'s default "
                                        "0, an independent sample — give the run's seed to reproduce its "
                                        "figures")) -> None:
    """Check a saved output: file and array digests, model and design keys (< 1 s); --rebuild re-checks all."""
    _check_ranges(runs=(runs, 1), seed=(seed, 0))
    summary, rep, ctrls = _verify_integrity(out)
    typer.echo(summary)
    if rebuild:
        with _Progress() as cb:   # a bar on a terminal, timestamped lines otherwise, as `run` has
            res = _verify_rebuild(out, rep, ctrls, runs, seed, cb)
        typer.echo(res.status)
        if not res.ok:
            raise typer.Exit(code=1)


def _verify_integrity(out: Path):
    """Digests of every file and array, and the recorded keys against the current model; no rebuilding."""
    from .integrity import IntegrityError
    from .outdir import MARKER, check_manifest
    from .synthesis import HashMismatch, load_controller

    t0 = time.perf_counter()
    if not out.is_dir():
        what = "is a file, not a directory" if out.exists() else "no such directory"
        raise CliError(f"{out}: {what} — give the --out directory of a `dbsynth run`")
    if not (out / MARKER).is_file():
        raise CliError(f"{out}: not a dbsynth output (no {MARKER} marker) — run `dbsynth run --out {out}` first")
    man = check_manifest(out)
    try:
        rep = json.loads((out / "report.json").read_text())
        meta, design = rep["meta"], rep["design"]
        par = design["subsystems"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise IntegrityError(f"{out / 'report.json'}: unreadable report ({_first_line(exc)})") from None
    if meta.get("command") != "run":
        raise CliError(f"{out}: written by `dbsynth {meta.get('command')}` — there are no controllers to verify")
    ctrls = {}
    for name, p in par.items():
        path = out / "controllers" / f"{name}.npz"
        if f"controllers/{name}.npz" not in man["files"]:
            raise IntegrityError(f"{path}: the report lists controller {name!r} but {MARKER} has no record of it")
        c = load_controller(path)
        m = c.stats["meta"]
        for k in ("tau", "eta", "omega", "epsilon"):
            want = design["tau"] if k == "tau" else p[k]
            if not isinstance(m.get(k), (int, float)) or float(m[k]) != float(want):
                raise IntegrityError(f"{path}: records {k} = {m.get(k)} but report.json has {want} for {name!r}")
        if m.get("coupling") != design["coupling"]:
            raise IntegrityError(f"{path}: records coupling {m.get('coupling')!r}, report.json {design['coupling']!r}")
        ctrls[name] = c
    net = _load_recorded_model(meta)
    if net.content_key() != meta.get("model_key"):
        raise HashMismatch(f"{out}: model {meta['model']!r} has changed since this output was written (its content "
                           "key differs) — rerun `dbsynth run`")
    dt = time.perf_counter() - t0
    summary = (f"integrity: {len(man['files'])} files and {sum(len(c.arrays()) for c in ctrls.values())} arrays of "
               f"{len(ctrls)} controllers match their sha256; model and design keys match ({dt:.2f} s)")
    return summary, rep, ctrls


def _load_recorded_model(meta: dict):
    """The model a saved output names, found as it was found when the output was written: relative
    model files and modules resolve against the directory ``dbsynth run`` was started in."""
    model, cwd = meta["model"], meta.get("model_cwd")
    if cwd:
        mod, _, fn = model.partition(":")
        if mod.endswith(".py") and not os.path.isabs(mod):
            model = f"{os.path.join(cwd, mod)}:{fn}"
        if cwd not in sys.path:
            sys.path.insert(0, cwd)
    return load_model(model, meta["pairs"])


def _verify_rebuild(out: Path, rep: dict, ctrls: dict, runs: int, seed: int, progress=None):
    import numpy as np

    from abstraction.closedloop import simulate, synthesize_network
    from designer.certify import CertifyOptions, certify
    from designer.conditions import eta_bound
    from designer.tuning import Design, _groups

    meta, d = rep["meta"], rep["design"]
    net = _load_recorded_model(meta)
    if progress:
        progress("certify", 0, 1)
    cert = certify(net, options=CertifyOptions(relation=meta.get("relation", "auto")))
    groups = _groups(cert)
    par = d["subsystems"]
    rows = {int(groups[net.index(n)]): n for n in par}
    eps = np.array([par[rows[int(g)]]["epsilon"] for g in groups])
    om = np.array([par[rows[int(g)]]["omega"] for g in groups])
    eta = np.array([par[rows[int(g)]]["eta"] for g in groups])
    eb = eta_bound(cert.arrays(), net.names, net.edges(), tau=d["tau"], epsilon=eps, omega=om, coupling=d["coupling"])
    if np.any(eta > eb.eta):
        raise CliError(f"{out}: the saved η exceed the Cor. 1 bound of the current model — rerun `dbsynth run`")
    sizes = {n: {"pairs": 0} for n in net.names}
    design = Design(tuple(net.names), float(d["tau"]), eps, om, eta, eb.eta, groups, cert,
                    {n: "" for n in net.names}, sizes, [], d["coupling"], {})
    loaded = synthesize_network(net, design, controllers=ctrls, progress=progress)
    if runs is None:
        runs = meta.get("runs")   # as many closed-loop runs as the recorded run had
    # lock-step processes on this machine's cores: the closed loop's result does not depend on their count
    return simulate(loaded, seed=seed, processes=os.cpu_count() or 1, progress=progress,
                    **({} if runs is None else {"runs": int(runs)}))


cache_app = typer.Typer(add_completion=False, no_args_is_help=True, help="Inspect or empty the result cache.")
app.add_typer(cache_app, name="cache")
_CACHE_DIR = typer.Option(None, "--cache", help="cache directory (default $DBSYNTH_CACHE_DIR or "
                          "~/.cache/dbsynth/results)")


def _cache_at(cache: Path | None):
    from .cache import ResultCache

    rc = ResultCache(cache)
    if rc.root.exists() and not rc.root.is_dir():
        raise CliError(f"--cache {rc.root}: is a file, not a cache directory")
    return rc


@cache_app.command("info")
@_guard
def cache_info_cmd(cache: Optional[Path] = _CACHE_DIR) -> None:
    """Where the cache is, how many entries (one per distinct subsystem result) and how many bytes."""
    info = _cache_at(cache).info()
    typer.echo(f"cache {info['root']}: {info['entries']} entries, {info['bytes'] / 2**20:.1f} MiB")


@cache_app.command("clear")
@_guard
def cache_clear_cmd(cache: Optional[Path] = _CACHE_DIR) -> None:
    """Remove every entry of the cache."""
    rc = _cache_at(cache)
    n = rc.clear()
    typer.echo(f"cache {rc.root}: removed {n} entries")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dbsynth")
    except PackageNotFoundError:
        return "unknown (not installed)"


# the supervisor (why: abstraction._launch) and the rules for when it runs
from ._launch import _SUPERVISED, _needs_supervisor, _supervise, normalize_argv  # noqa: E402

_SAID: dict = {}   # whether the interrupted line was printed (by the command wrapper)


_SIGNALS: dict = {"raised": None, "delivered": False, "over": False}   # the supervised child's interrupt


def _interrupt_once() -> None:
    """In a supervised child: the first SIGUSR1 (the supervisor's SIGINT) or SIGINT raises
    KeyboardInterrupt, the first SIGTERM or SIGHUP :class:`abstraction.outdir.Interrupted`; later ones,
    and any once the command is over, do nothing.

    Why a handler that returns rather than ``SIG_IGN``: a terminal's Ctrl-C reaches this process twice
    (its own SIGINT, and the supervisor's SIGUSR1).  When the second had already arrived at the C level
    as the first one's handler switched both to ``SIG_IGN``, Python raised ``OSError: Signal 10 ignored
    due to race condition`` from wherever it was — a traceback on the user's terminal, mid-cleanup.
    Why :func:`_interrupt_pending`: an exception raised while a finalizer runs (``weakref.finalize``,
    ``__del__``) is printed and dropped; the interrupt was then lost and the run went on to exit 0.
    """
    import signal

    _SIGNALS.update(raised=None, delivered=False, over=False)

    def handler(signum, _frame):
        if _SIGNALS["over"] or _SIGNALS["raised"] is not None or _SIGNALS["delivered"]:
            return
        _SIGNALS["raised"] = signum
        _raise_for(signum)

    handler.raises_interrupted = True   # abstraction.outdir keeps it while it stages the output
    for sig in (signal.SIGINT, signal.SIGUSR1, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


def _interrupt_pending() -> None:
    """Raise again an interrupt that the handler raised but nobody received (it landed in a finalizer,
    which drops exceptions): called at every progress report, so the run still stops."""
    signum = _SIGNALS["raised"]
    if signum is None or _SIGNALS["delivered"] or _SIGNALS["over"]:
        return
    _SIGNALS["delivered"] = True   # once: this raise reaches the command's guard like any other
    _raise_for(signum)


def _raise_for(signum: int) -> None:
    """The exception a signal becomes: KeyboardInterrupt for SIGINT and SIGUSR1 (the supervisor's
    SIGINT), :class:`abstraction.outdir.Interrupted` for SIGTERM and SIGHUP."""
    import signal

    from .outdir import Interrupted

    if signum in (signal.SIGINT, signal.SIGUSR1):
        raise KeyboardInterrupt
    raise Interrupted(signum)


def _silence(stream) -> None:
    """Point ``stream``'s file descriptor at /dev/null: its reader is gone (a closed pipe), and every
    later write, and the flush at exit, must not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):   # not a real file (a test's capture): nothing to redirect
        pass


def main() -> None:  # the CLI (the console script is abstraction._launch.main, which calls this)
    """``dbsynth``; ``dbsynth MODEL [...]`` means ``dbsynth run MODEL [...]``.  Usage errors are one line too."""
    from typer._click.exceptions import ClickException

    from .outdir import Interrupted

    argv = normalize_argv(sys.argv[1:])
    if argv[0] in ("--version", "-V"):
        typer.echo(f"dbsynth {_version()}")
        sys.exit(0)
    if _needs_supervisor(argv):
        sys.exit(_supervise(argv))
    if os.environ.get(_SUPERVISED) == "1":
        _interrupt_once()
    try:
        rc = app(args=argv, prog_name="dbsynth", standalone_mode=False)
    except ClickException as exc:
        typer.echo(f"error: {exc.format_message().strip().splitlines()[0]} (see `dbsynth {argv[0]} --help`)",
                   err=True)
        rc = 2
    except KeyboardInterrupt:   # after the command's guard (its end, typer's own code): say what is there
        typer.echo(f"error: interrupted (SIGINT); {_what_was_written()}", err=True)
        rc = 130
    except Interrupted as exc:
        typer.echo(f"error: {_interrupted_line(exc)}; {_what_was_written()}", err=True)
        rc = 128 + exc.signum
    else:
        if rc == 130 and not _SAID.get("interrupted"):
            # typer turns a KeyboardInterrupt while it parses the arguments into a silent Exit(130)
            typer.echo(f"error: interrupted (SIGINT); {_what_was_written()}", err=True)
    if os.environ.get(_SUPERVISED) == "1":
        # the command is over (its output in place, its line said): a signal during the exit (the
        # atexit handlers) does nothing (_interrupt_once's handler), rather than SIGUSR1's default
        # action killing this process and the supervisor reporting "nothing was written"
        _SIGNALS["over"] = True
        _leave(rc if isinstance(rc, int) else 0)
    sys.exit(rc if isinstance(rc, int) else 0)


def _leave(rc: int) -> None:
    """End the supervised child once its command is over (its output in place, its line said).

    Why not ``sys.exit``: the interpreter's own shutdown then frees every object one by one and tears
    down every module — the abstractions, the controllers, the closed loop's traces.  From the summary
    line to the exit that took 0.55–0.73 s of a 16-subsystem ``--workers 2`` run (20 s in all), and
    0.13–0.17 s this way.  This process is the supervisor's own child (:mod:`abstraction._launch`), so
    none of that teardown is visible outside it.  What a normal exit does that matters still happens,
    in the interpreter's order (``Py_FinalizeEx``):

    1. non-daemon threads are waited for, and thread pools told to stop;
    2. the ``atexit`` handlers run (the Dask clusters' close, ``weakref.finalize``, logging's flush);
    3. Python's and C's output buffers are flushed;
    4. then ``os._exit(rc)``.

    Where this interpreter lacks the hooks for steps 1–2, it exits the normal way.
    """
    import atexit
    import threading

    wait_threads = getattr(threading, "_shutdown", None)   # what Py_FinalizeEx calls first
    run_atexit = getattr(atexit, "_run_exitfuncs", None)
    if wait_threads is None or run_atexit is None:   # pragma: no cover - another interpreter
        sys.exit(rc)
    wait_threads()
    run_atexit()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe: nothing more can be said on it
            pass
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)   # what CasADi or a solver printed through C's stdio
    except (OSError, AttributeError):   # pragma: no cover - no C library to ask
        pass
    os._exit(rc)


if __name__ == "__main__":
    main()
