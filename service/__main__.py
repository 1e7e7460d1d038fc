"""``python -m service``: serve the HTTP API with uvicorn.

Usage::

    python -m service --config FILE [--store URL] [--host 127.0.0.1] [--port 8000] [--workers N]

Every flag has a ``PRECODER_*`` environment variable (``PRECODER_CONFIG``,
``PRECODER_STORE``, ...; see :mod:`service.settings`); a flag wins over its
variable. The flags are written back into the environment so that each
uvicorn worker process builds the same :class:`~service.settings.Settings`.
The configuration is checked here first, so a bad file fails at once with
its message instead of inside every worker.

With ``--workers N > 1``: each worker is a process with its own copy of the
bases (reloaded independently) and, where the kernel keeps every connection of
a closing listener (:mod:`service.listen`), a listening socket of its own: the
kernel spreads the connections over the workers;
BLAS is limited to ``PRECODER_BLAS_THREADS`` (default 1) threads per process,
and Prometheus metrics use a shared multiprocess directory so that
``/metrics`` shows all workers.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

from pydantic import ValidationError

from precoder.config import ConfigError, load_config
from precoder.store import DEFAULT_STORE_URL, InvalidStoreUrl, open_store
from service.listen import per_worker_sockets, run_workers
from service.metrics import MULTIPROC_ENV
from service.settings import Settings

_FLAGS = ("config", "store", "host", "port", "workers", "log_level")
_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m service", description="Serve the ler-precoder HTTP API (uvicorn)."
    )
    parser.add_argument("--config", help="YAML configuration file (env PRECODER_CONFIG)")
    parser.add_argument(
        "--store",
        help="store URL: redis://host:port/db, file://DIR or a directory "
        f"(env PRECODER_STORE; default ./{DEFAULT_STORE_URL})",
    )
    parser.add_argument("--host", help="interface to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000)")
    parser.add_argument("--workers", type=int, help="worker processes (default 1)")
    parser.add_argument(
        "--log-level", choices=["critical", "error", "warning", "info", "debug"], default=None
    )
    parser.add_argument(
        "--access-log", action="store_true", help="log every request (costs ~0.1 ms each)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the server until interrupted; return the exit status (2 on a bad setting)."""
    args = _parser().parse_args(argv)
    for name in _FLAGS:
        value = getattr(args, name)
        if value is not None:
            os.environ[f"PRECODER_{name.upper()}"] = str(value)
    if args.access_log:
        os.environ["PRECODER_ACCESS_LOG"] = "true"
    try:
        settings = Settings()  # type: ignore[call-arg]
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        print(
            f"error: invalid settings: {problems} (see python -m service --help)", file=sys.stderr
        )
        return 2
    try:
        load_config(settings.config)
        open_store(settings.store).close()  # checks the URL; does not connect
    except (ConfigError, InvalidStoreUrl) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name in _BLAS_ENV:
        os.environ.setdefault(name, str(settings.blas_threads))

    import uvicorn

    multiproc_dir = None
    if settings.workers > 1 and not os.environ.get(MULTIPROC_ENV):
        multiproc_dir = tempfile.mkdtemp(prefix="precoder-metrics-")
        os.environ[MULTIPROC_ENV] = multiproc_dir
    options = {
        "factory": True,
        "host": settings.host,
        "port": settings.port,
        "workers": settings.workers,
        "log_level": settings.log_level,
        "access_log": settings.access_log,
        # httptools with a cap on the request head (uvicorn's own h11 setting for it).
        "http": "service.limits:HeaderLimitedHttpToolsProtocol",
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "limit_concurrency": settings.limit_concurrency,
        "timeout_keep_alive": settings.keep_alive_s,
    }
    try:
        if settings.workers > 1 and per_worker_sockets():  # a socket per worker (service.listen)
            run_workers(uvicorn.Config("service.app:create_app", **options))
        else:
            uvicorn.run("service.app:create_app", **options)
    finally:
        if multiproc_dir is not None:
            shutil.rmtree(multiproc_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
