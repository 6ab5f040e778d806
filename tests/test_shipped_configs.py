"""The shipped TOML files: the packaged default is the repository's `service.toml`, and
every table of every shipped config, the examples commented in them included, validates
against the typed config (so a renamed key cannot survive in a file users copy)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from pydantic import ValidationError

from edge.config import DEFAULT_CONFIG_PATH, Config, load_config, merge_site

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = [ROOT / "service.toml", ROOT / "deploy" / "service.toml",
           *sorted((ROOT / "examples").glob("*.toml"))]


def commented_examples(path: Path) -> list[str]:
    """The TOML tables written as comments in a shipped file: a "#   [table]" line and
    the "#   key = value" lines right below it."""
    blocks: list[str] = []
    current: list[str] | None = None
    for line in [*path.read_text(encoding="utf-8").splitlines(), ""]:
        match = re.match(r"#   (\S.*)$", line)
        if match and match.group(1).startswith("["):
            current = [match.group(1)]
        elif match and current is not None:
            current.append(match.group(1))
        elif current is not None:
            blocks.append("\n".join(current))
            current = None
    return blocks


def test_the_packaged_default_is_the_repository_service_toml() -> None:
    packaged = ROOT / "edge" / "service.toml"
    assert packaged.is_symlink(), "edge/service.toml must be a link to ../service.toml"
    assert packaged == DEFAULT_CONFIG_PATH
    assert DEFAULT_CONFIG_PATH.resolve() == (ROOT / "service.toml").resolve()


@pytest.mark.parametrize("path", SHIPPED, ids=lambda path: str(path.relative_to(ROOT)))
def test_every_shipped_config_validates(path: Path) -> None:
    load_config(path)  # unknown keys, wrong types and ranges raise ConfigError


def test_every_example_commented_in_a_shipped_config_validates() -> None:
    examples = {path: commented_examples(path) for path in SHIPPED}
    assert sum(len(found) for found in examples.values()) >= 2  # a blaze, a stereo pair
    defaults = tomllib.loads(DEFAULT_CONFIG_PATH.read_text(encoding="utf-8"))
    for path, found in examples.items():
        for text in found:
            try:
                Config.model_validate(merge_site(defaults, tomllib.loads(text)))
            except ValidationError as exc:
                pytest.fail(f"{path.relative_to(ROOT)}: commented example {text!r}: {exc}")
