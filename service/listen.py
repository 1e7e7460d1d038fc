"""A multi-worker server's listening sockets: one per worker, the kernel sharing connections out.

uvicorn's ``--workers N`` binds one listening socket in its supervisor and hands it to
every worker; the workers race to accept on it, and the first one awake takes every
connection waiting. A burst of new keep-alive connections (AP controllers reconnecting
after a restart, a load test starting) can then land mostly on one worker and stay there,
the other workers idle (docs/operations.md). Here each worker binds a listening socket of
its own on the same address with ``SO_REUSEPORT``, and the kernel spreads the connections
over the workers' sockets by a hash of their addresses.

Only where the kernel also migrates the connections waiting in a closed listener's queue
to another listener of the group (Linux's ``net.ipv4.tcp_migrate_req = 1``, read at
start): without it, a worker that dies takes with it the connections queued at its
socket, and the retries sent while its exit runs (tens of milliseconds), reset, where
uvicorn's one shared queue keeps them for the other workers. So the shared socket stays
the default, and the per-worker sockets are used where the kernel keeps every connection
(docker-compose.yml sets the setting for its container).

The supervisor first checks that no server listens on the address (a second server
started on the same port fails there, as uvicorn's would, instead of joining the group),
then keeps one socket of the group bound, never listening (so it is given no
connection), for the address (a port of 0 becomes the one the kernel picked) and so
that the port stays this server's while a worker restarts. uvicorn's own supervisor
(:class:`uvicorn.supervisors.Multiprocess`: health checks, restarts, signals) runs the
workers; each worker's socket is made when it starts (:class:`WorkerSocket` is sent to
it in the socket's place).
"""

from __future__ import annotations

import logging
import socket
import sys
from pathlib import Path
from typing import Any

MIGRATE_SETTING = Path("/proc/sys/net/ipv4/tcp_migrate_req")


def per_worker_sockets() -> bool:
    """Return whether each worker can listen on a socket of its own and lose no connection.

    Linux with ``SO_REUSEPORT``, and ``net.ipv4.tcp_migrate_req`` 1 in this network
    namespace (the queue of a listener that closes moves to another of its group).
    """
    if sys.platform != "linux" or not hasattr(socket, "SO_REUSEPORT"):
        return False
    try:
        return MIGRATE_SETTING.read_text().strip() == "1"
    except OSError:  # no such setting (a kernel before 5.14): connections would be lost
        return False


log = logging.getLogger("uvicorn.error")


def _tcp_socket(host: str) -> socket.socket:
    """Return a new TCP socket of ``host``'s address family (IPv6 if it holds a colon)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    return socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)


def bound_socket(host: str, port: int) -> socket.socket:
    """Return a TCP socket bound to ``(host, port)`` with ``SO_REUSEPORT``, not listening.

    Raises
    ------
    OSError
        If the address cannot be bound (in use by a socket outside the group, say).
    """
    sock = _tcp_socket(host)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def _reserved(host: str, port: int) -> socket.socket:
    """Return the supervisor's socket of the group (bound, not listening), the port checked free.

    The port is first bound as uvicorn binds it (``SO_REUSEADDR`` only), which fails
    while another server listens on it, this one's kind included: ``SO_REUSEPORT``
    alone would let a second server join the first one's group and take a share of
    its connections, unseen.
    """
    with _tcp_socket(host) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((host, port))
        port = probe.getsockname()[1]
    return bound_socket(host, port)


class WorkerSocket:
    """The listening address a worker process gets, which becomes a socket of its own there.

    Pickled to the worker in the place of a socket: unpickling binds a new
    ``SO_REUSEPORT`` socket (:func:`bound_socket`), which the worker's server then
    listens on. A worker restarted by the supervisor gets a new one the same way.
    """

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port

    def __reduce__(self) -> tuple[Any, tuple[str, int]]:
        return bound_socket, (self.host, self.port)


def run_workers(config: Any) -> None:
    """Serve ``config`` (a :class:`uvicorn.Config` with ``workers > 1``) until stopped.

    Exits with status 1 if the address cannot be bound, as uvicorn does.
    """
    from uvicorn.supervisors import Multiprocess

    try:
        reserved = _reserved(config.host, config.port)
    except OSError as exc:
        log.error("cannot bind %s:%s: %s", config.host, config.port, exc)
        sys.exit(1)
    try:
        port = reserved.getsockname()[1]
        host = f"[{config.host}]" if ":" in config.host else config.host
        log.info(
            "Uvicorn running on http://%s:%d (Press CTRL+C to quit); %d workers, a socket "
            "each (SO_REUSEPORT)",
            host,
            port,
            config.workers,
        )
        Multiprocess(config, sockets=[WorkerSocket(config.host, port)]).run()  # type: ignore[list-item]
    except KeyboardInterrupt:
        pass
    finally:
        reserved.close()
