"""Sample models, sweeps, geometry and fitted models over the REST API (in process)."""

import time

import pytest
from fastapi.testclient import TestClient

from instrument import moduli, samples
from server.main import create_app
from server.schemas.samples import SAMPLE_MODELS, untagged
from server.settings import Settings
from server.spec import SessionSpec

SAMPLE = {"k": 0.01, "c": 0.001}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(database=tmp_path_factory.mktemp("api") / "db.sqlite3",
                              viewer=False))
    with TestClient(app) as c:
        yield c


def _locs(response) -> list[str]:
    assert response.status_code == 422, response.text
    return [".".join(str(p) for p in e["loc"][1:]) for e in response.json()["detail"]]


@pytest.mark.parametrize(("body", "loc"), [
    ({"sample": {"model": "jelly", "k": 1}}, "sample.model"),
    ({"sample": {"model": "zener", "k_inf": 0.01, "k1": 0.02}}, "sample.c1"),
    ({"sample": {"model": "zener", "k_inf": 0.01, "k1": -0.02, "c1": 1e-3}}, "sample.k1"),
    ({"sample": {"model": "maxwell", "k": 0.01, "c": 0.0}}, "sample.c"),
    ({"sample": {"model": "fractional-kelvin-voigt", "k": 0.01, "c_alpha": 1e-3, "alpha": 1.0}},
     "sample.alpha"),
    ({"sample": {"model": "power-law", "k0": 0.01, "alpha": 0.0}}, "sample.alpha"),
    ({"sample": {"model": "generalized-maxwell", "k_inf": 0.01, "arms": []}}, "sample.arms"),
    ({"sample": {"model": "generalized-maxwell", "arms": [{"k": 0.01}]}}, "sample.arms.0.c"),
    ({"sample": {"model": "zener", "k_inf": 0.01, "k1": 0.02, "c1": 1e-3, "c": 1}}, "sample.c"),
    ({"sample": SAMPLE, "protocol": {"excitation": {"sweep": {"start": 50, "stop": 5}}}},
     "protocol.excitation.sweep"),
    ({"sample": SAMPLE, "protocol": {"excitation": {"sweep": {"start": 5, "stop": 9e4}}}},
     "protocol.excitation.sweep.stop"),
    ({"sample": SAMPLE, "protocol": {"excitation": {"sweep": {"start": 5, "stop": 50},
                                                    "frequencies": [5, 10]}}},
     "protocol.excitation"),
    ({"sample": SAMPLE, "geometry": {"kind": "prism", "length": 0, "area": 1e-8}},
     "geometry.length"),
    ({"sample": SAMPLE, "geometry": {"kind": "sphere", "radius": 1e-5, "poisson": 0.7}},
     "geometry.poisson"),
    ({"sample": SAMPLE, "models": ["kelvin-voigt", "jelly"]}, "models.1"),
])
def test_bad_samples_sweeps_and_geometries_are_422_naming_the_field(client, body, loc):
    assert loc in _locs(client.post("/api/sessions", json=body))


def test_every_sample_model_has_a_request_model_with_its_parameters():
    for name, cls in samples.MODELS.items():
        fields = SAMPLE_MODELS[name].model_fields
        assert {p.name for p in cls.parameters} <= set(fields)
        for p in cls.parameters:
            assert p.unit in fields[p.name].description


def test_the_union_tag_is_dropped_from_error_locations():
    assert untagged(["body", "sample", "zener", "k1"]) == ["body", "sample", "k1"]
    assert untagged(["body", "geometry", "prism", "area"]) == ["body", "geometry", "area"]
    assert untagged(["body", "protocol", "grip", "tau2"]) == ["body", "protocol", "grip", "tau2"]


def test_a_kelvin_voigt_request_without_a_model_is_stored_as_before(client):
    r = client.post("/api/sessions", json={"sample": SAMPLE, "seed": 2,
                                           "protocol": {"excitation": {"frequencies": [10.0]}}})
    assert r.status_code == 201, r.text
    assert r.json()["config"]["sample"] == {"model": "kelvin-voigt", "k": 0.01, "c": 0.001}
    client.post(f"/api/sessions/{r.json()['id']}/abort")


def test_every_model_and_geometry_round_trips_through_the_stored_config():
    for sample in (samples.Zener(0.01, 0.02, 1e-3), samples.PowerLaw(0.01, 0.2),
                   samples.GeneralizedMaxwell(0.01, 0.0, ({"k": 0.02, "c": 2e-4},)),
                   samples.FractionalKelvinVoigt(0.01, 1e-3, 0.3), samples.Maxwell(0.1, 1e-3)):
        from instrument.config import ProtocolConfig

        spec = SessionSpec(backend="simulated", protocol=ProtocolConfig(
            geometry=moduli.Sphere(2e-5, 0.45), fit_models=("zener", "maxwell")),
            sample=sample, noise=None, seed=3)
        back = SessionSpec.from_config(spec.to_config())
        assert back.sample == sample
        assert back.protocol.geometry == spec.protocol.geometry
        assert back.protocol.fit_models == ("zener", "maxwell")


def test_a_sweep_with_a_geometry_gives_moduli_and_only_the_models_asked(client):
    body = {"sample": SAMPLE, "seed": 4, "noise": None,
            "geometry": {"kind": "prism", "length": 1e-4, "area": 2.5e-9},
            "models": ["kelvin-voigt", "zener"],
            "protocol": {"excitation": {"sweep": {"start": 5, "stop": 500,
                                                  "points_per_decade": 1.5}, "periods": 6}}}
    r = client.post("/api/sessions", json=body)
    assert r.status_code == 201, r.text
    freqs = r.json()["config"]["protocol"]["excitation"]["frequencies"]
    assert freqs[0] == 5.0 and freqs[-1] == 500.0 and len(freqs) == 4
    sid = r.json()["id"]
    deadline = time.monotonic() + 300
    while (s := client.get(f"/api/sessions/{sid}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.3)
    assert s["status"] == "completed", s["error"]
    result = s["result"]
    assert [p["omega"] for p in result["spectrum"]] == freqs
    for p in result["spectrum"]:
        assert p["storage_modulus"] == pytest.approx(p["storage"] * 1e-4 / 2.5e-9, rel=1e-9)
    assert {m["model"] for m in result["models"]} == {"kelvin-voigt", "zener"}
    assert result["selected_model"] == "kelvin-voigt"


@pytest.mark.parametrize("sweep", [{"start": 1e-323, "stop": 10}, {"start": 1e-3, "stop": 1e5,
                                                                     "points_per_decade": 50}])
def test_an_extreme_sweep_is_a_422_not_a_crash(client, sweep):
    body = {"sample": SAMPLE, "protocol": {"excitation": {"sweep": sweep}}}
    assert any(loc.startswith("protocol.excitation.sweep")
               for loc in _locs(client.post("/api/sessions", json=body)))
