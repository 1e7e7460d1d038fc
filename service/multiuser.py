"""``POST /precoder/multiuser``: K users served at once; its body, its answer, its computation.

The request is checked like ``POST /precoder``'s (LER, a threshold only
stricter than the LER's, the method in ``nearfield.solvers.MULTIUSER_SOLVERS``)
plus the users: ``2 <= K <= PRECODER_MAX_USERS`` and no two at the same
position. The positions become wavelengths in one place,
:meth:`service.engine.Engine.positions_wl`. The solve runs on the event loop
for the methods of ``PRECODER_INLINE_METHODS``, in the server's thread pool
otherwise (``dosp-zf`` takes about a millisecond for 4 users on the paper's
LER, ``dosp-rzf`` several). Errors are raised here and mapped to HTTP by
:mod:`service.errors`; the answer is encoded by :mod:`service.encoding`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict
from starlette.concurrency import run_in_threadpool

from nearfield.solvers import (
    MIN_SIR_DB,
    MULTIUSER_SOLVERS,
    MultiPrecoder,
    MultiuserOptions,
    solve_multiuser,
)
from nearfield.units import linear_to_db
from service import metrics
from service.cache import ServedBasis
from service.engine import Engine, position_warnings
from service.errors import (
    DuplicateUsers,
    InvalidRequest,
    MethodNotImplemented,
    PositionNotComputable,
    TooManyUsers,
)
from service.schemas import LerId, Position, ThresholdDb, Weights, _Request

#: Multi-user methods of the API; each is dispatched through ``MULTIUSER_SOLVERS``
#: (one that is not registered answers 501).
#: The multi-user methods of the API: the multi-user registry's names, in its order.
MULTIUSER_METHODS: tuple[str, ...] = tuple(MULTIUSER_SOLVERS)
MultiuserMethod = Literal[MULTIUSER_METHODS]  # type: ignore[valid-type]
DEFAULT_MULTIUSER_METHOD = "dosp-zf"
#: The method ``min_sir_db`` applies to.
_SIR_METHOD = "dosp-rzf"

MULTIUSER_REQUEST_EXAMPLE = {
    "ler_id": "room-a",
    "users": [[2200, -200], [1500, 800]],
    "threshold_db": -80,
    "method": "dosp-zf",
}


class MultiuserRequest(_Request):
    """Body of ``POST /precoder/multiuser``: K users of one LER, one stream each."""

    model_config = ConfigDict(json_schema_extra={"examples": [MULTIUSER_REQUEST_EXAMPLE]})

    ler_id: LerId
    users: list[Position] = Field(
        min_length=2,
        description="user positions, each [x, y] in the LER's access-point unit; at least 2, at "
        "most PRECODER_MAX_USERS (default 16; 422 `too_many_users` above), no two at the same "
        "position (422 `duplicate_users`)",
    )
    threshold_db: ThresholdDb | None = None
    method: MultiuserMethod | None = Field(
        None,
        description="`dosp-zf` (default): zero-forcing among the users in the complement of "
        "the LER's dominant subspace, interference cancelled; `dosp-rzf`: regularised, the "
        "interference allowed up to `min_sir_db` below each user's power for more power when "
        "users are close together",
    )
    min_sir_db: Annotated[float, Strict()] | None = Field(
        None,
        ge=0.0,
        le=200.0,
        description="`dosp-rzf` only (with another method: 422): the least ratio of each "
        "user's power to the interference it receives, dB; default 20",
    )


class MultiuserResponse(BaseModel):
    """The certified streams of K users served at once.

    The streams add in power: the summed power ``sum_k |w_k^H a(r_q)|^2`` on
    every LER sample is at or below the threshold (certified from the returned
    weights, as for one user); ``sum_k ||w_k||^2 <= 1``. A user that cannot be
    served (inside the LER, in its shadow, inseparable from another user) gets
    a zero stream (`served` false) and a warning; the others are served.
    """

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ler_id": "room-a",
                    "method": "dosp-zf",
                    "weights": [
                        {"re": [0.0123, -0.0311], "im": [0.029, 0.0052]},
                        {"re": [-0.0207, 0.0118], "im": [0.0144, -0.0263]},
                    ],
                    "user_power": [0.4961, 0.4961],
                    "user_power_db": [-3.044, -3.044],
                    "interference_db": [-300.0, -300.0],
                    "max_ler_power_db": -80.61,
                    "threshold_db": -80.0,
                    "basis_version": "20250101T120000.000000Z-3f2a1b2c",
                    "compute_ms": 1.1,
                    "warnings": [],
                    "served": [True, True],
                    "k": 133,
                    "rank": 152,
                    "users": 2,
                    "elements": 2,
                    "total_power": 1.0,
                    "scale": 1.0,
                    "details": {"limited_by": "transmit_power"},
                }
            ]
        }
    )

    ler_id: str
    method: str
    weights: list[Weights] = Field(description="w_k of each user, in the order of `users`")
    user_power: list[float] = Field(description="|w_k^H a(u_k)|^2 of each user, linear")
    user_power_db: list[float] = Field(description="each user's power, dB (-300: none)")
    interference_db: list[float] = Field(
        description="sum over j != k of |w_j^H a(u_k)|^2, dB: what the other streams deliver "
        "to user k (-300: none)"
    )
    max_ler_power_db: float = Field(
        description="certified max over the LER's samples of the summed power of all streams, dB"
    )
    threshold_db: float = Field(description="the threshold it was computed for, dB")
    basis_version: str = Field(description="version of the basis used, start to end")
    compute_ms: float = Field(
        description="solver compute time (steering vectors, solve, certificate), ms"
    )
    warnings: list[str] = Field(
        description="users not served and why, users inside the LER, weights scaled, ..."
    )
    served: list[bool] = Field(description="whether each user got a stream")
    k: int | None = Field(description="the common truncation of the DoSP methods")
    rank: int | None = Field(description="basis rank r")
    users: int = Field(description="K, the number of streams")
    elements: int = Field(description="N, the number of weights of each stream")
    total_power: float = Field(description="sum_k ||w_k||^2 (<= 1)")
    scale: float = Field(
        description="factor the exposure certificate applied to every stream (1: none)"
    )
    details: dict[str, float | int | str] = Field(description="solver-specific figures")


@dataclass(frozen=True, eq=False)
class MultiuserComputed:
    """K certified streams and everything their answer reports.

    Attributes
    ----------
    precoder : MultiPrecoder
        The solver's certified result (internal powers).
    served : ServedBasis
        The basis version it was computed with.
    threshold_db : float
        The threshold asked for (or the LER's), dB (relative to MRT, or to 1 W/m^2).
    compute_ms : float
        Steering vectors, solve and certificate, ms.
    warnings : tuple of str
        The precoder's warnings plus the service's (users inside the LER, on the array, ...).
    """

    precoder: MultiPrecoder
    served: ServedBasis
    threshold_db: float
    compute_ms: float
    warnings: tuple[str, ...]

    @property
    def _scale(self) -> float:
        return self.served.basis.power_scale

    @property
    def user_power(self) -> np.ndarray:
        """Each user's power, linear, in the LER's power unit (relative to MRT, or W/m^2)."""
        return self.precoder.user_power * self._scale

    @property
    def user_power_db(self) -> list[float]:
        """Each user's power, dB, in the LER's power unit."""
        return [linear_to_db(float(p)) for p in self.user_power]

    @property
    def interference_db(self) -> list[float]:
        """The interference each user receives, dB, in the LER's power unit."""
        return [linear_to_db(float(p) * self._scale) for p in self.precoder.interference]

    @property
    def max_ler_power_db(self) -> float:
        """The certified max summed power over the LER (and band), dB, in its power unit."""
        return linear_to_db(self.precoder.max_ler_power * self._scale)


def _method(requested: str | None, min_sir_db: float | None) -> str:
    method = requested or DEFAULT_MULTIUSER_METHOD
    if method not in MULTIUSER_METHODS:
        known = ", ".join(MULTIUSER_METHODS)
        raise InvalidRequest(f"unknown multi-user method {method!r}; expected one of {known}")
    if method not in MULTIUSER_SOLVERS:
        raise MethodNotImplemented(
            f"multi-user method {method!r} is not implemented yet (available: "
            f"{', '.join(sorted(MULTIUSER_SOLVERS))})"
        )
    if min_sir_db is not None and method != _SIR_METHOD:
        raise InvalidRequest(
            f"min_sir_db applies to method {_SIR_METHOD!r} only ({method!r} cancels the "
            f"interference); omit it or use method {_SIR_METHOD!r}"
        )
    return method


def _check_distinct(users_wl: np.ndarray) -> None:
    """Raise DuplicateUsers naming the first two users at the same position."""
    _, first, inverse = np.unique(users_wl, axis=0, return_index=True, return_inverse=True)
    if first.size == users_wl.shape[0]:
        return
    for later, group in enumerate(inverse.ravel().tolist()):
        earlier = int(first[group])
        if earlier != later:
            raise DuplicateUsers(
                f"users {earlier} and {later} are at the same position; one stream per "
                f"position (merge them, or move one)"
            )


def _position_warnings(served: ServedBasis, users_wl: np.ndarray) -> list[str]:
    """Return each user's position warnings (inside the LER, on the array, behind it), numbered."""
    notes = position_warnings(served.site, users_wl)
    return [f"user {u}: {note}" for u, user_notes in enumerate(notes) for note in user_notes]


def _compute(
    served: ServedBasis, method: str, users_wl: np.ndarray, t_linear: float,
    options: MultiuserOptions,
) -> tuple[MultiPrecoder, float]:  # fmt: skip
    """Return the certified streams and the compute time, ms (steering vectors included)."""
    basis = served.basis
    start = time.perf_counter()
    a_users = basis.steering_matrix(users_wl, threads=1, order="F")
    precoder = solve_multiuser(method, basis, a_users, t_linear, options)
    elapsed = time.perf_counter() - start
    metrics.SOLVER_SECONDS.labels(method).observe(elapsed)
    return precoder, elapsed * 1e3


async def run_multiuser(engine: Engine, body: MultiuserRequest) -> MultiuserComputed:
    """Return the certified streams of the users of ``body``, or raise the fitting ApiError."""
    site = engine.site(body.ler_id)
    method = _method(body.method, body.min_sir_db)
    limit = engine.settings.max_users
    if len(body.users) > limit:
        raise TooManyUsers(
            f"{len(body.users)} users exceed the limit of {limit} served at once "
            f"(PRECODER_MAX_USERS); split them into groups"
        )
    threshold_db, t_linear = engine.threshold(site, body.threshold_db)
    served = engine.served(body.ler_id)
    users_wl = engine.positions_wl(site, body.users)
    _check_distinct(users_wl)
    options = MultiuserOptions(
        min_sir_db=MIN_SIR_DB if body.min_sir_db is None else body.min_sir_db
    )
    # The solvers work in the basis' internal power unit.
    args = (served, method, users_wl, t_linear / served.basis.power_scale, options)
    if method in engine.inline_methods:
        precoder, compute_ms = _compute(*args)
    else:
        precoder, compute_ms = await run_in_threadpool(_compute, *args)
    figures = (*precoder.user_power.tolist(), precoder.max_ler_power, precoder.scale)
    if not all(math.isfinite(v) for v in figures):
        raise PositionNotComputable(f"no finite precoders for the users {users_wl.tolist()}")
    unserved = len(precoder.served) - sum(precoder.served)
    if unserved:
        metrics.MULTIUSER_UNSERVED.labels(site.ler_id).inc(unserved)
    warnings = (*_position_warnings(served, users_wl), *precoder.warnings)
    return MultiuserComputed(precoder, served, threshold_db, compute_ms, warnings)
