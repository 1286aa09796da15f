"""``make demo``: the whole system on one machine in about half a minute.

    smart-client demo --out out/demo          (or: python -m smarttrack.client.demo --out out/demo)

Starts ``smart-server`` (embedded Zenoh router, the shipped chain ``spheres``) as a child process, streams the
``spheres-linear`` scenario in real time for about 20 s, prints a live table of the tracked spheres, and
leaves in ``--out``: the tracking video (``tracking.mp4``, or ``tracking.gif`` without ffmpeg), the
position/error plot (``position_error.png``), the latency report (``report.txt``, ``report.json``,
``latency_histogram.png``) and the server's log. Prints the summary: mean error (mm) and end-to-end latency
p50/p99 (ms). Everything it starts is stopped again, on success, on failure and on Ctrl-C.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from smarttrack.protocol import keys
from smarttrack.protocol.messages import PoseFrame
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

from .live import SpawnedServer, analyze, free_port, run_live, write_report
from .streamer import scenario_source
from .watch_cmd import HEADER, format_pose_rows


def demo(args: argparse.Namespace, stop: threading.Event) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = int(round(args.duration_s * 10))  # the paper's protocol: ~10 frames per second per plane
    print(
        f"[demo] scenario {args.scenario}: {n_frames} frames (simulated once, slower than real time, and kept "
        f"in {out / 'stream-cache'}) ...",
        flush=True,
    )
    t0 = time.monotonic()
    source = scenario_source(args.scenario, n_frames=n_frames, seed=args.seed, cache_dir=out / "stream-cache")
    how = "simulated" if source.origin == "simulated" else f"read from {source.origin}"
    print(f"[demo] {len(source.lines)} readout lines {how} in {time.monotonic() - t0:.1f} s", flush=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scanner_keys = keys.ScannerKeys(keys.DEFAULT_PREFIX, "demo")
    printed = {"n": 0}

    def show(items) -> None:  # the "watch" part: every 10th frame as a table row
        for r in items:
            if r.topic == "poses" and isinstance(r.message, PoseFrame) and r.message.frame % 10 == 0:
                if printed["n"] % 20 == 0:
                    print(HEADER)
                for row in format_pose_rows(r.scanner, r.message):
                    print(row)
                printed["n"] += 1
        sys.stdout.flush()

    print(f"[demo] starting smart-server ({args.config}) with its embedded router on {endpoint}", flush=True)
    with SpawnedServer(args.config, endpoint, out / "server.log") as server:
        server.wait_ready(120.0)
        zp = argparse.ArgumentParser()
        add_zenoh_arguments(zp, "client")
        zargs = zp.parse_args(["-e", endpoint, "--connect-timeout-s", "10"])
        with open_session(zargs) as session:
            print("[demo] server configuring (templates are simulated once and cached) ...", flush=True)
            result = run_live(
                session,
                scanner_keys,
                source,
                1.0,
                None,
                stop,
                server_pid=server.pid,
                keep_images=True,
                loop=False,
                on_progress=show,
            )
    report = analyze(result, scanner_keys, warmup_s=2.0)
    paths = write_report(report, result, out, f"demo: {args.scenario}, real time", warmup_s=2.0)
    from .plotting import have_matplotlib
    from .video import render_tracking_video

    images = [r.message for r in result.images]
    if images and have_matplotlib():
        paths["video"] = render_tracking_video(images, [r.message for r in result.poses], out / "tracking")
    lat = report["latency_end_to_end_ms"]
    acc = report.get("accuracy")
    print()
    print(
        f"[demo] frames: {report['frames']['poses_received']} poses for {report['stream']['frames_sent']} frames "
        f"sent; lines lost: {report['lines']['lost']}; frames dropped: {report['frames']['dropped_by_server']}"
    )
    if acc is not None:
        print(
            f"[demo] mean error {acc['mean_mm']:.2f} mm (p95 {acc['p95_mm']:.2f} mm, max {acc['max_mm']:.2f} mm) "
            f"over {acc['n_devices']} devices"
        )
    else:
        print("[demo] no ground truth to compare with")
    print(f"[demo] end-to-end latency p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms, max {lat['max']:.1f} ms")
    if "video" in paths and paths["video"].suffix == ".gif":
        print("[demo] ffmpeg not found: the video is an animated GIF")
    for what, p in paths.items():
        print(f"[demo]   {what}: {p}")
    return 0 if server.returncode == 0 else 1


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/demo", help="output directory (default: %(default)s)")
    p.add_argument("--scenario", default="spheres-linear", help="simulated scenario (default: %(default)s)")
    # A shipped chain's name, not a path into a checkout: the demo runs from an installed package too.
    p.add_argument(
        "--config",
        default="spheres",
        metavar="CHAIN",
        help="shipped chain name or CHAIN.toml path (default: %(default)s)",
    )
    p.add_argument("--duration-s", type=float, default=20.0, help="stream length in seconds (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed (default: %(default)s)")


def _run(args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    try:
        return demo(args, stop)
    except RuntimeError as exc:
        print(f"[demo] failed: {exc}", file=sys.stderr)
        return 1


def register(sub: argparse._SubParsersAction) -> None:
    """``smart-client demo``."""
    p = sub.add_parser(
        "demo", help="the whole system on one machine in about half a minute", description=__doc__.splitlines()[0]
    )
    _add_arguments(p)
    p.set_defaults(func=_run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="smarttrack.client.demo", description=__doc__.splitlines()[0])
    _add_arguments(p)
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
