"""StreamScheduler: SET_MESSAGE_INTERVAL semantics, exact rates in integer simulation microseconds."""

from __future__ import annotations

import pytest

from sitl.autopilot.streams import DEFAULT, DISABLED, StreamScheduler

HB, ATT, SYS = 0, 30, 1


def _count(s: StreamScheduler, start_us: int, end_us: int, step_us: int = 1000) -> dict[tuple[int, int], int]:
    counts: dict[tuple[int, int], int] = {}
    for t in range(start_us, end_us, step_us):
        for key in s.due(t):
            counts[key] = counts.get(key, 0) + 1
    return counts


def test_default_stream_is_boot_aligned_and_exact() -> None:
    s = StreamScheduler({HB: 1_000_000})
    s.add_link(0, 0)
    times = [t for t in range(0, 10_000_001, 1000) if s.due(t)]
    assert times == [k * 1_000_000 for k in range(1, 11)]


@pytest.mark.parametrize("interval_us", [10_000, 20_000, 100_000, 500_000, 3_000])
def test_requested_interval_gives_exact_count(interval_us: int) -> None:
    s = StreamScheduler({})
    s.add_link(0, 0)
    s.set_interval(0, ATT, interval_us, 5_000)
    counts = _count(s, 5_000, 5_000 + 60_000_000)
    assert counts[(0, ATT)] == 60_000_000 // interval_us


def test_first_message_at_request_then_every_interval() -> None:
    s = StreamScheduler({})
    s.add_link(0, 0)
    s.set_interval(0, ATT, 10_000, 123_000)
    assert s.due(123_000) == [(0, ATT)]
    assert s.due(132_000) == []
    assert s.due(133_000) == [(0, ATT)]


def test_disable_default_and_per_link() -> None:
    s = StreamScheduler({HB: 1_000_000})
    s.add_link(0, 0)
    s.add_link(1, 0)
    s.set_interval(1, ATT, 10_000, 0)
    s.set_interval(0, HB, DISABLED, 0)
    counts = _count(s, 0, 2_000_000)
    assert (0, ATT) not in counts and counts[(1, ATT)] == 200
    assert (0, HB) not in counts and counts[(1, HB)] == 1
    assert s.interval_us(0, HB) == -1 and s.interval_us(1, ATT) == 10_000
    s.set_interval(0, HB, DEFAULT, 2_000_000)  # 0 restores the default rate
    s.set_interval(1, ATT, DEFAULT, 2_000_000)  # no default: off
    counts = _count(s, 2_000_000, 4_000_000)
    assert counts[(0, HB)] == 2 and (1, ATT) not in counts


def test_stalled_caller_does_not_burst() -> None:
    s = StreamScheduler({})
    s.add_link(0, 0)
    s.set_interval(0, ATT, 10_000, 0)
    assert s.due(0) == [(0, ATT)]
    assert s.due(1_000_000) == [(0, ATT)]  # one message after a 1 s gap, not 100
    assert s.due(1_005_000) == []
    assert s.due(1_010_000) == [(0, ATT)]


def test_bad_default_rejected() -> None:
    with pytest.raises(ValueError, match="default interval"):
        StreamScheduler({HB: 0})
