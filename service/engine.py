"""What a precoder request does, between the HTTP layer and the solvers: one pipeline.

Every precoder request (one user, a batch, K users at once) goes through the
same steps of :class:`Engine`: it is checked against the configuration (LER,
method, threshold: :meth:`Engine.plan`), takes one
:class:`~service.cache.ServedBasis` for the whole computation, has its cost
predicted and refused at once if it cannot meet its deadline, converts the
user positions to wavelengths and the threshold to the basis' internal power
unit, and runs the solver named by the request through ``nearfield.solvers``
(the registry; each method's facts are its
:class:`~nearfield.solvers.Method`): on the
event loop itself for one user of ``PRECODER_INLINE_METHODS`` (DoSP: its
compute is cheaper than the hop to a thread, docs/performance.md), in a thread of the
server's pool for the other real-time methods and for batches, and in the
heavy-solver process pool (:mod:`service.heavy`) for ``PRECODER_HEAVY_METHODS``.
Multi-user methods run on the loop when named in ``PRECODER_INLINE_METHODS``, in
the thread pool otherwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import time
import weakref
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from starlette.concurrency import run_in_threadpool

from nearfield.basis import LerBasis
from nearfield.cause import (
    Cause,
    basis_ray_blocks,
    distance_note,
    far_distance_wl,
    ray_samples_many,
    weak_user_cause,
)
from nearfield.pattern import band_power
from nearfield.points import all_finite, as_points
from nearfield.solvers import (
    METHODS,
    MIN_SIR_DB,
    MULTIUSER_METHODS,
    MultiPrecoder,
    MultiuserOptions,
    Precoder,
    solve,
    solve_many,
    solve_multiuser,
)
from nearfield.steering import distances_wl
from nearfield.units import SPEED_OF_LIGHT_M_PER_S, db_to_linear, linear_to_db
from precoder.config import LerSite
from service import metrics
from service.cache import BasisCache, ServedBasis
from service.cost import CostModel, Prediction
from service.errors import (
    BasisBuildFailed,
    BasisNotBuilt,
    BasisStale,
    BasisUnavailable,
    BatchTooLarge,
    DuplicateUsers,
    InvalidRequest,
    PositionNotComputable,
    RequestTooCostly,
    SolverBusy,
    ThresholdTooLoose,
    TooManyUsers,
    UnknownLer,
)
from service.heavy import HeavyJob, HeavyPool
from service.settings import Settings

DEFAULT_METHOD = "dosp"
COMPUTE_SLOT_POLL_S = 0.02
"""How often a request waiting for a compute slot tries again, seconds."""
DEFAULT_MULTIUSER_METHOD = "dosp-zf"
#: The method ``min_sir_db`` applies to.
_SIR_METHOD = "dosp-rzf"
_ID_IN_MESSAGES = 64


@dataclass(frozen=True, eq=False)
class Computed:
    """One certified precoder and everything its response reports.

    Attributes
    ----------
    precoder : Precoder
        The solver's certified result (internal powers).
    served : ServedBasis
        The basis version it was computed with.
    threshold_db : float
        The threshold asked for (or the LER's), dB (relative to MRT, or to
        1 W/m^2 with spherical propagation).
    compute_ms : float
        Solver compute time, ms (steering vector, solve and certificate; a
        batch's time is shared equally among its users).
    warnings : tuple of str
        The precoder's warnings plus the service's (user inside the LER, ...).
    user_power_band_db : tuple of float, or None
        ``(min, max)`` of the user power over the band, dB (None without a band).
    """

    precoder: Precoder
    served: ServedBasis
    threshold_db: float
    compute_ms: float
    warnings: tuple[str, ...]
    user_power_band_db: tuple[float, float] | None = None

    @property
    def user_power(self) -> float:
        """User power at the carrier, linear, in the LER's power unit."""
        return self.precoder.user_power * self.served.basis.power_scale

    @property
    def user_power_db(self) -> float:
        """User power at the carrier, dB, in the LER's power unit."""
        return linear_to_db(self.user_power)

    @property
    def max_ler_power_db(self) -> float:
        """Certified max power over the LER's samples (and band), dB, in its power unit."""
        return linear_to_db(self.precoder.max_ler_power * self.served.basis.power_scale)

    @property
    def max_ler_power_hardware_db(self) -> float | None:
        """With a calibration model: the bound of the realised power, dB, in its power unit."""
        bound = self.precoder.max_ler_power_hardware
        return None if bound is None else linear_to_db(bound * self.served.basis.power_scale)

    @property
    def calibration_floor_db(self) -> float | None:
        """With a calibration model: the LER's calibration floor, dB, in its power unit."""
        floor = self.precoder.calibration_floor
        return None if floor is None else linear_to_db(floor * self.served.basis.power_scale)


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


@dataclass(frozen=True)
class _Plan:
    """A checked request: which basis, method and threshold, users in wavelengths."""

    served: ServedBasis
    method: str
    threshold_db: float
    t_linear: float
    users_wl: np.ndarray  # (U, 3)
    predicted_s: float = 0.0  # the cost model's compute time
    limit_s: float = 0.0  # the deadline it was checked against


class Engine:
    """Check and run precoder requests for the configured and runtime LERs."""

    def __init__(
        self,
        settings: Settings,
        cache: BasisCache,
        heavy: HeavyPool,
    ) -> None:
        self.settings = settings
        self.cache = cache
        self.heavy = heavy
        self.heavy_methods = settings.heavy_method_set
        self.inline_methods = settings.inline_method_set
        self.batch_threads = settings.batch_thread_count  # resolved once, not per request
        self.costs = CostModel()
        self._retry_after = {"Retry-After": str(settings.retry_after_s)}
        self.compute_slots = settings.compute_host_slots

    @property
    def sites(self) -> Mapping[str, LerSite]:
        """Every LER served now: the configuration's and the runtime ones (the cache's)."""
        return self.cache.sites

    # --- checks ------------------------------------------------------------------------

    def site(self, ler_id: str) -> LerSite:
        """Return the configured LER ``ler_id``, or raise UnknownLer (404)."""
        site = self.sites.get(ler_id)
        if site is None:
            shown = ler_id if len(ler_id) <= _ID_IN_MESSAGES else ler_id[:_ID_IN_MESSAGES] + "..."
            known = ", ".join(sorted(self.sites))
            raise UnknownLer(f"unknown LER {shown!r} (configured: {known})")
        return site

    def served(self, ler_id: str) -> ServedBasis:
        """Return the basis served for ``ler_id`` now, or raise the fitting 404/409/503 error."""
        self.site(ler_id)
        state = self.cache.state(ler_id)
        if state.served is not None and state.status == "ready":
            return state.served
        if state.status == "stale":
            raise BasisStale(state.message, self._retry_after)
        if state.status == "unavailable":
            raise BasisUnavailable(state.message, self._retry_after)
        runtime = self.cache.runtime
        failure = None if runtime is None else runtime.build_failure(ler_id)
        if failure is not None:
            raise BasisBuildFailed(
                f"the basis of LER {ler_id[:_ID_IN_MESSAGES]!r} could not be built: {failure}; "
                f"a new PUT /lers/{ler_id[:_ID_IN_MESSAGES]} retries it"
            )
        raise BasisNotBuilt(state.message, self._retry_after)

    @staticmethod
    def positions_wl(site: LerSite, positions: Sequence[Sequence[float]]) -> np.ndarray:
        """Return request positions (in the LER's access-point unit) in wavelengths, (P, 3).

        The one place where request coordinates become the maths' wavelengths
        (``[x, y]`` is ``[x, y, 0]``).
        """
        return users_in_wavelengths(positions, site.wavelengths_per_unit)

    @staticmethod
    def method(implied: str | None, requested: str | None) -> str:
        """Return the single-user method to run, or raise InvalidRequest (422).

        ``implied`` is the endpoint's (``/precoder/rzf`` implies ``rzf``), ``requested``
        the body's ``method``; they must agree when both are given.
        """
        if implied is not None and requested is not None and requested != implied:
            raise InvalidRequest(
                f"method {requested!r} conflicts with the endpoint's method {implied!r}; omit "
                f"`method` or use POST /precoder"
            )
        method = implied or requested or DEFAULT_METHOD
        if method not in METHODS:
            raise InvalidRequest(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
        return method

    @staticmethod
    def multiuser_method(requested: str | None, min_sir_db: float | None) -> str:
        """Return the multi-user method to run, or raise InvalidRequest (422)."""
        method = requested or DEFAULT_MULTIUSER_METHOD
        if method not in MULTIUSER_METHODS:
            known = ", ".join(MULTIUSER_METHODS)
            raise InvalidRequest(f"unknown multi-user method {method!r}; expected one of {known}")
        if min_sir_db is not None and method != _SIR_METHOD:
            raise InvalidRequest(
                f"min_sir_db applies to method {_SIR_METHOD!r} only ({method!r} cancels the "
                f"interference); omit it or use method {_SIR_METHOD!r}"
            )
        return method

    @staticmethod
    def threshold(site: LerSite, threshold_db: float | None) -> tuple[float, float]:
        """Return ``(threshold_db, t)``, ``t`` linear in the LER's power unit, or raise 422.

        ThresholdTooLoose when ``threshold_db`` is above the LER's configured limit.
        """
        if threshold_db is None:
            return site.threshold_db, site.threshold_linear
        if threshold_db > site.threshold_db:
            raise ThresholdTooLoose(
                f"threshold_db {threshold_db:g} dB is looser than the limit configured for LER "
                f"{site.ler_id!r} ({site.threshold_db:g} dB); a request may only make it stricter"
            )
        return float(threshold_db), db_to_linear(threshold_db)

    def plan(
        self,
        ler_id: str,
        users: Sequence[Sequence[float]],
        threshold_db: float | None,
        method: str,
    ) -> _Plan:
        """Return the checked plan of a request for ``users`` of LER ``ler_id`` by ``method``.

        The one pipeline of every precoder request: the LER (404), a threshold only
        stricter than the LER's (422, before the basis' 409/503), the basis served
        now, the predicted cost (422 when it cannot meet its deadline) and the
        positions in wavelengths. ``method`` is already checked.
        """
        site = self.site(ler_id)
        self.threshold(site, threshold_db)  # 422 before 409
        served = self.served(ler_id)
        # The served basis' own LER: a redefined runtime LER's previous one while it rebuilds.
        site = served.site
        threshold_db, t_linear = self.threshold(site, threshold_db)
        prediction = self.check_cost(method, served.basis, len(users))
        users_wl = self.positions_wl(site, users)
        # Solvers work in the basis' internal power unit.
        return _Plan(
            served,
            method,
            threshold_db,
            t_linear / served.basis.power_scale,
            users_wl,
            prediction.seconds,
            prediction.limit_seconds,
        )

    def check_cost(self, method: str, basis: LerBasis, users: int) -> Prediction:
        """Return if ``users`` users of ``method`` fit the deadline; raise RequestTooCostly (422).

        The deadline is PRECODER_HEAVY_TIMEOUT_S for a heavy method, else
        PRECODER_COMPUTE_BUDGET_S (:mod:`service.cost`).
        """
        heavy = method in self.heavy_methods
        limit = self.settings.heavy_timeout_s if heavy else self.settings.compute_budget_s
        prediction = self.costs.predict(method, basis, users, limit)
        if prediction.fits:
            return prediction
        setting = "PRECODER_HEAVY_TIMEOUT_S" if heavy else "PRECODER_COMPUTE_BUDGET_S"
        most = prediction.most_users
        advice = (
            f"send at most {most} user(s) per request"
            if most >= 1
            else f"not even one user fits: use a real-time method (dosp, rzf) or raise {setting}"
        )
        raise RequestTooCostly(
            f"{users} {method} user(s) on this LER (N={basis.n_elements}, rank {basis.rank}, "
            f"{basis.n_columns} constraint columns) would take about {prediction.seconds:.3g} s "
            f"({prediction.per_user_seconds:.3g} s each), more than the {limit:g} s limit "
            f"{setting}; {advice}"
        )

    # --- computing ---------------------------------------------------------------------

    def _finish(self, plan: _Plan, precoders: Sequence[Precoder], ms: float) -> list[Computed]:
        """Return the results of ``precoders`` (one per user of the plan, in order)."""
        site = plan.served.site
        basis = plan.served.basis
        notes = position_warnings(site, plan.users_wl)
        isfinite = math.isfinite
        for u, p in enumerate(precoders):
            if not (isfinite(p.user_power) and isfinite(p.max_ler_power) and isfinite(p.scale)):
                raise PositionNotComputable(
                    f"no finite precoder for user position {tuple(plan.users_wl[u].tolist())} "
                    f"(wavelengths)"
                )
        # The users served at or below the threshold get their position's cause, all at once.
        weak = [u for u, p in enumerate(precoders) if p.user_power <= plan.t_linear]
        causes: dict[int, str | None] = {}
        if weak:
            weak_wl = plan.users_wl[weak]
            mrt = [_mrt_power(basis, user_wl) for user_wl in weak_wl]
            weak_notes = weak_user_notes(site, basis, weak_wl, mrt, plan.t_linear)
            causes = dict(zip(weak, weak_notes, strict=True))
        served, threshold_db, banded = plan.served, plan.threshold_db, basis.radio.band is not None
        results = []
        for u, (precoder, user_notes) in enumerate(zip(precoders, notes, strict=True)):
            band = band_power_db(basis, precoder.weights, plan.users_wl[u]) if banded else None
            # The LER's configuration warnings are GET /lers' (and the precompute's), not
            # every answer's: an answer warns about what is true of this request.
            warnings = (*user_notes, *precoder.warnings)
            cause = causes.get(u)
            if cause is not None:
                warnings = (*warnings, cause)
            if len(warnings) > 1:
                warnings = tuple(dict.fromkeys(warnings))  # each once, in order
            results.append(Computed(precoder, served, threshold_db, ms, warnings, band))
        return results

    def _solve_inline(self, plan: _Plan) -> list[Computed]:
        """Run a real-time method in the calling thread; return the results in user order.

        A batch shares its users among ``batch_threads`` threads (steering
        vectors, solve and certificate), each with the process's BLAS threads.
        """
        basis = plan.served.basis
        start = time.perf_counter()
        if plan.users_wl.shape[0] == 1:
            a_us = basis.steering_vector(plan.users_wl[0])
            precoders = [solve(plan.method, basis, a_us, plan.t_linear)]
        else:
            threads = self.batch_threads
            a_users = basis.steering_matrix(plan.users_wl, threads=threads, order="F")
            precoders = solve_many(plan.method, basis, a_users, plan.t_linear, threads=threads)
        elapsed = time.perf_counter() - start
        metrics.SOLVER_SECONDS.labels(plan.method).observe(elapsed)
        self.costs.observe(plan.method, basis, len(precoders), elapsed)
        return self._finish(plan, precoders, elapsed * 1e3 / len(precoders))

    async def _solve_heavy(self, plan: _Plan) -> list[Computed]:
        """Run a heavy method in the process pool; return the results in user order."""
        served = plan.served
        job = HeavyJob(
            store_url=self.settings.store,
            ler_id=served.site.ler_id,
            version=served.version,
            fingerprint=served.info.fingerprint,
            method=plan.method,
            users_wl=plan.users_wl,
            t_linear=plan.t_linear,
            hardware=served.basis.radio.hardware,
        )
        result = await self.heavy.run(job, served.basis)
        metrics.SOLVER_SECONDS.labels(plan.method).observe(result.compute_ms / 1e3)
        seconds = result.compute_ms / 1e3
        self.costs.observe(plan.method, served.basis, len(result.precoders), seconds)
        return self._finish(plan, result.precoders, result.compute_ms / len(result.precoders))

    async def _run(self, plan: _Plan) -> list[Computed]:
        async with self._costly(plan):
            return await self._compute(plan)

    @contextlib.asynccontextmanager
    async def _costly(self, plan: _Plan) -> AsyncIterator[None]:
        """Hold one of the host's compute slots while ``plan`` computes, if it is costly."""
        if plan.predicted_s < self.settings.compute_slot_min_s:
            yield  # the real-time path: no slot, no file
            return
        fd = await self._compute_slot(plan.predicted_s, plan.limit_s)
        try:
            yield
        finally:
            os.close(fd)  # frees the slot

    async def _compute(self, plan: _Plan) -> list[Computed]:
        if plan.method in self.heavy_methods:
            return await self._solve_heavy(plan)
        if plan.method in self.inline_methods and plan.users_wl.shape[0] == 1:
            return self._solve_inline(plan)
        return await run_in_threadpool(self._solve_inline, plan)

    async def _compute_slot(self, predicted_s: float, limit_s: float) -> int:
        """Return a held compute slot of the host (a descriptor), waiting within the deadline.

        Raises SolverBusy (429, Retry-After) at once when every slot is held by
        computes expected to end too late for this one to finish within
        ``limit_s``, and when the wait runs out (the holders ran past their estimate).
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + max(limit_s - predicted_s, 0.0)
        while True:
            fd = self.compute_slots.try_acquire(time.time() + predicted_s)
            if fd is not None:
                return fd
            free_at = self.compute_slots.earliest_end()
            wait_s = 0.0 if free_at is None else max(free_at - time.time(), 0.0)
            if loop.time() + wait_s > deadline:
                count = self.compute_slots.count
                raise SolverBusy(
                    f"the host's {count} compute slot(s) (PRECODER_COMPUTE_SLOTS) are busy for "
                    f"about {wait_s:.3g} s more; this request's {predicted_s:.3g} s of compute "
                    f"would end past its {limit_s:g} s limit: retry later",
                    headers={"Retry-After": str(max(1, math.ceil(wait_s)))},
                )
            await asyncio.sleep(COMPUTE_SLOT_POLL_S)

    async def precoder(
        self,
        ler_id: str,
        user: tuple[float, float],
        threshold_db: float | None,
        requested_method: str | None,
        implied_method: str | None = None,
    ) -> Computed:
        """Return the certified precoder for one user (position in the LER's AP unit)."""
        method = self.method(implied_method, requested_method)
        plan = self.plan(ler_id, [user], threshold_db, method)
        return (await self._run(plan))[0]

    async def batch(
        self,
        ler_id: str,
        users: Sequence[tuple[float, float]],
        threshold_db: float | None,
        requested_method: str | None,
    ) -> list[Computed]:
        """Return the certified precoders of many users of one LER, in order."""
        if len(users) > self.settings.max_batch:
            raise BatchTooLarge(
                f"batch of {len(users)} users exceeds the limit of {self.settings.max_batch} "
                f"(PRECODER_MAX_BATCH); split it"
            )
        plan = self.plan(ler_id, users, threshold_db, self.method(None, requested_method))
        return await self._run(plan)

    async def multiuser(
        self,
        ler_id: str,
        users: Sequence[Sequence[float]],
        threshold_db: float | None,
        requested_method: str | None,
        min_sir_db: float | None = None,
    ) -> MultiuserComputed:
        """Return the certified streams of K users of one LER served at once."""
        self.site(ler_id)
        method = self.multiuser_method(requested_method, min_sir_db)
        limit = self.settings.max_users
        if len(users) > limit:
            raise TooManyUsers(
                f"{len(users)} users exceed the limit of {limit} served at once "
                f"(PRECODER_MAX_USERS); split them into groups"
            )
        plan = self.plan(ler_id, users, threshold_db, method)
        if plan.served.site.radio.hardware is not None:
            raise InvalidRequest(
                f"LER {ler_id!r}'s access point {plan.served.site.access_point_id!r} has "
                f"hardware (quantised phase shifters): phase shifters steer one stream, so it "
                f"cannot serve several users at once; use POST /precoder/batch for each user's "
                f"own precoder"
            )
        _check_distinct(plan.users_wl)
        options = MultiuserOptions(min_sir_db=MIN_SIR_DB if min_sir_db is None else min_sir_db)
        async with self._costly(plan):
            if method in self.inline_methods:
                precoder, compute_ms = self._solve_multiuser(plan, options)
            else:
                precoder, compute_ms = await run_in_threadpool(self._solve_multiuser, plan, options)
        figures = (*precoder.user_power.tolist(), precoder.max_ler_power, precoder.scale)
        if not all(math.isfinite(v) for v in figures):
            raise PositionNotComputable(
                f"no finite precoders for the users {plan.users_wl.tolist()} (wavelengths)"
            )
        unserved = len(precoder.served) - sum(precoder.served)
        if unserved:
            metrics.MULTIUSER_UNSERVED.labels(plan.served.site.ler_id).inc(unserved)
        notes = position_warnings(plan.served.site, plan.users_wl)
        numbered = [
            f"user {u}: {note}" for u, user_notes in enumerate(notes) for note in user_notes
        ]
        warnings = tuple(dict.fromkeys((*numbered, *precoder.warnings)))  # each once, in order
        return MultiuserComputed(precoder, plan.served, plan.threshold_db, compute_ms, warnings)

    def _solve_multiuser(
        self, plan: _Plan, options: MultiuserOptions
    ) -> tuple[MultiPrecoder, float]:
        """Return the certified streams and the compute time, ms (steering vectors included)."""
        basis = plan.served.basis
        start = time.perf_counter()
        a_users = basis.steering_matrix(plan.users_wl, threads=1, order="F")
        precoder = solve_multiuser(plan.method, basis, a_users, plan.t_linear, options)
        elapsed = time.perf_counter() - start
        metrics.SOLVER_SECONDS.labels(plan.method).observe(elapsed)
        self.costs.observe(plan.method, basis, len(precoder.served), elapsed)
        return precoder, elapsed * 1e3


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


def _mrt_power(basis: LerBasis, user_wl: np.ndarray) -> float:
    """Return ``||a_us||^2``, what MRT delivers to the user (internal).

    The paper's model's steering vectors have unit norm: no steering vector is made
    again for it (the others' norms depend on the position).
    """
    if basis.radio.gain() is None:
        return 1.0 / basis.power_scale
    a_us = basis.steering_vector(user_wl)
    return float(np.vdot(a_us, a_us).real)


def users_in_wavelengths(
    users: Sequence[Sequence[float]], wavelengths_per_unit: float
) -> np.ndarray:
    """Return positions ``[x, y]`` or ``[x, y, z]`` (the LER's unit) as ``(U, 3)`` wavelengths."""
    rows = np.array([[*u, *_NO_Z[len(u) :]] for u in users], dtype=np.float64).reshape(-1, 3)
    if not all_finite(rows):
        as_points(rows)  # refuses them, its error naming what is wrong
    rows *= wavelengths_per_unit
    return rows


#: What ``[x, y]`` lacks: ``z = 0``.
_NO_Z = (0.0, 0.0, 0.0)


#: A user closer than this to an element (wavelengths) is "on the array".
_ON_ARRAY_WL = 0.5


@dataclass(frozen=True)
class _Surroundings:
    """What :func:`position_warnings` needs of an LER, computed once per site.

    The boxes are ``(2, 3)`` arrays for many users at once and tuples of floats
    (``*_lo``, ``*_hi``) for one user, whose plain float tests cost a tenth of the
    array operations'.
    """

    region_box: np.ndarray  # (2, 3): the LER's shapes' bounding box, wavelengths
    array_box: np.ndarray  # (2, 3): the elements' bounding box grown by _ON_ARRAY_WL
    centre: np.ndarray  # the array's centre, near enough for "hundreds of metres"
    element_centre: np.ndarray  # the elements' mean: where the radiating half-space starts
    normal: np.ndarray | None  # the elements' normal; None for isotropic elements
    wavelength_m: float | None
    far_wl: float
    fraunhofer_wl: float
    region_lo: tuple[float, ...]
    region_hi: tuple[float, ...]
    array_lo: tuple[float, ...]
    array_hi: tuple[float, ...]


#: Per served site (a reload makes new sites; the old ones' entries go with them).
_SURROUNDINGS: weakref.WeakKeyDictionary[LerSite, _Surroundings] = weakref.WeakKeyDictionary()


def _surroundings(site: LerSite) -> _Surroundings:
    cached = _SURROUNDINGS.get(site)
    if cached is not None:
        return cached
    radio = site.radio
    wavelength_m = SPEED_OF_LIGHT_M_PER_S / site.frequency_hz if site.frequency_hz else None
    far_wl, fraunhofer_wl = far_distance_wl(radio.element_box, wavelength_m)
    region_box = np.asarray(site.region.bounds, dtype=np.float64).T.copy()  # (2, 3)
    array_box = radio.element_box + np.array([[-_ON_ARRAY_WL], [_ON_ARRAY_WL]])
    normal = None if radio.pattern.isotropic else np.asarray(radio.pattern.normal, dtype=float)
    found = _Surroundings(
        region_box=region_box,
        array_box=array_box,
        centre=radio.element_box.mean(axis=0),
        element_centre=radio.elements_wl.mean(axis=0),
        normal=normal,
        wavelength_m=wavelength_m,
        far_wl=far_wl,
        fraunhofer_wl=fraunhofer_wl,
        region_lo=tuple(region_box[0].tolist()),
        region_hi=tuple(region_box[1].tolist()),
        array_lo=tuple(array_box[0].tolist()),
        array_hi=tuple(array_box[1].tolist()),
    )
    _SURROUNDINGS[site] = found
    return found


def _within(users_wl: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Return the indices of the users inside the axis-aligned ``box`` (2, 3)."""
    return np.flatnonzero(np.all((users_wl >= box[0]) & (users_wl <= box[1]), axis=1))


#: One user's position facts: inside the LER, distance to the nearest element (inf when
#: outside the array's box), behind the array, distance to the array's centre (wavelengths).
_Facts = tuple[bool, float, bool, float]


def _users_facts(site: LerSite, where: _Surroundings, users_wl: np.ndarray) -> list[_Facts]:
    """Return every user's :data:`_Facts`, as array operations over the users."""
    # The exact tests only for the users inside the boxes they need (usually none).
    inside = np.zeros(users_wl.shape[0], dtype=bool)
    candidates = _within(users_wl, where.region_box)
    if candidates.size:
        inside[candidates] = site.region.contains(users_wl[candidates])
    nearest = np.full(users_wl.shape[0], np.inf)
    near = _within(users_wl, where.array_box)
    if near.size:  # distances only for users within the array's bounding box
        nearest[near] = distances_wl(site.radio.elements_wl, users_wl[near]).min(axis=0)
    behind = _behind(site, users_wl)
    away = np.sqrt(((users_wl - where.centre) ** 2).sum(axis=1))
    return list(zip(inside.tolist(), nearest.tolist(), behind.tolist(), away.tolist(), strict=True))


def _one_user_facts(site: LerSite, where: _Surroundings, users_wl: np.ndarray) -> _Facts:
    """Return the one user's :data:`_Facts` (``users_wl`` (1, 3)): the same tests, in floats."""
    user = users_wl[0].tolist()

    def within(lo: tuple[float, ...], hi: tuple[float, ...]) -> bool:
        return all(low <= value <= high for value, low, high in zip(user, lo, hi, strict=True))

    inside = within(where.region_lo, where.region_hi) and bool(site.region.contains(users_wl)[0])
    nearest = math.inf
    if within(where.array_lo, where.array_hi):
        nearest = float(distances_wl(site.radio.elements_wl, users_wl).min())
    behind = bool(_behind(site, users_wl)[0])
    away = math.dist(user, where.centre.tolist())
    return inside, nearest, behind, away


def position_warnings(site: LerSite, users_wl: np.ndarray) -> list[tuple[str, ...]]:
    """Return, per user, the warnings its position deserves (inside the LER, on the array, ...)."""
    where = _surroundings(site)
    if users_wl.shape[0] == 1:  # the real-time path
        facts = [_one_user_facts(site, where, users_wl)]
    else:
        facts = _users_facts(site, where, users_wl)
    radio = site.radio
    wavelength_m, far_wl, fraunhofer_wl = where.wavelength_m, where.far_wl, where.fraunhofer_wl
    out = []
    for is_inside, gap, is_behind, far in facts:
        notes = []
        if far > far_wl:
            notes.append(distance_note("the user", far, fraunhofer_wl, wavelength_m))
        if is_inside:
            notes.append(
                f"the user is inside LER {site.ler_id!r}: the power it can receive is limited by "
                f"the threshold"
            )
        if gap < _ON_ARRAY_WL:
            notes.append(
                f"the user is {gap:.3g} wavelengths from an element, on the array: the model "
                f"(point sources, far from each element) does not hold there"
            )
        if is_behind:
            notes.append(
                "the user is behind the array's radiating half-space (element normal "
                f"{list(radio.pattern.normal)}): the elements send it nothing"
            )
        out.append(tuple(notes))
    return out


def _behind(site: LerSite, users_wl: np.ndarray) -> np.ndarray:
    """Return which users lie behind the elements' radiating half-space (cosine patterns)."""
    where = _surroundings(site)
    if where.normal is None:
        return np.zeros(users_wl.shape[0], dtype=bool)
    return (users_wl - where.element_centre) @ where.normal <= 0


def weak_user_notes(
    site: LerSite,
    basis: LerBasis,
    users_wl: np.ndarray,
    a_us_norm2: Sequence[float],
    t_linear: float,
) -> list[str | None]:
    """Return why each user served at or below the threshold is (its position, not the method's).

    ``users_wl`` is ``(W, 3)``; ``a_us_norm2`` their ``||a_us||^2`` (what MRT
    would deliver) and ``t_linear`` the threshold, all internal. None where
    :func:`position_warnings` says it already (inside the LER, behind the array):
    each cause is said once. The ray tests of all the users are one compiled call.
    """
    shadow, in_front = ray_samples_many(
        site.radio.elements_wl, basis.points_wl, users_wl, site.sampling_step_wl,
        basis_ray_blocks(basis),
    )  # fmt: skip
    inside = site.region.contains(users_wl)
    behind = _behind(site, users_wl)
    notes = []
    for u, mrt in enumerate(a_us_norm2):
        cause = weak_user_cause(
            inside=bool(inside[u]),
            behind=bool(behind[u]),
            shadow=bool(shadow[u]),
            in_front=bool(in_front[u]),
            mrt_power=mrt,
            threshold=t_linear,
        )
        notes.append(_weak_user_text(site, basis, cause, mrt, t_linear))
    return notes


def _weak_user_text(
    site: LerSite, basis: LerBasis, cause: Cause, a_us_norm2: float, t_linear: float
) -> str | None:
    """Return the note of a weak user's ``cause`` (None for those said elsewhere)."""
    ler = f"LER {site.ler_id!r}"
    if cause in ("inside", "behind"):
        return None
    if cause == "too_far":
        unit = basis.radio.propagation.db_unit
        mrt_db = linear_to_db(a_us_norm2 * basis.power_scale)
        limit_db = linear_to_db(t_linear * basis.power_scale)
        return (
            f"the user is too far for the limit: even MRT delivers only {mrt_db:.2f} {unit} "
            f"there, not above the limit {limit_db:.2f} {unit}"
        )
    if cause == "shadow":
        return (
            f"the user is in {ler}'s shadow: the LER lies between the array and the user, so "
            f"every beam towards the user crosses it"
        )
    if cause == "in_front":
        return (
            f"the user is in front of {ler} as the array sees it (the LER lies behind the user, "
            f"in the same direction): at this limit its beam cannot be held off the LER"
        )
    return (
        f"the user is close to {ler} as the array sees it: at this limit its beam cannot be "
        f"separated from the LER's"
    )


#: Evaluations per cycle of the user power's variation over the band (at least 9 in all).
_BAND_POINTS_PER_CYCLE = 8


def band_power_db(basis: LerBasis, weights: np.ndarray, user_wl: np.ndarray) -> tuple[float, float]:
    """Return ``(min, max)`` of the user's power over the band, dB in the LER's power unit.

    Evaluated on an even grid of frequencies, ``8`` per cycle of the fastest
    variation the user's element distances allow (``spread * B / fc`` cycles
    over the band), at least 9, both edges included.
    """
    band = basis.radio.band
    assert band is not None
    d = distances_wl(basis.elements_wl, user_wl.reshape(1, 3))[:, 0]
    cycles = float(d.max() - d.min()) * band.relative_bandwidth
    count = min(max(9, math.ceil(_BAND_POINTS_PER_CYCLE * cycles) + 1), 1025)
    power = band_power(weights, basis.radio, user_wl, band.dense_ratios(count))
    return linear_to_db(float(power.min())), linear_to_db(float(power.max()))
