"""``smart-client stream --follow``'s inbox: plane requests decoded, checked and applied to the simulated scanner
between lines (offline: the requests are the encoded messages a subscriber would get)."""

from __future__ import annotations

import dataclasses

from smarttrack.client.follow_stream import PlaneRequestInbox, following_lines
from smarttrack.forward.spins import SimulationGrid
from smarttrack.protocol.codec import encode
from smarttrack.protocol.messages import CORONAL, SAGITTAL, PlaneRequest
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import small_header


def _request(uid: str, plane: int = 0, y_mm: float = 2.0, **kw) -> PlaneRequest:
    geometry = dataclasses.replace(CORONAL if plane == 0 else SAGITTAL, position_mm=(0.0, y_mm, 0.0))
    return PlaneRequest(plane=plane, geometry=geometry, source="test", time_ns=1, measurement_uid=uid, **kw)


def test_the_inbox_applies_requests_of_its_measurement_from_a_later_frame_and_counts_the_rest():
    header = small_header("inbox", planes=(CORONAL, SAGITTAL))
    sc = make_scenario(
        "needle-insertion", n_frames=6, seed=1, header=header, grid=SimulationGrid(spacing_mm=0.6, box_mm=(12.0, 12.0))
    )
    inbox = PlaneRequestInbox(header.measurement_uid)
    per = header.profiles_per_frame * header.n_echoes
    positions = []
    for n, (_, line) in enumerate(following_lines(sc, inbox, latency_frames=1)):
        positions.append(line.position)
        if n == per // 2:  # halfway through frame 0: what a subscriber would have received by now
            inbox.on_payload(encode(_request(header.measurement_uid)))
            inbox.on_payload(encode(_request("another-measurement", y_mm=9.0)))
            turned = dataclasses.replace(
                _request(""), geometry=dataclasses.replace(CORONAL, read_dir=(0.0, 0.0, 1.0), phase_dir=(1.0, 0.0, 0.0))
            )
            inbox.on_payload(encode(turned))
            inbox.on_payload(b"\x93not a request")
    c = inbox.counts
    assert (c.received, c.applied, c.foreign, c.refused, c.malformed) == (3, 1, 1, 1, 1)
    by_frame = [positions[g * per] for g in range(6)]
    # Frame 0 is acquired where it started; frame 1 (sagittal) is the next; the coronal plane moved from frame 2.
    assert by_frame == [
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        (0.0, 2.0, 0.0),
        (0.0, 0.0, 0.0),
        (0.0, 2.0, 0.0),
        (0.0, 0.0, 0.0),
    ]
    assert sc.truth.frames[4].geometry.position_mm == (0.0, 2.0, 0.0)
