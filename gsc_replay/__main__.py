"""``python -m gsc_replay``: the ``gsc-replay`` command."""

from gsc_replay.cli import entry

if __name__ == "__main__":
    entry()
