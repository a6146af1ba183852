"""Which arm holds which common element: one owner array plus, per arm, its sorted elements.

``owner[e] == i`` means arm ``i`` has element ``e`` reserved; ``FREE`` (-1) means nobody does.
Reservations of different arms are disjoint by construction (one owner per element); the
planner only ever reserves elements that are free or already its own.

Every operation costs in proportion to the elements it is given or the arm holds, never to
the size of the grid: a derived common workspace holds 0.3-1 M elements, of which an arm holds
a few hundred.  The owner array answers "who holds e" in O(1); the per-arm sorted index arrays
answer "what does arm i hold" without scanning it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cospace.server.core import intsets

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

FREE = -1


class ReservationTable:
    """Owner of every common element (``count`` of them).

    ``owner`` (count,) is public for reading; change it only through :meth:`reserve` and
    :meth:`keep_only`, which keep the per-arm index arrays in step.
    """

    def __init__(self, count: int) -> None:
        self.owner = np.full(count, FREE, dtype=np.int16)
        self._held: dict[int, IntArray] = {}
        self._version: dict[int, int] = {}

    def version(self, arm: int) -> int:
        """A number that changes whenever ``arm``'s reservation changes (for memoising)."""
        return self._version.get(arm, 0)

    def of(self, arm: int) -> IntArray:
        """Sorted flat indices reserved by ``arm`` (read-only)."""
        held = self._held.get(arm)
        return held if held is not None else intsets.EMPTY

    def count_of(self, arm: int) -> int:
        """Number of elements reserved by ``arm``."""
        return int(self.of(arm).size)

    def blockers(self, arm: int, elements: IntArray) -> tuple[int, ...]:
        """Arms other than ``arm`` holding any of ``elements`` (sorted)."""
        if elements.size == 0:
            return ()
        o = self.owner[elements]
        others = o[(o != FREE) & (o != arm)]
        if others.size == 0:
            return ()
        return tuple(int(v) for v in np.flatnonzero(np.bincount(others.astype(np.int64))))

    def blocked_elements(self, arm: int, elements: IntArray) -> BoolArray:
        """Mask over ``elements``: held by an arm other than ``arm``."""
        o = self.owner[elements]
        return np.asarray((o != FREE) & (o != arm))

    def is_free_for(self, arm: int, elements: IntArray) -> bool:
        """True when no other arm holds any of ``elements``."""
        if elements.size == 0:
            return True
        o = self.owner[elements]
        return bool(np.all((o == FREE) | (o == arm)))

    def reserve(self, arm: int, elements: IntArray) -> None:
        """Add ``elements`` to ``arm``'s reservation; they must be free or its own."""
        if not self.is_free_for(arm, elements):
            raise RuntimeError(
                f"arm {arm} reserving elements held by {self.blockers(arm, elements)}"
            )
        if elements.size == 0:
            return
        self.owner[elements] = arm
        held = intsets.union(self.of(arm), np.asarray(elements, dtype=np.int64))
        held.setflags(write=False)
        if held.size != self.of(arm).size:
            self._version[arm] = self.version(arm) + 1
        self._held[arm] = held

    def keep_only(self, arm: int, keep: IntArray) -> int:
        """Free every element of ``arm`` not in ``keep`` (any order, repeats allowed); returns
        how many were freed."""
        held = self.of(arm)
        if held.size == 0:
            return 0
        stay = (
            intsets.member(held, intsets.unique(keep))
            if keep.size
            else np.zeros(held.size, dtype=np.bool_)
        )
        freed = held[~stay]
        if freed.size == 0:
            return 0
        self.owner[freed] = FREE
        kept = held[stay]
        kept.setflags(write=False)
        self._held[arm] = kept
        self._version[arm] = self.version(arm) + 1
        return int(freed.size)

    def contains(self, arm: int, elements: IntArray) -> bool:
        """True when ``arm`` holds every one of ``elements``."""
        return bool((self.owner[elements] == arm).all()) if elements.size else True
