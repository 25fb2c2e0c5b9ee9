"""The result contract: one definition (instrument/results.py), and every copy checked against it.

The API's response models, the client's types and the page's field list are derived from or
checked against the dataclasses of :mod:`instrument.results`; these tests fail when one of
them lags behind.
"""

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest

from instrument import results
from instrument.params import DEFAULT_GRIPPER
from server.client import types as client_types
from server.main import create_app
from server.schemas import finite_or_none
from server.settings import Settings

WEB = Path(__file__).resolve().parents[1] / "web"
APP_JS = WEB / "app.js"
PAGE_SCRIPTS = (WEB / "app.js", WEB / "plots.js")

# The result's dataclasses and the names of the API models derived from them.
DERIVED = {
    results.MeasurementResult: "ResultPublic",
    results.Estimate: "EstimatePublic",
    results.BudgetEntry: "BudgetEntryPublic",
    results.FrequencyResult: "FrequencyPublic",
    results.Ratio: "RatioPublic",
    results.OperatingPoint: "OperatingPointPublic",
    results.SpectrumPoint: "SpectrumPointPublic",
    results.Parameter: "ParameterPublic",
    results.ModelFitResult: "ModelFitPublic",
    results.TargetOutcome: "TargetOutcomePublic",
}


@pytest.fixture(scope="module")
def schema(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("contract")))
    return app.openapi()["components"]["schemas"]


def _properties(schema, name):
    return schema[name]["properties"]


def _ref(prop):
    """The component a property refers to (directly, in a list, or nullable)."""
    for key in ("$ref",):
        if key in prop:
            return prop[key].rsplit("/", 1)[-1]
    nested = [prop[key] for key in ("items", "additionalProperties") if isinstance(prop.get(key), dict)]
    for sub in prop.get("anyOf", []) + nested:
        found = _ref(sub)
        if found:
            return found
    return None


@pytest.mark.parametrize("cls", list(DERIVED), ids=lambda c: c.__name__)
def test_the_api_models_have_exactly_the_fields_of_the_result_types(schema, cls):
    props = _properties(schema, DERIVED[cls])
    assert list(props) == [f.name for f in dataclasses.fields(cls)]
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        target = _ref(props[f.name])
        nested = [c for c in DERIVED if c.__name__ in str(hints[f.name])]
        if nested:  # a nested result type is its derived model, not a free dict
            assert target == DERIVED[nested[0]], f.name


def test_the_session_result_in_the_api_is_the_derived_result(schema):
    assert _ref(_properties(schema, "SessionPublic")["result"]) == "ResultPublic"


def test_estimate_quantities_and_units_come_from_one_table(schema):
    est = _properties(schema, "EstimatePublic")
    assert est["quantity"]["enum"] == list(results.UNITS)
    assert set(est["method"]["enum"]) == {"static", "direct", "amplitude", "phase"}
    assert results.Estimate("damping", 1.0, 0.1, "direct").unit == "N s/m"
    assert results.Estimate("stiffness", 1.0, 0.1, "static").unit == "N/m"
    with pytest.raises(ValueError, match="quantity"):
        results.Estimate("mass", 1.0, 0.1, "static")


def _a_result() -> results.MeasurementResult:
    k = results.Estimate("stiffness", 0.0101, 2e-6, "static", "a note")
    c = results.Estimate("damping", 1.02e-3, 3e-7, "direct")
    unresolved = results.Estimate("damping", math.nan, math.inf, "phase", "ambiguous branch")
    op = results.OperatingPoint(-1e-3, -2e-4, 0.011, -8e-6, -2e-9)
    fr = results.FrequencyResult(10.0, results.Ratio(2e5, 0.3, 10.0, 1e-4),
                                 results.Ratio(0.07, 0.4, 1e-5, 2e-4), 1.01e-3, None, "low-c",
                                 1.5e-5, 12)
    return results.MeasurementResult(k, c, op, [fr], [k, c, unresolved])


def test_the_client_reads_back_the_instruments_own_result_through_json():
    result = _a_result()
    wire = json.loads(json.dumps(finite_or_none(result.to_dict()), allow_nan=False))
    back = results.from_dict(results.MeasurementResult, wire)
    assert isinstance(back, results.MeasurementResult)
    assert back.stiffness == result.stiffness and back.damping == result.damping
    assert back.operating_point == result.operating_point
    assert back.per_frequency == result.per_frequency
    phase = back.estimates[2]
    assert math.isnan(phase.value) and phase.std == math.inf and phase.note == "ambiguous branch"
    assert client_types.Result is results.MeasurementResult  # no copy on the client side
    session = client_types.Session.from_json({"id": "x", "status": "completed", "result": wire})
    assert session.result == back or session.result.stiffness == result.stiffness


def test_the_api_validates_a_real_result_and_a_legacy_stored_one():
    from server.schemas import ResultPublic

    wire = finite_or_none(_a_result().to_dict())
    model = ResultPublic.model_validate(wire)
    assert model.estimates[2].value is None and model.stiffness.quantity == "stiffness"
    legacy = json.loads(json.dumps(wire))  # stored by 0.1.0: no quantity, "N*s/m"
    for est in [legacy["stiffness"], legacy["damping"], *legacy["estimates"]]:
        est.pop("quantity")
        est["unit"] = est["unit"].replace("N s/m", "N*s/m")
    old = ResultPublic.model_validate(legacy)
    assert old.damping.quantity == "damping" and old.stiffness.quantity == "stiffness"


def _page_result_fields() -> dict[str, list[str]]:
    text = APP_JS.read_text()
    block = re.search(r"const RESULT_FIELDS = (\{.*?\n  \});", text, re.S)
    assert block, "web/app.js declares RESULT_FIELDS"
    body = re.sub(r"(\w+):", r'"\1":', block.group(1))
    body = re.sub(r",\s*([}\]])", r"\1", body)
    return json.loads(body)


def test_the_pages_result_fields_exist_in_the_schema_and_are_read(schema):
    text = "\n".join(p.read_text() for p in PAGE_SCRIPTS)
    declared = _page_result_fields()
    assert {"ResultPublic", "EstimatePublic"} <= set(declared) <= set(DERIVED.values())
    for model, names in declared.items():
        props = _properties(schema, model)
        missing = [n for n in names if n not in props]
        assert not missing, f"web/app.js reads {model}.{missing}, which the API does not have"
        unread = [n for n in names if not re.search(rf"\.{n}\b|[\"']{n}[\"']", text)]
        assert not unread, f"web/app.js declares {model}.{unread} but never reads it"


def test_every_snake_case_field_the_page_reads_is_in_the_schema(schema):
    """A renamed result field cannot leave the page reading a name nobody sends."""
    known = {name for comp in schema.values() for name in comp.get("properties", {})}
    # Fields of the WebSocket messages (server/stream.py) that are not REST fields.
    known |= {"queue_position", "operating_point"}
    params = DEFAULT_GRIPPER.to_dict()  # /api/device's params, with their derived values
    known |= set(params) | set(params["derived"])
    text = "\n".join(p.read_text() for p in PAGE_SCRIPTS)
    read = set(re.findall(r"\.([a-z][a-z0-9]*_[a-z0-9_]+)\b", text))
    assert read, "the scan finds the page's field reads"
    assert read <= known, f"web/app.js reads fields no schema has: {sorted(read - known)}"
