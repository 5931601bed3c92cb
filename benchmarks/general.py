"""General-path benchmark (issue 10): no axis is translation-invariant.

Cases (``--case NAME``, default ``dcdc``):

* ``dcdc``: the SCOTS v0.2 DC-DC boost converter, 2-D switched affine dynamics with two modes written
  the natural way (``if_else(u == 1, f1, f2)``), a user growth bound with RK4 centres (SCOTS' own
  recipe), and the safety game □[1.15, 1.55]×[5.45, 5.85] on ≈ 6.4·10⁵ cells.
* ``dcdc-poly``: the same model written as a polynomial in u, ``(2 − u)·f1 + (u − 1)·f2``.
* ``nl2d``: a damped pendulum-like 2-D nonlinear system (f depends on both coordinates), 10⁶ states
  × 4 inputs, the derived sound Euler enclosure (growth relation), a safety spec.
* ``nl3d``: a 3-D nonlinear system (no translation invariance), 10⁶ states × 10 inputs, the derived
  sound Euler enclosure, a safety spec.

One case prints its sizes, the time of each phase, the compute CPU after imports, the winning count,
the synthesis time as a ratio to one numpy pass over an int32 array with one entry per transition
(``synthesis_ratio``: the first call, in a fresh process; ``synthesis_warm_ratio``: the median of
three more calls, measured like the numpy pass, with the kernels loaded and the heap's pages mapped)
and the peak RSS (VmHWM) of this process.  ``--threads T`` sets the kernels'
thread count (``NUMBA_NUM_THREADS``, read by :mod:`abstraction._native` — importing numba to call
``numba.set_num_threads`` would load numba, which the cached kernels avoid); ``--engine numpy`` uses
the numpy posts instead of the compiled ones.  With
``--repeat K`` it re-runs itself K times per case and thread count (1 and 2) in fresh processes and
prints the median whole-process wall time of ``--job-only`` runs (start-up, imports, abstraction, mask,
synthesis, exit; nothing else), beside the phase figures of untimed runs.  The timed processes run
without ``PYTHONDONTWRITEBYTECODE``, as an installed package would.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

T_START = time.perf_counter()

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from abstraction import AbstractionOptions, Grid, abstract, cell_mask, solve_safety  # noqa: E402
from designer import BoxSet, ControlSystem  # noqa: E402

TAU = 0.5
XC, XL, RC, RL, R0, VS = 70.0, 3.0, 0.005, 0.05, 1.0, 1.0
A1 = np.array([[-RL / XL, 0.0], [0.0, -1 / XC / (R0 + RC)]])
# SCOTS scales the capacitor voltage by 5 (x₂ ∈ [4.95, 5.95]): hence the factors 1/5 and 5
A2 = np.array([[-(RL + R0 * RC / (R0 + RC)) / XL, -R0 / (R0 + RC) / XL / 5],
               [5 * R0 / (R0 + RC) / XC, -1 / XC / (R0 + RC)]])
B = np.array([VS / XL, 0.0])
CASES = ("dcdc", "dcdc-poly", "nl2d", "nl3d")


def converter(form: str = "if_else") -> ControlSystem:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f1 = ca.DM(A1) @ x + ca.DM(B)
    f2 = ca.DM(A2) @ x + ca.DM(B)
    f = ca.if_else(u == 1, f1, f2) if form == "if_else" else (2 - u) * f1 + (u - 1) * f2
    return ControlSystem("dcdc", x, u, ca.SX(0, 1), f, ([0.649, 4.949], [1.65, 5.95]), ([1], [2]))


def _metzler(A):
    L = np.abs(A)
    np.fill_diagonal(L, np.diag(A))
    return L


def _expm(M):
    """e^M for a diagonalizable M (both Metzler majorants here have distinct real eigenvalues).

    Importing ``scipy.linalg`` for two 2×2 exponentials costs 0.35 s here, which is most of the
    converter's whole-process budget; SCOTS computes the same matrices in C++ at no cost."""
    lam, V = np.linalg.eig(M)
    assert np.linalg.cond(V) < 1e6 and np.all(np.isreal(lam))
    return (V * np.exp(lam.real)) @ np.linalg.inv(V)


def growth(r, u, tau):
    """SCOTS' growth bound r' = e^{Lτ} r with L the Metzler majorant of the mode's A."""
    G1, G2 = _expm(_metzler(A1) * tau), _expm(_metzler(A2) * tau)
    mode1 = (u[:, 0] == 1)[:, None]
    return np.where(mode1, r @ G1.T, r @ G2.T)


def pendulum2d() -> ControlSystem:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    f = ca.vertcat(x[1], -ca.sin(x[0]) - 0.5 * x[1] + 0.2 * x[0] * x[1] + u)
    return ControlSystem("nl2d", x, u, ca.SX(0, 1), f, ([-1, -1], [1, 1]), ([-1], [1]))


def system3d() -> ControlSystem:
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u")
    f = ca.vertcat(-0.5 * x[0] + x[1] - 0.2 * x[0] ** 3, -x[0] - 0.5 * x[1] + 0.5 * ca.sin(x[2]), -x[2] + u)
    return ControlSystem("nl3d", x, u, ca.SX(0, 1), f, ([-1, -1, -1], [1, 1, 1]), ([-1], [1]))


def setup(case: str):
    if case in ("dcdc", "dcdc-poly"):
        sysm = converter("if_else" if case == "dcdc" else "poly")
        states = Grid.from_box([0.649, 4.949], [1.65, 5.95], 6.25e-4)  # cell width 1.25e-3: ≈ 801² cells
        inputs = Grid.from_box([1], [2], 0.5)
        opts = AbstractionOptions(relation="growth", integrator="rk4", substeps=5, growth_bound=growth)
        return sysm, states, inputs, TAU, opts, BoxSet([1.15, 5.45], [1.55, 5.85])
    if case == "nl2d":
        sysm = pendulum2d()
        states = Grid.from_box([-1, -1], [1, 1], 1e-3)                   # 1000² points
        inputs = Grid.from_box([0], [1], 1 / 6)                          # 4 inputs: 0, 1/3, 2/3, 1
        opts = AbstractionOptions(relation="growth", substeps=5)
        return sysm, states, inputs, 0.05, opts, BoxSet([-0.8, -0.8], [0.8, 0.8])
    if case == "nl3d":
        sysm = system3d()
        states = Grid.from_box([-1, -1, -1], [1, 1, 1], 0.01)            # 100³ points
        inputs = Grid.from_box([0], [1], 1 / 18)                         # 10 inputs: 0, 1/9, …, 1
        opts = AbstractionOptions(relation="growth", substeps=5)
        return sysm, states, inputs, 0.05, opts, BoxSet([-0.8, -0.8, -0.8], [0.8, 0.8, 0.8])
    raise SystemExit(f"--case must be one of {CASES}, got {case!r}")


def vmhwm_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run(case: str = "dcdc") -> dict:
    t0 = time.perf_counter()
    c0 = time.process_time()
    sysm, states, inputs, tau, opts, safe_set = setup(case)
    if "--engine" in sys.argv:                     # cross-check: numpy vs compiled posts
        import dataclasses

        opts = dataclasses.replace(opts, engine=_arg("--engine", "auto"))
    ab = abstract(sysm, states, inputs, tau=tau, options=opts)
    t1 = time.perf_counter()
    safe = cell_mask(states, safe_set, mode="inside", radius=states.eta)
    t2 = time.perf_counter()
    c2 = time.process_time()
    ctrl = solve_safety(ab, safe)
    t3 = time.perf_counter()
    c3 = time.process_time()
    if "--job-only" in sys.argv:   # the timed process: the user's job and nothing else
        return {"case": case, "states": states.size, "inputs": inputs.size, "winning": ctrl.domain_size,
                "compute_cpu_s": c3 - c0, "import_s": t0 - T_START, "peak_rss_mib": vmhwm_mib()}
    transitions = ab.transition_count()
    pass_s, pass_cpu = numpy_pass_s(transitions)
    # the same synthesis again in this process (kernels loaded, the heap's pages already mapped), as
    # the numpy pass is measured: the median of 3
    warm = []
    for _ in range(3):
        t = time.perf_counter()
        solve_safety(ab, safe)
        warm.append(time.perf_counter() - t)
    warm_s = statistics.median(warm)
    return {"case": case, "states": states.size, "inputs": inputs.size, "engine": ab.stats.get("engine", "?"),
            "transitions": transitions, "winning": ctrl.domain_size,
            "abstraction_s": t1 - t0, "spec_s": t2 - t1, "synthesis_s": t3 - t2, "compute_cpu_s": c3 - c0,
            "import_s": t0 - T_START, "total_s": time.perf_counter() - T_START, "peak_rss_mib": vmhwm_mib(),
            "synthesis_cpu_s": c3 - c2, "numpy_pass_s": pass_s, "synthesis_ratio": (t3 - t2) / pass_s,
            "synthesis_cpu_ratio": (c3 - c2) / max(pass_cpu, 1e-9), "synthesis_warm_s": warm_s,
            "synthesis_warm_ratio": warm_s / pass_s}


def numpy_pass_s(transitions: int) -> tuple[float, float]:
    """Wall and CPU seconds of one numpy pass (a sum) over an int32 array with one entry per transition,
    in 4 M-entry blocks so that the measurement does not raise the peak RSS (the same yardstick as
    benchmarks/vehicle.py).  On a shared machine the CPU ratio is the steadier one."""
    block = np.ones(1 << 22, np.int32)
    t, c = time.perf_counter(), time.process_time()
    for _ in range(transitions // block.size):
        block.sum()
    block[: transitions % block.size].sum()
    return time.perf_counter() - t, time.process_time() - c


def _arg(name: str, default):
    return type(default)(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


if __name__ == "__main__":
    import os

    threads = _arg("--threads", 0)
    if threads:
        os.environ["NUMBA_NUM_THREADS"] = str(threads)
    if "--repeat" in sys.argv:
        k = _arg("--repeat", 3)
        cases = [_arg("--case", "")] if "--case" in sys.argv else list(CASES)
        for case in cases:
            for th in (1, 2):
                walls, rows = [], []
                # an installed package has its .pyc compiled at install time; a sandbox that sets
                # PYTHONDONTWRITEBYTECODE=1 makes every process recompile dbsynth's sources (+0.1 s)
                env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
                argv = [sys.executable, __file__, "--case", case, "--threads", str(th)]
                subprocess.run(argv + ["--job-only"], env=env, capture_output=True, check=True)  # .pyc
                for _ in range(k):
                    # timed: the whole process of the job alone (start-up, imports, work, exit); the
                    # yardsticks (transition count, numpy pass) come from an untimed run
                    t = time.perf_counter()
                    subprocess.run(argv + ["--job-only"], env=env, capture_output=True, check=True)
                    walls.append(time.perf_counter() - t)
                    out = subprocess.run(argv, env=env, capture_output=True, text=True, check=True).stdout
                    rows.append(dict(line.split(None, 1) for line in out.strip().splitlines()))

                def med(key, rows=rows):
                    return statistics.median(float(x[key]) for x in rows)

                r = rows[-1]
                print(f"{case:>9} threads={th}: whole process median {statistics.median(walls):.2f} s wall "
                      f"(min {min(walls):.2f}), compute {med('compute_cpu_s'):.3f} s CPU, abstraction "
                      f"{med('abstraction_s'):.3f} s, synthesis {med('synthesis_s'):.3f} s first call "
                      f"({med('synthesis_ratio'):.1f}x one numpy pass wall, {med('synthesis_cpu_ratio'):.1f}x CPU), "
                      f"{med('synthesis_warm_s'):.3f} s again ({med('synthesis_warm_ratio'):.1f}x), "
                      f"peak "
                      f"{max(float(x['peak_rss_mib']) for x in rows):.0f} MiB; {r['states']} states x {r['inputs']} "
                      f"inputs, {r['transitions']} transitions, {r['winning']} winning ({r['engine']})", flush=True)
    else:
        for key, v in run(_arg("--case", "dcdc")).items():
            print(f"{key:>14} {v:.4g}" if isinstance(v, float) else f"{key:>14} {v}")
