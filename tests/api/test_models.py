"""The API's run model is made from the run record: the same fields (less the private ones), types and docs."""

from __future__ import annotations

import dataclasses

from racelab.api.models import RUN_PRIVATE, RunPublic
from racelab.runs import Run


def test_the_run_model_is_the_run_record_without_its_private_fields():
    record = [f.name for f in dataclasses.fields(Run)]
    assert set(RUN_PRIVATE) <= set(record)
    assert list(RunPublic.model_fields) == [n for n in record if n not in RUN_PRIVATE] + ["children"]
    for f in dataclasses.fields(Run):
        if f.name not in RUN_PRIVATE:
            field = RunPublic.model_fields[f.name]
            assert field.description == f.metadata["description"] and field.description
            assert field.is_required() == (f.default is dataclasses.MISSING)


def test_the_schema_says_what_each_field_holds():
    schema = RunPublic.model_json_schema()
    assert all(prop.get("description") for prop in schema["properties"].values())
    assert schema["properties"]["created_at"]["format"] == "date-time"
    assert "run_dir" not in schema["properties"] and "owner" not in schema["properties"]
