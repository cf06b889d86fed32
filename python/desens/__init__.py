"""desens: robust trajectory planning by desensitized optimal control.

Python bindings of the Rust library ``desens`` (pyo3). A problem is data: a built-in case or a
plant given as equations, in the problem-file schema of ``docs/problem-files.md``; every
derivative (the sensitivities ``S = dx/deta``, the Hamiltonian, ``u*``, the costates, the
Jacobians) comes by automatic differentiation in the library.

>>> import desens
>>> problem = desens.cases.mass_spring()
>>> nominal = problem.solve()
>>> robust = problem.solve(robust=True)        # desensitized w.r.t. k
>>> peaks = desens.sweep(robust, "k", [0.6, 1.0, 1.4])

Solves release the GIL. Plans pickle (the JSON of the solution and of the problem it solves),
so they cross process boundaries; ``desens.dask`` runs sweeps, re-plans and Monte Carlo on a
``dask.distributed`` cluster with the same results as the serial functions here.

Errors: ``ValueError`` for invalid input (the message names the field), ``OSError`` for a file
that cannot be read, :class:`SolveError` for a solve that does not converge (its
``last_iterate`` is the last iterate as a :class:`Plan`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

from . import _desens
from ._desens import Plan, Problem, SolveError, case_names, schema, sweep, sweep_rows
from . import cases

__all__ = [
    "Problem",
    "Plan",
    "SolveError",
    "Failure",
    "MonteCarloResult",
    "cases",
    "case_names",
    "schema",
    "sweep",
    "sweep_rows",
    "monte_carlo",
    "replan",
]

__version__ = "0.1.0"

#: Percentiles reported by :func:`monte_carlo` (those of the library's ``MonteCarloOptions``).
PERCENTILES = (50.0, 90.0, 95.0, 99.0)


def _restore_plan(state: str) -> Plan:
    """Unpickles a :class:`Plan` (the JSON written by ``Plan.__reduce__``)."""
    return _desens._plan_from_json(state)


def _restore_problem(text: str) -> Problem:
    """Unpickles a :class:`Problem` (its problem-file JSON)."""
    return Problem.from_json(text, "<pickle>")


@dataclasses.dataclass
class Failure:
    """A study item that failed, as a record instead of an exception.

    ``index`` is the item's position in the study, ``value`` its parameter value (or sample
    vector), ``error`` the exception's type name (``"SolveError"``, ``"ValueError"``, …),
    ``message`` its message, and ``last_iterate`` the last iterate of a solve that did not
    converge (a :class:`Plan`, or ``None``).
    """

    index: int
    value: Any
    error: str
    message: str
    last_iterate: Optional[Plan] = None

    @property
    def converged(self) -> bool:
        """Always ``False`` (so plans and failures can be filtered alike)."""
        return False


def _failure(index: int, value: Any, exc: BaseException) -> Failure:
    return Failure(
        index=index,
        value=value,
        error=type(exc).__name__,
        message=str(exc),
        last_iterate=getattr(exc, "last_iterate", None),
    )


def _replan_batch(
    problem: Problem,
    name: str,
    items: Sequence[tuple],
    robust: Optional[bool],
    method: Optional[str],
) -> list:
    """Solves ``problem`` with parameter ``name`` at each ``(index, value)`` of ``items``.

    A failed solve is a :class:`Failure` record. The unit of work of :func:`replan` and of
    ``desens.dask.replan`` (which runs it once per batch on a worker).
    """
    out = []
    for index, value in items:
        try:
            out.append(problem.with_parameters({name: float(value)}).solve(robust=robust, method=method))
        except Exception as exc:  # noqa: BLE001 - every failure becomes a record
            out.append(_failure(index, value, exc))
    return out


def replan(
    problem: Problem,
    name: str,
    values: Iterable[float],
    robust: Optional[bool] = True,
    method: Optional[str] = None,
) -> list:
    """One plan per value of parameter ``name``: the plant's ``name`` set to the value, then
    ``problem.solve(robust=robust, method=method)``.

    Returns a list in the order of ``values`` of :class:`Plan` objects, or :class:`Failure`
    records for the solves that failed (with ``last_iterate`` when there is one).
    """
    items = list(enumerate(float(v) for v in values))
    if name not in problem.parameter_names:
        raise ValueError(
            f"unknown parameter {name!r}; the parameters are {', '.join(problem.parameter_names)}"
        )
    return _replan_batch(problem, name, items, robust, method)


DistributionSpec = Union[tuple, Mapping[str, Sequence[float]]]


def _distributions(distributions: Mapping[str, DistributionSpec]) -> list:
    """``{name: ("uniform", low, high) | ("normal", mean, std) | {"uniform": (low, high)}}``
    as the ``(name, kind, a, b)`` list of the extension, in the order given."""
    out = []
    for name, spec in distributions.items():
        if isinstance(spec, Mapping):
            if len(spec) != 1:
                raise ValueError(f"{name}: give one distribution, found {dict(spec)!r}")
            ((kind, args),) = spec.items()
            args = tuple(args)
        else:
            if not isinstance(spec, (tuple, list)) or len(spec) != 3:
                raise ValueError(
                    f"{name}: a distribution is (\"uniform\", low, high) or (\"normal\", mean, std_dev), "
                    f"found {spec!r}"
                )
            kind, args = spec[0], tuple(spec[1:])
        if len(args) != 2:
            raise ValueError(f"{name}: {kind} takes two numbers, found {args!r}")
        out.append((str(name), str(kind), float(args[0]), float(args[1])))
    return out


@dataclasses.dataclass
class MonteCarloResult:
    """A Monte Carlo run: ``parameters`` (shape ``(n, p)``, the sampled parameter vectors in draw
    order, columns in ``parameter_names``), ``values`` (the metric of each sample, NaN where the
    simulation failed), ``failures`` (records of those samples), and the statistics of the
    successful samples: ``mean``, ``std_dev`` (``N - 1``), ``min``, ``max`` and ``percentiles``
    (``{p: value}``, linear interpolation between order statistics, as the library's)."""

    parameter_names: list
    parameters: np.ndarray
    values: np.ndarray
    failures: list
    seed: int
    mean: float
    std_dev: float
    min: float
    max: float
    percentiles: dict

    @classmethod
    def _from_rows(cls, names, samples, rows, metric: str, seed: int) -> "MonteCarloResult":
        pick = 0 if metric == "peak" else 1
        values = np.array([r[pick] for r in rows], dtype=float)
        failures = [
            Failure(index=i, value=samples[i].copy(), error="SimulationError", message=r[2])
            for i, r in enumerate(rows)
            if r[2] is not None
        ]
        ok = values[np.isfinite(values)]
        nan = math.nan
        return cls(
            parameter_names=list(names),
            parameters=samples,
            values=values,
            failures=failures,
            seed=seed,
            mean=float(ok.mean()) if ok.size else nan,
            std_dev=float(ok.std(ddof=1)) if ok.size > 1 else (0.0 if ok.size else nan),
            min=float(ok.min()) if ok.size else nan,
            max=float(ok.max()) if ok.size else nan,
            percentiles={p: float(np.percentile(ok, p)) if ok.size else nan for p in PERCENTILES},
        )


def _metric(metric: str) -> str:
    if metric not in ("peak", "rms"):
        raise ValueError(f"unknown metric {metric!r}; the metrics are 'peak' and 'rms'")
    return metric


def monte_carlo(
    plan: Plan,
    distributions: Mapping[str, DistributionSpec],
    n: int,
    seed: int = 2015,
    horizon: Optional[float] = None,
    metric: str = "peak",
    threads: Optional[int] = None,
) -> MonteCarloResult:
    """Residual vibration of ``plan`` over ``n`` random plants.

    ``distributions`` maps parameter names to ``("uniform", low, high)`` or ``("normal", mean,
    std_dev)``; the other parameters keep the plan's values. The samples are those of the
    library's ``analysis::monte_carlo`` (one ChaCha8 stream seeded with ``seed``, sample by
    sample, parameter by parameter in the order given), evaluated in parallel (rayon).
    ``metric`` is ``"peak"`` or ``"rms"`` over ``horizon`` seconds after ``tf`` (default: the
    problem's residual window).
    """
    metric = _metric(metric)
    samples = _desens.monte_carlo_samples(plan, _distributions(distributions), int(n), int(seed))
    rows = _desens.evaluate_rows(plan, samples, horizon, threads)
    return MonteCarloResult._from_rows(plan.problem.parameter_names, samples, rows, metric, int(seed))


def __getattr__(name: str):
    # `desens.dask` is imported on first use, so that `import desens` needs no dask.
    if name == "dask":
        import importlib

        return importlib.import_module(".dask", __name__)
    raise AttributeError(f"module 'desens' has no attribute {name!r}")
