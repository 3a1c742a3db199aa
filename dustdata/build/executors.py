"""Where per-recording tasks run: in-process, a local process pool, or a Ray cluster.

Every executor takes the same picklable task objects and a module-level
function, and returns results in task order, so the build's output does not
depend on where or in which order the recordings were processed. With
``fail_fast`` the first failed result cancels the tasks not yet started;
their slots are ``None``. Local workers end with the build and SIGINT/SIGTERM
kill them before the build exits (:mod:`dustdata.build.lifetime`).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import suppress
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from dustdata.build.lifetime import end_with, exit_on_signals
from dustdata.errors import BuildError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Sequence

T = TypeVar("T")
R = TypeVar("R")

EXECUTORS = ("local", "ray")
#: Modules the local pool's fork server imports once for all its workers: the sources too, which
#: the worker imports only when it opens one (their imports, some tenths of a second, are then paid
#: once, not per worker).
_PRELOAD = (
    "numpy",
    "pyarrow.parquet",
    "scipy.spatial",
    "dustdata.build.lifetime",
    "dustdata.build.worker",
    "dustdata.steps.prelabel.moving",
    "dustdata.steps.prelabel.static",
    "dustdata.sources.ouster_pcap",
    "dustdata.sources.rosbag.source",
)


def default_jobs() -> int:
    """Worker processes when ``--jobs`` is not given: the usable cores."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def start_fork_server(jobs: int | None, executor: str = "local", *, every_recording: bool = True) -> None:
    """Start the local pool's fork server now, when the build will run a pool.

    The server imports the build modules (:data:`_PRELOAD`, about a second) in its own
    process: started before the build process's own imports, the two run side by side
    instead of one after the other. Without it the server starts with the first pool.
    Only for a build that will rebuild ``every_recording`` (a first or forced one): a
    rebuild may run no pool at all, and would pay the server's imports for nothing.
    """
    if not every_recording or executor != "local" or (jobs or default_jobs()) <= 1:
        return
    multiprocessing.get_context("forkserver").set_forkserver_preload(list(_PRELOAD))
    multiprocessing.forkserver.ensure_running()


def end_fork_server() -> None:
    """End the local pool's fork server now (SIGTERM: it holds no data), for a command that is done with pools.

    Left to exit with the command, the server would first tear down its imported modules (a
    tenth of a second or more) while it still holds the command's stdout and stderr open:
    whatever reads them (a pipe, ``subprocess.run(capture_output=True)``) waits for it. Only
    once the pool's workers have exited (they die with the server). A later pool in this
    process starts a new server (:mod:`multiprocessing.forkserver` sees this one gone).
    """
    server = getattr(multiprocessing.forkserver, "_forkserver", None)
    pid = getattr(server, "_forkserver_pid", None)
    if isinstance(pid, int):
        with suppress(OSError):
            os.kill(pid, signal.SIGTERM)
            # gone before this returns (a pool started next must not reach it), yet not reaped:
            # multiprocessing reaps it when it next needs a server, or it goes with this process
            os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)


def run_tasks(
    function: Callable[[T], R],
    tasks: Sequence[T],
    *,
    executor: str = "local",
    jobs: int | None = None,
    ray_address: str | None = None,
    failed: Callable[[R], bool] = lambda _result: False,
    fail_fast: bool = False,
    on_result: Callable[[R], R] | None = None,
    error_result: Callable[[T, Exception], R] | None = None,
) -> list[R | None]:
    """Run ``function`` over ``tasks`` and return the results in task order.

    ``on_result`` runs in this process on each result as it arrives and returns the
    result to keep (the build publishes a recording's files there). ``error_result``
    turns an exception the executor raises for a task (a worker that died, a task
    that could not be unpickled) into that task's result; without it the exception
    propagates.
    """
    policy = _Policy(failed=failed, fail_fast=fail_fast, on_result=on_result, error_result=error_result)
    if executor == "local":
        return run_local(function, tasks, jobs=jobs, policy=policy)
    if executor == "ray":
        return run_ray(function, tasks, address=ray_address, policy=policy)
    raise BuildError(f"unknown executor {executor!r} (choose from {', '.join(EXECUTORS)})")


@dataclass(frozen=True, slots=True)
class _Policy(Generic[T, R]):
    """What to do with each result: report it, stop after a failure, stand in for an exception."""

    failed: Callable[[R], bool]
    fail_fast: bool
    on_result: Callable[[R], R] | None
    error_result: Callable[[T, Exception], R] | None

    def collect(self, task: T, produce: Callable[[], R]) -> tuple[R, bool]:
        """The task's result (from ``produce`` or ``error_result``) and whether to stop."""
        try:
            result = produce()
        except Exception as error:
            if self.error_result is None:
                raise
            result = self.error_result(task, error)
        if self.on_result is not None:
            result = self.on_result(result)
        return result, self.fail_fast and self.failed(result)


def run_local(
    function: Callable[[T], R], tasks: Sequence[T], *, jobs: int | None, policy: _Policy[T, R]
) -> list[R | None]:
    """A process pool of ``jobs`` workers (in-process when one job or one task suffices)."""
    workers = min(jobs or default_jobs(), len(tasks))
    results: list[R | None] = [None] * len(tasks)
    if workers <= 1:
        for index, task in enumerate(tasks):
            results[index], stop = policy.collect(task, partial(function, task))
            if stop:
                break
        return results
    broken, stop = _run_pool(function, tasks, range(len(tasks)), workers, policy, results, set_aside_broken=True)
    # A worker that died (killed, out of memory) broke the pool and every task then unfinished.
    # Run those again one at a time, each in a pool of its own, so that only the one whose
    # worker dies again is reported; the others are built.
    for index in broken:
        if stop:
            break
        _, stop = _run_pool(function, tasks, [index], 1, policy, results, set_aside_broken=False)
    return results


def _run_pool(
    function: Callable[[T], R],
    tasks: Sequence[T],
    indices: Iterable[int],
    workers: int,
    policy: _Policy[T, R],
    results: list[R | None],
    *,
    set_aside_broken: bool,
) -> tuple[list[int], bool]:
    """Run ``tasks[indices]`` in a new pool into ``results``: (tasks a broken pool took down, stopped).

    With ``set_aside_broken`` the tasks a broken pool took down are returned instead of
    being collected as failures.
    """
    broken: list[int] = []
    stop = False
    with _new_pool(workers) as pool, exit_on_signals(partial(_kill_workers, pool)):
        futures: dict[Future[R], int] = {}
        for index in indices:
            try:
                future = pool.submit(function, tasks[index])
            except BrokenProcessPool as error:  # a worker died while tasks were still being handed out
                future = Future()
                future.set_exception(error)
            futures[future] = index
        pending = set(futures)
        while pending and not stop:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in sorted(done, key=futures.__getitem__):
                index = futures[future]
                if set_aside_broken and isinstance(future.exception(), BrokenProcessPool):
                    broken.append(index)
                    continue
                results[index], failed = policy.collect(tasks[index], future.result)
                stop = stop or failed
        if stop:
            for future in pending:
                future.cancel()
            # tasks already running finish; their results are kept.
            for future in sorted(pending, key=futures.__getitem__):
                if not future.cancelled():
                    index = futures[future]
                    results[index], _ = policy.collect(tasks[index], future.result)
    return sorted(broken), stop


def _new_pool(workers: int) -> ProcessPoolExecutor:
    """A pool whose workers end with this process (see :mod:`dustdata.build.lifetime`)."""
    # forkserver: workers fork from a clean single-threaded server (not from this process and
    # whatever threads it runs) that has imported the build modules once.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(_PRELOAD))
    return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=end_with, initargs=(os.getpid(),))


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    """Kill the pool's workers now (Python 3.14 has ``kill_workers``; before it, a private map)."""
    kill = getattr(pool, "kill_workers", None)
    if kill is not None:
        kill()
        return
    processes: dict[int, Any] = getattr(pool, "_processes", None) or {}
    for process in list(processes.values()):
        with suppress(OSError, ValueError):
            process.kill()


def run_ray(
    function: Callable[[T], R], tasks: Sequence[T], *, address: str | None, policy: _Policy[T, R]
) -> list[R | None]:
    """The same tasks as Ray remote functions (a local Ray instance when no address is given).

    Ray's workers are not this process's children: on SIGINT/SIGTERM the tasks still
    running are cancelled. They publish nothing themselves (the build does, here).
    """
    try:
        import ray  # noqa: PLC0415 - optional extra
    except ImportError as error:
        raise BuildError("executor 'ray' needs the optional extra: pip install 'dustdata[ray]'") from error
    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:  # a local instance: Ray would run its workers at nice 15, behind everything else
            options["_system_config"] = {"worker_niceness": 0}
        ray.init(address=address, **options)
    try:
        remote: Any = ray.remote(_apply)  # Ray takes functions only, not a partial with bound arguments
        refs = [remote.remote(function, task) for task in tasks]
        index_of = {ref: index for index, ref in enumerate(refs)}
        results: list[R | None] = [None] * len(tasks)
        pending = list(refs)
        with exit_on_signals(partial(_cancel_ray, ray, pending, force=True)):
            while pending:
                done, remaining = ray.wait(pending, num_returns=1)
                pending[:] = remaining
                index = index_of[done[0]]
                results[index], stop = policy.collect(tasks[index], partial(_ray_get, ray, done[0]))
                if stop:
                    _cancel_ray(ray, pending)
                    break
        return results
    finally:
        if started_here:
            ray.shutdown()


def _apply(function: Callable[[T], R], task: T) -> R:
    """``function(task)``: what a Ray worker runs (``function`` may be a partial)."""
    return function(task)


def _cancel_ray(ray: Any, refs: list[Any], *, force: bool = False) -> None:
    """Cancel Ray tasks (``force`` also kills the workers running them)."""
    for ref in list(refs):
        ray.cancel(ref, force=force)


def _ray_get(ray: Any, ref: Any) -> Any:
    """``ray.get`` of one reference (typed loosely: ``ray`` is an optional import)."""
    return ray.get(ref)
