"""Integrity records: sha256 over canonical bytes of every stored array and of every written file.

A controller archive (``.npz``) records, in its ``meta`` entry, one digest per array and a digest of
the whole (meta without the digest itself + the array digests), so a changed entry of ``choice``, a
flipped byte or a truncated file is caught on load and named.  An output directory records the
digest of every file in its marker ``.dbsynth`` (:mod:`abstraction.outdir`).  This guards against
accidents (editing, partial copies, bit rot), not against an adversary, who could recompute them;
``dbsynth verify --rebuild`` re-derives the controllers' guarantees from the model instead.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from designer.errors import UserError

__all__ = ["IntegrityError", "array_digest", "array_digests", "meta_digest", "file_sha256", "save_archive"]


class IntegrityError(UserError, ValueError):
    """A stored file or array does not match the digest recorded when dbsynth wrote it."""


def array_digest(name: str, a: np.ndarray) -> str:
    """sha256 of ``name``, dtype (with byte order), shape and the C-order bytes of ``a``."""
    a = np.asarray(a)
    h = hashlib.sha256(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    c = np.ascontiguousarray(a)
    # the buffer itself, not a tobytes() copy (same bytes, same digest; 0.13 s of a 409 MiB cache hit)
    h.update(c.data.cast("B") if c.size else b"")
    return h.hexdigest()


def array_digests(arrays: dict) -> dict:
    """``{name: array_digest(name, a)}``, on two threads for large arrays (hashlib releases the GIL)."""
    items = list(arrays.items())
    if sum(np.asarray(a).nbytes for _, a in items) < 1 << 24:
        return {k: array_digest(k, a) for k, a in items}
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        return dict(zip([k for k, _ in items], pool.map(lambda kv: array_digest(*kv), items)))


def meta_digest(meta: dict) -> str:
    """sha256 of the canonical JSON of ``meta`` without its own ``"sha256"`` entry."""
    body = {k: v for k, v in meta.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def save_archive(path, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` and ``meta`` (plus a sha256 per array and one over everything) to a compressed
    ``.npz``; returns the path written (``.npz`` appended when missing, as numpy does).

    The archive is what ``np.savez_compressed`` writes — one ``NAME.npy`` member per array, deflated,
    read by ``np.load`` — but at zlib level 1 instead of its default 6, which numpy does not let one
    choose: the 16 controllers of the heterogeneous benchmark (72 MB of arrays) took 0.73 s to write,
    0.24–0.28 s this way, as 2.1 MB instead of 1.0 MB (boolean and step arrays compress well either way).
    """
    import zipfile

    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz")
    meta = {**meta, "arrays_sha256": array_digests(arrays)}
    meta["sha256"] = meta_digest(meta)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, a in {"meta": np.array(json.dumps(meta)), **arrays}.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:   # as numpy's own _savez
                np.lib.format.write_array(fh, np.asanyarray(a), allow_pickle=False)
    return path


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
