"""Fanning independent twin evaluations out: a ``map(fn, items)`` that runs serially, in a process
pool, or on Ray.

A fit's finite-difference Jacobian columns (one twin per parameter perturbation, each settling
every drive from the current states) are independent of each other; so are the members of a
sweep. :func:`get_mapper` gives the map for ``kind``:

- ``serial`` (default): in this process, in order;
- ``process``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes,
  started with ``spawn`` (a forked MuJoCo/EGL or JAX state is not safe to use); each worker
  imports the twin once and keeps it for the pool's life, so the pool pays off where there are
  more columns than the start-up (a few seconds a worker);
- ``ray``: Ray tasks (``ray.init()`` on the local machine unless Ray is already initialised, e.g.
  attached to a cluster); refused with a one-line error where Ray is not installed.

``fn`` must be a module-level function and ``items`` picklable for the last two.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import TypeVar

from metatwin.core.errors import ConfigError

__all__ = ["KINDS", "Mapper", "get_mapper"]

T = TypeVar("T")
R = TypeVar("R")
KINDS = ("serial", "process", "ray")


class Mapper:
    """``mapper(fn, items)`` -> list of ``fn(item)`` in order; :meth:`close` ends its workers."""

    def __init__(self, kind: str, workers: int) -> None:
        self.kind, self.workers = kind, workers
        self._pool: ProcessPoolExecutor | None = None

    def __call__(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        todo = list(items)
        if self.kind == "serial" or len(todo) <= 1:
            return [fn(x) for x in todo]
        if self.kind == "process":
            if self._pool is None:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
            return list(self._pool.map(fn, todo))
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(fn)
        return list(ray.get([remote.remote(x) for x in todo]))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> Mapper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def get_mapper(kind: str = "serial", workers: int = 0) -> Mapper:
    """The map for ``kind`` (one of :data:`KINDS`) over ``workers`` processes (0: the machine's
    cores, at most 8)."""
    if kind not in KINDS:
        raise ConfigError(f"--fanout: unknown '{kind}'; choose one of: {', '.join(KINDS)}")
    n = workers or max(1, min(8, os.cpu_count() or 1))
    if n < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("--fanout ray: Ray is not installed (pip install ray); use serial or process") from None
    return Mapper(kind, n)
