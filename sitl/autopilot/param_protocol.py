"""The PARAM protocol of the emulated autopilot over its links, on a `ParamTable` (sitl/autopilot/params.py).

- PARAM_REQUEST_LIST: every parameter, by index, to the link that asked; paced at `per_tick` PARAM_VALUEs per link
  per physics step (1 kHz), as a real autopilot spreads them over its scheduler instead of flooding the link.
- PARAM_REQUEST_READ: one PARAM_VALUE to the link that asked, by index (param_index >= 0) or by name; an unknown
  one is not answered (ArduPilot and PX4 stay silent).
- PARAM_SET: the value is set (the table clamps and coerces it) and announced on every link; an unknown name or a
  refused value is not answered.
- `announce(name)`: a value the autopilot changed itself (ArduPilot's MOT_THST_HOVER learning, its statistics),
  announced on every link.

The flavours differ in two ways, given at construction: `bytewise` (PX4 carries integer parameters' bytes in the
float field; ArduPilot casts them) and `index_always` (PX4 reports a parameter's index in every PARAM_VALUE;
ArduPilot says -1 when it answers by name). `values()` is every value by name, re-read only after the table changed
(per-name lookups in every 400 Hz loop cost more than the loop's arithmetic).
"""

from __future__ import annotations

import collections

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.autopilot.params import ParamTable, ParamValue, decode_bytewise, encode_bytewise
from sitl.autopilot.types import Outgoing

MAVLinkMessage = mavlink.MAVLink_message
AUTOPILOT_COMPONENT = 1


class ParamProtocol:
    """PARAM_REQUEST_LIST / _READ / PARAM_SET answers for one autopilot (component 1) over its links."""

    def __init__(self, table: ParamTable, *, bytewise: bool, index_always: bool, per_tick: int = 1) -> None:
        if per_tick < 1:
            raise ValueError(f"ParamProtocol: per_tick = {per_tick!r}; at least 1")
        self.table = table
        self.bytewise = bytewise
        self.index_always = index_always
        self.per_tick = per_tick
        self._queues: dict[int, collections.deque[int]] = {}
        self.pending = False  # some link's PARAM_REQUEST_LIST is not fully answered
        self._cache: dict[str, float] = {}
        self._cache_key: tuple[ParamTable, int] | None = None

    def add_link(self, link: int) -> None:
        self._queues.setdefault(link, collections.deque())

    def values(self) -> dict[str, float]:
        """Every parameter value by name (the same dict until the table changes: do not mutate it)."""
        table = self.table
        key = (table, table.version)
        if key != self._cache_key:
            self._cache, self._cache_key = table.snapshot(), key
        return self._cache

    def request_list(self, link: int) -> None:
        """A PARAM_REQUEST_LIST on `link`: every parameter queued for it (answered by `send_queued`)."""
        self.add_link(link)
        self._queues[link].extend(range(self.table.count))
        self.pending = True

    def request_read(self, msg: MAVLinkMessage, link: int) -> list[Outgoing]:
        table = self.table
        pv = table.by_index(msg.param_index) if msg.param_index >= 0 else table.by_name(msg.param_id)
        return [] if pv is None else [Outgoing(self.value_message(pv), AUTOPILOT_COMPONENT, link)]

    def set(self, msg: MAVLinkMessage) -> tuple[str | None, list[Outgoing]]:
        """A PARAM_SET: (the name set or None, the announcement on every link)."""
        table = self.table
        name = msg.param_id
        if name not in table:
            return None, []  # ArduPilot and PX4 ignore an unknown name
        d = table.definition(name)
        value = decode_bytewise(msg.param_value, d.mav_type) if self.bytewise else msg.param_value
        pv = table.set(name, value)
        if pv is None:
            return None, []
        return name, [Outgoing(self.value_message(pv), AUTOPILOT_COMPONENT, None)]

    def announce(self, name: str) -> Outgoing:
        """The current value of `name` on every link (KeyError for a name the table does not have)."""
        pv = self.table.by_name(name)
        if pv is None:
            raise KeyError(name)
        return Outgoing(self.value_message(pv), AUTOPILOT_COMPONENT, None)

    def send_queued(self, out: list[Outgoing]) -> None:
        """This step's share of the PARAM_REQUEST_LIST answers: `per_tick` PARAM_VALUEs per link, appended to `out`."""
        for link, queue in self._queues.items():
            for _ in range(min(self.per_tick, len(queue))):
                pv = self.table.by_index(queue.popleft())
                if pv is not None:
                    out.append(Outgoing(self.value_message(pv), AUTOPILOT_COMPONENT, link))
        self.pending = any(self._queues.values())

    def value_message(self, pv: ParamValue) -> MAVLinkMessage:
        """The PARAM_VALUE of `pv` as this autopilot encodes it."""
        index = self.table.index_of(pv.name) if self.index_always else pv.index
        value = encode_bytewise(pv.value, pv.mav_type) if self.bytewise else float(pv.value)
        return mavlink.MAVLink_param_value_message(pv.name.encode("ascii"), value, int(pv.mav_type), pv.count, index)
