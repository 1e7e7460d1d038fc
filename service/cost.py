"""Cost limits: predict a request's compute before running it, refuse what cannot finish.

A request that cannot finish within its deadline is refused at once with 422
``request_too_costly``, naming the limit and the largest size that fits, instead
of being answered by a 504 after the deadline (docs/api.md, "Cost limits").

The prediction is ``users x`` one user's estimated compute. The estimate of a
(method, basis) pair starts from the method's own :class:`~nearfield.solvers.Cost`
(declared beside its solver: its work per user as a function of the basis' ``N``,
``r`` and ``M`` and what that took on the paper's LER on this machine class)
times a safety factor of 2 (the machine's speed moves by that much), at least
the method's floor; then it follows what this worker measures (an
exponentially weighted mean of its answers' compute time per user), so a slower
or faster host is learnt within a few requests.

The deadline is ``PRECODER_HEAVY_TIMEOUT_S`` for the heavy methods (run in the
solver processes, queueing included) and ``PRECODER_COMPUTE_BUDGET_S`` for the
others (run in the server's threads).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from nearfield.basis import LerBasis
from nearfield.solvers import METHODS, MULTIUSER_METHODS, Method

#: The starting estimate is the measured figure times this (the machine's speed varies 2x).
SAFETY = 2.0
#: Weight of each new measurement in the running estimate (the first replaces the prior).
_LEARNING_RATE = 0.2
#: The largest size a refusal advises is the one predicted to take this share of the limit,
#: so that it fits even when the machine runs twice as slow as measured.
ADVICE_SHARE = 0.5


@dataclass(frozen=True)
class Prediction:
    """A request's predicted compute and the limit it is held to."""

    seconds: float
    per_user_seconds: float
    limit_seconds: float

    @property
    def fits(self) -> bool:
        """True when the prediction is within the limit."""
        return self.seconds <= self.limit_seconds

    @property
    def most_users(self) -> int:
        """The largest number of users predicted to take :data:`ADVICE_SHARE` of the limit."""
        if self.per_user_seconds <= 0:
            return 1 << 30
        return math.floor(ADVICE_SHARE * self.limit_seconds / self.per_user_seconds)


class CostModel:
    """Predicts each method's compute per user on each basis, and learns it from answers.

    The estimate of a (method, basis) pair starts from the method's
    :class:`~nearfield.solvers.Cost` with a margin of :data:`SAFETY` and then
    follows this worker's measurements of that pair.
    """

    def __init__(self) -> None:
        self._per_user: dict[tuple[str, str], float] = {}
        self._lock = threading.Lock()

    @staticmethod
    def first_estimate(method: str, basis: LerBasis) -> float:
        """Return the prior estimate of one user's compute, seconds."""
        cost = _method(method).cost
        return cost.seconds(basis.n_elements, basis.rank, basis.n_columns, SAFETY)

    def per_user_seconds(self, method: str, basis: LerBasis) -> float:
        """Return the current estimate of one user's compute of ``method`` on ``basis``."""
        estimate = self._per_user.get((method, basis.fingerprint))
        return self.first_estimate(method, basis) if estimate is None else estimate

    def predict(self, method: str, basis: LerBasis, users: int, limit_s: float) -> Prediction:
        """Return the predicted compute of ``users`` users of ``method`` on ``basis``."""
        per_user = self.per_user_seconds(method, basis)
        return Prediction(per_user * users, per_user, limit_s)

    def observe(self, method: str, basis: LerBasis, users: int, seconds: float) -> None:
        """Fold a measured compute time (``users`` users in ``seconds``) into the estimate."""
        if not (users > 0 and math.isfinite(seconds) and seconds > 0):
            return
        measured = seconds / users
        key = (method, basis.fingerprint)
        with self._lock:
            old = self._per_user.get(key)
            learnt = (
                measured if old is None else (1 - _LEARNING_RATE) * old + _LEARNING_RATE * measured
            )
            self._per_user[key] = learnt


def _method(name: str) -> Method:
    """Return the single- or multi-user method ``name`` (the request checks admitted it)."""
    return METHODS[name] if name in METHODS else MULTIUSER_METHODS[name]
