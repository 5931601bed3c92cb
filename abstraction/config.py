"""``dbsynth run --config FILE``: a TOML file that mirrors :class:`abstraction.pipeline.RunOptions`.

Top-level keys are ``RunOptions`` fields; the tables ``[tuning]`` and ``[certify]`` are
:class:`designer.TuningOptions` and :class:`designer.CertifyOptions` fields.  For example::

    runs = 200
    memory_budget = "4 GiB"
    min_domain_fraction = 0.1
    executor = 2                      # or "serial", "auto", "tcp://10.0.0.5:8786" (--workers / --scheduler)
    cache = "/scratch/dbsynth-cache"  # the result cache (--cache; --no-cache overrides)

    [tuning]
    tau_range = [0.05, 0.2]
    max_inputs = 41
    coupling = "robust"

Unknown keys are one error that lists every unknown key of the file (with the valid keys of each
section); wrong types and values the options reject are one error each, naming the key, the value and
what is allowed.  Command-line options override the file (``--relation`` the ``[certify]`` table's
``relation``).
"""

from __future__ import annotations

import dataclasses
import re
import typing
from pathlib import Path

from designer.errors import UserError

__all__ = ["ConfigError", "parse_bytes", "load_config", "build_options"]


class ConfigError(UserError, ValueError):
    """A configuration file or option value dbsynth cannot use."""


_UNITS = {"": 1, "b": 1, "k": 1 << 10, "kb": 10**3, "kib": 1 << 10, "m": 1 << 20, "mb": 10**6, "mib": 1 << 20,
          "g": 1 << 30, "gb": 10**9, "gib": 1 << 30, "t": 1 << 40, "tb": 10**12, "tib": 1 << 40}


def parse_bytes(v, *, what: str = "memory_budget") -> int:
    """``4294967296``, ``"4 GiB"``, ``"512M"``, ``"2.5GB"`` → bytes."""
    if isinstance(v, bool):
        raise ConfigError(f"{what} = {v!r}: expected a size such as 4294967296, '4 GiB' or '512M'")
    if isinstance(v, (int, float)):
        n = float(v)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([A-Za-z]*)\s*", str(v))
        if not m or m.group(2).lower() not in _UNITS:
            raise ConfigError(f"{what} = {v!r}: expected a size such as 4294967296, '4 GiB' or '512M'")
        n = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not n >= 1:
        raise ConfigError(f"{what} = {v!r}: must be at least 1 byte")
    return int(n)


def _coerce(cls, name: str, value, where: str):
    """Check ``value`` against the annotated type of ``cls.name``; TOML lists become tuples."""
    hints = typing.get_type_hints(cls)
    t = hints[name]
    if name == "memory_budget":
        return parse_bytes(value, what=f"{where}{name}")
    allowed = typing.get_args(t) if typing.get_origin(t) in (typing.Union, getattr(__import__("types"),
                                                                                    "UnionType", ())) else (t,)
    for a in allowed:
        origin = typing.get_origin(a) or a
        if a is type(None) and value is None:
            return None
        if origin is tuple and isinstance(value, (list, tuple)):
            args = typing.get_args(a)
            if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value) and (
                    not args or len(args) == len(value) or args[-1] is Ellipsis):
                return tuple(float(x) for x in value)
        if origin is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if origin is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if origin is bool and isinstance(value, bool):
            return value
        if origin is str and isinstance(value, str):
            return value
        if origin is typing.Literal and value in typing.get_args(a):
            return value
    raise ConfigError(f"{where}{name} = {value!r}: expected {_type_name(t)}")


def _type_name(t) -> str:
    """``int`` → "an integer", ``tuple[float, float]`` → "tuple[float, float]": words, not a Python repr."""
    words = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    if t in words:
        return words[t]
    if typing.get_origin(t) is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(t))
    return str(t).replace("typing.", "")


def _fields(cls, skip=()) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)} - set(skip)


def _unknown(path, sections) -> None:
    """One error naming every unknown key of the file, so a file with several typos is fixed in one go.

    ``sections``: ``(cls, table, label, skip)`` with label ``""`` (top level) or e.g. ``"[tuning] "``.  One
    unknown key keeps the one-key form ``FILE: [tuning] key: unknown option — valid keys are …``."""
    found = []
    for cls, table, label, skip in sections:
        fields = _fields(cls, skip)
        bad = [k for k in table if k not in fields]
        if bad:
            found.append((label, bad, sorted(fields)))
    if not found:
        return
    # a key of another table (e.g. `relation`, a CertifyOptions field, at the top level): say where it goes
    home = {}
    for cls, _table, label, skip in sections:
        for k in _fields(cls, skip):
            home.setdefault(k, label.strip() or "the top level")
    moves = [f"{k} belongs in {home[k]}" for label, bad, _ in found for k in bad
             if k in home and home[k] != (label.strip() or "the top level")]
    move = f" ({'; '.join(moves)})" if moves else ""
    tables = [lab.strip() for _c, _t, lab, _s in sections if lab.strip()]
    if len(found) == 1 and len(found[0][1]) == 1:
        label, bad, fields = found[0]
        # at the top level, say that the tables exist too (a tuning option there is found by `home` above)
        more = f" (and the tables {', '.join(tables)} for their options)" if not label.strip() and tables else ""
        raise ConfigError(f"{path}: {label}{bad[0]}: unknown option{move} — valid keys are {', '.join(fields)}"
                          f"{more}")
    keys = ", ".join(f"{label}{k}" for label, bad, _ in found for k in bad)
    valid = "; ".join(f"{label.strip() or 'top level'}: {', '.join(fields)}" for label, _, fields in found)
    raise ConfigError(f"{path}: unknown options {keys}{move} — valid keys are ({valid})")


def _make(cls, table: dict, where: str, skip=()):
    fields = _fields(cls, skip)
    kw = {}
    for k, v in table.items():
        if k not in fields:
            raise ConfigError(f"{where}{k}: unknown option — valid keys are {', '.join(sorted(fields))}")
        kw[k] = _coerce(cls, k, v, where)
    return kw


def load_config(path: Path) -> dict:
    """Parse and check the TOML file; returns ``{"run": {...}, "tuning": {...}, "certify": {...}}``."""
    import tomllib

    from designer.certify import CertifyOptions
    from designer.tuning import TuningOptions

    from .pipeline import RunOptions

    try:
        raw = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config {path}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    tuning = raw.pop("tuning", {})
    certify = raw.pop("certify", {})
    if not isinstance(tuning, dict) or not isinstance(certify, dict):
        raise ConfigError(f"--config {path}: 'tuning' and 'certify' must be tables ([tuning], [certify])")
    _unknown(path, [(RunOptions, raw, "", ("tuning", "certify")), (TuningOptions, tuning, "[tuning] ", ()),
                    (CertifyOptions, certify, "[certify] ", ("lyapunov", "bounds", "P"))])
    out = {"run": _make(RunOptions, raw, f"{path}: ", skip=("tuning", "certify")),
           "tuning": _make(TuningOptions, tuning, f"{path}: [tuning] "),
           "certify": _make(CertifyOptions, certify, f"{path}: [certify] ", skip=("lyapunov", "bounds", "P"))}
    try:   # the options' own range checks on the file's values alone: an error names the file
        build_options(out, run={}, tuning={})
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return out


def build_options(config: dict | None, *, run: dict, tuning: dict, certify: dict | None = None):
    """RunOptions from the file's values overridden by the command line's (``None`` = not given);
    ``certify``: command-line ``CertifyOptions`` fields (e.g. ``relation`` from ``--relation``)."""
    from designer.certify import CertifyOptions
    from designer.tuning import TuningOptions

    from .pipeline import RunOptions

    config = config or {"run": {}, "tuning": {}, "certify": {}}
    t = {**config["tuning"], **{k: v for k, v in tuning.items() if v is not None}}
    r = {**config["run"], **{k: v for k, v in run.items() if v is not None}}
    if "memory_budget" in r and "memory_budget" not in t:
        t["memory_budget"] = r["memory_budget"]  # one budget: the tuner refuses what synthesis could not build
    try:
        topt = TuningOptions(**t)
        copt = CertifyOptions(**{**config["certify"], **{k: v for k, v in (certify or {}).items() if v is not None}})
        return RunOptions(certify=copt, tuning=topt, **r)
    except ValueError as exc:  # the options' own validation: one line naming the field
        raise ConfigError(str(exc).splitlines()[0]) from None
