"""The documented examples, read from the docs that show them: a block marked
``<!-- example: NAME -->`` followed by a ```python fence. The tests run these texts, so the docs
cannot drift from what is tested."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def example(name: str, doc: str = "README.md") -> str:
    """The Python source of the example ``name`` in ``doc`` (relative to the repository root)."""
    text = (ROOT / doc).read_text()
    found = re.findall(r"<!-- example: " + re.escape(name) + r" -->\s*```python\n(.*?)```", text, flags=re.S)
    assert len(found) == 1, f"{doc}: expected one example marked '<!-- example: {name} -->', found {len(found)}"
    return found[0]
