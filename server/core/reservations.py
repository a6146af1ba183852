"""Which arm holds which common element: one owner array plus, per arm, its sorted elements.

``owner[e] == i`` means arm ``i`` has element ``e`` reserved; ``FREE`` (-1) means nobody does.
Reservations of different arms are disjoint by construction (one owner per element); the
planner only ever reserves elements that are free or already its own.

Every operation costs in proportion to the elements it is given or the arm holds, never to
the size of the grid: a derived common workspace holds 0.3-1 M elements, of which an arm holds
a few hundred.  The owner array answers "who holds e" in O(1); the per-arm sorted index arrays
answer "what does arm i hold" without scanning it.  :meth:`ReservationTable.keep_only`, called
on every report of a moving arm, marks what to keep in a preallocated stamp array over the
elements and looks the arm's elements up in it: no sort and no binary search per report.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cospace.server.core import intsets

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

FREE = -1

_STAMP_MAX = np.iinfo(np.uint16).max


class ReservationTable:
    """Owner of every common element (``count`` of them).

    ``owner`` (count,) is public for reading; change it only through :meth:`reserve` and
    :meth:`keep_only`, which keep the per-arm index arrays in step.
    """

    def __init__(self, count: int) -> None:
        self.owner = np.full(count, FREE, dtype=np.int16)
        self._held: dict[int, IntArray] = {}
        self._version: dict[int, int] = {}
        self._mark = np.zeros(count, dtype=np.uint16)
        """Scratch of :meth:`keep_only`: ``_mark[e] == _stamp`` marks ``e`` kept in this call
        (a new stamp per call, so the array is cleared only on wrap-around, once every 65 535
        calls; ``uint16``: no larger than ``owner``)."""
        self._stamp = 0
        self.generation = 0
        """A number that changes whenever any element's owner changes (for memoising what
        depends on ``owner``: read it, never set it)."""
        self._kept: dict[int, tuple[int, tuple[IntArray, ...]]] = {}
        """Per arm, (version, ``keep`` arrays) of its last :meth:`keep_only` whose arrays were
        all read-only: the same arrays again, with the reservation unchanged since, free
        nothing (a held or standing arm's repeated reports)."""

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
            self.generation += 1
        self._held[arm] = held

    def keep_only(self, arm: int, *keep: IntArray) -> int:
        """Free every element of ``arm`` not in any of the ``keep`` arrays (flat indices in
        ``0 .. count - 1``, any order, repeats allowed); returns how many were freed.

        The kept elements are marked with a fresh stamp in a preallocated array (no sort, no
        set operation), and what ``arm`` holds is looked up in it: the cost is the sizes of
        ``keep`` and of the reservation; the arm's index array is replaced only when something
        is freed."""
        held = self.of(arm)
        if held.size == 0:
            return 0
        last = self._kept.get(arm)
        if (
            last is not None
            and last[0] == self.version(arm)
            and len(last[1]) == len(keep)
            and all(a is b for a, b in zip(last[1], keep, strict=True))
        ):
            return 0  # it holds a subset of these (unchanged) arrays already
        if self._stamp == _STAMP_MAX:  # wrap-around: no stale mark may equal a new stamp
            self._mark.fill(0)
            self._stamp = 0
        self._stamp += 1
        stamp = self._stamp
        mark = self._mark
        for k in keep:
            mark[k] = stamp
        stay = mark[held] == stamp
        freed = 0
        if not stay.all():
            lost = held[~stay]
            self.owner[lost] = FREE
            kept = held[stay]
            kept.setflags(write=False)
            self._held[arm] = kept
            self._version[arm] = self.version(arm) + 1
            self.generation += 1
            freed = int(lost.size)
        if all(not k.flags.writeable for k in keep):
            self._kept[arm] = (self.version(arm), keep)
        else:
            self._kept.pop(arm, None)
        return freed

    def contains(self, arm: int, elements: IntArray) -> bool:
        """True when ``arm`` holds every one of ``elements``."""
        return bool((self.owner[elements] == arm).all()) if elements.size else True
