"""Session set-up shared by every test module."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_pipeline_loops() -> None:
    """Compile (or load) the pipeline's numba loops once, before any test runs: the
    service tests start `edge run` as a subprocess and time its first OK status, which
    must not include a first-ever compile (the on-disk cache makes later loads fast)."""
    from edge.config import load_config
    from edge.warm_up import warm_up

    warm_up(load_config())
