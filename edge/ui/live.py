"""The latest plan of the running service and the scene made from it, for the page and
the API.

The planning stage hands over references only (`update`, O(1)); the scene,
its JSON and its PNGs are made on the first request for that plan and kept
until the next plan, so any number of open pages costs one build per plan at
most, on the HTTP server's threads, never on the loop's.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from edge.config import GrateConfig
from edge.model import Plan
from edge.ui.render import height_image, png_bytes, render_view
from edge.ui.scene import SceneView, build_scene, scene_json

API_VERSION = 1


class LiveView:
    def __init__(self, grate: GrateConfig, resolution_m: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._grate = grate
        self._resolution_m = resolution_m
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, Plan, float] | None = None
        self._build_lock = threading.Lock()
        self._built: tuple[int, SceneView, Plan, float, dict[str, bytes]] | None = None
        self._serial = 0

    def update(self, points_m: np.ndarray, plan: Plan, frame_timestamp_s: float) -> None:
        """The plan just made and the fused cloud (world frame) it was made from."""
        with self._lock:
            self._serial += 1
            self._latest = (points_m, plan, frame_timestamp_s)

    def plan_json(self) -> dict[str, object]:
        """`/api/plan`: the current plan's rocks and targets, its frame id and age."""
        built = self._scene()
        if built is None:
            return {"api": API_VERSION, "frame_id": None, "plan_id": None, "age_s": None,
                    "aimed": None, "grate": self._grate_json(), "rocks": [], "targets": []}
        scene, plan, timestamp_s = built
        body = {"api": API_VERSION, **scene_json(scene)}
        body["age_s"] = round(self._clock() - timestamp_s, 3)
        body["aimed"] = bool(plan.aimed)
        return body

    def png(self, layer: str) -> bytes | None:
        """The rendered view (`layer` "view") or the bare height map ("height"); None
        before the first plan."""
        built = self._build()
        if built is None:
            return None
        scene, images = built[0], built[3]
        with self._build_lock:
            if layer not in images:
                image = (height_image(scene, self._grate.top_z) if layer == "height"
                         else render_view(scene, self._grate.top_z))
                images[layer] = png_bytes(image)
            return images[layer]

    def _scene(self) -> tuple[SceneView, Plan, float] | None:
        built = self._build()
        return None if built is None else built[:3]

    def _build(self) -> tuple[SceneView, Plan, float, dict[str, bytes]] | None:
        """The scene of the latest plan, built once. `update` only ever waits for the
        short `_lock`; building holds `_build_lock`, so two requests build once."""
        with self._build_lock:
            with self._lock:
                latest, serial = self._latest, self._serial
            if latest is None:
                return None
            points, plan, timestamp_s = latest
            if self._built is None or self._built[0] != serial:
                scene = build_scene(points, plan, self._grate, self._resolution_m)
                self._built = (serial, scene, plan, timestamp_s, {})
            _, scene, plan, timestamp_s, images = self._built
            return scene, plan, timestamp_s, images

    def _grate_json(self) -> dict[str, object]:
        return {"x_range": list(self._grate.x_range), "y_range": list(self._grate.y_range)}
