"""Another revision's package beside this checkout's, for benchmarks that compare the two in the same run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def unpack(revision: str, dest: str | Path, *paths: str) -> None:
    """Write ``paths`` (e.g. ``gsc_replay``) as they are at git ``revision`` into the directory ``dest``."""
    archive = subprocess.run(["git", "archive", revision, *paths], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def import_from(package_dir: str) -> None:
    """Make this process import ``gsc_replay`` from ``package_dir`` (an :func:`unpack`'ed revision); call it before
    the first import of the package."""
    # an editable install's finder would hand out this checkout's package: drop it for the reference's
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    sys.path.insert(0, package_dir)
