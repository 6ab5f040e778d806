"""The [sim] table: defaults, and bad values rejected with their key path."""

from __future__ import annotations

import pytest

from edge.config import ConfigError, load_config


def test_default_sim_table_loads():
    sim = load_config().sim
    assert sim.rocks == (1, 12) and sim.rock_size_m == (0.3, 1.0)
    assert 0.0 <= sim.dust <= 1.0 and sim.clear_delay_s >= 0


@pytest.mark.parametrize("body, key", [
    ("rocks = [5, 2]", "sim"),
    ("rock_size_m = [1.0, 0.3]", "sim"),
    ("seed = -1", "sim.seed"),
    ("dust = 1.5", "sim.dust"),
    ("loads = 3", "sim.loads"),
])
def test_bad_sim_values_are_rejected_with_their_key(tmp_path, body, key):
    site = tmp_path / "site.toml"
    site.write_text(f"[sim]\n{body}\n")
    with pytest.raises(ConfigError, match=rf"config key {key}\b"):
        load_config(site)


def test_a_sync_offset_beyond_one_period_is_rejected_with_its_key(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text("[sensors.right]\nsync_offset_s = 0.05\n")
    with pytest.raises(ConfigError, match=r"sensors\.right.*sync_offset_s 0\.05"):
        load_config(site)


@pytest.mark.parametrize("body, priority", [
    ("", 0),  # no real-time frame path: the cameras at normal priority too
    ("[service]\nrealtime_priority = 10\n", 11),
    ("[service]\nrealtime_priority = 99\n", 99),
    ("[service]\nrealtime_priority = 10\n[sim]\nrealtime_cameras = false\n", 0),
])
def test_simulated_cameras_render_one_above_a_realtime_frame_path(tmp_path, body, priority):
    from drivers.sim.station import camera_priority

    site = tmp_path / "site.toml"
    site.write_text(body)
    assert camera_priority(load_config(site)) == priority
