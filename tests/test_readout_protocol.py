"""The readout's conventions come from the device: protocol 1.3's SYSTem:READout? over TCP,
and the emulator of a fabricated device (``tweezers emulate --device-seed``)."""

import numpy as np
import pytest

from instrument.calibration import run_calibration
from instrument.cli.emulate import emulated_gripper
from instrument.config import NoiseConfig
from instrument.fabrication import fabricate
from instrument.hardware import protocol as P
from instrument.hardware.backend import HardwareGripper
from instrument.hardware.emulator import ControllerEmulator, EmulatorThread
from instrument.hardware.identify import check_version, identify
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.readout import INTEGRATING, ReadoutConventions
from instrument.simulator import SimulatedGripper


@pytest.mark.parametrize("readout", ["integrating", "instantaneous"])
def test_the_host_reads_the_devices_readout_conventions(readout):
    sim = SimulatedGripper(KelvinVoigt(0.01, 0.001), readout=readout)
    with EmulatorThread(ControllerEmulator(sim)) as running:
        host, port = running.address
        assert identify(host, port).version == P.PROTOCOL_VERSION  # 1.3 brought SYST:READ?
        assert tuple(int(x) for x in P.PROTOCOL_VERSION.split(".")) >= (1, 3)
        gripper = HardwareGripper(host, port)
        try:
            assert gripper.info.readout == ReadoutConventions(readout)
        finally:
            gripper.close()


def test_a_version_1_1_device_is_still_driven_with_its_documented_readout():
    assert check_version(("1.1",)) == "1.1"
    with pytest.raises(P.ProtocolError, match="1.1 or a later 1.x"):
        check_version(("1.0",))


@pytest.mark.parametrize("fields, why", [(("averaged", "zero-order", "0"), "sampling"),
                                         (("integrating", "first-order", "0"), "hold"),
                                         (("integrating", "zero-order", "-1"), "latency"),
                                         (("integrating",), "3")])
def test_a_bad_readout_reply_is_a_protocol_error(fields, why):
    with pytest.raises(P.ProtocolError, match=why):
        P.readout_from_fields(fields)
    assert P.readout_from_fields(P.readout_to_fields(INTEGRATING)) == INTEGRATING


def test_the_emulator_of_a_fabricated_device_reports_the_drawing_and_calibrates_to_the_truth():
    fab = fabricate(6)
    gripper = emulated_gripper(DEFAULT_GRIPPER, KelvinVoigt(0.0, 0.0), rate_hz=10_000.0,
                               noise=NoiseConfig(1e-6), rng=np.random.default_rng(1),
                               device_seed=6)
    with EmulatorThread(ControllerEmulator(gripper, speed=100.0)) as running:
        host, port = running.address
        assert identify(host, port).params == DEFAULT_GRIPPER  # SYST:PAR?: the drawing
        hw = HardwareGripper(host, port)
        try:
            cal = run_calibration(hw)  # over TCP, as on the real box
        finally:
            hw.close()
    assert cal.hinge_stiffness / fab.true.hinge_stiffness == pytest.approx(1, abs=3e-3)
    assert abs(cal.hinge_stiffness / DEFAULT_GRIPPER.hinge_stiffness - 1) > 0.05
