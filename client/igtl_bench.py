"""The latency the OpenIGTLink bridge adds: Zenoh pose received -> its TRANSFORMs written to a client socket.

    python -m smarttrack.client.igtl_bench [--frames 1000] [--rate-hz 100] [--devices 5] [--clients 2] [--stalled 1]

Real parts on loopback: a Zenoh router, a session publishing PoseFrames as the server does (RELIABLE, BLOCK,
express, REAL_TIME), an :class:`~smarttrack.client.igtl.IgtlBridge` and TCP clients that read everything
(plus ``--stalled`` clients that never read). The bridge stamps each pose when its Zenoh callback runs and
again when ``sendall`` of the frame's TRANSFORMs returned, per client; this prints p50 / p99 / max of that.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time

import numpy as np
import zenoh

from smarttrack.protocol import keys
from smarttrack.protocol.codec import encode
from smarttrack.protocol.messages import DevicePose, Latency, PoseFrame

from .igtl import IgtlBridge

GOAL_P99_MS = 2.0


def _config(mode: str, endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _reader(sock: socket.socket, stop: threading.Event) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            if not sock.recv(1 << 16):
                return
        except TimeoutError:
            continue
        except OSError:
            return


def run_bench(n_frames: int, rate_hz: float, n_devices: int, n_clients: int, n_stalled: int) -> dict[str, float]:
    """Stream ``n_frames`` poses through a bridge; return the latency percentiles in ms and the counters."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    k = keys.ScannerKeys(scanner="bench")
    stop = threading.Event()
    with (
        zenoh.open(_config("router", endpoint)),
        zenoh.open(_config("client", endpoint)) as pub_session,
        zenoh.open(_config("client", endpoint)) as bridge_session,
    ):
        pub = pub_session.declare_publisher(
            k.poses,
            encoding=keys.ENCODING,
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        with IgtlBridge(bridge_session, scanner="bench", port=0) as bridge:
            socks = [socket.create_connection(("127.0.0.1", bridge.port)) for _ in range(n_clients + n_stalled)]
            for s in socks[n_stalled:]:
                threading.Thread(target=_reader, args=(s, stop), daemon=True).start()
            deadline = time.monotonic() + 10
            while bridge.n_clients < len(socks) and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.5)  # the bridge's subscription reaches the router before the first pose
            rng = np.random.default_rng(0)
            t0 = time.monotonic()
            for f in range(n_frames):
                time.sleep(max(0.0, t0 + f / rate_hz - time.monotonic()))
                now_ns = time.time_ns()
                devices = tuple(
                    DevicePose(d, tuple(rng.uniform(-50, 50, 3)), (0.0, 0.0), (0.0, 0.0, 0.0), 1.0, "tracking")
                    for d in range(n_devices)
                )
                pub.put(encode(PoseFrame("bench", f, 0, f / rate_hz, devices, Latency(now_ns, now_ns, 1.0))))
            expected = n_frames * n_clients
            deadline = time.monotonic() + 10
            while len(bridge.latencies_ns) < expected and time.monotonic() < deadline:
                time.sleep(0.01)
            lat_ms = np.asarray(bridge.latencies_ns, dtype=np.float64) / 1e6
            counters = bridge.counters.as_dict()
            stop.set()
            for s in socks:
                s.close()
    out = {
        "n": float(len(lat_ms)),
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
        "max_ms": float(lat_ms.max()),
    }
    out.update({k: float(v) for k, v in counters.items()})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m smarttrack.client.igtl_bench", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--rate-hz", type=float, default=100.0, help="poses per second (the paper's protocol: 10)")
    p.add_argument("--devices", type=int, default=5)
    p.add_argument("--clients", type=int, default=2, help="clients that read")
    p.add_argument("--stalled", type=int, default=1, help="clients that never read")
    args = p.parse_args(argv)
    r = run_bench(args.frames, args.rate_hz, args.devices, args.clients, args.stalled)
    print(
        f"bridge latency (Zenoh pose received -> TRANSFORMs written), {int(r['n'])} writes of {args.frames} frames "
        f"x {args.devices} devices to {args.clients} reading clients (+{args.stalled} stalled): "
        f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms "
        f"(goal p99 <= {GOAL_P99_MS} ms: {'met' if r['p99_ms'] <= GOAL_P99_MS else 'MISSED'})"
    )
    print(
        f"dropped for the stalled clients: {int(r['messages_dropped_slow_client'])}; transforms {int(r['transforms'])}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
