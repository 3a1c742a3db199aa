"""Where per-recording tasks run: in-process, a local process pool, or a Ray cluster.

Every executor takes the same picklable task objects and a module-level
function, and returns results in task order, so the build's output does not
depend on where or in which order the recordings were processed. With
``fail_fast`` the first failed result cancels the tasks not yet started;
their slots are ``None``.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from dustdata.errors import BuildError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

T = TypeVar("T")
R = TypeVar("R")

EXECUTORS = ("local", "ray")
#: Modules the local pool's fork server imports once for all its workers.
_PRELOAD = ("numpy", "pyarrow.parquet", "scipy.spatial", "dustdata.build.worker")


def default_jobs() -> int:
    """Worker processes when ``--jobs`` is not given: the usable cores."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def run_tasks(
    function: Callable[[T], R],
    tasks: Sequence[T],
    *,
    executor: str = "local",
    jobs: int | None = None,
    ray_address: str | None = None,
    failed: Callable[[R], bool] = lambda _result: False,
    fail_fast: bool = False,
    on_result: Callable[[R], None] | None = None,
    error_result: Callable[[T, Exception], R] | None = None,
) -> list[R | None]:
    """Run ``function`` over ``tasks`` and return the results in task order.

    ``error_result`` turns an exception the executor raises for a task
    (a worker that died, a task that could not be unpickled) into that task's
    result; without it the exception propagates.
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
    on_result: Callable[[R], None] | None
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
            self.on_result(result)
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
    # forkserver: workers fork from a clean single-threaded server (not from this process and
    # whatever threads it runs) that has imported the build modules once.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(_PRELOAD))
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures: dict[Future[R], int] = {pool.submit(function, task): index for index, task in enumerate(tasks)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            stop = False
            for future in sorted(done, key=futures.__getitem__):
                index = futures[future]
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
                break
    return results


def run_ray(
    function: Callable[[T], R], tasks: Sequence[T], *, address: str | None, policy: _Policy[T, R]
) -> list[R | None]:
    """The same tasks as Ray remote functions (a local Ray instance when no address is given)."""
    try:
        import ray  # noqa: PLC0415 - optional extra
    except ImportError as error:
        raise BuildError("executor 'ray' needs the optional extra: pip install 'dustdata[ray]'") from error
    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        ray.init(address=address, **options)
    try:
        remote = ray.remote(function)
        refs = [remote.remote(task) for task in tasks]
        index_of = {ref: index for index, ref in enumerate(refs)}
        results: list[R | None] = [None] * len(tasks)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            index = index_of[done[0]]
            results[index], stop = policy.collect(tasks[index], partial(_ray_get, ray, done[0]))
            if stop:
                for ref in pending:
                    ray.cancel(ref)
                break
        return results
    finally:
        if started_here:
            ray.shutdown()


def _ray_get(ray: Any, ref: Any) -> Any:
    """``ray.get`` of one reference (typed loosely: ``ray`` is an optional import)."""
    return ray.get(ref)
