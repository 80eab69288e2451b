"""The answer to `activate` does not wait for the worker thread: a market step or a departure
batch may hold it for seconds on a loaded machine, past the ground station's timeout (the
operator then saw "no answer" from a vehicle that had activated). The vehicle is active, with
its activation time set, when it answers; the market hears of it on the worker's next turn."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

from .daemon_helpers import daemon


def test_activate_is_answered_while_the_worker_is_busy(tmp_path: Path) -> None:
    d, _clock, _stall, _net = daemon(tmp_path)
    assert d.worker is not None and d.market is not None
    seen: list[bytes] = []
    market_activate = d.market.activate

    def activate(frame: bytes = b"") -> None:
        seen.append(frame)
        market_activate(frame)

    d.market.activate = activate  # type: ignore[method-assign]
    release = threading.Event()

    async def go() -> None:
        async with asyncio.TaskGroup() as tg:
            d._tg = tg
            busy = tg.create_task(d.worker.run(release.wait))  # the worker is held
            try:
                # (a hang guard, not a speed bound: a held worker never frees by itself)
                answer = await asyncio.wait_for(d._command({"cmd": "activate"}), 30.0)
            finally:
                release.set()
            assert answer["ok"] is True and d.active
            assert seen == []  # the market's turn comes once the worker is free
            await busy
            for _ in range(100):
                if seen:
                    break
                await asyncio.sleep(0.01)
            assert seen == [b""]
        d._tg = None

    asyncio.run(go())
    d.worker.close()
