"""Write a run's outputs into a directory: report.md, report.json, controllers (.npz), figures."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from designer.examples import CASCADE_MODEL as PAPER_MODEL
from designer.tuning import TAU_LOWER, TAU_UPPER

from .pipeline import RunResult, paper_hand_choice
from .summary import LARGE_NETWORK, sample_result, summary_figure, summary_markdown

__all__ = ["write_outputs", "design_markdown"]


def _specs_markdown(net, cl) -> list[str]:
    """Each subsystem's spec in its own notation (□, ◇, the formula) and, after a closed loop, what its
    monitor saw (recurrence visit counts, LTL acceptance, reach-and-stay at the end)."""
    from designer.spec import Reach, ReachAvoid, Safety, spec_notation

    checks = {} if cl is None else cl.stats.get("specs", {})
    margins = None if cl is None else cl.subsystem_margin
    rows = []
    if len(net) > LARGE_NETWORK:  # one row per distinct spec object, with its count, not 10⁵ rows
        by: dict[int, list[str]] = {}
        for name in net.names:
            by.setdefault(id(net.specs.get(name)), []).append(name)
        for members in by.values():
            sp = net.specs.get(members[0])
            who = ", ".join(members[:3]) + (f" … ({len(members)} subsystems)" if len(members) > 3 else "")
            rows.append(f"| {who} | {type(sp).__name__} | {spec_notation(sp)} | |")
    for name in (net.names if len(net) <= LARGE_NETWORK else ()):
        sp = net.specs.get(name)
        info = checks.get(name)
        seen = ""
        if info and info.get("kind") == "recurrence":
            seen = (f"visits per target: min {info['visits_min']}, mean {info['visits_mean']} in "
                    f"{info['horizon'] + 1} samples; longest gap {info['max_gap']} (bound {info['bound']})")
        elif info and info.get("kind") == "ltl":
            seen = (f"accepted {info['accepted']}/{info['runs']} runs; flloat's LTLf monitor disagrees on "
                    f"{info['monitor_disagreements']}")
        elif info and info.get("kind") == "buchi":   # a user's automaton (designer.spec.DBA)
            seen = (f"accepting visits per acceptance set: min {info['visits_min']}, mean {info['visits_mean']} in "
                    f"{info['horizon'] + 1} samples; longest gap {info['max_gap']} (bound {info['bound']}); region "
                    f"visits min {dict(zip(info['regions'], info['region_visits_min']))}")
        elif info and info.get("kind") == "parity":   # a user's parity automaton (designer.spec.DPA)
            seen = (f"closed cycles of the product path: {info['cycles_checked']} checked, {info['odd_cycles']} with "
                    f"an odd largest priority; memory mismatches {info['memory_mismatches']}")
        elif info and info.get("kind") == "reach-stay":
            seen = f"in R at the last sample: {info['in_R_at_end']} runs"
        elif cl is not None and isinstance(sp, (Safety, ReachAvoid, Reach)):   # from the loop's own arrays
            i = net.index(name)                                               # (network-indexed: (R, N), (N,))
            parts = []
            if isinstance(sp, (ReachAvoid, Reach)):
                rs = np.asarray(cl.reach_step)[:, i]
                hit = rs >= 0
                parts.append(f"target reached in {int(hit.sum())}/{rs.size} runs"
                             + (f", by sample {int(rs[hit].max())}" if hit.any() else ""))
            if margins is not None and not isinstance(sp, Reach):
                parts.append(f"smallest dense-time margin to the unsafe set {float(margins[i]):.3g}")
            seen = "; ".join(parts)
        rows.append(f"| {name} | {type(sp).__name__} | {spec_notation(sp)} | {seen} |")
    note = ("Regions of LTL and recurrence specs are visited at sampling instants; □B (and ReachStay's stay "
            "in R) hold in dense time through the inter-sample tubes.")
    return ["## Specifications", "", note, "", "| subsystem | type | spec | closed loop |", "|---|---|---|---|",
            *rows, ""]


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return str(o)
    return o


def design_markdown(res: RunResult, hc: dict | None) -> str:
    """Certificates, design and (for the paper's example only) its hand choice ``hc``
    (from :func:`paper_hand_choice`)."""
    cert, design = res.certification, res.design
    unit = design.time_unit
    sg = cert.smallgain
    growth = cert.growth_names
    over = (f" (over the certified subsystems; {', '.join(growth[:4])}{' …' if len(growth) > 4 else ''} "
            f"{'has' if len(growth) == 1 else 'have'} the growth-bound relation, which needs no small-gain term)"
            if growth else "")
    lines = ["## Certificates and sound bounds (∞-norm)", "", "```", cert.table(), "```", "",
             sg.status[:1].upper() + sg.status[1:] + over + ".", ""]
    if growth:  # say which relation each subsystem got, and why
        lines += ["## Relation per subsystem", "", "| subsystem | relation | why |", "|---|---|---|",
                  *[f"| {n} | {cert[n].relation} | {cert[n].reason} |" for n in cert.representatives().values()],
                  "", "Bisimulation: the paper's disturbance bisimulation (V(q, q̂) ≤ αε, Cor. 1). Growth: the "
                  "growth-bound (feedback-refinement) relation of SCOTS — the abstract state is the cell containing "
                  "the real state, the posts cover the whole cell and every neighbour signal in the neighbours' X′ "
                  "(robust coupling, no small-gain term); it has no ε.", ""]
    lines += ["## Design (automatic tuning)", "", "```", design.table(), "```", "", design.status, ""]
    alt = design.stats.get("alternatives", {})
    if alt:
        lines.append("Predicted total transitions per coupling mode: " + ", ".join(
            f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: infeasible ({v})" for k, v in alt.items()))
        lines.append("")
    st = design.stats
    if st.get("tau_range"):
        lo, hi = st["tau_range"]
        ts = st.get("time_scale") or {}
        how = (f"derived from the dynamics: [T/{1 / TAU_LOWER:g}, T/{1 / TAU_UPPER:g}] with T = {ts['T']:.4g} "
               f"{unit} ({ts['by']} of {ts['subsystem']})" if st.get("tau_range_source") == "derived" and ts
               else "given")
        if st.get("tau_cap") is not None:
            how += f"; upper end lowered to tau_cap = {st['tau_cap']:.4g} {unit} (the retries below)"
        lines += [f"τ scanned over [{lo:.4g}, {hi:.4g}] {unit}, {how}.", ""]
    if hc is None:
        return "\n".join(lines)
    lines += ["## The paper's hand choice under the same sound bounds", "",
              f"τ = {hc['tau']} {unit}, ω = {hc['omega']}, ε = {hc['epsilon']} (Sec. VIII):", ""]
    for mode in ("grid", "robust"):
        h = hc[mode]
        if not h["feasible_eta"]:
            lines.append(f"- {mode} coupling: Cor. 1 gives η ≤ 0 for some subsystem — infeasible.")
        else:
            lines.append(f"- {mode} coupling: {h['total_states']} states over the distinct subsystems "
                         f"({h['ratio_vs_tuned']:.2f}× the tuned design's {hc['tuned_states']}); "
                         f"the ε-deflated targets are {'non-empty' if h['target_survives'] else 'EMPTY'}.")
    lines.append("")
    return "\n".join(lines)


_DESIGN_BARS = 24  # distinct subsystems drawn in design.png beyond which the largest are drawn


class _DesignSample:
    """A :class:`designer.tuning.Design` seen through its ``k`` largest predicted abstractions (by pairs):
    what ``plotting.design_sizes`` draws for a network of many distinct subsystems; every other attribute
    (the τ scan, ε, η, ω arrays, names) is the design's own."""

    def __init__(self, design, k: int) -> None:
        rows = list(design.distinct_rows())
        pairs = [float(design.sizes[design.names[i]].get("pairs", 0)) for i in rows]
        keep = sorted(np.argsort(pairs, kind="stable")[::-1][:k].tolist())
        self._design, self._rows = design, [rows[j] for j in keep]

    def distinct_rows(self):
        return list(self._rows)

    def __getattr__(self, name):
        return getattr(self._design, name)


def _figure(figs: list, failed: list, fn, path: Path, caption: str, kw: dict) -> None:
    """Draw one figure; a plotting failure is recorded (and reported), never fatal — the work is done."""
    from . import plotting  # matplotlib only here, never in the algorithm modules

    try:
        (fn if callable(fn) else getattr(plotting, fn))(path=path, **kw)
        figs.append((path.name, caption))
    except Exception as exc:  # noqa: BLE001 - any plotting bug must not cost the user the report
        import traceback

        failed.append((path.name, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                       traceback.format_exc()))
        path.unlink(missing_ok=True)


def _draw(jobs: list[tuple], processes: int, meanwhile: Callable[[], None] | None = None) -> tuple[list, list]:
    """Draw the figure ``jobs`` (``_figure``'s arguments after ``figs, failed``); returns ``(figs,
    failed)`` in job order whatever order they finish in.  ``meanwhile()`` runs in this process once,
    while the first children draw (before the figures when they are drawn here): the report's other
    files are written beside the figures, not before them (the controllers' archives, 0.7 s of a
    16-subsystem run, took this process while the other core waited).

    With ``processes > 1`` (and ``os.fork``), each figure is drawn in a forked child, ``processes`` at
    a time: matplotlib's layout and rendering hold the GIL (Fig. 5 of 16 subsystems: ≈ 2.3 s, the
    three figures ≈ 3.6 s of a 25 s run), and a fork shares the results copy-on-write — pickling them
    to a worker would copy every trace.  A child writes its PNG and a small pickle of its outcome to a
    private file; it ends with ``os._exit`` (no atexit handler of this process runs twice)
    and dies with this process (``PR_SET_PDEATHSIG``).  A child that ends without an outcome is
    reported as a figure that could not be drawn, like any plotting failure.  The outcome files live in
    the figures' own directory (the run's staging directory) and are removed as they are read."""
    import os

    from . import plotting  # noqa: F401 - imported once here, not in every child

    if processes <= 1 or len(jobs) < 2 or not hasattr(os, "fork"):   # in this process, in order
        if meanwhile is not None:
            meanwhile()
        figs, failed = [], []
        for job in jobs:
            _figure(figs, failed, *job)
        return figs, failed
    import pickle
    import signal
    import tempfile

    from ._lockstep import before_fork, child_setup

    outcome: dict[int, tuple] = {}
    running: dict[int, tuple[int, str]] = {}  # pid → (job index, outcome file)
    # the longest first (Fig. 5 takes as long as the others together), so that the others fill the
    # remaining processes meanwhile
    todo = sorted(range(len(jobs)), key=lambda k: jobs[k][0] != "all_trajectories")
    before_fork()
    try:
        while todo or running:
            while todo and len(running) < processes:
                k = todo.pop(0)
                # beside the figure, in the run's staging directory: a run killed outright (kill -9 of
                # the working process) has its staging removed by the supervisor, outcome files with it
                fd, tmp = tempfile.mkstemp(prefix=".figure-", suffix=".pickle", dir=Path(jobs[k][1]).parent)
                os.close(fd)
                pid = os.fork()
                if pid == 0:  # the child: draw, record, leave without running this process's exit code
                    code = 1
                    try:
                        child_setup()   # dies with us, leaves interrupts to us, no warnings on our terminal
                        figs, failed = [], []
                        _figure(figs, failed, *jobs[k])
                        with open(tmp, "wb") as fh:
                            pickle.dump((figs, failed), fh)
                        code = 0
                    finally:
                        os._exit(code)
                running[pid] = (k, tmp)
            if meanwhile is not None:   # once, with the first children drawing
                meanwhile()
                meanwhile = None
            pid, status = _reap(running)
            k, tmp = running.pop(pid)
            try:
                with open(tmp, "rb") as fh:
                    outcome[k] = pickle.load(fh)
            except (OSError, EOFError, pickle.UnpicklingError):
                path = jobs[k][1]
                Path(path).unlink(missing_ok=True)
                how = (f"was killed by {signal.Signals(os.WTERMSIG(status)).name}" if os.WIFSIGNALED(status)
                       else f"exited with code {os.WEXITSTATUS(status)}")
                outcome[k] = ([], [(path.name, f"its drawing process {how}", "")])
            finally:
                os.unlink(tmp)
    finally:
        for pid, (_, tmp) in running.items():  # interrupted: nothing of ours keeps running
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except OSError:
                pass
            Path(tmp).unlink(missing_ok=True)
    figs, failed = [], []
    for k in range(len(jobs)):
        figs += outcome[k][0]
        failed += outcome[k][1]
    return figs, failed


def _reap(running: dict) -> tuple[int, int]:
    """The first of our children (``running``'s pids) to end, and its wait status.  Polled per pid, not
    ``os.wait()``: that could reap a child this process started elsewhere (multiprocessing's)."""
    import os
    import time

    while True:
        for pid in running:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                return pid, status
        time.sleep(0.01)


def write_outputs(res: RunResult, out: Path, *, meta: dict, processes: int = 1) -> list[tuple[str, str, str]]:
    """Everything goes to ``out`` (the caller makes it atomic by writing into a fresh directory).

    Returns the figures that could not be drawn as ``(file, one-line reason, traceback)``; the report
    lists them instead of the figure.  ``processes``: figures drawn at once (:func:`_draw`).
    """

    import time

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    ctrls = res.controllers
    net = res.certification.network
    # the paper's hand choice (Sec. VIII) only means something for the paper's own example
    hc = (paper_hand_choice(res.certification, res.design)
          if str(meta.get("model", "")).startswith(PAPER_MODEL) else None)
    rows = []
    if ctrls is not None:
        (out / "controllers").mkdir(exist_ok=True)

    saving = [0.0]

    def save_controllers() -> None:   # while the figures are drawn (:func:`_draw`)
        t0 = time.perf_counter()
        for loc in ctrls.distinct if ctrls is not None else ():
            i = ctrls.network.index(loc.name)
            loc.controller.save(out / "controllers" / f"{loc.name}.npz", system=loc.name, tau=res.design.tau,
                                eta=float(res.design.eta[i]), omega=float(res.design.omega[i]),
                                epsilon=loc.epsilon, coupling=res.design.coupling)
        saving[0] = time.perf_counter() - t0

    for loc in ctrls.distinct if ctrls is not None else ():
        st = loc.stats
        rows.append(f"| {loc.name} | {loc.relation} "
                    f"| {st['states']} | {st['inputs']} | {st['pairs']:.3g} | {st['transitions']:.3g} | "
                    f"{st['allowed_fraction']:.2f} | {st['domain']} | {st['invariant']} | {st['abstraction_s']:.2f} | "
                    f"{st['intersample_s']:.2f} | {st['synthesis_s']:.2f} |")
    md = [f"# dbsynth report — {meta.get('model', 'model')}", "",
          f"{len(net)} subsystems, {sum(s.n for s in net.systems)} states.", "",
          design_markdown(res, hc)]
    md += _specs_markdown(net, res.closed_loop)
    if ctrls is not None:
        md += ["## Abstractions and controllers (one per distinct subsystem)", "",
               "| subsystem | relation | states | inputs | pairs | transitions | tube-allowed | domain | invariant | "
               "abstraction s | tube s | synthesis s |", "|---|---|---|---|---|---|---|---|---|---|---|---|", *rows, "",
               ctrls.status + " (the times of a cache hit are those of the run that computed it)", ""]
    cl = res.closed_loop
    jobs: list[tuple] = []   # the figures, drawn together below
    summary = None
    if cl is not None:
        md += ["## Closed-loop verification", "", cl.status, ""]
        rs = cl.reach_step
        if (rs >= 0).any():
            tau, unit = res.design.tau, res.design.time_unit
            md.append(f"Reach times: mean {rs[rs >= 0].mean() * tau:.3g} {unit}, max {rs.max() * tau:.3g} {unit} "
                      f"(τ = {tau:.4g} {unit}).")
            md.append("")
        large = len(net) > LARGE_NETWORK
        if large:  # histograms and worst cases over every subsystem; the figures draw a sample
            lines, summary = summary_markdown(net, cl, res.design.tau, res.design.time_unit)
            md += lines
            jobs.append((summary_figure, out / "summary.png",
                         f"Per-subsystem reach times and margins ({len(net)} subsystems)",
                         dict(cl=cl, tau=res.design.tau, unit=res.design.time_unit)))
        drawn = sample_result(cl) if large else cl
        show = drawn.names[: min(len(drawn.names), 6)]
        jobs.append(("closed_loop", out / "fig4_closed_loop.png",
                     "Fig. 4: controller domains (grey), obstacle, target, continuous (red) and abstract (blue) "
                     "trajectories", dict(result=drawn, names=show)))
        jobs.append(("all_trajectories", out / "fig5_all_trajectories.png",
                     f"Fig. 5: all recorded trajectories ({len(drawn.names)} subsystems"
                     + (f", a sample of the {len(net)}" if large else "") + ")", dict(result=drawn)))
    distinct = res.design.distinct_rows()
    if len(distinct) > _DESIGN_BARS:  # 3 bars and a rotated label per distinct subsystem: 11 s at 300
        shown = _DesignSample(res.design, _DESIGN_BARS)
        caption = (f"Tuned parameters of the {_DESIGN_BARS} largest predicted abstractions (of {len(distinct)} "
                   "distinct subsystems) and the τ scan of predicted abstraction size")
    else:
        shown, caption = res.design, "Tuned parameters and the τ scan of predicted abstraction size"
    jobs.append(("design_sizes", out / "design.png", caption, dict(design=shown)))
    figs, failed = _draw(jobs, processes, meanwhile=save_controllers)
    md += ["## Figures", ""] + [f"![{c}]({f})  \n{c}" for f, c in figs]
    md += [f"- {f} could not be drawn ({why}) — a bug in dbsynth's plotting; the results above are unaffected"
           for f, why, _ in failed]
    md += ["", "## Log", ""]
    res.times.update(stage_times(res))
    t_now = time.perf_counter()
    # report_s: the markdown text, the figures and the controllers' .npz (written while the figures are
    # drawn), wall time; writing_s: the .npz alone, inside report_s; report.md/report.json themselves
    # are written after this measure
    res.times["report_s"] = t_now - t_start
    res.times["writing_s"] = saving[0]
    times = ", ".join(f"{k} {v:.2f} s" for k, v in res.times.items())
    if cl is not None and cl.stats.get("processes", 1) > 1:   # where the closed loop ran (not its result)
        times += f" (closed loop in {cl.stats['processes']} lock-step processes)"
    if cl is not None and cl.stats.get("processes_lost"):
        times += " (a lock-step process was lost: the closed loop ran again in one process)"
    # a user read design_s as certification and tuning alone: it is everything up to the closed loop
    legend = ("design_s is everything before the closed loop (certification, small gain, tuning, the "
              "abstractions, synthesis and, where the tasks run it, the static check — every retry included); "
              "total_s = design_s + simulate_s; the stages after total_s are its parts, report_s comes after")
    md += [f"- {line}" for line in res.log] + ["", "Times: " + times, "", legend]
    (out / "report.md").write_text("\n".join(md) + "\n")
    report = {"meta": meta, "certification": res.certification.to_dict(), "design": res.design.to_dict(),
              "paper_hand_choice": hc,
              "abstractions": None if ctrls is None else {loc.name: loc.stats for loc in ctrls.distinct},
              "closed_loop": None if cl is None else cl.to_dict(), "log": res.log, "times": res.times}
    if summary is not None:
        report["summary"] = summary
    (out / "report.json").write_text(json.dumps(_jsonable(report), indent=1))
    return failed


def stage_times(res: RunResult) -> dict[str, float]:
    """Seconds per stage from the results' own timers: certification (SDPs and bounds), the small-gain
    test, tuning, synthesis (abstractions and games), the closed-loop simulation and the static check.
    The synthesis tasks run the static check of their own subsystem (so that the cache keeps it): on the
    serial executor its seconds are moved from ``synthesis_s`` to ``static_check_s`` (stages in series);
    on Dask they are ``static_check_in_tasks_s``, summed over tasks and spent inside ``synthesis_s``'s
    wall time.  A cache hit checks nothing again.  A stage that did not run is left out."""
    t: dict[str, float] = {}
    cs = res.certification.stats
    t["certify_s"] = float(cs.get("seconds", 0.0)) - float(cs.get("smallgain_seconds", 0.0))
    if "smallgain_seconds" in cs:
        t["small_gain_s"] = float(cs["smallgain_seconds"])
    if "seconds" in res.design.stats:
        t["tune_s"] = float(res.design.stats["seconds"])
    ran: list[float] = []
    serial = False
    if res.controllers is not None and "seconds" in res.controllers.stats:
        ran = [loc.stats["check_s"] for loc in res.controllers.distinct if "check_s" in loc.stats]
        serial = res.controllers.stats.get("executor", "serial") == "serial"
        t["synthesis_s"] = float(res.controllers.stats["seconds"]) - (float(sum(ran)) if serial else 0.0)
    cl = res.closed_loop
    if cl is not None:
        static = float(cl.stats.get("static_s") or 0.0)
        t["simulation_s"] = float(cl.stats["seconds"]) - static
        if serial or not ran or len(ran) < len(res.controllers.distinct):
            t["static_check_s"] = static + (float(sum(ran)) if serial else 0.0)
    if ran and not serial:   # run by the Dask tasks beside the synthesis: their seconds summed (inside synthesis_s)
        t["static_check_in_tasks_s"] = float(sum(ran))
    return t
