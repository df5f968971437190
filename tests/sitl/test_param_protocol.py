"""The emulated autopilot's PARAM protocol on its own (sitl/autopilot/param_protocol.py; the flavours' wire tests
show it through them): paced lists per link, reads, sets announced everywhere, the flavours' two encodings."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.autopilot.param_protocol import ParamProtocol
from sitl.autopilot.params import (
    ARDUPILOT_PARAMS,
    NO_INDEX,
    PX4_PARAMS,
    MavParamType,
    ParamTable,
    decode_bytewise,
    encode_bytewise,
)

MAV = mavlink.MAVLink(None, 255, 190)


def ardupilot() -> ParamProtocol:
    return ParamProtocol(ParamTable(ARDUPILOT_PARAMS), bytewise=False, index_always=False)


def read(name: str = "", index: int = -1) -> mavlink.MAVLink_message:
    return MAV.param_request_read_encode(1, 1, name.encode(), index)


def param_set(name: str, value: float, mav_type: int = mavlink.MAV_PARAM_TYPE_REAL32) -> mavlink.MAVLink_message:
    return MAV.param_set_encode(1, 1, name.encode(), value, mav_type)


def test_a_list_is_answered_per_link_paced_and_in_index_order() -> None:
    pp = ParamProtocol(ParamTable(ARDUPILOT_PARAMS), bytewise=False, index_always=False, per_tick=2)
    n = pp.table.count
    pp.request_list(0)
    pp.request_list(3)  # a link it had not heard of yet
    assert pp.pending
    steps: list[list] = []
    while pp.pending:
        out: list = []
        pp.send_queued(out)
        steps.append(out)
        assert len(steps) <= n, "never finished"
    assert all(len(out) <= 4 for out in steps)  # 2 per link per step
    for link in (0, 3):
        sent = [o.msg for out in steps for o in out if o.link == link]
        assert [m.param_index for m in sent] == list(range(n))
        assert all(m.param_count == n and m.get_type() == "PARAM_VALUE" for m in sent)
    assert {o.component for out in steps for o in out} == {1}
    with pytest.raises(ValueError, match="per_tick"):
        ParamProtocol(ParamTable(ARDUPILOT_PARAMS), bytewise=False, index_always=False, per_tick=0)


def test_a_read_by_name_or_index_answers_the_link_that_asked_and_an_unknown_one_is_not_answered() -> None:
    pp = ardupilot()
    (by_name,) = pp.request_read(read("MOT_THST_HOVER"), 2)
    assert by_name.link == 2 and by_name.msg.param_id == "MOT_THST_HOVER"
    assert by_name.msg.param_value == pytest.approx(0.39) and by_name.msg.param_index == NO_INDEX  # ArduPilot
    i = pp.table.index_of("GUID_OPTIONS")
    (by_index,) = pp.request_read(read(index=i), 1)
    assert by_index.msg.param_id == "GUID_OPTIONS" and by_index.msg.param_index == i
    assert pp.request_read(read("NO_SUCH_PARAM"), 1) == [] and pp.request_read(read(index=10**4), 1) == []


def test_a_set_changes_the_value_is_announced_on_every_link_and_refreshes_the_values() -> None:
    pp = ardupilot()
    before = pp.values()
    assert before is pp.values()  # cached while the table is unchanged
    name, out = pp.set(param_set("GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32))
    assert name == "GUID_OPTIONS" and len(out) == 1 and out[0].link is None
    assert out[0].msg.param_value == 8.0 and pp.values()["GUID_OPTIONS"] == 8.0 and before["GUID_OPTIONS"] == 0.0
    assert pp.set(param_set("NO_SUCH_PARAM", 1.0)) == (None, [])
    pp.table.set_internal("MOT_THST_HOVER", 0.41)  # the autopilot's own learning, announced by it
    announced = pp.announce("MOT_THST_HOVER")
    assert announced.link is None and announced.msg.param_value == pytest.approx(0.41)
    with pytest.raises(KeyError):
        pp.announce("NO_SUCH_PARAM")


def test_px4_carries_integers_bytewise_and_always_reports_the_index() -> None:
    pp = ParamProtocol(ParamTable(PX4_PARAMS), bytewise=True, index_always=True)
    (msg,) = [o.msg for o in pp.request_read(read("MAV_SYS_ID"), 0)]
    assert msg.param_index == pp.table.index_of("MAV_SYS_ID")  # by name, yet the index
    assert msg.param_value != 1.0 and decode_bytewise(msg.param_value, msg.param_type) == 1.0
    name, out = pp.set(param_set("MAV_SYS_ID", encode_bytewise(7.0, MavParamType.INT32), msg.param_type))
    assert name == "MAV_SYS_ID" and pp.values()["MAV_SYS_ID"] == 7.0
    assert decode_bytewise(out[0].msg.param_value, out[0].msg.param_type) == 7.0
