"""Where one ``POST /precoder`` spends its time, by stage, in the server process.

Run: ``python -m bench.request_profile [--requests 3000]``

The app of ``python -m service`` on the paper's scenario (``room-a`` prebuilt in a
temporary store) is called in-process through its ASGI interface (no sockets: what
the server does for a request once uvicorn has parsed it), the paper's user, one BLAS
thread. Printed, as medians of ``--requests`` calls each, in ms:

- ``GET /healthz`` through the whole app (middleware, routing): the framework's floor;
- ``POST /precoder`` through the whole app;
- its stages, each timed on its own: the request's validation
  (``PrecoderRequest.model_validate_json``), the plan (LER, method, threshold, cost
  check), the steering vector, DoSP (search and weights), the certificate, the
  answer's assembly (position warnings, figures), and the JSON encoding of the answer;
- what is left of ``POST /precoder`` after them: FastAPI's dependencies, the
  middleware and routing beyond ``/healthz``'s;
- a full garbage collection of the app's process, with what start-up made frozen (as
  the app's lifespan leaves it) and unfrozen, in turns: the pause the freeze saves each
  time the collector's full collection comes.

Over HTTP, uvicorn's parsing and the socket writes come on top of both routes
(``python -m bench.http_latency``).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import orjson
from threadpoolctl import threadpool_limits

from bench._common import PAPER_CONFIG, PAPER_USER_WL
from nearfield.solvers import dosp
from nearfield.solvers.base import finalize
from precoder.build import BuildTask, build_one
from precoder.config import load_config, resolve_lers
from precoder.store import open_store
from service.app import create_app
from service.encoding import json_response, precoder_json
from service.schemas.precoder import PrecoderRequest
from service.settings import Settings

BODY = orjson.dumps({"ler_id": "room-a", "user": list(PAPER_USER_WL)})


async def call(app: Callable[..., Awaitable[None]], method: str, path: str, body: bytes) -> int:
    """Call the ASGI ``app`` once; return the response's status."""
    status = 0

    async def receive() -> dict:
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message: dict) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]

    headers = [(b"host", b"bench"), (b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode())]  # fmt: skip
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
        "path": path, "raw_path": path.encode(), "query_string": b"", "headers": headers,
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "scheme": "http",
        "root_path": "", "state": {},
    }  # fmt: skip
    await app(scope, receive, send)
    return status


def median_ms(run: Callable[[], object], count: int) -> float:
    """Return the median time of ``run()`` over ``count`` calls, ms."""
    times = np.empty(count)
    for i in range(count):
        start = time.perf_counter()
        run()
        times[i] = time.perf_counter() - start
    return float(np.median(times) * 1e3)


async def amedian_ms(run: Callable[[], Awaitable[object]], count: int) -> float:
    """Return the median time of ``await run()`` over ``count`` calls, ms."""
    times = np.empty(count)
    for i in range(count):
        start = time.perf_counter()
        await run()
        times[i] = time.perf_counter() - start
    return float(np.median(times) * 1e3)


async def profile(store_url: str, count: int) -> dict[str, float]:
    """Return the medians (ms) of the routes and of the stages."""
    app = create_app(Settings(config=PAPER_CONFIG, store=store_url))
    async with app.router.lifespan_context(app):
        engine = app.state.engine
        for _ in range(300):  # warm-up (the compiled kernels, the caches)
            assert await call(app, "POST", "/precoder", BODY) == 200
        out = {
            "GET /healthz": await amedian_ms(lambda: call(app, "GET", "/healthz", b""), count),
            "POST /precoder": await amedian_ms(lambda: call(app, "POST", "/precoder", BODY), count),
        }
        user = tuple(PAPER_USER_WL)
        plan = engine.plan("room-a", [user], None, "dosp")
        basis = plan.served.basis
        a_us = basis.steering_vector(plan.users_wl[0])
        t_nodes = basis.node_threshold(plan.t_linear)
        solution = dosp.solve(basis, a_us, t_nodes)
        precoder = finalize(basis, a_us, solution, plan.t_linear, "dosp")
        computed = engine._finish(plan, [precoder], 0.1)[0]
        out |= {
            "request validation": median_ms(
                lambda: PrecoderRequest.model_validate_json(BODY), count
            ),
            "plan (LER, method, threshold, cost check)": median_ms(
                lambda: engine.plan("room-a", [user], None, "dosp"), count
            ),
            "steering vector": median_ms(lambda: basis.steering_vector(plan.users_wl[0]), count),
            "DoSP search and weights": median_ms(lambda: dosp.solve(basis, a_us, t_nodes), count),
            "certificate (finalize)": median_ms(
                lambda: finalize(basis, a_us, solution, plan.t_linear, "dosp"), count
            ),
            "answer (position warnings, figures)": median_ms(
                lambda: engine._finish(plan, [precoder], 0.1), count
            ),
            "JSON encoding of the answer": median_ms(
                lambda: json_response(precoder_json(computed)), count
            ),
        }
        out |= full_collections()
    return out


def full_collections(rounds: int = 3) -> dict[str, float]:
    """Return the medians (ms) of a full garbage collection, frozen as the app leaves it and not.

    In turns: ``gc.collect()`` with what start-up made frozen (the app's lifespan freezes
    it), then with it unfrozen (every object scanned, as without the freeze).
    """
    times: dict[str, list[float]] = {"frozen": [], "unfrozen": []}
    for _ in range(rounds):
        for state in ("frozen", "unfrozen"):
            if state == "unfrozen":
                gc.unfreeze()
            start = time.perf_counter()
            gc.collect()
            times[state].append((time.perf_counter() - start) * 1e3)
            gc.freeze()  # as the app leaves it
    return {f"{GC_PREFIX}{state}": float(np.median(t)) for state, t in times.items()}


#: The keys of full_collections' figures (not stages of a request).
GC_PREFIX = "full garbage collection, start-up objects "


def main(argv: list[str] | None = None) -> None:
    """Build the paper's basis, profile, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=3000)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        store_url = str(Path(tmp) / "store")
        store = open_store(store_url)
        build_one(store, BuildTask.from_site(resolve_lers(load_config(PAPER_CONFIG))["room-a"]))
        store.close()
        figures = asyncio.run(profile(store_url, args.requests))
    floor = figures["GET /healthz"]
    total = figures["POST /precoder"]
    collections = {k: figures.pop(k) for k in list(figures) if k.startswith(GC_PREFIX)}
    stages = {k: v for k, v in figures.items() if k not in ("GET /healthz", "POST /precoder")}
    rest = total - floor - sum(stages.values())
    print(f"{'GET /healthz (the framework floor)':48} {floor:7.3f} ms")
    print(f"{'POST /precoder':48} {total:7.3f} ms ({total / floor:.2f}x /healthz)")
    for name, value in stages.items():
        print(f"  {name:46} {value:7.3f} ms")
    print(f"  {'the rest beyond /healthz (FastAPI, middleware)':46} {rest:7.3f} ms")
    frozen, unfrozen = (collections[f"{GC_PREFIX}{s}"] for s in ("frozen", "unfrozen"))
    print(f"a full garbage collection of the worker: {frozen:.3f} ms with what start-up made "
          f"frozen (the app's lifespan), {unfrozen:.1f} ms unfrozen, in turns "
          f"({frozen / unfrozen:.5f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
