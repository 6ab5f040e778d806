"""Shared pieces of the operator-view tests: a plan to show, HTTP helpers, the API schema."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from importlib import resources
from typing import Any

import jsonschema
import numpy as np

from edge.model import Plan, Rock, Target


def api_schema(name: str) -> dict[str, Any]:
    """The documented schema of one API body ("plan" or "health")."""
    schema = json.loads(resources.files("edge.ui").joinpath("api_schema.json").read_text())
    return {"$ref": f"#/$defs/{name}", "$defs": schema["$defs"]}


def check_schema(name: str, body: dict[str, Any]) -> None:
    jsonschema.validate(body, api_schema(name))


def get(url: str, headers: dict[str, str] | None = None, method: str = "GET"
        ) -> tuple[int, bytes]:
    request = urllib.request.Request(url, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def two_rock_plan(frame_set_id: int = 7) -> tuple[np.ndarray, Plan]:
    """A fused cloud of two square-topped rocks and a plan with one target on the first."""
    clouds, rocks = [], []
    for rock_id, (x, y, half, top) in enumerate([(-0.5, 0.0, 0.3, 0.6), (0.6, 0.2, 0.1, 0.2)]):
        xs, ys = np.meshgrid(np.linspace(x - half, x + half, 21),
                             np.linspace(y - half, y + half, 21))
        points = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, top)], axis=1)
        first = sum(len(c) for c in clouds)
        clouds.append(points.astype(np.float32))
        rocks.append(Rock(id=rock_id, centroid_m=np.array([x, y, top / 2]),
                          extent_m=np.array([2 * half, 2 * half, top]), n_points=len(points),
                          point_indices=np.arange(first, first + len(points))))
    target = Target(rock_id=0, break_point_m=np.array([-0.5, 0.0, 0.6]),
                    normal=np.array([0.0, 0.6, 0.8]), difficulty=2.5, order=0)
    plan = Plan(frame_set_id=frame_set_id, timestamp_s=1.0, rocks=rocks, oversize=[True, False],
                targets=[target], plan_id=3)
    return np.concatenate(clouds), plan
