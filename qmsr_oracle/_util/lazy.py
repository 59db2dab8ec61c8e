"""Lazily loaded public names of a package (PEP 562): its ``__all__``, ``__getattr__`` and ``__dir__`` from one table."""

from __future__ import annotations

import importlib

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict, namespace: dict):
    """``(__all__, __getattr__, __dir__)`` of ``package``, whose names load from their modules on first use.

    ``exports`` maps a module to the names it gives the package; ``namespace``
    is the package's ``globals()``, where each name is kept once loaded (the
    next access does not come back here). Used as
    ``__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())``
    by the packages whose import must stay light (``qmsr-oracle --help``
    loads neither h5py nor torch).

    >>> ns = {}
    >>> names, getattr_, dir_ = lazy_exports("pkg", {"os.path": ("join",)}, ns)
    >>> names, getattr_("join") is __import__("os").path.join, "join" in ns
    (['join'], True, True)
    >>> getattr_("nope")
    Traceback (most recent call last):
    ...
    AttributeError: module 'pkg' has no attribute 'nope'
    """
    module_of = {name: module for module, names in exports.items() for name in names}
    names = [name for names in exports.values() for name in names]

    def __getattr__(name):
        module = module_of.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(names))

    return names, __getattr__, __dir__
