"""Disjoint seed ranges of the sim tasks (recorded so no evaluation seed is ever trained on).

demonstrations       0 .. 999        scripted demonstrations for the SFT base policy
evaluation        1000 .. 1999       full-task evaluation episodes
training        100000 .. 799999     RL episodes: 100000 + 10000 * --seed + i (--seed <= 69);
                                     the Gymnasium envs' unseeded resets draw from it too
held out        800000 .. 999999     the program review (`parts dry-run`, 800000 + i), held-out
                                     local success (900000 + i) and retraining's candidate
                                     selection (950000 + i)

An episode's restages take seeds derived from its own (1000 x the episode's seed + k), so
they stay apart as the episodes do.
"""

from __future__ import annotations

from parts_cli.errors import InputError

SEED_RANGES: dict[str, range] = {
    "demonstrations": range(0, 1000),
    "evaluation": range(1000, 2000),
    "training": range(100_000, 800_000),
    "held_out": range(800_000, 1_000_000),
}


def check_disjoint(ranges: dict[str, range] = SEED_RANGES) -> None:
    """Raise if two named ranges overlap."""
    names = list(ranges)
    for i, first in enumerate(names):
        for second in names[i + 1 :]:
            a, b = ranges[first], ranges[second]
            if max(a.start, b.start) < min(a.stop, b.stop):
                raise ValueError(f"seed ranges {first} and {second} overlap")


def check_seeds(seeds: list[int], purpose: str, where: str = "--seeds") -> list[int]:
    """Every seed must lie in the range of `purpose`; otherwise an input error naming the first."""
    allowed = SEED_RANGES[purpose]
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed not in allowed:
            raise InputError(
                f"{where}: seed {seed!r} is not one of the {purpose} seeds "
                f"({allowed.start}..{allowed.stop - 1}; see parts_cli.backends.sim.seeds)"
            )
    return seeds


check_disjoint()
