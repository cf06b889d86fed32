"""The paper's test cases as ready-made problems (``docs/test-cases.md``).

Each function returns the nominal :class:`desens.Problem` with the paper's horizon, boundary
conditions and solver settings; keyword arguments override parameter values by name. Solve with
``robust=True`` for the plan desensitized w.r.t. the case's uncertain parameter (``k`` for the
spring-mass, ``c`` for the flexible link).
"""

from __future__ import annotations

from ._desens import Problem, case_names

__all__ = ["mass_spring", "flexible_link", "get", "names"]


def names() -> list:
    """The names of the built-in cases (``"mass-spring"``, ``"flexible-link"``)."""
    return list(case_names())


def get(name: str, **parameters: float) -> Problem:
    """The built-in case ``name`` with the given parameter overrides."""
    problem = Problem.case(name)
    return problem.with_parameters(parameters) if parameters else problem


def mass_spring(**parameters: float) -> Problem:
    """Test case I: the Duffing spring-mass ``m q'' = -k (q + q^3) + u``, rest to rest from
    ``q = 1`` to ``q = 0`` in 2 s, parameters ``k`` and ``m`` (both 1)."""
    return get("mass-spring", **parameters)


def flexible_link(**parameters: float) -> Problem:
    """Test case II: the flexible link with smoothed Coulomb friction (``tanh``, ``eps = 2``),
    a quarter turn in 2 s, parameters ``c, mu_r, m, L, Jm, k, n, v``."""
    return get("flexible-link", **parameters)
