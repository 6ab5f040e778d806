"""The operator's view as an image: the height map coloured, rock outlines (oversize in
red), break points numbered in strike order with their normals drawn from above.

The same picture is `/api/view.png` of the live service and `STEM.png` of
`edge detect --render`.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge.ui.scene import SceneView

#: pixels of the rendered image per height-map cell
SCALE = 2
#: the colour scale spans this height range above the grate top (metres)
HEIGHT_SPAN_M = (-0.2, 1.2)
#: a unit normal's horizontal part is drawn this long (metres)
NORMAL_LENGTH_M = 0.25
NO_DATA_BGR = (40, 40, 40)
ROCK_BGR = (80, 220, 80)
OVERSIZE_BGR = (40, 40, 230)
TARGET_BGR = (255, 255, 255)


def height_image(scene: SceneView, top_z: float = 0.0) -> np.ndarray:
    """The height map alone, coloured (BGR uint8), `SCALE` pixels a cell."""
    low, high = top_z + HEIGHT_SPAN_M[0], top_z + HEIGHT_SPAN_M[1]
    height = scene.height_m
    valid = np.isfinite(height)
    scaled = np.zeros(height.shape, dtype=np.uint8)
    scaled[valid] = np.clip((height[valid] - low) / (high - low) * 255, 0, 255).astype(np.uint8)
    image = cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS)
    image[~valid] = NO_DATA_BGR
    return cv2.resize(image, (height.shape[1] * SCALE, height.shape[0] * SCALE),
                      interpolation=cv2.INTER_NEAREST)


def render_view(scene: SceneView, top_z: float = 0.0) -> np.ndarray:
    """The full view (BGR uint8): height map, outlines, numbered targets with normals."""
    image = height_image(scene, top_z)
    for rock in scene.rocks:
        if len(rock.outline_xy_m) < 2:
            continue
        polygon = np.array([_pixel(scene, x, y) for x, y in rock.outline_xy_m], np.int32)
        colour = OVERSIZE_BGR if rock.oversize else ROCK_BGR
        cv2.polylines(image, [polygon], True, colour, 3 if rock.oversize else 1, cv2.LINE_AA)
    for target in scene.targets:
        x, y, _ = target.break_point_m
        nx, ny, _ = target.normal
        start = _pixel(scene, x, y)
        end = _pixel(scene, x + nx * NORMAL_LENGTH_M, y + ny * NORMAL_LENGTH_M)
        cv2.arrowedLine(image, start, end, TARGET_BGR, 2, cv2.LINE_AA, tipLength=0.25)
        cv2.circle(image, start, 11, TARGET_BGR, -1, cv2.LINE_AA)
        label = str(target.order + 1)
        (width, height), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.putText(image, label, (start[0] - width // 2, start[1] + height // 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def png_bytes(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("the view could not be encoded as PNG")
    return encoded.tobytes()


def _pixel(scene: SceneView, x_m: float, y_m: float) -> tuple[int, int]:
    """Image pixel (column, row) of a world XY point."""
    per_px = scene.resolution_m / SCALE
    return (int(round((x_m - scene.x_range[0]) / per_px)),
            int(round((scene.y_range[1] - y_m) / per_px)))
