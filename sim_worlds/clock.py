"""Each robot's own clock: a constant offset, per-frame jitter and dropped frames.

Both cameras render the same simulation state at the frame's reference time; what differs is
the stamp each robot writes (its clock's reading) and whether its frame arrived at all, so that
pairing by stamp is exercised as with real, unsynchronised bags.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class AgentClock:
    offset: float = 0.0  # s, constant clock offset
    jitter: float = 0.003  # s, std of per-frame stamp noise
    drop: float = 0.02  # probability that a frame is lost

    def as_dict(self) -> dict:
        return asdict(self)

    def stamps(self, times: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, kept) for reference ``times``."""
        stamps = times + self.offset + self.jitter * rng.standard_normal(len(times))
        kept = rng.random(len(times)) >= self.drop
        return stamps, kept


#: Defaults: the drone's clock runs 12 ms ahead (within the 1/30 s pairing tolerance).
DEFAULT_CLOCKS = {"ground": AgentClock(0.0, 0.003, 0.02), "drone": AgentClock(0.012, 0.004, 0.03)}
