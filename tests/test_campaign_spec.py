"""The campaign specification: every cell validated as a session request before anything runs."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from instrument.config import ConfigError
from server.campaigns.spec import CampaignCreate, plan_campaign, request_paths
from server.spec import SessionLimits, SessionSpec

BASE = {"sample": {"k": 0.01, "c": 0.001},
        "protocol": {"excitation": {"frequencies": [10, 20], "periods": 4}}}


def plan(body, **kw):
    return plan_campaign(CampaignCreate.model_validate(body), limits=SessionLimits(), **kw)


def refusal(body, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        plan(body, **kw)
    return info.value


def test_every_cell_is_a_session_config_with_the_axis_values():
    p = plan({"base": BASE, "seed": 5, "axes": [
        {"path": "sample.k", "values": [0.01, 0.1]},
        {"path": "noise.angle_std", "log": {"start": 1e-7, "stop": 1e-5, "num": 3}}]})
    assert len(p.cells) == 6 and p.seed == 5
    for cell in p.cells:
        spec = SessionSpec.from_config(cell["config"])
        assert spec.sample.k == cell["axes"]["sample.k"]
        assert spec.noise.angle_std == pytest.approx(cell["axes"]["noise.angle_std"])
        assert spec.protocol.excitation.frequencies == (10.0, 20.0)
        assert spec.backend == "simulated"
    # each cell has its own noise seed, reproducible from the campaign's seed
    seeds = [c["config"]["seed"] for c in p.cells]
    assert len(set(seeds)) == 6
    assert seeds == [c["config"]["seed"] for c in plan({"base": BASE, "seed": 5, "axes": [
        {"path": "sample.k", "values": [0.01, 0.1]},
        {"path": "noise.angle_std", "log": {"start": 1e-7, "stop": 1e-5, "num": 3}}]}).cells]


def test_a_seed_axis_sets_the_sessions_seeds():
    p = plan({"base": BASE, "axes": [{"path": "seed", "range": {"start": 3, "stop": 6}}]})
    assert [c["config"]["seed"] for c in p.cells] == [3, 4, 5]


def test_unknown_path_is_refused_naming_the_axis():
    err = refusal({"base": BASE, "axes": [{"path": "sample.k", "values": [0.1]},
                                          {"path": "sample.stiffness", "values": [0.1]}]})
    assert err.loc == ("axes", 1, "path")
    assert "sample.stiffness" in err.msg and "sample.k" in err.msg


def test_a_value_that_makes_an_invalid_session_is_named():
    err = refusal({"base": BASE, "axes": [{"path": "sample.k", "values": [0.01, 0.1]},
                                          {"path": "sample.c", "values": [0.001, -1.0]}]})
    assert err.loc == ("axes", 1, "values", 1)
    assert "sample.c = -1.0" in err.msg


def test_a_value_beyond_the_servers_bounds_is_named():
    err = refusal({"base": BASE, "axes": [
        {"path": "protocol.excitation.periods", "values": [4, 200_000]}]})
    assert err.loc == ("axes", 0, "values", 1)
    assert "periods" in err.msg
    err = refusal({"base": BASE, "axes": [
        {"path": "controller.rate_hz", "values": [10_000, 50_000]}]},)
    assert err.loc == ("axes", 0, "values", 1) and "rate_hz" in err.msg


def test_an_invalid_base_is_located_in_the_base():
    body = {"base": {**BASE, "protocol": {"excitation": {"frequencies": [10, 20],
                                                          "amplitude": 2.0}}},
            "axes": [{"path": "seed", "values": [1]}]}
    err = refusal(body)
    assert err.loc[0] == "base" and "amplitude" in ".".join(map(str, err.loc))


def test_more_cells_than_the_limit_are_refused_before_expanding():
    body = {"base": BASE, "axes": [{"path": "sample.k", "log": {"start": 1e-3, "stop": 1,
                                                                 "num": 100}},
                                   {"path": "seed", "range": {"stop": 101}}]}
    err = refusal(body, max_cells=10_000)
    assert err.loc == ("axes",) and "10100 cells" in err.msg and "10000" in err.msg
    lhs = refusal({"base": BASE, "design": "latin-hypercube", "samples": 50,
                   "axes": [{"path": "sample.k", "log": {"start": 1e-3, "stop": 1}}]},
                  max_cells=10)
    assert lhs.loc == ("samples",)


def test_a_hardware_base_is_refused():
    err = refusal({"base": {**BASE, "backend": "hardware"}, "axes": []})
    assert err.loc == ("base", "backend")


@pytest.mark.parametrize("axis, word", [
    ({"path": "sample.k"}, "exactly one"),
    ({"path": "sample.k", "values": [1], "log": {"start": 1, "stop": 2}}, "exactly one"),
    ({"path": "sample.k", "log": {"start": -1, "stop": 2}}, "> 0"),
    ({"path": "seed", "range": {"start": 5, "stop": 2}}, "stop"),
    ({"path": "noise.angle_std", "random": {"distribution": "loguniform", "low": 0,
                                            "high": 1}}, "low > 0"),
    ({"path": "sample k", "values": [1]}, "pattern"),
])
def test_malformed_axes_are_refused_by_the_model(axis, word):
    with pytest.raises(ValidationError) as info:
        CampaignCreate.model_validate({"base": BASE, "axes": [axis]})
    assert word in str(info.value)


def test_the_design_needs_its_samples():
    with pytest.raises(ValidationError, match="samples"):
        CampaignCreate.model_validate({"design": "latin-hypercube", "axes": []})
    with pytest.raises(ValidationError, match="appears twice"):
        CampaignCreate.model_validate({"axes": [{"path": "seed", "values": [1]},
                                                {"path": "seed", "values": [2]}]})


def test_request_paths_are_the_leaves_of_a_session_request():
    paths = request_paths()
    for path in ("sample.k", "sample.c", "noise.angle_std", "seed",
                 "protocol.excitation.periods", "controller.rate_hz"):
        assert path in paths
    assert "sample" not in paths and "protocol.excitation" not in paths
