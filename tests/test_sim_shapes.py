"""Rock shape families of the simulator and the [sim] keys that vary the rocks."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from drivers.sim import SimWorld
from drivers.sim.shapes import SHAPE_FAMILIES, choose_family, make_shape
from edge.cli import main
from edge.config import Config, load_config


def _with_sim(**sim) -> Config:
    config = load_config()
    return config.model_copy(update={"sim": config.sim.model_copy(update=sim)})


def _legacy(mesh) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                     o3d.utility.Vector3iVector(mesh.triangles))


def _volume(mesh) -> float:
    """Enclosed volume (divergence theorem over the outward-wound triangles)."""
    corners = mesh.vertices[mesh.triangles]
    return float(np.einsum("ij,ij->i", corners[:, 0],
                           np.cross(corners[:, 1], corners[:, 2])).sum() / 6)


def _upward_area(mesh) -> float:
    """Fraction of the surface facing within 18 deg of straight up."""
    corners = mesh.vertices[mesh.triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = np.linalg.norm(cross, axis=1)
    return float(area[cross[:, 2] > 0.95 * area].sum() / area.sum())


@pytest.mark.parametrize("family", SHAPE_FAMILIES)
def test_every_family_is_a_closed_mesh_of_about_the_requested_size(family):
    rng = np.random.default_rng(4)
    for _ in range(5):
        rock = make_shape(family, rng, 0.8)
        mesh = _legacy(rock)  # closed: every edge between exactly two triangles
        assert mesh.is_edge_manifold(allow_boundary_edges=False) and mesh.is_vertex_manifold()
        assert _volume(rock) > 0
        assert 0.55 < rock.dims_m[0] < 0.95
        np.testing.assert_allclose(rock.vertices.mean(axis=0), 0.0, atol=1e-9)


def test_the_families_have_the_proportions_they_are_named_for():
    rng = np.random.default_rng(5)
    dims = {family: np.mean([make_shape(family, rng, 0.8).dims_m for _ in range(10)], axis=0)
            for family in SHAPE_FAMILIES}
    assert dims["slab"][2] / dims["slab"][0] < 0.3 < dims["faceted"][2] / dims["faceted"][0]
    assert dims["elongated"][1] / dims["elongated"][0] < 0.5 < dims["cobble"][1] / dims[
        "cobble"][0]


def test_tipped_rocks_have_no_flat_top_and_irregular_rocks_have_hollows():
    rng = np.random.default_rng(6)
    faceted = np.mean([_upward_area(make_shape("faceted", rng, 0.8)) for _ in range(10)])
    tipped = np.mean([_upward_area(make_shape("tipped", rng, 0.8)) for _ in range(10)])
    assert tipped < 0.3 * faceted
    hollow = []
    for _ in range(10):
        rock = make_shape("irregular", rng, 0.8)
        hull, _ = _legacy(rock).compute_convex_hull()
        hollow.append(1.0 - _volume(rock) / hull.get_volume())
    assert min(hollow) > 0.001 and np.mean(hollow) > 0.005


def test_a_single_family_draws_nothing_and_weights_pick_among_several():
    rng = np.random.default_rng(7)
    state = rng.bit_generator.state
    assert choose_family(rng, {"faceted": 1.0, "slab": 0.0}) == "faceted"
    assert rng.bit_generator.state == state
    drawn = [choose_family(rng, {"slab": 1.0, "cobble": 3.0}) for _ in range(400)]
    assert set(drawn) == {"slab", "cobble"} and 0.15 < drawn.count("slab") / 400 < 0.35


def test_the_world_draws_boulders_of_the_configured_families_and_brightness():
    config = _with_sim(rock_shapes={"slab": 1.0, "irregular": 1.0}, rocks=(6, 8),
                       rock_reflectivity=(0.6, 0.7), process=False)
    shapes, reflectivity = set(), []
    for index in range(3):
        world = SimWorld(config, seed=(11, index))
        shapes |= {rock.shape for rock in world.rocks if not rock.gravel}
        reflectivity += [rock.reflectivity for rock in world.rocks]
        assert {rock.shape for rock in world.truth_rocks()} == {
            rock.shape for rock in world.rocks}
    assert shapes == {"slab", "irregular"}
    assert min(reflectivity) >= 0.6 and max(reflectivity) <= 0.7


def test_a_tight_load_of_many_rocks_slumps_instead_of_towering():
    tight = dict(rocks=(18, 20), pile_spread=(0.05, 0.05), gravel=0, process=False)
    towering = SimWorld(_with_sim(**tight), seed=(12, 0))
    slumped = SimWorld(_with_sim(**tight, slump_above_m=0.45), seed=(12, 0))

    def top(world) -> float:
        return max(float(rock.mesh.vertices[:, 2].max()) for rock in world.rocks)

    assert top(slumped) < top(towering) - 0.2


@pytest.mark.parametrize(("key", "value"), [
    ("rock_shapes", {"faceted": 0.0}), ("rock_shapes", {"pebble": 1.0}),
    ("rock_reflectivity", (0.5, 0.2)), ("pile_spread", (0.3, 0.1)),
    ("scene_dust", (0.2, 0.1)), ("scene_dust", (0.0, 1.5))])
def test_bad_rock_variation_keys_are_config_errors(tmp_path, capsys, key, value):
    site = tmp_path / "site.toml"
    text = _table(value) if isinstance(value, dict) else json.dumps(value)
    site.write_text(f"[sim]\n{key} = {text}\n")
    assert main(["simulate", "--out", str(tmp_path / "out"), "--scenes", "1",
                 "--config", str(site)]) == 2
    assert "sim" in capsys.readouterr().err


def _table(value: dict) -> str:
    return "{ " + ", ".join(f"{k} = {v}" for k, v in value.items()) + " }"


def test_edge_simulate_draws_each_scenes_dust_from_the_configured_range(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text("[sim]\nscene_dust = [0.1, 0.3]\nrock_shapes = { cobble = 1, tipped = 1 }\n")
    out = tmp_path / "out"
    assert main(["simulate", "--out", str(out), "--scenes", "2", "--seed", "4",
                 "--config", str(site)]) == 0
    documents = [json.loads((out / f"scene_{i:04d}.json").read_text()) for i in range(2)]
    levels = [document["dust"] for document in documents]
    assert all(0.1 <= level <= 0.3 for level in levels) and levels[0] != levels[1]
    shapes = {rock["shape"] for document in documents for rock in document["rocks"]
              if not rock["gravel"]}
    assert shapes <= {"cobble", "tipped"} and shapes
