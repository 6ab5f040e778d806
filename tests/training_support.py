"""A tiny `edge train` run as a user starts it (a child process), checked the way every
task's run must be: exit 0, a model card in the `edge` format that matches the file,
the seed and the one epoch recorded, the progress bar on stderr, the headline JSON with
the model's SHA-256 as the last line on stdout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def train_tiny(task: str, out: Path, *, scenes: int, seed: int, timeout_s: float,
               options: tuple[str, ...] = ()) -> tuple[Any, str]:
    """`edge train TASK --out OUT [OPTIONS]` on `scenes` training scenes, one validation
    and one held-back scene, one epoch; returns (its model card, its stderr) after the
    checks above."""
    done = subprocess.run([sys.executable, "-m", "edge", "train", task, "--out", str(out),
                           "--scenes", str(scenes), "--val-scenes", "1", "--test-scenes",
                           "1", "--epochs", "1", "--seed", str(seed), *options], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    from edge.learning.card import read_card

    card = read_card(out)
    assert card.format == "edge"
    assert card.trained["seed"] == seed and card.trained["epochs"] == 1
    assert json.loads(done.stdout.strip().splitlines()[-1])["sha256"] == card.sha256
    assert "epoch 1/1" in done.stderr  # the progress bar
    return card, done.stderr
