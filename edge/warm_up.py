"""Loading the pipeline's compiled loops before the first frame set.

numba compiles a kernel on its first call: seconds, once per installation,
since the machine code is cached on disk (next to the sources, or in
NUMBA_CACHE_DIR: the systemd unit's cache directory). Every new process still
loads it from that cache on the first call, a few tenths of a second. Running
fusion, the configured segmenter and the planner once on a small synthetic
frame at start-up moves that cost before the sensors start, so the first real
frame set meets its deadline; install.sh runs it once so that not even the
first start after an install compiles.
"""

from __future__ import annotations

import time

import numpy as np

from edge.config import Config
from edge.model import Frame, FrameSet

#: the synthetic frame: pixels per side and spacing on the grate, dome size
WARM_UP_PIXELS = (120, 100)
WARM_UP_SPACING_M = 0.01  # a real sensor's spacing: normals see no depth edge
WARM_UP_DOME_RADIUS_M = 0.45
WARM_UP_DOME_HEIGHT_M = 0.4


def warm_up(config: Config) -> float:
    """Run the whole pipeline once on a dome in the middle of the grate; seconds taken."""
    from edge.perception import create_segmenter
    from edge.perception.fusion import fuse
    from edge.planning import make_plan

    start_s = time.monotonic()
    frame_set = FrameSet(0, {"warm-up": _dome_frame(config)})
    cloud = fuse(frame_set, {"warm-up": np.eye(4)}, config)
    make_plan(cloud, create_segmenter(config).segment(cloud), config)
    return time.monotonic() - start_s


def _dome_frame(config: Config) -> Frame:
    """An organized world-frame image (identity pose) of an oversize dome on the grate
    top, with the grate around it, as a ToF sensor straight above would see it."""
    grate = config.site.grate
    centre_x = (grate.x_range[0] + grate.x_range[1]) / 2
    centre_y = (grate.y_range[0] + grate.y_range[1]) / 2
    width, height = WARM_UP_PIXELS
    x = centre_x + (np.arange(width) - width / 2) * WARM_UP_SPACING_M
    y = centre_y + (np.arange(height) - height / 2) * WARM_UP_SPACING_M
    xx, yy = np.meshgrid(x, y)
    inside = 1.0 - ((xx - centre_x) ** 2 + (yy - centre_y) ** 2) / WARM_UP_DOME_RADIUS_M ** 2
    zz = grate.top_z + WARM_UP_DOME_HEIGHT_M * np.sqrt(np.clip(inside, 0.0, None))
    xyz = np.stack([xx, yy, zz], axis=2).astype(np.float32)
    return Frame(sensor="warm-up", serial="warm-up", seq=0, timestamp_s=time.monotonic(),
                 xyz_m=xyz)


if __name__ == "__main__":  # install.sh: fill the service's cache once, as its user
    from edge.config import load_config

    print(f"compiled pipeline loops ready in {warm_up(load_config()):.1f} s")
