"""docs/layout.md, the map of every module, names each module of the packages and tools: a
module added without a line there fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("controller/law", "controller/node", "controller/identify", "plant_emulator", "hil",
            "dbc", "tools")


def _named() -> tuple[set[str], tuple[str, ...]]:
    text = (ROOT / "docs" / "layout.md").read_text(encoding="utf-8")
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    families = tuple(f"{stem}_" for stem in re.findall(r"([a-z_]+)_\*", text))
    return words, families


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_of_the_package_is_on_the_map(package: str) -> None:
    words, families = _named()
    missing = [f.stem for f in sorted((ROOT / package).glob("*.py"))
               if f.stem not in ("__init__", "__main__") and f.stem not in words
               and not f.stem.startswith(families)]
    assert not missing, f"docs/layout.md does not name {package}/: {', '.join(missing)}"
