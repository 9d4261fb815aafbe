from pathlib import Path

import pytest
import yaml

from nonrigid.config import apply_overrides, parse_value
from nonrigid.errors import InputError
from nonrigid.pipeline import DEFAULT_CONFIG, resolve_config
from nonrigid.registry import BACKEND_GROUP, MATCHER_GROUP, available, build_backend, build_matcher

REPO = Path(__file__).resolve().parents[2]


def test_yaml_defaults_mirror_code():
    assert yaml.safe_load((REPO / "configs/pipeline/default.yaml").read_text()) == DEFAULT_CONFIG


def test_overrides_are_typed_and_dotted():
    cfg = apply_overrides({"a": {}}, ["a.b=3", "a.c=0.5", "a.d=true", "e=[1, 2]", "f=hello"])
    assert cfg == {"a": {"b": 3, "c": 0.5, "d": True}, "e": [1, 2], "f": "hello"}
    assert parse_value("null") is None
    assert parse_value("1e-4") == 1e-4 and parse_value("inf") == float("inf") and parse_value("abc") == "abc"
    with pytest.raises(InputError, match="key=value"):
        apply_overrides({}, ["novalue"])


def test_resolve_config_validates(tmp_path):
    cfg = resolve_config(matcher="gt", backend="rigid", seed=3, overrides=["backend.ransac=false"])
    assert cfg["matcher"] == {"name": "gt"} and cfg["backend"] == {"name": "rigid", "ransac": False}
    assert cfg["seed"] == 3
    with pytest.raises(InputError, match="unknown top-level"):
        resolve_config(overrides=["bogus=1"])
    with pytest.raises(InputError, match="io.max_points"):
        resolve_config(overrides=["io.max_points=lots"])
    with pytest.raises(InputError, match="unknown option"):
        resolve_config(overrides=["io.nope=1"])
    path = tmp_path / "c.yaml"
    path.write_text("backend: {name: identity}\nseed: 7\n")
    assert resolve_config(path)["backend"]["name"] == "identity"
    path.write_text("backend: [unclosed\n")
    with pytest.raises(InputError, match="not valid YAML"):
        resolve_config(path)


def test_registry_lists_builtins_and_rejects_unknown():
    assert {"none", "gt", "lepard-file"} <= set(available(MATCHER_GROUP))
    assert {"ndp", "rigid", "identity", "idw"} <= set(available(BACKEND_GROUP))
    with pytest.raises(InputError, match="unknown matcher 'nope'"):
        build_matcher("nope")
    with pytest.raises(InputError, match="unknown option"):
        build_backend("rigid", {"ransacc": True})
