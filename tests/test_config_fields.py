"""common/config's field metadata: `help` says what a field does, `why` (optional) why it is
so; `describe_config` prints the help, the docs' reference both."""

from __future__ import annotations

import dataclasses

from sguide.common.config import Config, describe_config


def every_field() -> list[tuple[str, dataclasses.Field]]:
    return [
        (f"{sec.name}.{f.name}", f)
        for sec in dataclasses.fields(Config)
        for f in dataclasses.fields(sec.default_factory())
    ]


def test_every_field_has_a_help_and_any_why_is_text():
    for name, f in every_field():
        assert isinstance(f.metadata["help"], str) and f.metadata["help"].strip(), name
        why = f.metadata.get("why")
        assert why is None or (isinstance(why, str) and why.strip()), name


def test_the_measurements_behind_a_default_are_in_its_why_not_its_help():
    cited = [name for name, f in every_field() if "RESULTS.md" in f.metadata["help"]]
    assert cited == [], "help strings citing RESULTS.md (move that to why=): " + ", ".join(cited)
    whys = {name: f.metadata.get("why") for name, f in every_field()}
    assert "RESULTS.md" in whys["ddpg.hidden"] and "RESULTS.md" in whys["ddpg.n_step"]


def test_describe_config_prints_each_help_and_no_why():
    text = describe_config()
    lines = text.splitlines()
    for name, f in every_field():
        key = name.partition(".")[2]
        assert any(
            line.startswith(f"  {key} = ") and line.endswith(f"# {f.metadata['help']}")
            for line in lines
        ), name
        if f.metadata.get("why"):
            assert f.metadata["why"] not in text, name
