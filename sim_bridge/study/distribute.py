"""The study's evaluations on Dask distributed: a local cluster on this machine's cores, or a user's scheduler.

``esaf2c-study run`` and ``tune`` hand their closed-loop batches to :func:`map_tasks`. Without
``--scheduler`` it starts a ``LocalCluster`` with one single-threaded worker process per core
(the batches are numpy-bound, so processes, not threads); ``--scheduler tcp://HOST:PORT`` uses a
cluster the user started (``dask scheduler`` / ``dask worker``), whose workers must have this
package installed. Results come back in submission order, and every vehicle of a batch flies
independently of the others in it (its own seeds, its own controller state, per-vehicle arithmetic),
so the same seeds give the same numbers whatever the scheduler and the number of workers. The
progress bar counts completed tasks.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

log = logging.getLogger(__name__)

#: how long to try to reach a user's scheduler, s
CONNECT_TIMEOUT_S = 20.0


@contextlib.contextmanager
def cluster(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A Dask ``Client``: connected to ``scheduler``, else to a local cluster of ``workers`` (default: the cores).

    ``workers`` 0 runs everything in this process without Dask (yields None): for tiny runs and tests.
    """
    from dask.distributed import Client, LocalCluster  # here: distributed costs the CLI's start-up

    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger().level))

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
        with client:
            log.info("dask: %d worker(s) at %s", len(client.scheduler_info()["workers"]), scheduler)
            yield client
        return
    if workers == 0:
        yield None
        return
    n = workers or len(os.sched_getaffinity(0))
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.WARNING) as local, Client(local) as client:
        log.info("dask: local cluster of %d worker process(es)", n)
        yield client


def map_tasks(client: Any, fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], progress: bool = False,
              desc: str = "") -> list[Any]:
    """``fn(*task)`` for every task on ``client``'s workers, results in the tasks' order.

    ``client`` None runs them here, one after another (what a worker would do, for tests and tiny runs).
    """
    if client is None:
        return [fn(*t) for t in tasks]
    from dask.distributed import as_completed

    futures = [client.submit(fn, *t, pure=False) for t in tasks]
    bar = _bar(len(futures), desc) if progress else None
    try:
        for _ in as_completed(futures):
            if bar is not None:
                bar.update()
        return client.gather(futures)
    finally:
        if bar is not None:
            bar.close()


def worker_count(client: Any) -> int:
    """The workers ``client`` has (1 for None: everything runs here)."""
    return len(client.scheduler_info()["workers"]) if client is not None else 1


def chunks(n: int, parts: int) -> list[range]:
    """``range(n)`` cut into at most ``parts`` contiguous, nearly equal pieces."""
    parts = max(1, min(parts, n))
    edges = [round(i * n / parts) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(edges, edges[1:]) if b > a]


def _bar(total: int, desc: str) -> Any:
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, unit="task", leave=False)
