"""The profile contract and the profile commands: validation errors name the field, never a traceback."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from author.cli import main
from physics.errors import ProfileError
from profiles import library_names, parse_profile, resolve_profile


def test_every_library_profile_validates_from_the_cli(capsys):
    assert main(["validate", *library_names()]) == 0
    out = capsys.readouterr().out
    assert out.count("valid (") == len(library_names()) >= 9


def test_validate_names_each_bad_field_and_exits_2(tmp_path, capsys):
    bad = resolve_profile("fwd-midsize").to_dict()
    bad["parameters"]["linkage.ratio"] = 99
    bad["parameters"]["sync.cone_mu"] = "high"
    bad["colour"] = "red"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().out
    assert "parameters.linkage.ratio: value 99 is outside [3, 10]" in out
    assert "parameters.sync.cone_mu: expected a number" in out
    assert "colour: unknown field" in out


@pytest.mark.parametrize("argv, message", [
    (["simulate", "no-such-profile"], "no such file and no library profile"),
    (["simulate", "fwd-midsize", "--set", "linkage.ratoi=6"], "did you mean linkage.ratio"),
    (["simulate", "fwd-midsize", "--set", "linkage.ratio"], "expected NAME=VALUE"),
    (["simulate", "fwd-midsize", "--shift", "1-9"], "is not a shift"),
    (["simulate", "fwd-midsize", "--maneuver", "position:/nonexistent.csv"], "no such file"),
    (["params", "fwd-midsize", "--set", "sync.tip_shape=round"], "is not one of pointed, flat, rounded"),
])  # fmt: skip
def test_user_errors_are_one_line_and_non_zero(capsys, argv, message):
    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("error: ") for line in err)
    assert message in err[0]
    assert "Traceback" not in "\n".join(err)


def test_new_writes_a_full_profile_that_validates_and_diff_lists_the_change(tmp_path, capsys):
    out = tmp_path / "my-feel.json"
    assert main(["new", "physical", "--from", "fwd-midsize", "-o", str(out), "--name", "My feel"]) == 0
    mine = resolve_profile(str(out))
    assert mine.id == "my-feel" and mine.content_hash == resolve_profile("fwd-midsize").content_hash
    assert main(["new", "physical", "--from", "fwd-midsize", "-o", str(out)]) != 0  # no overwrite
    assert main(["new", "behavioural", "--from", "fwd-midsize", "-o", str(tmp_path / "x.json")]) != 0
    capsys.readouterr()
    assert main(["diff", "fwd-midsize", "cable-shifter", "--no-metrics", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["parameters"]}
    assert rows["linkage.stiffness"]["a"] == 4.0e5 and rows["linkage.stiffness"]["unit"] == "N/m"


_BASE = resolve_profile("fwd-midsize").to_dict()
_json = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                     max_leaves=12)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(section=st.sampled_from(["gate", "parameters", "operating", "limits", None]),
       key=st.sampled_from([*(_BASE["parameters"]), "gate.layout", "limits.max_force", "operating.shift_speed",
                            "shift", "junk"]),
       value=_json)  # fmt: skip
def test_mutated_profiles_only_ever_raise_profile_error(section, key, value):
    data = json.loads(json.dumps(_BASE))
    if section is None:
        data[key] = value
    else:
        data.setdefault(section, {})[key] = value
    try:
        parse_profile(json.dumps(data, allow_nan=True))
    except ProfileError as e:
        assert e.problems and all(p.field for p in e.problems)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300) | st.text(max_size=300))
def test_random_bytes_only_ever_raise_profile_error(blob):
    with pytest.raises(ProfileError):
        parse_profile(blob)
