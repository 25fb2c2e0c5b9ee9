"""The controller emulator over real TCP: replies, real-time data, hostile lines, stop, faults."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from instrument.config import NoiseConfig
from instrument.device import SampleBlock
from instrument.hardware.backend import LineLink
from instrument.hardware.emulator import ControllerEmulator, EmulatorThread
from instrument.hardware.faults import FaultSchedule, corrupt_line
from instrument.hardware.protocol import (
    MAX_COMMAND_LINE,
    PROTOCOL_VERSION,
    ProtocolError,
    decode_block,
    encode_block,
    parse_reply,
)
from instrument.params import KelvinVoigt
from instrument.simulator import SimulatedGripper

RATE = 10_000.0


@pytest.fixture
def emulator():
    sim = SimulatedGripper(KelvinVoigt(0.01, 0.001), noise=NoiseConfig(1e-6),
                           rng=np.random.default_rng(3))
    with EmulatorThread(ControllerEmulator(sim)) as running:
        yield running


def _link(emulator) -> LineLink:
    return LineLink(*emulator.address, timeout=5.0)


def ask(link: LineLink, line: str, timeout: float = 5.0):
    link.send(line)
    return parse_reply(link.read_line(timeout))


def test_identity_version_rate_and_parameters(emulator):
    link = _link(emulator)
    idn = ask(link, "*IDN?")
    assert idn.ok and idn.fields[0] == "TWEEZERS" and len(idn.fields) == 4
    assert ask(link, "SYST:VERS?").fields == (PROTOCOL_VERSION,)
    assert ask(link, "SYST:RATE?").numbers(1) == (RATE,)
    assert any(f.startswith("jaw_length=") for f in ask(link, "SYST:PAR?").fields)
    link.close()


def test_pipelined_lines_get_one_reply_each_in_order(emulator):
    link = _link(emulator)
    link.send("SYST:VERS?\nBOGUS\nREG:GAIN 3e-5,0,0\nREG:GAIN?\nSYST:ERR?\nSYST:ERR?")
    replies = [parse_reply(link.read_line(5.0)) for _ in range(6)]
    assert replies[0].fields == (PROTOCOL_VERSION,)
    assert not replies[1].ok and replies[1].code == -113
    assert replies[2].ok and replies[2].fields == ()
    assert replies[3].numbers(4)[:3] == (3e-5, 0.0, 0.0)
    assert replies[4].fields[0] == "-113"  # the error queue keeps what went wrong
    assert "BOGUS" in replies[4].string(1)
    assert replies[5].fields[0] == "0"
    link.close()


def test_hostile_lines_are_answered_with_errors_and_the_link_stays_usable(emulator):
    link = _link(emulator)
    link._sock.sendall(b"X" * (4 * MAX_COMMAND_LINE))  # far too long, no terminator yet
    time.sleep(0.05)
    link.send("")  # ... now terminated
    assert parse_reply(link.read_line(5.0)).code == -363
    link.send("*IDN?" * 100)
    assert parse_reply(link.read_line(5.0)).code == -363
    link._sock.sendall(b"\xff\xfe\x00binary\n")
    assert parse_reply(link.read_line(5.0)).code == -101
    assert ask(link, "DRIV:TORQ -5,0,1,0").code == -222  # far beyond the comb drive
    assert ask(link, "EMU:FAULT meltdown").code == -224
    assert ask(link, "DATA? 99999999").code == -222
    assert ask(link, "*IDN?").ok
    link.close()


def test_data_arrives_in_real_time_with_contiguous_time_stamps(emulator):
    link = _link(emulator)
    start = int(ask(link, "DATA:IND?").numbers(1)[0])
    t_wall = time.monotonic()
    first, a = decode_block(ask(link, f"DATA? 1000,{start}"), rate_hz=RATE, start=start)
    _, b = decode_block(ask(link, f"DATA? 9000,{start + 1000}"), rate_hz=RATE)
    elapsed = time.monotonic() - t_wall
    # 1 s of device time, delivered as it happens: never sooner than the device samples it,
    # and not at half speed (2 s) either; the 1.5 s above real time is a loaded machine's.
    assert 0.9 < elapsed < 2.5, elapsed
    t = np.concatenate([a.t, b.t])
    assert np.allclose(np.diff(t), 1 / RATE) and t[0] == pytest.approx(start / RATE)
    link.close()


def test_abort_acts_at_once_even_while_a_data_request_waits(emulator):
    link, other = _link(emulator), _link(emulator)
    assert ask(link, "DRIV:TORQ -2e-9,0,0,0").ok
    start = int(ask(link, "DATA:IND?").numbers(1)[0])
    _, before = decode_block(ask(link, f"DATA? 500,{start}"), rate_hz=RATE)
    assert before.v2[-1] > 20  # about 24 V for 2 nN m
    link.send(f"DATA? 8000,{start + 500}")  # 0.8 s of samples, answered when all exist
    # the stop is sent once the request is underway (0.1 s of its samples exist), so that it
    # lands inside the requested block whatever the host's scheduling
    deadline = time.monotonic() + 5
    while int(ask(other, "DATA:IND?").numbers(1)[0]) < start + 1500:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    link.send("ABOR")
    sent = time.monotonic()
    # the voltages drop long before the data is done (a loaded host may take a while to
    # schedule the emulator's thread: polled up to 0.5 s of the 0.7 s left)
    while ask(other, "EMU:VOLT?").numbers(2) != (0.0, 0.0) and time.monotonic() - sent < 0.5:
        time.sleep(0.01)
    assert ask(other, "EMU:VOLT?").numbers(2) == (0.0, 0.0)
    assert time.monotonic() - sent < 0.6
    data, stop = parse_reply(link.read_line(5.0)), parse_reply(link.read_line(5.0))
    _, block = decode_block(data, rate_hz=RATE)
    t_stop = stop.numbers(2)[0]  # the device time of the first sample at zero volts
    assert len(block) == 8000 and block.t[0] < t_stop < block.t[-1]
    first_off = int(round((t_stop - block.t[0]) * RATE))
    assert first_off >= 1000 - 1
    assert np.all(block.v2[:first_off] > 20) and np.all(block.v2[first_off:] == 0)
    link.close()
    other.close()


def test_losing_the_commanding_host_while_driving_stops_the_drive(emulator):
    link, other = _link(emulator), _link(emulator)
    assert ask(link, "DRIV:TORQ -2e-9,0,0,0").ok
    time.sleep(0.1)
    assert ask(other, "EMU:VOLT?").numbers(2)[0] > 20
    other.close()  # a second connection closing is harmless
    link.close()
    probe = _link(emulator)
    deadline = time.monotonic() + 2
    while ask(probe, "STAT:TRIP?").fields[0] != "1" and time.monotonic() < deadline:
        time.sleep(0.02)
    trip = ask(probe, "STAT:TRIP?")
    assert "link to the host lost" in trip.string(1)
    assert ask(probe, "EMU:VOLT?").numbers(2) == (0.0, 0.0)
    assert ask(probe, "DRIV:TORQ -2e-9,0,0,0").code == 201  # refused until cleared
    assert ask(probe, "*CLS").ok and ask(probe, "STAT:TRIP?").fields == ("0",)
    probe.close()


def test_injected_trip_ends_the_block_at_the_trip_and_holds_zero_volts(emulator):
    link = _link(emulator)
    assert ask(link, "DRIV:TORQ -2e-9,0,0,0").ok
    start = int(ask(link, "DATA:IND?").numbers(1)[0])
    assert ask(link, "EMU:FAUL trip,0.1").ok
    _, block = decode_block(ask(link, f"DATA? 5000,{start}"), rate_hz=RATE, start=start)
    assert block.trip is not None and "over-voltage" in block.trip
    assert 500 < len(block) < 5000 and block.v2[-1] == 0 and block.v2[0] > 20
    _, after = decode_block(ask(link, f"DATA? 100,{start + len(block)}"), rate_hz=RATE)
    assert after.trip is None and np.all(after.v2 == 0)  # the trip is reported once
    assert ask(link, "EMU:VOLT?").numbers(2) == (0.0, 0.0)
    link.close()


def test_drift_fault_drifts_the_readout_until_its_self_check_trips(emulator):
    link = _link(emulator)
    assert ask(link, "DRIV:TORQ -2e-9,0,0,0").ok
    start = int(ask(link, "DATA:IND?").numbers(1)[0]) + 2000
    decode_block(ask(link, f"DATA? 2000,{start - 2000}"), rate_hz=RATE)  # settle
    assert ask(link, "EMU:FAUL drift").ok
    _, block = decode_block(ask(link, f"DATA? 10000,{start}"), rate_hz=RATE, start=start)
    assert block.trip is not None and "drift" in block.trip
    steady = np.mean(block.theta4[:200])
    assert np.mean(block.theta4[-200:]) - steady > 2e-5  # the offset grew before the trip
    assert ask(link, "EMU:VOLT?").numbers(2) == (0.0, 0.0)
    link.close()


def test_latency_delays_every_reply(emulator):
    link = _link(emulator)
    assert ask(link, "EMU:LAT 80").ok
    t = time.monotonic()
    assert ask(link, "*IDN?").ok
    assert time.monotonic() - t >= 0.075
    assert ask(link, "EMU:LAT?").numbers(1) == (80.0,)
    link.close()


def test_the_virtual_sample_is_set_on_the_emulator(emulator):
    link = _link(emulator)
    assert ask(link, "EMU:SAMP 0.1,0.02").ok
    assert ask(link, "EMU:SAMP?").numbers(2) == (0.1, 0.02)
    assert emulator.call(lambda: emulator.emulator._sim.sample) == KelvinVoigt(0.1, 0.02)
    link.close()


def test_the_emulate_command_serves_the_protocol_and_refuses_bad_options():
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "emulate", "--port", "0", "--k", "0.05",
         "--seed", "1", "--fault", "trip@2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        match = re.search(r"listening on ([\d.]+):(\d+)", line)
        assert match, line + proc.stderr.read()
        link = LineLink(match.group(1), int(match.group(2)), timeout=5.0)
        assert ask(link, "EMU:SAMP?").numbers(2) == (0.05, 0.001)
        assert ask(link, "EMU:FAUL?").fields == ("trip", "2.0")
        link.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    bad = subprocess.run([sys.executable, "-m", "server.cli", "emulate", "--fault", "melt"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown fault" in bad.stderr


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(max_size=300).map(lambda b: b.replace(b"\n", b"")), min_size=1,
                max_size=5))
def test_fuzz_hostile_lines_over_tcp_never_break_the_emulator(emulator, lines):
    link = _link(emulator)
    for raw in lines:
        link._sock.sendall(raw + b"\n")
        reply = parse_reply(link.read_line(5.0))  # always exactly one well-formed reply
        assert reply.ok or reply.code in (-101, -102, -104, -108, -109, -113, -222, -224, -363)
    assert ask(link, "*IDN?").ok
    assert ask(link, "EMU:VOLT?").numbers(2) == (0.0, 0.0)  # nothing hostile drove the jaws
    link.close()


def test_drive_state_is_queryable_and_reset_restores_the_defaults(emulator):
    link = _link(emulator)
    assert ask(link, "REG:GAIN 4e-5,1e-7,0,50").ok
    t0, seq = ask(link, "DRIV:REG -4e-4,1e-5,10,0.5").numbers(2)
    state = ask(link, "DRIV?")
    assert state.fields[0] == "regulate"
    assert state.fields[1:] == ("-0.0004", "1e-05", "10.0", "0.5", repr(t0), str(int(seq)))
    assert ask(link, "*RST").ok
    assert ask(link, "DRIV?").fields[0] == "off"
    assert ask(link, "REG:GAIN?").numbers(4) == (2e-5, 0.0, 0.0, 100.0)
    assert ask(link, "EMU:VOLT?").numbers(2) == (0.0, 0.0)
    link.close()


def test_faults_fire_once_after_their_seconds_of_drive_in_arming_order():
    schedule = FaultSchedule()
    schedule.arm("trip", 0.5)
    schedule.arm("drop", 0.2)
    schedule.arm("stall")
    assert schedule.advance(0.1) == ["stall"]
    assert schedule.first() == ("trip", pytest.approx(0.4))
    assert schedule.advance(0.15) == ["drop"]
    assert schedule.advance(1.0) == ["trip"] and schedule.first() is None
    schedule.arm("drift", 3)
    schedule.arm("none")
    assert schedule.advance(10) == []
    for bad in (("melt", 0.0), ("trip", -1.0), ("trip", float("nan"))):
        with pytest.raises(ValueError):
            schedule.arm(*bad)


def test_a_corrupted_line_never_passes_as_the_original():
    one = SampleBlock(*(np.array([v]) for v in (0.0, -6e-3, -4e-4, -2e-9, 24.4, 0.0)))
    line = (encode_block(0, one) + "\n").encode()
    assert len(decode_block(parse_reply(line), rate_hz=RATE, start=0)[1]) == 1
    for data in (line, b"OK 1.0\n"):
        damaged = corrupt_line(data)
        assert damaged != data and damaged.endswith(b"\n")
        with pytest.raises(ProtocolError):
            decode_block(parse_reply(damaged), rate_hz=RATE)
