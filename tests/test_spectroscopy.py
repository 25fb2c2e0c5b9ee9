"""The result's spectrum and model fits (instrument/spectroscopy.py), end to end and in parts."""

import dataclasses
import math

import numpy as np
import pytest

from instrument.config import ExcitationConfig, ProtocolConfig
from instrument.equilibrium import equilibrium_for_torque
from instrument.measurement import run_measurement
from instrument.moduli import Prism
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt
from instrument.results import Estimate, MeasurementResult, ModelFitResult, Parameter, SpectrumPoint
from instrument.simulator import SimulatedGripper
from instrument.spectroscopy import (
    MIN_FIT_FREQUENCIES,
    flows,
    spectrum_points,
    with_model_fits,
)

K, C = 0.02, 2e-3
OMEGAS = (5.0, 20.0, 80.0, 320.0)


@pytest.fixture(scope="module")
def noise_free():
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=OMEGAS, periods=8))
    return run_measurement(SimulatedGripper(KelvinVoigt(K, C), noise=None), config)


def test_a_kelvin_voigt_sample_gives_k_plus_i_omega_c_at_every_frequency(noise_free):
    """Noise-free, the model-free K* of the nonlinear simulation is k + i omega c."""
    assert [p.omega for p in noise_free.spectrum] == list(OMEGAS)
    for p in noise_free.spectrum:
        assert p.storage == pytest.approx(K, rel=5e-3)
        assert p.loss == pytest.approx(p.omega * C, rel=5e-3)
        assert p.tan_delta == pytest.approx(p.omega * C / K, rel=1e-2)
        assert p.storage_modulus is None  # no geometry given


def test_kelvin_voigt_is_selected_with_its_parameters_back(noise_free):
    assert noise_free.selected_model == "kelvin-voigt"
    kv = next(m for m in noise_free.models if m.model == "kelvin-voigt")
    assert kv.selected and not kv.rejected
    assert kv.parameters["k"].value == pytest.approx(K, rel=5e-3)
    assert kv.parameters["c"].value == pytest.approx(C, rel=5e-3)
    assert kv.parameters["k"].unit == "N/m" and kv.parameters["c"].unit == "N s/m"
    assert sum(m.selected for m in noise_free.models) == 1
    assert "Kelvin" in noise_free.model_summary


def test_the_headline_k_and_c_are_those_of_the_direct_estimator(noise_free):
    """The spectrum is added beside k and c; it does not replace them."""
    assert noise_free.stiffness.value == pytest.approx(K, rel=1e-3)
    assert noise_free.damping.value == pytest.approx(C, rel=5e-3)
    assert noise_free.damping.method == "direct"


def _point(omega, storage, loss, std):
    return SpectrumPoint(omega, storage, loss, std, std, 0.0, loss / storage, 0.01)


def test_a_spectrum_rising_as_a_power_law_rejects_kelvin_voigt():
    """K* = k0 (i omega)^0.2 over two decades: Kelvin-Voigt is rejected, in words."""
    omega = np.geomspace(1, 100, 9)
    kstar = 0.01 * (1j * omega) ** 0.2
    rng = np.random.default_rng(3)
    std = 1e-3 * np.abs(kstar)
    pts = [_point(w, z.real + s * rng.standard_normal(), z.imag + s * rng.standard_normal(), s)
           for w, z, s in zip(omega, kstar, std, strict=True)]
    k = Estimate("stiffness", 0.01, 1e-4, "static")
    op = equilibrium_for_torque(DEFAULT_GRIPPER, KelvinVoigt(0.01, 0.0), -2e-9)
    result = with_model_fits(MeasurementResult(k, None, op, spectrum=pts))
    kv = next(m for m in result.models if m.model == "kelvin-voigt")
    assert kv.rejected and kv.p_value < 1e-6
    assert result.selected_model in ("power-law", "fractional-kelvin-voigt")
    assert "rejected" in result.model_summary


def test_too_few_frequencies_leave_the_result_without_fits(noise_free):
    one = dataclasses.replace(noise_free, spectrum=noise_free.spectrum[:MIN_FIT_FREQUENCIES - 1],
                              models=[], selected_model=None, model_summary="")
    assert with_model_fits(one) == one


def test_a_prism_geometry_gives_moduli_in_pascal():
    op = equilibrium_for_torque(DEFAULT_GRIPPER, KelvinVoigt(K, C), -2e-9)

    from instrument.demodulation import Demodulated
    from instrument.linearization import coefficients, theta_ratio

    @dataclasses.dataclass
    class Fake:  # what spectrum_points reads of FrequencyData
        omega: float
        h: complex
        h_cov: np.ndarray

        @property
        def phasors(self):  # the block's mean state is the grip's; a small orbit
            def lock_in(offset, phasor):
                return Demodulated(self.omega, offset, phasor, 0.0, 1e-12, np.eye(2) * 1e-16,
                                   10_000)
            return (lock_in(op.theta2, 1e-5 / self.h), lock_in(op.theta4, 1e-5 + 0j),
                    lock_in(op.tau2, 4e-10 + 0j))

    co = coefficients(DEFAULT_GRIPPER, KelvinVoigt(K, C), op)
    per = [Fake(w, complex(theta_ratio(co, w)), np.eye(2) * 1e-14) for w in OMEGAS]
    geometry = Prism(length=100e-6, area=(50e-6) ** 2)
    pts = spectrum_points(DEFAULT_GRIPPER, op, per, geometry=geometry)
    for p in pts:
        assert p.storage == pytest.approx(K, rel=1e-6)
        assert p.storage_modulus == pytest.approx(K * 100e-6 / (50e-6) ** 2, rel=1e-6)
        assert p.loss_modulus == pytest.approx(p.loss * 100e-6 / (50e-6) ** 2, rel=1e-6)
        assert p.storage_modulus_std > 0
    # a stepped sine's analysis after each frequency keeps the earlier points: the same
    # points as computed afresh, and a prefix whose frequencies do not match is not kept
    first = spectrum_points(DEFAULT_GRIPPER, op, per[:2], geometry=geometry)
    kept = spectrum_points(DEFAULT_GRIPPER, op, per, geometry=geometry, known=first)
    assert kept[:2] == first and kept == pts
    stale = [dataclasses.replace(first[0], storage=-1.0, omega=first[0].omega * 2)]
    assert spectrum_points(DEFAULT_GRIPPER, op, per, geometry=geometry, known=stale) == pts
    reused = [dataclasses.replace(p, storage=-1.0) for p in first]  # taken as given
    assert [p.storage for p in spectrum_points(DEFAULT_GRIPPER, op, per, geometry=geometry,
                                               known=reused)[:2]] == [-1.0, -1.0]


@pytest.mark.parametrize("name, sample", [
    ("maxwell", "maxwell:k=0.01,c=1e-3"),
    ("power-law", "power-law:k0=0.01,alpha=0.2"),
])
def test_a_fluid_completes_with_its_spectrum_and_no_equilibrium_stiffness(name, sample):
    """A Maxwell fluid and a power-law springpot: nothing trips, K* is right, k is not a number."""
    from instrument.config import GripConfig
    from instrument.samples import parse_sample

    truth = parse_sample(sample)
    config = ProtocolConfig(grip=GripConfig(timeout=8.0),
                            excitation=ExcitationConfig(frequencies=OMEGAS, periods=6))
    result = run_measurement(SimulatedGripper(truth, noise=None), config)
    for p in result.spectrum:
        exact = complex(truth.complex_stiffness(p.omega))
        assert abs(complex(p.storage, p.loss) - exact) <= 5e-3 * abs(exact)
    assert result.selected_model == name
    assert np.isnan(result.stiffness.value)
    assert "no equilibrium stiffness" in result.stiffness.note
    assert any(e.quantity == "stiffness" and e.method == "direct" for e in result.estimates)


# A short multisine protocol, with readout noise: what the creeping-grip tests run.
SHORT = ProtocolConfig(
    grip=dataclasses.replace(ProtocolConfig().grip, ramp_time=0.5, settle_window=0.3,
                             timeout=30.0),
    excitation=ExcitationConfig(waveform="multisine", frequencies=(10.0, 20.0, 40.0, 80.0),
                                periods=3, settle_periods=1, max_settle_periods=4),
    static_time=0.5)


class _Recording(SimulatedGripper):
    """The simulated gripper, with every drive command it was sent."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.drives = []

    def drive(self, command):
        self.drives.append(command)
        return super().drive(command)


def _run_short(sample, seed=3):
    from instrument.config import NoiseConfig
    from instrument.events import Status

    gripper = _Recording(sample, noise=NoiseConfig(1e-6), rng=np.random.default_rng(seed))
    messages = []
    result = run_measurement(gripper, SHORT, lambda e: isinstance(e, Status) and e.message
                             and messages.append(e.message))
    return result, gripper.drives, messages


def _assert_spectrum_within(result, truth, n_std=5.0):
    for p in result.spectrum:
        exact = complex(truth.complex_stiffness(p.omega))
        assert abs(p.storage - exact.real) < n_std * p.storage_std, p
        assert abs(p.loss - exact.imag) < n_std * p.loss_std, p


def _fit(model, **parameters):
    return ModelFitResult(model, {n: Parameter(v, s, "N/m") for n, (v, s) in parameters.items()},
                          1.0, 1, 0.3, 5.0, 6.0)


@pytest.mark.parametrize(("fit", "expected"), [
    (_fit("power-law", k0=(0.01, 1e-5), alpha=(0.2, 1e-4)), True),
    (_fit("maxwell", k=(0.01, 1e-5), c=(1e-3, 1e-6)), True),
    (_fit("kelvin-voigt", k=(0.01, 1e-5), c=(1e-3, 1e-6)), False),
    (_fit("zener", k_inf=(1e-3, 1e-5), k1=(0.01, 1e-5), c1=(1e-3, 1e-6)), False),
    (_fit("zener", k_inf=(1e-5, 1e-5), k1=(0.01, 1e-5), c1=(1e-3, 1e-6)), True),
    (_fit("generalized-maxwell", k_inf=(1e-14, math.nan), k1=(0.01, 1e-5)), True),
    (_fit("fractional-kelvin-voigt", k=(5.5e-5, 3.7e-5), c_alpha=(6.3e-3, 3e-5)), True),
    (_fit("fractional-kelvin-voigt", k=(1.2e-14, math.nan), c_alpha=(6.3e-3, 2e-6)), True),
    (_fit("fractional-kelvin-voigt", k=(1e-3, 4e-5), c_alpha=(6.3e-3, 3e-5)), False),
], ids=["power-law", "maxwell", "kelvin-voigt", "zener-spring", "zener-no-spring",
        "gm-spring-at-bound", "fkv-spring-unresolved", "fkv-spring-at-bound", "fkv-spring"])
def test_a_model_flows_when_its_equilibrium_spring_is_not_resolved_from_zero(fit, expected):
    """A fractional Kelvin-Voigt whose k is within 2 std of 0 (or at its bound) is a power law."""
    assert flows(fit) is expected


def test_a_creeping_grip_is_held_in_position_and_its_spectrum_measured_there():
    """A power-law springpot creeps under the held torque: jaw 2 is then held by the position
    drive, the multisine plays on theta2's reference, and K* is right (5 stds)."""
    from instrument.samples import PowerLaw

    truth = PowerLaw(0.01, 0.2, 10.0)
    result, drives, messages = _run_short(truth)
    assert any("holding jaw 2's position" in m for m in messages)
    first = next(i for i, d in enumerate(drives) if d.mode == "position")
    assert all(d.mode in ("position", "off") for d in drives[first:])
    excitation = next(d for d in drives[first:] if d.lines)
    assert excitation.offset == pytest.approx(result.operating_point.theta2)
    _assert_spectrum_within(result, truth)
    assert result.selected_model == "power-law"
    assert "no equilibrium stiffness" in result.stiffness.note


def test_a_relaxed_fluid_and_a_solid_keep_the_torque_drive():
    """A Maxwell fluid of 0.1 s has relaxed before the static block (nothing creeps any more:
    the torque drive stays, K* is right, the multisine waited out its transient at the hinges'
    time constant); a Kelvin-Voigt solid never sees the position drive."""
    from instrument.samples import Maxwell

    truth = Maxwell(0.01, 1e-3)
    result, drives, messages = _run_short(truth)
    assert not any("creeps" in m for m in messages)
    assert "position" not in {d.mode for d in drives}
    _assert_spectrum_within(result, truth)
    assert result.selected_model == "maxwell"
    _, drives, _ = _run_short(KelvinVoigt(K, C))
    assert "position" not in {d.mode for d in drives}


# One sample of every model, its features inside 3-300 rad/s (corners, exponents).
EVERY_MODEL = (
    "maxwell:k=0.01,c=1e-4",  # corner 1/tau = 100 rad/s
    "zener:k_inf=0.008,k1=0.012,c1=6e-4",  # corner 20 rad/s
    "generalized-maxwell:k_inf=0.005,c=0,arms=0.01/5e-5;0.01/2e-3",  # corners 200, 5 rad/s
    "fractional-kelvin-voigt:k=0.01,c_alpha=2e-3,alpha=0.4",
    "power-law:k0=0.01,alpha=0.2",
)


@pytest.mark.parametrize("spec", EVERY_MODEL)
def test_noise_free_every_model_is_measured_selected_and_its_parameters_come_back(spec):
    """Through the whole instrument without noise: K* within 0.5 % of the exact one at every
    frequency (the springpot's realisation included), the true model selected and not
    rejected (the model-error term and the 1e-5 floor cover what a noise-free run leaves), its
    parameters within 1 %. Kelvin-Voigt is the module's fixture above."""
    from instrument.config import GripConfig
    from instrument.samples import parse_sample

    truth = parse_sample(spec)
    omegas = (3.0, 10.0, 30.0, 100.0, 300.0)
    config = ProtocolConfig(grip=GripConfig(timeout=10.0),
                            excitation=ExcitationConfig(frequencies=omegas, periods=6))
    result = run_measurement(SimulatedGripper(truth, noise=None), config)
    assert [p.omega for p in result.spectrum] == list(omegas)
    for p in result.spectrum:
        exact = complex(truth.complex_stiffness(p.omega))
        assert abs(complex(p.storage, p.loss) - exact) <= 5e-3 * abs(exact)
    assert result.selected_model == truth.name, result.model_summary
    fit = next(m for m in result.models if m.model == truth.name)
    assert fit.selected and not fit.rejected
    for name, true in truth.values().items():
        if isinstance(true, float) and true > 0 and name in fit.parameters:
            assert fit.parameters[name].value == pytest.approx(true, rel=1e-2), name


def test_a_relaxed_fluid_s_numerically_zero_static_k_does_not_outweigh_its_spectrum():
    """A Maxwell fluid of 0.01 s has relaxed during the grip: noise-free its static k is
    1e-17 +- 4e-19 N/m. The static point's floor is on the scale of the spectrum's lowest
    point, so that zero does not reject every model (it did: p = 4e-196)."""
    from instrument.spectroscopy import STATIC_FLOOR_REL, measured_spectrum, static_point

    low = SpectrumPoint(omega=3.0, storage=9e-6, loss=3e-4, storage_std=3e-9, loss_std=3e-9,
                        storage_loss_cov=0.0, tan_delta=33.3, tan_delta_std=0.01)
    high = dataclasses.replace(low, omega=300.0, storage=9e-3, loss=3e-3)
    value, std = static_point(1.16e-17, 3.8e-19, [high, low])
    assert value == 1.16e-17
    assert std == pytest.approx(STATIC_FLOOR_REL * abs(complex(9e-6, 3e-4)), rel=1e-6)
    # a solid's static k sets its own floor where it is the larger
    assert static_point(0.02, 1e-9, [low])[1] == pytest.approx(math.hypot(1e-9, 2e-9))
    assert static_point(math.nan, 1.0, [low]) is None
    assert measured_spectrum([low], (1.16e-17, 3.8e-19)).static[1] == pytest.approx(std)
