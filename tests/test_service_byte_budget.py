"""Buffers bounded by bytes: the newest items that fit the budget are kept, the newest
always, whatever the items' sizes; the count bound still holds; sizes are the arrays'."""

from __future__ import annotations

import numpy as np
import pytest

from edge.model import Frame, FrameSet
from edge.service.byte_budget import NewestWithin, array_bytes


def _block(kib: int) -> np.ndarray:
    return np.zeros(kib * 1024, np.uint8)


def test_items_beyond_the_budget_are_forgotten_oldest_first() -> None:
    kept = NewestWithin(10 * 1024)
    for kib in (4, 4, 4):
        kept.add(_block(kib))
    assert len(kept) == 2 and kept.held_bytes == 8 * 1024


def test_a_heavier_item_forgets_more_old_items_and_says_how_many() -> None:
    kept = NewestWithin(10 * 1024)
    for _ in range(5):
        kept.add(_block(2))
    assert len(kept) == 5
    assert kept.add(_block(7)) == 4  # 2 + 7 KiB fit, 4 + 7 do not
    assert [item.nbytes for item in kept] == [2 * 1024, 7 * 1024]


def test_the_newest_item_stays_even_alone_over_the_budget() -> None:
    kept = NewestWithin(1024)
    kept.add(_block(1))
    big = _block(5)
    assert kept.add(big) == 1
    assert list(kept) == [big] and kept.held_bytes == 5 * 1024


def test_the_count_bound_forgets_without_counting_against_the_budget() -> None:
    kept = NewestWithin(100 * 1024, max_items=2)
    assert [kept.add(_block(1)) for _ in range(4)] == [0, 0, 0, 0]
    assert len(kept) == 2


def test_dropping_the_oldest_gives_back_their_bytes() -> None:
    kept = NewestWithin(100 * 1024)
    for kib in (1, 2, 3):
        kept.add(_block(kib))
    kept.drop_oldest(2)
    assert kept.held_bytes == 3 * 1024 and kept.oldest().nbytes == 3 * 1024
    kept.drop_oldest(5)
    assert len(kept) == 0 and kept.held_bytes == 0 and kept.oldest() is None


def test_a_frame_sets_bytes_are_its_frames_arrays() -> None:
    frame = Frame("left", "S", 0, 0.0, np.zeros((4, 5, 3), np.float32),
                  intensity=np.zeros((4, 5), np.uint16),
                  images={"left": np.zeros((4, 5), np.uint8)})
    assert array_bytes(FrameSet(0, {"left": frame, "right": frame})) == 2 * (240 + 40 + 20)
    assert array_bytes((1, [np.zeros(3)], None, "text")) == 24


def test_a_budget_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        NewestWithin(0)
