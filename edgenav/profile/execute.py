"""Running units of work: in this process, in a local process pool, or on a Dask cluster.

Every executor runs the same ``(key, function, args)`` tasks and returns results by key, so the
numbers never depend on which one ran them (each unit fixes its own threads and slots). Results
come back to the driver, which alone writes them (atomically) to the results folder: a worker
needs no access to it, and a kill loses at most the units in flight.

    --workers N                  N spawned processes on this machine (0 or 1: this process)
    --scheduler tcp://HOST:PORT  a running dask.distributed scheduler (``dask scheduler``)
"""

from __future__ import annotations

import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

from tqdm import tqdm

from edgenav.errors import EdgeNavError
from edgenav.profile.worker import call

Task = tuple[str, Callable, tuple]


class Serial:
    name = "this process"

    def run(self, tasks: list[Task]) -> Iterator[tuple[str, object]]:
        for task in tasks:
            yield call(task)

    def close(self) -> None:
        pass


class Pool:
    """Spawned worker processes (no fork: the driver may hold torch's thread pools)."""

    def __init__(self, workers: int):
        self.name = f"{workers} local processes"
        self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))

    def run(self, tasks: list[Task]) -> Iterator[tuple[str, object]]:
        futures = [self.pool.submit(call, t) for t in tasks]
        try:
            for done in as_completed(futures):
                yield done.result()
        finally:
            for f in futures:
                f.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class DaskCluster:
    """Tasks fan out to a dask.distributed cluster's workers."""

    def __init__(self, address):
        try:
            from distributed import Client
        except ImportError:
            raise EdgeNavError(
                "--scheduler needs dask.distributed (pip install distributed)"
            ) from None
        try:
            self.client = Client(address, timeout="10s")
        except (OSError, TimeoutError, ValueError) as err:
            raise EdgeNavError(f"--scheduler {address}: cannot connect ({err})") from None
        self.name = f"Dask scheduler {self.client.scheduler.address}"

    def run(self, tasks: list[Task]) -> Iterator[tuple[str, object]]:
        from distributed import as_completed as dask_completed

        futures = self.client.map(call, tasks, pure=False)
        try:
            for done in dask_completed(futures):
                yield done.result()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        self.client.close()


def make_executor(workers: int = 1, scheduler=None):
    """``scheduler`` (an address or a ``distributed`` cluster object) wins over ``workers``."""
    if scheduler is not None:
        return DaskCluster(scheduler)
    return Pool(workers) if workers > 1 else Serial()


def run_tasks(executor, tasks: list[Task], store, desc: str) -> None:
    """Run the tasks the store does not hold yet; each result is saved as it arrives. A line on
    stderr says what a phase ran and how long it took (the bar shows only on a terminal)."""
    todo, seen = [], set()
    for t in tasks:
        if t[0] not in seen and not store.has(t[0]):
            todo.append(t)
        seen.add(t[0])
    if not todo:
        return
    bar = tqdm(
        total=len(todo), desc=desc, unit="unit", file=sys.stderr, disable=None, dynamic_ncols=True
    )
    t0, ran = time.perf_counter(), 0
    try:
        for key, result in executor.run(todo):
            store.save(key, result)
            bar.update(1)
            ran += 1
    finally:
        bar.close()
    done = f"{ran} units ({len(seen) - len(todo)} already done)"
    print(f"{desc}: {done} in {time.perf_counter() - t0:.0f} s on {executor.name}", file=sys.stderr)
