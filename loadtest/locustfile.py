"""Locust load test of the real-time path: random users around an LER, mostly DoSP, a little RZF.

Headless run (what the README shows), against a server on 127.0.0.1:8000::

    locust -f loadtest/locustfile.py --headless -u 20 -r 10 -t 20s --host http://127.0.0.1:8000

Environment variables (all optional):

- ``PRECODER_LOCUST_LER``: the LER id (default ``room-a`` of config/paper.yaml);
- ``PRECODER_LOCUST_BOX``: ``x0,x1,y0,y1``, the box user positions are drawn
  from uniformly, in the LER's access-point unit (default ``500,4000,-1500,2000``
  around room-a's ``[2000, 2500] x [0, 500]``; users inside the LER get 200 with
  a warning, as the contract says);
- ``PRECODER_LOCUST_RZF_SHARE``: fraction of requests sent to ``/precoder/rzf``
  (default 0.05);
- ``PRECODER_API_KEY``: sent as ``X-API-Key`` when the server needs one.

Every answer is checked, not only its status: 200, weights of the announced
size and ``max_ler_power_db <= threshold_db``. The quitting hook sets a
non-zero exit code when any request failed, so ``locust --headless`` fails
the run. Only the standard library and locust are needed (the official
``locustio/locust`` image runs it unchanged, as docker-compose.yml does).
"""

from __future__ import annotations

import os
import random

from locust import FastHttpUser, between, events, task

LER_ID = os.environ.get("PRECODER_LOCUST_LER", "room-a")
_BOX_TEXT = os.environ.get("PRECODER_LOCUST_BOX", "500,4000,-1500,2000")
BOX = tuple(float(v) for v in _BOX_TEXT.split(","))
RZF_SHARE = float(os.environ.get("PRECODER_LOCUST_RZF_SHARE", "0.05"))
API_KEY = os.environ.get("PRECODER_API_KEY", "")

if len(BOX) != 4 or not (BOX[0] < BOX[1] and BOX[2] < BOX[3]):
    raise SystemExit(f"PRECODER_LOCUST_BOX must be x0,x1,y0,y1 with x0 < x1, y0 < y1; got {BOX}")


def random_user() -> list[float]:
    """Return a random user position [x, y] in the box, in the LER's unit."""
    return [random.uniform(BOX[0], BOX[1]), random.uniform(BOX[2], BOX[3])]


class PrecoderUser(FastHttpUser):
    """An access-point controller asking for precoders back to back."""

    wait_time = between(0.0, 0.01)

    def on_start(self) -> None:
        """Set the API key header, if any."""
        self.headers = {"Content-Type": "application/json"}
        if API_KEY:
            self.headers["X-API-Key"] = API_KEY

    def _post(self, path: str, name: str) -> None:
        body = {"ler_id": LER_ID, "user": random_user()}
        with self.client.post(
            path, json=body, headers=self.headers, name=name, catch_response=True
        ) as response:
            if response.status_code != 200:
                response.failure(f"status {response.status_code}: {response.text[:200]}")
                return
            data = response.json()
            if len(data["weights"]["re"]) != data["elements"]:
                response.failure("weights of the wrong size")
            elif data["max_ler_power_db"] > data["threshold_db"] + 1e-9:
                response.failure(
                    f"exposure limit exceeded: {data['max_ler_power_db']} dB > "
                    f"{data['threshold_db']} dB"
                )
            else:
                response.success()

    @task
    def precoder(self) -> None:
        """POST /precoder (DoSP), or now and then /precoder/rzf."""
        if random.random() < RZF_SHARE:
            self._post("/precoder/rzf", "POST /precoder/rzf")
        else:
            self._post("/precoder", "POST /precoder")


@events.quitting.add_listener
def _fail_on_any_failure(environment, **_kwargs) -> None:
    """Make the run exit non-zero if any request failed."""
    failures = environment.stats.total.num_failures
    if failures:
        print(f"locustfile: {failures} failed request(s); exiting with status 1")
        environment.process_exit_code = 1
