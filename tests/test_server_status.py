"""The status service's per-client rate limit, with real Zenoh sessions on loopback (in-process, no server).

Live because the client is what Zenoh says a query came from (its source info); there is no query without a
session to carry it. Counts are asserted, not timings: a client's burst covers all its queries here.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh
from server_helpers import free_port, wait_for

from smarttrack.client.streamer import query_source_info
from smarttrack.server.metrics import Counters
from smarttrack.server.status import StatusService, StatusSnapshot

KEY = "smart/status-test/status"
BURST = 10


def _peer(endpoint: str, listen: bool) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _ask(session: zenoh.Session, n: int, identified: bool) -> list:
    """``n`` queries in parallel; the handlers (replies come later)."""
    info = query_source_info(session) if identified else None
    return [session.get(KEY, timeout=5.0, source_info=info) for _ in range(n)]


def _replies(handlers: list) -> dict[str, int]:
    out = {"ok": 0, "err": 0, "none": 0}
    for h in handlers:
        got = list(h)
        out["none"] += not got
        for r in got:
            out["ok" if r.ok is not None else "err"] += 1
    return out


@pytest.fixture(scope="module")
def service():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with (
        zenoh.open(_peer(endpoint, True)) as server,
        zenoh.open(_peer(endpoint, False)) as flooder,
        zenoh.open(_peer(endpoint, False)) as healthy,
    ):
        counters = Counters()
        svc = StatusService(server, KEY, lambda key: (key, None), counters, rate_per_s=5.0, burst=BURST)

        def owner() -> None:  # the dispatcher's part: a snapshot whenever one is wanted
            while not stop.is_set():
                if svc.want_snapshot():
                    svc.publish(StatusSnapshot(1.0, {}, {"n": 1}, [], time.monotonic()))
                time.sleep(0.002)

        th = threading.Thread(target=owner, daemon=True)
        th.start()
        try:
            assert wait_for(lambda: _replies(_ask(healthy, 1, True))["ok"] == 1, 10)
            time.sleep(BURST / 5.0)  # that query's token back
            yield svc, counters, flooder, healthy
        finally:
            stop.set()
            th.join(5)
            svc.close()


@pytest.mark.zenoh
def test_a_flooding_client_does_not_starve_another(service):
    svc, counters, flooder, healthy = service
    flood = _ask(flooder, 300, True) + _ask(flooder, 300, False)  # identified and anonymous, in parallel
    mine = _replies(_ask(healthy, BURST, True))  # while the flood is in the backlog
    theirs = _replies(flood)
    assert mine == {"ok": BURST, "err": 0, "none": 0}
    # The flood got its two bursts (its own id's and the anonymous key's) and no more.
    assert theirs["ok"] <= 2 * BURST + 2 and theirs["err"] + theirs["none"] >= 600 - 2 * BURST - 2
    # Whether some of the flood reached the service beyond its tokens, or all of the excess was refused at the
    # door (a full per-client backlog), depends on how fast the service drains it: both are refusals. Asked
    # again at once, with its bucket not yet refilled (5 a second, 10 to fill), the flooder's queries enter the
    # empty backlog and are answered over its rate: rate limited.
    again = _replies(_ask(flooder, BURST, True))
    assert again["ok"] < BURST
    snap = counters.snapshot()
    assert snap["status_queries_rate_limited"] >= 1 and snap["status_queries_refused"] >= 500


@pytest.mark.zenoh
def test_anonymous_queriers_of_one_key_share_a_bucket(service):
    svc, counters, flooder, healthy = service
    time.sleep(BURST / 5.0)  # buckets full again
    flood = _ask(flooder, 3 * BURST, False)
    mine = _replies(_ask(healthy, BURST, False))  # anonymous as well: the flood's bucket
    theirs = _replies(flood)
    assert mine["ok"] + theirs["ok"] <= BURST + 2 and mine["ok"] < BURST
