"""Network impairments on a unit's datagram stream: loss, duplication, reordering.

Applied in that order, on whole datagrams (as UDP does): a dropped datagram is never sent; a
reordered one swaps places with the next surviving one (so it arrives late); a duplicated one
is sent twice in a row. Pairs of swaps never overlap, so every late datagram is exactly one
place behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ImpairPlan:
    """Wire order of `n` datagrams.

    `order` (M,) datagram indices in send order (duplicates appear twice); `dropped`,
    `duplicated`, `reordered` (n,) bool per datagram (`reordered` = sent after its successor).
    """

    order: np.ndarray
    dropped: np.ndarray
    duplicated: np.ndarray
    reordered: np.ndarray


def plan_impairments(
    n: int,
    *,
    loss: float = 0.0,
    dup: float = 0.0,
    reorder: float = 0.0,
    rng: np.random.Generator | None = None,
) -> ImpairPlan:
    """Draw the fate of `n` datagrams; `loss`, `dup`, `reorder` are probabilities in [0, 1]."""
    for name, p in (("loss", loss), ("dup", dup), ("reorder", reorder)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1], not {p}")
    rng = rng or np.random.default_rng()
    dropped = rng.random(n) < loss
    survivors = np.flatnonzero(~dropped)
    reordered = np.zeros(n, dtype=bool)
    swap = rng.random(len(survivors)) < reorder
    order = survivors.copy()
    last = -2
    for i in np.flatnonzero(swap[:-1]) if len(swap) else ():
        if i == last + 1:
            continue  # the pair before is done: a datagram moves at most one place
        reordered[order[i]] = True
        order[i], order[i + 1] = order[i + 1], order[i]
        last = i
    duplicated = np.zeros(n, dtype=bool)
    twice = rng.random(len(order)) < dup
    duplicated[order[twice]] = True
    order = np.repeat(order, np.where(twice, 2, 1))
    return ImpairPlan(order=order, dropped=dropped, duplicated=duplicated, reordered=reordered)
