"""Where the samples run: in this process, on a local Dask cluster, or on a remote one.

``scheduler``:

``"local"`` (default)
    Measures one run (the nominal plant) and picks: in this process when the whole study
    is estimated below :data:`SYNC_BELOW_S` seconds of work or the machine has one core
    (a cluster's start-up would cost more than it saves), otherwise a
    ``distributed.LocalCluster`` with one single-threaded worker process per core.
``"synchronous"``
    Always in this process.
``"processes"``
    Always a LocalCluster (``workers`` processes, default one per core).
``"tcp://HOST:PORT"``
    An existing cluster started with ``dask scheduler`` and ``dask worker``; the workers
    need servotune importable.

Samples go to the workers in chunks of contiguous indices carrying at least
:data:`MIN_TASK_S` of work each, and come back as they finish. Dask re-runs the chunks of
a worker that died, so a study completes as long as one worker is left.

A worker runs its task in one thread and its event loop in another, and every periodic
callback of the loop takes the interpreter lock from the task. The workers of a local
cluster therefore run without Dask's statistical profiler, which every 10 ms walks the
running task's stack (it made the virtual rig's pure-Python loop about 10 % slower in a
worker than in this process), and check their event loop's health every 200 ms instead of
every 20 ms (about 1.5 %): :data:`WORKER_CONFIG`. A remote cluster's workers keep their own
settings; start them with ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False`` and
``DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL=200ms`` for the same effect.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

__all__ = ["Engine", "open_engine", "chunks", "MIN_TASK_S", "SYNC_BELOW_S", "DASK_EXTRA",
           "WORKER_CONFIG", "require_dask"]

#: least work per task (s): Dask's per-task cost is around a millisecond, so 50 ms keeps
#: the scheduling overhead near 2 %
MIN_TASK_S = 0.05
#: below this much estimated work (s) the local default runs in this process (a two-worker
#: LocalCluster takes about 2-3 s to start and warm up on the 2-core build machine)
SYNC_BELOW_S = 4.0
#: Dask settings of the workers of a local cluster: no statistical profiler, a slower
#: event-loop health check (see above)
WORKER_CONFIG = {"distributed": {"worker": {"profile": {"enabled": False}},
                                 "admin": {"tick": {"interval": "200ms"}}}}
#: install hint for the optional engine
DASK_EXTRA = "pip install 'servotune[dask]'"


def require_dask(what: str = "--scheduler") -> Any:
    """Import ``distributed`` or raise ValueError naming the optional extra."""
    try:
        # optional dependency (servotune[dask]): loaded on use
        import distributed
    except ImportError:
        raise ValueError(f"{what}: the Dask engine needs the optional dependency "
                         f"dask[distributed] ({DASK_EXTRA})") from None
    return distributed


def chunks(missing: np.ndarray, size: int) -> list[np.ndarray]:
    """Split sorted sample indices into runs of consecutive indices of at most ``size``."""
    missing = np.asarray(missing, dtype=np.int64)
    if missing.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(missing) != 1) + 1
    out: list[np.ndarray] = []
    for run in np.split(missing, breaks):
        for k in range(0, run.size, size):
            out.append(run[k:k + size])
    return out


def chunk_size(seconds_per_sample: float, n_missing: int, workers: int) -> int:
    """Samples per task: >= :data:`MIN_TASK_S` of work, ~4 tasks per worker, <= 10x minimum."""
    per = max(float(seconds_per_sample), 1e-6)
    c_min = max(1, math.ceil(MIN_TASK_S / per))
    c_bal = max(1, math.ceil(n_missing / (4 * max(1, workers))))
    return int(max(c_min, min(c_bal, 10 * c_min)))


class Engine:
    """Runs ``fn(*args)`` tasks and yields ``(key, result)`` as they finish.

    Attributes
    ----------
    name : str
        "synchronous", "local cluster" or the scheduler address.
    workers : int
        Worker processes (1 in process).
    dashboard : str or None
        The Dask dashboard link, when there is one.
    """

    def __init__(self, name: str, workers: int, client: Any = None, cluster: Any = None,
                 dashboard: str | None = None) -> None:
        self.name = name
        self.workers = workers
        self.client = client
        self.cluster = cluster
        self.dashboard = dashboard
        self._futures: list[Any] = []

    def run(self, fn: Callable, tasks: Iterable[tuple[str, tuple]]) -> Iterator[tuple[str, Any]]:
        """Yield ``(key, fn(*args))`` for each ``(key, args)`` as the results arrive."""
        if self.client is None:
            for key, args in tasks:
                yield key, fn(*args)
            return
        # optional dependency (servotune[dask]): loaded on use
        from distributed import as_completed

        tasks = list(tasks)
        futs = [self.client.submit(fn, *args, key=key, pure=False) for key, args in tasks]
        self._futures = futs
        keys = {f.key: key for f, (key, _) in zip(futs, tasks, strict=True)}
        for fut in as_completed(futs, loop=self.client.loop):
            result = fut.result()
            yield keys[fut.key], result
            fut.release()

    def warm(self, fn: Callable, *args: Any) -> None:
        """Run ``fn(*args)`` once on every worker (imports, compiled kernels); no-op here."""
        if self.client is not None:
            self.client.run(fn, *args)

    def map(self, fn: Callable, items: Iterable) -> list:
        """``[fn(x) for x in items]`` on the engine, results in order (for the swarm)."""
        items = list(items)
        if self.client is None:
            return [fn(x) for x in items]
        return self.client.gather(self.client.map(fn, items, pure=False))

    def cancel(self) -> None:
        if self.client is not None and self._futures:
            try:
                self.client.cancel(self._futures)
            except Exception:  # the cluster may already be gone: nothing to cancel then
                pass
        self._futures = []

    def close(self) -> None:
        """Cancel what is left; stop a cluster this engine started (never a remote one)."""
        self.cancel()
        if self.client is not None:
            try:
                self.client.close()
            finally:
                if self.cluster is not None:
                    self.cluster.close()
        self.client = self.cluster = None

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _quiet_dask() -> None:
    # a worker lost mid-study is expected and handled: no log storm on the user's terminal
    for name in ("distributed", "distributed.worker", "distributed.scheduler",
                 "distributed.nanny", "distributed.core", "distributed.client",
                 "distributed.comm", "distributed.batched"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def check_scheduler(scheduler: str | None) -> str:
    """Validate a ``--scheduler`` value (no connection yet)."""
    s = "local" if scheduler is None else str(scheduler).strip()
    if s in ("local", "synchronous", "processes"):
        return s
    if s.startswith("tcp://"):
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from urllib.parse import urlsplit

        parts = urlsplit(s)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.hostname and port:
            return s
    raise ValueError(f"--scheduler: expected local, synchronous, processes or "
                     f"tcp://HOST:PORT, got {scheduler!r}")


def connect(address: str, timeout: float = 3.0) -> Engine:
    """An Engine on the cluster at ``address``; ValueError naming it if unreachable."""
    require_dask()
    # optional dependency (servotune[dask]): loaded on use
    from distributed import Client

    _quiet_dask()
    try:
        client = Client(address, timeout=f"{timeout}s", set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise ValueError(f"--scheduler: cannot reach the Dask scheduler at {address} "
                         f"within {timeout:g} s ({type(e).__name__})") from None
    n = len(client.scheduler_info().get("workers", {}))
    if n == 0:
        try:
            client.wait_for_workers(1, timeout=timeout)
        except (TimeoutError, OSError):
            client.close()
            raise ValueError(f"--scheduler: the Dask scheduler at {address} has no "
                             "workers") from None
        n = len(client.scheduler_info().get("workers", {}))
    return Engine(address, n, client=client, dashboard=client.dashboard_link)


def local_cluster(workers: int | None = None) -> Engine:
    """An Engine on a new LocalCluster of ``workers`` single-threaded processes."""
    require_dask()
    # optional dependency (servotune[dask]): loaded on use
    import dask.config
    from distributed import Client, LocalCluster

    _quiet_dask()
    n = int(workers or os.cpu_count() or 1)
    try:
        import bokeh  # noqa: F401  (the dashboard needs it; without it, no dashboard)

        dash: str | None = "127.0.0.1:0"
    except ImportError:
        dash = None
    # config= goes to each worker's nanny, which hands it to the worker process in place
    # of this process' settings (a shallow merge): hence the whole configuration, deep-merged
    config = dask.config.merge(dask.config.config, WORKER_CONFIG)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=dash, silence_logs=logging.CRITICAL,
                           host="127.0.0.1", config=config)
    client = Client(cluster, set_as_default=False)
    return Engine("local cluster", n, client=client, cluster=cluster,
                  dashboard=client.dashboard_link if dash else None)


def open_engine(scheduler: str | None, *, workers: int | None = None,
                estimate_s: float = math.inf) -> Engine:
    """The engine a ``--scheduler`` value names (see the module docstring).

    Parameters
    ----------
    scheduler : str or None
        "local" (default), "synchronous", "processes" or "tcp://HOST:PORT".
    workers : int, optional
        Worker processes of a local cluster (default: one per core).
    estimate_s : float
        Estimated work of the whole study (s), for the "local" choice.
    """
    s = check_scheduler(scheduler)
    if s.startswith("tcp://"):
        return connect(s)
    if workers is not None and workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {workers}")
    cores = os.cpu_count() or 1
    if s == "synchronous" or (s == "local" and (estimate_s < SYNC_BELOW_S or cores < 2
                                                or workers == 1)):
        return Engine("synchronous", 1)
    return local_cluster(workers or cores)
