"""A subscriber that stops reading behind ``smart-router``: the router names it and counts what it missed; the
publisher cannot see it.

A real ``smart-router`` process with a second listener whose sockets have small send buffers, a publisher in
the server's place putting DROP outputs (its own consumer monitor watching its session), a healthy
subscriber, and the fanout bench's staller child (its callback blocks) connected through the small-buffer
listener, so that its link fills within seconds. Counts are asserted, not timings.
"""

from __future__ import annotations

import time

import pytest
import zenoh
from server_helpers import free_port, wait_for

from smarttrack.client.fanout_bench import Staller, client_config
from smarttrack.client.live import SpawnedRouter
from smarttrack.protocol.codec import decode
from smarttrack.protocol.messages import Event
from smarttrack.server.consumers import ConsumerMonitor
from smarttrack.server.events import EventLog
from smarttrack.server.metrics import Counters
from smarttrack.transport.router import ROUTER_NAMESPACE


@pytest.mark.zenoh
@pytest.mark.slow
def test_router_names_a_stalled_subscriber_that_the_publisher_behind_it_cannot_see(tmp_path):
    port, slow_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    extra = ("-l", f"tcp/127.0.0.1:{slow_port}#so_sndbuf=32768", "--slow-consumer-kib", "32")
    with SpawnedRouter(endpoint, tmp_path / "router.log", extra) as router:
        router.wait_ready(30.0)
        with zenoh.open(client_config(endpoint)) as server, zenoh.open(client_config(endpoint)) as healthy:
            events: list[Event] = []
            ev_sub = healthy.declare_subscriber(
                f"smart/{ROUTER_NAMESPACE}/events", lambda s: events.append(decode(s.payload.to_bytes(), Event))
            )
            got: list[int] = []
            ok_sub = healthy.declare_subscriber("smart/s0/poses", lambda s: got.append(1))
            staller = Staller("callback", f"tcp/127.0.0.1:{slow_port}#so_rcvbuf=8192", slow_port, "smart", "s0")
            # The server's own monitor on its session: its one link is the one to the router.
            server_events = EventLog(min_interval_s=0.0)
            monitor = ConsumerMonitor(server, Counters(), server_events, lambda: ["s0"], send_queue_kib=32)
            drop = zenoh.CongestionControl.DROP
            # The server's QoS (server/publish.py): poses express at REAL_TIME, images DATA_LOW.
            poses = server.declare_publisher(
                "smart/s0/poses", congestion_control=drop, express=True, priority=zenoh.Priority.REAL_TIME
            )
            images = server.declare_publisher(
                "smart/s0/images/anatomical", congestion_control=drop, priority=zenoh.Priority.DATA_LOW
            )
            time.sleep(0.5)  # the subscriptions reach the router and the publisher
            n, seen_by_server = 0, 0
            try:
                t_end = time.monotonic() + 20.0
                while time.monotonic() < t_end and not any(e.code == "slow_consumer" for e in events):
                    for _ in range(5):
                        images.put(bytes(64 * 1024))
                        poses.put(n.to_bytes(4, "little"))
                        n += 1
                        time.sleep(0.02)
                    monitor.poll()
                    seen_by_server = max(seen_by_server, monitor.n_slow_now)
                named = [e for e in events if e.code == "slow_consumer"]
                assert named and named[0].context["zid"] == staller.zid, [e.message for e in events]
                assert wait_for(lambda: len(got) == n, 5), (len(got), n)  # the healthy one got every pose
                # The publisher saw nothing: its link to the router drained all along.
                assert seen_by_server == 0
                assert not [e for _, e in server_events.drain() if e.code == "slow_consumer"]
                staller.close()
                # Once the staller is gone the router says so (its link disconnected), and what it missed: the
                # poses and images that passed while its link was full, at most what was put.
                assert wait_for(lambda: any(e.code == "slow_consumer_cleared" for e in events), 15), [
                    e.code for e in events
                ]
                cleared = next(e for e in events if e.code == "slow_consumer_cleared")
                assert 0 < cleared.context["missed_poses"] <= n, cleared.message
                assert 0 < cleared.context["missed_images"] <= n, cleared.message
                assert "missed" in cleared.message and "not counted" not in cleared.message
            finally:
                staller.close()
                ev_sub.undeclare()
                ok_sub.undeclare()
