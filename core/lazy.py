"""Package front doors that import on first use.

A package's ``__init__`` names its public API in ``__all__`` and maps each name to the module that
defines it; :func:`lazy_exports` returns the module ``__getattr__`` and ``__dir__`` (PEP 562) that
import a module only when one of its names is first read. So ``import metatwin.twin.mechanics``
does not load MuJoCo, while ``from metatwin.twin import open_twin`` does.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, names: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` exporting each ``name`` from module ``names[name]``."""

    def __getattr__(name: str) -> Any:
        try:
            module = names[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        return getattr(importlib.import_module(module), name)

    def __dir__() -> list[str]:
        return sorted(names)

    return __getattr__, __dir__
