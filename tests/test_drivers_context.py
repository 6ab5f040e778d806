"""The sensors' shared context: one object per key, cleanups last first on close."""

from __future__ import annotations

from drivers.context import SensorContext


def test_a_shared_object_is_created_once_and_cleaned_up_last_first_on_close() -> None:
    closed: list[str] = []
    created: list[str] = []

    def make(key: str) -> str:
        created.append(key)
        context.exit_stack.callback(closed.append, key)
        return f"object {key}"

    with SensorContext(start_monotonic_s=12.5) as context:
        assert context.shared("a", lambda: make("a")) == "object a"
        assert context.shared("a", lambda: make("a")) == "object a"
        context.shared("b", lambda: make("b"))
        assert created == ["a", "b"] and context.holds("a")
        assert context.start_monotonic_s == 12.5 and context.strike is None
    assert closed == ["b", "a"]
    assert not context.holds("a")
