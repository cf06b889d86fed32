"""Type stubs of the extension module ``desens._desens`` (pyo3)."""

from os import PathLike
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

ArrayLike1 = Union[float, Sequence[float], npt.NDArray[np.float64]]

class SolveError(RuntimeError):
    """A solve did not converge or broke down numerically."""

    #: The last iterate as a plan (``None`` when the solve broke down without one).
    last_iterate: Optional["Plan"]

class Problem:
    """A problem file held as data: a built-in case or a plant given as equations, the horizon
    and boundary conditions, the parameters to desensitize, the solver settings. Immutable."""

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "Problem":
        """A problem from a dict of the problem-file schema (read strictly: ``ValueError``
        naming the field for an unknown field, a wrong type, NaN, an invalid value)."""
    @staticmethod
    def from_json(text: str, origin: str = "<dict>") -> "Problem":
        """A problem from problem-file JSON text."""
    @staticmethod
    def from_file(path: Union[str, PathLike[str]]) -> "Problem":
        """A problem from a problem file (``OSError`` when it cannot be read)."""
    @staticmethod
    def case(name: str) -> "Problem":
        """The paper's nominal problem of ``"mass-spring"`` or ``"flexible-link"``."""
    def to_json(self) -> str: ...
    def to_dict(self) -> dict: ...
    def completed(self) -> "Problem":
        """Every default made explicit (as ``desens solve --out`` writes ``problem.json``)."""
    @property
    def kind(self) -> str:
        """``"mass-spring"``, ``"flexible-link"`` or ``"equations"``."""
    @property
    def parameter_names(self) -> list[str]: ...
    @property
    def parameters(self) -> dict[str, float]: ...
    @property
    def desensitize(self) -> list[str]: ...
    @property
    def uncertain_parameter(self) -> Optional[str]: ...
    @property
    def t0(self) -> float: ...
    @property
    def tf(self) -> float: ...
    @property
    def residual_window(self) -> float: ...
    def with_parameters(self, values: Mapping[str, float]) -> "Problem": ...
    def with_desensitize(self, names: Sequence[str]) -> "Problem": ...
    def solve(
        self,
        robust: Optional[bool] = None,
        method: Optional[str] = None,
        desensitize: Optional[Sequence[str]] = None,
        check: bool = True,
    ) -> "Plan":
        """Solves the problem (GIL released). ``robust``: ``None`` as given, ``True``
        desensitized (the problem's ``desensitize`` or its uncertain parameter), ``False``
        nominal. ``method``: ``None`` (the problem's, shooting by default), ``"shooting"`` or
        ``"collocation"``. Raises :class:`SolveError` when not converged unless ``check=False``."""
    def __reduce__(self) -> Any: ...

class Plan:
    """A solved plan (or a last iterate). Pickles."""

    @property
    def cost(self) -> float: ...
    @property
    def converged(self) -> bool: ...
    @property
    def termination(self) -> str: ...
    @property
    def failure(self) -> Optional[str]: ...
    @property
    def desensitized(self) -> list[str]: ...
    @property
    def problem(self) -> Problem: ...
    @property
    def t0(self) -> float: ...
    @property
    def tf(self) -> float: ...
    @property
    def t(self) -> npt.NDArray[np.float64]:
        """The dense grid: 401 times from ``t0`` to ``tf``."""
    @property
    def x(self) -> npt.NDArray[np.float64]:
        """States on the grid, shape ``(401, n)``."""
    @property
    def u(self) -> npt.NDArray[np.float64]:
        """Controls on the grid, shape ``(401, m)``."""
    @property
    def S(self) -> npt.NDArray[np.float64]:
        """Sensitivities on the grid, shape ``(401, q, n)``."""
    @property
    def costates(self) -> npt.NDArray[np.float64]:
        """Costates on the grid, shape ``(401, n (1 + q))``."""
    @property
    def state_names(self) -> list[str]: ...
    @property
    def control_names(self) -> list[str]: ...
    @property
    def report(self) -> dict:
        """The report of the solve (the keys of ``desens solve``'s ``report.json``)."""
    def state(self, t: ArrayLike1) -> npt.NDArray[np.float64]:
        """``x(t)``, shape ``(len(t), n)``."""
    def control(self, t: ArrayLike1) -> npt.NDArray[np.float64]:
        """``u*(t)``, shape ``(len(t), m)``."""
    def solution_json(self) -> str:
        """The solution as ``desens solve --out`` writes ``solution.json``."""
    def simulate(
        self, perturb: Optional[Mapping[str, float]] = None, horizon: Optional[float] = None
    ) -> dict:
        """Feed-forward on the perturbed plant: ``{"t", "x", "peak", "rms", "horizon",
        "parameters"}``, residual vibration over ``horizon`` seconds after ``tf``."""
    def __reduce__(self) -> Any: ...

def sweep(
    plan: Plan,
    name: str,
    values: ArrayLike1,
    horizon: Optional[float] = None,
    metric: str = "peak",
    threads: Optional[int] = None,
) -> npt.NDArray[np.float64]:
    """Peak (or RMS) residual vibration of ``plan`` at each value of parameter ``name``
    (parallel; NaN where the simulation failed)."""

def sweep_rows(
    plan: Plan,
    name: str,
    values: ArrayLike1,
    horizon: Optional[float] = None,
    threads: Optional[int] = None,
) -> list[tuple[float, float, Optional[str]]]:
    """``(peak, rms, error)`` per value."""

def sweep_points(plan: Plan, name: str, values: ArrayLike1) -> npt.NDArray[np.float64]:
    """The parameter vectors a sweep evaluates, shape ``(len(values), p)``."""

def evaluate_rows(
    plan: Plan,
    points: npt.ArrayLike,
    horizon: Optional[float] = None,
    threads: Optional[int] = None,
) -> list[tuple[float, float, Optional[str]]]:
    """``(peak, rms, error)`` at each parameter vector (row) of ``points``."""

def monte_carlo_samples(
    plan: Plan, distributions: Sequence[tuple[str, str, float, float]], n: int, seed: int
) -> npt.NDArray[np.float64]:
    """The library's Monte Carlo samples, shape ``(n, p)``."""

def case_names() -> list[str]: ...
def schema() -> dict: ...
def _plan_from_json(text: str) -> Plan: ...
