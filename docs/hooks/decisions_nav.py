"""MkDocs hook: every design decision record (docs/decisions/NNNN-*.md) is listed in the navigation, in id order.

The nav in mkdocs.yml names the section's index page; the records after it are found here, so a new record
appears in the site without editing mkdocs.yml (and strict mode would otherwise fail on a page left out of the
nav).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

SECTION = "Design decisions"
RECORD = re.compile(r"^\d{4}-[a-z0-9-]+\.md$")


def records(docs_dir: str) -> list[str]:
    """The records' paths relative to the docs directory, in id order."""
    return sorted(f"decisions/{p.name}" for p in (Path(docs_dir) / "decisions").iterdir() if RECORD.match(p.name))


def on_config(config: Any, **_: Any) -> Any:
    """MkDocs event: put every record into the nav's decisions section, after the entries it already names."""
    for entry in config["nav"] or []:
        if isinstance(entry, dict) and SECTION in entry:
            pages = entry[SECTION]
            named = {p if isinstance(p, str) else next(iter(p.values())) for p in pages}
            pages[1:1] = [r for r in records(config["docs_dir"]) if r not in named]
            return config
    raise RuntimeError(f"mkdocs.yml's nav has no {SECTION!r} section for the decision records")
