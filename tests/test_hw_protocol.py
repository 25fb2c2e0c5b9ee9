"""The controller's line protocol: grammar, round trips, strict rejection, fuzzing."""

from __future__ import annotations

import base64
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from instrument.device import TRACE_FIELDS, SampleBlock
from instrument.hardware import protocol as P
from instrument.hardware.protocol import ProtocolError
from instrument.params import DEFAULT_GRIPPER, CombDrive, GripperParams, OperatingLimits

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
RATE = 10_000.0


def _valid_args(spec: P.CommandSpec):
    """A strategy of valid argument tuples for one command."""
    parts = []
    for param in spec.params:
        if param.kind == "name":
            parts.append(st.sampled_from(param.choices))
        elif param.kind == "int":
            parts.append(st.integers(int(param.low), int(min(param.high, 2**53))))
        elif param.kind == "string":  # printable ASCII, quotes and commas included
            parts.append(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E),
                                 max_size=100))
        else:
            parts.append(st.floats(param.low, param.high, allow_nan=False, allow_infinity=False))
    return st.tuples(*parts)


def _block(n: int, start: int = 0, rng=None, trip=None) -> SampleBlock:
    rng = rng or np.random.default_rng(0)
    t = (start + np.arange(n)) / RATE
    return SampleBlock(t, rng.normal(-6e-3, 1e-6, n), rng.normal(-4e-4, 1e-6, n),
                       rng.uniform(-2e-9, 0, n), rng.uniform(0, 30, n), np.zeros(n), trip=trip)


# ---- commands ----------------------------------------------------------------------------
@pytest.mark.parametrize("spec", P.COMMANDS, ids=lambda s: s.header)
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_every_command_round_trips_through_its_line(spec, data):
    args = data.draw(_valid_args(spec))
    line = P.format_command(spec.header, *args)
    cmd = P.parse_command(line + "\n")
    assert cmd.header == spec.header
    assert cmd.args == tuple(args)  # floats are sent with repr: bit-exact
    assert P.parse_command(cmd.line()) == cmd


def test_long_short_and_any_case_headers_are_the_same_command():
    forms = ["SYSTem:ERRor?", "SYST:ERR?", "syst:err?", "System:Error?", "SYSTEM:ERR?"]
    assert {P.parse_command(f).header for f in forms} == {"SYST:ERR?"}
    assert P.parse_command("EMU:FAULT drop").args == ("drop",)  # long form of FAULt
    assert P.parse_command("drive:torque -2e-9, 1e-10 ,5,0\r\n").args == (-2e-9, 1e-10, 5.0, 0.0)


@pytest.mark.parametrize(
    ("line", "code"),
    [
        ("", -102),
        ("   ", -102),
        ("SYST:FOO?", -113),
        ("DRIV:TORQ? 1,2,3,4", -113),  # a command sent as a query
        ("*IDN", -113),  # a query sent as a command
        ("DRIV::TORQ 0,0,0,0", -102),
        ("DRIV:TORQ -2e-9,0,5", -109),
        ("DRIV:TORQ -2e-9,,5,0", -109),
        ("DRIV:TORQ -2e-9,0,5,0,7", -108),
        ("*RST 1", -108),
        ("DRIV:TORQ nan,0,5,0", -104),
        ("DRIV:TORQ inf,0,5,0", -104),
        ("DRIV:TORQ 0x10,0,5,0", -104),
        ("DRIV:TORQ 1e999,0,5,0", -222),
        ("DRIV:TORQ -1,0,5,0", -222),  # a torque far beyond the comb drive
        ("DRIV:REG -2,0,5,0", -222),
        ("DRIV:TORQ -2e-9,0,-5,0", -222),
        ("DATA? 0", -222),
        ("DATA? 10001", -222),
        ("DATA? 1.5", -104),
        ("DATA? 10,-1", -104),
        ("EMU:FAUL meltdown", -224),
        ('EMU:FAUL "drop', -102),
        ("REG:GAIN -1,0,0", -222),
        ("DRIV:OFF\x00", -101),
        ("DRIV:OFF\tx", -101),
        ("\x1b[2J*IDN?", -101),
        ("*IDN?" + " " * 300, -363),
    ],
)
def test_malformed_hostile_and_out_of_range_lines_are_rejected_with_their_code(line, code):
    with pytest.raises(ProtocolError) as err:
        P.parse_command(line)
    assert err.value.code == code
    assert err.value.code in P.ERRORS


def test_binary_and_non_ascii_bytes_are_rejected():
    for raw in (b"*IDN?\xff\n", "DRIV:OFF é".encode(), b"\x00" * 10, bytes(range(256))[:200]):
        with pytest.raises(ProtocolError) as err:
            P.parse_command(raw)
        assert err.value.code in (-101, -363)
    with pytest.raises(ProtocolError):
        P.parse_command("DRIV:OFF é")


def test_format_command_refuses_what_the_device_would_reject():
    with pytest.raises(ProtocolError):
        P.format_command("DRIV:TORQ", -1.0, 0.0, 5.0, 0.0)
    with pytest.raises(ValueError):
        P.format_number(math.nan)


# ---- replies -----------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=30),
                min_size=1, max_size=5),
       st.integers(-999, 999))
def test_quoted_strings_and_errors_round_trip(texts, code):
    reply = P.parse_reply(P.format_ok(*(P.quote(t) for t in texts)))
    assert reply.ok and [reply.string(i) for i in range(len(texts))] == texts
    err = P.parse_reply(P.format_error(code, texts[0]) + "\n")
    assert not err.ok and err.code == code and err.message == texts[0]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=6))
def test_numbers_in_replies_are_bit_exact(values):
    assert P.parse_reply(P.format_ok(*values)).numbers(len(values)) == tuple(values)


@pytest.mark.parametrize("line", [
    "OKAY", "ok", "ERR", "ERR 12", 'ERR x,"y"', 'ERR 1,"unterminated', 'ERR 1,"a"b"',
    "OK \x00", "WHAT", "OK " + "1," * 10,
])
def test_malformed_replies_are_rejected(line):
    try:
        reply = P.parse_reply(line)
    except ProtocolError:
        return
    with pytest.raises(ProtocolError):  # then its fields must fail to read as numbers
        reply.numbers(1)


def test_a_reply_longer_than_the_limit_is_rejected():
    with pytest.raises(ProtocolError) as err:
        P.parse_reply("OK " + "1" * 100, limit=50)
    assert err.value.code == -363


# ---- sample blocks -----------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, 1, 7, P.MAX_BLOCK_SAMPLES])
def test_sample_blocks_round_trip_bit_exact(n):
    block = _block(n, start=123_456, trip="jaw-angle limit" if n == 7 else None)
    line = P.encode_block(123_456, block)
    assert len(line) < P.MAX_REPLY_LINE
    start, back = P.decode_block(P.parse_reply(line), rate_hz=RATE, start=123_456)
    assert start == 123_456 and back.trip == block.trip
    for name in TRACE_FIELDS:
        assert np.array_equal(getattr(back, name), getattr(block, name))


def test_every_single_character_change_of_a_block_is_detected():
    line = P.encode_block(10, _block(3, start=10), 7, "DRIV:TORQ from connection 1")
    payload_at = line.index(",", line.index('"') + 1) + 1  # the payload and the drive fields
    rng = np.random.default_rng(1)
    for i in rng.choice(np.arange(payload_at, len(line)), 40, replace=False):
        for repl in "AB/+=":
            if line[i] == repl:
                continue
            bad = line[:i] + repl + line[i + 1:]
            with pytest.raises(ProtocolError):
                P.decode_block(P.parse_reply(bad), rate_hz=RATE, start=10)


def _with_fields(line: str, **changes) -> str:
    fields = P.parse_reply(line).fields
    names = ["start", "count", "crc", "trip", "payload", "drive", "event"]
    new = [changes.get(n, f) for n, f in zip(names, fields, strict=True)]
    return P.format_ok(*new)


def test_inconsistent_blocks_are_rejected():
    good = P.encode_block(100, _block(5, start=100))
    cases = [
        _with_fields(good, count="6"),  # count does not match the payload
        _with_fields(good, start="101"),  # not where the host asked
        _with_fields(good, crc="zz"),
        _with_fields(good, payload="!!!!"),
        _with_fields(good, trip="unquoted"),
        _with_fields(good, drive="1"),  # the checksum covers the drive number
        _with_fields(good, drive="x"),
        _with_fields(good, event='"DRIV:OFF from connection 9"'),  # ... and the event
        P.encode_block(100, _block(5, start=200)),  # time stamps do not match the indices
    ]
    for line in cases:
        with pytest.raises(ProtocolError):
            P.decode_block(P.parse_reply(line), rate_hz=RATE, start=100)
    with pytest.raises(ProtocolError):  # more samples than asked for
        P.decode_block(P.parse_reply(good), rate_hz=RATE, start=100, max_count=4)


@pytest.mark.parametrize("channel, value", [("theta4", np.nan), ("theta2", 3.0),
                                            ("v2", 1e6), ("tau2", np.inf)])
def test_blocks_with_implausible_values_are_rejected(channel, value):
    block = _block(4)
    values = {n: getattr(block, n).copy() for n in TRACE_FIELDS}
    values[channel][2] = value
    line = P.encode_block(0, SampleBlock(*values.values()))
    with pytest.raises(ProtocolError) as err:
        P.decode_block(P.parse_reply(line), rate_hz=RATE, start=0)
    assert err.value.code == -222


# ---- parameters --------------------------------------------------------------------------
def test_gripper_parameters_round_trip_through_fields():
    assert P.params_from_fields(P.params_to_fields(DEFAULT_GRIPPER)) == DEFAULT_GRIPPER
    other = GripperParams(damping=None, comb=CombDrive(fingers=60), limits=OperatingLimits(80.0))
    back = P.params_from_fields(P.parse_reply(P.format_ok(*P.params_to_fields(other))).fields)
    assert back == other and back.comb.fingers == 60 and back.damping is None


@pytest.mark.parametrize("fields", [["nosuch=1"], ["comb.nosuch=1"], ["jaw_length=abc"],
                                    ["jaw_length=-1"], ["=3"], ["jaw_length"]])
def test_bad_parameter_fields_are_rejected(fields):
    with pytest.raises(ProtocolError):
        P.params_from_fields(fields)


# ---- fuzzing -----------------------------------------------------------------------------
@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_arbitrary_bytes_never_raise_anything_but_protocol_error(raw):
    for parse in (P.parse_command, P.parse_reply):
        try:
            parse(raw)
        except ProtocolError:
            pass
    try:
        P.decode_block(P.parse_reply(raw), rate_hz=RATE)
    except ProtocolError:
        pass


_ALPHABET = st.sampled_from(list("0123456789.,+-eE:?* \"'=/AZazDRIVTORQDATAOKERR") +
                            ["\x00", "\xff", "\n", "nan", "inf", "DRIV:TORQ ", "DATA? ",
                             "OK ", "ERR "])


@settings(max_examples=1500, deadline=None)
@given(st.lists(_ALPHABET, max_size=60).map("".join))
def test_fuzz_protocol_like_lines_parse_or_raise_protocol_error(text):
    try:
        cmd = P.parse_command(text)
    except ProtocolError:
        pass
    else:  # whatever parses is inside the ranges of its command
        spec = next(s for s in P.COMMANDS if s.header == cmd.header)
        for param, value in zip(spec.params, cmd.args, strict=False):
            if param.kind != "name":
                assert param.low <= value <= param.high
    try:
        reply = P.parse_reply(text)
        reply.numbers()
        P.decode_block(reply, rate_hz=RATE)
    except ProtocolError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2000), st.integers(0, 200), st.binary(min_size=1, max_size=8))
def test_fuzz_damaged_data_blocks_are_refused(start, position, junk):
    line = P.encode_block(start, _block(8, start=start))
    i = 3 + position % (len(line) - 3)
    damaged = line[:i] + base64.b64encode(junk).decode()[: len(junk)] + line[i + len(junk):]
    if damaged == line:
        return
    with pytest.raises(ProtocolError):
        P.decode_block(P.parse_reply(damaged), rate_hz=RATE, start=start)


# ---- documentation -----------------------------------------------------------------------
def test_the_documentation_describes_every_command_and_error_code_and_the_version():
    text = DOC.read_text()
    assert f"version {P.PROTOCOL_VERSION}" in text.lower()
    for spec in P.COMMANDS:
        assert f"`{spec.mnemonic}" in text, spec.mnemonic
    for code in P.ERRORS:
        assert re.search(rf"\|\s*{code}\s*\|", text), code
