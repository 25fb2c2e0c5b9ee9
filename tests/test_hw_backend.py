"""The hardware-backed gripper against the emulator (and a hostile device) over real TCP."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from instrument.config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
from instrument.device import (
    DeviceError,
    Drive,
    Gripper,
    InterlockTripped,
    RegulatorSettings,
)
from instrument.hardware import protocol as P
from instrument.hardware.backend import HardwareGripper
from instrument.hardware.emulator import ControllerEmulator, EmulatorThread
from instrument.measurement import run_measurement
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.simulator import SimulatedGripper

SAMPLE = KelvinVoigt(0.01, 0.001)
GRIP = Drive("torque", offset=-2e-9)


def _emulator(seed: int = 5, **options) -> EmulatorThread:
    sim = SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-6), rng=np.random.default_rng(seed))
    return EmulatorThread(ControllerEmulator(sim, **options))


@pytest.fixture
def emulator():
    with _emulator() as running:
        yield running


def _voltages(emulator) -> tuple[float, float]:
    return emulator.call(lambda: emulator.emulator.voltages)


def _wait_zero_volts(emulator, within: float = 1.0) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if _voltages(emulator) == (0.0, 0.0):
            return True
        time.sleep(0.01)
    return False


def test_it_implements_the_gripper_protocol_and_reports_the_device(emulator):
    with HardwareGripper(*emulator.address) as gripper:
        assert isinstance(gripper, Gripper)
        info = gripper.info
        assert info.backend == "hardware" and info.rate_hz == 10_000.0
        assert info.params == DEFAULT_GRIPPER and info.firmware.startswith("emulator-")
        assert "CB-1" in info.model


def test_configure_drive_read_stop_with_consistent_time_stamps(emulator):
    with HardwareGripper(*emulator.address) as gripper:
        gripper.configure(RegulatorSettings(ki=3e-5, kp=1e-7))
        gains = emulator.call(lambda: emulator.emulator._gains)
        assert (gains.ki, gains.kp) == (3e-5, 1e-7)
        first = gripper.read(200)
        assert np.all(first.v2 == 0)
        time.sleep(0.1)  # the host is busy; the device samples on
        t0 = gripper.drive(GRIP)
        assert t0 >= first.t[-1] + 0.05
        blocks = [gripper.read(n) for n in (500, 1, 12_345)]  # the last: > one DATA? block
        t = np.concatenate([b.t for b in blocks])
        assert t[0] == pytest.approx(t0)  # the first sample read is the first one driven
        assert np.allclose(np.diff(t), 1e-4, rtol=0, atol=1e-12)  # contiguous, no gap
        assert blocks[0].v2[0] > 0 and np.all(blocks[-1].v2[-100:] > 20)
        assert np.all(np.abs(np.concatenate([b.tau2 for b in blocks])) < 5e-8)
        assert _voltages(emulator)[0] > 20
        gripper.stop()
        assert _voltages(emulator) == (0.0, 0.0)
        after = gripper.read(20_000)  # the device runs ahead of the host by its buffer
        assert after.t[0] == pytest.approx(t[-1] + 1e-4)
        off = np.flatnonzero(after.v2 == 0)  # zero from the stop on, and for good
        assert off.size > 10_000 and np.all(np.diff(off) == 1) and off[-1] == 19_999


def test_bad_arguments_are_refused_before_anything_is_sent(emulator):
    with HardwareGripper(*emulator.address) as gripper:
        for bad in (0, -5, 2.5, True):
            with pytest.raises(ValueError):
                gripper.read(bad)
        with pytest.raises(ValueError, match="offset"):
            gripper.drive(Drive("torque", offset=-1.0))  # far beyond the comb drive
        with pytest.raises(ValueError, match="mode"):
            gripper.drive(Drive("spin"))
        with pytest.raises(ValueError, match="ki"):
            gripper.configure(RegulatorSettings(ki=float("nan")))
        assert gripper.read(10).t.size == 10  # the link is still fine


def test_an_unreachable_controller_is_a_clear_device_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody listens here once closed
    t = time.monotonic()
    with pytest.raises(DeviceError, match=rf"cannot reach .*127\.0\.0\.1:{port}"):
        HardwareGripper("127.0.0.1", port, connect_retries=2, retry_delay=0.05)
    assert time.monotonic() - t < 5


EXPECTED = {
    "drop": (InterlockTripped, "link to the host lost"),
    "stall": (DeviceError, "did not answer"),
    "corrupt": (DeviceError, "corrupt"),
    "trip": (InterlockTripped, "over-voltage"),
    "drift": (InterlockTripped, "drift"),
}


@pytest.mark.parametrize("fault", sorted(EXPECTED))
def test_each_fault_ends_in_a_clear_error_at_zero_volts_and_a_new_run_works(emulator, fault):
    kind, words = EXPECTED[fault]
    gripper = HardwareGripper(*emulator.address, timeout=1.0)
    gripper.drive(GRIP)
    gripper.read(1000)
    emulator.call(emulator.emulator.arm_fault, fault, 0.1)
    kept = []
    with pytest.raises(DeviceError) as err:
        for _ in range(60):
            block = gripper.read(500)
            kept.append(block)
            if block.trip:  # what the measurement pipeline does with a tripped block
                raise InterlockTripped(block.trip)
    assert type(err.value) is kind and words in str(err.value), str(err.value)
    gripper.stop()  # never raises, whatever state the link is in
    assert _wait_zero_volts(emulator, within=2.0), _voltages(emulator)
    # The device trips on drop, trip and drift and says so in a block, which ends at zero
    # volts; a stalled or corrupt link raises from the read itself, no block tripped.
    tripped = [b for b in kept if b.trip]
    assert len(tripped) == (1 if kind is InterlockTripped else 0), [b.trip for b in kept]
    if tripped:
        assert tripped[0] is kept[-1] and kept[-1].v2[-1] == 0

    gripper.reset()  # the fault has cleared: a new run works normally on the same object
    gripper.drive(GRIP)
    block = gripper.read(2000)
    assert block.trip is None and block.v2[-1] > 20
    assert np.allclose(np.diff(block.t), 1e-4)
    gripper.close()
    assert _wait_zero_volts(emulator)


def test_stop_from_another_thread_acts_while_a_read_is_blocked(emulator):
    gripper = HardwareGripper(*emulator.address)
    gripper.drive(GRIP)
    gripper.read(100)
    result = {}
    reader = threading.Thread(target=lambda: result.setdefault("block", gripper.read(30000)))
    reader.start()
    time.sleep(0.2)
    t_stop = time.monotonic()
    gripper.stop()
    # The read has about 2.8 s of device time to go: a stop that waited for it would take
    # that long; one that acts at once takes milliseconds (1 s is a loaded machine's margin).
    assert time.monotonic() - t_stop < 1.0  # did not wait for the read
    assert _wait_zero_volts(emulator, within=1.0)
    reader.join(10)
    block = result["block"]
    assert len(block) == 30000 and block.v2[0] > 20 and block.v2[-1] == 0
    t_zero = block.t[np.argmax(block.v2 == 0)] - block.t[0]
    assert t_zero < 1.5, t_zero  # zero volts in the first half of the read, not at its end
    assert gripper.read(10).t[0] == pytest.approx(block.t[-1] + 1e-4)  # ABOR reply skipped
    assert gripper.drive(GRIP) > block.t[-1]
    gripper.close()


def test_a_link_dropped_while_idle_is_reopened_without_losing_samples(emulator):
    gripper = HardwareGripper(*emulator.address)
    before = gripper.read(500)
    emulator.call(lambda: [c.drop() for c in list(emulator.emulator._connections)])
    after = gripper.read(500)
    assert after.t[0] == pytest.approx(before.t[-1] + 1e-4)
    assert gripper.device_state == {"tripped": False, "trip": None, "drive": "off"}
    gripper.drive(GRIP)  # and it drives again
    assert gripper.read(1000).v2[-1] > 20
    gripper.close()


def test_a_trip_left_by_an_earlier_run_is_cleared_when_the_device_is_opened(emulator):
    emulator.call(emulator.emulator._set_trip, "jaw-angle limit (earlier run)", 0)
    gripper = HardwareGripper(*emulator.address)
    assert gripper.device_state["previous_trip"] == "jaw-angle limit (earlier run)"
    gripper.drive(GRIP)
    assert gripper.read(500).trip is None
    gripper.close()


# ---- a hostile device -------------------------------------------------------------------
class FakeController:
    """A TCP server answering each line through ``respond(line) -> bytes`` (real sockets)."""

    def __init__(self, respond):
        self.respond = respond
        self.server = socket.create_server(("127.0.0.1", 0))
        self.address = self.server.getsockname()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            with conn:
                buffer = b""
                try:
                    while chunk := conn.recv(4096):
                        buffer += chunk
                        while b"\n" in buffer:
                            line, buffer = buffer.split(b"\n", 1)
                            conn.sendall(self.respond(line.decode()))
                except OSError:
                    pass

    def close(self):
        self.server.close()


def _honest(line: str) -> bytes:
    header = line.split(" ")[0]
    replies = {
        "*IDN?": "OK TWEEZERS,CB-1 box,1,1.1", "SYST:VERS?": "OK 1.1", "SYST:RATE?": "OK 10000.0",
        "SYST:PAR?": P.format_ok(*P.params_to_fields(DEFAULT_GRIPPER)), "STAT:TRIP?": "OK 0",
        "DATA:IND?": "OK 0", "SYST:LOCK": "OK",
    }
    if header == "DATA?":
        return _block_reply()
    return (replies.get(header, "OK 0.0,1") + "\n").encode()


def _block_reply(**values) -> bytes:
    n = 10
    arrays = {"t": np.arange(n) / 1e4, "theta2": np.zeros(n), "theta4": np.zeros(n),
              "tau2": np.zeros(n), "v2": np.zeros(n), "v4": np.zeros(n), **values}
    from instrument.device import SampleBlock

    return (P.encode_block(0, SampleBlock(*arrays.values()), 1) + "\n").encode()


HOSTILE = {
    "binary reply": lambda line: b"\xde\xad\xbe\xef\x00\n",
    "endless reply": lambda line: b"OK " + b"9" * (P.MAX_REPLY_LINE + 10),
    "wrong version": lambda line: b"OK 7.3\n" if line == "SYST:VERS?" else _honest(line),
    "older minor version": lambda line: b"OK 1.0\n" if line == "SYST:VERS?" else _honest(line),
    "another maker": lambda line: b"OK ACME,Box,1,1.0\n" if line == "*IDN?" else _honest(line),
    "absurd rate": lambda line: b"OK 1e300\n" if line == "SYST:RATE?" else _honest(line),
    "bad parameters": lambda line: b"OK jaw_length=-3\n" if line == "SYST:PAR?" else _honest(line),
    "silence": lambda line: b"",
    "not a reply": lambda line: b"HELLO THERE\n",
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_device_at_open_gives_a_device_error_not_a_crash(name):
    fake = FakeController(HOSTILE[name])
    try:
        with pytest.raises(DeviceError):
            HardwareGripper(*fake.address, timeout=0.5, connect_retries=0)
    finally:
        fake.close()


@pytest.mark.parametrize("reply", [
    _block_reply(theta4=np.full(10, 5.0)),  # out-of-range angles
    _block_reply(v2=np.full(10, np.nan)),
    _block_reply(t=np.arange(10) / 1e3),  # time stamps of another clock
    b"OK 0,10,00000000,\"\",AAAA\n",
    b"OK 0,3,1,2\n",
    b"ERR 999,\"unheard of\"\n",
])
def test_hostile_sample_blocks_give_a_device_error(reply):
    fake = FakeController(lambda line: reply if line.startswith("DATA? ") else _honest(line))
    try:
        gripper = HardwareGripper(*fake.address, timeout=0.5, connect_retries=0)
        with pytest.raises(DeviceError):
            gripper.read(10)
        gripper.stop()  # never raises, even here
        gripper.close()
    finally:
        fake.close()


@pytest.mark.parametrize("reply", [b"OK soon\n", b"OK -5.0\n", b"OK 1e300,1\n", b"OK 1,2,3\n",
                                   b"OK 1.0\n", b"OK 1.0,2.5\n",
                                   b"ERR 201,\"over-voltage\"\n"])
def test_hostile_drive_replies_give_a_device_error(reply):
    fake = FakeController(lambda line: reply if line.startswith("DRIV:") else _honest(line))
    try:
        gripper = HardwareGripper(*fake.address, timeout=0.5, connect_retries=0)
        with pytest.raises(DeviceError) as err:
            gripper.drive(GRIP)
        if b"201" in reply:
            assert isinstance(err.value, InterlockTripped) and err.value.reason == "over-voltage"
        gripper.close()
    finally:
        fake.close()


def test_the_fake_device_is_honest_unless_told_otherwise():
    fake = FakeController(_honest)  # the control of the hostile-device tests below
    try:
        with HardwareGripper(*fake.address, timeout=0.5, connect_retries=0) as gripper:
            gripper.configure(RegulatorSettings())
            gripper.drive(GRIP)
            assert len(gripper.read(10)) == 10
            gripper.reset()
    finally:
        fake.close()


_HEADERS = ["*IDN?", "SYST:VERS?", "SYST:RATE?", "SYST:PAR?", "SYST:LOCK", "ABOR", "STAT:TRIP?",
            "*CLS",
            "DATA:IND?", "REG:GAIN", "DRIV:TORQ", "DATA?"]


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(_HEADERS), st.binary(max_size=200))
def test_fuzz_any_reply_of_a_hostile_device_ends_in_device_error_or_works(header, junk):
    def respond(line: str) -> bytes:
        return junk + b"\n" if line.split(" ")[0] == header else _honest(line)

    fake = FakeController(respond)
    try:
        gripper = HardwareGripper(*fake.address, timeout=0.2, connect_retries=0)
        gripper.configure(RegulatorSettings())
        gripper.drive(GRIP)
        gripper.read(10)
        gripper.reset()
    except DeviceError:
        pass
    else:
        gripper.stop()
        gripper.close()
    finally:
        fake.close()


# ---- the measurement pipeline ------------------------------------------------------------
SHORT = ProtocolConfig(
    grip=GripConfig(ramp_time=0.5, settle_window=0.3),
    # Two frequencies: with one, the direct fit has so few degrees of freedom that its misfit
    # test widened the real-time run's std in about a third of the runs.
    excitation=ExcitationConfig(frequencies=(10.0, 20.0), periods=6, settle_periods=2,
                                max_settle_periods=10),
    static_time=0.5,
)


@pytest.mark.slow
def test_a_full_measurement_identifies_k_and_c_as_well_as_on_the_simulated_backend():
    simulated = run_measurement(
        SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-6), rng=np.random.default_rng(11)), SHORT)
    with _emulator(seed=12) as emulator, HardwareGripper(*emulator.address) as gripper:
        frames = []
        t = time.monotonic()
        hardware = run_measurement(gripper, SHORT, emit=frames.append)
        # at the device's own pace: the run's device time, plus the final analysis and
        # the link's replies (a few seconds on a loaded machine), no more
        assert time.monotonic() - t < hardware.device_seconds + 15
        assert _voltages(emulator) == (0.0, 0.0)
    for name, true in (("stiffness", SAMPLE.k), ("damping", SAMPLE.c)):
        hw, sim = getattr(hardware, name), getattr(simulated, name)
        assert abs(hw.value - true) < 4 * hw.std, (name, hw)
        assert 0.5 < hw.std / sim.std < 2, (name, hw, sim)  # as precise as the simulation
    assert hardware.per_frequency[0].omega == 10.0


def test_stop_works_even_when_the_link_of_a_blocked_read_is_stuck(emulator):
    gripper = HardwareGripper(*emulator.address, timeout=3.0)
    gripper.drive(GRIP)
    gripper.read(100)
    emulator.call(emulator.emulator.arm_fault, "stall", 0.0)
    errors = []

    def read():
        try:
            gripper.read(2000)
        except DeviceError as exc:
            errors.append(exc)

    reader = threading.Thread(target=read)
    reader.start()
    time.sleep(0.3)  # the read now waits on a link that no longer answers
    gripper.stop()
    assert _wait_zero_volts(emulator, within=0.2)  # long before the read times out
    reader.join(10)
    assert errors and "did not answer" in str(errors[0])
    gripper.close()


def test_noise_free_traces_equal_those_of_the_simulated_gripper_sample_for_sample():
    drive = Drive("torque", offset=-2e-9, amplitude=4e-10, omega=20.0, ramp=0.1)
    direct = SimulatedGripper(SAMPLE, noise=None)
    direct.read(10)
    t0_sim = direct.drive(drive)
    expected = direct.read(3000)
    sim = SimulatedGripper(SAMPLE, noise=None)
    with EmulatorThread(ControllerEmulator(sim)) as emulator, \
            HardwareGripper(*emulator.address) as gripper:
        gripper.read(10)
        t0_hw = gripper.drive(drive)
        got = gripper.read(3000)
    assert np.allclose(got.t - t0_hw, expected.t - t0_sim, rtol=0, atol=1e-12)
    for name in ("theta2", "theta4", "tau2", "v2"):
        assert np.allclose(getattr(got, name), getattr(expected, name), rtol=1e-9, atol=1e-18)
    assert np.ptp(got.theta4) > 1e-5  # the comparison is not of two flat lines


# ---- control of the device ---------------------------------------------------------------
def _side(emulator):
    from instrument.hardware.backend import LineLink

    return LineLink(*emulator.address, timeout=5.0)


def _ask(link, line: str):
    link.send(line)
    return P.parse_reply(link.read_line(5.0))


@pytest.mark.parametrize("line", ["DRIV:TORQ -4e-9,0,0,0", "*RST", "*CLS", "DRIV:OFF",
                                  "REG:GAIN 1e-3,0,0", "SYST:LOCK"])
def test_a_side_connection_cannot_drive_or_reset_while_a_host_holds_the_device(emulator, line):
    gripper = HardwareGripper(*emulator.address)
    gripper.drive(GRIP)
    gripper.read(500)
    side = _side(emulator)
    try:
        refused = _ask(side, line)
        assert not refused.ok and refused.code == 204, refused
        assert "locked by another connection" in refused.message
        assert _ask(side, "SYST:LOCK?").fields == ("other",)
        assert _ask(side, "DRIV?").fields[:2] == ("torque", "-2e-09")  # still the host's drive
        block = gripper.read(2000)  # and the host drives on, unaware of the attempt
        assert block.trip is None and block.v2[-1] > 20
        gains = emulator.call(lambda: emulator.emulator._gains)
        assert gains == RegulatorSettings()  # REG:GAIN from the side changed nothing
    finally:
        side.close()
        gripper.close()
    assert _wait_zero_volts(emulator)


def test_the_lock_goes_with_the_host_and_a_held_device_is_refused_at_open(emulator):
    side = _side(emulator)
    assert _ask(side, "SYST:LOCK").ok and _ask(side, "SYST:LOCK?").fields == ("this",)
    with pytest.raises(DeviceError, match="controlled by another connection"):
        HardwareGripper(*emulator.address, connect_retries=0)
    assert _ask(side, "SYST:LOCK:REL").ok and _ask(side, "SYST:LOCK?").fields == ("free",)
    with HardwareGripper(*emulator.address) as gripper:
        assert _ask(side, "SYST:LOCK?").fields == ("other",)
        assert _ask(side, "SYST:LOCK:REL").code == 204  # only the holder releases it
        gripper.drive(GRIP)
        assert gripper.read(100).v2[-1] > 0
    assert _ask(side, "SYST:LOCK?").fields == ("free",)  # released when the host closed
    side.close()


def test_a_drive_lost_to_an_emergency_stop_from_elsewhere_fails_the_read_at_once(emulator):
    gripper = HardwareGripper(*emulator.address)
    gripper.drive(GRIP)
    gripper.read(1000)
    side = _side(emulator)
    stopped = _ask(side, "ABOR")  # any connection may stop the device: that is its safety
    assert stopped.ok
    t_stop = stopped.numbers()[0]
    side.close()
    t = time.monotonic()
    with pytest.raises(DeviceError) as err:
        for _ in range(20):  # before: 2 s more of samples at zero volts, read as if driven
            gripper.read(1000)
    assert time.monotonic() - t < 1.5  # within the first block after the stop
    message = str(err.value)
    assert "drive was lost" in message and "ABOR from connection" in message, message
    assert f"t = {t_stop:.4f} s" in message
    gripper.close()


def test_a_reset_on_the_box_during_a_drive_fails_the_read_at_once(emulator):
    gripper = HardwareGripper(*emulator.address)
    gripper.drive(GRIP)
    gripper.read(500)
    emulator.call(emulator.emulator._clear, "reset on the front panel")  # not over the link
    with pytest.raises(DeviceError, match="drive was lost.*reset on the front panel"):
        for _ in range(20):
            gripper.read(1000)
    gripper.close()


def test_changes_the_host_makes_itself_are_not_a_lost_drive(emulator):
    gripper = HardwareGripper(*emulator.address)
    for drive in (GRIP, Drive("regulate", offset=-1e-4), Drive("off"), GRIP):
        gripper.drive(drive)
        assert len(gripper.read(1500)) == 1500
    gripper.stop()
    assert len(gripper.read(500)) == 500  # stopped by the host: its own change
    gripper.reset()
    gripper.drive(GRIP)
    assert gripper.read(500).v2[-1] > 0
    gripper.close()


def test_a_multisine_drive_plays_through_the_line_protocol_as_on_the_simulator():
    from instrument.excitation import design_multisine

    m = design_multisine((10.0, 25.0, 55.0), 4e-10)
    drive = Drive("torque", offset=-2e-9, lines=m.lines)
    sim = SimulatedGripper(SAMPLE, noise=None)
    with EmulatorThread(ControllerEmulator(SimulatedGripper(SAMPLE, noise=None))) as emu, \
            HardwareGripper(*emu.address) as gripper:
        gripper.drive(Drive("torque", offset=-2e-9))
        gripper.read(5000)
        gripper.drive(drive)
        got = gripper.read(4000)
        assert emu.call(lambda: emu.emulator._drive.lines) == m.lines
        # the samples from which the device held the offset and played the lines
        held, played = (first for first, _, _ in emu.call(
            lambda: list(emu.emulator._drive_log)[-2:]))
    # The device samples from its start on, whatever the host sends: each drive acts from
    # the sample the device had reached when the command came (a loaded host sends them
    # later), at or before the first the host then reads. The simulated gripper is driven
    # at those same samples.
    start = int(round(got.t[0] * gripper.info.rate_hz))
    assert 0 <= held and held + 5000 <= played <= start
    for n, command in ((held, None), (played - held, Drive("torque", offset=-2e-9)),
                       (start - played, drive)):
        if command is not None:
            sim.drive(command)
        if n > 0:
            sim.read(n)
    want = sim.read(4000)
    np.testing.assert_allclose(got.t, want.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.tau2, want.tau2, rtol=0, atol=1e-18)
    np.testing.assert_allclose(got.theta4, want.theta4, rtol=1e-9)  # lines sent as text
    assert np.ptp(got.tau2) > 3e-10  # the lines are played, not only the offset


def test_multisine_lines_out_of_range_are_refused_on_the_host(emulator):
    with HardwareGripper(*emulator.address) as gripper:
        with pytest.raises(ValueError, match="lines|omega|MULT"):
            gripper.drive(Drive("torque", offset=-2e-9, lines=((2e5, 1e-10, 0.0),)))
        with pytest.raises(ValueError, match="lines"):
            gripper.drive(Drive("torque", offset=-2e-9, lines=((1.0, 1e-11, 0.0),) * 17))


def test_a_multisine_measurement_through_the_emulator_agrees_with_the_simulated_one():
    import dataclasses

    config = dataclasses.replace(SHORT, excitation=ExcitationConfig(
        waveform="multisine", frequencies=(10.0, 20.0), periods=3, settle_periods=1,
        max_settle_periods=4))
    simulated = run_measurement(
        SimulatedGripper(SAMPLE, noise=NoiseConfig(1e-6), rng=np.random.default_rng(13)), config)
    with _emulator(seed=14) as emulator, HardwareGripper(*emulator.address) as gripper:
        hardware = run_measurement(gripper, config)
        assert _voltages(emulator) == (0.0, 0.0)
    assert [f.omega for f in hardware.per_frequency] == [10.0, 20.0]
    for name in ("stiffness", "damping"):
        hw, sim = getattr(hardware, name), getattr(simulated, name)
        assert abs(hw.value - sim.value) < 4 * math.hypot(hw.std, sim.std), (name, hw, sim)
        assert 0.5 < hw.std / sim.std < 2, (name, hw, sim)
    assert hardware.device_seconds == pytest.approx(simulated.device_seconds, rel=0.05)
