"""The MCAP channels' JSON schemas: generated from the Structs, in the form Foxglove accepts."""

import json

import msgspec
import pytest

from rig import jsonschema
from rig.channels import BY_TITLE, CHANNELS
from rig.schemas import FOXGLOVE, ROOT


def walk(node, path="$"):
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from walk(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from walk(v, f"{path}[{i}]")


@pytest.mark.parametrize("title", sorted(BY_TITLE))
def test_schema_is_in_foxglove_form(title):
    schema = json.loads((ROOT / "schemas" / "json" / f"{title}.json").read_text())
    assert schema["type"] == "object" and schema["title"] == title
    for path, node in walk(schema):
        if isinstance(node, dict):
            assert "$ref" not in node and "$defs" not in node, path
            assert "anyOf" not in node and "oneOf" not in node and "prefixItems" not in node, path
            assert node.get("type") != "null", path
            if node.get("type") == "array":
                assert isinstance(node.get("items"), dict) and node["items"].get("type"), path
    # every field of the Struct is described
    fields = {f.encode_name for f in msgspec.structs.fields(BY_TITLE[title].struct)}
    assert fields == set(schema["properties"])


def test_flattening_handles_optionals_tuples_and_nested_structs():
    class Inner(msgspec.Struct):
        a: int

    class Outer(msgspec.Struct):
        pair: tuple[float, float]
        maybe: str | None
        inner: Inner
        items: list[Inner]

    s = jsonschema.foxglove_schema(Outer, "t")
    assert s["properties"]["pair"] == {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 2,
        "maxItems": 2,
    }
    assert s["properties"]["maybe"]["type"] == "string"
    assert s["properties"]["inner"]["properties"]["a"]["type"] == "integer"
    assert s["properties"]["items"]["items"]["properties"]["a"]["type"] == "integer"


def test_foxglove_well_known_schemas_are_vendored_under_their_exact_names():
    for name, path in FOXGLOVE.items():
        assert json.loads(path.read_text())["title"] == name


def test_foxglove_layout_plots_fields_that_exist():
    layout = json.loads((ROOT / "foxglove" / "rig-layout.json").read_text())
    topics = {c.topic: c.title for c in CHANNELS}
    n = 0
    for panel_id, cfg in layout["configById"].items():
        for p in cfg.get("paths", []):
            topic, _, field = p["value"].partition(".")
            name = field.split("[")[0]
            schema = json.loads((ROOT / "schemas" / "json" / f"{topics[topic]}.json").read_text())
            assert name in schema["properties"], (panel_id, p["value"])
            n += 1
    assert n >= 10
    for panel_id, cfg in layout["configById"].items():  # the keys Foxglove and Lichtblick read
        if panel_id.startswith("Plot!"):
            assert "title" not in cfg and cfg["foxglovePanelTitle"] == cfg["lichtblickPanelTitle"], panel_id
    panels = set(layout["configById"])
    assert {"3D!arm", "Plot!iter"} <= panels
    assert set(layout["configById"]["3D!arm"]["topics"]) == {"/arm/geometry", "/paths", "/tf"}
