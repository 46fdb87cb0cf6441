"""Where many twin runs go: a local process pool, or a Dask distributed cluster a lab has.

:func:`mapper` gives a ``map(f, items) -> list`` for the duration of a ``with`` block:

- no scheduler: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes
  (one process runs in place, with no pool at all);
- ``scheduler="tcp://HOST:8786"``: a ``distributed.Client`` of that scheduler (the
  ``[dask]`` extra), whose workers run the items;
- ``scheduler=<a distributed.LocalCluster or Client>``: that one (tests, notebooks).

Each worker keeps its own cache of flow fields and transport matrices, so a configuration is
built once per worker, not once per run.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

from ..errors import AerosafeError

Mapper = Callable[[Callable, Any], list]


class SchedulerError(AerosafeError, RuntimeError):
    """A Dask scheduler that cannot be used."""


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


@contextmanager
def mapper(scheduler: Any = None, workers: int | None = None) -> Iterator[Mapper]:
    if scheduler is None:
        workers = workers or default_workers()
        if workers <= 1:
            yield lambda f, items: [f(x) for x in items]
            return
        with ProcessPoolExecutor(max_workers=workers) as pool:
            yield lambda f, items: list(pool.map(f, list(items)))
        return
    client, owned = _client(scheduler)
    try:
        def run(f, items):
            futures = client.map(f, list(items), pure=False)
            return client.gather(futures)

        yield run
    finally:
        if owned:
            client.close()


def _client(scheduler: Any):
    try:
        from distributed import Client
    except ImportError:
        raise SchedulerError("a Dask scheduler needs the distributed package: "
                             "pip install 'aerosafe-daq[dask]'") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    if isinstance(scheduler, str):
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
            raise SchedulerError(f"--scheduler {scheduler!r}: write tcp://HOST:PORT")
        try:
            return Client(scheduler, timeout="10s"), True
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(f"--scheduler {scheduler}: cannot reach it "
                                 f"({str(exc).splitlines()[0]})") from None
    return Client(scheduler), True
