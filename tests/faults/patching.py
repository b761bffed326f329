"""Plant faults from outside the code: replace a module attribute (a function, a method of a
class in it) the moment that module is imported, or at once when it already is.

A fault is a list of ``Patch(module, attribute path, make)``: ``make(original)`` returns the
faulty replacement. Nothing in the project's files changes; the patches live only in the
processes that load this module (the pytest plugin, and through ``site/sitecustomize.py`` the
command-line children a test starts).
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class Patch:
    module: str
    attribute: str  # "name" or "Class.method"
    make: Callable[[Any], Any]  # original -> replacement


def _apply(patch: Patch, module) -> None:
    owner = module
    *path, name = patch.attribute.split(".")
    for part in path:
        owner = getattr(owner, part)
    original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
    if isinstance(original, (staticmethod, classmethod)):
        replacement = type(original)(patch.make(original.__func__))
    else:
        replacement = patch.make(original)
    setattr(owner, name, replacement)


class _ApplyOnImport(importlib.abc.MetaPathFinder):
    """Wraps the loader of each patched module so its patches follow its own execution."""

    def __init__(self, pending: dict[str, list[Patch]]):
        self.pending = pending

    def find_spec(self, fullname, path, target=None):
        if fullname not in self.pending:
            return None
        sys.meta_path.remove(self)  # find the real spec without coming back here
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            sys.meta_path.insert(0, self)
        if spec is None or spec.loader is None:
            return None
        patches, loader = self.pending.pop(fullname), spec.loader
        exec_module = loader.exec_module

        def exec_then_patch(module):
            exec_module(module)
            for patch in patches:
                _apply(patch, module)

        loader.exec_module = exec_then_patch
        return spec


def install(patches: list[Patch]) -> None:
    """Apply every patch now (module already imported) or right after its module's import."""
    pending: dict[str, list[Patch]] = {}
    for patch in patches:
        if patch.module in sys.modules:
            _apply(patch, sys.modules[patch.module])
        else:
            pending.setdefault(patch.module, []).append(patch)
    if pending:
        sys.meta_path.insert(0, _ApplyOnImport(pending))
