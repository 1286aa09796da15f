"""GIL contention between Zenoh's callback threads and the per-line work (server/README.md, "Threads").

    OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE .venv/bin/python tests/incremental_gil_bench.py [--frames 24] [--rate 5]

One process laid out as the server: a Zenoh subscriber whose callback decodes each line (as ``ingest`` does)
and puts it in a FIFO, and a worker thread that takes the lines, assembles frames and runs the pipeline (the
paper protocol, configs/spheres.toml). A second Zenoh session on its own thread publishes the lines at
``--rate`` times real time over loopback. Three runs:

- ``local``: the worker's per-line work on lines put in the FIFO by a plain thread at the same rate (no Zenoh);
- ``zenoh, whole-frame``: Zenoh delivers, the worker only assembles and processes frames whole;
- ``zenoh, per-line``: Zenoh delivers, the worker grids every line (``Pipeline.on_line``) as well.

Prints, per run, the per-line work p50/p99, the delivery delay (publisher's ``sent_ns`` -> callback) p50/p99
and the last line (its callback) -> pose p50/p99. Indicative on a loaded machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server_helpers import free_port  # noqa: E402

from smarttrack.client.bench import _chain  # noqa: E402
from smarttrack.pipelines.assembly import FrameAssembler  # noqa: E402
from smarttrack.pipelines.chain import Pipeline  # noqa: E402
from smarttrack.pipelines.incremental import line_key  # noqa: E402
from smarttrack.protocol.codec import decode, encode  # noqa: E402
from smarttrack.protocol.messages import ReadoutLine  # noqa: E402
from smarttrack.simulation.scenarios import make_scenario  # noqa: E402


def _config(port: int, listen: bool) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    return conf


def _pct(v: list[float], q: float) -> float:
    return float(np.percentile(v, q)) if v else float("nan")


def run(pipe: Pipeline, header, lines: list[ReadoutLine], rate: float, mode: str) -> dict:
    fifo: queue.SimpleQueue = queue.SimpleQueue()
    delays, on_line_ms, latency = [], [], []
    per_line = mode != "zenoh, whole-frame"
    pipe.configure(header)
    tr_s = header.tr_ms / 1e3 / header.n_echoes / rate  # one line every TR / n_echoes, faster by rate

    def worker() -> None:
        asm = FrameAssembler(header)
        while True:
            got = fifo.get()
            if got is None:
                return
            line, t_cb = got
            accepted = asm.counters["lines_accepted"]
            frames = asm.add(line, time.time_ns())
            results = []
            if per_line and asm.counters["lines_accepted"] > accepted:
                if not any((f.plane, f.frame) == line_key(line) for f in frames):
                    results += [pipe.process(f) for f in frames]
                    frames = []
                t0 = time.perf_counter_ns()
                pipe.on_line(line)
                on_line_ms.append((time.perf_counter_ns() - t0) / 1e6)
            results += [pipe.process(f) for f in frames]
            if results:
                latency.append((time.perf_counter_ns() - t_cb) / 1e6)

    thread = threading.Thread(target=worker, name="worker")
    thread.start()
    if mode == "local":
        for line in lines:
            t = time.perf_counter()
            fifo.put((line, time.perf_counter_ns()))
            time.sleep(max(0.0, tr_s - (time.perf_counter() - t)))
    else:
        port = free_port()
        with zenoh.open(_config(port, True)) as server, zenoh.open(_config(port, False)) as scanner:
            done = threading.Event()
            n_got = [0]

            def callback(sample: zenoh.Sample) -> None:  # Zenoh's thread: decode and hand over, as ingest
                t_cb = time.perf_counter_ns()
                line = decode(sample.payload.to_bytes(), ReadoutLine)
                delays.append((time.time_ns() - line.sent_ns) / 1e6)
                fifo.put((line, t_cb))
                n_got[0] += 1
                if n_got[0] == len(lines):
                    done.set()

            sub = server.declare_subscriber("bench/lines", callback)
            pub = scanner.declare_publisher("bench/lines", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.5)  # the link comes up
            for line in lines:
                t = time.perf_counter()
                pub.put(encode(dataclasses.replace(line, sent_ns=time.time_ns())))
                time.sleep(max(0.0, tr_s - (time.perf_counter() - t)))
            done.wait(30)
            sub.undeclare()
    fifo.put(None)
    thread.join()
    return {"on_line": on_line_ms, "delay": delays, "latency": latency}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--rate", type=float, default=5.0, help="times real time")
    args = parser.parse_args()
    sc = make_scenario("spheres-stationary", n_frames=args.frames, seed=0)
    lines = [line for _, line in sc.lines()]
    pipe = Pipeline(_chain("spheres"))
    print(f"paper protocol, {args.frames} frames, {len(lines)} lines at {args.rate:g} x real time")
    print(
        f"{'run':20s} {'on_line p50':>11s} {'p99':>7s} {'delivery p50':>12s} {'p99':>7s} "
        f"{'line->pose p50':>14s} {'p99':>7s}"
    )
    for mode in ("local", "zenoh, whole-frame", "zenoh, per-line"):
        r = run(pipe, sc.header, lines, args.rate, mode)
        print(
            f"{mode:20s} {_pct(r['on_line'], 50):11.3f} {_pct(r['on_line'], 99):7.3f} "
            f"{_pct(r['delay'], 50):12.3f} {_pct(r['delay'], 99):7.3f} "
            f"{_pct(r['latency'], 50):14.3f} {_pct(r['latency'], 99):7.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
