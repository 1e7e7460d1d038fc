"""Each worker's in-memory bases, and the thread that keeps them in step with the store.

A :class:`BasisCache` holds, per configured LER, one immutable
:class:`LerState`: its status and the :class:`ServedBasis` (site, version
info, arrays) being served. A request reads the state once and computes with
that one object from start to end, so it always uses, and reports, a single
version. The reloader thread polls ``store.current(ler_id)`` every
``poll_interval_s`` (1 s by default) and, when the current version changes,
reads the new record, checks it and swaps the state in with one assignment.

Runtime LERs (:mod:`service.runtime`): at each poll the cache first asks its
``runtime`` source for the runtime LERs resolved against the configuration,
adds the new ones (``not_built`` until their basis is current: 409
``basis_not_built``), drops the deleted ones (404 from then on) and takes the
new site of a redefined one. A runtime LER's basis is served only when the
store's current version has its definition's fingerprint; while a changed
definition is rebuilt, the basis loaded for the previous definition keeps
being served (with that definition's site, so its own limit), and a worker
that has none loaded (started meanwhile) serves nothing until the new one is
current. Readiness (``ready``) counts the configuration file's LERs only: a
runtime LER being built does not take a replica out of service.

What happens when things go wrong:

- store unreachable: every loaded basis keeps being served; ``store_ok`` is
  False (``/readyz`` 503) until a poll succeeds again; a store that hangs
  (a stopped server, a partition dropping packets: the poll waits for its
  socket timeout, minutes with retries) counts as unreachable once no poll
  has succeeded for ``stale_after_s`` (5 polls, at least 5 s);
- no basis stored yet: ``not_built`` (requests answer 409 with Retry-After);
  a configuration LER's basis that disappears from the store later (e.g. Redis
  restarted without persistence) keeps being served, and the worker writes the
  served copy back to the store (a new version, the same arrays, its metadata's
  ``restored_from`` naming the lost version) under the LER's write lock, so
  that restarts and other replicas find it again; ``/readyz`` lists it among its
  problems (still 200: what is served is certified) until the store holds a basis
  again. A runtime LER's lost basis is built again by the runtime's own rule;
- the stored basis' fingerprint differs from the configured LER's (the
  configuration changed and the precompute was not rerun, or was run with
  another configuration): ``stale``, and it is NOT served (409 ``basis_stale``)
  whatever was loaded before: the store's current version is the truth, and
  disagreeing with it means the LER the service protects is not the one the
  basis describes;
- a record that fails its checks (:class:`~precoder.store.base.CorruptRecord`):
  refused, reported in the LER's message (``GET /lers``), in one log line and
  in ``precoder_basis_refused_total``; the previously loaded version keeps
  being served, and the bad version is not read again. A damaged current
  pointer is reported the same way (logged once, not at every poll).
"""

from __future__ import annotations

import ctypes
import logging
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from nearfield.basis import LerBasis, with_hardware
from nearfield.solvers import prepare
from precoder.config import LerSite
from precoder.store.base import (
    BasisStore,
    CorruptRecord,
    StoreError,
    StoreLocked,
    StoreUnavailable,
    VersionInfo,
)
from service import metrics
from service.schemas import LerStatus

log = logging.getLogger("service.cache")


@dataclass(frozen=True, eq=False)
class ServedBasis:
    """One loaded version of an LER's basis, with the configured site it was checked against."""

    site: LerSite
    info: VersionInfo
    basis: LerBasis

    @property
    def version(self) -> str:
        """The basis version, as the store names it."""
        return self.info.version


@dataclass(frozen=True, eq=False)
class LerState:
    """What a worker can serve for one LER, swapped as a whole."""

    status: LerStatus
    served: ServedBasis | None = None
    message: str = ""
    #: Served from memory although the store lost its basis (``/readyz`` reports it).
    store_lost: bool = False


class RuntimeSource(Protocol):
    """Where the cache learns the runtime LERs (:class:`service.runtime.RuntimeLers`)."""

    def poll(self) -> dict[str, LerSite]:
        """Return every runtime LER resolved (StoreUnavailable if the store is down)."""
        ...

    def build_failure(self, ler_id: str) -> str | None:
        """Return why the current definition's build failed, or None if it has not."""
        ...


class BasisCache:
    """The bases of every configured and runtime LER, kept current by a poll of the store.

    ``sites`` are the configuration file's LERs (fixed); ``runtime``, if
    given, is polled for the runtime ones. :attr:`sites` is every LER served
    now, replaced whole when it changes (readers never see it half-updated).
    """

    def __init__(
        self,
        sites: Mapping[str, LerSite],
        store: BasisStore,
        poll_interval_s: float = 1.0,
        runtime: RuntimeSource | None = None,
    ) -> None:
        self.sites: dict[str, LerSite] = dict(sites)
        self.config_ids = frozenset(sites)
        self.runtime = runtime
        self.store = store
        self.poll_interval_s = poll_interval_s
        self._states: dict[str, LerState] = {
            ler_id: LerState("not_built", message="not loaded yet") for ler_id in self.sites
        }
        self._refused: dict[str, str] = {}  # ler_id -> version that failed its checks
        self.stale_after_s = max(5.0, 5 * poll_interval_s)
        self._store_ok = False
        self._store_message = "store not polled yet"
        self._last_ok = 0.0  # time.monotonic() of the last poll that reached the store
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._refresh_lock = threading.Lock()
        self._trims_left = 0  # polls that still give freed memory back (a basis was replaced)

    def state(self, ler_id: str) -> LerState:
        """Return the current state of an LER (KeyError if it is unknown)."""
        return self._states[ler_id]

    def states(self) -> dict[str, LerState]:
        """Return a snapshot of every LER's state."""
        return dict(self._states)

    def load_now(self, ler_id: str) -> None:
        """Bring ``ler_id`` up to date now rather than at the next poll (if it is known here).

        StoreUnavailable propagates; a record that fails its checks is refused and
        reported as at a poll; an LER this worker does not know yet (a runtime LER
        defined since its last poll) is left to that poll.
        """
        with self._refresh_lock:
            if ler_id in self.sites:
                try:
                    self._refresh_one(ler_id)
                except StoreUnavailable:
                    raise
                except StoreError as exc:  # this LER's pointer or record only
                    self._note_problem(ler_id, exc)

    def _poll_age_s(self) -> float:
        return time.monotonic() - self._last_ok

    @property
    def store_ok(self) -> bool:
        """True while the last poll reached the store and is recent (a hung store is not ok)."""
        return self._store_ok and self._poll_age_s() <= self.stale_after_s

    @property
    def store_message(self) -> str:
        """Why the store is not ok ('' when it is)."""
        if self._store_ok and not self.store_ok:
            return (
                f"store {self.store.url} has not answered a poll for {self._poll_age_s():.0f} s "
                f"(hung, or the network drops packets)"
            )
        return self._store_message

    @property
    def ready(self) -> bool:
        """True when the store answers and every LER of the configuration has a basis served."""
        states = self._states
        return self.store_ok and all(states[ler_id].status == "ready" for ler_id in self.config_ids)

    def refresh(self) -> None:
        """Poll the store once for every LER and swap in any new valid version."""
        with self._refresh_lock:
            down: StoreError | None = None
            if self.runtime is not None:
                try:
                    self._apply_runtime(self.runtime.poll())
                except StoreUnavailable as exc:
                    down = exc
            for ler_id in list(self.sites) if down is None else ():
                try:
                    self._refresh_one(ler_id)
                except StoreUnavailable as exc:
                    down = exc
                    break
                except StoreError as exc:  # this LER's pointer or record only
                    self._note_problem(ler_id, exc)
            if down is None:
                try:
                    self.store.ping()
                except StoreError as exc:
                    down = exc
            if down is not None:
                if self._store_ok:
                    log.warning("store %s unreachable: %s", self.store.url, down)
                self._store_ok = False
                self._store_message = f"store {self.store.url} unreachable: {down}"
            else:
                if not self.store_ok:
                    log.info("store %s reachable", self.store.url)
                self._store_ok = True
                self._store_message = ""
                self._last_ok = time.monotonic()
            metrics.STORE_UP.set(1 if self._store_ok else 0)
            if self._trims_left:  # this poll and the next: a request may still hold the old one
                self._trims_left -= 1
                release_freed_memory()

    def _apply_runtime(self, runtime: Mapping[str, LerSite]) -> None:
        """Add, replace and drop the runtime LERs to match ``runtime`` (config LERs win)."""
        sites = {ler_id: self.sites[ler_id] for ler_id in self.config_ids}
        sites.update((k, v) for k, v in runtime.items() if k not in self.config_ids)
        states = {k: v for k, v in self._states.items() if k in sites}
        for ler_id in sites.keys() - self._states.keys():
            states[ler_id] = LerState("not_built", message=_building_message(ler_id))
        gone = {k: v for k, v in self._states.items() if k not in sites}
        self.sites = sites  # each one assignment: a reader sees the old dict or the new
        self._states = states
        for ler_id, old in gone.items():
            if old.served is not None:
                self._trims_left = _TRIMS_AFTER_RELEASE
            self._refused.pop(ler_id, None)
            log.info("LER %s: deleted, no longer served", ler_id)
            metrics.note_basis_swap(ler_id, old.served.version if old.served else None, None)

    def _note_problem(self, ler_id: str, exc: StoreError) -> None:
        """Record a store problem of one LER; keep serving what is loaded."""
        state = self._states[ler_id]
        if state.served is not None:
            new = LerState(
                "ready", state.served, f"{exc}; serving the loaded version {state.served.version}"
            )
        elif isinstance(exc, CorruptRecord):  # the store answers; its record is unusable
            new = LerState("not_built", message=f"{exc}; rebuild it (python -m precompute --force)")
        else:
            new = LerState("unavailable", message=str(exc))
        if new.message != state.message:  # once per problem, not at every poll
            log.error("LER %s: %s", ler_id, new.message)
        self._set(ler_id, new)

    def _set(self, ler_id: str, new: LerState) -> None:
        old = self._states[ler_id]
        old_version = old.served.version if old.served else None
        new_version = new.served.version if new.served else None
        self._states[ler_id] = new  # one assignment: readers see the old state or the new
        if old_version != new_version:
            if old_version is not None:
                self._trims_left = _TRIMS_AFTER_RELEASE
            metrics.note_basis_swap(ler_id, old_version, new_version)
            log.info("LER %s: now serving %s (was %s)", ler_id, new_version, old_version)

    def _restore(self, ler_id: str, served: ServedBasis) -> str:
        """Write the served basis of ``ler_id`` back to a store that lost it; return what to say.

        Under the LER's write lock, taken without waiting (another worker or a
        precompute holding it is writing already) and only while the store
        still has no current version. Store failures are logged and said.
        """
        try:
            with self.store.write_lock(ler_id, timeout_s=0.0):
                if self.store.current(ler_id) is not None:
                    return ""
                metadata = {**served.info.metadata, "restored_from": served.version}
                basis = with_hardware(served.basis, None)  # as stored: without the hardware
                info = self.store.put(ler_id, basis, metadata)
        except StoreLocked:
            return "; another writer is writing it"
        except StoreError as exc:
            log.warning("LER %s: could not write the served basis back: %s", ler_id, exc)
            return f"; writing it back failed: {exc}"
        log.warning("LER %s: the store had lost its basis; wrote the served %s back as %s",
                    ler_id, served.version, info.version)  # fmt: skip
        return f", written back to the store as version {info.version}"

    def _refresh_one(self, ler_id: str) -> None:
        """Bring one LER up to date; StoreUnavailable propagates (the store is down)."""
        site = self.sites[ler_id]
        state = self._states[ler_id]
        try:
            info = self.store.current(ler_id)
        except CorruptRecord as exc:
            raise CorruptRecord(f"damaged current pointer, not followed: {exc}") from None
        if info is None:
            if state.served is not None and ler_id not in self.config_ids:
                self._set(ler_id, LerState("not_built", message=_building_message(ler_id)))
            elif state.served is not None:
                message = (
                    f"the store holds no basis for {ler_id!r} any more; serving the loaded "
                    f"version {state.served.version}{self._restore(ler_id, state.served)}"
                )
                self._set(ler_id, LerState("ready", state.served, message, store_lost=True))
            elif ler_id in self.config_ids:
                self._set(ler_id, LerState("not_built", message=_not_built_message(site)))
            else:
                self._set(ler_id, LerState("not_built", message=_building_message(ler_id)))
            return
        if info.fingerprint != site.fingerprint:
            if ler_id in self.config_ids:
                self._set(ler_id, LerState("stale", message=_stale_message(site, info)))
            elif state.served is not None:  # a redefined runtime LER: the previous one meanwhile
                message = (
                    f"the new definition of {ler_id!r} is being built; serving the previous "
                    f"definition's basis {state.served.version} meanwhile"
                )
                self._set(ler_id, LerState("ready", state.served, message))
            else:
                self._set(ler_id, LerState("not_built", message=_building_message(ler_id)))
            return
        if state.served is not None and state.served.version == info.version:
            if state.served.site is not site:  # redefined with the same basis (its limit, say)
                basis = with_hardware(state.served.basis, site.radio.hardware)
                if basis is not state.served.basis:
                    prepare(basis)
                served = ServedBasis(site, state.served.info, basis)
                self._set(ler_id, LerState("ready", served))
            elif state.message:
                self._set(ler_id, LerState("ready", state.served))
            return
        if self._refused.get(ler_id) == info.version:
            return
        try:
            stored = self.store.get(ler_id, info.version)
        except CorruptRecord as exc:
            self._refused[ler_id] = info.version
            metrics.BASIS_REFUSED.labels(ler_id).inc()
            self._note_problem(ler_id, CorruptRecord(f"version {info.version} refused: {exc}"))
            return
        basis = stored.basis
        if (
            basis.fingerprint != site.fingerprint
            or basis.n_elements != site.n_elements
            or basis.n_samples != site.n_samples
        ):
            self._set(ler_id, LerState("stale", message=_stale_message(site, stored.info)))
            return
        # A stored basis records no hardware: its access point's comes from the configuration.
        basis = with_hardware(basis, site.radio.hardware)
        prepare(basis)  # the solvers' per-basis caches, built here rather than by a request
        self._set(ler_id, LerState("ready", ServedBasis(site, stored.info, basis)))

    def _run(self) -> None:
        while not self._stop.wait(self.poll_interval_s):
            try:
                self.refresh()
            except Exception:  # the reloader must never die; the next poll retries
                log.exception("basis reload failed")

    def start(self) -> None:
        """Start the background reloader (a daemon thread)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="basis-reloader", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the reloader and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None


def _building_message(ler_id: str) -> str:
    return (
        f"the basis of runtime LER {ler_id!r} is being built (GET /lers/{ler_id} shows its "
        f"progress); retry later"
    )


#: Polls that give freed memory back after a basis was replaced or dropped.
_TRIMS_AFTER_RELEASE = 3
_LIBC = ctypes.CDLL(None) if sys.platform.startswith("linux") else None
_MALLOC_TRIM = getattr(_LIBC, "malloc_trim", None)


def release_freed_memory() -> None:
    """Give the C heap's free pages back to the system (glibc's ``malloc_trim``; else nothing).

    Called at the polls that follow one that replaced or dropped a basis (the
    old arrays are freed when the last request using them ends). glibc raises its mmap
    threshold each time a large array is freed, so the arrays of the next basis
    versions (tens of MB: ``S``, RZF's and auto's copies) come from the heap, whose
    freed pages it keeps: a worker serving a runtime LER redefined every 20 s grew
    by 36-61 MB in 3 minutes (``loadtest.soak --put-every 20``), and 90 MB over 12
    replacements in one process, against none with the trim. The real-time path's
    own allocations keep glibc's fast path (no fixed threshold, which would mmap
    and page-fault every array above 128 KiB of every request).
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def _not_built_message(site: LerSite) -> str:
    return (
        f"the basis of LER {site.ler_id!r} is not built yet; run "
        f"`python -m precompute --config FILE --ler {site.ler_id}` (the service picks it up "
        f"without a restart)"
    )


def _stale_message(site: LerSite, info: VersionInfo) -> str:
    return (
        f"basis stale: the stored basis {info.version} of LER {site.ler_id!r} was built for "
        f"another configuration (fingerprint {info.fingerprint[:12]}, configured "
        f"{site.fingerprint[:12]}); rerun `python -m precompute` with the service's "
        f"configuration"
    )
