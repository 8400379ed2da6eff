"""Pairing of two unsynchronised streams by nearest timestamp.

Used by the CoPeD importer (ground colour with ground depth, ground with aerial) and by anything
that has to align robots whose clocks tick independently.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pairing:
    """Result of :func:`pair_by_stamp`: index pairs and what was left unmatched."""

    pairs: list[tuple[int, int]]
    unmatched_a: list[int]
    unmatched_b: list[int]

    @property
    def matched(self) -> int:
        return len(self.pairs)


def pair_by_stamp(
    stamps_a: Sequence[float], stamps_b: Sequence[float], max_dt: float, offset: float = 0.0
) -> Pairing:
    """Pair each element of stream A with the nearest element of stream B within ``max_dt`` seconds.

    ``offset`` is a known constant clock offset of B relative to A (B's stamp = A's stamp + offset
    for simultaneous events); it is removed before comparing. Pairs are one-to-one: when several A
    stamps pick the same B stamp, the closest one keeps it (ties go to the earlier A) and the others
    are unmatched. Inputs need not be sorted; pairs come out in A's order.
    """
    if max_dt < 0:
        raise ValueError(f"max_dt must be non-negative, got {max_dt}")
    a = np.asarray(stamps_a, dtype=np.float64)
    b = np.asarray(stamps_b, dtype=np.float64) - offset
    if a.size == 0 or b.size == 0:
        return Pairing([], list(range(a.size)), list(range(b.size)))
    order_b = np.argsort(b, kind="stable")
    sb = b[order_b]
    pos = np.searchsorted(sb, a)
    left = np.clip(pos - 1, 0, sb.size - 1)
    right = np.clip(pos, 0, sb.size - 1)
    pick = np.where(np.abs(a - sb[left]) <= np.abs(sb[right] - a), left, right)
    dt = np.abs(a - sb[pick])
    best: dict[int, int] = {}  # b index -> a index
    for i in np.argsort(dt, kind="stable"):  # closest first, ties by A order
        if dt[i] > max_dt:
            break
        j = int(order_b[pick[i]])
        if j not in best:
            best[j] = int(i)
    pairs = sorted((i, j) for j, i in best.items())
    used_a = {i for i, _ in pairs}
    return Pairing(
        pairs=pairs,
        unmatched_a=[i for i in range(a.size) if i not in used_a],
        unmatched_b=[j for j in range(b.size) if j not in best],
    )
