"""The service's settings: one pydantic-settings class, from ``PRECODER_*`` env vars and flags.

Every field is read from the environment variable ``PRECODER_<FIELD>`` (for
example ``PRECODER_CONFIG``, ``PRECODER_STORE``, ``PRECODER_API_KEYS``);
``python -m service`` turns its flags into those variables so that every
uvicorn worker process reads the same settings.

API keys and roles: ``PRECODER_API_KEYS`` is a comma-separated list of keys;
a key written with the suffix ``:admin`` (``PRECODER_API_KEYS="k1,k2:admin"``)
has the admin role, sent as the key without the suffix (``X-API-Key: k2``).
Every key is valid for every route but the runtime-LER ones
(``PUT/GET/DELETE /lers/{ler_id}``), which need an admin key. Keys set
before roles existed keep working as they did. A key cannot itself end in
``:admin``. Without keys, every route is open.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from nearfield.parallel import default_threads
from nearfield.solvers import METHODS, MULTIUSER_METHODS
from precoder.store import DEFAULT_STORE_URL
from service.slots import BUILD_SLOTS_DIRECTORY, COMPUTE_SLOTS_DIRECTORY, HostSlots

ADMIN_SUFFIX = ":admin"
"""Written after a key in PRECODER_API_KEYS, gives it the admin role."""


def _method_names(raw: str) -> frozenset[str]:
    return frozenset(m.strip() for m in raw.split(",") if m.strip())


def _declared(flag: str) -> str:
    """Return the methods whose descriptor sets ``flag`` (``heavy``, ``inline``), as a list."""
    every = (*METHODS.values(), *MULTIUSER_METHODS.values())
    return ",".join(m.name for m in every if getattr(m, flag))


class Settings(BaseSettings):
    """Settings of one service process (all workers of a server share them)."""

    model_config = SettingsConfigDict(env_prefix="PRECODER_", extra="ignore", frozen=True)

    config: Path = Field(description="the YAML configuration file (docs/configuration.md)")
    store: str = Field(
        DEFAULT_STORE_URL,
        description="store URL: redis://host:port/db, a directory or file://DIR",
    )
    host: str = Field("127.0.0.1", description="interface to listen on")
    port: int = Field(8000, ge=0, le=65535, description="TCP port")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes")
    api_keys: SecretStr = Field(
        SecretStr(""),
        description="comma-separated API keys, `:admin` after a key giving it the admin role "
        "(key1,key2:admin); when set, every route but the health ones needs a valid X-API-Key "
        "header, and PUT/GET/DELETE /lers/{ler_id} an admin key",
    )
    max_body_bytes: int = Field(
        1_048_576, gt=0, description="largest request body accepted, bytes (413 above)"
    )
    max_header_bytes: int = Field(
        32_768, ge=1024, description="largest request line plus headers accepted, bytes (431 above)"
    )
    max_batch: int = Field(1000, gt=0, description="most users in one POST /precoder/batch")
    max_users: int = Field(
        16, ge=2, le=128, description="most users served at once by one POST /precoder/multiuser"
    )
    heavy_methods: str = Field(
        _declared("heavy"),
        description="comma-separated methods run in the heavy-solver process pool, not inline "
        "(default: those their solver declares heavy, `optimal`)",
    )
    inline_methods: str = Field(
        _declared("inline"),
        description="comma-separated methods computed on the event loop for a single user: "
        "their compute (~0.3 ms) is shorter than a hop to the thread pool (~0.5 ms on "
        "loopback); other methods and batches run in the thread pool; a multi-user method "
        "named here (e.g. dosp-zf) runs POST /precoder/multiuser on the event loop too",
    )
    # 10 s: the default timeout of common HTTP clients; a request that cannot end by then is
    # refused at once (the cost model) rather than answered to a client that has gone.
    heavy_timeout_s: float = Field(
        10.0, gt=0, description="deadline of one heavy solve, queueing included, seconds (504)"
    )
    compute_budget_s: float = Field(
        10.0,
        gt=0,
        description="longest predicted compute of a request run in the server's threads "
        "(everything but the heavy methods), seconds; longer ones are refused at once (422 "
        "request_too_costly)",
    )
    heavy_concurrency: int = Field(
        1, ge=1, le=64, description="heavy solves running at once per worker (one process each)"
    )
    heavy_queue: int = Field(
        8, ge=0, description="heavy solves allowed to wait for a free process (429 beyond)"
    )
    read_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a request's line and headers must arrive within this from its first byte "
        "(or from the connection), its body within this from the end of its headers: else 408 "
        "request_timeout and the connection closed (slow clients cannot hold connections)",
    )
    keep_alive_s: int = Field(
        5, ge=1, le=300, description="an idle keep-alive connection is closed after this, s"
    )
    limit_concurrency: int = Field(
        1000,
        ge=1,
        description="connections plus requests in progress per worker past which uvicorn "
        "answers 503 at once and closes (load shedding: bounds a worker's descriptors and "
        "memory; keep it below the process' open-file limit)",
    )
    build_slots: int | None = Field(
        None,
        ge=1,
        le=1024,
        description="most runtime-LER builds at once on this host, over every worker and "
        "replica given the same build_slots_dir (the rest queue, FIFO; default: the usable "
        "cores); builds on Dramatiq build workers are bounded by those workers instead",
    )
    build_slots_dir: Path | None = Field(
        None,
        description="the host directory of the build slots' lock files (default: "
        "<temp dir>/precoder-build-slots)",
    )
    compute_slots: int | None = Field(
        None,
        ge=1,
        le=1024,
        description="most costly computes (predicted over compute_slot_min_s: heavy methods, "
        "big batches) at once on this host, over every worker and replica given the same "
        "compute_slots_dir (default: the usable cores); one that would wait past its deadline "
        "answers 429 solver_busy at once",
    )
    compute_slots_dir: Path | None = Field(
        None,
        description="the host directory of the compute slots' lock files (default: "
        "<temp dir>/precoder-compute-slots)",
    )
    compute_slot_min_s: float = Field(
        0.1,
        ge=0,
        description="requests predicted to compute longer than this hold a compute slot, s "
        "(the real-time path, well under it, never waits for one)",
    )
    max_runtime_lers: int = Field(
        64,
        ge=0,
        description="most LERs defined at runtime (PUT /lers/{ler_id}) per store; a PUT of a new "
        "one past it answers 409 quota_exceeded",
    )
    max_runtime_columns: int = Field(
        2_000_000,
        ge=0,
        description="most constraint columns (sample points times a band's frequencies) of all "
        "runtime LERs of a store together: every worker holds 16 r bytes a column (rank r) of "
        "each basis; a PUT past it answers 409 quota_exceeded",
    )
    poll_interval_s: float = Field(
        1.0, gt=0, le=60, description="how often each worker polls the store for new versions, s"
    )
    retry_after_s: int = Field(5, ge=1, description="Retry-After of 503 answers, seconds")
    blas_threads: int = Field(
        1,
        ge=1,
        description="BLAS threads per process (threadpoolctl); 1 suits one worker per core "
        "(a batch uses the cores through batch_threads instead)",
    )
    batch_threads: int | None = Field(
        None,
        ge=1,
        description="threads sharing the users of one POST /precoder/batch (steering vectors, "
        "solve, certificate); default: the usable cores divided by the workers, at least 1",
    )
    access_log: bool = Field(False, description="uvicorn access log (costs ~0.1 ms a request)")
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    @field_validator("heavy_methods", "inline_methods")
    @classmethod
    def _registered(cls, raw: str) -> str:
        """Refuse a method that no solver is registered for (a typo would move solves)."""
        known = set(METHODS) | set(MULTIUSER_METHODS)
        unknown = sorted(_method_names(raw) - known)
        if unknown:
            raise ValueError(
                f"unknown method(s) {', '.join(map(repr, unknown))}; the registered methods are "
                f"{', '.join(sorted(known))}"
            )
        return raw

    @property
    def build_host_slots(self) -> HostSlots:
        """Return the host's build slots: ``build_slots`` (or the cores) in ``build_slots_dir``."""
        return HostSlots(
            self.build_slots_dir or BUILD_SLOTS_DIRECTORY, self.build_slots or default_threads()
        )

    @property
    def compute_host_slots(self) -> HostSlots:
        """Return the host's compute slots: ``compute_slots`` (or the cores) in their dir."""
        return HostSlots(
            self.compute_slots_dir or COMPUTE_SLOTS_DIRECTORY,
            self.compute_slots or default_threads(),
        )

    @property
    def batch_thread_count(self) -> int:
        """Return the threads of one batch: ``batch_threads``, or the cores per worker."""
        if self.batch_threads is not None:
            return self.batch_threads
        return max(default_threads() // self.workers, 1)

    def _api_keys_with_roles(self) -> list[tuple[str, bool]]:
        """Return ``(key, is_admin)`` for each configured key (its ``:admin`` suffix removed)."""
        keys = []
        for entry in self.api_keys.get_secret_value().split(","):
            entry = entry.strip()
            admin = entry.endswith(ADMIN_SUFFIX)
            key = entry.removesuffix(ADMIN_SUFFIX).strip() if admin else entry
            if key:
                keys.append((key, admin))
        return keys

    @property
    def api_key_set(self) -> frozenset[str]:
        """Return the configured API keys, every role (empty: no key needed)."""
        return frozenset(key for key, _admin in self._api_keys_with_roles())

    @property
    def admin_key_set(self) -> frozenset[str]:
        """Return the API keys with the admin role (``key:admin`` in PRECODER_API_KEYS)."""
        return frozenset(key for key, admin in self._api_keys_with_roles() if admin)

    @property
    def inline_method_set(self) -> frozenset[str]:
        """Return the methods computed on the event loop for a single user."""
        return _method_names(self.inline_methods)

    @property
    def heavy_method_set(self) -> frozenset[str]:
        """Return the methods that run in the heavy-solver pool."""
        return _method_names(self.heavy_methods)
