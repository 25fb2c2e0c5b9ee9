"""Protocol 1.2 over real TCP: the position drive, its gains, and general emulated samples."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from instrument.device import DeviceError, Drive, RegulatorSettings
from instrument.hardware import protocol as P
from instrument.hardware.backend import HardwareGripper, LineLink
from instrument.hardware.emulator import ControllerEmulator, EmulatorThread, sample_spec
from instrument.params import DEFAULT_GRIPPER
from instrument.params import KelvinVoigt as PlainKelvinVoigt
from instrument.samples import (
    FractionalKelvinVoigt,
    GeneralizedMaxwell,
    KelvinVoigt,
    Maxwell,
    PowerLaw,
    Zener,
    parse_sample,
)
from instrument.simulator import SimulatedGripper
from instrument.spectroscopy import flows


@pytest.fixture
def emulator():
    sim = SimulatedGripper(Maxwell(0.01, 1e-3), noise=None)
    with EmulatorThread(ControllerEmulator(sim, speed=4.0)) as running:
        yield running


def _ask(link: LineLink, line: str):
    link.send(line)
    return P.parse_reply(link.read_line(5.0))


def test_version_1_2_parses_the_new_commands():
    assert tuple(map(int, P.PROTOCOL_VERSION.split("."))) >= (1, 2)  # 1.3 keeps them
    assert P.parse_command("DRIVE:POSITION -3e-3,1e-5,10,0.5").args == (-3e-3, 1e-5, 10.0, 0.5)
    assert P.parse_command("REG:POS 2e-5,0,0").header == "REG:POS"
    cmd = P.parse_command('EMU:SAMP:MOD "zener:k_inf=0.008,k1=0.012,c1=6e-4"')
    assert cmd.args == ("zener:k_inf=0.008,k1=0.012,c1=6e-4",)
    assert P.parse_command(cmd.line()) == cmd  # quoted again on the way out
    for line, code in [("DRIV:POS 0.7,0,0,0", -222), ("REG:POS 2e-5,0", -109),
                       ("EMU:SAMP:MOD zener:k_inf=1", -102),
                       ('EMU:SAMP:MOD "' + "x" * (P.MAX_STRING + 1) + '"', -222)]:
        with pytest.raises(P.ProtocolError) as err:
            P.parse_command(line)
        assert err.value.code == code, line


@pytest.mark.parametrize("sample", [
    KelvinVoigt(0.01, 1e-3), PlainKelvinVoigt(0.01, 1e-3), Maxwell(0.01, 1e-3),
    Zener(0.008, 0.012, 6e-4), GeneralizedMaxwell(0.01, 0.0, [(0.02, 2e-4), (0.01, 1e-2)]),
    FractionalKelvinVoigt(0.01, 2e-3, 0.4), PowerLaw(0.01, 0.2, 10.0),
])
def test_sample_spec_reads_back(sample):
    expected = (sample.to_dict() if hasattr(sample, "to_dict")
                else {"model": "kelvin-voigt", "k": sample.k, "c": sample.c})
    assert parse_sample(sample_spec(sample)).to_dict() == expected


def test_the_emulator_takes_any_sample_model(emulator):
    link = LineLink(*emulator.address, timeout=5.0)
    assert _ask(link, 'EMU:SAMP:MOD "zener:k_inf=0.008,k1=0.012,c1=6e-4"').ok
    assert emulator.call(lambda: emulator.emulator._sim.sample) == Zener(0.008, 0.012, 6e-4)
    spec = _ask(link, "EMU:SAMP:MOD?").string(0)
    assert parse_sample(spec) == Zener(0.008, 0.012, 6e-4)
    refused = _ask(link, "EMU:SAMP?")  # k, c only make sense for Kelvin-Voigt
    assert refused.code == -224 and "MODel?" in refused.message
    bad = _ask(link, 'EMU:SAMP:MOD "zener:k_inf=-1,k1=0.012,c1=6e-4"')
    assert bad.code == -224 and "k_inf" in bad.message
    unknown = _ask(link, 'EMU:SAMP:MOD "jelly:k=1"')
    assert unknown.code == -224 and "unknown sample model" in unknown.message
    assert emulator.call(lambda: emulator.emulator._sim.sample) == Zener(0.008, 0.012, 6e-4)
    assert _ask(link, "EMU:SAMP 0.05,0.001").ok  # the 1.0 command still works
    assert _ask(link, "EMU:SAMP?").numbers(2) == (0.05, 0.001)
    link.close()


def test_hardware_gripper_holds_jaw_2_while_a_fluid_relaxes(emulator):
    with HardwareGripper(*emulator.address, timeout=5.0) as gripper:
        gripper.configure(RegulatorSettings(position_ki=3e-5))
        link = LineLink(*emulator.address, timeout=5.0)
        assert _ask(link, "REG:POS?").numbers(3) == (3e-5, 0.0, 0.0)
        gripper.drive(Drive("torque", offset=-2e-9, ramp=0.1))
        grip = gripper.read(1000)
        theta2 = float(grip.theta2[-1])
        gripper.drive(Drive("position", offset=theta2))
        assert _ask(link, "DRIV?").fields[0] == "position"
        held = gripper.read(15_000)
        link.close()
    assert held.trip is None
    peak = np.max(np.abs(grip.theta4))
    assert abs(held.theta4[-1]) < 0.02 * peak  # the Maxwell body's force relaxed
    assert held.theta2[-1] == pytest.approx(theta2, rel=1e-4)
    assert held.tau2[-1] == pytest.approx(DEFAULT_GRIPPER.hinge_stiffness * theta2, rel=1e-2)


def _old_controller(line: str) -> bytes:
    """A protocol 1.1 controller: no REG:POS, no DRIV:POS."""
    header = line.split(" ")[0]
    replies = {
        "*IDN?": "OK TWEEZERS,CB-1 box,1,1.1", "SYST:VERS?": "OK 1.1",
        "SYST:RATE?": "OK 10000.0", "DRIV:TORQ": "OK 0.0,1", "SYST:LOCK": "OK",
        "SYST:PAR?": P.format_ok(*P.params_to_fields(DEFAULT_GRIPPER)), "STAT:TRIP?": "OK 0",
        "DATA:IND?": "OK 0",
    }
    if header in ("REG:POS", "DRIV:POS"):
        return (P.format_error(-113, f"undefined header {header!r}") + "\n").encode()
    return (replies.get(header, "OK 0.0,1") + "\n").encode()


def test_a_1_1_controller_is_used_without_the_position_drive():
    server = socket.create_server(("127.0.0.1", 0))
    sent: list[str] = []

    def serve():
        try:
            conn, _ = server.accept()
        except OSError:
            return
        with conn:
            buffer = b""
            while chunk := conn.recv(4096):
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    sent.append(line.decode())
                    conn.sendall(_old_controller(line.decode()))

    threading.Thread(target=serve, daemon=True).start()
    try:
        gripper = HardwareGripper(*server.getsockname(), timeout=1.0, connect_retries=0)
        gripper.configure(RegulatorSettings())  # the 1.1 gains go through
        with pytest.raises(DeviceError, match="no position drive"):
            gripper.drive(Drive("position", offset=-1e-3))
        assert not any(line.startswith("DRIV:POS") for line in sent)
        assert gripper.drive(Drive("torque", offset=-1e-9)) == 0.0
        gripper.close()
    finally:
        server.close()


def test_a_power_law_sample_is_measured_in_the_position_drive_through_the_emulator():
    """Over TCP (protocol 1.2): the creeping grip switches to DRIV:POS, nothing trips, and the
    result is that of the simulated backend (a spectrum, no equilibrium stiffness)."""
    from instrument.config import ExcitationConfig, GripConfig, NoiseConfig, ProtocolConfig
    from instrument.events import Status
    from instrument.measurement import run_measurement

    config = ProtocolConfig(
        grip=GripConfig(ramp_time=0.5, settle_window=0.3, timeout=30.0),
        excitation=ExcitationConfig(waveform="multisine", frequencies=(10.0, 20.0, 40.0, 80.0),
                                    periods=3, settle_periods=1, max_settle_periods=4),
        static_time=0.5)

    truth = PowerLaw(0.01, 0.2, 10.0)
    sim = SimulatedGripper(truth, noise=NoiseConfig(1e-6), rng=np.random.default_rng(4))
    messages = []
    # The ring holds the whole run (about 25 device seconds): no overrun however loaded the
    # machine is while the host analyses between reads.
    with EmulatorThread(ControllerEmulator(sim, speed=4.0, buffer_seconds=120.0)) as running, \
            HardwareGripper(*running.address, timeout=5.0) as gripper:
        result = run_measurement(gripper, config, lambda e: isinstance(e, Status)
                                 and messages.append(e.message))
    assert any("holding jaw 2's position" in m for m in messages)
    # The power law, or the fractional Kelvin-Voigt whose spring is not resolved from zero (a
    # springpot alone: the same law). Which of the two BIC picks depends on the noise, and
    # through the emulator the noise drawn depends on the host's timing: of 12 runs on the
    # simulated backend one came within 0.12 of the margin, and CI has seen the other.
    # Its spring is 0 in truth, so a run in 20 finds it beyond 2 stds (where `flows` calls it
    # resolved; CI has seen 2.3): the test asks for it within 3 (one run in 370).
    chosen = next(m for m in result.models if m.selected)
    spring = chosen.parameters.get("k")
    assert chosen.model == "power-law" or (
        chosen.model == "fractional-kelvin-voigt"
        and (flows(chosen) or not spring.value > 3 * spring.std)), result.model_summary
    if flows(chosen):  # the headline says so (a spring at 2-3 stds is reported as one)
        assert "no equilibrium stiffness" in result.stiffness.note
    for p in result.spectrum:
        exact = complex(truth.complex_stiffness(p.omega))
        assert abs(p.storage - exact.real) < 5 * p.storage_std
        assert abs(p.loss - exact.imag) < 5 * p.loss_std
