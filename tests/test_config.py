"""The TOML config validator: every kind of bad input names the file, the line and the key."""
import pytest

from hil.config import ConfigError, Field, load_toml, validate

SCHEMA = {
    "mass": Field(float, unit="kg", min=0.0, min_exclusive=True, doc="moving mass"),
    "substeps": Field(int, min=1, max=1000, default=10),
    "mode": Field(str, choices=("a", "b"), default="a"),
    "valve": {"rated_flow": Field(float, unit="m^3/s", min=0.0, min_exclusive=True)},
}


def write(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


def test_valid_file_fills_defaults(tmp_path):
    cfg = load_toml(write(tmp_path, "mass = 5\n[valve]\nrated_flow = 3.2e-4\n"), SCHEMA)
    assert cfg == {"mass": 5.0, "substeps": 10, "mode": "a", "valve": {"rated_flow": 3.2e-4}}
    assert isinstance(cfg["mass"], float)


@pytest.mark.parametrize("text, key, line, words", [
    ("mass = -1\n[valve]\nrated_flow = 1.0\n", "mass", 1, "out of range"),
    ("mass = 1\nsubsteps = 0\n[valve]\nrated_flow = 1.0\n", "substeps", 2, "[1, 1000]"),
    ("mass = 'heavy'\n[valve]\nrated_flow = 1.0\n", "mass", 1, "expected a number"),
    ("mass = 1\nsubsteps = 2.5\n[valve]\nrated_flow = 1.0\n", "substeps", 2, "an integer"),
    ("mass = 1\ncolour = 3\n[valve]\nrated_flow = 1.0\n", "colour", 2, "unknown key"),
    ("mass = 1\n[valve]\n", "valve.rated_flow", None, "missing"),
    ("mass = 1\nmode = 'c'\n[valve]\nrated_flow = 1.0\n", "mode", 2, "one of 'a', 'b'"),
    ("mass = true\n[valve]\nrated_flow = 1.0\n", "mass", 1, "expected a number"),
    ("mass = 1\n[valve]\nrated_flow = 0.0\n", "valve.rated_flow", 3, "(0.0, +inf) m^3/s"),
])
def test_bad_values_name_file_line_and_key(tmp_path, text, key, line, words):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_toml(path, SCHEMA)
    message = str(info.value)
    assert info.value.key == key
    assert info.value.line == line
    assert str(path) in message and key in message and words in message


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_toml(tmp_path / "nope.toml", SCHEMA)
    with pytest.raises(ConfigError) as info:
        load_toml(write(tmp_path, "mass = 1\nmass = = 2\n"), SCHEMA)
    assert info.value.line == 2 and "not valid TOML" in str(info.value)


def test_validate_mapping_without_file():
    with pytest.raises(ConfigError, match="<cli>: key 'mass'"):
        validate({"mass": float("nan"), "valve": {"rated_flow": 1.0}}, SCHEMA, "<cli>")
