r"""Compiled kernels without numba at run time: numba's machine code, cached as object files, loaded by llvmlite.

Loading a kernel from numba's own cache (``cache=True``) still costs every process ``import numba``
(≈ 0.25 s CPU, 90 MiB) and, on the first dispatch, numba's target-context refresh (all its typing and
lowering registries, cffi, unicode, …: ≈ 0.3 s CPU and 60 MiB) — measured on the DC-DC benchmark,
that was 3× the work itself.  Explicit signatures do not avoid the refresh: loading a cached overload
runs it too.  So the machine code is kept outside numba:

* *Build* (a cache miss, once per kernel source × argument types × CPU × numba/llvmlite version):
  numba compiles a C-ABI ``cfunc`` wrapper around the ``@njit`` kernel (arrays become pointer + shape
  arguments, rebuilt with ``numba.carray``); its optimized LLVM module is emitted as a native object
  file with numba's own target machine and written (atomically) to the cache directory with the
  wrapper's symbol name and the external symbols it needs.
* *Load*: llvmlite's MCJIT maps the object file (≈ 10 ms per kernel), and :mod:`ctypes` calls it
  (releasing the GIL, so threads run disjoint ranges in parallel).  numba is never imported.

The kernels must not allocate (the caller passes every buffer): numba's runtime (NRT) is not loaded.
The externals are checked before loading — only the C math library, the Python C API and numba's two
GIL helpers of the cfunc error path (re-implemented below with :mod:`ctypes`) are allowed; anything
else, a missing llvmlite, a non-contiguous array or ``DBSYNTH_NATIVE=0`` falls back to calling the numba
dispatcher, which gives the same results (it is the same compiled code).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import hashlib
import json
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

__all__ = ["NativeKernel", "native_enabled", "num_threads", "cache_dir"]

_FORMAT = "3"
# externals an object file may reference: numba's cfunc error path (GIL helpers, the NRT destructor of
# arrays it never owns here: carrays have no meminfo) and the Python C API it reports errors with
_STUBBED = ("numba_gil_ensure", "numba_gil_release", "NRT_MemInfo_call_dtor")
_ERROR = -(2**62)  # the wrapper's "the kernel raised" result
_LOCK = threading.Lock()
_STATE: dict = {}


def cache_dir() -> Path:
    """Where compiled kernels live (shared with :mod:`abstraction._codegen`): ``$DBSYNTH_KERNEL_DIR``,
    else ``$DBSYNTH_CACHE_DIR`` (which also holds the result cache: one variable isolates a test or a
    user completely), else ``~/.cache/dbsynth/kernels``."""
    env = os.environ.get("DBSYNTH_KERNEL_DIR") or os.environ.get("DBSYNTH_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "dbsynth" / "kernels"


def native_enabled() -> bool:
    return os.environ.get("DBSYNTH_NATIVE", "1") != "0"


_THREAD_CAP: list[int] = []   # innermost limit_threads() first


def num_threads() -> int:
    """Threads for the kernels: the innermost :func:`limit_threads`, else numba's setting when numba is
    loaded (``numba.set_num_threads``), else ``$NUMBA_NUM_THREADS`` or the CPUs this process may run on."""
    if _THREAD_CAP:
        return _THREAD_CAP[0]
    if "numba" in sys.modules:
        import numba

        return max(1, int(numba.get_num_threads()))
    env = os.environ.get("NUMBA_NUM_THREADS")
    if env and env.isdigit():
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


_POOLS: dict[int, object] = {}   # thread_pool(): one persistent pool per size, per process
_POOLS_LOCK = threading.Lock()


def _forget_pools() -> None:
    # a forked child (the lock-step parts, the figures) inherits the pool objects but not their threads:
    # work submitted to them would never run, so the child makes its own
    _POOLS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def thread_pool(T: int):
    """A persistent ``ThreadPoolExecutor`` of ``T`` threads for the kernels' row ranges.  Why not one per
    call: the static check calls a kernel per RK4 sub-step — 1144 calls for two Duffing oscillators,
    whose fresh pools started 2303 threads, 1.9 s of a 14 s check on the 2-core machine."""
    pool = _POOLS.get(T)
    if pool is None:
        from concurrent.futures import ThreadPoolExecutor

        with _POOLS_LOCK:
            pool = _POOLS.get(T)
            if pool is None:
                pool = _POOLS[T] = ThreadPoolExecutor(T, thread_name_prefix=f"dbsynth-kernels-{T}")
    return pool


@contextlib.contextmanager
def limit_threads(n: int):
    """Run the kernels on at most ``n`` threads inside the block (process-wide; nests).  A Dask task
    runs under ``limit_threads(1)``: its worker is one of N processes sharing the cores, and kernels
    spreading over every core from each of them oversubscribed the machine — on the heterogeneous
    benchmark two such workers spent 3.2× the serial abstraction time and 1.5× its synthesis time."""
    _THREAD_CAP.insert(0, max(1, int(n)))
    try:
        yield
    finally:
        _THREAD_CAP.pop(0)


_NOTICES: list = []   # callables told when a kernel is compiled (the pipeline's progress)


@contextlib.contextmanager
def compile_notices(tell):
    """Inside the block, ``tell(message)`` is called before each kernel compilation — 5–30 s that a
    first run (an empty cache, a new model) would otherwise spend silently on one progress line."""
    _NOTICES.append(tell)
    try:
        yield
    finally:
        _NOTICES.remove(tell)


def _notice(name: str) -> None:
    for tell in list(_NOTICES):
        try:
            tell(f"compiling the {name} kernel (once per model and argument types; cached in {cache_dir()})")
        except Exception:  # noqa: BLE001 - a progress display must not break a compilation
            pass


# --- llvmlite, once per process ----------------------------------------------------------------------
def _llvm():
    """``(llvmlite.binding, target machine)``, with the stub symbols registered; None if unavailable."""
    if "llvm" in _STATE:
        return _STATE["llvm"]
    try:
        import llvmlite.binding as ll

        ll.initialize_native_target()
        ll.initialize_native_asmprinter()
        libm = ctypes.util.find_library("m")
        if libm:
            ll.load_library_permanently(libm)
        ensure = ctypes.pythonapi.PyGILState_Ensure
        ensure.restype = ctypes.c_int
        release = ctypes.pythonapi.PyGILState_Release
        release.argtypes = [ctypes.c_int]

        # numba_gil_ensure(PyGILState_STATE *s) / numba_gil_release(s), as in numba/_helperlib.c
        @ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_int))
        def gil_ensure(p):
            p[0] = ensure()

        @ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_int))
        def gil_release(p):
            release(p[0])

        @ctypes.CFUNCTYPE(None, ctypes.c_void_p)
        def dtor(p):  # pragma: no cover - unreachable: no array here has a meminfo
            os.abort()

        _STATE["stubs"] = (gil_ensure, gil_release, dtor)   # keep the callbacks alive
        if "numba" not in sys.modules:
            # only for loading object files, which only a process without numba does (NativeKernel.
            # __call__).  The symbol table is the process's, numba's too: registered after numba had
            # registered its own helpers of these names, the stubs replaced them in every kernel numba
            # compiled afterwards — the first nogil dispatch then died with "Fatal Python error:
            # PyEval_SaveThread" (a kernel stored for the next process in the middle of a test session).
            # A numba imported later registers its own over these; the kernels loaded before keep theirs.
            for name, cb in zip(_STUBBED, _STATE["stubs"]):
                ll.add_symbol(name, ctypes.cast(cb, ctypes.c_void_p).value)
        tm = ll.Target.from_default_triple().create_target_machine(
            cpu=ll.get_host_cpu_name(), features=ll.get_host_cpu_features().flatten(), codemodel="jitdefault")
        _STATE["llvm"] = (ll, tm)
    except Exception:  # pragma: no cover - llvmlite missing or broken: numba dispatch
        _STATE["llvm"] = None
    return _STATE["llvm"]


def _host_tag() -> str:
    """numba/llvmlite versions and the CPU (the object code uses the host's instruction set): from
    /proc/cpuinfo, so a process that finds its kernels as shared libraries never imports llvmlite."""
    if "host" in _STATE:
        return _STATE["host"]
    import importlib.metadata as md
    import platform

    try:
        versions = md.version("numba") + "/" + md.version("llvmlite")
    except md.PackageNotFoundError:  # pragma: no cover
        versions = "?"
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    cpu += line
                elif not line.strip() and cpu:
                    break
    except OSError:  # pragma: no cover - not Linux: ask LLVM
        llvm = _llvm()
        if llvm is not None:
            cpu = llvm[0].get_host_cpu_name() + llvm[0].get_host_cpu_features().flatten()
    _STATE["host"] = f"{versions}|{platform.machine()}|{sys.platform}|{hashlib.sha256(cpu.encode()).hexdigest()}"
    return _STATE["host"]


# --- argument signatures -----------------------------------------------------------------------------
def _arg_sig(a) -> str | None:
    """``'i'`` (int64), ``'f'`` (float64) or ``'a<dtype>:<ndim>'`` (C-contiguous array); None: unsupported."""
    if isinstance(a, np.ndarray):
        if not a.flags.c_contiguous or a.dtype.kind not in "biuf":
            return None
        return f"a{a.dtype.str[1:]}:{a.ndim}"
    if isinstance(a, (bool, np.bool_, int, np.integer)):
        return "i"
    if isinstance(a, (float, np.floating)):
        return "f"
    return None


def _build(dispatcher, sigs: tuple[str, ...], ret: str, path: Path) -> dict:
    """Compile the cfunc wrapper of ``dispatcher`` for ``sigs`` with numba and write its object file."""
    import numba
    from numba import types

    params, call, argtypes = [], [], []
    dtypes = {}
    for j, s in enumerate(sigs):
        if s == "i":
            params.append(f"a{j}")
            call.append(f"a{j}")
            argtypes.append(types.int64)
        elif s == "f":
            params.append(f"a{j}")
            call.append(f"a{j}")
            argtypes.append(types.float64)
        else:
            dt, nd = s[1:].split(":")
            nd = int(nd)
            dtypes[f"d{j}"] = np.dtype(dt)
            shape = [f"a{j}s{k}" for k in range(nd)]
            params += [f"a{j}p"] + shape
            call.append(f"carray(a{j}p, ({', '.join(shape)}{',' if nd == 1 else ''}), d{j})")
            argtypes += [types.voidptr] + [types.int64] * nd
    # the wrapper catches every exception and returns _ERROR: the cfunc then has no error path (which
    # would print the error as "unraisable" and return garbage) and the caller raises
    res = "r" if ret == "i" else "0"
    src = (f"def wrapper({', '.join(params)}):\n    try:\n        r = kern({', '.join(call)})\n"
           f"    except Exception:\n        return {_ERROR}\n    return {res}\n")
    ns = {"kern": dispatcher, "carray": numba.carray, **dtypes}
    exec(compile(src, "<dbsynth native wrapper>", "exec"), ns)
    from numba.core.compiler_lock import global_compiler_lock

    # numba's target machine is not thread-safe: compile and emit under numba's compiler lock (another
    # thread may be compiling through a dispatcher meanwhile; seen as "Target does not support MC emission")
    with global_compiler_lock:
        cf = numba.cfunc(types.int64(*argtypes), nogil=True, error_model="numpy")(ns["wrapper"])
        ll, _ = _llvm()
        mod = ll.parse_assembly(cf._library.get_llvm_str())
        undefined = sorted({f.name for f in mod.functions if f.is_declaration and not f.name.startswith("llvm.")}
                           | {g.name for g in mod.global_variables if g.is_declaration})
        obj = cf._library._codegen._tm.emit_object(mod)
    meta = {"format": _FORMAT, "name": cf.native_name, "undefined": undefined,
            "ok": all(_resolvable(ll, name) for name in undefined)}
    path.parent.mkdir(parents=True, exist_ok=True)
    files = [(".o", obj)]
    if meta["ok"]:
        so = _shared_library(ll, cf._library.get_llvm_str(), undefined, path)
        if so is not None:
            files.append((".so", so))
            meta["so"] = True
    files.append((".json", json.dumps(meta).encode()))     # last: its presence means the others are there
    for suffix, data in files:
        _write(path.with_suffix(suffix), data)
    return meta


def _write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


# numba's cfunc references its array destructor on a path no kernel here takes (no array has a meminfo)
_DTOR_STUB = """
define void @NRT_MemInfo_call_dtor(ptr %mi) {
  call void @llvm.trap()
  unreachable
}
declare void @llvm.trap()
"""


def _shared_library(ll, ir: str, undefined: list[str], path: Path) -> bytes | None:
    """The kernel as a shared library (position-independent object linked by the C compiler driver),
    which :mod:`ctypes` loads without llvmlite (≈ 40 MiB and 30 ms less per process); None without a
    C compiler driver or on any failure (the object file is loaded with llvmlite's MCJIT instead)."""
    import shutil
    import subprocess

    cc = next((shutil.which(c) for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    if cc is None:
        return None
    try:
        mod = ll.parse_assembly(ir)
        if "NRT_MemInfo_call_dtor" in undefined:
            mod.link_in(ll.parse_assembly(_DTOR_STUB))
        target = ll.Target.from_triple(mod.triple)
        tm = target.create_target_machine(cpu=ll.get_host_cpu_name(), features=ll.get_host_cpu_features().flatten(),
                                          opt=3, reloc="pic", codemodel="default")
        with tempfile.TemporaryDirectory(dir=path.parent) as d:
            o, so = Path(d) / "k.o", Path(d) / "k.so"
            o.write_bytes(tm.emit_object(mod))
            r = subprocess.run([cc, "-shared", "-o", str(so), str(o), "-lm"], capture_output=True, timeout=120)
            return so.read_bytes() if r.returncode == 0 else None
    except Exception:
        return None


def _const_repr(c) -> str:
    """repr of a code constant, set members sorted (string hashing, hence set order, varies per process)."""
    if isinstance(c, (frozenset, set)):
        return "{" + ",".join(sorted(_const_repr(x) for x in c)) + "}"
    if isinstance(c, tuple):
        return "(" + ",".join(_const_repr(x) for x in c) + ")"
    return f"{type(c).__name__}:{c!r}"


def code_key(*funcs) -> str:
    """A sha256 over what the Python functions ``funcs`` compute: bytecode, constants (nested code
    recursively), names, argument layout and defaults — not their line numbers.  The kernels' object
    code is cached by it.  Why not their source text (``inspect.getsource``): tokenizing a module to
    find each function cost 28 ms at the first kernel call of every process (15 look-ups), 40 % of
    the converter's safety synthesis in a fresh process.  Why not ``marshal.dumps``: its output
    depends on reference counts (not reproducible across processes).  Deterministic for one Python
    version; another version is a different key (a recompilation, never a stale object)."""
    h = hashlib.sha256()

    def feed(co) -> None:
        h.update(co.co_code)
        h.update(repr((co.co_names, co.co_varnames, co.co_freevars, co.co_cellvars, co.co_argcount,
                       co.co_kwonlyargcount, co.co_flags)).encode())
        for c in co.co_consts:
            if hasattr(c, "co_code"):
                feed(c)
            else:
                h.update(_const_repr(c).encode())

    for f in funcs:
        h.update(f.__qualname__.encode() + b"\0")
        feed(f.__code__)
        h.update(repr(f.__defaults__).encode())
    return h.hexdigest()


def _builder_key() -> str:
    """Hash of the wrapper generator: a change to it is a cache miss, never a stale object."""
    if "builder" not in _STATE:
        _STATE["builder"] = code_key(_build)[:16]
    return _STATE["builder"]


def _resolvable(ll, name: str) -> bool:
    """May the object reference ``name``?  The stubs; no other numba runtime symbol (``numba_do_raise``,
    ``NRT_…`` mean the kernel can raise or allocate: a cfunc would report such an error as "unraisable"
    and return garbage, so it must run under the dispatcher); anything else only if MCJIT can resolve
    it (process symbols, libm) — an unresolved external aborts the process."""
    if name in _STUBBED:
        return True
    if name.startswith(("numba", "_numba", "NRT")):
        return False
    return ll.address_of_symbol(name) is not None


class NativeKernel:
    """A ``@njit`` kernel called through its cached object code (see the module docstring).

    ``kernel(*args)`` with arrays, ints, bools and floats; ``ret``: ``'v'`` (None) or ``'i'`` (an
    int64 result).  ``factory()`` returns the numba dispatcher (it imports numba: called only on a
    cache miss or a fallback).  ``source_key`` identifies the kernel's source (its text, or the
    generated module's hash); the object file's name adds the argument types and the host.
    """

    def __init__(self, factory, source_key: str, name: str, ret: str = "v"):
        self._factory = factory
        self._disp = None
        self._source_key = source_key
        self._ret = ret
        self.name = name
        self._funcs: dict = {}
        self._stored: set = set()

    @property
    def _dispatcher(self):
        if self._disp is None:
            self._disp = self._factory()
        return self._disp

    def _native(self, sigs: tuple[str, ...]):
        fn = self._funcs.get(sigs)
        if fn is not None or sigs in self._funcs:
            return fn
        with _LOCK:
            if sigs in self._funcs:
                return self._funcs[sigs]
            fn = None
            try:
                fn = self._load(sigs)
            except Exception:  # any failure: the numba dispatcher computes the same thing
                fn = None
            self._funcs[sigs] = fn
            return fn

    def _path(self, sigs) -> Path:
        h = hashlib.sha256("\0".join((_FORMAT, _builder_key(), self._source_key, self.name, self._ret, ",".join(sigs),
                                      _host_tag())).encode()).hexdigest()[:24]
        return cache_dir() / f"dbsynth_o_{h}.o"

    def _store(self, sigs) -> None:
        """Compile and write the object file if it is not in the cache (errors cost only speed)."""
        with _LOCK:
            if sigs in self._stored:
                return
            self._stored.add(sigs)
            try:
                d = cache_dir()
                d.mkdir(parents=True, exist_ok=True)
                if (os.access(d, os.W_OK) and _llvm() is not None
                        and not self._path(sigs).with_suffix(".json").exists()):
                    _notice(self.name)
                    _build(self._dispatcher, sigs, self._ret, self._path(sigs))
            except Exception:
                pass

    def _load(self, sigs):
        path = self._path(sigs)
        try:
            meta = json.loads(path.with_suffix(".json").read_text())
        except (OSError, ValueError):
            # a miss: compile and store it for the next process; this one (numba now loaded) uses the
            # dispatcher
            if _llvm() is not None:
                _notice(self.name)
                _build(self._dispatcher, sigs, self._ret, path)
            return None
        if meta.get("format") != _FORMAT or not meta.get("ok"):
            return None  # it could raise or allocate, or MCJIT could not resolve an external: use numba
        ctypes_args = []
        for s in sigs:
            if s == "i":
                ctypes_args.append(ctypes.c_int64)
            elif s == "f":
                ctypes_args.append(ctypes.c_double)
            else:
                ctypes_args += [ctypes.c_void_p] + [ctypes.c_int64] * int(s.split(":")[1])
        if meta.get("so"):
            try:
                lib = ctypes.CDLL(str(path.with_suffix(".so")))
                fn = lib[meta["name"]]
                fn.restype, fn.argtypes = ctypes.c_int64, ctypes_args
                fn._lib = lib  # keep the library mapped with the function
                return fn
            except OSError:
                pass  # unreadable or unloadable here: the object file below
        llvm = _llvm()
        if llvm is None:
            return None
        ll, tm = llvm
        if not all(_resolvable(ll, name) for name in meta["undefined"]):
            return None  # an external MCJIT could not resolve would abort the process
        ee = ll.create_mcjit_compiler(ll.parse_assembly(""), tm)
        ee.add_object_file(ll.ObjectFileRef.from_data(path.read_bytes()))
        ee.finalize_object()
        addr = ee.get_function_address(meta["name"])
        if not addr:
            return None
        fn = ctypes.CFUNCTYPE(ctypes.c_int64, *ctypes_args)(addr)
        fn._engine = ee  # the engine owns the code: keep it alive with the function
        return fn

    def __call__(self, *args):
        sigs = tuple(_arg_sig(a) for a in args)
        # a process that has numba loaded (it compiled something, or uses numba elsewhere) calls the
        # dispatcher: numba's LLVM state and a second MCJIT engine do not mix (measured: MCJIT aborts)
        fn = None
        if native_enabled() and None not in sigs:
            if "numba" in sys.modules and sigs not in self._funcs:
                self._store(sigs)  # for the next process
            else:
                fn = self._native(sigs)
        if fn is None:
            return self._dispatcher(*args)
        flat = []
        for a in args:
            if isinstance(a, np.ndarray):
                flat.append(a.ctypes.data)
                flat += a.shape
            elif isinstance(a, (float, np.floating)):
                flat.append(float(a))
            else:
                flat.append(int(a))
        out = fn(*flat)
        if out == _ERROR:
            raise RuntimeError(f"compiled kernel {self.name} raised (in place arrays may be partly written); "
                               "DBSYNTH_NATIVE=0 runs it under numba, which reports the error")
        return int(out) if self._ret == "i" else None
