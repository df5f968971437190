"""`uam bench sitl`'s lean pilot against a real `uam sitl --lockstep` process (real sockets, real bytes)."""

from __future__ import annotations

from companion.bench import bench_sitl


def test_bench_flies_the_lockstep_sitl_and_reads_its_summary() -> None:
    res = bench_sitl(5.0)
    # lockstep: one 10 ms period per setpoint, one setpoint per ATTITUDE, so sim time is what was asked for
    assert 5.0 <= res["sim_time_s"] <= 5.05
    assert res["airborne"]  # thrust 0.5 for 3 s then the climb-rate hold: the vehicle left the ground
    assert res["wall_time_s"] > 0.0 and res["real_time_factor"] == res["sim_time_s"] / res["wall_time_s"]
    # the SITL's own JSON summary was found and parsed: per-step cost and its share are physical numbers
    assert 1.0 < res["sitl_step_us"] < 10_000.0
    assert 0.0 < res["sitl_step_share"] < 1.0
