"""The config contract: defaults embedded, site files merged key by key, errors name the key,
every float finite."""

from __future__ import annotations

import math
import subprocess
import sys
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from drivers import BACKENDS, sensor_config_models
from drivers.replay_config import ReplaySensorConfig
from drivers.sensor_config import SensorSettings
from edge.cli import main
from edge.config import Config, ConfigError, SensorConfig, load_config, merge_tables

DEPLOY_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "service.toml"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def test_default_config_has_two_sim_sensors_virtual_can_and_local_metrics() -> None:
    config = load_config()
    assert sorted(config.sensors) == ["left", "right"]
    assert {sensor.driver for sensor in config.sensors.values()} == {"sim"}
    assert config.can.interface == "virtual"
    assert config.metrics.host == "127.0.0.1"


def test_public_grate_keys_keep_their_design_defaults() -> None:
    grate = load_config().site.grate
    assert grate.x_range == (-1.5, 1.5)
    assert grate.y_range == (-1.5, 1.5)
    assert grate.top_z == 0.0
    assert grate.mesh_m == 0.5


def test_site_file_overrides_only_the_keys_it_names(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, "[site.grate]\nmesh_m = 0.6\n"))
    assert config.site.grate.mesh_m == 0.6
    assert config.site.grate.x_range == (-1.5, 1.5)
    assert sorted(config.sensors) == ["left", "right"]


def test_nested_tables_merge_key_by_key_and_other_values_are_replaced() -> None:
    base = {"a": {"b": 1, "c": {"d": 2}}, "e": [1, 2]}
    merged = merge_tables(base, {"a": {"c": {"x": 3}}, "e": [9]})
    assert merged == {"a": {"b": 1, "c": {"d": 2, "x": 3}}, "e": [9]}
    assert base == {"a": {"b": 1, "c": {"d": 2}}, "e": [1, 2]}


def test_unknown_key_is_rejected_with_its_path_and_line(tmp_path: Path) -> None:
    path = write(tmp_path, "# comment\n[sensors.left]\nrate_hz = 10.0\nrat_hz = 5\n")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    assert str(error.value) == f"{path}:4: config key sensors.left.rat_hz: unknown key"


def test_wrong_type_is_rejected_with_its_path(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"config key metrics\.port: .*integer"):
        load_config(write(tmp_path, '[metrics]\nport = "ninety"\n'))


def test_out_of_range_value_is_rejected_with_its_path(tmp_path: Path) -> None:
    expected = r"site\.toml:2: config key site\.grate\.mesh_m: .*greater"
    with pytest.raises(ConfigError, match=expected):
        load_config(write(tmp_path, "[site.grate]\nmesh_m = -0.5\n"))


def test_reversed_range_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"site\.grate: .*x_range"):
        load_config(write(tmp_path, "[site.grate]\nx_range = [1.0, -1.0]\n"))


def test_invalid_toml_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"site\.toml: not valid TOML"):
        load_config(write(tmp_path, "[site.grate\n"))


def test_missing_file_is_reported(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.toml")


def test_sensor_driver_requirements_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"sensors\.cam\.serial: driver 'blaze' needs it"):
        load_config(write(tmp_path, '[sensors.cam]\ndriver = "blaze"\n'))
    with pytest.raises(ConfigError, match=r"sensors\.cam\.serial: .*at least 1 character"):
        load_config(write(tmp_path, '[sensors.cam]\ndriver = "blaze"\nserial = ""\n'))


@pytest.mark.parametrize("key", ["path = \"rec\"", "loop = true", "position_m = [0, 0, 3]",
                                 "left_serial = \"1\""])
def test_a_key_of_another_driver_is_refused_with_its_path_and_line(tmp_path: Path,
                                                                  key: str) -> None:
    path = write(tmp_path, f'[sensors.left]\ndriver = "blaze"\nserial = "24000001"\n{key}\n')
    name = key.split(" ")[0]
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(caught.value) == f"{path}:4: config key sensors.left.{name}: unknown key"


def test_an_unknown_driver_is_refused_naming_the_known_ones(tmp_path: Path) -> None:
    path = write(tmp_path, '[sensors.left]\ndriver = "gige"\n')
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(caught.value) == (f"{path}:2: config key sensors.left.driver: unknown driver "
                                 f"'gige'; known: blaze, replay, sim, stereo")


def test_a_site_sensor_of_another_driver_replaces_the_default_table(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, '[sensors.left]\ndriver = "replay"\npath = "rec"\n'))
    assert config.sensors["left"].model_dump() == ReplaySensorConfig(path="rec").model_dump()
    # the same driver merges key by key over the default's table
    config = load_config(write(tmp_path, "[sensors.right]\nrate_hz = 15.0\n"))
    assert config.sensors["right"].rate_hz == 15.0
    assert config.sensors["right"].position_m == (1.2, 0.4, 3.0)


def test_the_sensor_union_is_the_driver_registry() -> None:
    models = sensor_config_models()
    assert set(models) == set(BACKENDS)
    for name, model in models.items():
        assert issubclass(model, SensorSettings)
        assert typing.get_args(model.model_fields["driver"].annotation) == (name,)
        assert model.model_fields["driver"].default == name
    union, _ = typing.get_args(SensorConfig)
    assert [typing.get_args(member)[0] for member in typing.get_args(union)] == \
        list(models.values())


def test_validating_a_config_imports_no_driver_or_sdk() -> None:
    code = ("import sys, edge.config; edge.config.load_config(sys.argv[1]); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('harvesters', 'genicam', 'open3d') or m in "
            "('drivers.blaze', 'drivers.stereo', 'drivers.replay', 'drivers.sim')))")
    result = subprocess.run([sys.executable, "-c", code, str(DEPLOY_CONFIG)],
                            capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == "[]"


def test_cli_exits_2_with_one_line_on_bad_config(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[can]\nbitrat = 1\n")
    assert main(["run", "--config", str(path), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"edge run: {path}:2: config key can.bitrat: unknown key"]


def _float_leaves(data: Any, path: tuple = ()) -> Iterator[tuple]:
    """Every float in a dumped config, with its key path (ints index into lists)."""
    if isinstance(data, dict):
        for key, value in data.items():
            yield from _float_leaves(value, (*path, key))
    elif isinstance(data, list | tuple):
        for index, value in enumerate(data):
            yield from _float_leaves(value, (*path, index))
    elif isinstance(data, float):
        yield path


def _replaced(data: Any, path: tuple, value: float) -> Any:
    if not path:
        return value
    copy = list(data) if isinstance(data, list | tuple) else dict(data)
    copy[path[0]] = _replaced(data[path[0]], path[1:], value)
    return copy


#: the floats whose inf has a meaning (the published seed rule: no tangent-plane margin;
#: no lobe merge)
INF_MEANS_SOMETHING = {("pipeline", "geometric", "seed_plane_margin_m"),
                       ("pipeline", "geometric", "lobe_min_seam_ratio"),
                       ("pipeline", "bev", "split_min_fit_ratio")}


def test_every_float_of_every_table_must_be_finite() -> None:
    data = load_config().model_dump()
    leaves = list(_float_leaves(data))
    assert len(leaves) > 100  # sensors, ranges, matrices and vectors included
    for path in leaves:
        for bad in (math.inf, -math.inf, math.nan):
            if path in INF_MEANS_SOMETHING and bad == math.inf:
                continue
            with pytest.raises(ValidationError) as error:
                Config.model_validate(_replaced(data, path, bad))
            loc = error.value.errors()[0]["loc"]
            if loc[0] == "sensors":
                loc = loc[:2] + loc[3:]  # less the driver union's tag
            assert loc[: len(path)] == path, path


@pytest.mark.parametrize("table,key,text", [
    ("can", "controller_timeout_s", "inf"),
    ("can", "plan_hold_s", "inf"),
    ("planning", "max_age_s", "inf"),
    ("health", "stage_hang_s", "inf"),
    ("site.grate", "top_z", "nan"),
    ("site.grate", "x_range", "[-1.0, nan]"),
])
def test_an_infinite_or_nan_value_is_one_line_naming_the_key_and_the_line(
        tmp_path: Path, table: str, key: str, text: str) -> None:
    path = write(tmp_path, f"# site\n[{table}]\n{key} = {text}\n")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    leaf = f"{table}.{key}" + (".1" if text.startswith("[") else "")
    assert str(error.value) == (f"{path}:3: config key {leaf}: must be a finite number, "
                                f"got {'nan' if 'nan' in text else 'inf'}")


def test_an_infinite_seed_plane_margin_still_means_the_seed_rule(tmp_path: Path) -> None:
    path = write(tmp_path, "[pipeline.geometric]\nseed_plane_margin_m = inf\n")
    assert load_config(path).pipeline.geometric.seed_plane_margin_m == math.inf


#: the safety limits and the most each may be: past it a limit lets through what it guards
#: against (a silent or future-stamped controller believed, stale targets, a hung stage)
SAFETY_LIMITS = [("can", "controller_timeout_s", 2.0), ("can", "future_tolerance_s", 1.0),
                 ("can", "plan_hold_s", 10.0), ("planning", "max_age_s", 2.0),
                 ("health", "sensor_lost_s", 60.0), ("health", "stage_hang_s", 60.0)]


def test_a_safety_limit_past_its_bound_is_one_line_naming_the_key(tmp_path: Path) -> None:
    for table, key, most in SAFETY_LIMITS:
        assert getattr(getattr(load_config(write(tmp_path, f"[{table}]\n{key} = {most}\n")),
                               table), key) == most
        path = write(tmp_path, f"[{table}]\n{key} = {most * 10}\n")
        with pytest.raises(ConfigError) as error:
            load_config(path)
        assert str(error.value).startswith(f"{path}:2: config key {table}.{key}: "), error
        assert "less than or equal to" in str(error.value)
    # and the dust index's smoothing: a weight near 0 would never let the index reach BLIND
    path = write(tmp_path, "[health]\ndust_smoothing = 0.001\n")
    with pytest.raises(ConfigError, match=rf"{path}:2: config key health.dust_smoothing: "):
        load_config(path)
