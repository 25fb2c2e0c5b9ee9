"""Stream messages and the per-client queue: frames bounded, control messages never dropped."""

import asyncio
import json

import numpy as np
import pytest

from instrument.device import SampleBlock
from instrument.events import Frames, Status
from server.stream import (
    ClientQueue,
    Message,
    decimate,
    event_message,
    result_message,
    session_status_message,
)


def _block(n, t0=0.0):
    t = t0 + np.arange(n) * 1e-4
    return SampleBlock(t, -1e-3 * t, 2e-4 * t, -2e-9 + 0 * t, 24 + 0 * t, 0 * t)


def _frame(i):
    return Message({"type": "frame", "i": i})


def _control(i):
    return Message({"type": "status", "i": i})


def _drain(queue):
    async def run():
        out = []
        queue.close()
        while (m := await queue.get()) is not None:
            out.append(json.loads(m.text))
        return out

    return asyncio.run(run())


def test_decimate_keeps_every_nth_sample_within_the_bound():
    block = _block(1234)
    small, step = decimate(block, max_points=500)
    assert step == 3 and len(small) == 412 <= 500
    np.testing.assert_array_equal(small.t, block.t[::3])
    same, one = decimate(block, max_points=5000)
    assert one == 1 and same is block
    thin, ten = decimate(block, max_points=5000, min_step=10)
    assert ten == 10 and len(thin) == 124


def test_frame_message_carries_all_traces():
    msg = json.loads(event_message("s1", Frames("grip", _block(10))).text)
    assert msg["type"] == "frame" and msg["phase"] == "grip" and msg["session"] == "s1"
    assert all(len(msg[k]) == 10 for k in ("t", "theta2", "theta4", "tau2", "v2", "v4"))
    assert msg["decimation"] == 1


def test_non_finite_values_become_null_not_invalid_json():
    block = _block(3)
    block.theta4[1] = np.nan
    msg = json.loads(event_message("s1", Frames("grip", block)).text)
    assert msg["theta4"][1] is None and msg["theta4"][0] == 0.0
    status = json.loads(event_message("s1", Status("grip", float("nan"))).text)
    assert status["progress"] is None
    res = json.loads(result_message("s1", {"stiffness": {"std": float("inf")}}, final=True).text)
    assert res["result"]["stiffness"]["std"] is None


def test_slow_client_loses_old_frames_never_control_messages():
    queue = ClientQueue(max_frames=4)
    for i in range(20):
        queue.put(_frame(i))
        if i % 5 == 0:
            queue.put(_control(i))
    assert queue.pending_frames == 4 and queue.dropped == 16
    got = _drain(queue)
    assert [m["i"] for m in got if m["type"] == "status"] == [0, 5, 10, 15]
    frames = [m for m in got if m["type"] == "frame"]
    assert [m["i"] for m in frames] == [16, 17, 18, 19]  # the newest frames
    assert frames[0]["dropped"] == 16 and "dropped" not in frames[1]


def test_fast_client_gets_everything_in_order():
    queue = ClientQueue(max_frames=4)
    out = []

    async def run():
        for i in range(10):
            queue.put(_frame(i))
            queue.put(_control(i))
            out.append(json.loads((await queue.get()).text)["i"])
            out.append(json.loads((await queue.get()).text)["i"])

    asyncio.run(run())
    assert out == [i for i in range(10) for _ in range(2)] and queue.dropped == 0


def test_get_waits_for_a_message_and_close_ends_it():
    async def run():
        queue = ClientQueue()
        waiter = asyncio.ensure_future(queue.get())
        await asyncio.sleep(0.01)
        assert not waiter.done()
        queue.put(_control(1))
        first = await asyncio.wait_for(waiter, 1)
        later = asyncio.ensure_future(queue.get())
        await asyncio.sleep(0.01)
        queue.close()
        return first, await asyncio.wait_for(later, 1)

    first, end = asyncio.run(run())
    assert json.loads(first.text)["i"] == 1 and end is None


def test_status_message_of_a_session():
    msg = json.loads(session_status_message(
        {"id": "s1", "status": "queued", "phase": None, "progress": 0.0, "error": None,
         "queue_position": 2}, final=False).text)
    assert msg == {"type": "status", "session": "s1", "status": "queued", "phase": None,
                   "progress": 0.0, "error": None, "queue_position": 2, "message": ""}


def test_queue_needs_room_for_a_frame():
    with pytest.raises(ValueError):
        ClientQueue(max_frames=0)
