"""The daemon wires the separation rule to the autopilot (issue 21): a real `Daemon` (real
mission, waypoint generator, monitor, `AutopilotLink.upload`); only MAVSDK's mission plugin
and the telemetry are stand-ins. A peer flying head-on at this vehicle's height loses its
companion: on the next `separation-2hz` tick this vehicle (the lower id, which keeps its
height against a live peer) moves one vertical minimum, journals `separation_resolve`, and
the mission the autopilot flies is uploaded again at the new height (the final Home too),
the autopilot kept on the item it was flying (Next), not sent back to Current."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion import wire
from companion.autopilot import FlightMode
from companion.network import PeerPresence

from .daemon_helpers import daemon
from .test_companion_upload import eastward


class MissionPlugin:
    """MAVSDK's MissionRaw as far as an upload goes, recording what it is given."""

    def __init__(self) -> None:
        self.uploads: list[list[Any]] = []
        self.current: list[int] = []

    async def upload_mission(self, items: list[Any]) -> None:
        self.uploads.append(items)

    async def set_current_mission_item(self, seq: int) -> None:
        self.current.append(seq)


def test_a_resolution_reuploads_the_mission_flown_at_the_new_height(tmp_path: Path) -> None:
    d, clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.generator is not None and d.mission is not None
    assert d.sep is not None
    d.worker.close()
    d.network = None  # (no state to publish)
    events: list[tuple[str, dict[str, Any]]] = []
    d.event = lambda kind, **kw: events.append((kind, kw))  # type: ignore[method-assign]
    frame, ap, gen = d.mission.frame, d.autopilot, d.generator
    layer = d.sep.layer_alt_m
    plugin = MissionPlugin()
    ap._mission = plugin  # type: ignore[assignment]
    ap.connected = True
    d.link_up, d.active, d.activated_at_s = True, True, 0.0

    def at(north_m: float, east_m: float, item: int) -> None:
        lat, lon = frame.to_geo([north_m, east_m])
        ap.telemetry = replace(ap.telemetry, lat=float(lat), lon=float(lon), alt_rel_m=layer,
                               velocity_ne_mps=(0.0, 18.0), mode=FlightMode.AUTO,
                               mission_current=item)

    async def commands(uploads: int) -> None:
        task = asyncio.create_task(d._autopilot_commands())
        d._command_wake.set()
        for _ in range(300):
            await asyncio.sleep(0.01)
            if d._pending is None and len(plugin.uploads) >= uploads:
                break
        task.cancel()

    at(200.0, -900.0, 1)
    out = gen.tick(0.0, (200.0, -900.0), eastward(0.0))
    assert out.upload is not None
    d._pending = out.upload
    asyncio.run(commands(1))
    assert {it.z for it in plugin.uploads[0]} == {layer} and plugin.current == [1]

    # On Next now; uav2 head-on 1.5 km ahead at the same height, then its companion dies.
    at(200.0, -850.0, 2)
    lat, lon = frame.to_geo([200.0, 650.0])
    d._on_peer_state(wire.state(wire.encode({
        "vehicle": "uav2", "lat": float(lat), "lon": float(lon), "alt_m": layer,
        "separation": {"vel_ne_mps": [0.0, -18.0], "target_alt_m": layer}})))
    d._on_presence(PeerPresence("uav2", True))
    d._on_presence(PeerPresence("uav2", False))
    clock.t = 0.5
    asyncio.run(d._separation(0.5))
    [resolve] = [kw for kind, kw in events if kind == "separation_resolve"]
    assert resolve["reason"] == "silent_peer" and resolve["peers"] == "uav2", resolve
    offset = float(resolve["offset_m"])
    assert abs(offset) == d.mission.min_vertical_separation_m
    assert d.sep.commanded_alt_m == layer + offset
    assert d._pending is not None  # the mission flown, to go again at the new height
    asyncio.run(commands(2))
    home, cur, nxt, final = (it.z for it in plugin.uploads[1])
    assert (cur, nxt, final) == (layer + offset,) * 3  # to the end of what it flies
    assert home == layer  # (item 0, never flown)
    assert [it.x for it in plugin.uploads[1]] == [it.x for it in plugin.uploads[0]]  # same route
    assert plugin.current == [1, 2]  # kept on Next
    [upload] = [kw for kind, kw in events if kind == "upload"][-1:]
    assert upload["alt_m"] == layer + offset and upload["item"] == 2
    # nothing more to send while the height holds
    asyncio.run(d._separation(1.0))
    assert d._pending is None
