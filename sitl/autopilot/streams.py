"""Per-link message-interval scheduler (SET_MESSAGE_INTERVAL semantics), exact in simulation time.

Time is integer microseconds since boot so that a 10 ms interval gives exactly 100 messages per
simulated second however long the run (float seconds would drift). A stream is due at `next_due_us`;
after it is sent the next due time advances by the interval (not from "now"), so the rate is exact as
long as the caller ticks at least as often as the shortest interval; a stream that fell more than one
interval behind (a stalled caller) restarts from now instead of bursting.

Semantics (MAV_CMD_SET_MESSAGE_INTERVAL): interval > 0 sets it, -1 disables, 0 restores the flavour's
default (which may be "off"). A stream set by a request starts at once (first due = request time);
default streams start on the boot-aligned grid (first due = the next multiple of the interval).
"""

from __future__ import annotations

from collections.abc import Mapping

DISABLED = -1
DEFAULT = 0


class StreamScheduler:
    """Which (link, message id) pairs are due at a given time."""

    __slots__ = ("_defaults", "_streams", "next_due_us")

    def __init__(self, default_intervals_us: Mapping[int, int]) -> None:
        for msg_id, interval in default_intervals_us.items():
            if interval <= 0:
                raise ValueError(f"StreamScheduler: default interval for message {msg_id} must be > 0 us")
        self._defaults = dict(default_intervals_us)
        # link -> message id -> [interval_us, next_due_us], each link's dict kept in message-id order
        self._streams: dict[int, dict[int, list[int]]] = {}
        # earliest due time of all streams (None = no stream): read by callers to skip `due` on quiet steps
        self.next_due_us: int | None = None

    def add_link(self, link: int, now_us: int) -> None:
        """A new client endpoint: it gets the default streams (no-op if the link exists)."""
        if link in self._streams:
            return
        streams: dict[int, list[int]] = {}
        for msg_id, interval in self._defaults.items():
            streams[msg_id] = [interval, (now_us // interval + 1) * interval]
        self._streams[link] = dict(sorted(streams.items()))
        self._update_next_due()

    def links(self) -> tuple[int, ...]:
        return tuple(self._streams)

    def set_interval(self, link: int, msg_id: int, interval_us: int, now_us: int) -> None:
        """Apply SET_MESSAGE_INTERVAL on `link` (unknown links are added first)."""
        self.add_link(link, now_us)
        streams = self._streams[link]
        if interval_us == DEFAULT:
            default = self._defaults.get(msg_id)
            if default is None:
                streams.pop(msg_id, None)
            else:
                streams[msg_id] = [default, now_us]
        elif interval_us < 0:
            streams.pop(msg_id, None)
        else:
            streams[msg_id] = [interval_us, now_us]
        self._streams[link] = dict(sorted(streams.items()))
        self._update_next_due()

    def _update_next_due(self) -> None:
        self.next_due_us = min(
            (entry[1] for streams in self._streams.values() for entry in streams.values()), default=None
        )

    def interval_us(self, link: int, msg_id: int) -> int:
        """Current interval on `link`, or -1 when the stream is off (MESSAGE_INTERVAL semantics)."""
        entry = self._streams.get(link, {}).get(msg_id)
        return DISABLED if entry is None else entry[0]

    def due(self, now_us: int) -> list[tuple[int, int]]:
        """(link, message id) pairs to send now, advancing their schedule; ordered by link, then message id."""
        out: list[tuple[int, int]] = []
        if self.next_due_us is None or now_us < self.next_due_us:
            return out  # the common case: nothing due this tick
        for link, streams in self._streams.items():
            for msg_id, entry in streams.items():
                if now_us >= entry[1]:
                    out.append((link, msg_id))
                    entry[1] += entry[0]
                    if entry[1] <= now_us:
                        entry[1] = now_us + entry[0]
        self._update_next_due()
        return out
