"""The Cramér-Rao bound of the protocol."""

import numpy as np
import pytest

from instrument.config import ExcitationConfig, ProtocolConfig
from instrument.fisher import cramer_rao
from instrument.params import DEFAULT_GRIPPER, KelvinVoigt

SAMPLE = KelvinVoigt(0.01, 0.001)
CONFIG = ProtocolConfig(excitation=ExcitationConfig(frequencies=(5.0, 20.0), periods=10))


def test_bound_scales_with_the_noise_and_is_a_covariance():
    a = cramer_rao(DEFAULT_GRIPPER, SAMPLE, CONFIG, 1e-6)
    b = cramer_rao(DEFAULT_GRIPPER, SAMPLE, CONFIG, 2e-6)
    assert np.allclose(b, 4 * a, rtol=1e-6)
    assert np.allclose(a, a.T) and np.all(np.linalg.eigvalsh(a) > 0)


def test_knowing_the_torque_can_only_help_and_more_data_helps():
    unknown = cramer_rao(DEFAULT_GRIPPER, SAMPLE, CONFIG, 1e-6)
    known = cramer_rao(DEFAULT_GRIPPER, SAMPLE, CONFIG, 1e-6, torque_known=True)
    assert np.all(np.diag(known) <= np.diag(unknown) * (1 + 1e-9))
    longer = ProtocolConfig(excitation=ExcitationConfig(frequencies=(5.0, 20.0), periods=40))
    more = cramer_rao(DEFAULT_GRIPPER, SAMPLE, longer, 1e-6)
    assert np.all(np.diag(more) < np.diag(unknown))


def test_refuses_zero_noise():
    with pytest.raises(ValueError, match="noise_std"):
        cramer_rao(DEFAULT_GRIPPER, SAMPLE, CONFIG, 0.0)


def test_one_record_counts_its_means_once():
    # A line of vanishing amplitude in the same record as another adds no samples, hence
    # (nearly) no information; as a record of its own its means would add a second copy of
    # the operating point's information (optimistic for k).
    config = ProtocolConfig(excitation=ExcitationConfig(frequencies=(20.0,), periods=10))
    one = cramer_rao(DEFAULT_GRIPPER, SAMPLE, config, 1e-6)
    shared = cramer_rao(DEFAULT_GRIPPER, SAMPLE, config, 1e-6, frequencies=[20.0, 40.0],
                        periods=[10, 20], amplitudes=[2e-10, 2e-16], records=[0, 0])
    separate = cramer_rao(DEFAULT_GRIPPER, SAMPLE, config, 1e-6, frequencies=[20.0, 40.0],
                          periods=[10, 20], amplitudes=[2e-10, 2e-16])
    assert np.allclose(np.diag(shared), np.diag(one), rtol=1e-4)
    assert separate[0, 0] < 0.99 * shared[0, 0]
    alone = cramer_rao(DEFAULT_GRIPPER, SAMPLE, config, 1e-6, records=["a"])
    assert np.allclose(alone, one, rtol=1e-12)
    with pytest.raises(ValueError, match="records"):
        cramer_rao(DEFAULT_GRIPPER, SAMPLE, config, 1e-6, records=[0, 0])


def test_the_c_steps_share_the_centres_grip_point_and_change_nothing(monkeypatch):
    # c does not enter the statics (Eqs. 17-18): 5 equilibrium solves (the centre, k and tau0
    # steps) instead of 7, and the bound is the one of solving each step anew, to the bit.
    from instrument import fisher

    sample, config = KelvinVoigt(0.01, 1e-3), ProtocolConfig()
    kwargs = {"frequencies": [10.0, 20.0, 40.0], "periods": [20, 20, 20]}
    solves = []
    solve = fisher.equilibrium_for_torque
    monkeypatch.setattr(fisher, "equilibrium_for_torque",
                        lambda *a: solves.append(a) or solve(*a))
    shared = fisher.cramer_rao(DEFAULT_GRIPPER, sample, config, 1e-5, **kwargs)
    assert len(solves) == 5
    responses = fisher._responses
    monkeypatch.setattr(fisher, "_responses",
                        lambda params, k, c, tau0, omega, ops:
                        responses(params, k, c, tau0, omega, {}))
    anew = fisher.cramer_rao(DEFAULT_GRIPPER, sample, config, 1e-5, **kwargs)
    assert len(solves) == 5 + 7
    assert np.array_equal(shared, anew)
