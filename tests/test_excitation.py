"""Multisine design: common fundamental, whole periods, crest factor, limits."""

import math

import numpy as np
import pytest

from instrument.config import ConfigError, ExcitationConfig, GripConfig, ProtocolConfig
from instrument.excitation import (
    LINE_HARMONICS,
    Multisine,
    common_fundamental,
    design_multisine,
    schroeder_phases,
    spread_lines,
)


@pytest.mark.parametrize(("omegas", "fundamental", "harmonics"), [
    ((2.0, 5.0, 10.0, 20.0), 1.0, (2, 5, 10, 20)),
    ((3.0, 30.0, 300.0), 3.0, (1, 10, 100)),
    ((31.2, 78.0, 171.6, 358.8), 15.6, (2, 5, 11, 23)),
    ((7.5,), 7.5, (1,)),
])
def test_common_fundamental(omegas, fundamental, harmonics):
    w0, n = common_fundamental(omegas)
    assert w0 == pytest.approx(fundamental, rel=1e-12)
    assert n == harmonics


@pytest.mark.parametrize("omegas", [(1.0, math.sqrt(2)), (1.0, 250.0), (2.0, 2.0), (1.0, -3.0)])
def test_lines_off_a_common_fundamental_are_refused(omegas):
    with pytest.raises(ValueError):
        common_fundamental(omegas)


def test_every_line_is_whole_over_the_fundamental_period():
    m = design_multisine((31.2, 78.0, 171.6, 358.8), 1e-9)
    for w in m.omegas:
        assert (w * m.period / (2 * math.pi)) == pytest.approx(round(w * m.period / (2 * math.pi)),
                                                               abs=1e-9)
    # Over one fundamental period the lines are orthogonal: the mean of each product vanishes.
    t = np.arange(8192) * m.period / 8192
    for i, (wi, _, pi) in enumerate(m.lines):
        for wj, _, pj in m.lines[i + 1:]:
            assert abs(np.mean(np.sin(wi * t + pi) * np.sin(wj * t + pj))) < 1e-12


def test_the_sum_peaks_at_the_amplitude_asked_for_with_a_low_crest_factor():
    omegas = (2.0, 5.0, 10.0, 20.0)
    m = design_multisine(omegas, 4e-10)
    u = m(np.arange(200_000) * m.period / 200_000)
    assert np.max(np.abs(u)) == pytest.approx(4e-10, rel=1e-4)
    assert m.rms() == pytest.approx(np.sqrt(np.mean(u**2)), rel=1e-6)
    # Lower than Schroeder's phases alone and than cosines in phase (sqrt(2 * 4) = 2.83).
    schroeder = Multisine(m.fundamental, m.harmonics, m.amplitudes, schroeder_phases(m.amplitudes))
    zero = Multisine(m.fundamental, m.harmonics, m.amplitudes, (math.pi / 2,) * 4)  # cosines
    assert m.crest_factor() <= schroeder.crest_factor() + 1e-12
    assert m.crest_factor() < 0.8 * zero.crest_factor()
    assert m.crest_factor() < 2.3
    # Sixteen consecutive harmonics: Schroeder's phases reach about 1.6 (in phase: 5.7).
    assert design_multisine(tuple(float(n) for n in range(1, 17)), 1.0).crest_factor() < 1.7


def test_weights_set_the_lines_relative_amplitudes():
    m = design_multisine((10.0, 20.0, 40.0), 1.0, weights=(1.0, 2.0, 4.0))
    a = np.array(m.amplitudes)
    np.testing.assert_allclose(a / a[0], [1, 2, 4], rtol=1e-12)
    assert m.peak() == pytest.approx(1.0, rel=1e-9)


def test_adaptive_lines_are_on_a_common_fundamental_inside_the_range():
    for best in (2.0, 31.0, 500.0):
        lines = spread_lines(best, 1.0, 600.0)
        w0, n = common_fundamental(lines)
        assert n == LINE_HARMONICS
        assert 1.0 - 1e-9 <= min(lines) and max(lines) <= 600.0 + 1e-9


def _multisine(**kw):
    return ProtocolConfig(excitation=ExcitationConfig(waveform="multisine", **kw))


def test_config_refuses_lines_off_a_common_fundamental_naming_the_field():
    with pytest.raises(ConfigError) as err:
        _multisine(frequencies=(1.0, math.sqrt(2))).validate()
    assert err.value.loc == ("excitation", "frequencies")
    assert "common fundamental" in str(err.value)
    _multisine(frequencies=(2.0, 5.0, 10.0)).validate()  # on a fundamental of 1 rad/s
    # The stepped sine takes any frequencies.
    ProtocolConfig(excitation=ExcitationConfig(frequencies=(1.0, math.sqrt(2)))).validate()


def test_config_refuses_a_multisine_beyond_the_voltage_limit_or_reversing_the_torque():
    # The default comb drive reaches K_T v_max^2 = 4.8e-8 N m; a grip at -4.5e-8 N m leaves
    # no room for a peak of 0.2 |tau2|.
    big = ProtocolConfig(grip=GripConfig(tau2=-4.5e-8),
                         excitation=ExcitationConfig(waveform="multisine"))
    with pytest.raises(ConfigError) as err:
        big.validate()
    assert err.value.loc == ("excitation", "amplitude")
    assert "voltage limit" in str(err.value)
    with pytest.raises(ConfigError) as err:
        _multisine(amplitude=1.0).validate()
    assert err.value.loc == ("excitation", "amplitude")
    with pytest.raises(ConfigError) as err:
        ProtocolConfig(excitation=ExcitationConfig(waveform="square")).validate()
    assert err.value.loc == ("excitation", "waveform")
