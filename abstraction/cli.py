"""``dbsynth`` command line: ``run`` (the whole job), ``design`` (stop after tuning), ``verify``.

Errors print one line naming the cause and exit with code 2; outputs are written into a fresh
temporary directory beside ``--out`` and moved into place only when everything succeeded, so a failed
run leaves nothing half-written.
"""

from __future__ import annotations

import importlib
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

app = typer.Typer(add_completion=False, no_args_is_help=False,
                  help="Compositional abstraction-based controller synthesis with certificates (dbsynth).")

DEFAULT_MODEL = "designer.examples:cascade"


class UserError(Exception):
    """A problem with the user's input, reported as one line."""


def load_model(spec: str | None, pairs: int | None):
    """Import ``package.module:function`` and call it (with ``N=pairs`` when given)."""
    spec = spec or DEFAULT_MODEL
    if ":" not in spec:
        raise UserError(f"MODEL must look like package.module:function, got {spec!r}")
    mod_name, fn_name = spec.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise UserError(f"MODEL {spec!r}: cannot import module {mod_name!r} ({exc})") from None
    fn = getattr(mod, fn_name, None)
    if fn is None:
        raise UserError(f"MODEL {spec!r}: module {mod_name!r} has no function {fn_name!r}")
    from designer.model import Network

    try:
        net = fn(pairs) if pairs is not None else (fn(3) if spec == DEFAULT_MODEL else fn())
    except TypeError as exc:
        raise UserError(f"MODEL {spec!r}: could not call it{' with --pairs' if pairs else ''} ({exc})") from None
    if not isinstance(net, Network):
        raise UserError(f"MODEL {spec!r} returned {type(net).__name__}, expected designer.Network")
    return net


def _progress():
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    p = Progress(TextColumn("{task.description:<42}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                 TimeRemainingColumn(), transient=True, console=Console(stderr=True))
    tasks: dict[str, int] = {}

    def cb(stage: str, k: int, n: int) -> None:
        key = stage.split(" ")[0]
        if key not in tasks:
            tasks[key] = p.add_task(stage, total=n)
        p.update(tasks[key], description=stage, completed=k + 1, total=n)

    return p, cb


def _fail(exc: BaseException) -> None:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=2)


def _known_errors():
    from abstraction.grid import SizeError
    from abstraction.spec import EmptySpecError
    from abstraction.synthesis import HashMismatch
    from designer.lyapunov import CertificateNotFound
    from designer.model import ModelError
    from designer.tuning import DesignInfeasible

    return (UserError, ModelError, CertificateNotFound, DesignInfeasible, EmptySpecError, SizeError, HashMismatch,
            ValueError, FileNotFoundError)


def _atomic_out(out: Path):
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent)), out


def _commit(tmp: Path, out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)


def _run(model, pairs, out, runs, seed, max_inputs, stop_after: str, retries: int = 5):
    from abstraction.pipeline import RunOptions, run
    from abstraction.report import write_outputs
    from designer.tuning import TuningOptions

    t0 = time.perf_counter()
    net = load_model(model, pairs)
    opts = RunOptions(runs=runs, seed=seed, retries=retries,
                      tuning=TuningOptions(tau_range=(0.02, 0.25), max_inputs=max_inputs))
    tmp, final = _atomic_out(out)
    try:
        prog, cb = _progress()
        with prog:
            res = run(net, options=opts, progress=cb, stop_after=stop_after)
        meta = {"model": model or DEFAULT_MODEL, "pairs": pairs, "runs": runs, "seed": seed, "max_inputs": max_inputs,
                "command": "run" if stop_after == "verify" else "design", "seconds": time.perf_counter() - t0}
        write_outputs(res, tmp, meta=meta)
        _commit(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return res, final


@app.command("run")
def run_cmd(model: Optional[str] = typer.Argument(None, help="package.module:function returning a Network "
                                                   "with specs (default: the paper's cascade)"),
            pairs: Optional[int] = typer.Option(None, "--pairs", "-N",
                                                help="number of pairs for the cascade (default 3)"),
            out: Path = typer.Option(Path("dbsynth_out"), "--out", "-o", help="output directory"),
            runs: int = typer.Option(5, help="random initial states per subsystem"),
            seed: int = typer.Option(0, help="random seed of the initial states"),
            max_inputs: int = typer.Option(101, help="cap on input grid points per input axis"),
            retries: int = typer.Option(5, help="re-tunings with a smaller τ when a winning domain is too small"),
            ) -> None:
    """Certify, tune, abstract, synthesize, simulate and verify; write the report."""
    try:
        res, final = _run(model, pairs, out, runs, seed, max_inputs, "verify", retries=retries)
    except _known_errors() as exc:
        _fail(exc)
    cl = res.closed_loop
    typer.echo(res.certification.table())
    sg = res.certification.smallgain
    typer.echo(f"{sg.status}; s = {np.round(sg.s, 4).tolist() if sg.s is not None and sg.s.size <= 12 else '…'}")
    typer.echo(res.design.table())
    typer.echo(res.design.status)
    typer.echo(cl.status)
    typer.echo(f"report: {final / 'report.md'}  ({res.times['total_s']:.1f} s)")
    if not cl.ok:
        raise typer.Exit(code=1)


@app.command("design")
def design_cmd(model: Optional[str] = typer.Argument(None), pairs: Optional[int] = typer.Option(None, "--pairs", "-N"),
               out: Path = typer.Option(Path("dbsynth_out"), "--out", "-o"),
               max_inputs: int = typer.Option(101)) -> None:
    """Certify and tune only: the Design (τ, ε, ω, η, predicted sizes) and its report; nothing is built.

    `run` may still lower τ afterwards, when a winning domain comes out too small.
    """
    try:
        res, final = _run(model, pairs, out, 1, 0, max_inputs, "tune")
    except _known_errors() as exc:
        _fail(exc)
    typer.echo(res.certification.table())
    typer.echo(res.design.table())
    typer.echo(res.design.status)
    typer.echo(f"report: {final / 'report.md'}")


@app.command("verify")
def verify_cmd(out: Path = typer.Argument(..., help="directory written by `dbsynth run`"),
               runs: int = typer.Option(5), seed: int = typer.Option(1)) -> None:
    """Re-simulate the network with the saved controllers (refused if model or design changed)."""
    try:
        res = _verify(out, runs, seed)
    except _known_errors() as exc:
        _fail(exc)
    typer.echo(res.status)
    if not res.ok:
        raise typer.Exit(code=1)


def _verify(out: Path, runs: int, seed: int):
    import numpy as np

    from abstraction.closedloop import simulate, synthesize_network
    from abstraction.synthesis import load_controller
    from designer.certify import certify
    from designer.conditions import eta_bound
    from designer.tuning import Design, _groups

    rep_path = out / "report.json"
    if not rep_path.exists():
        raise UserError(f"{out}: no report.json — run `dbsynth run --out {out}` first")
    rep = json.loads(rep_path.read_text())
    meta = rep["meta"]
    net = load_model(meta["model"], meta["pairs"])
    cert = certify(net)
    groups = _groups(cert)
    d = rep["design"]
    par = d["subsystems"]
    rows = {int(groups[net.index(n)]): n for n in par}
    eps = np.array([par[rows[int(g)]]["epsilon"] for g in groups])
    om = np.array([par[rows[int(g)]]["omega"] for g in groups])
    eta = np.array([par[rows[int(g)]]["eta"] for g in groups])
    eb = eta_bound(cert.arrays(), net.names, net.edges(), tau=d["tau"], epsilon=eps, omega=om, coupling=d["coupling"])
    if np.any(eta > eb.eta):
        raise UserError(f"{out}: the saved η exceed the Cor. 1 bound of the current model — rerun `dbsynth run`")
    sizes = {n: {"pairs": 0} for n in net.names}
    design = Design(tuple(net.names), float(d["tau"]), eps, om, eta, eb.eta, groups, cert,
                    {n: "" for n in net.names}, sizes, [], d["coupling"], {})
    ctrls = {}
    for n in par:
        path = out / "controllers" / f"{n}.npz"
        if not path.exists():
            raise UserError(f"{out}: missing controller {path.name}")
        ctrls[n] = load_controller(path)
    loaded = synthesize_network(net, design, controllers=ctrls)
    return simulate(loaded, runs=runs, seed=seed)


def main() -> None:  # console-script entry point
    if len(sys.argv) == 1 or sys.argv[1] not in {"run", "design", "verify", "--help", "-h"}:
        sys.argv.insert(1, "run")  # `dbsynth [MODEL] [--pairs N]` means `dbsynth run ...`
    app()


if __name__ == "__main__":
    main()
