"""Import PyBullet without the build banner its C module prints on import."""

from __future__ import annotations

import os
import sys


def _quiet_import():
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # pytest capture, notebooks
        import pybullet  # noqa: PLC0415

        return pybullet
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            import pybullet  # noqa: PLC0415
    finally:
        os.dup2(saved, fd)
        os.close(saved)
    return pybullet


p = _quiet_import()
