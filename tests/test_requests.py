"""Command payload validation: every bad input is named precisely; good input parses."""

from __future__ import annotations

import json

import pytest
from oetdm.daemon.requests import (
    VERBS,
    ConfigRequest,
    HarvestRequest,
    Limits,
    RequestError,
    StatusRequest,
    SwapRequest,
    decode_payload,
    parse_command,
)


def test_good_payloads_parse_to_dataclasses():
    assert parse_command("swap", b"") == SwapRequest()
    assert parse_command("swap", None) == SwapRequest()
    assert parse_command("swap", '{"robots": 4, "seed": 7, "speed_um_s": 65}') == SwapRequest(
        robots=4, seed=7, speed_um_s=65.0
    )
    h = parse_command("harvest", json.dumps({"depots": [[100, 200.5]], "targets": [3, 1]}))
    assert h == HarvestRequest(depots=((100.0, 200.5),), targets=(3, 1))
    h = parse_command("harvest", json.dumps({"depots": [[100, 200.5]], "near": [[10, 20], [30.5, 40]]}))
    assert h == HarvestRequest(depots=((100.0, 200.5),), near=((10.0, 20.0), (30.5, 40.0)))
    c = parse_command("config", b'{"set": {"speed_um_s": 40, "closed_loop": true}}')
    assert c == ConfigRequest(set={"speed_um_s": 40.0, "closed_loop": True}) and c.mutating
    assert not parse_command("config", b"{}").mutating
    assert not parse_command("status", b"{}").mutating and isinstance(parse_command("status", b""), StatusRequest)
    for verb in VERBS:
        if verb != "harvest":
            assert parse_command(verb, b"{}").verb == verb


@pytest.mark.parametrize(
    "verb, payload, message",
    [
        ("fly", b"{}", r"verb: unknown command 'fly' \(expected: swap, harvest"),
        ("swap", b"not json", "payload: expected a JSON object, got invalid JSON"),
        ("swap", b"[1, 2]", "payload: expected a JSON object, got array"),
        ("swap", b'"swap"', "payload: expected a JSON object, got string"),
        ("swap", b"42", "payload: expected a JSON object, got int"),
        ("swap", b"\xff\xfe\x00", "payload: expected a JSON object, got invalid JSON"),
        ("swap", b'{"robots": "3"}', r"robots: expected an integer in \[1, 16\], got string '3'"),
        ("swap", b'{"robots": true}', "robots: expected an integer .* got boolean True"),
        ("swap", b'{"robots": 2.5}', "robots: expected an integer .* got float 2.5"),
        ("swap", b'{"robots": 99}', r"robots: expected an integer in \[1, 16\], got 99"),
        ("swap", b'{"robots": 0}', r"robots: expected an integer in \[1, 16\], got 0"),
        ("swap", b'{"seed": -1}', "seed: expected an integer"),
        ("swap", b'{"speed_um_s": 1000}', r"speed_um_s: expected a number in \(0, 100.0\], got 1000"),
        ("swap", b'{"speed_um_s": 0}', r"speed_um_s: expected a number in \(0, 100.0\], got 0"),
        ("swap", b'{"speed_um_s": NaN}', "NaN is not valid JSON"),
        ("swap", b'{"speed_um_s": Infinity}', "Infinity is not valid JSON"),
        ("swap", b'{"speed_um_s": 1e400}', "speed_um_s: expected a finite number"),
        ("swap", b'{"robot": 3}', r"swap: unknown field 'robot' \(expected: robots, seed, speed_um_s\)"),
        ("pause", b'{"now": true}', r"pause: unknown field 'now' \(expected: no fields\)"),
        ("harvest", b"{}", "depots: expected a non-empty array of \\[x, y\\] µm, got null"),
        ("harvest", b'{"depots": []}', "depots: .* got array \\(empty\\)"),
        ("harvest", b'{"depots": [[1, 2], [3]]}', r"depots\[1\]: expected \[x, y\] in µm, got array \[3\]"),
        ("harvest", b'{"depots": [[1, "y"]]}', r"depots\[0\]\[1\]: expected a number, got string 'y'"),
        ("harvest", b'{"depots": {"a": 1}}', "depots: expected a non-empty array .* got object"),
        ("harvest", b'{"depots": [[1, 2]], "targets": 3}', "targets: expected an array of target ids, got int"),
        ("harvest", b'{"depots": [[1, 2]], "targets": [1, -2]}', r"targets\[1\]: expected an integer"),
        ("harvest", b'{"depots": [[1, 2]], "targets": [1, 1]}', "targets: expected distinct ids"),
        ("harvest", b'{"depots": [[1, 2]], "near": []}', r"near: expected a non-empty array .* \(empty\)"),
        ("harvest", b'{"depots": [[1, 2]], "near": [[1]]}', r"near\[0\]: expected \[x, y\] in µm"),
        ("harvest", b'{"depots": [[1, 2]], "near": [[1, 2]], "targets": [0]}', "targets and near: give one"),
        ("config", b'{"set": 5}', "set: expected an object of key: value, got int"),
        ("config", b'{"set": {"max_speed": 5}}', r"set: unknown key 'max_speed' \(expected: "),
        ("config", b'{"set": {"speed_um_s": 500}}', r"set.speed_um_s: expected a number in \[1.0, 100.0\], got 500"),
        ("config", b'{"set": {"closed_loop": 1}}', "set.closed_loop: expected a boolean, got int"),
        ("abort", b'{"reason": 5}', "reason: expected a string"),
    ],
)
def test_bad_payloads_say_what_is_wrong(verb, payload, message):
    with pytest.raises(RequestError, match=message):
        parse_command(verb, payload)


def test_size_limit_and_nesting():
    huge = b'{"robots": 1, "pad": "' + b"x" * 70_000 + b'"}'
    with pytest.raises(RequestError, match=r"payload: expected at most 65536 bytes, got 700\d\d"):
        parse_command("swap", huge)
    with pytest.raises(RequestError, match="payload: expected at most 100 bytes"):
        decode_payload(b"{}" + b" " * 200, Limits(max_payload_bytes=100))
    with pytest.raises(RequestError, match="payload"):
        parse_command("swap", b"[" * 60_000)
    with pytest.raises(RequestError, match="4300 digits"):
        parse_command("swap", b'{"robots": ' + b"9" * 5000 + b"}")


def test_limits_come_from_the_rig():
    limits = Limits(max_speed_um_s=65.0, max_robots=5, area_um=(0, 0, 3000, 3000))
    assert parse_command("swap", b'{"robots": 5, "speed_um_s": 65}', limits).robots == 5
    with pytest.raises(RequestError, match=r"\[1, 5\], got 6"):
        parse_command("swap", b'{"robots": 6}', limits)
    with pytest.raises(RequestError, match=r"depots\[0\]: expected a point inside \[0, 0, 3000, 3000\]"):
        parse_command("harvest", b'{"depots": [[3500, 10]]}', limits)
    with pytest.raises(RequestError, match=r"set.speed_um_s: expected a number in \[1.0, 65.0\]"):
        parse_command("config", b'{"set": {"speed_um_s": 70}}', limits)
