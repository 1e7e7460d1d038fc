"""The basis store: one interface (:mod:`.base`), a file and a Redis implementation.

:func:`open_store` picks one from a store URL (docs/store.md):

- ``None`` or ``""``: the embedded file store in ``./.precoder-store``;
- ``file://DIR`` or a plain path ``DIR``: the file store in ``DIR``;
- ``redis://[user:password@]host:port/db`` (or ``rediss://``, TLS): the Redis store.

Both accept the query parameter ``retention=N`` (versions kept per LER,
default 3); Redis also ``prefix=P`` (key prefix, default ``precoder``), e.g.
``redis://127.0.0.1:6379/0?retention=5``.
"""

from __future__ import annotations

from urllib.parse import parse_qs, urlsplit

from precoder.store.base import (
    BasisNotFound,
    BasisStore,
    BuildStatus,
    CorruptRecord,
    RuntimeDefinition,
    StoredBasis,
    StoreError,
    StoreLocked,
    StoreUnavailable,
    VersionInfo,
)
from precoder.store.common import WRITE_PAUSE_PARAM, parse_retention, parse_write_pause

__all__ = [
    "DEFAULT_STORE_URL",
    "BasisNotFound",
    "BasisStore",
    "BuildStatus",
    "CorruptRecord",
    "InvalidStoreUrl",
    "RuntimeDefinition",
    "StoreError",
    "StoreLocked",
    "StoreUnavailable",
    "StoredBasis",
    "VersionInfo",
    "open_store",
]

DEFAULT_STORE_URL = ".precoder-store"
"""The embedded file store's default directory, relative to the working directory."""


class InvalidStoreUrl(StoreError, ValueError):
    """A store URL that names no supported store, or has bad parameters."""


_HELP = "use redis://host:port/db, file://DIR or a directory path"


def _split_query(url: str) -> tuple[str, dict[str, str]]:
    """Return ``url`` without its query and the query's parameters (one value each)."""
    base, _, query = url.partition("?")
    params: dict[str, str] = {}
    for key, values in parse_qs(query, keep_blank_values=True, strict_parsing=False).items():
        if len(values) != 1:
            raise InvalidStoreUrl(f"store URL {url!r}: parameter {key!r} given more than once")
        params[key] = values[0]
    return base, params


def _retention(url: str, params: dict[str, str]) -> int:
    try:
        return parse_retention(params.pop("retention", None))
    except ValueError as exc:
        raise InvalidStoreUrl(f"store URL {url!r}: {exc}") from None


def _write_pause(url: str, params: dict[str, str]) -> float:
    try:
        return parse_write_pause(params.pop(WRITE_PAUSE_PARAM, None))
    except ValueError as exc:
        raise InvalidStoreUrl(f"store URL {url!r}: {exc}") from None


def _refuse_unknown(url: str, params: dict[str, str], known: str) -> None:
    if params:
        raise InvalidStoreUrl(
            f"store URL {url!r}: unknown parameter(s) {', '.join(sorted(params))}; "
            f"this store accepts {known}"
        )


def open_store(url: str | None = None) -> BasisStore:
    """Return the store a URL names (not yet connected: call ``ping()`` to check it).

    Parameters
    ----------
    url : str or None
        ``None``/``""`` (the default ``./.precoder-store``), ``file://DIR``, a
        directory path, or ``redis://host:port/db``; optional ``?retention=N``
        (and ``prefix=P`` for Redis; ``write_pause_s=S``, for fault-injection
        tests only: :data:`~precoder.store.common.WRITE_PAUSE_PARAM`).

    Raises
    ------
    InvalidStoreUrl
        If the URL's scheme is not supported or a parameter is invalid.
    """
    if url is None or not url.strip():
        url = DEFAULT_STORE_URL
    url = url.strip()
    scheme = urlsplit(url).scheme.lower() if "://" in url else ""
    if scheme in ("redis", "rediss"):
        from precoder.store.redis import RedisStore  # redis-py only when asked for

        base, params = _split_query(url)
        retention = _retention(url, params)
        pause = _write_pause(url, params)
        prefix = params.pop("prefix", None)
        _refuse_unknown(url, params, f"retention, prefix, {WRITE_PAUSE_PARAM}")
        try:
            return RedisStore(base, retention=retention, prefix=prefix, write_pause_s=pause)
        except ValueError as exc:
            raise InvalidStoreUrl(f"store URL {url!r}: {exc}; {_HELP}") from None
    if scheme in ("", "file"):
        from precoder.store.file import FileStore

        base, params = _split_query(url) if scheme == "file" else (url, {})
        retention = _retention(url, params)
        pause = _write_pause(url, params)
        _refuse_unknown(url, params, f"retention, {WRITE_PAUSE_PARAM}")
        path = base[len("file://") :] if scheme == "file" else base
        if not path:
            raise InvalidStoreUrl(f"store URL {url!r} names no directory; {_HELP}")
        return FileStore(path, retention=retention, write_pause_s=pause)
    raise InvalidStoreUrl(f"unsupported store URL {url!r} (scheme {scheme!r}); {_HELP}")
