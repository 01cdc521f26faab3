"""Scenario files: shipped ones load; bad ones are rejected with the file, field and range."""

from pathlib import Path

import pytest

from companion.params import ConfigError
from sitl_plant.scenario import SCENARIO_DIR, load_scenario, shipped_scenarios

PAPER = (SCENARIO_DIR / "paper.toml").read_text()


def test_shipped_scenarios_load():
    names = shipped_scenarios()
    assert {"paper", "paper_literal", "cleaning"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.control_every * sc.control_dt_s > 0
        assert sc.run.physics_hz >= 1000.0
    paper = load_scenario("paper")
    assert paper.actuators == "rotors" and paper.estimator_enabled
    assert paper.airframe.mass_kg == 1.117
    literal = load_scenario("paper_literal")
    assert literal.actuators == "ideal"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "old,new,expect",
    [
        ("physics_hz = 1000.0", "physics_hz = 1100.0", r"integer multiple of control_hz"),
        ("physics_hz = 1000.0", "physics_hz = 50.0", r"physics_hz = 50.0: must be in \[500"),
        ("duration_s = 20.0", "duration_s = -1.0", r"\[scenario\]: duration_s = -1.0"),
        ("k1 = 5.176", "k1 = -2.0", r"\[controller.ndob\]: k1 = -2.0: must be in \[0.1, 50\]"),
        ("[controller.ndob]", "[controller.ndob]\nkk = 1.0", r"unknown key\(s\) kk"),
        ("xy_p = 4.752", "xy_p = \"fast\"", r"xy_p: expected a number"),
        ('actuators = "rotors"', 'actuators = "magic"', r"\[vehicle\].actuators = 'magic'"),
        ('airframe = "octo_x"', 'airframe = "hexa_zz"', r"airframe 'hexa_zz' not found"),
        ('type = "helix"', 'type = "spiral"', r"\[trajectory\].type = 'spiral'"),
        ('reading = "acceleration"', 'reading = "metric"', r"reading"),
        ('type = "paper"', 'type = "tornado"', r"disturbance\[0\].type = 'tornado'"),
        ("window_start_s = 2.0", "window_start_s = nan", r"window_start_s: must be finite"),
        ("[sensors]", "[sensors]\n[sensors.position]\nrate_hz = 500.0", r"rate_hz"),
        ("[scenario]", "[scenery]", r"unknown table"),
    ],
)
def test_bad_scenario_rejected_with_clear_message(tmp_path, old, new, expect):
    assert old in PAPER
    p = _write(tmp_path, PAPER.replace(old, new, 1))
    with pytest.raises(ConfigError, match=expect) as info:
        load_scenario(p)
    assert "bad.toml" in str(info.value)


def test_malformed_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "[scenario\nname = 1"))
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="shipped: .*paper"):
        load_scenario("no_such_scenario")
