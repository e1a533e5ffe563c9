"""Seed sets as the command line writes them: ``5``, ``0-19``, ``0,3,7`` or a mix (``0-4,9``).

One syntax for every command that takes ``--seeds``. Data only: imports nothing of gsc-replay but its errors.
A range is counted from its end points before it is expanded, so an absurd one (``0-999999999``) is refused
without building it.
"""

from __future__ import annotations

from gsc_replay.errors import ConfigError

MAX_SEED = 2**32 - 1
"""Largest seed (numpy's SeedSequence takes any whole number; recorders bound theirs further)."""
MAX_SEEDS = 10_000
"""Most seeds one set may name (a replay of 10 000 channel realisations is already hours)."""


def parse_seed_set(spec: str, max_count: int = MAX_SEEDS) -> tuple[int, ...]:
    """``"0-4"``, ``"0,3,7"``, ``"5"`` or a mix to the sorted distinct seeds.

    Raises:
        ConfigError: not of that form, a seed below 0 or above :data:`MAX_SEED`, a reversed range, or more
            than ``max_count`` seeds.
    """
    hint = "give seeds like 5, 0-19 or 0,3,7 (whole numbers >= 0)"
    ranges: list[tuple[int, int]] = []
    for raw in str(spec).split(","):
        part = raw.strip()
        lo_s, dash, hi_s = part.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if dash else lo
        except ValueError:
            raise ConfigError(f"bad seed set {spec!r}; {hint}") from None
        if lo_s.strip() != lo_s or hi_s.strip() != hi_s or lo < 0 or hi > MAX_SEED or hi < lo:
            raise ConfigError(f"bad seed set {spec!r}; {hint}, ranges low-high up to {MAX_SEED}")
        ranges.append((lo, hi))
    count = sum(hi - lo + 1 for lo, hi in ranges)  # an upper bound on the distinct seeds, before expanding
    if count > max_count:
        raise ConfigError(f"seed set {spec!r} names {count} seeds; at most {max_count} are allowed")
    return tuple(sorted({s for lo, hi in ranges for s in range(lo, hi + 1)}))


def format_seed_set(seeds: list[int] | tuple[int, ...]) -> str:
    """The shortest form :func:`parse_seed_set` reads back: ``0-4`` for a run, else ``0,3,7``."""
    seeds = list(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(str(s) for s in seeds)
