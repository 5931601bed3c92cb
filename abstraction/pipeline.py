"""The whole job: certify → tune → abstract + synthesize → simulate and verify (what ``dbsynth run`` does).

Tuning sees the paper's conditions but not the dynamics of the spec (whether the deflated target can
be reached and the safe set kept at that τ); so the pipeline closes the loop: when a distinct
subsystem's winning domain covers less than ``min_domain_fraction`` of its abstract safe set, τ's
upper limit is lowered (×``tau_shrink``) and the design is tuned again; when a deflated set comes out
empty, the share of the target's inradius that ε may use is lowered.  Every retry is logged.

τ's range is by default derived from the dynamics (``TuningOptions.tau_range=None``:
``[T/200, T/2]``, :mod:`designer.tuning`), so the same loop works for a model in minutes or in
microseconds; the retry starts from the range the first tuning scanned (``design.stats['tau_range']``)
and lowers its upper end through ``TuningOptions.tau_cap``, which keeps the lower end and is not
mistaken for a range that should be widened.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from designer.certify import Certification, CertifyOptions, certify, demote_to_growth
from designer.conditions import eta_bound
from designer.errors import UserError
from designer.model import Network
from designer.spec import BoxSet, ReachAvoid, SpecError
from designer.tuning import Design, DesignInfeasible, DesignTooLarge, TuningOptions, tune

from .closedloop import ClosedLoopResult, EmptyDomain, NetworkControllers, domain_fraction, simulate, synthesize_network
from .grid import SizeError
from .memory import check_budget, plan_memory
from .spec import EmptySpecError

__all__ = ["RunOptions", "RunResult", "check_specs", "design_network", "run", "paper_hand_choice"]

Progress = Callable[[str, int, int], None]  # (stage, done − 1, total); total 0: a one-off message
_DIAGNOSED = 8   # distinct subsystems whose too-small domain is diagnosed in full in a retry's log line
_LISTED = 40     # further ones named (with their fraction) before the line says how many are not shown


@dataclass(frozen=True)
class RunOptions:
    """Options of :func:`run`; ``tuning`` is passed to :func:`designer.tune` (τ's range derived from the
    dynamics unless ``tuning.tau_range`` is given)."""

    certify: CertifyOptions = field(default_factory=CertifyOptions)
    tuning: TuningOptions = field(default_factory=TuningOptions)
    runs: int = 120  # ≥ 100 closed-loop runs, adversarial starts mixed in (abstraction.closedloop.simulate)
    seed: int = 0
    substeps: int = 20
    min_domain_fraction: float = 0.2
    retries: int = 5
    tau_shrink: float = 0.6
    memory_budget: int = 12 << 30
    # where the per-subsystem abstraction + synthesis tasks run (abstraction.executor): None/'serial',
    # 'auto', a worker count (LocalCluster), a scheduler address, or a distributed.Client
    executor: int | str | None = None
    # result cache directory (abstraction.cache.ResultCache); None: no cache
    cache: str | None = None

    def __post_init__(self) -> None:
        from .executor import check_executor

        check_executor(self.executor)
        if self.runs < 1:
            raise ValueError(f"RunOptions.runs must be >= 1, got {self.runs}")
        if not 0 <= self.min_domain_fraction < 1:
            raise ValueError(f"RunOptions.min_domain_fraction must be in [0, 1), got {self.min_domain_fraction}")
        if not 0 < self.tau_shrink < 1:
            raise ValueError(f"RunOptions.tau_shrink must be in (0, 1), got {self.tau_shrink}")


@dataclass(frozen=True, eq=False)
class RunResult:
    """What :func:`run` produced; ``controllers``/``closed_loop`` are None when it stopped earlier."""

    certification: Certification
    design: Design
    controllers: NetworkControllers | None
    closed_loop: ClosedLoopResult | None
    log: list[str]
    times: dict


def _note(log: list[str], progress: Progress | None, msg: str) -> None:
    """A log line that is also shown as it happens (``progress(msg, 0, 0)``: a message, not a count)."""
    log.append(msg)
    if progress:
        progress(msg, 0, 0)


def check_specs(network: Network) -> None:
    """Every subsystem needs a spec the pipeline can synthesize for (any of
    :data:`abstraction.specs.SPEC_TYPES`, mixed freely); refuse before any work otherwise."""
    from .specs import SPEC_TYPES, check_spec

    missing = [n for n in network.names if not isinstance(network.specs.get(n), SPEC_TYPES)]
    if missing and not network.specs:
        raise SpecError("the network has no specs at all — give network.specs[name] one of "
                        + ", ".join(t.__name__ for t in SPEC_TYPES) + " for every subsystem (e.g. Safety(safe=B) "
                        "for □B)")
    for n in missing:
        check_spec(n, network.specs.get(n))
    seen: set = set()
    for n in network.names:   # regions a run must enter need an interior point inside X'
        sp, X = network.specs[n], network[n].X
        key = (id(sp), X.lower.tobytes(), X.upper.tobytes())
        if key in seen:       # copies share their spec object and box: checked once
            continue
        seen.add(key)
        if hasattr(sp, "check_inside"):
            sp.check_inside(X.lower, X.upper, n)
        # the target must keep an interior inside the safe set ∩ X' whatever the design: say so before
        # certification and a cluster's start-up, not after (tuning found it, a user's trial)
        if hasattr(sp, "room") and not sp.room(X.lower, X.upper) > 0:
            raise SpecError(f"spec of {n!r}: what it must keep has no interior point (the ∞-inradius of the target "
                            f"∩ the safe set ∩ X' is 0 — for a safety spec, of the safe set ∩ X' — with X' = "
                            f"{BoxSet(X.lower, X.upper)!r}) — move the target into X' and the safe set, or enlarge "
                            "them")


def real_system_can_stay(sysm, spec, W, tau: float, inputs, *, samples: int = 256, seed: int = 0) -> tuple[int, int]:
    """A sampled test on the *real* system, independent of any abstraction: from how many of ``samples``
    points of R ∩ B ∩ X' does some input of the grid keep the trajectory in B ∩ X' for one period (RK4,
    32 sub-steps, w constant at the centre and the corners of W', all of them)?  Returns (found, tried).
    None found is evidence — not proof — that the spec is infeasible for the real system itself (the
    target lies where the dynamics cannot be held inside B), whatever the abstraction."""
    from designer.integrate import rk4
    from designer.spec import BoxSet

    rng = np.random.default_rng(seed)
    box = BoxSet(sysm.X.lower, sysm.X.upper)
    region = spec.safe & box
    goal = spec.target & region
    pts = sysm.X.sample(rng, 64 * samples)
    pts = pts[goal.contains(pts)][:samples]
    if pts.shape[0] == 0:
        return 0, 0
    U = inputs.points()
    k, M = pts.shape[0], U.shape[0]
    X = np.repeat(pts, M, axis=0)
    Us = np.tile(U, (k, 1))
    wpts = [np.zeros(0)] if W is None else [W.center, W.lower, W.upper]
    ok = np.ones(k * M, bool)
    for w in wpts:
        Ws = np.broadcast_to(w, (X.shape[0], w.size))

        def each(Y):
            ok[:] &= region.contains(Y)

        rk4(sysm.fn_batch, X, Us, Ws, tau, 32, each=each)
    return int(ok.reshape(k, M).any(1).sum()), k


def _post_widths(ab) -> np.ndarray | None:
    """``(n,)``: the mean width in cells, per axis, of the valid pairs' posts (None without one): the
    masked boxes only, widened to int32 (not the whole int16 arrays to int64 first)."""
    ok = ab.valid
    if not ok.any():
        return None
    return (ab.hi[ok].astype(np.int32) - ab.lo[ok] + 1).mean(0)


def _domain_state(loc) -> tuple[float, float]:
    """(winning fraction of the safe set, mean post width in cells over axes and valid pairs) of a
    distinct subsystem's solution — what a retry at a smaller τ should improve; (0, inf) unknown."""
    if loc is None:
        return 0.0, float("inf")
    w = _post_widths(loc.abstraction)
    return domain_fraction(loc), float("inf") if w is None else float(w.mean())


def _progressed(prev: dict, now: dict) -> bool:
    """Did the last retry help: a too-small domain of the attempt before is large enough now, or grew,
    or its posts got ≥ 5 % narrower (a domain can stay empty while its posts shrink towards fitting)?"""
    return (any(n not in now for n in prev)
            or any(n in prev and (f > prev[n][0] or w < 0.95 * prev[n][1]) for n, (f, w) in now.items()))


def diagnose_domain(loc) -> str:
    """Why a distinct subsystem's winning domain is small, with the numbers (one phrase).

    Three stages can lose states, measured on the built solution: the inter-sample tube (pairs whose
    dense-time trajectory may leave the safe set over τ — a property of τ and ε), the invariance (posts
    too wide to stay inside the safe set: the abstraction is coarse, or, when the spread that the
    neighbours' X' adds to every post is what makes them wide, the compositional assumption is the
    cause), and the reachability of the target inside the invariant.  The largest loss is named.
    """
    asp, ctrl, ab = loc.abstract_spec, loc.controller, loc.abstraction
    safe = np.asarray(asp.safe, bool)
    n_safe = max(1, int(safe.sum()))
    inv = getattr(ctrl, "invariant", None)
    game = inv is None
    if game:
        # a game controller keeps no invariant: the safe set's own, on the same posts and tube (its winning
        # set was taken for it, and an empty recurrence domain read "only 0 % of the safe set's cells can
        # stay inside it" while a safety spec on the same grid kept half of them)
        from .synthesis import solve_safety

        inv = solve_safety(ab, safe, allowed=np.asarray(loc.allowed, bool), engine="numba").winning
    tube = float(np.asarray(loc.allowed)[safe].mean()) if safe.any() else 0.0
    inv_frac = float(inv.sum()) / n_safe
    reach_frac = ctrl.domain_size / max(1, int(inv.sum()))
    width = _post_widths(ab)
    mean_w = np.round(np.ones(ab.states.dim) if width is None else width, 1).tolist()
    if tube < 0.5 and tube <= inv_frac:
        return (f"the inter-sample tube keeps only {tube:.0%} of the pairs on the safe set's cells: τ (and ε) "
                "too large for the dense-time guarantee")
    if inv_frac < 0.5:
        spread = ab.params.get("coupling_spread_cells")
        comp = (f"; the neighbours' X' alone spreads each post by {spread} cells — the compositional "
                "assumption is what makes them wide") if spread else ""
        return (f"only {inv_frac:.0%} of the safe set's cells can stay inside it: posts are {mean_w} cells wide "
                f"per axis{comp}")
    if game:
        return (f"the {ctrl.kind} objective is won from {reach_frac:.0%} of the safe set's invariant "
                f"({int(inv.sum())} cells; posts {mean_w} cells wide): the abstraction is too coarse for its "
                "target sets, or they are far for the dynamics")
    return (f"the target is reached from {reach_frac:.0%} of the invariant ({int(inv.sum())} cells; posts "
            f"{mean_w} cells wide): the abstraction is too coarse for the target, or the target is far for the "
            "dynamics")


def _tune_within_budget(network: Network, cert: Certification, topt: TuningOptions, options: RunOptions,
                        log: list[str], progress: Progress | None, attempt: int) -> tuple[Certification, Design]:
    """Tune, and predict the whole run's peak memory before anything is built (:mod:`abstraction.memory`).

    When the design does not fit ``options.memory_budget`` and ``CertifyOptions.relation == 'auto'``, the
    largest certified subsystem is moved to the growth-bound relation (its η is then free instead of
    fixed by Cor. 1; :func:`designer.certify.demote_to_growth`) and the design tuned again — one subsystem
    at a time, each step logged, until it fits or none is left; then :class:`SizeError`.  A retry never
    grows the problem past the budget.
    """
    while True:
        too_big, plan = None, None
        try:
            design = tune(cert, options=topt)
        except DesignTooLarge as exc:
            too_big, why = exc.name, str(exc)
        except DesignInfeasible as exc:
            # the bisimulation's conditions (Cor. 1) leave no η for these subsystems at any τ: with 'auto'
            # they take the growth-bound relation, which has none of those conditions, and the rest is
            # tuned again (sound for any subset: designer.certify.demote_to_growth)
            names = [n for n in exc.culprits if not cert[n].growth]
            if options.certify.relation != "auto" or not names:
                raise
            cert = demote_to_growth(cert, names, options=options.certify,
                                    reason="growth: no τ admits η > 0 for the bisimulation (Cor. 1)")
            _note(log, progress, f"relation: {', '.join(map(repr, names))} moved to the growth-bound relation — "
                                 f"{str(exc).split(' — ')[0]}; {cert.smallgain.status}")
            continue
        else:
            log.append(f"tuned: {design.status}")
            plan = plan_memory(network, design, runs=options.runs, substeps=options.substeps)
            log.append(f"memory: {plan.status}")
            try:
                check_budget(plan, options.memory_budget, what=f"the design of tuning {attempt + 1}")
                return cert, design
            except SizeError as exc:
                why = str(exc)
                z = plan.subsystems
                largest = max(z, key=lambda n: z[n]["persistent"] + z[n]["synthesis"])
                if not cert[largest].growth:
                    too_big = largest
                else:
                    # growth subsystems' η is free: shrink their size target in proportion to the excess
                    room = max(0.0, options.memory_budget - plan.baseline - plan.runtime)
                    need = max(1.0, plan.peak - plan.baseline - plan.runtime)
                    pairs = int(topt.growth_pairs * min(0.8, max(0.05, room / need)))
                    if pairs >= 1024:
                        topt = replace(topt, growth_pairs=pairs)
                        _note(log, progress, f"memory: {plan.status} > budget; growth-bound size target lowered "
                                             f"to {pairs} pairs")
                        continue
        if too_big is None or options.certify.relation != "auto" or cert[too_big].growth:
            raise SizeError(why)
        cert = demote_to_growth(cert, [too_big], options=options.certify,
                                reason="growth: the bisimulation's grids (η from Cor. 1) do not fit the memory "
                                       "budget")
        _note(log, progress, f"relation: {too_big!r} moved to the growth-bound relation — with its δ-ISS "
                             f"certificate the grids would not fit --memory-budget ({why.split(' — ')[0]}); "
                             f"{cert.smallgain.status}")


def _certify(network: Network, options: RunOptions, progress: Progress | None) -> Certification:
    """:func:`designer.certify` with the distinct subsystems' certifications as tasks of the run's
    executor (:func:`abstraction.executor.certify_executor`: ``'auto'`` only when that pays)."""
    from .executor import certify_executor, task_mapper

    first = {}   # one subsystem per distinct structural key
    for s, key in zip(network.systems, network.structural_keys):
        first.setdefault(key, s)
    ex = certify_executor(options.executor, [s.n for s in first.values()])
    if ex.in_process:
        if progress:
            progress("certify", 0, 1)
        cert = certify(network, options=options.certify)
    else:
        if progress:
            progress(f"certification tasks on {ex.label}", 0, 0)
        cert = certify(network, options=options.certify, mapper=task_mapper(ex, "certify", progress))
    cert.stats["executor"] = ex.label
    return cert


def design_network(network: Network, *, options: RunOptions = RunOptions(), progress: Progress | None = None,
                   check: bool = False) -> tuple[Certification, Design, NetworkControllers, list[str]]:
    """Certify, tune and synthesize, retrying with a smaller τ cap when a domain comes out too small.

    ``check``: the closed loop's static check will follow — each synthesis task then runs it too, so that
    the cache keeps it (:func:`abstraction.closedloop.synthesize_network`'s ``check_at``).  An explicit worker count's
    LocalCluster starts in the background once the specs pass, while this process certifies and tunes."""
    from .executor import local_workers, prestart

    check_specs(network)   # a spec that cannot hold: refused before any work and before a cluster starts
    if local_workers(options.executor):
        prestart(options.executor)
    log: list[str] = []
    cert = _certify(network, options, progress)
    log.append(f"certified {len(network)} subsystems ({cert.stats['distinct']} distinct) in "
               f"{cert.stats['seconds']:.2f} s on {cert.stats['executor']}; {cert.smallgain.status}")
    topt = options.tuning
    last_error: Exception | None = None
    empty_spec: EmptySpecError | None = None
    prev: dict[str, tuple[float, float]] | None = None   # the last attempt's too-small domains
    first: tuple[str, set] | None = None                 # the first attempt's (text, names), for the final line
    stalled = ""
    last_names: set = set()
    for attempt in range(options.retries + 1):
        if progress:
            progress("tune", attempt, options.retries + 1)
        try:
            cert, design = _tune_within_budget(network, cert, topt, options, log, progress, attempt)
        except SizeError as exc:
            if attempt == 0:
                raise
            raise SizeError(f"{exc}; stopped retrying (the previous design's problem: {last_error})") from None
        try:
            ctrls = synthesize_network(network, design, progress=progress, memory_budget=options.memory_budget,
                                       executor=options.executor, cache=options.cache,
                                       check_at=options.min_domain_fraction if check else None)
        except EmptySpecError as exc:
            last_error = exc
            empty_spec = exc
            topt = replace(topt, target_fraction=topt.target_fraction * 0.7)
            _note(log, progress, f"retry: {exc}; lowering target_fraction to {topt.target_fraction:.3g}")
            continue
        except EmptyDomain as exc:
            loc = getattr(exc, "solution", None)
            small = [f"{exc.name} (empty" + (f"; {diagnose_domain(loc)})" if loc is not None else ")")]
            now = {exc.name: _domain_state(loc)}
        else:
            small, more = [], []
            now = {}
            for loc in ctrls.distinct:
                frac = domain_fraction(loc)
                if frac < options.min_domain_fraction:
                    now[loc.name] = _domain_state(loc)
                if frac < options.min_domain_fraction and len(small) >= _DIAGNOSED:
                    # the diagnosis samples the real system (RK4 over 256 starts × every input): 0.3 s per
                    # subsystem, 42 of 144 s with 300 distinct rooms; past the first few only name them
                    more.append(f"{loc.name} ({frac:.1%})")
                elif frac < options.min_domain_fraction:
                    why = diagnose_domain(loc)
                    if isinstance(loc.spec, ReachAvoid):
                        i = network.index(loc.name)
                        sysm = network.systems[i]
                        found, tried = real_system_can_stay(sysm, loc.spec, network.W(loc.name) if sysm.p
                                                            else None, design.tau, loc.inputs)
                        if tried and found == 0:
                            why = (f"the spec looks infeasible for the real system: from none of {tried} sampled "
                                   f"target states does any input keep it safe for one period (τ = "
                                   f"{design.tau:.3g}); {why}")
                    small.append(f"{loc.name} ({frac:.1%}; {why})")
            if more:
                small.append(f"and {len(more)} more: " + ", ".join(more[:_LISTED])
                             + (f", … ({len(more) - _LISTED} not shown)" if len(more) > _LISTED else ""))
        if not small:
            return cert, design, ctrls, log
        first = first or (", ".join(small), set(now))
        last_names = set(now)
        if prev is not None and not _progressed(prev, now):
            # lowering τ enlarged no too-small domain and narrowed none of their posts: another, smaller τ
            # would rebuild every abstraction for nothing (a user's 3-D actuator: five such rounds, 40 s each)
            stalled = ("; stopped retrying: the last lowering of τ enlarged no winning domain that was too small "
                       "and narrowed none of their posts (" + ", ".join(
                           f"{n} {prev[n][0]:.1%} → {f:.1%}, posts {prev[n][1]:.1f} → {w:.1f} cells wide"
                           if n in prev else f"{n} {f:.1%}, newly too small" for n, (f, w) in now.items()) + ")")
            last_error = ValueError(f"winning domains too small: {', '.join(small)}")
            break
        prev = now
        lo = design.stats["tau_range"][0]  # the range this tuning scanned (derived or given, capped)
        new_hi = max(lo, design.tau * options.tau_shrink)
        unit = network.time_unit
        what = (f"below {options.min_domain_fraction:.0%} of the safe set" if options.min_domain_fraction > 0
                else "empty")   # --min-domain 0 retries only an empty domain: "below 0%" would be wrong
        _note(log, progress, f"retry: winning domain {what} for "
                             f"{', '.join(small)} at τ = {design.tau:.4g} {unit}; lowering τ's upper limit to "
                             f"{new_hi:.4g} {unit}")
        if new_hi <= lo * (1 + 1e-12) and design.tau <= lo * (1 + 1e-12):
            break
        topt = replace(topt, tau_cap=new_hi)
        last_error = ValueError(f"winning domains too small: {', '.join(small)}")
    if isinstance(last_error, EmptySpecError) or (empty_spec is not None and last_error is None):
        # the spec itself is the cause: say so first, not as a footnote of the domain-size retry
        raise EmptySpecError(f"{empty_spec} (still after {attempt + 1} tunings with a smaller ε share of the "
                             "target)")
    why = ""
    grid_reason = design.stats.get("alternatives", {}).get("grid")
    if isinstance(grid_reason, str):
        why = f"; the paper's coupling mode is out too: {grid_reason}"
    lower = (", or lower RunOptions.min_domain_fraction (--min-domain)" if options.min_domain_fraction > 0 else "")
    if first and first[1] != last_names:   # the retries moved the problem: say where it began
        why += f"; at the first τ: {first[0]}"
    raise DesignInfeasible(f"no design with winning domains ≥ {options.min_domain_fraction:.0%} of the safe sets "
                           f"after {attempt} retries ({last_error}){stalled}{why} — check that the dynamics can "
                           "stay in the safe set (and reach the target, where the spec has one); enlarge the "
                           "target/safe sets, "
                           "allow more inputs "
                           f"(TuningOptions.max_inputs, --max-inputs){lower}")


def single_threaded_blas():
    """A context in which BLAS/LAPACK run on one thread.

    Every dense matrix of the pipeline is tiny (n ≤ a few states per subsystem: expm of (n+m)², SDPs of
    n×n), and OpenBLAS's threads only cost: on this project's 2-core machine with another job running,
    ``scipy.linalg.expm`` of a 2×2 matrix took 8–14 ms with OpenBLAS's 2 threads against 0.02–0.09 ms on
    one (threads spin-waiting for a core that is busy) — on 10 distinct rooms that was 11 s of the 14 s
    spent in expm (tuning's ``_spread``, the Euler set-up's per-input step maps).  Dask workers are started
    single-threaded already.  ``DBSYNTH_BLAS_THREADS`` overrides the limit (0: leave BLAS alone)."""
    import os

    raw = os.environ.get("DBSYNTH_BLAS_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        raise UserError(f"DBSYNTH_BLAS_THREADS={raw!r}: expected an integer (1: BLAS on one thread, the default; "
                        "0: leave BLAS alone)") from None
    if n <= 0:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n, user_api="blas")


def run(network: Network, *, options: RunOptions = RunOptions(), progress: Progress | None = None,
        verify: bool = True, stop_after: str = "verify") -> RunResult:
    """The whole pipeline; ``stop_after='tune'`` returns the design only (no abstraction is built),
    ``'synthesize'`` (or ``verify=False``) skips the closed-loop simulation.  BLAS runs single-threaded
    inside (:func:`single_threaded_blas`)."""
    from ._native import compile_notices

    with single_threaded_blas(), (compile_notices(lambda msg: progress(msg, 0, 0)) if progress
                                  else contextlib.nullcontext()):
        return _run(network, options=options, progress=progress, verify=verify, stop_after=stop_after)


def _run(network: Network, *, options: RunOptions, progress: Progress | None, verify: bool,
         stop_after: str) -> RunResult:
    if stop_after not in ("tune", "synthesize", "verify"):
        raise ValueError(f"stop_after must be 'tune', 'synthesize' or 'verify', got {stop_after!r}")
    t0 = time.perf_counter()
    if stop_after == "tune":
        check_specs(network)
        cert = _certify(network, options, progress)
        if progress:
            progress("tune", 0, 1)
        log = [f"certified {len(network)} subsystems ({cert.stats['distinct']} distinct); {cert.smallgain.status}"]
        # the design a run would build first: the same memory plan and, with relation 'auto', the same moves
        # to the growth relation (a plain tune() refused with "22 GiB > memory_budget" what `run` did)
        cert, design = _tune_within_budget(network, cert, options.tuning, options, log, progress, 0)
        return RunResult(cert, design, None, None, log, {"design_s": time.perf_counter() - t0})
    from .executor import close_local, local_processes, local_workers

    cert, design, ctrls, log = design_network(network, options=options, progress=progress,
                                              check=verify and stop_after == "verify")
    if local_workers(options.executor):
        # the closed loop runs here: the workers' memory (glibc keeps what a task freed) goes back before
        # its lock-step processes fork — stopped meanwhile, while this process sets the closed loop up
        close_local(options.executor, wait=False)
    t1 = time.perf_counter()
    cl = None
    if verify and stop_after == "verify":
        cl = simulate(ctrls, runs=options.runs, seed=options.seed, substeps=options.substeps, progress=progress,
                      processes=local_processes(options.executor))
        log.append(cl.status)
    t2 = time.perf_counter()
    return RunResult(cert, design, ctrls, cl, log, {"design_s": t1 - t0, "simulate_s": t2 - t1, "total_s": t2 - t0})


def paper_hand_choice(cert: Certification, design: Design, *, tau: float = 0.1, omega: float = 0.1,
                      epsilon: float = 0.7) -> dict:
    """States the paper's hand choice (τ, ω, ε) would need under the same sound bounds, beside the tuned design.

    η comes from Cor. 1 (grid coupling, sound ∞-norm constants) and, for comparison, from the robust
    coupling; the deflated-target check uses the same room as the tuner.
    """
    net = cert.network
    ar = cert.arrays()
    out = {"tau": tau, "omega": omega, "epsilon": epsilon}
    rows = design.distinct_rows()
    tuned_states = sum(design.sizes[net.names[i]]["states"] for i in rows)
    out["tuned_states"] = tuned_states
    rooms = {net.names[i]: float(net.specs[net.names[i]].room(net.systems[i].X.lower, net.systems[i].X.upper))
             for i in rows if net.names[i] in net.specs}
    for coupling in ("grid", "robust"):
        eb = eta_bound(ar, net.names, net.edges(), tau=tau, epsilon=epsilon, omega=omega, coupling=coupling)
        per, total, feasible = {}, 0, True
        for i in rows:
            s = net.systems[i]
            e = eb.eta[i]
            if e <= 0:
                feasible = False
                per[net.names[i]] = None
                continue
            st = s.X.grid_size(e)
            per[net.names[i]] = {"eta": float(e), "states": st}
            total += st
        out[coupling] = {"per_subsystem": per, "total_states": total if feasible else None, "feasible_eta": feasible,
                         "target_survives": all(epsilon < r for r in rooms.values()),
                         "ratio_vs_tuned": (total / tuned_states) if feasible and tuned_states else None}
    return out
