"""``oetdm schema``: the published JSON Schemas accept good documents and refuse bad ones,
the same as the models that validate; the models report every problem at once, each with
its path, and refuse unknown fields.

jsonschema is not installed here, so :func:`validate` below is a small validator of the
draft 2020-12 keywords the schemas use; :func:`test_the_schemas_use_only_keywords_the_validator_knows`
keeps it honest (a keyword it does not know fails the test instead of being ignored).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from oetdm.daemon.cli import main
from oetdm.daemon.commands.schema import DRAFT
from oetdm.daemon.requests import RequestError, parse_command
from oetdm.daemon.scenario_file import parse_scenario
from oetdm.devices.config import RigConfigError, parse_rig_config
from oetdm.pipeline.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"

ASSERTIONS = {
    "type",
    "properties",
    "required",
    "additionalProperties",
    "items",
    "prefixItems",
    "minItems",
    "maxItems",
    "minimum",
    "maximum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "enum",
    "const",
    "anyOf",
    "$ref",
    "pattern",
    "minLength",
    "maxLength",
}
ANNOTATIONS = {"$schema", "$defs", "title", "description", "default"}
TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
}


def validate(doc: Any, node: dict, root: dict, at: str = "") -> list[str]:
    """Where ``doc`` breaks the schema ``node`` (of ``root``); [] when it conforms."""
    if "$ref" in node:
        return validate(doc, root["$defs"][node["$ref"].rsplit("/", 1)[-1]], root, at)
    if "anyOf" in node:
        if not any(validate(doc, option, root, at) == [] for option in node["anyOf"]):
            return [f"{at}: matches no option"]
        return []
    if "type" in node and not TYPES[node["type"]](doc):
        return [f"{at}: not {node['type']}"]
    out = []
    if "enum" in node and doc not in node["enum"]:
        out.append(f"{at}: not in enum")
    if "const" in node and doc != node["const"]:
        out.append(f"{at}: not the const")
    if TYPES["number"](doc):
        if not math.isfinite(doc):
            out.append(f"{at}: not a JSON number")
        for key, ok in (
            ("minimum", lambda b: doc >= b),
            ("maximum", lambda b: doc <= b),
            ("exclusiveMinimum", lambda b: doc > b),
            ("exclusiveMaximum", lambda b: doc < b),
        ):
            if key in node and not ok(node[key]):
                out.append(f"{at}: breaks {key}")
    if isinstance(doc, str):
        if "pattern" in node and not re.search(node["pattern"], doc):
            out.append(f"{at}: breaks pattern")
        if len(doc) < node.get("minLength", 0) or len(doc) > node.get("maxLength", math.inf):
            out.append(f"{at}: breaks length")
    if isinstance(doc, list):
        if len(doc) < node.get("minItems", 0) or len(doc) > node.get("maxItems", math.inf):
            out.append(f"{at}: breaks item count")
        prefix = node.get("prefixItems", [])
        for i, item in enumerate(doc):
            sub = prefix[i] if i < len(prefix) else node.get("items", {})
            out += validate(item, sub, root, f"{at}[{i}]") if sub is not False else [f"{at}[{i}]: extra item"]
    if isinstance(doc, dict):
        props = node.get("properties", {})
        out += [f"{at}.{k}: required" for k in node.get("required", []) if k not in doc]
        for k, v in doc.items():
            if k in props:
                out += validate(v, props[k], root, f"{at}.{k}")
            elif node.get("additionalProperties") is False:
                out.append(f"{at}.{k}: not allowed")
            elif isinstance(node.get("additionalProperties"), dict):
                out += validate(v, node["additionalProperties"], root, f"{at}.{k}")
    return out


def _keywords(node: Any, found: set[str]) -> set[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            found.add(key)
            if key in ("properties", "$defs"):
                for sub in value.values():
                    _keywords(sub, found)
            elif key not in ("default", "enum", "const"):
                _keywords(value, found)
    elif isinstance(node, list):
        for sub in node:
            _keywords(sub, found)
    return found


@pytest.fixture(scope="module")
def published(tmp_path_factory) -> dict[str, dict]:
    """What ``oetdm schema --out DIR`` writes, by file stem."""
    out = tmp_path_factory.mktemp("schemas")
    assert main(["schema", "--out", str(out)]) == 0
    docs = {p.name.removesuffix(".schema.json"): json.loads(p.read_text()) for p in out.glob("*.schema.json")}
    return docs


def test_every_schema_is_written_and_names_its_draft(published):
    verbs = {"swap", "harvest", "detect", "calibrate", "pause", "resume", "abort", "status", "config"}
    assert set(published) == {f"command.{v}" for v in verbs} | {"config", "scenario"}
    assert all(doc["$schema"] == DRAFT and doc["type"] == "object" for doc in published.values())


def test_the_schemas_use_only_keywords_the_validator_knows(published):
    for name, doc in published.items():
        unknown = _keywords(doc, set()) - ASSERTIONS - ANNOTATIONS
        assert not unknown, (name, unknown)


def test_stdout_holds_the_same_schemas(published, capsys):
    assert main(["schema", "config"]) == 0
    assert json.loads(capsys.readouterr().out) == published["config"]
    assert main(["schema", "commands"]) == 0
    commands = json.loads(capsys.readouterr().out)
    assert commands["harvest"] == published["command.harvest"]
    assert main(["schema"]) == 0
    everything = json.loads(capsys.readouterr().out)
    assert set(everything) == {"commands", "config", "scenario"} and everything["scenario"] == published["scenario"]


COMMANDS_GOOD = [
    ("swap", {}),
    ("swap", {"robots": 4, "seed": 7, "speed_um_s": 65}),
    ("harvest", {"depots": [[100, 200.5]], "targets": [3, 1]}),
    ("harvest", {"depots": [[100, 200.5]], "near": [[10, 20]], "speed_um_s": 40.5}),
    ("config", {"set": {"speed_um_s": 40, "closed_loop": True}}),
    ("abort", {"reason": "operator"}),
    ("pause", {}),
]
COMMANDS_BAD = [
    ("swap", {"robots": "3"}),
    ("swap", {"robots": 99}),
    ("swap", {"robots": True}),
    ("swap", {"speed_um_s": 0}),
    ("swap", {"robot": 3}),
    ("pause", {"now": True}),
    ("harvest", {}),
    ("harvest", {"depots": []}),
    ("harvest", {"depots": [[1, 2], [3]]}),
    ("harvest", {"depots": [[1, "y"]]}),
    ("harvest", {"depots": [[1, 2]], "targets": [1, -2]}),
    ("config", {"set": {"max_speed": 5}}),
    ("config", {"set": {"speed_um_s": 500}}),
    ("abort", {"reason": "x" * 201}),
]


@pytest.mark.parametrize("verb, payload", COMMANDS_GOOD)
def test_a_good_command_passes_both_the_schema_and_the_model(published, verb, payload):
    schema = published[f"command.{verb}"]
    assert validate(payload, schema, schema) == []
    assert parse_command(verb, json.dumps(payload)).verb == verb


@pytest.mark.parametrize("verb, payload", COMMANDS_BAD)
def test_a_bad_command_fails_both_the_schema_and_the_model(published, verb, payload):
    schema = published[f"command.{verb}"]
    assert validate(payload, schema, schema) != []
    with pytest.raises(RequestError):
        parse_command(verb, json.dumps(payload))


def _config_docs() -> list[dict]:
    return [tomllib.loads((ROOT / "deploy" / name).read_text()) for name in ("rig.sim.toml", "rig.example.toml")]


def test_the_packaged_configs_pass_the_config_schema(published):
    for doc in _config_docs():
        assert validate(doc, published["config"], published["config"]) == []
        parse_rig_config(doc, sim=True)


@pytest.mark.parametrize(
    "change",
    [
        lambda d: d["stage"].update(baud="9600"),
        lambda d: d["stage"].update(speed_percent=150),
        lambda d: d["stage"].update(travel_um=[0, 1, 2]),
        lambda d: d["camera"].update(exposure_ms=0),
        lambda d: d["camera"].update(exposur_ms=10),
        lambda d: d["rig"].update(gl="vulkan"),
        lambda d: d["rig"].update(name="a/b"),
        lambda d: d.update(cameras={}),
    ],
)
def test_a_bad_config_fails_both_the_schema_and_the_model(published, change):
    doc = _config_docs()[1]
    change(doc)
    assert validate(doc, published["config"], published["config"]) != []
    with pytest.raises(RigConfigError):
        parse_rig_config(doc, sim=True)


def _scenario() -> dict:
    return json.loads((DATA / "plan_example.json").read_text())


def test_the_example_scenario_passes_the_scenario_schema(published):
    doc = _scenario()
    assert validate(doc, published["scenario"], published["scenario"]) == []
    assert len(parse_scenario(doc, DATA).robots) == 3


@pytest.mark.parametrize(
    "change",
    [
        lambda d: d["map"].update(resolution_um=-1),
        lambda d: d.update(speed_um_s="65"),
        lambda d: d["robots"][0].update(start=[1, 2, 3]),
        lambda d: d["robots"][0].pop("radius"),
        lambda d: d["robots"][0].update(colour="red"),
        lambda d: d.update(robots=[]),
        lambda d: d["map"].update(disks=[[1, 2]]),
        lambda d: d.update(speed=3),
    ],
)
def test_a_bad_scenario_fails_both_the_schema_and_the_model(published, change):
    doc = _scenario()
    change(doc)
    assert validate(doc, published["scenario"], published["scenario"]) != []
    with pytest.raises(ScenarioError):
        parse_scenario(doc, DATA)


def test_every_command_problem_is_reported_at_once_with_its_path():
    payload = {"depots": [[1, "y"], [3]], "targets": [0, -1], "speed_um_s": 500, "colour": "red"}
    with pytest.raises(RequestError) as info:
        parse_command("harvest", json.dumps(payload))
    problems = info.value.problems
    assert len(problems) == 5, problems
    for where in ("depots[0][1]: ", "depots[1]: ", "targets[1]: ", "speed_um_s: ", "harvest: unknown field 'colour'"):
        assert sum(p.startswith(where) for p in problems) == 1, (where, problems)


def test_every_config_problem_is_reported_at_once_with_its_key():
    doc = {
        "rig": {"sim": True, "seed": -1, "gl": "vulkan"},
        "camera": {"binning": 0, "exposure": 3},
        "projector": {"pattern_shape": [800]},
        "stage": {"travel_um": [1.0, 0.0, 0.0, 1.0]},
    }
    with pytest.raises(RigConfigError) as info:
        parse_rig_config(doc)
    problems = info.value.problems
    keys = ("rig.seed", "rig.gl", "camera.binning", "camera.exposure", "projector.pattern_shape", "stage.travel_um")
    assert len(problems) == len(keys), problems
    assert all(any(k in p for p in problems) for k in keys), problems


def test_every_scenario_problem_is_reported_at_once_with_its_path():
    doc = _scenario()
    doc["map"]["resolution_um"] = 0
    doc["robots"][1]["start"] = [1, "y"]
    doc["robots"][2]["radius"] = -3
    doc["working_area"] = [10, 10, 5, 50]
    doc["note"] = "x"
    with pytest.raises(ScenarioError) as info:
        parse_scenario(doc, DATA)
    text = str(info.value)
    for where in ("map.resolution_um", "robots[1].start[1]", "robots[2].radius", "working_area", "'note'"):
        assert where in text, text
    assert len(text.splitlines()) == 1 + 5, text


@pytest.mark.parametrize(
    "verb, payload, needle",
    [
        ("config", {"set": {"speed_um_s": 40, "turbo": True}}, "set: unknown key 'turbo'"),
        ("swap", {"robots": 2, "seeds": 1}, "swap: unknown field 'seeds'"),
        ("status", {"verbose": True}, "status: unknown field 'verbose'"),
    ],
)
def test_extra_command_fields_are_refused(verb, payload, needle):
    with pytest.raises(RequestError, match=re.escape(needle)):
        parse_command(verb, json.dumps(payload))


def test_extra_config_and_scenario_fields_are_refused():
    with pytest.raises(RigConfigError, match=re.escape("unknown key projector.fullscren")):
        parse_rig_config({"rig": {"sim": True}, "projector": {"fullscren": False}})
    doc = _scenario()
    doc["map"]["origin"] = [0, 0]
    with pytest.raises(ScenarioError, match=re.escape("map: unknown field 'origin'")):
        parse_scenario(doc, DATA)


def test_the_config_models_document_the_settings_dataclasses():
    """The published defaults are the ones applied: every section model has the settings
    dataclass's fields (plus ``[field] enabled``) with the same defaults."""
    import dataclasses

    from oetdm.devices import config

    models = {
        "rig": config.RigSection,
        "camera": config.CameraSection,
        "projector": config.ProjectorSection,
        "stage": config.StageSection,
        "field": config.FieldSection,
        "harvest": config.HarvestSection,
    }
    for name, cls in config.SECTIONS.items():
        model = models[name]
        fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert set(model.model_fields) - {"enabled"} == set(fields), name
        for key, default in fields.items():
            documented = model.model_fields[key].default
            if default is dataclasses.MISSING:  # stage.url: required unless sim
                assert documented is None, (name, key)
            else:
                assert (list(default) if isinstance(default, tuple) else default) == documented, (name, key)
