"""The lock-free single-producer/single-consumer ring the tick writes one record per period into.

The tick's two calls, :meth:`TelemetryRing.claim` and :meth:`TelemetryRing.commit`, are marked
``@realtime`` (tests/test_hotpath.py walks them); the consumer, :class:`.writer.SessionWriter`,
drains it from a thread of its own.
"""

from __future__ import annotations

from hil.core.hotpath import realtime
from hil.errors import ConfigError
from hil.service.telemetry.layout import RecordLayout


class TelemetryRing:
    """Single-producer (the tick) / single-consumer (the writer) ring of float64 records.

    Tick use (indices computed once, outside the tick)::

        I_THETA = layout.index("theta_rad")
        row = ring.claim()          # preallocated memoryview('d'), len = layout.n
        row[I_THETA] = theta_rad    # ... every field you have; others keep stale values
        ring.commit()

    A claimed row still holds the values of the record written into that slot ``capacity``
    ticks earlier: write every field every tick (fields you have no value for: NaN). Neither
    call allocates a GC-tracked object, blocks, or takes a lock (the GIL orders the counter
    update after the row writes). When the ring is full the record is written to a scratch row and dropped:
    ``overflow`` counts those.

    Args:
        layout: Record layout.
        capacity: Number of records (rows), >= 2. At 1 kHz, 8192 is 8 s of slack.

    Raises:
        ConfigError: Bad capacity.
    """

    __slots__ = (
        "layout",
        "capacity",
        "_buf",
        "_mv",
        "_rows",
        "_scratch",
        "_head",
        "_tail",
        "_slot",
        "_dropping",
        "overflow",
    )

    def __init__(self, layout: RecordLayout, capacity: int = 8192) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise ConfigError(
                f"{capacity!r} is not a valid capacity", key="telemetry.ring_capacity", allowed="integer >= 2"
            )
        self.layout = layout
        self.capacity = capacity
        n = layout.n
        self._buf = bytearray(capacity * layout.record_size)
        self._mv = memoryview(self._buf).cast("d")
        self._rows = [self._mv[i * n : (i + 1) * n] for i in range(capacity)]
        self._scratch = memoryview(bytearray(layout.record_size)).cast("d")
        self._head = 0  # records committed (producer-owned)
        self._tail = 0  # records consumed (consumer-owned)
        self._slot = self._rows[0]
        self._dropping = False
        self.overflow = 0

    # -- producer (tick) --------------------------------------------------------------------

    @realtime
    def claim(self) -> memoryview[float]:
        """Return the row to fill for this tick (allocation-free).

        Returns:
            A ``memoryview`` of ``layout.n`` float64 values.
        """
        head = self._head
        if head - self._tail >= self.capacity:
            self._dropping = True
            return self._scratch
        self._dropping = False
        return self._rows[head % self.capacity]

    @realtime
    def commit(self) -> None:
        """Publish the claimed row (or count it as overflow if the ring was full)."""
        if self._dropping:
            self.overflow += 1
            self._dropping = False
        else:
            self._head += 1

    # -- consumer ---------------------------------------------------------------------------

    @property
    def committed(self) -> int:
        """Records committed since creation."""
        return self._head

    @property
    def consumed(self) -> int:
        """Records taken by the consumer since creation."""
        return self._tail

    def pending(self) -> int:
        """Records committed but not yet consumed."""
        return self._head - self._tail

    def drain(self, max_records: int | None = None) -> tuple[int, bytes]:
        """Take up to ``max_records`` committed records (consumer side, off the tick).

        Returns:
            ``(first_record_index, payload)`` where payload holds the rows in order as raw
            little-endian float64 bytes (possibly empty).
        """
        tail = self._tail
        head = self._head
        n = head - tail
        if max_records is not None:
            n = min(n, max_records)
        if n <= 0:
            return tail, b""
        rs = self.layout.record_size
        cap = self.capacity
        start = tail % cap
        first = min(n, cap - start)
        out = bytes(self._buf[start * rs : (start + first) * rs])
        if first < n:
            out += bytes(self._buf[0 : (n - first) * rs])
        self._tail = tail + n
        return tail, out

    def latest(self) -> dict[str, float] | None:
        """The most recent committed record as a dict (off the tick; may race one write)."""
        head = self._head
        if head == 0:
            return None
        row = self._rows[(head - 1) % self.capacity]
        return dict(zip(self.layout.names, row.tolist(), strict=True))
