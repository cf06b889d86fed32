"""Large studies on a ``dask.distributed`` cluster.

The functions have the signatures of the serial ones in :mod:`desens` plus ``client`` (a
``dask.distributed.Client``, a scheduler address, or ``None`` for a ``LocalCluster`` started
for the call and closed after it) and ``batch_size``.

* Work goes in batches: one task evaluates ``batch_size`` sweep points, samples or re-plans in
  the library, in one thread (``threads=1``), so that a worker is one core and the scheduling
  overhead is paid once per batch. The plan is scattered to the workers once.
* Results are identical to the serial run: every point is computed by the same library code
  from the same inputs, the Monte Carlo samples are drawn once, on the client, from the seeded
  stream of the serial function, and results are put back in input order.
* Failures come back as records: a sweep point whose simulation fails is NaN (as in
  :func:`desens.sweep`), a re-plan that fails a :class:`desens.Failure`, and a task that fails
  as a whole (a worker lost, say) a :class:`desens.Failure` for each item of its batch.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np

from . import Failure, MonteCarloResult, Plan, Problem, _desens, _distributions, _metric, _replan_batch

__all__ = ["sweep", "replan", "monte_carlo", "local_client"]


def local_client(n_workers: int = 2, threads_per_worker: int = 1, **kwargs: Any):
    """A ``Client`` on a new ``LocalCluster`` of ``n_workers`` processes (one thread each by
    default, as the batches use one thread each)."""
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=n_workers,
        threads_per_worker=threads_per_worker,
        processes=True,
        dashboard_address=None,
        **kwargs,
    )
    return Client(cluster)


@contextlib.contextmanager
def _client(client: Any) -> Iterator[Any]:
    if client is None:
        c = local_client()
        try:
            yield c
        finally:
            cluster = c.cluster
            c.close()
            cluster.close()
    elif isinstance(client, str):
        from dask.distributed import Client

        c = Client(client)
        try:
            yield c
        finally:
            c.close()
    else:
        yield client


def _batches(n: int, batch_size: Optional[int], workers: int) -> list:
    """``(start, stop)`` ranges covering ``range(n)``: by default four batches per worker."""
    if batch_size is None:
        batch_size = max(1, math.ceil(n / (4 * max(1, workers))))
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, found {batch_size}")
    return [(i, min(n, i + batch_size)) for i in range(0, n, batch_size)]


def _workers(client: Any) -> int:
    try:
        return max(1, len(client.scheduler_info().get("workers", {})))
    except Exception:  # noqa: BLE001 - only a default batch size depends on it
        return 1


def _rows_task(plan: Plan, points: np.ndarray, horizon: Optional[float]) -> list:
    return _desens.evaluate_rows(plan, points, horizon, 1)


def _gather_rows(futures: Sequence, ranges: Sequence, total: int) -> list:
    """Rows in input order; a failed task gives rows of NaN carrying its error."""
    rows: list = [None] * total
    for future, (a, b) in zip(futures, ranges):
        try:
            part = future.result()
        except Exception as exc:  # noqa: BLE001 - a failed task is a record, not a crash
            part = [(math.nan, math.nan, f"task failed: {type(exc).__name__}: {exc}")] * (b - a)
        rows[a:b] = part
    return rows


def sweep(
    plan: Plan,
    name: str,
    values: Sequence[float],
    horizon: Optional[float] = None,
    metric: str = "peak",
    client: Any = None,
    batch_size: Optional[int] = None,
) -> np.ndarray:
    """:func:`desens.sweep` on a Dask cluster: the peak (or RMS) residual vibration of ``plan``
    at each value of parameter ``name``, NaN where the simulation failed."""
    metric = _metric(metric)
    # The points of the serial sweep, checked here before any task runs.
    points = _desens.sweep_points(plan, name, np.ascontiguousarray(values, dtype=float).ravel())
    _desens.evaluate_rows(plan, points[:0], horizon, 1)
    with _client(client) as c:
        ranges = _batches(len(points), batch_size, _workers(c))
        # hash=False: a fresh key per call. With the content-hashed default, scattering the same
        # plan again races with the release of the previous call's key, and the new tasks come
        # back cancelled (FutureCancelledError) about half the time.
        shared = c.scatter(plan, broadcast=True, hash=False)
        futures = [c.submit(_rows_task, shared, points[a:b], horizon, pure=False) for a, b in ranges]
        rows = _gather_rows(futures, ranges, len(points))
    pick = 0 if metric == "peak" else 1
    return np.array([r[pick] for r in rows], dtype=float)


def monte_carlo(
    plan: Plan,
    distributions: Mapping[str, Any],
    n: int,
    seed: int = 2015,
    horizon: Optional[float] = None,
    metric: str = "peak",
    client: Any = None,
    batch_size: Optional[int] = None,
) -> MonteCarloResult:
    """:func:`desens.monte_carlo` on a Dask cluster. The samples are drawn on the client from
    the serial function's seeded stream, so the result is the serial one for the same seed."""
    metric = _metric(metric)
    samples = _desens.monte_carlo_samples(plan, _distributions(distributions), int(n), int(seed))
    _desens.evaluate_rows(plan, samples[:0], horizon, 1)
    with _client(client) as c:
        ranges = _batches(len(samples), batch_size, _workers(c))
        # hash=False: a fresh key per call. With the content-hashed default, scattering the same
        # plan again races with the release of the previous call's key, and the new tasks come
        # back cancelled (FutureCancelledError) about half the time.
        shared = c.scatter(plan, broadcast=True, hash=False)
        futures = [
            c.submit(_rows_task, shared, samples[a:b], horizon, pure=False) for a, b in ranges
        ]
        rows = _gather_rows(futures, ranges, len(samples))
    return MonteCarloResult._from_rows(plan.problem.parameter_names, samples, rows, metric, int(seed))


def replan(
    problem: Problem,
    name: str,
    values: Sequence[float],
    robust: Optional[bool] = True,
    method: Optional[str] = None,
    client: Any = None,
    batch_size: Optional[int] = None,
) -> list:
    """:func:`desens.replan` on a Dask cluster: one plan per value of parameter ``name``, in the
    order of ``values``; failed solves (and failed tasks) are :class:`desens.Failure` records."""
    if name not in problem.parameter_names:
        raise ValueError(
            f"unknown parameter {name!r}; the parameters are {', '.join(problem.parameter_names)}"
        )
    items = list(enumerate(float(v) for v in values))
    with _client(client) as c:
        ranges = _batches(len(items), batch_size, _workers(c))
        futures = [
            c.submit(_replan_batch, problem, name, items[a:b], robust, method, pure=False)
            for a, b in ranges
        ]
        out: list = [None] * len(items)
        for future, (a, b) in zip(futures, ranges):
            try:
                part = future.result()
            except Exception as exc:  # noqa: BLE001 - a failed task is a record, not a crash
                part = [
                    Failure(index=i, value=v, error=type(exc).__name__, message=f"task failed: {exc}")
                    for i, v in items[a:b]
                ]
            out[a:b] = part
    return out
