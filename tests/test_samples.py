"""Sample models: K*(omega) against independent references, relaxation, validation, realisation."""

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import gamma

from instrument import params
from instrument.equilibrium import equilibrium_for_torque
from instrument.linearization import coefficients
from instrument.samples import (
    DEFAULT_BAND,
    MAX_ARMS,
    MODELS,
    FractionalKelvinVoigt,
    GeneralizedMaxwell,
    KelvinVoigt,
    Maxwell,
    PowerLaw,
    Zener,
    make_sample,
    parse_sample,
    realisation_error,
    sample_from_dict,
    springpot_prony,
)

OMEGA = np.logspace(-2, 4, 25)

EXPONENTIAL = [
    Maxwell(0.01, 1e-3),
    Zener(0.008, 0.012, 6e-4),
    GeneralizedMaxwell(0.005, 0.0, [{"k": 0.02, "c": 2e-4}, (0.01, 1e-1)]),
]
ALL = [KelvinVoigt(0.01, 1e-3), *EXPONENTIAL, GeneralizedMaxwell(0.0, 1e-5, [(0.01, 1e-3)]),
       FractionalKelvinVoigt(0.01, 1e-3, 0.3), PowerLaw(0.01, 0.2, 10.0)]


def _fourier(model, w):
    """K*(w) = G(inf) + i w int_0^inf (G(t) - G(inf)) exp(-i w t) dt, by QAWF quadrature."""
    g_inf = model.equilibrium_stiffness or 0.0
    re = quad(lambda t: float(model.relaxation(t)) - g_inf, 0, np.inf, weight="cos", wvar=w)[0]
    im = quad(lambda t: float(model.relaxation(t)) - g_inf, 0, np.inf, weight="sin", wvar=w)[0]
    return g_inf + 1j * w * (re - 1j * im)


def test_kelvin_voigt_is_the_paper_sample():
    kv = KelvinVoigt(0.01, 1e-3)
    assert isinstance(kv, params.KelvinVoigt)
    np.testing.assert_allclose(kv.complex_stiffness(OMEGA), 0.01 + 1j * OMEGA * 1e-3, rtol=1e-15)
    np.testing.assert_array_equal(kv.storage(OMEGA), 0.01)
    op = equilibrium_for_torque(params.DEFAULT_GRIPPER, kv, -2e-9)
    old = params.KelvinVoigt(0.01, 1e-3)
    assert coefficients(params.DEFAULT_GRIPPER, kv, op) == coefficients(
        params.DEFAULT_GRIPPER, old, op)


@pytest.mark.parametrize("model", EXPONENTIAL, ids=lambda m: m.name)
@pytest.mark.parametrize("w", [0.3, 7.0, 120.0])
def test_exponential_models_complex_stiffness_is_the_fourier_transform_of_relaxation(model, w):
    expected = _fourier(model, w)
    got = complex(model.complex_stiffness(w))
    assert abs(got - expected) < 1e-7 * abs(expected)


def test_closed_forms_independently():
    w = OMEGA
    m = Maxwell(0.01, 1e-3)
    tau = 0.1
    np.testing.assert_allclose(m.storage(w), 0.01 * (w * tau) ** 2 / (1 + (w * tau) ** 2), rtol=1e-12)
    np.testing.assert_allclose(m.loss(w), 0.01 * w * tau / (1 + (w * tau) ** 2), rtol=1e-12)
    z = Zener(0.008, 0.012, 6e-4)
    assert z.storage(1e-9) == pytest.approx(0.008, rel=1e-9)
    assert z.storage(1e9) == pytest.approx(0.020, rel=1e-9)
    assert np.argmax(z.loss(np.logspace(0, 3, 3001))) == pytest.approx(
        3000 * math.log10(1 / 0.05) / 3, abs=2)  # loss peak at omega = 1/tau1 = 20 rad/s
    f = FractionalKelvinVoigt(0.01, 1e-3, 0.3)
    np.testing.assert_allclose(f.storage(w), 0.01 + 1e-3 * w**0.3 * math.cos(0.15 * math.pi),
                               rtol=1e-12)
    np.testing.assert_allclose(f.loss(w), 1e-3 * w**0.3 * math.sin(0.15 * math.pi), rtol=1e-12)
    p = PowerLaw(0.01, 0.2, 10.0)
    np.testing.assert_allclose(np.abs(p.complex_stiffness(w)), 0.01 * (w / 10.0) ** 0.2, rtol=1e-12)
    np.testing.assert_allclose(p.tan_delta(w), math.tan(0.1 * math.pi), rtol=1e-12)


@pytest.mark.parametrize("model", [FractionalKelvinVoigt(0.002, 1e-3, 0.3), PowerLaw(0.01, 0.7, 3.0)],
                         ids=lambda m: m.name)
@pytest.mark.parametrize("s", [0.5, 20.0])
def test_springpot_relaxation_is_the_inverse_laplace_transform(model, s):
    # s L[G](s) = K*(omega) continued to omega = -i s: k + c_alpha s^alpha
    g_inf = model.equilibrium_stiffness or 0.0
    c_alpha = model.c_alpha
    integral = quad(lambda t: (float(model.relaxation(t)) - g_inf) * math.exp(-s * t), 0, np.inf,
                    limit=200)[0]
    assert g_inf + s * integral == pytest.approx(g_inf + c_alpha * s**model.alpha, rel=1e-6)
    assert float(model.relaxation(2.0)) - g_inf == pytest.approx(
        c_alpha * 2.0 ** (-model.alpha) / gamma(1 - model.alpha), rel=1e-12)


def test_equilibrium_stiffness_and_fluids():
    assert KelvinVoigt(0.01, 0).equilibrium_stiffness == 0.01
    assert Zener(0.008, 0.012, 6e-4).equilibrium_stiffness == 0.008
    assert Maxwell(0.01, 1e-3).equilibrium_stiffness is None
    assert PowerLaw(0.01, 0.2).equilibrium_stiffness is None
    assert GeneralizedMaxwell(0.0, 0.0, [(0.01, 1e-3)]).equilibrium_stiffness is None
    assert FractionalKelvinVoigt(0.0, 1e-3, 0.5).equilibrium_stiffness is None
    for m in ALL:
        t_long = 1e40  # the springpots relax as t^-alpha
        g = float(m.relaxation(t_long))
        assert g == pytest.approx(m.equilibrium_stiffness or 0.0, abs=1e-3 * 0.01)


@pytest.mark.parametrize("model", ALL[:5], ids=lambda m: m.name)
def test_exact_realisations(model):
    r = model.realisation()
    assert r.exact and r.magnitude_error == 0.0 and r.phase_error == 0.0
    np.testing.assert_allclose(r.complex_stiffness(OMEGA), model.complex_stiffness(OMEGA),
                               rtol=1e-13)
    t = np.logspace(-5, 2, 15)
    np.testing.assert_allclose(r.relaxation(t), model.relaxation(t), rtol=1e-13)
    assert r.equilibrium_stiffness == model.equilibrium_stiffness or (
        r.equilibrium_stiffness is None and not model.equilibrium_stiffness)


@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 0.98])
@pytest.mark.parametrize("band", [DEFAULT_BAND, (1.0, 1e3), (1e-3, 1e5)])
def test_springpot_prony_error_inside_band(alpha, band):
    model = PowerLaw(0.01, alpha, 1.0)
    r = model.realisation(band)
    assert not r.exact and r.k_inf == 0.0 and r.equilibrium_stiffness is None
    assert r.magnitude_error < 2e-3 and r.phase_error < 2e-3  # the target
    # three relaxation times a decade put it below the std of a measured K* point (docs/samples.md)
    assert r.magnitude_error < 1e-5 and r.phase_error < 1e-5
    # an independent check at random frequencies inside the band
    rng = np.random.default_rng(int(alpha * 100))
    w = 10 ** rng.uniform(math.log10(band[0]), math.log10(band[1]), 400)
    ratio = r.complex_stiffness(w) / model.complex_stiffness(w)
    assert np.max(np.abs(np.abs(ratio) - 1)) <= r.magnitude_error * 1.05 + 1e-9
    assert np.max(np.abs(np.angle(ratio))) <= r.phase_error * 1.05 + 1e-9
    assert all(k > 0 and c > 0 for k, c in r.arms) and r.c >= 0
    assert len(r.arms) <= 3 * math.log10(band[1] / band[0]) + 2 * 3 + 2


def test_fractional_kelvin_voigt_realisation_keeps_the_spring():
    m = FractionalKelvinVoigt(0.01, 1e-3, 0.4)
    r = m.realisation()
    assert r.k_inf == 0.01 and r.equilibrium_stiffness == 0.01
    assert r.magnitude_error < 2e-3 and r.phase_error < 2e-3
    assert realisation_error(m.complex_stiffness, r) == (r.magnitude_error, r.phase_error)


def test_prony_relaxation_follows_the_springpot_inside_the_band():
    m = PowerLaw(0.01, 0.3, 1.0)
    r = m.realisation((1e-2, 1e4))
    t = np.logspace(-3, 1, 20)  # 10/omega_high .. 0.1/omega_low
    np.testing.assert_allclose(r.relaxation(t), m.relaxation(t), rtol=0.02)


def test_springpot_prony_refuses_bad_input():
    with pytest.raises(ValueError, match="alpha"):
        springpot_prony(1.0, 1.0)
    with pytest.raises(ValueError, match="band"):
        springpot_prony(1.0, 0.5, (10.0, 1.0))


@pytest.mark.parametrize("model", ALL, ids=lambda m: m.name)
def test_registry_round_trip(model):
    assert MODELS[model.name] is type(model)
    again = sample_from_dict(model.to_dict())
    assert again == model
    np.testing.assert_array_equal(again.complex_stiffness(OMEGA), model.complex_stiffness(OMEGA))


def test_a_dict_without_model_is_kelvin_voigt():
    assert sample_from_dict({"k": 0.01, "c": 1e-3}) == KelvinVoigt(0.01, 1e-3)


@pytest.mark.parametrize("build, field", [
    (lambda: Maxwell(-1.0, 1e-3), "Maxwell.k"),
    (lambda: Maxwell(0.01, 0.0), "Maxwell.c"),
    (lambda: Zener(0.01, float("nan"), 1e-3), "Zener.k1"),
    (lambda: Zener(0.01, 0.01, True), "Zener.c1"),
    (lambda: FractionalKelvinVoigt(0.01, 1e-3, 1.0), "FractionalKelvinVoigt.alpha"),
    (lambda: FractionalKelvinVoigt(0.01, 1e-3, 0.0), "FractionalKelvinVoigt.alpha"),
    (lambda: FractionalKelvinVoigt(0.01, -1e-3, 0.5), "FractionalKelvinVoigt.c_alpha"),
    (lambda: PowerLaw(0.01, 0.2, 0.0), "PowerLaw.omega0"),
    (lambda: PowerLaw(0.01, -0.2), "PowerLaw.alpha"),
    (lambda: KelvinVoigt(-0.01, 0.0), "KelvinVoigt.k"),
    (lambda: GeneralizedMaxwell(0.01, 0.0, []), "GeneralizedMaxwell.arms"),
    (lambda: GeneralizedMaxwell(-0.01, 0.0, [(1, 1)]), "GeneralizedMaxwell.k_inf"),
    (lambda: GeneralizedMaxwell(0.01, 0.0, [(1, 1), {"k": 1, "c": -1}]),
     r"GeneralizedMaxwell.arms\[1\].c"),
    (lambda: GeneralizedMaxwell(0.01, 0.0, [{"k": 1}]), r"GeneralizedMaxwell.arms\[0\].c"),
    (lambda: GeneralizedMaxwell(0.01, 0.0, [(1, 1)] * (MAX_ARMS + 1)), "GeneralizedMaxwell.arms"),
    (lambda: make_sample("kelvin", k=1), "model"),
    (lambda: make_sample("zener", k_inf=1, k1=1), "zener.c1"),
    (lambda: make_sample("maxwell", k=1, c=1, q=2), "maxwell.q"),
    (lambda: parse_sample("power-law:k0=x,alpha=0.2"), "power-law.k0"),
])
def test_bad_parameters_are_named(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_parse_sample():
    assert parse_sample("zener:k_inf=0.008,k1=0.012,c1=6e-4") == Zener(0.008, 0.012, 6e-4)
    gm = parse_sample("generalized-maxwell:k_inf=0.01,arms=0.02/2e-4;0.01/1e-2")
    assert gm == GeneralizedMaxwell(0.01, 0.0, [(0.02, 2e-4), (0.01, 1e-2)])
    assert parse_sample("power-law:k0=0.01,alpha=0.2").omega0 == 1.0
