"""The messages the companion itself writes, besides the attitude setpoint (`autopilot.py` builds that one): its
answers to a ground station's commands, the arm servo through the autopilot, its STATUSTEXTs and its force feedback.

Each function takes the link's pymavlink `MAVLink` object (`link.mav`) and returns the encoded message for
`MavlinkLink.send`; the numbers are pymavlink's constants of MAVLink's common set. `app.py` decides when to send.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

MAV_CMD_DO_SET_SERVO = mavlink.MAV_CMD_DO_SET_SERVO  # 183
MAV_CMD_DO_PAUSE_CONTINUE = mavlink.MAV_CMD_DO_PAUSE_CONTINUE  # 193: param1 0 = pause, the operator's abort
MAV_CMD_USER_1 = mavlink.MAV_CMD_USER_1  # 31010: the operator's abort, for ground stations without PAUSE
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED  # 0
MAV_RESULT_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED  # 3
MAV_SEVERITY_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL  # 2
MAV_SEVERITY_ERROR = mavlink.MAV_SEVERITY_ERROR  # 3
MAV_SEVERITY_WARNING = mavlink.MAV_SEVERITY_WARNING  # 4
MAV_SEVERITY_NOTICE = mavlink.MAV_SEVERITY_NOTICE  # 5
MAV_SEVERITY_INFO = mavlink.MAV_SEVERITY_INFO  # 6

STATUSTEXT_CHARS = 50  # MAVLink's STATUSTEXT.text
STATUSTEXT_MAX_CHUNKS = 4  # a longer text is cut (with "...") rather than flood a telemetry radio
FORCE_COMMANDED_NAME, FORCE_ESTIMATED_NAME = b"FCMD", b"FEST"  # NAMED_VALUE_FLOAT names of the force feedback, N


def command_ack(mav: Any, command: int, accepted: bool, target_system: int, target_component: int) -> Any:
    """COMMAND_ACK for `command` from `target_system`/`target_component`: ACCEPTED or UNSUPPORTED."""
    result = MAV_RESULT_ACCEPTED if accepted else MAV_RESULT_UNSUPPORTED
    return mav.command_ack_encode(command, result, 0, 0, target_system, target_component)


def do_set_servo(mav: Any, target: tuple[int, int], servo: int, pwm_us: int) -> Any:
    """COMMAND_LONG MAV_CMD_DO_SET_SERVO to the autopilot `target` (system, component): output `servo` at `pwm_us`."""
    return mav.command_long_encode(*target, MAV_CMD_DO_SET_SERVO, 0, float(servo), float(pwm_us), 0, 0, 0, 0, 0)


def statustext_chunks(text: str) -> list[bytes]:
    """`text` as STATUSTEXT texts: ASCII, at most STATUSTEXT_CHARS each, split between words where one is near the
    end, at most STATUSTEXT_MAX_CHUNKS (the last then ends in "...")."""
    data = " ".join(text.split()).encode("ascii", "replace")
    n, chunks = STATUSTEXT_CHARS, []
    while data and len(chunks) < STATUSTEXT_MAX_CHUNKS:
        if len(data) <= n:
            chunks.append(data)
            break
        if len(chunks) == STATUSTEXT_MAX_CHUNKS - 1:
            chunks.append(data[: n - 3] + b"...")
            break
        cut = data.rfind(b" ", n // 2, n + 1)
        cut = n if cut < 0 else cut
        chunks.append(data[:cut])
        data = data[cut:].lstrip()
    return chunks


def statustexts(mav: Any, severity: int, text: str, msg_id: int) -> list[Any]:
    """STATUSTEXT messages of `text`: one, or MAVLink 2 chunks sharing `msg_id` (chunk_seq 0, 1, ...), as ArduPilot
    sends its own long texts. `msg_id` is 0 for a text that fits one message."""
    return [mav.statustext_encode(severity, chunk, msg_id, seq) for seq, chunk in enumerate(statustext_chunks(text))]


def force_feedback(mav: Any, time_boot_ms: int, force_cmd_n: float, force_n: float | None) -> list[Any]:
    """NAMED_VALUE_FLOAT FCMD (the commanded force) and FEST (the estimate, when there is a finite one), N."""
    out = [mav.named_value_float_encode(time_boot_ms, FORCE_COMMANDED_NAME, float(force_cmd_n))]
    if force_n is not None and math.isfinite(force_n):
        out.append(mav.named_value_float_encode(time_boot_ms, FORCE_ESTIMATED_NAME, float(force_n)))
    return out
