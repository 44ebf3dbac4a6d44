"""Dask cluster of the sweeps: a local cluster of worker processes, or a Client
connected to an existing scheduler (``cluster.address``).

``distributed`` is imported inside the functions only, so stages that never
start a cluster (``stage=slop``) do not pay for its import.
"""
from __future__ import annotations

import logging
from contextlib import contextmanager

from .config import ConfigError


class ClusterUnreachable(ConfigError):
    """``cluster.address`` names no scheduler that answers (a configuration error:
    the runner prints it without a traceback)."""


class ClusterHasNoWorkers(ConfigError):
    """The scheduler at ``cluster.address`` answers but no worker joined it
    within ``cluster.connect_timeout`` (its tasks would wait forever)."""


@contextmanager
def connect(cfg, preload=(), echo=print):
    """Context manager yielding a ``distributed.Client``.

    ``cluster.address`` null: a ``LocalCluster`` closed when the block ends,
    of ``cluster.n_workers`` threads in this process (``cluster.processes``
    false, the default: the kernels release the GIL, so threads run on all the
    cores with nothing to start, no kernel to load twice and no result to
    pickle; a task that fails is retried, and a run killed as a whole resumes
    from its store), or of ``cluster.n_workers`` worker processes with one
    thread each (``cluster.processes`` true: a worker that dies is replaced by
    its nanny and its task rerun; ``preload``: modules they import as they
    start). ``cluster.address = tcp://HOST:PORT``: a Client of that scheduler
    (its workers must have this package installed); a scheduler that does not
    answer within ``cluster.connect_timeout`` seconds raises
    ``ClusterUnreachable`` naming the address; one with no worker is waited
    for as long again for its first worker (``echo`` says so), then refused
    with ``ClusterHasNoWorkers``.
    """
    from distributed import Client, LocalCluster

    # imported after Hydra set up the root logger, distributed's loggers propagate
    # to it at INFO: keep them to warnings and errors
    logging.getLogger("distributed").setLevel(logging.WARNING)
    address = cfg.cluster.address
    if address:
        timeout = float(cfg.cluster.connect_timeout)
        try:
            client = Client(str(address), timeout=f"{timeout}s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ClusterUnreachable(
                f"cluster.address={address!r}: no dask scheduler answered within {timeout:g} s "
                f"({type(exc).__name__}: {exc}). Start one there (`dask scheduler`, then "
                f"`dask worker {address}`), fix the address, or set cluster.address=null for a "
                f"local cluster (cluster.n_workers {'processes' if cfg.cluster.processes else 'threads of this process'})") from None
        with client:
            _wait_for_a_worker(client, address, timeout, echo)
            yield client
        return
    # the dashboard on any free port (never a clash with another run's); the workers' own logs
    # silenced: a task's error comes back to the client as its exception, and what workers log while
    # the cluster is torn down after Ctrl-C is noise
    import dask

    n = int(cfg.cluster.n_workers)
    if cfg.cluster.processes:
        kwargs = dict(n_workers=n, threads_per_worker=1, processes=True, preload=list(preload))
    else:
        kwargs = dict(n_workers=1, threads_per_worker=n, processes=False)
    with dask.config.set(LOCAL_HOUSEKEEPING):  # read as the scheduler and workers are made: set only meanwhile
        cluster = LocalCluster(dashboard_address=":0", silence_logs=logging.CRITICAL, **kwargs)
    with cluster:
        with Client(cluster, set_as_default=False) as client:
            yield client


#: distributed's periodic housekeeping in a local cluster, which shares the
#: machine's cores with the tasks it runs: no statistical profile of the
#: workers' threads (sampled every 10 ms for the dashboard's profile page),
#: the event loop's health check every 200 ms instead of 20 ms (it still warns
#: of a loop blocked for seconds) and the dashboard's system monitor every 2 s
#: instead of 0.5 s. Idle, a cluster of two worker threads used 4.6 % of a
#: core with distributed's defaults (0.36-0.37 core-seconds in 8 s), 1.3 %
#: with these (0.10-0.11), on the 2-core machine of docs/speed.md, where a
#: sweep's two kernel threads take turns with it. Worker processes
#: (``cluster.processes``) get the same settings from their nanny. They are
#: set only while the cluster is made (its scheduler and workers read them
#: then), so the caller's dask configuration is its own again while the
#: cluster runs; a scheduler at ``cluster.address`` keeps its own.
LOCAL_HOUSEKEEPING = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "200ms",
    "distributed.admin.system-monitor.interval": "2s",
}


def _wait_for_a_worker(client, address, timeout: float, echo) -> None:
    """Return once the scheduler has a worker; wait up to ``timeout`` s for the
    first, saying so, then raise ``ClusterHasNoWorkers``."""
    if client.scheduler_info().get("workers"):
        return
    echo(f"[   cluster] the scheduler at cluster.address={address!r} has no workers: waiting up to "
         f"{timeout:g} s (cluster.connect_timeout) for one to join")
    try:
        client.wait_for_workers(1, timeout=timeout)
    except TimeoutError:
        raise ClusterHasNoWorkers(
            f"cluster.address={address!r}: the dask scheduler there has no workers (none joined within "
            f"cluster.connect_timeout={timeout:g} s), so no task could run. Start one (`dask worker {address} "
            f"--nthreads 1`, on a machine with this package installed), raise cluster.connect_timeout to wait "
            f"longer, or set cluster.address=null for a local cluster") from None


def probe(cfg, echo=print) -> None:
    """Reach ``cluster.address`` (if set) once and let go: a scheduler that does
    not answer, or has no worker, is refused before anything is written."""
    if cfg.cluster.address:
        with connect(cfg, echo=echo):
            pass


def quiet_shutdown() -> None:
    """Before closing the cluster after Ctrl-C: silence what distributed would
    print about the connections and workers it tears down (one message for the
    user, not fifty lines of tracebacks)."""
    for name in ("distributed", "tornado", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


def describe(client) -> str:
    """One phrase for summaries: ``2 local worker threads``, ``2 local worker
    processes`` or ``3 workers at tcp://...`` (counting the threads that run tasks)."""
    threads = client.nthreads()
    n = sum(threads.values())
    if client.cluster is not None:
        kind = "threads" if len(threads) == 1 and n > 1 else "processes" if len(threads) > 1 else "thread"
        return f"{n} local worker {kind}"
    return f"{n} worker threads at {client.scheduler.address}"
