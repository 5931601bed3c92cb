"""PEP 562 lazy attributes for a package's ``__init__``: each public name is imported from its
submodule on first access, so ``import designer`` / ``import abstraction`` stay light."""

from __future__ import annotations

import importlib
import sys
import types


def lazy_attributes(package: str, where: dict[str, str], public: list[str]):
    """``(__getattr__, __dir__)`` for ``package``: ``where`` maps a public name to its submodule."""

    def __getattr__(name: str):
        mod = where.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = importlib.import_module(package)
        value = getattr(importlib.import_module(mod, package), name)
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(importlib.import_module(package))) | set(public))

    return __getattr__, __dir__


def keep_function_over_submodule(package: str, name: str) -> None:
    """``package.name`` stays the function ``name`` of the submodule ``package.name``: the import system
    binds a submodule to its parent's attribute when it is first imported, which would shadow the lazily
    loaded function; the package's module class turns that binding into the function."""
    mod = sys.modules[package]

    class _Package(types.ModuleType):
        def __setattr__(self, attr, value):
            if attr == name and isinstance(value, types.ModuleType) and value.__name__ == f"{package}.{name}":
                value = getattr(value, name)
            super().__setattr__(attr, value)

    mod.__class__ = _Package
