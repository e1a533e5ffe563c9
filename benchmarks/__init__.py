"""Benchmarks: each prints its figures as JSON beside the reference measured in the same run."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def emit(module: str, argv: list[str] | None, figures: dict[str, Any], out: Path | None) -> None:
    """Print ``figures`` as JSON headed by the command (``python -m MODULE ARGS``) and the provenance (revision,
    versions, machine, time), and write the same text to ``out`` when given."""
    from gsc_replay.provenance import provenance

    doc = {"command": " ".join([f"python -m {module}", *(argv if argv is not None else sys.argv[1:])]),
           "provenance": provenance(when=True), **figures}
    text = json.dumps(doc, indent=1)
    if out is not None:
        out.write_text(text + "\n")
    print(text)
