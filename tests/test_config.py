"""Config validation: a wrong key, type or value fails at load naming the key and what is allowed."""

from __future__ import annotations

import copy

import pytest
import yaml

from vispos.config import (
    builtin_config_path,
    config_from_dict,
    config_with_overrides,
    load_config,
)
from vispos.errors import ConfigError
from vispos.rig_json import config_from_rig_json, rig_json_from_config


@pytest.fixture(scope="module")
def thesis_dict():
    return yaml.safe_load(builtin_config_path("thesis").read_text())


def test_examples_load(sample_quay):
    for name in ("thesis", "sample_quay"):
        cfg = load_config(builtin_config_path(name))
        assert cfg.is_stereo
    rig = load_config(sample_quay / "rig.json")
    ex = load_config(builtin_config_path("sample_quay"))
    # the annotated example is the recording's rig, key for key
    assert rig.cameras == ex.cameras and rig.markers == ex.markers and rig.mount == ex.mount
    assert rig.stereo.R == ex.stereo.R and rig.stereo.T_m == ex.stereo.T_m


def _err(data) -> str:
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data, "test.yaml")
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_unknown_key_names_its_path(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["filter"]["gate_probabilty"] = 0.99
    assert "filter.gate_probabilty: unknown key" in _err(d)


def test_bad_enum_lists_allowed_values(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["aruco"]["corner_refinement"] = "magic"
    msg = _err(d)
    assert "aruco.corner_refinement" in msg and "'edge_fit'" in msg and "'magic'" in msg
    d = copy.deepcopy(thesis_dict)
    d["aruco"]["dictionary"] = "DICT_4X4_51"
    assert "aruco.dictionary" in _err(d)


def test_bad_type_and_range(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["markers"][0]["size_m"] = "big"
    assert "markers.0.size_m" in _err(d)
    d = copy.deepcopy(thesis_dict)
    d["filter"]["gate_probability"] = 1.5
    assert "filter.gate_probability" in _err(d) and "less than 1" in _err(d)
    d = copy.deepcopy(thesis_dict)
    d["cameras"]["left"]["K"] = [[1, 0, 0], [0, 1, 0]]
    assert "cameras.left.K" in _err(d)


def test_semantic_checks(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["markers"][1]["id"] = d["markers"][0]["id"]
    assert "ids must be unique" in _err(d)
    d = copy.deepcopy(thesis_dict)
    d["stereo"]["R"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    assert "stereo.R" in _err(d) and "rotation" in _err(d)
    d = copy.deepcopy(thesis_dict)
    d["filter"]["lost_after_s"] = 0.1
    assert "lost_after_s" in _err(d)
    d = copy.deepcopy(thesis_dict)
    del d["stereo"]
    assert "stereo: required" in _err(d)


def test_bad_yaml_and_missing_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("cameras: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "nope.yaml")
    p.write_text("- just a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


def test_rig_json_round_trip():
    cfg = load_config(builtin_config_path("thesis"))
    back = config_from_rig_json(rig_json_from_config(cfg))
    assert back.cameras == cfg.cameras and back.markers == cfg.markers
    assert back.mount == cfg.mount and back.datum == cfg.datum
    with pytest.raises(ConfigError, match="missing or malformed key"):
        config_from_rig_json({"camera_left": {}})


def test_every_option_is_documented_in_the_annotated_example():
    """Each key of the model appears in config/thesis.yaml (the annotated reference)."""
    from vispos.config import Config

    text = builtin_config_path("thesis").read_text()

    def keys(model):
        for name, field in model.model_fields.items():
            yield name
            ann = field.annotation
            for sub in getattr(ann, "__args__", (ann,)):
                if isinstance(sub, type) and hasattr(sub, "model_fields"):
                    yield from keys(sub)

    missing = [k for k in set(keys(Config)) if f"{k}:" not in text and f"{k}: " not in text]
    assert missing == []


def test_config_with_overrides_replaces_dotted_keys_and_names_bad_ones():
    cfg = load_config(builtin_config_path("thesis"))
    new = config_with_overrides(cfg, {"filter.heave_sigma_m": 0.02, "stereo.max_skew_s": 0.01})
    assert new.filter.heave_sigma_m == 0.02 and new.stereo.max_skew_s == 0.01
    assert cfg.filter.heave_sigma_m == 0.03  # the original is untouched
    assert new.filter.tilt_sigma_rad == cfg.filter.tilt_sigma_rad
    with pytest.raises(ConfigError, match=r"filter\.heave_sigma: unknown key \(have: .*heave_sigma_m"):
        config_with_overrides(cfg, {"filter.heave_sigma": 0.02})
    with pytest.raises(ConfigError, match=r"filter\.heave_sigma_m"):
        config_with_overrides(cfg, {"filter.heave_sigma_m": -1.0})


@pytest.mark.parametrize("written, canonical", [
    ("DICT_APRILTAG_36H11", "DICT_APRILTAG_36h11"), ("apriltag_36h11", "DICT_APRILTAG_36h11"),
    ("4x4_50", "DICT_4X4_50"), (" dict_aruco_mip_36h12 ", "DICT_ARUCO_MIP_36h12"),
    ("DICT_6X6_250", "DICT_6X6_250")])
def test_dictionary_names_are_read_in_any_spelling_opencv_or_other_tools_use(written, canonical):
    from vispos.config import ArucoConfig

    assert ArucoConfig(dictionary=written).dictionary == canonical


def test_an_unknown_dictionary_names_the_key_and_the_allowed_values(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["aruco"]["dictionary"] = "DICT_9X9_10"
    msg = _err(d)
    assert "aruco.dictionary" in msg and "DICT_9X9_10" in msg and "DICT_ARUCO_MIP_36h12" in msg
