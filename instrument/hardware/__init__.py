"""The hardware path: the controller box's line protocol, the hardware-backed gripper that
speaks it, and an emulator of the box for testing that path end to end without the device.
"""

from .backend import HardwareGripper
from .identify import DeviceIdentity, identify
from .protocol import PROTOCOL_VERSION, ProtocolError

__all__ = ["HardwareGripper", "DeviceIdentity", "identify", "ProtocolError", "PROTOCOL_VERSION"]
