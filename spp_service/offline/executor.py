"""Where the off-line stage's batches run: in-process, a local process pool, or Dask.

The off-line stage (the Problem-1 sweep, the Nelder–Mead search of Section
2.2.3) is cut into *batches* of simulations — a batch per task or per group of
situations, never a task per simulation — and each batch is one call
``fn(item)``. A :class:`BatchExecutor` maps ``fn`` over the items and returns
the results in input order, whichever machine did the work.

Determinism is the caller's side of the bargain: every item carries its own
seed, derived with :func:`batch_seed` / :func:`batch_seeds` from the run seed
and the batch index (numpy ``SeedSequence`` with a spawn key), so a batch's
result depends only on the item, never on which worker ran it or how many
workers there were. The executors only have to keep the order.

Three executors, chosen by :func:`open_executor`:

- :class:`InlineExecutor` — in this process (``workers=1``; debugging, tests).
- :class:`ProcessPoolBatchExecutor` — a local pool, all cores by default
  (``concurrent.futures.ProcessPoolExecutor``, ``spawn`` start method so that
  threads of the parent (Zenoh, Dask, logging) can never deadlock a child;
  ``fork`` for a one-thread command whose children start from its imports).
- :class:`DaskBatchExecutor` — a Dask cluster (``distributed.Client``) at a
  scheduler address such as ``tcp://scheduler:8786``, or, with ``dask="local"``,
  a ``LocalCluster`` of its own (processes, loopback only, dashboard off) that
  is shut down on :meth:`close` — for tests and benchmarks.

Scheduling is paid per *chunk*, not per item: the pool and Dask cut a map's
items into contiguous chunks (about :data:`CHUNKS_PER_WORKER` per worker, so
the tail stays balanced) and each chunk is one task that runs its items one
after the other and returns their results in order. A task's round trip (a
few milliseconds on Dask) and its serialisation are then paid a handful of
times per map instead of once per item, and an object that several items of
a chunk share (the same simulation spec, the cell inside it) is pickled once
per chunk: pickle's memo writes it once and refers back to it.

``fn`` and the items must be picklable: a module-level function (or a
``functools.partial`` of one) and plain data. Every executor is a context
manager and :meth:`close` is idempotent; after it no worker process and no
thread of the executor is left running.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import itertools
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Generic, Protocol, Self, TypeVar, runtime_checkable

import numpy as np

from spp_service.errors import ConfigError, SppError

__all__ = [
    "CHUNKS_PER_WORKER",
    "LOCAL_CLUSTER",
    "MAX_SCHEDULING_SHARE",
    "BatchExecutor",
    "DaskBatchExecutor",
    "ExecutorClosedError",
    "InlineExecutor",
    "ProcessPoolBatchExecutor",
    "SeededBatch",
    "available_cores",
    "batch_seed",
    "batch_seeds",
    "batch_units",
    "chunk_bounds",
    "map_seeded",
    "open_executor",
    "run_seeded",
]

T = TypeVar("T")
R = TypeVar("R")
S = TypeVar("S")

#: The ``dask`` value that asks for a private ``LocalCluster`` instead of an address.
LOCAL_CLUSTER = "local"


#: How many chunks per worker a map is cut into (module docstring): enough that a slow
#: chunk at the end leaves the other workers idle for a quarter of a share at most.
CHUNKS_PER_WORKER = 4


def chunk_bounds(items: int, workers: int, per_worker: int = CHUNKS_PER_WORKER) -> list[int]:
    """Boundaries ``[0, b1, ..., items]`` of contiguous chunks of ``items`` items.

    ``min(items, workers * per_worker)`` chunks whose sizes differ by at most one
    (the larger first); no chunk is empty. ``items == 0`` gives ``[0]``.

    Raises:
        ConfigError: a negative ``items`` or a ``workers`` or ``per_worker`` below 1.
    """
    if items < 0 or workers < 1 or per_worker < 1:
        raise ConfigError(
            f"need items >= 0, workers >= 1 and per_worker >= 1, got {items}, {workers}, "
            f"{per_worker}"
        )
    count = min(items, workers * per_worker)
    if count == 0:
        return [0]
    size, extra = divmod(items, count)
    bounds = [0]
    for c in range(count):
        bounds.append(bounds[-1] + size + (1 if c < extra else 0))
    return bounds


@dataclass(frozen=True)
class _Chunk(Generic[T, R]):
    """Consecutive items of a map, run as one task (picklable)."""

    fn: Callable[[T], R]
    items: tuple[T, ...]


def _run_chunk(chunk: _Chunk[T, R]) -> list[R]:
    """Run a chunk's items in order; the first exception stops the chunk and propagates."""
    return [chunk.fn(item) for item in chunk.items]


def _chunked(fn: Callable[[T], R], items: Sequence[T], workers: int) -> list[_Chunk[T, R]]:
    bounds = chunk_bounds(len(items), workers)
    return [_Chunk(fn, tuple(items[a:b])) for a, b in itertools.pairwise(bounds)]


def _flatten(parts: Sequence[list[R]]) -> list[R]:
    return [result for part in parts for result in part]


#: The share of a batch's time that scheduling it (submit, serialise, send, gather) may cost.
MAX_SCHEDULING_SHARE = 0.05


def batch_units(
    units: int,
    unit_s: float,
    overhead_s: float,
    workers: int,
    max_share: float = MAX_SCHEDULING_SHARE,
) -> int:
    """How many work units (e.g. simulated tasks per robot) to put in one batch.

    ``units`` to do in all, each costing ``unit_s`` seconds of compute, and a
    per-batch scheduling cost of ``overhead_s`` seconds (measured on the
    executor: a task's round trip plus its serialisation). The answer is the
    smallest batch for which ``overhead_s <= max_share * batch * unit_s``
    (scheduling under 5 % of the work by default), so that the batches stay
    as many as possible for load balance; it is capped at
    ``ceil(units / workers)`` (every worker gets a batch), and is at least 1.
    When even that cap leaves scheduling above ``max_share``, the work is too
    small to spread and the cap is returned (the caller may run it in-process).

    Raises:
        ConfigError: non-positive ``units``, ``unit_s`` or ``workers``, a
            negative ``overhead_s``, or ``max_share`` outside (0, 1).
    """
    if units < 1 or workers < 1:
        raise ConfigError(f"units and workers must be >= 1, got {units} and {workers}")
    if not (unit_s > 0 and overhead_s >= 0 and 0 < max_share < 1):
        raise ConfigError(
            f"need unit_s > 0, overhead_s >= 0 and 0 < max_share < 1, got {unit_s}, "
            f"{overhead_s}, {max_share}"
        )
    cap = -(-units // workers)
    wanted = -(-overhead_s // (max_share * unit_s))  # ceil without float round-off surprises
    return int(max(1, min(cap, wanted)))


class ExecutorClosedError(SppError, RuntimeError):
    """``map`` was called on an executor after :meth:`BatchExecutor.close`."""


@runtime_checkable
class BatchExecutor(Protocol):
    """Maps a picklable function over batches; a context manager.

    ``map`` returns ``[fn(item) for item in items]`` — the results in input
    order — and re-raises the first (in input order) exception of a batch.
    """

    @property
    def workers(self) -> int:
        """How many batches can run at the same time (processes or Dask threads)."""
        ...

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


def available_cores() -> int:
    """The number of cores this process may run on (CPU affinity; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def batch_seed(run_seed: int, index: int, stream: int = 0) -> int:
    """The seed of batch ``index`` of a run, a 63-bit non-negative integer.

    Derived with ``numpy.random.SeedSequence(run_seed, spawn_key=(stream,
    index))``, so batches are statistically independent of each other and of
    the run's other streams (``stream`` 0 for the search, 1 for the fresh
    re-estimate, ...), and the value depends only on ``(run_seed, stream,
    index)`` — never on the executor or the number of workers.

    Raises:
        ConfigError: ``run_seed``, ``stream`` or ``index`` is negative.
    """
    for name, value in (("run_seed", run_seed), ("stream", stream), ("index", index)):
        if value < 0:
            raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
    sequence = np.random.SeedSequence(run_seed, spawn_key=(stream, index))
    state = sequence.generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(1))


def batch_seeds(run_seed: int, count: int, stream: int = 0) -> list[int]:
    """Seeds of batches ``0 .. count-1`` of a run (see :func:`batch_seed`).

    Raises:
        ConfigError: ``count`` or ``run_seed`` or ``stream`` is negative.
    """
    if count < 0:
        raise ConfigError(f"count must be a non-negative integer, got {count!r}")
    return [batch_seed(run_seed, index, stream) for index in range(count)]


class _ExecutorBase:
    """Context-manager plumbing and the closed flag shared by the executors."""

    _closed: bool = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ExecutorClosedError(f"{type(self).__name__} is closed")

    def close(self) -> None:
        self._closed = True


class InlineExecutor(_ExecutorBase):
    """Runs every batch in the calling process, one after the other."""

    @property
    def workers(self) -> int:
        return 1

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
        self._check_open()
        return [fn(item) for item in items]

    def __repr__(self) -> str:
        return "InlineExecutor()"


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProcessPoolBatchExecutor(_ExecutorBase):
    """A local process pool of ``workers`` processes (``spawn`` start method).

    The pool starts lazily on the first :meth:`map`, with no more processes
    than there are items, so a small run does not pay for idle workers; each
    map is cut into chunks (module docstring).
    Workers ignore SIGINT: on Ctrl-C the parent gets the KeyboardInterrupt,
    terminates the workers at once (a batch can take seconds) and re-raises.
    """

    def __init__(self, workers: int, start_method: str = "spawn") -> None:
        if workers < 1:
            raise ConfigError(f"workers must be at least 1, got {workers!r}")
        self._workers = workers
        self._context = multiprocessing.get_context(start_method)
        self._pool: ProcessPoolExecutor | None = None
        self._pool_size = 0

    @property
    def workers(self) -> int:
        return self._workers

    def _ensure_pool(self, wanted: int) -> ProcessPoolExecutor:
        size = min(self._workers, max(1, wanted))
        if self._pool is not None and self._pool_size >= size:
            return self._pool
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self._pool = ProcessPoolExecutor(
            max_workers=size, mp_context=self._context, initializer=_ignore_sigint
        )
        self._pool_size = size
        return self._pool

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
        self._check_open()
        if not items:
            return []
        pool = self._ensure_pool(len(items))
        futures = [pool.submit(_run_chunk, c) for c in _chunked(fn, items, self._pool_size)]
        try:
            return _flatten([_result(future) for future in futures])
        except Exception:
            for future in futures:
                future.cancel()
            raise
        except BaseException:  # KeyboardInterrupt, SystemExit: stop now, not after the batch
            self._terminate()
            raise

    def _terminate(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # concurrent.futures has no public way to stop running work before 3.14
        # (terminate_workers); its process table is the only handle on the workers.
        processes: dict[int, Any] = getattr(pool, "_processes", None) or {}
        for process in list(processes.values()):
            process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        super().close()

    def __repr__(self) -> str:
        return f"ProcessPoolBatchExecutor(workers={self._workers})"


def _result(future: Future[R], wake_s: float = 0.2) -> R:
    """The future's result, waking every ``wake_s`` while it runs.

    Python runs a signal's handler in the main thread, but the kernel may hand
    a process's SIGINT to any of its threads; a main thread blocked in one
    long wait would then never see the Ctrl-C. Short waits let it.
    """
    while not future.done():
        wait([future], timeout=wake_s)
    return future.result()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT while child processes are started (they keep ignoring it).

    A terminal's Ctrl-C reaches the whole process group; only the parent
    should react (it closes the cluster, which stops the workers). A Python
    child started with SIGINT ignored does not install its KeyboardInterrupt
    handler. Outside the main thread signals cannot be changed: no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Connect to a Dask scheduler once and hang up; raise OSError if it is not there.

    ``distributed.Client`` leaves its event-loop thread running when it fails
    to connect, so the address is probed first on a private, closed-after-use
    event loop (any comm protocol Dask knows: tcp://, tls://, ...).
    """
    comm_module: Any = importlib.import_module("distributed.comm")

    async def probe() -> None:
        comm = await comm_module.connect(address, timeout=timeout_s)
        await comm.close()

    try:
        asyncio.run(probe())
    except (ValueError, TypeError) as exc:  # malformed address
        raise OSError(str(exc)) from exc


class DaskBatchExecutor(_ExecutorBase):
    """Batches on a Dask cluster through ``distributed.Client``.

    ``address`` is a scheduler address (``tcp://host:8786``) or
    :data:`LOCAL_CLUSTER`, which starts a private ``LocalCluster`` of
    ``workers`` single-threaded worker processes on 127.0.0.1 with the
    dashboard off; that cluster is closed with the executor. Tasks are
    submitted with ``pure=False`` (every call is its own task; a batch is
    never served from another run's cache), a chunk of items per task
    (module docstring).

    Raises:
        ConfigError: ``workers`` < 1, or the scheduler cannot be reached
            (the address is named in the message).
    """

    def __init__(self, address: str, workers: int | None = None, timeout_s: float = 10.0) -> None:
        # distributed is typed only in part; treat it as dynamic at this boundary.
        distributed: Any = importlib.import_module("distributed")

        if workers is not None and workers < 1:
            raise ConfigError(f"workers must be at least 1, got {workers!r}")
        self._address = address
        self._cluster: Any = None
        try:
            if address == LOCAL_CLUSTER:
                with _sigint_ignored():  # the worker processes inherit "ignore Ctrl-C"
                    self._cluster = distributed.LocalCluster(
                        n_workers=workers or available_cores(),
                        threads_per_worker=1,
                        processes=True,
                        host="127.0.0.1",
                        dashboard_address=None,
                        scheduler_kwargs={"dashboard": False},
                    )
                self._client: Any = distributed.Client(self._cluster, timeout=timeout_s)
            else:
                _probe_scheduler(address, timeout_s)
                self._client = distributed.Client(address, timeout=timeout_s)
        except OSError as exc:
            if self._cluster is not None:
                self._cluster.close()
            raise ConfigError(
                f"cannot reach the Dask scheduler at dask={address!r}: {exc}"
            ) from exc

    @property
    def workers(self) -> int:
        threads = self._client.nthreads()
        return max(1, int(sum(threads.values())))

    def map(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
        self._check_open()
        if not items:
            return []
        chunks = _chunked(fn, items, self.workers)
        futures = self._client.map(_run_chunk, chunks, pure=False)
        try:
            parts: list[list[R]] = self._client.gather(futures)
        except BaseException:
            self._client.cancel(futures)
            raise
        return _flatten(parts)

    def close(self) -> None:
        if not self._closed:
            try:
                self._client.close()
            finally:
                if self._cluster is not None:
                    self._cluster.close()
                    self._cluster = None
        super().close()

    def __repr__(self) -> str:
        return f"DaskBatchExecutor(address={self._address!r})"


@dataclass(frozen=True)
class SeededBatch(Generic[S, R]):
    """One batch: ``fn(spec, seed)`` with the batch's own seed (picklable)."""

    fn: Callable[[S, int], R]
    spec: S
    seed: int


def run_seeded(batch: SeededBatch[S, R]) -> R:
    """Run one :class:`SeededBatch` (the function the executors map)."""
    return batch.fn(batch.spec, batch.seed)


def map_seeded(
    executor: BatchExecutor,
    fn: Callable[[S, int], R],
    specs: Sequence[S],
    run_seed: int,
    stream: int = 0,
) -> list[R]:
    """Run ``fn(specs[i], batch_seed(run_seed, i, stream))`` for every i on ``executor``.

    The usual way to fan out seeded batches (e.g. sim's ``run_batch(spec,
    seed)``): the results are in input order and bit-identical whatever the
    executor and its number of workers. ``fn`` must be a module-level
    function (or a ``functools.partial`` of one).

    Raises:
        ConfigError: a negative ``run_seed`` or ``stream``; whatever ``fn`` raises.
    """
    seeds = batch_seeds(run_seed, len(specs), stream)
    batches = [SeededBatch(fn, spec, seed) for spec, seed in zip(specs, seeds, strict=True)]
    return executor.map(run_seeded, batches)


def open_executor(
    dask: str | None = None, workers: int | None = None, start_method: str = "spawn"
) -> InlineExecutor | ProcessPoolBatchExecutor | DaskBatchExecutor:
    """Open the executor a command line asks for (``--dask ADDR --workers N``).

    - ``dask=None``: a local process pool with ``workers`` processes (default:
      every core this process may use); ``workers=1`` runs in-process.
      ``start_method``: the pool's (``"fork"`` only for a parent that has
      started no thread: its children then begin with its modules loaded,
      :func:`fork_if_available`).
    - ``dask="tcp://host:8786"`` (any scheduler address): that cluster;
      ``workers`` is ignored (the cluster has its own).
    - ``dask="local"``: a private Dask ``LocalCluster`` with ``workers``
      single-threaded worker processes on loopback.

    Use it as a context manager so that processes are shut down on errors
    and Ctrl-C.

    Raises:
        ConfigError: ``workers`` < 1, an empty ``dask`` address, or an
            unreachable scheduler.
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers!r}")
    if dask is not None:
        if not dask.strip():
            raise ConfigError(
                f"dask must be a scheduler address or {LOCAL_CLUSTER!r}, got {dask!r}"
            )
        return DaskBatchExecutor(dask.strip(), workers=workers)
    count = available_cores() if workers is None else workers
    if count == 1:
        return InlineExecutor()
    return ProcessPoolBatchExecutor(count, start_method)


def fork_if_available() -> str:
    """``"fork"`` where the platform has it and this process runs one thread, else
    ``"spawn"``: for a command whose children need only what it has imported."""
    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        return "fork"
    return "spawn"
