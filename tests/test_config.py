import pytest
import yaml
from pydantic import ValidationError

from slam.config import SlamConfig, dump_config, load_config
from slam.errors import ConfigError


def test_defaults_round_trip_through_yaml(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(SlamConfig()))
    assert load_config(path) == SlamConfig()


def test_override_sets_nested_value_with_yaml_typing():
    config = load_config(None, ["dataset.stride=3", "dataset.max_depth=4.5", "seed=7"])
    assert config.dataset.stride == 3
    assert config.dataset.max_depth == 4.5
    assert config.seed == 7


@pytest.mark.parametrize(
    "overrides, fragment",
    [
        (["dataset.strid=2"], "unknown key 'dataset.strid'"),
        (["dataset.stride=0"], "dataset.stride"),
        (["dataset.stride"], "key=value"),
        (["seed=1", "seed.x=2"], "not a section"),
    ],
)
def test_bad_overrides_raise_config_error(overrides, fragment):
    with pytest.raises(ConfigError, match=fragment.replace(".", r"\.")):
        load_config(None, overrides)


def test_bad_files_raise_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("dataset: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(listed)


def test_config_is_frozen():
    config = SlamConfig()
    with pytest.raises(ValidationError, match="frozen"):
        config.seed = 3  # type: ignore[misc]
    assert yaml.safe_load(dump_config(config))["dataset"]["format"] == "auto"
