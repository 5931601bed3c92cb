"""Content-addressed cache of per-subsystem results: abstraction, abstract spec and controller.

The key of a distinct subsystem (row i of a :class:`designer.Design`) is a sha256 over everything
that determines its :class:`abstraction.closedloop.LocalSolution`, computed *before* anything is
built: its name and labels, the structural key of its dynamics and boxes (f up to symbol renaming,
X', U', W'), the exact text of its spec, τ, its ε, η, ω, its relation and χ, the coupling mode and
the neighbours' grids on the coupled components (the grid coupling's ŵ hull) for every copy sharing
the row; plus the source of the modules that compute the result and the versions of numpy, scipy,
casadi and numba (a code change is a miss, never a stale hit).  So re-running a network in which one
subsystem changed (and the design of the others did not) recomputes exactly that subsystem.

An entry is a directory ``ROOT/ab/<key>/`` holding ``entry.json`` and one plain ``.npy`` file per
array (``0000.npy``, …): the abstraction's post arrays, the inter-sample mask, the abstract spec and
the controller, each a dataclass stored by its fields (arrays by reference, the rest in the JSON).
``entry.json`` records, per array, its file, the sha256 of the *whole file* (header and data), the
header's length, dtype and shape, and a sha256 over itself. Why plain files and not one ``.npz``
(format 1): a hit reads each file once into the buffer that becomes the array (no zip CRC pass, no
second copy) and hashes it on two threads, which took a 409 MiB hit of the heterogeneous benchmark
from 0.74–0.88 s to 0.31–0.50 s; the controller's own archive (compressed, read twice
to learn its class) cost 0.14 s more.

Why cache the abstraction too: a hit must still yield the ``Abstraction`` (simulation and the static
check use it), and rebuilding it is not cheap next to synthesis — on the cascade, abstraction +
inter-sample mask take 3–4× the fixed-point synthesis (s2_1: 1.3 s + 4.1 s vs 1.5 s) — while loading
its arrays takes milliseconds. The price is disk: ≈ (2n·2 + 1)·slices·inputs + states·inputs bytes
per entry (≈ 50 MB for the cascade's largest).

Writers build an entry in a private temporary directory and publish it with one ``os.replace`` of
the directory: readers see a complete entry or none, and of two concurrent writers of one key the
first wins (the other's identical copy is dropped).  On load every digest is checked, the stored key
must be the requested one and the controller's content key must match the loaded abstraction and
masks; anything else is a corrupt entry: a :class:`CacheWarning`, the entry is discarded and the
subsystem recomputed — a cache entry is never trusted without its digests.  (Like the output
digests, this guards against accidents, not an adversary with write access to the cache.)

The default root is ``$DBSYNTH_CACHE_DIR`` or ``~/.cache/dbsynth/results`` (``$XDG_CACHE_HOME``
honoured); ``dbsynth cache info|clear`` inspects or empties it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np

from designer.errors import UserError

__all__ = ["CacheError", "CacheWarning", "ResultCache", "default_cache_dir", "FORMAT"]

FORMAT = 2  # bump when the layout of an entry changes (1: local.npz + controller.npz)

# modules whose code determines a LocalSolution (a change in any of them changes every key)
_CODE = ("abstraction.closedloop", "abstraction.transitions", "abstraction.synthesis", "abstraction.spec",
         "abstraction.intersample", "abstraction.grid", "abstraction._kernels", "abstraction.cache",
         "designer.model", "designer.spec", "designer.linear", "designer.bounds", "designer.npfun",
         "designer.integrate",
         # the other spec types (issue 9): their abstract problems, solvers, automata and the LTL translation
         "abstraction.specs", "abstraction.games", "abstraction._game_kernels", "abstraction.automata",
         "designer.ltl", "abstraction._codegen",
         # the static check stored beside the result (LocalSolution.check): its verdict is the check's code's
         "abstraction.verification")


class CacheError(UserError, ValueError):
    """A cache directory dbsynth cannot use."""


class CacheWarning(UserWarning):
    """A cache entry was unreadable or failed its digests (discarded and recomputed), or could not be written."""


def default_cache_dir() -> Path:
    """``$DBSYNTH_CACHE_DIR``, else ``$XDG_CACHE_HOME/dbsynth/results`` or ``~/.cache/dbsynth/results``."""
    env = os.environ.get("DBSYNTH_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dbsynth" / "results"


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 of the source of the modules in ``_CODE`` and of the numeric libraries' versions."""
    import importlib.metadata
    import importlib.util

    h = hashlib.sha256(f"format {FORMAT}".encode())
    for mod in _CODE:
        spec = importlib.util.find_spec(mod)
        h.update(mod.encode())
        if spec is not None and spec.origin and os.path.isfile(spec.origin):
            h.update(Path(spec.origin).read_bytes())
    for dist in ("numpy", "scipy", "casadi", "numba"):
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{dist}=none".encode())
    return h.hexdigest()


def _hex(v) -> str:
    return ",".join(float(x).hex() for x in np.ravel(np.asarray(v, float)))


def entry_key(network, design, i: int) -> str:
    """The cache key of the distinct subsystem of row ``i`` (module docstring)."""
    from designer.model import _fingerprint

    name = network.names[i]
    s = network.systems[i]
    W = network.W(name) if s.p else None
    sc = design.certification[name]
    h = hashlib.sha256(code_digest().encode())
    parts = [name, s.structural_key(W), repr(tuple(s.state_labels)), repr(tuple(s.input_labels)),
             _fingerprint(network.specs.get(name)), _hex(design.tau), _hex(design.epsilon[i]), _hex(design.eta[i]),
             _hex(design.omega[i]), str(design.coupling), str(getattr(sc, "relation", "")), _hex(sc.chi.upper)]
    # the ŵ hull of the grid coupling: the neighbours' grids on the coupled components, for every copy
    for m in np.flatnonzero(design.groups == design.groups[i]):
        for j, c in network.couplings[network.names[m]]:
            jj = network.index(j)
            X = network[j].X
            parts.append(f"{m}<{j}[{c}]:{_hex(X.lower[c])}:{_hex(X.upper[c])}:{_hex(design.eta[jj])}")
    for p in parts:
        h.update(p.encode())
        h.update(b"\x00")
    return h.hexdigest()[:40]


# ---------------------------------------------------------------------------------------------------
# a LocalSolution (minus its spec and controller) as named arrays + JSON, and back
def _allowed_classes() -> dict:
    from designer.spec import BoxSet, Complement, Ellipsoid, Intersection, Polytope, Union

    from .automata import Automaton, Labelling
    from .closedloop import LocalSolution
    from .games import GameController
    from .grid import Grid
    from .spec import AbstractSpec
    from .specs import GameProblem, GameSpec
    from .synthesis import Controller
    from .transitions import Abstraction
    from .verification import SubsystemCheck

    # game specs (non-ReachAvoid) carry their problem: masks, tube masks, the automaton, the labels and
    # the stay/phase region (a designer.spec set, stored by its fields like everything else)
    return {c.__name__: c for c in (LocalSolution, Grid, Abstraction, AbstractSpec, GameSpec, GameProblem,
                                    Controller, GameController, Automaton, Labelling, BoxSet, Ellipsoid, Polytope,
                                    Complement, Intersection, Union, SubsystemCheck)}


class _Unencodable(TypeError):
    pass


def _encode(obj, path: str, arrays: dict, classes: dict):
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise _Unencodable(f"{path}: object array")
        arrays[path] = obj
        return {"$nd": path}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        name = type(obj).__name__
        if classes.get(name) is not type(obj):
            raise _Unencodable(f"{path}: {name}")
        return {"$dc": name, "f": {f.name: _encode(getattr(obj, f.name), f"{path}.{f.name}", arrays, classes)
                                   for f in dataclasses.fields(obj)}}
    if isinstance(obj, tuple):
        return {"$t": [_encode(v, f"{path}.{k}", arrays, classes) for k, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, f"{path}.{k}", arrays, classes) for k, v in enumerate(obj)]
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise _Unencodable(f"{path}: non-string keys")
        return {"$d": {k: _encode(v, f"{path}.{k}", arrays, classes) for k, v in obj.items()}}
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise _Unencodable(f"{path}: {type(obj).__name__}")


def _decode(node, arrays: dict, classes: dict):
    if isinstance(node, list):
        return [_decode(v, arrays, classes) for v in node]
    if not isinstance(node, dict):
        return node
    if "$nd" in node:
        return arrays[node["$nd"]]
    if "$t" in node:
        return tuple(_decode(v, arrays, classes) for v in node["$t"])
    if "$d" in node:
        return {k: _decode(v, arrays, classes) for k, v in node["$d"].items()}
    cls = classes[node["$dc"]]
    return cls(**{k: _decode(v, arrays, classes) for k, v in node["f"].items()})


class ResultCache:
    """A directory of per-subsystem results keyed by content (module docstring)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root).expanduser() if root is not None else default_cache_dir()
        self.root = Path(os.path.abspath(self.root))

    def __repr__(self) -> str:
        return f"ResultCache({str(self.root)!r})"

    # -- keys and paths ----------------------------------------------------------------------------
    key = staticmethod(entry_key)

    def path(self, key: str) -> Path:
        return self.root / key[:2] / key

    def check(self) -> None:
        """Refuse a root that is a file or cannot be created/written (before any work)."""
        p = self.root
        while not p.exists():
            p = p.parent
        if not p.is_dir():
            raise CacheError(f"--cache {self.root}: {p} is a file, not a directory — give a directory")
        if not os.access(p, os.W_OK | os.X_OK):
            raise CacheError(f"--cache {self.root}: {p} is not writable — give a writable directory or --no-cache")

    # -- load / save -------------------------------------------------------------------------------
    def load(self, key: str, network, design, i: int):
        """The cached LocalSolution of row ``i``, or None (absent; corrupt: warned, discarded)."""
        d = self.path(key)
        if not d.is_dir():
            if os.path.lexists(d):   # a file (or link) where the entry's directory belongs: it would block
                name = network.names[i]   # every later write of this key
                warnings.warn(f"dbsynth cache: entry {key[:12]} for {name!r} is not a directory; removed and "
                              "recomputed", CacheWarning, stacklevel=2)
                try:
                    os.unlink(d)
                except OSError:
                    pass
            return None
        try:
            return self._read(d, key, network, i)
        except Exception as exc:  # noqa: BLE001 - any failure to read or verify is a corrupt entry
            name = network.names[i]
            warnings.warn(f"dbsynth cache: entry {key[:12]} for {name!r} is corrupt ({_one_line(exc)}); "
                          "discarded and recomputed", CacheWarning, stacklevel=2)
            self._discard(d)
            return None

    def _read(self, d: Path, key: str, network, i: int):
        from .integrity import IntegrityError, meta_digest
        from .specs import problem_key
        from .synthesis import controller_key

        meta = json.loads((d / "entry.json").read_text())
        if not isinstance(meta, dict) or meta.get("sha256") != meta_digest(meta):
            raise IntegrityError("entry.json: the metadata does not match its sha256")
        if meta.get("key") != key or meta.get("format") != FORMAT:
            raise IntegrityError("entry.json: recorded for another key")
        rec = meta["arrays"]                   # {name: [file, sha256 of the file, header bytes, dtype, shape]}
        files = {r[0] for r in rec.values()}
        present = {p.name for p in d.iterdir()} - {"entry.json"}
        if present != files:
            raise IntegrityError(f"files {sorted(present ^ files)} missing or added")
        names = list(rec)
        got = _map_large([(d / rec[k][0], rec[k][1:]) for k in names], int(meta["nbytes"]))
        arrays = {}
        for k, (a, digest) in zip(names, got):
            if digest != rec[k][1]:
                raise IntegrityError(f"array {k!r} ({rec[k][0]}) does not match its sha256")
            arrays[k] = a
        classes = _allowed_classes()
        fields = {k: _decode(v, arrays, classes) for k, v in meta["local"].items()}
        ctrl = _decode(meta["controller"], arrays, classes)
        name = network.names[i]
        loc = classes["LocalSolution"](**fields, spec=network.specs.get(name), controller=ctrl)
        game = getattr(loc.abstract_spec, "problem", None)
        # the content key of the masks the controller must have been solved on (games: without solving)
        expect = (controller_key(loc.abstraction, ctrl.kind, loc.abstract_spec.target, loc.abstract_spec.safe,
                                 loc.allowed) if game is None else problem_key(loc.abstraction, game))
        if ctrl.key != expect or loc.name != name or ctrl.name != loc.abstraction.name:
            raise IntegrityError(f"controller key {ctrl.key} does not match the cached abstraction ({expect})")
        if loc.check is not None:   # stored with these parts (their digests and keys checked above)
            loc = loc.with_check(loc.check)
        loc.stats["cache"] = "hit"
        return loc

    def save(self, key: str, loc) -> bool:
        """Publish ``loc`` under ``key`` (atomic; a concurrent writer of the same key may win)."""
        from .integrity import meta_digest

        d = self.path(key)
        if d.is_dir():
            return False
        classes = _allowed_classes()
        arrays: dict[str, np.ndarray] = {}
        try:
            body = {f.name: _encode(getattr(loc, f.name), f.name, arrays, classes)
                    for f in dataclasses.fields(loc) if f.name not in ("spec", "controller", "stats", "check")}
            # the static check of the controlled pairs (LocalSolution.check, run in the task) is determined by
            # the key's inputs and the check's code (abstraction.verification is in _CODE): a hit need not
            # check again — on a user's nonlinear network it was 56 of a cached re-run's 69 s
            if loc.valid_check is not None:    # a check that vouches for these parts only
                body["check"] = _encode(loc.valid_check, "check", arrays, classes)
            body["stats"] = _encode({k: v for k, v in loc.stats.items() if k not in ("cache", "check_s")}, "stats",
                                    arrays, classes)
            ctrl = _encode(loc.controller, "controller", arrays, classes)
        except _Unencodable as exc:
            warnings.warn(f"dbsynth cache: {loc.name!r} not cached (cannot store {exc})", CacheWarning, stacklevel=2)
            return False
        tmp = None
        try:
            d.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:12]}-", dir=d.parent))
            files = {k: f"{n:04d}.npy" for n, k in enumerate(arrays)}
            nbytes = sum(a.nbytes for a in arrays.values())
            digests = _map_large([(tmp / files[k], a) for k, a in arrays.items()], nbytes, _write_npy)
            meta = {"format": FORMAT, "key": key, "name": loc.name, "local": body, "controller": ctrl,
                    "arrays": {k: [files[k], *r] for k, r in zip(arrays, digests)}, "nbytes": nbytes}
            meta["sha256"] = meta_digest(meta)
            (tmp / "entry.json").write_text(json.dumps(meta))
            try:
                os.replace(tmp, d)  # atomic publish of the whole entry
                tmp = None
            except OSError:
                if not d.is_dir():
                    raise
                return False  # another writer published the same key first
            return True
        except OSError as exc:
            warnings.warn(f"dbsynth cache: could not write the entry for {loc.name!r} under {self.root} "
                          f"({_one_line(exc)}); the run goes on without it", CacheWarning, stacklevel=2)
            return False
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)

    def _discard(self, d: Path) -> None:
        """Move a corrupt entry aside (atomic) and delete it; a concurrent reader sees it or nothing."""
        trash = d.parent / f".trash-{d.name[:12]}-{os.getpid()}-{os.urandom(4).hex()}"
        try:
            os.replace(d, trash)
        except OSError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    # -- maintenance -------------------------------------------------------------------------------
    def entries(self) -> list[Path]:
        """The paths named like an entry (``ab/<40 hex digits starting ab>``), directories or not: a
        directory or file with another name is not dbsynth's, and neither counted nor removed."""
        if not self.root.is_dir():
            return []
        return sorted(p for sub in self.root.iterdir() if sub.is_dir() and _is_hex(sub.name, 2)
                      for p in sub.iterdir() if _is_hex(p.name, 40) and p.name.startswith(sub.name))

    def info(self) -> dict:
        ents = [e for e in self.entries() if e.is_dir()]
        size = sum(f.stat().st_size for e in ents for f in e.iterdir() if f.is_file())
        return {"root": str(self.root), "entries": len(ents), "bytes": size}

    def clear(self) -> int:
        """Remove every entry (and leftovers of interrupted writers); returns the entries removed, or
        raises :class:`CacheError` naming those that could not be removed."""
        ents = self.entries()
        for e in ents:
            if e.is_dir() and not e.is_symlink():
                self._discard(e)
            else:                    # a file blocking an entry's path
                try:
                    os.unlink(e)
                except OSError:
                    pass
        left = [e for e in ents if os.path.lexists(e)]
        if self.root.is_dir():
            for sub in self.root.iterdir():
                if sub.is_dir() and len(sub.name) == 2:
                    for p in sub.iterdir():
                        if p.name.startswith((".tmp-", ".trash-")):
                            shutil.rmtree(p, ignore_errors=True)
                            if p.name.startswith(".trash-") and p.exists():
                                left.append(p)   # moved aside, but its files would not go
                    try:
                        sub.rmdir()
                    except OSError:
                        pass
        if left:
            why = "permission denied" if not os.access(left[0].parent, os.W_OK) else "not removable"
            raise CacheError(f"cache {self.root}: removed {len(ents) - len(left)} of {len(ents)} entries, {len(left)} "
                             f"could not be removed ({left[0]}: {why}) — fix their permissions (chattr -i, chmod) "
                             "and run `dbsynth cache clear` again")
        return len(ents)


# ---------------------------------------------------------------------------------------------------
# one array per plain .npy file, hashed as a whole file (header + data) while it is in memory
def _write_npy(item) -> list:
    """Write ``a`` to ``path`` as a version-1.0 ``.npy`` file; returns ``[sha256 of the file, header
    length, dtype, shape]`` for ``entry.json``."""
    path, a = item
    c = np.ascontiguousarray(a)
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, np.lib.format.header_data_from_array_1_0(c))
    data = c.reshape(-1).view(np.uint8) if c.size else b""
    h = hashlib.sha256(hdr.getvalue())
    h.update(data)
    with open(path, "wb") as fh:
        fh.write(hdr.getvalue())
        fh.write(data)
    return [h.hexdigest(), len(hdr.getvalue()), c.dtype.str, list(c.shape)]


def _read_npy(item) -> tuple[np.ndarray, str]:
    """The array of a ``.npy`` file written by :func:`_write_npy` and the file's sha256: one read into
    the buffer the array views.  The header is not parsed (``ast.literal_eval``, ≈ 80 µs a file):
    its bytes are under the file's digest, and what it says is recorded in ``entry.json``."""
    path, (_, offset, dtype, shape) = item
    buf = np.fromfile(path, np.uint8)
    digest = hashlib.sha256(buf).hexdigest()      # releases the GIL: two files hash at once
    dtype = np.dtype(dtype)
    if dtype.hasobject or offset % 64:
        raise ValueError(f"{path.name}: recorded dtype {dtype} / header length {offset}")
    data = buf[offset:]
    if data.size != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise ValueError(f"{path.name}: {data.size} data bytes for shape {shape} of {dtype}")
    return data.view(dtype).reshape(shape), digest



def _map_large(items: list, nbytes: int, fn=_read_npy) -> list:
    """``[fn(x) for x in items]``, on two threads when the entry is large (file reads, sha256 and
    writes release the GIL)."""
    if nbytes < 1 << 20 or len(items) < 2:
        return [fn(x) for x in items]
    from ._native import thread_pool

    return list(thread_pool(2).map(fn, items))


def _is_hex(name: str, n: int) -> bool:
    return len(name) == n and all(c in "0123456789abcdef" for c in name)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__
