"""Executors for embarrassingly parallel jobs (basin grids, sweeps).

Three executors share one small interface (``submit(fn, arg)`` returning a
future, ``wait_any(futures)``, ``workers``, ``close()``):

- :class:`SerialExecutor` - in this process (tests, debugging);
- :class:`ProcessExecutor` - a local process pool, by default one worker per
  core (``os.cpu_count()``); the default everywhere;
- :class:`DaskExecutor` - an existing Dask cluster (``dask.distributed``),
  given by its scheduler address (``--executor dask --scheduler
  tcp://HOST:8786``) or by a ``Client``.

:func:`run_streaming` drives any of them: tasks are drawn *lazily* from an
iterator (so a task built late sees what earlier results taught, e.g. the
attractors found so far), at most ``workers * 2`` are in flight, and every
result is handed to ``on_result`` in the calling process as soon as it
arrives (the callers append it to their HDF5 file and flush, so an
interrupted job keeps everything finished).  A tqdm bar shows progress.

Task functions and their arguments must be picklable (top-level functions,
numpy arrays, plain dicts).  On a remote Dask cluster the workers need
hybridcont installed; basin chunks carry plain numeric tables and need no
problem files there.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from ..errors import InputError

__all__ = ["Task", "BARRIER", "WAIT", "SerialExecutor", "ProcessExecutor", "DaskExecutor", "make_executor",
           "run_streaming", "local_workers"]


def local_workers() -> int:
    """Cores usable by this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class Task:
    """A unit of work: ``arg`` (or a zero-argument callable building it at submission time).
    ``local=True`` runs it in the calling process (e.g. a small seeding chunk)."""

    arg: Any
    local: bool = False

    def build(self):
        return self.arg() if callable(self.arg) else self.arg


class _Barrier:
    def __repr__(self):
        return "BARRIER"


#: yield this from a task iterator to wait for every task in flight before drawing more
BARRIER = _Barrier()


class _Wait:
    def __repr__(self):
        return "WAIT"


#: yield this from a task iterator when no task is ready yet: the next result is awaited first
WAIT = _Wait()


class _Done:
    """A finished future (for local tasks and the serial executor)."""

    def __init__(self, fn, arg):
        self._exc = None
        try:
            self._value = fn(arg)
        except Exception as exc:  # re-raised by result()
            self._exc = exc
        # KeyboardInterrupt, the CLI's Terminated, SystemExit propagate at once: a serial run
        # interrupted inside a task must not go on with the tasks already drawn

    def result(self):
        if self._exc is not None:
            raise self._exc
        return self._value

    def done(self):
        return True


class SerialExecutor:
    """Runs every task at once in this process."""

    name = "serial"
    workers = 1

    def submit(self, fn, arg):
        return _Done(fn, arg)

    def wait_any(self, futures):
        done = [f for f in futures if f.done()]
        return done, [f for f in futures if not f.done()]

    def close(self):
        pass


def _watch_parent(parent_pid: int):  # pragma: no cover - runs in a worker
    import time

    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(0.5)


def _worker_init(parent_pid: int, deathsig: bool):  # pragma: no cover - runs in a worker
    """Initializer of every pool worker: the worker ends with its parent.

    On Linux the kernel kills the worker when its parent ends, however it ends (SIGKILL
    included; ``prctl(PR_SET_PDEATHSIG)``); elsewhere a watchdog thread polls the parent.
    Ctrl-C is left to the parent (which ends the pool); SIGTERM ends the worker at once."""
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
    if deathsig and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent ended before this worker started
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="parent-watchdog").start()


class ProcessExecutor:
    """A local process pool (``concurrent.futures``).  The start method defaults to ``fork`` on
    Linux (workers inherit the compiled kernels: no start-up cost) and ``spawn`` elsewhere.

    Workers end with their parent (SIGINT, SIGTERM or SIGKILL of the parent: see
    :func:`_worker_init`), and :meth:`close` with tasks still running (an error, Ctrl-C)
    terminates them instead of waiting.  Usable as a context manager."""

    name = "process"

    def __init__(self, workers: int | None = None, start_method: str | None = None):
        import concurrent.futures as cf
        import multiprocessing as mp
        import threading

        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise InputError(f"--workers must be a positive integer (got {workers!r})")
        self.workers = workers or local_workers()
        self._cf = cf
        if start_method is None:
            start_method = "fork" if sys.platform.startswith("linux") else "spawn"
        # PR_SET_PDEATHSIG follows the thread that forks the worker: only safe from the main thread
        deathsig = threading.current_thread() is threading.main_thread()
        self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context(start_method),
                                            initializer=_worker_init, initargs=(os.getpid(), deathsig))
        self._futures = []

    def submit(self, fn, arg):
        fut = self._pool.submit(fn, arg)
        self._futures = [f for f in self._futures if not f.done()] + [fut]
        return fut

    def wait_any(self, futures):
        done, pending = self._cf.wait(list(futures), return_when=self._cf.FIRST_COMPLETED)
        return list(done), list(pending)

    def processes(self) -> list:
        """The worker processes alive now (multiprocessing.Process objects)."""
        return [p for p in list(getattr(self._pool, "_processes", {}).values()) if p.is_alive()]

    def terminate(self):
        """End the pool now: pending tasks are cancelled and running ones killed."""
        procs = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            try:
                p.terminate()
            except (OSError, ValueError, AttributeError):  # pragma: no cover - already gone
                pass
        for p in procs:
            try:
                p.join(timeout=2.0)
                if p.is_alive():  # pragma: no cover - SIGTERM ignored
                    p.kill()
                    p.join(timeout=2.0)
            except (OSError, ValueError, AttributeError, AssertionError):  # pragma: no cover
                pass

    def close(self):
        if any(not f.done() for f in self._futures):
            self.terminate()
        else:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.terminate()
        else:
            self.close()
        return False


class DaskExecutor:
    """Tasks on a Dask cluster: ``DaskExecutor(scheduler="tcp://host:8786")`` or ``DaskExecutor(client=c)``."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, client=None, timeout: str = "10s"):
        try:
            import distributed
        except ImportError:
            raise InputError("the dask executor needs dask.distributed; install it with "
                             "pip install 'hybridcont[dask]'") from None
        self._distributed = distributed
        self._own = client is None
        if client is None:
            if not scheduler:
                raise InputError("--executor dask needs --scheduler ADDRESS (e.g. tcp://127.0.0.1:8786)")
            try:
                client = distributed.Client(scheduler, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot connect to the Dask scheduler at {scheduler} ({exc}); check the "
                                 f"address and that the scheduler runs") from None
        self.client = client
        try:
            nthreads = client.nthreads()
            self.workers = max(1, sum(nthreads.values()))
        except Exception:  # pragma: no cover
            self.workers = 1

    def submit(self, fn, arg):
        return self.client.submit(fn, arg, pure=False)

    def wait_any(self, futures):
        res = self._distributed.wait(list(futures), return_when="FIRST_COMPLETED")
        return list(res.done), list(res.not_done)

    def close(self):
        if self._own:
            self.client.close()


def make_executor(kind: str = "process", *, workers: int | None = None, scheduler: str | None = None, client=None):
    """Executor by name: ``process`` (default, all local cores), ``serial`` or ``dask``."""
    kind = (kind or "process").lower()
    if kind == "process":
        if scheduler:
            raise InputError("--scheduler is only used with --executor dask")
        if workers == 1:
            return SerialExecutor()
        return ProcessExecutor(workers)
    if kind == "serial":
        return SerialExecutor()
    if kind == "dask":
        return DaskExecutor(scheduler=scheduler, client=client)
    raise InputError(f"unknown executor '{kind}'; use process, serial or dask")


def run_streaming(executor, fn: Callable, tasks: Iterable, on_result: Callable, *, total: int | None = None,
                  progress: bool = True, desc: str = "", unit: str = "it", max_in_flight: int | None = None):
    """Run ``fn(task.build())`` for every :class:`Task` of ``tasks`` on ``executor``.

    ``on_result(result)`` is called in this process for every result, in completion order,
    and returns the amount of progress made (for the bar; None counts 1).  ``BARRIER`` items
    in ``tasks`` wait for every task in flight.  On an error or KeyboardInterrupt the tasks
    still pending are cancelled and the exception propagates (results already handed to
    ``on_result`` are kept by the caller)."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=False)
    limit = max_in_flight or max(2, 2 * getattr(executor, "workers", 1))
    it = iter(tasks)
    pending = []
    exhausted = False
    blocked = False
    waiting_one = False

    def handle(fut):
        r = fut.result()
        step = on_result(r)
        if bar is not None:
            bar.update(1 if step is None else step)

    try:
        while True:
            while not exhausted and not blocked and len(pending) < limit:
                try:
                    t = next(it)
                except StopIteration:
                    exhausted = True
                    break
                if t is BARRIER:
                    blocked = bool(pending)
                    waiting_one = False
                    continue
                if t is WAIT:
                    if not pending:
                        raise RuntimeError("task iterator waits for a result but no task is in flight")
                    blocked = True
                    waiting_one = True
                    break
                if not isinstance(t, Task):
                    t = Task(t)
                if t.local:
                    handle(_Done(fn, t.build()))
                    continue
                pending.append(executor.submit(fn, t.build()))
            if not pending:
                if exhausted:
                    break
                blocked = False
                continue
            done, pending = executor.wait_any(pending)
            for fut in done:
                handle(fut)
            if blocked and (not pending or waiting_one):
                blocked = False
    except BaseException:
        for fut in pending:
            try:
                fut.cancel()
            except Exception:  # pragma: no cover
                pass
        raise
    finally:
        if bar is not None:
            bar.close()
