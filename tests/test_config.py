"""Config: defaults round-trip through YAML, unknown keys rejected at every level."""
import pytest

from slam.config import SlamConfig, dump_config, load_config
from slam.errors import ConfigError


def test_defaults_round_trip(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(SlamConfig()))
    assert load_config(path) == SlamConfig()


@pytest.mark.parametrize("text", ["keyframe:\n  distance_m: 3\n",
                                  "keyframes:\n  distanse_m: 3\n",
                                  "loop_closure:\n  scan_context:\n    num_ringz: 10\n"])
def test_unknown_keys_rejected(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="c.yaml"):
        load_config(path)


def test_values_validated_and_overrides_applied(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("keyframes:\n  distance_m: -1\n")
    with pytest.raises(ConfigError, match="distance_m"):
        load_config(path)
    cfg = load_config(None, loop_closure={"descriptor": "scan-context", "max_verifications": 3})
    assert cfg.loop_closure.max_verifications == 3


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="YAML"):
        load_config(bad)


def test_shipped_example_configs_load():
    from pathlib import Path

    shipped = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
    assert shipped
    for path in shipped:
        load_config(path)
