"""The companion's own messages (companion/mavlink/messages.py), encoded to MAVLink 2 bytes and parsed back by
pymavlink as the autopilot or a ground station would."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink import messages as msgs


def _wire(*built: object) -> list[object]:
    """Pack with one MAVLink object (as the link does) and parse the bytes back with another."""
    tx, rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=191), mavlink.MAVLink(None)
    data = b"".join(m.pack(tx) for m in built)  # type: ignore[attr-defined]
    return rx.parse_buffer(data) or []


def test_command_ack_accepted_and_unsupported() -> None:
    mav = mavlink.MAVLink(None)
    yes, no = _wire(msgs.command_ack(mav, 31010, True, 255, 190), msgs.command_ack(mav, 176, False, 255, 190))
    assert (yes.command, yes.result, yes.target_system, yes.target_component) == (31010, 0, 255, 190)
    assert (no.command, no.result) == (176, mavlink.MAV_RESULT_UNSUPPORTED)


def test_do_set_servo_to_the_autopilot() -> None:
    (m,) = _wire(msgs.do_set_servo(mavlink.MAVLink(None), (1, 1), 9, 1725))
    assert m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_SERVO == 183
    assert (m.target_system, m.target_component, m.param1, m.param2) == (1, 1, 9.0, 1725.0)


def test_a_short_text_is_one_statustext_and_a_long_one_shares_an_id() -> None:
    mav = mavlink.MAVLink(None)
    (one,) = _wire(*msgs.statustexts(mav, msgs.MAV_SEVERITY_INFO, "uam hold: holding 10 N", 0))
    assert (one.severity, one.text, one.id, one.chunk_seq) == (6, "uam hold: holding 10 N", 0, 0)
    text = "uam abort: " + " ".join(f"word{i}" for i in range(30))
    parts = _wire(*msgs.statustexts(mav, msgs.MAV_SEVERITY_CRITICAL, text, 7))
    assert [p.chunk_seq for p in parts] == list(range(len(parts))) and len(parts) == msgs.STATUSTEXT_MAX_CHUNKS
    assert {p.id for p in parts} == {7} and {p.severity for p in parts} == {2}
    assert all(len(p.text) <= msgs.STATUSTEXT_CHARS for p in parts) and parts[-1].text.endswith("...")
    assert " ".join(p.text for p in parts).startswith("uam abort: word0 word1")


def test_statustext_chunks_split_between_words_and_stay_ascii() -> None:
    chunks = msgs.statustext_chunks("é " + "x" * 45 + " tail")
    assert chunks[0] == b"? " + b"x" * 45 and chunks[1] == b"tail"


def test_force_feedback_skips_a_missing_or_non_finite_estimate() -> None:
    mav = mavlink.MAVLink(None)
    both = _wire(*msgs.force_feedback(mav, 1234, 10.0, 9.5))
    assert [(m.name, m.value, m.time_boot_ms) for m in both] == [("FCMD", 10.0, 1234), ("FEST", 9.5, 1234)]
    for missing in (None, math.nan):
        assert [m.name for m in _wire(*msgs.force_feedback(mav, 0, 1.0, missing))] == ["FCMD"]
