"""Where a sweep's cases run: worker processes on this machine (``local``) or Ray tasks (``ray``).

Both yield one :class:`Outcome` per case as it finishes, in finishing order, and run the same
:func:`~metatwin.control.sweep.worker.run_case` on the same :class:`CaseTask`: a case's numbers
do not depend on the engine, the worker or the order. Every case runs single-threaded
(``OMP_NUM_THREADS`` = ``OPENBLAS_NUM_THREADS`` = ``MKL_NUM_THREADS`` = 1 unless the environment
sets them): a sweep parallelises over cases.

``local``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes started by
``spawn`` (MuJoCo's and EGL's state must not be forked), at most ``workers`` cases in flight. A
worker that dies (killed, out of memory) breaks the pool: every case then in flight is charged one
attempt and queued again on a new pool, up to ``1 + retries`` attempts, after which it is a failed
case (``failure = "worker"``). Workers ignore Ctrl-C (the driver stops them) and exit within a
second of the driver's death.

``ray``: each case is a Ray task (``num_cpus = 1``, ``max_retries = retries``,
``retry_exceptions = False``: Ray re-runs a task whose worker or node died, never one that raised).
With ``address`` it joins that cluster (``ray.init(address=...)``), whose workers run with the
environment of their node's ``ray start`` (Ray sets ``OMP_NUM_THREADS`` to a task's CPUs, 1,
which OpenBLAS and MKL follow); without, it starts a local Ray with ``num_cpus = workers``, no
dashboard, its logs in a temporary folder and its workers at the driver's priority (Ray's default
``RAY_worker_niceness`` is 15), and shuts it down at the end.
"""

from __future__ import annotations

import collections
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from metatwin.control.sweep.worker import CaseResult, CaseTask, current_scratch, one_line, run_case
from metatwin.core.errors import ConfigError

__all__ = ["ENGINES", "Outcome", "run_local", "run_ray", "thread_env"]

ENGINES = ("local", "ray")
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
#: Ray starts its workers at nice 15 by default, which starves them on a machine shared with
#: other work; a local Ray's workers run at the driver's priority
NICENESS = "RAY_worker_niceness"


@dataclass
class Outcome:
    """A finished case: ``result`` from the worker, or None with ``error`` when no worker could
    finish it (``failure = "worker"``: it died every attempt; ``"error"``: the engine refused it)."""

    task: CaseTask
    result: CaseResult | None
    attempts: int | None
    failure: str | None = None
    error: str | None = None


def thread_env() -> dict[str, str]:
    """One thread per case, unless the environment says otherwise."""
    return {k: os.environ.get(k, "1") for k in THREAD_VARS}


# ----- local -----------------------------------------------------------------------------------------

def _init_worker(parent_pid: int, env: dict[str, str]) -> None:
    """In each local worker: the thread settings, Ctrl-C left to the driver, and exit when the
    driver is gone (``kill -9`` of the driver must not leave cases running)."""
    os.environ.update(env)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                scratch = current_scratch()
                if scratch is not None:
                    shutil.rmtree(scratch, ignore_errors=True)
                os._exit(1)

    threading.Thread(target=watch, name="metatwin-sweep-orphan-watch", daemon=True).start()


def _stop(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down now, killing its workers (cases in flight are abandoned)."""
    procs = list(getattr(pool, "_processes", {}) .values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        try:
            p.kill()
        except (OSError, AttributeError):
            pass
    for p in procs:
        try:
            p.join(timeout=5)
        except (OSError, AttributeError, AssertionError):
            pass


def run_local(tasks: Sequence[CaseTask], workers: int, retries: int) -> Iterator[Outcome]:
    """The cases on ``workers`` spawned processes of this machine (see the module doc)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    pending = collections.deque(tasks)
    attempts: dict[str, int] = collections.Counter()
    env = thread_env()
    while pending:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(os.getpid(), env))
        inflight: dict[Future[CaseResult], CaseTask] = {}
        broken: list[CaseTask] = []
        clean = False
        try:
            while (pending or inflight) and not broken:
                while pending and len(inflight) < workers:
                    task = pending.popleft()
                    attempts[task.id] += 1
                    try:
                        inflight[pool.submit(run_case, task)] = task
                    except BrokenProcessPool:
                        broken.append(task)
                        break
                if not inflight:
                    break
                done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                for fut in done:
                    task = inflight.pop(fut)
                    try:
                        res = fut.result()
                    except BrokenProcessPool:
                        broken.append(task)
                        continue
                    except Exception as exc:  # the task could not even be sent or returned
                        yield Outcome(task, None, attempts[task.id], "error", one_line(exc))
                        continue
                    yield Outcome(task, res, attempts[task.id])
            if broken:  # every case in flight when the pool broke is charged an attempt
                broken.extend(inflight.values())
                inflight.clear()
                requeue = []
                for task in broken:
                    if attempts[task.id] > retries:
                        yield Outcome(task, None, attempts[task.id], "worker",
                                      f"the worker died in each of {attempts[task.id]} attempts")
                    else:
                        requeue.append(task)
                pending.extendleft(reversed(requeue))
            clean = not broken
        finally:
            if clean:  # every case finished: let the workers exit on their own
                pool.shutdown(wait=True)
            else:  # interrupted, or a worker died: stop the rest now
                _stop(pool)


# ----- ray -------------------------------------------------------------------------------------------

def _ray_failure(exc: BaseException) -> str:
    """``worker`` for a worker or node that died (retries spent), else ``error``."""
    import ray.exceptions as rex

    died = tuple(getattr(rex, n) for n in ("WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError",
                                           "ObjectLostError", "OwnerDiedError") if hasattr(rex, n))
    return "worker" if isinstance(exc, died) else "error"


def run_ray(tasks: Sequence[CaseTask], workers: int, retries: int, address: str = "") -> Iterator[Outcome]:
    """The cases as Ray tasks (see the module doc); at most ``workers`` in flight."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--engine ray needs Ray: pip install 'metatwin[cluster]' (or pip install 'ray>=2.40')") \
            from None
    started, tmp = False, None
    if not ray.is_initialized():
        opts: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
        saved = {k: os.environ.get(k) for k in (*THREAD_VARS, NICENESS)}
        try:
            if address:
                ray.init(address=address, **opts)
            else:
                # the local Ray's processes inherit this environment (a runtime_env would cost a
                # runtime-env agent per worker); Ray's sockets live in its temp folder: a short path
                os.environ.update(thread_env())
                os.environ.setdefault(NICENESS, "0")
                tmp = tempfile.mkdtemp(prefix="mtray-", dir="/tmp" if os.path.isdir("/tmp") else None)
                ray.init(num_cpus=workers, include_dashboard=False, _temp_dir=tmp, **opts)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
            where = f"the Ray cluster at {address}" if address else "a local Ray"
            raise ConfigError(f"--engine ray: cannot start or join {where} ({one_line(exc)})") from None
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        started = True
    remote = ray.remote(run_case).options(num_cpus=1, max_retries=retries, retry_exceptions=False)
    pending = collections.deque(tasks)
    inflight: dict[Any, CaseTask] = {}
    try:
        while pending or inflight:
            while pending and len(inflight) < workers:
                task = pending.popleft()
                inflight[remote.remote(task)] = task
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                task = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:
                    yield Outcome(task, None, None, _ray_failure(exc), one_line(exc))
                    continue
                yield Outcome(task, res, None)
    finally:
        for ref in inflight:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        if started:
            ray.shutdown()
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
