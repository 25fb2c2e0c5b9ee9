"""Block E: inverse maps from |W21|, |H| and the phases to c."""

import math

import numpy as np
import pytest

from instrument.equilibrium import equilibrium_for_torque
from instrument.inversion import (
    damping_from_magnitude,
    damping_from_phase,
    invert_damping,
    response,
)
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

G = DEFAULT_GRIPPER
KS = [1e-3, 1e-2, 1e-1, 1.0]
CS = [1e-4, 1e-3, 1e-2, 1e-1]
OMEGA = 20.0


def _op(k):
    return equilibrium_for_torque(G, KelvinVoigt(k, 0.0), -2e-9)  # steady state is c-free


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
@pytest.mark.parametrize("quantity", ["w21", "h"])
def test_magnitude_inversion_noise_free(k, c, quantity):
    op = _op(k)
    m = abs(complex(response(G, op, k, OMEGA, c, quantity)))
    inv = damping_from_magnitude(G, op, k, OMEGA, m, quantity=quantity)
    assert inv.branch == "unique" and inv.monotone
    assert abs(inv.value / c - 1) < 1e-6


@pytest.mark.parametrize("k", KS)
@pytest.mark.parametrize("c", CS)
@pytest.mark.parametrize("quantity", ["w21", "h"])
def test_phase_inversion_noise_free_with_side_information(k, c, quantity):
    op = _op(k)
    phase = float(np.angle(response(G, op, k, OMEGA, c, quantity)))
    inv = damping_from_phase(G, op, k, OMEGA, phase, quantity=quantity, hint=c * 1.05)
    assert not inv.monotone and len(inv.extrema) == 1
    assert any(abs(x / c - 1) < 1e-6 for x in inv.candidates)
    # Every case resolves to the true c on the right side of the phase peak: with two
    # candidates the side information picks it, with one (k = 1, c = 1e-4: the partner
    # lies outside the bracket) it is the only one.
    assert abs(inv.value / c - 1) < 1e-6
    assert inv.branch == ("low-c" if c < inv.extrema[0] else "high-c")
    expected_candidates = 1 if (k, c) == (1.0, 1e-4) else 2
    assert len(inv.candidates) == expected_candidates, inv.candidates
    assert ("picked" in inv.note) == (expected_candidates == 2), inv.note


def test_far_side_of_the_phase_peak_is_ambiguous_without_side_information():
    k, c = 1e-2, 1e-2
    op = _op(k)
    phase = float(np.angle(response(G, op, k, OMEGA, c, "h")))
    inv = damping_from_phase(G, op, k, OMEGA, phase)
    peak = inv.extrema[0]
    assert c > peak  # this case sits on the high-c side of the peak
    assert inv.value is None and inv.branch == "ambiguous"
    assert len(inv.candidates) == 2 and inv.branches == ("low-c", "high-c")
    low, high = inv.candidates
    assert low < peak < high and abs(high / c - 1) < 1e-6
    # both candidates reproduce the phase, and the peak is a maximum of the phase
    for x in inv.candidates:
        assert float(np.angle(response(G, op, k, OMEGA, x, "h"))) == pytest.approx(phase, abs=1e-12)
    ph_peak = float(np.angle(response(G, op, k, OMEGA, peak, "h")))
    assert ph_peak > float(np.angle(response(G, op, k, OMEGA, peak * 1.1, "h")))
    assert ph_peak > float(np.angle(response(G, op, k, OMEGA, peak / 1.1, "h")))
    # side information picks the far branch, and says so
    picked = damping_from_phase(G, op, k, OMEGA, phase, hint=2 * c)
    assert picked.branch == "high-c" and abs(picked.value / c - 1) < 1e-6


def test_side_information_that_does_not_separate_stays_ambiguous():
    k, c = 1e-2, 1e-2
    op = _op(k)
    phase = float(np.angle(response(G, op, k, OMEGA, c, "h")))
    low, high = damping_from_phase(G, op, k, OMEGA, phase).candidates
    middle = math.sqrt(low * high)
    assert damping_from_phase(G, op, k, OMEGA, phase, hint=middle).branch == "ambiguous"
    wide = damping_from_phase(G, op, k, OMEGA, phase, hint=high, hint_std=high)
    assert wide.branch == "ambiguous" and wide.value is None
    narrow = damping_from_phase(G, op, k, OMEGA, phase, hint=high, hint_std=0.01 * high)
    assert narrow.branch == "high-c" and narrow.value == pytest.approx(high)


def test_value_outside_the_curve_gives_none():
    k = 1e-2
    op = _op(k)
    too_big = 2 * abs(complex(response(G, op, k, OMEGA, 10.0, "w21")))
    inv = damping_from_magnitude(G, op, k, OMEGA, too_big)
    assert inv.value is None and inv.branch == "none" and inv.candidates == ()
    assert "outside" in inv.note
    inv = damping_from_phase(G, op, k, OMEGA, 1.5)  # above the phase peak
    assert inv.branch == "none"


def test_single_candidate_on_the_phase_curve_is_labelled():
    k = 1e-2
    op = _op(k)
    lo_edge = float(np.angle(response(G, op, k, OMEGA, 1e-6, "h")))
    hi_edge = float(np.angle(response(G, op, k, OMEGA, 10.0, "h")))
    # a phase between the two edge values has one candidate only, on the side whose edge is lower
    target = 0.5 * (lo_edge + hi_edge)
    inv = damping_from_phase(G, op, k, OMEGA, target)
    assert len(inv.candidates) == 1
    assert inv.branch == ("low-c" if lo_edge < hi_edge else "high-c")
    assert inv.value == inv.candidates[0]


def test_bad_input_is_refused():
    op = _op(1e-2)
    with pytest.raises(ValueError, match="k and omega"):
        invert_damping(G, op, -1.0, OMEGA, 1.0)
    with pytest.raises(ValueError, match="finite"):
        invert_damping(G, op, 1e-2, OMEGA, math.nan)
    with pytest.raises(ValueError, match="bracket"):
        invert_damping(G, op, 1e-2, OMEGA, 1.0, bracket=(1.0, 0.1))
    with pytest.raises(ValueError, match="quantity"):
        invert_damping(G, op, 1e-2, OMEGA, 1.0, quantity="w12")
    with pytest.raises(ValueError, match="observable"):
        invert_damping(G, op, 1e-2, OMEGA, 1.0, observable="real")


def test_the_pieces_of_a_curve_are_shared_by_its_inversions_and_split_it_at_its_extrema():
    """The value-free part of an inversion is computed once per (grip, k, omega) and the
    pieces it gives are monotone, their edges at the slope's sign changes of the grid."""
    from instrument import inversion

    op = _op(1e-2)
    args = (G, op, 1e-2, OMEGA, "h", "phase", inversion.C_BRACKET)
    inversion._pieces.cache_clear()
    of_c, edges, extrema = inversion._pieces(*args)
    assert inversion._pieces(*args)[1] is edges  # the second inversion reuses the first's
    assert len(extrema) == 1 and edges == (math.log10(1e-6), *extrema, math.log10(10.0))
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        phase = np.angle(of_c(np.logspace(a, b, 200)))
        slope = np.diff(phase)
        assert np.all(slope >= -1e-12) or np.all(slope <= 1e-12)  # monotone within a piece


def test_the_inversions_scalar_response_is_the_arrays_to_round_off():
    """The root finders' W21(c) and H(c) on Python complex numbers (``DampingAffine.at``, a
    float c) against the DampingAffine arrays at 200 c over the bracket, for three k and three frequencies: within
    1e-14 of |z| (and within 1e-11 of inversion.response, the full model: the c-affine form's
    own round-off where |W21| is large)."""
    from instrument.inversion import response, response_in_c

    cs = np.logspace(-7, 1, 200)
    for k in (1e-3, 1e-2, 1.0):
        op = _op(k)
        for w in (3.0, 31.0, 300.0):
            affine = response_in_c(G, op, k, [w])
            for quantity, arrays in (("w21", affine.w21(cs)), ("h", affine.theta_ratio(cs))):
                one = affine.at(0)
                f = one.w21 if quantity == "w21" else one.theta_ratio
                got = np.array([f(float(c)) for c in cs])
                assert type(f(1e-3)) is complex  # Python's arithmetic, not numpy's
                ref = arrays.ravel()
                assert np.max(np.abs(got - ref) / np.abs(ref)) <= 1e-14
                full = response(G, op, k, w, cs, quantity)
                assert np.max(np.abs(got - full) / np.abs(full)) <= 1e-11
