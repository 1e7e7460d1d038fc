"""A method's facts, kept next to its solver: what it computes, what it costs, where it runs.

Each solver module declares a :class:`Method` for every method it implements
(``dosp.METHOD``, ``rzf.METHOD``, ...); the registry
(:mod:`nearfield.solvers`) is built from them, and the service reads them
instead of tables of its own: its cost limits (:attr:`Method.cost`), where it
runs a method by default (:attr:`Method.heavy`, :attr:`Method.inline`), the
batch path (:attr:`Method.solve_rows`) and the warning of a user the method
serves below the threshold (:attr:`Method.weak_user`). A new method is one
module with its ``METHOD`` and one line in the registry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: The basis sizes a cost is measured on: the paper's LER (N, r, M).
PAPER_SIZES = (1000, 152, 10201)


@dataclass(frozen=True)
class Cost:
    """One user's predicted compute, seconds: ``units(N, r, M)`` times a measured rate.

    Attributes
    ----------
    units : callable
        Work of one user on a basis of ``N`` elements, rank ``r`` and ``M``
        constraint columns (``M = F Q`` with a band), in arbitrary units.
    paper_seconds : float
        One user's compute on the paper's LER (:data:`PAPER_SIZES`) on the
        2-core machine class the service is measured on (docs/performance.md).
    floor_seconds : float
        The least one user costs (interpreter overheads that do not shrink
        with the basis).
    """

    units: Callable[[int, int, int], float]
    paper_seconds: float
    floor_seconds: float

    def seconds(self, n_elements: int, rank: int, columns: int, safety: float = 1.0) -> float:
        """Return one user's predicted compute on a basis of these sizes, seconds.

        ``safety`` multiplies the scaled measurement (not the floor): a margin
        for a machine running slower than the one measured.
        """
        rate = self.paper_seconds / self.units(*PAPER_SIZES)
        scaled = self.units(n_elements, max(rank, 1), columns) * rate * safety
        return max(scaled, self.floor_seconds)


def method_limit(limit: str) -> str:
    """Return the weak-user template of a real-time method whose own ``limit`` is the cause."""
    return (
        f": {limit}. That is this method's limit, not necessarily the geometry's{{bound}}: "
        f"method `auto` gives the best certified precoder in real time, `optimal` the exact one"
    )


#: The weak-user warning of a method without a template of its own (``{method}`` its name).
DEFAULT_WEAK_USER = method_limit("that is {method}'s result")


@dataclass(frozen=True)
class Method:
    """One method of the API and everything the rest of the product needs to know about it.

    Attributes
    ----------
    name : str
        Its name in requests (``method``).
    summary : str
        One line: what it computes.
    solve : callable
        ``solve(basis, a_us, t_linear) -> Solution`` (one user), or for a
        multi-user method ``solve(basis, a_users, t_linear, options) -> MultiSolution``.
    cost : Cost
        Its compute per user, for the service's cost limits.
    solve_rows : callable, optional
        ``solve_rows(basis, rows (U, N), t_linear) -> BatchSolution``: the
        users of a batch at once (same ``k`` and ``w`` to rounding).
    heavy : bool
        Run in the service's solver processes by default (seconds, not milliseconds).
    inline : bool
        Computed on the event loop by default for one user (its compute is
        shorter than a hop to the thread pool).
    multiuser : bool
        Serves K users at once (``POST /precoder/multiuser``).
    design : callable, optional
        ``design(basis, a_us, t_linear) -> Solution`` for a radio with
        hardware, where the weights are only the quantiser's target (the codes
        are what is certified): cheaper arithmetic than ``solve`` serves. None:
        ``solve`` itself.
    weak_user : str
        How the warning of a user served at or below the threshold goes on
        after "user power X does not exceed the threshold Y": a template with
        ``{bound}`` (the upper bound of any precoder's power there, or empty)
        and ``{method}``.
    """

    name: str
    summary: str
    solve: Callable[..., Any]
    cost: Cost
    solve_rows: Callable[..., Any] | None = None
    heavy: bool = False
    inline: bool = False
    multiuser: bool = False
    design: Callable[..., Any] | None = None
    weak_user: str = DEFAULT_WEAK_USER
