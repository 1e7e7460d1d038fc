"""Locust load test of the real-time path: random users around an LER, mostly DoSP, a little RZF.

Headless run (what the README shows), against a server on 127.0.0.1:8000::

    locust -f loadtest/locustfile.py --headless -u 20 -r 10 -t 20s --host http://127.0.0.1:8000

Environment variables (all optional):

- ``PRECODER_LOCUST_LER``: the LER id (default ``room-a`` of config/paper.yaml);
- ``PRECODER_LOCUST_BOX``: ``x0,x1,y0,y1`` (or ``x0,x1,y0,y1,z0,z1`` for a 3-D LER),
  the box user positions are drawn from uniformly, in the LER's access-point unit
  (default ``500,4000,-1500,2000`` around room-a's ``[2000, 2500] x [0, 500]``; users
  inside the LER get 200 with a warning, as docs/api.md says);
- ``PRECODER_LOCUST_RZF_SHARE``: fraction of requests sent to ``/precoder/rzf``
  (default 0.05);
- ``PRECODER_LOCUST_MIX``: the mix of endpoints instead, as relative weights,
  e.g. ``dosp=94,batch=4,rzf=2,optimal=0.05`` (what ``python -m loadtest.soak``
  uses); ``batch`` posts ``PRECODER_LOCUST_BATCH_USERS`` users (default 8) to
  ``/precoder/batch``, ``optimal`` posts to ``/precoder/optimal``,
  ``multiuser`` posts ``PRECODER_LOCUST_MULTIUSER_USERS`` users (default 4) to
  ``/precoder/multiuser`` (``dosp-zf``: one stream each, served at once);
- ``PRECODER_LOCUST_RATE``: requests per second of each user, paced at a
  phase of its own (an AP controller asking at a fixed rate on its own clock;
  locust's ``constant_throughput`` anchors every user's pace at its creation,
  so users created together ask together, in bursts); unset, each user asks
  again 0-10 ms after each answer;
- ``PRECODER_API_KEY``: sent as ``X-API-Key`` when the server needs one.

Every answer is checked, not only its status: 200, weights of the announced
size and ``max_ler_power_db <= threshold_db`` (every result of a batch; for a
multi-user answer, one stream per user and the summed power's maximum). The
quitting hook sets a non-zero exit code when any request failed, so
``locust --headless`` fails the run. Only the standard library and locust are needed (the official
``locustio/locust`` image runs it unchanged, as docker-compose.yml does).
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable

from locust import FastHttpUser, between, events, task

LER_ID = os.environ.get("PRECODER_LOCUST_LER", "room-a")
_BOX_TEXT = os.environ.get("PRECODER_LOCUST_BOX", "500,4000,-1500,2000")
BOX = tuple(float(v) for v in _BOX_TEXT.split(","))
RZF_SHARE = float(os.environ.get("PRECODER_LOCUST_RZF_SHARE", "0.05"))
API_KEY = os.environ.get("PRECODER_API_KEY", "")
BATCH_USERS = int(os.environ.get("PRECODER_LOCUST_BATCH_USERS", "8"))
MULTIUSER_USERS = int(os.environ.get("PRECODER_LOCUST_MULTIUSER_USERS", "4"))
RATE = os.environ.get("PRECODER_LOCUST_RATE", "")

# kind: (path, name in the statistics)
ENDPOINTS = {
    "dosp": ("/precoder", "POST /precoder"),
    "rzf": ("/precoder/rzf", "POST /precoder/rzf"),
    "batch": ("/precoder/batch", "POST /precoder/batch"),
    "optimal": ("/precoder/optimal", "POST /precoder/optimal"),
    "multiuser": ("/precoder/multiuser", "POST /precoder/multiuser"),
}

if len(BOX) not in (4, 6) or not all(BOX[i] < BOX[i + 1] for i in range(0, len(BOX), 2)):
    raise SystemExit(
        f"PRECODER_LOCUST_BOX must be x0,x1,y0,y1 (or x0,x1,y0,y1,z0,z1 for a 3-D LER) with "
        f"each lower bound below its upper one; got {BOX}"
    )


def _mix(text: str) -> dict[str, float]:
    """Return the endpoint weights of ``PRECODER_LOCUST_MIX`` (default: DoSP and RZF_SHARE)."""
    if not text.strip():
        return {"dosp": 1.0 - RZF_SHARE, "rzf": RZF_SHARE}
    weights = {}
    for part in text.split(","):
        kind, _, weight = part.partition("=")
        if kind.strip() not in ENDPOINTS or not weight:
            raise SystemExit(
                f"PRECODER_LOCUST_MIX must be kind=weight,... with kinds among "
                f"{', '.join(ENDPOINTS)}; got {text!r}"
            )
        weights[kind.strip()] = float(weight)
    return weights


MIX = _mix(os.environ.get("PRECODER_LOCUST_MIX", ""))


def paced(rate: float) -> Callable[[FastHttpUser], float]:
    """Return a wait_time making each user ask ``rate`` times a second, at a random phase.

    A user that falls behind (slow answers) asks again at once but does not
    burst to catch up.
    """
    period = 1.0 / rate

    def wait(user: FastHttpUser) -> float:
        now = time.perf_counter()
        due = getattr(user, "_precoder_due", None)
        due = now + random.uniform(0.0, period) if due is None else max(due + period, now)
        user._precoder_due = due
        return due - now

    return wait


def random_user() -> list[float]:
    """Return a random user position [x, y] (or [x, y, z]) in the box, in the LER's unit."""
    return [random.uniform(BOX[i], BOX[i + 1]) for i in range(0, len(BOX), 2)]


class PrecoderUser(FastHttpUser):
    """An access-point controller asking for precoders back to back."""

    wait_time = paced(float(RATE)) if RATE else between(0.0, 0.01)

    def on_start(self) -> None:
        """Set the API key header, if any."""
        self.headers = {"Content-Type": "application/json"}
        if API_KEY:
            self.headers["X-API-Key"] = API_KEY

    def _post(self, kind: str) -> None:
        path, name = ENDPOINTS[kind]
        if kind == "batch":
            body = {"ler_id": LER_ID, "users": [random_user() for _ in range(BATCH_USERS)]}
        elif kind == "multiuser":
            body = {"ler_id": LER_ID, "users": [random_user() for _ in range(MULTIUSER_USERS)]}
        else:
            body = {"ler_id": LER_ID, "user": random_user()}
        with self.client.post(
            path, json=body, headers=self.headers, name=name, catch_response=True
        ) as response:
            if response.status_code != 200:
                response.failure(f"status {response.status_code}: {response.text[:200]}")
                return
            data = response.json()
            if kind == "multiuser":
                problem = _multiuser_problem(data, MULTIUSER_USERS)
            else:
                results = data["results"] if kind == "batch" else [data]
                problem = _problem(results, BATCH_USERS if kind == "batch" else 1)
            if problem:
                response.failure(problem)
            else:
                response.success()

    @task
    def precoder(self) -> None:
        """POST one request, its endpoint drawn from the mix (mostly POST /precoder, DoSP)."""
        self._post(random.choices(list(MIX), weights=list(MIX.values()))[0])


def _problem(results: list[dict], expected: int) -> str:
    """Return what is wrong with the precoders of an answer ('' if nothing)."""
    if len(results) != expected:
        return f"{len(results)} results, expected {expected}"
    for data in results:
        if len(data["weights"]["re"]) != data["elements"]:
            return "weights of the wrong size"
        if data["max_ler_power_db"] > data["threshold_db"] + 1e-9:
            return (
                f"exposure limit exceeded: {data['max_ler_power_db']} dB > "
                f"{data['threshold_db']} dB"
            )
    return ""


def _multiuser_problem(data: dict, expected: int) -> str:
    """Return what is wrong with a multi-user answer ('' if nothing): its streams, as results."""
    limits = {key: data[key] for key in ("elements", "max_ler_power_db", "threshold_db")}
    return _problem([{"weights": w, **limits} for w in data["weights"]], expected)


@events.quitting.add_listener
def _fail_on_any_failure(environment, **_kwargs) -> None:
    """Make the run exit non-zero if any request failed."""
    failures = environment.stats.total.num_failures
    if failures:
        print(f"locustfile: {failures} failed request(s); exiting with status 1")
        environment.process_exit_code = 1
