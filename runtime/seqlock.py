"""The lock-free records the rig's processes share: a seqlock block and a ring of sequence-stamped slots.

Both have one writer and never block it: a `SeqlockBlock`'s sequence number is odd while a write is in
progress (readers copy and retry when it changed under them); each slot of a `SeqRing` carries the sequence
number of the record in it, so a reader detects records overwritten before it got to them.

A record is published by plain stores (seq odd, payload, seq even), which relies on the store order of x86-64
(total store order); the rig computer is x86-64.
"""

from __future__ import annotations

import numpy as np


def align64(n: int) -> int:
    """`n` bytes rounded up to a whole number of 64-byte cache lines."""
    return (n + 63) // 64 * 64


class SeqlockBlock:
    """One record of a structured dtype whose first field `seq` (int64) is even when the record is stable."""

    def __init__(self, buf: memoryview, offset: int, dtype: np.dtype):
        self._arr = np.ndarray((1,), dtype, buf, offset)
        self._seq = self._arr["seq"]
        self.dtype = dtype

    @property
    def seq(self) -> int:
        return int(self._seq[0])

    def write(self, record: np.ndarray) -> int:
        """Publish `record` (a 1-element array of the block's dtype; its `seq` is overwritten); the new seq."""
        s = int(self._seq[0]) + 1
        self._seq[0] = s
        record["seq"][0] = s
        self._arr[0] = record[0]
        self._seq[0] = s + 1
        record["seq"][0] = s + 1
        return s + 1

    def read(self, tries: int = 1000) -> np.ndarray | None:
        """A consistent copy (1-element array), or None when every try met a write in progress."""
        for _ in range(tries):
            s1 = int(self._seq[0])
            if s1 & 1:
                continue
            copy = self._arr.copy()
            if int(self._seq[0]) == s1:
                return copy
        return None

    def read_if_new(self, last_seq: int) -> np.ndarray | None:
        """One non-blocking try for the loop: a consistent copy when the seq moved past `last_seq`, else None."""
        s1 = int(self._seq[0])
        if s1 == last_seq or s1 & 1:
            return None
        copy = self._arr.copy()
        return copy if int(self._seq[0]) == s1 else None


class SeqRing:
    """A ring of `capacity` slots of a structured dtype with a `seq` field; one writer, any number of readers.

    The writer stamps each slot -1 while it fills it and then with the record's sequence number (0, 1, 2, ...);
    `head` (the next sequence number) follows. A reader keeps its own cursor and gets, for each read, the
    records it had not seen plus how many were overwritten before it could copy them.
    """

    def __init__(self, buf: memoryview, offset: int, dtype: np.dtype, capacity: int):
        self._head = np.ndarray((1,), np.int64, buf, offset)
        self.slots = np.ndarray((capacity,), dtype, buf, offset + 64)
        self._slot_seq = self.slots["seq"]
        self.capacity = capacity
        self.dtype = dtype

    @staticmethod
    def nbytes(dtype: np.dtype, capacity: int) -> int:
        return 64 + align64(dtype.itemsize * capacity)

    @property
    def head(self) -> int:
        """Sequence number the next record will get (= records written so far)."""
        return int(self._head[0])

    def init(self) -> None:
        self._slot_seq[:] = -1
        self._head[0] = 0

    def slot_for_write(self) -> tuple[int, int]:
        """(sequence number, slot index) of the next record; the slot is marked in progress. Then `commit`."""
        n = int(self._head[0])
        i = n % self.capacity
        self._slot_seq[i] = -1
        return n, i

    def commit(self, n: int, i: int) -> None:
        self._slot_seq[i] = n
        self._head[0] = n + 1

    def write(self, record: np.ndarray) -> int:
        """Append a 1-element record (its `seq` is set here); its sequence number."""
        n, i = self.slot_for_write()
        record["seq"][0] = -1
        self.slots[i] = record[0]
        self.commit(n, i)
        return n

    def read(self, cursor: int, max_records: int | None = None) -> tuple[np.ndarray, int, int]:
        """Records with sequence numbers from `cursor` on: (records, next cursor, records lost to overwriting)."""
        head = int(self._head[0])
        start = max(cursor, head - self.capacity, 0)
        lost = start - cursor if cursor < start else 0
        if max_records is not None:
            head = min(head, start + max_records)
        if head <= start:
            return self.slots[:0].copy(), max(cursor, start), lost
        idx = np.arange(start, head) % self.capacity
        copy = self.slots[idx]
        expected = np.arange(start, head)
        ok = (copy["seq"] == expected) & (self._slot_seq[idx] == expected)
        if not ok.all():
            # the oldest slots were overwritten (or are being written) while we copied: keep the newer tail
            first_good = int(np.nonzero(~ok)[0].max()) + 1
            lost += first_good
            copy = copy[first_good:]
        return copy, head, lost
