"""The packages' public names resolve lazily to the objects their submodules define (never to a module)."""

import importlib
import subprocess
import sys
import types

import pytest


@pytest.mark.parametrize("pkg", ["designer", "abstraction"])
def test_every_public_name_resolves(pkg):
    mod = importlib.import_module(pkg)
    for name in mod.__all__:
        obj = getattr(mod, name)
        assert not isinstance(obj, types.ModuleType), f"{pkg}.{name} is a module"
    # importing every submodule afterwards must not rebind a public name to a module
    for sub in ("certify", "bounds", "model", "spec", "tuning", "conditions", "lyapunov", "smallgain"):
        importlib.import_module(f"designer.{sub}")
    assert callable(importlib.import_module("designer").certify)


def test_loading_a_controller_imports_no_solver_stack():
    """`dbsynth verify` (integrity) must stay light: no cvxpy, matplotlib, numba or scipy.optimize."""
    code = ("import sys; from abstraction.synthesis import load_controller; import abstraction.outdir; "
            "import abstraction.cli; import designer; "
            "print(sorted(m for m in ('cvxpy', 'matplotlib', 'numba', 'scipy.optimize') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_abstraction_path_stays_light():
    """Issue 10: the abstraction/synthesis path imports no solver, plotting or CLI stack (≤ 120 MiB)."""
    # VmHWM (this process's own peak; getrusage's ru_maxrss would carry the forking pytest's over exec)
    code = ("import sys, re; from abstraction import abstract, solve_safety, solve_reach_avoid, Grid, "
            "cell_mask, AbstractionOptions; import abstraction.transitions, abstraction.synthesis; "
            "print(sorted(m for m in ('cvxpy', 'matplotlib', 'typer', 'rich', 'scipy.optimize') if m in sys.modules), "
            "int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)) // 1024)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("]")
    assert out[0].strip() == "["
    assert int(out[1]) <= 120
