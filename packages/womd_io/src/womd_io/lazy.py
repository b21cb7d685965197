"""Lazy public names for a package ``__init__`` (PEP 562), so that importing a package (and a
command's ``--help``) loads none of its heavy modules until a name is used.

A package lists ``{public name: defining module}`` and calls :func:`export_lazily`; its
``__all__`` and its ``TYPE_CHECKING`` imports name the same objects for readers and mypy.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Mapping
from typing import Any


class _LazyPackage(types.ModuleType):
    """A public function named like a submodule (``scenegraph.collate``, ``sparmodel.train``)
    stays the function after that submodule is imported: the import system binds a loaded
    submodule on its package, which would otherwise replace the function by the module."""

    _lazy_exports: Mapping[str, str]

    def __setattr__(self, name: str, value: Any) -> None:
        exports = self.__dict__.get("_lazy_exports", {})
        if name in exports and isinstance(value, types.ModuleType):
            value = getattr(importlib.import_module(exports[name]), name)
        super().__setattr__(name, value)


def export_lazily(package: str, exports: Mapping[str, str]) -> None:
    """Give the module ``package`` (already in ``sys.modules``) a ``__getattr__`` importing
    ``exports[name]`` on first access of ``name``, and a ``__dir__`` listing the names."""
    module = sys.modules[package]
    table = dict(exports)

    def __getattr__(name: str) -> Any:
        where = table.get(name)
        if where is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where), name)
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        return sorted({*module.__dict__, *table})

    module.__class__ = _LazyPackage
    module.__dict__.update(_lazy_exports=table, __getattr__=__getattr__, __dir__=__dir__)
