"""The seed families of the evaluation protocol (SPEC §9).

A family is a scenario seed; episode e of it is the world drawn from
``numpy.random.default_rng([seed, e])`` (``PolygonCrowdEnv``), so a cell is fully determined by
(scenario, robots, seed, episode).

- **training**: seed 0 (``TrainConfig.seed``; any seed outside the families below is allowed).
- **validation**: 1000 and 2000. Every choice (defaults, checkpoints, thresholds) is made here.
- **paper**: 100, the paper's evaluation seed. Reported for the comparison with the paper, but
  it was looked at while defaults were chosen, so it is not clean.
- **test**: 9000, frozen. No decision looks at it: every headline table is reported on it
  beside seed 100. A change that needs a new test freezes a new family and says so.
"""

from __future__ import annotations

TRAIN_SEED = 0
VALIDATION_SEEDS = (1000, 2000)
PAPER_SEED = 100
TEST_SEED = 9000

FAMILIES = {"train": TRAIN_SEED, "validation": VALIDATION_SEEDS[0],
            "validation2": VALIDATION_SEEDS[1], "paper": PAPER_SEED, "test": TEST_SEED}
# Seeds no training run may draw its worlds from.
HELD_OUT = (*VALIDATION_SEEDS, PAPER_SEED, TEST_SEED)


def resolve_seed(seed: int | str) -> int:
    """A seed given as an int (or its string) or a family name of ``FAMILIES``."""
    if isinstance(seed, bool):
        raise ValueError(f"seed={seed!r} must be an int >= 0 or one of {sorted(FAMILIES)}")
    if isinstance(seed, str):
        if seed in FAMILIES:
            return FAMILIES[seed]
        try:
            seed = int(seed)
        except ValueError:
            raise ValueError(f"seed={seed!r} must be an int >= 0 or one of "
                             f"{sorted(FAMILIES)}") from None
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed={seed!r} must be an int >= 0 or one of {sorted(FAMILIES)}")
    return seed


def family_of(seed: int) -> str:
    """The family name of a seed (``"train"`` for any seed outside the held-out ones)."""
    for name, value in FAMILIES.items():
        if value == seed and name != "train":
            return "validation" if name.startswith("validation") else name
    return "train"


__all__ = ["FAMILIES", "HELD_OUT", "PAPER_SEED", "TEST_SEED", "TRAIN_SEED", "VALIDATION_SEEDS",
           "family_of", "resolve_seed"]
