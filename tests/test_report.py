"""posesplat.report.Report: report.json's layout, read back strictly."""

import json

import pytest

from posesplat.report import SCHEMA_VERSION, Report


def test_round_trip_keeps_every_field_and_the_order():
    r = Report(iterations=5, images=[{"image_id": 1, "rotation_deg": 0.1}], final_ba=None,
               time_s={"train": 1.5}, workers=2)
    d = json.loads(r.to_json())
    assert list(d)[:3] == ["schema_version", "images", "cameras"] and d["schema_version"] == SCHEMA_VERSION
    assert d["final_ba"] is None and "against_reference" not in d  # null where the file has null, absent where absent
    assert Report.from_dict(d) == r
    r.against_reference = {"reference": "ref", "before": {}, "after": {}}
    assert json.loads(r.to_json())["against_reference"]["reference"] == "ref"


def test_reads_by_key_as_the_dict_it_replaces():
    r = Report(iterations=7)
    assert r["iterations"] == 7 and r.get("against_reference", "absent") == "absent"
    assert dict(r) == r.to_dict() and len(r) == len(r.to_dict())
    with pytest.raises(KeyError):
        r["_OMITTED_WHEN_NONE"]


def test_refuses_unknown_keys_and_other_versions():
    with pytest.raises(ValueError, match="did you mean 'time_s'"):
        Report.from_dict({"time": {}})
    with pytest.raises(ValueError, match="schema version 99"):
        Report.from_dict({"schema_version": 99})
