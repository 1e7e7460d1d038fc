"""Cost limits: predict a request's compute before running it, refuse what cannot finish.

A request that cannot finish within its deadline is refused at once with 422
``request_too_costly``, naming the limit and the largest size that fits, instead
of being answered by a 504 after the deadline (docs/api.md, "Cost limits").

The prediction is ``users x`` one user's estimated compute, first ``units(method, basis) x
seconds_per_unit(method)``:

- ``units`` counts the work of one user on a basis of ``N`` elements, rank ``r``
  and ``M`` constraint columns (``M = F Q`` with a band): ``N r + M`` for DoSP
  (two ``N x r`` products, a search and a certificate that touch a few blocks of
  ``S``), ``r M`` for the passes over ``S`` of RZF, exhaustive DoSP and ``auto``
  (whose worst case is RZF plus its refinement's 14 ms budget), ``r^2 M``
  for the interior-point method of ``optimal`` (its Schur complements);
- the seconds per unit start from figures measured on the 2-core machine this
  runs on (the paper's LER: DoSP 0.3 ms, RZF 3 ms, exhaustive DoSP 10 ms, optimal
  1.3 s per user) times a safety factor of 2 (the machine's speed moves by that
  much), with a floor per user for the overheads that do not shrink with the
  basis; then each (method, basis) estimate follows what this worker measures
  (an exponentially weighted mean of its answers' compute time per user), so a
  slower or faster host is learnt within a few requests.

The deadline is ``PRECODER_HEAVY_TIMEOUT_S`` for the heavy methods (run in the
solver processes, queueing included) and ``PRECODER_COMPUTE_BUDGET_S`` for the
others (run in the server's threads).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

from nearfield.basis import LerBasis

#: Work units of one user: a function of the basis' N, r and M.
UNITS: dict[str, Callable[[int, int, int], float]] = {
    "dosp": lambda n, r, m: n * r + m,
    "dosp-exhaustive": lambda n, r, m: r * m,
    "rzf": lambda n, r, m: r * m,
    "optimal": lambda n, r, m: r * r * m,
    "auto": lambda n, r, m: r * m,
}
#: Seconds per unit measured on the paper's LER (N = 1000, r = 152, M = 10201), 2 shared cores.
MEASURED_SECONDS_PER_UNIT: dict[str, float] = {
    "dosp": 0.3e-3 / (1000 * 152 + 10201),
    "dosp-exhaustive": 10e-3 / (152 * 10201),
    "rzf": 3e-3 / (152 * 10201),
    "optimal": 1.3 / (152 * 152 * 10201),
    "auto": 17e-3 / (152 * 10201),
}
#: The least a user costs, seconds (interpreter overheads that do not shrink with the basis).
FLOOR_SECONDS: dict[str, float] = {
    "dosp": 50e-6,
    "dosp-exhaustive": 0.5e-3,
    "rzf": 0.5e-3,
    "optimal": 30e-3,
    "auto": 5e-3,
}
#: Methods without a model of their own are predicted like this one (the slowest per unit).
_FALLBACK = "dosp-exhaustive"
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

    The estimate of a (method, basis) pair starts from :data:`UNITS` times the
    measured seconds per unit times :data:`SAFETY` (at least :data:`FLOOR_SECONDS`)
    and then follows this worker's measurements of that pair.
    """

    def __init__(self) -> None:
        self._per_user: dict[tuple[str, str], float] = {}
        self._lock = threading.Lock()

    @staticmethod
    def units(method: str, basis: LerBasis) -> float:
        """Return the work units of one user of ``method`` on ``basis``."""
        model = UNITS.get(method, UNITS[_FALLBACK])
        return float(model(basis.n_elements, max(basis.rank, 1), basis.n_columns))

    @classmethod
    def first_estimate(cls, method: str, basis: LerBasis) -> float:
        """Return the prior estimate of one user's compute, seconds."""
        known = method if method in MEASURED_SECONDS_PER_UNIT else _FALLBACK
        per_unit = MEASURED_SECONDS_PER_UNIT[known] * SAFETY
        return max(cls.units(method, basis) * per_unit, FLOOR_SECONDS.get(known, 0.0))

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
