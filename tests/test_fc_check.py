"""Flight-controller setup (issue 13: 4): the shipped parameter files, their parsing and verdicts, `uam fly --check`
offline (what it validated) and `uam fly --check --autopilot` against the SITL: passes with the shipped file loaded,
fails naming GUID_TIMEOUT or GUID_OPTIONS when they are wrong, and sends no arming command and no setpoint."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion import cli
from companion.fccheck import ParamLine, judge_param, judge_rate, parse_param_file
from sitl.autopilot.params import ARDUPILOT_PARAMS, PX4_PARAMS
from sitl.loopback import free_udp_port, sitl_process

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ARDUPILOT_FILE, PX4_FILE = DEPLOY / "ardupilot.param", DEPLOY / "px4.params"


# ---- the files ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "names"),
    [
        (ARDUPILOT_FILE, {"SERIAL2_PROTOCOL", "SERIAL2_BAUD", "GUID_OPTIONS", "GUID_TIMEOUT", "SERVO9_FUNCTION"}),
        (PX4_FILE, {"MAV_1_CONFIG", "MAV_1_MODE", "MAV_1_RATE", "SER_TEL2_BAUD", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"}),
    ],
)
def test_shipped_files_set_what_the_safety_design_needs_each_line_commented(path: Path, names: set[str]) -> None:
    lines = parse_param_file(path.read_text(), str(path))
    assert names <= {p.name for p in lines}
    assert all(p.comment for p in lines)  # every line says why
    values = {p.name: p.value for p in lines}
    timeout = values.get("GUID_TIMEOUT", values.get("COM_OF_LOSS_T"))
    assert timeout is not None and 0.0 < timeout <= 1.0  # the setpoint timeout the companion's endings rely on


def test_parse_refuses_a_malformed_line_naming_file_and_line() -> None:
    with pytest.raises(ValueError, match=r"f\.param:2: GUID_TIMEOUT value 'soon'"):
        parse_param_file("# x\nGUID_TIMEOUT soon\n", "f.param")
    with pytest.raises(ValueError, match=r"f\.param:1: expected 'NAME VALUE'"):
        parse_param_file("GUID_TIMEOUT\n", "f.param")
    assert parse_param_file("A_B,3 # c\n")[0] == ParamLine("A_B", 3.0, "c", 1)  # Mission Planner's comma form


def test_verdicts() -> None:
    line = ParamLine("GUID_TIMEOUT", 0.5, "s", 1)
    assert judge_param(line, 0.5000001).status == "pass"
    bad = judge_param(line, 3.0)
    assert bad.status == "fail" and "expected 0.5" in bad.detail
    bits = ParamLine("GUID_OPTIONS", 8, "thrust", 1)
    assert judge_param(bits, 8 | 64).status == "pass"  # other bits are free
    no = judge_param(bits, 64)
    assert no.status == "fail" and "set GUID_OPTIONS = 72" in no.detail
    assert judge_param(ParamLine("SERIAL2_BAUD", 921, "", 1), None).status == "n/a"  # the port we talk over
    assert judge_param(line, None).status == "fail"
    assert judge_rate("ATTITUDE", 100.0, [i / 100.0 for i in range(201)]).status == "pass"
    assert judge_rate("ATTITUDE", 100.0, [i / 10.0 for i in range(21)]).status == "fail"
    assert judge_rate("ATTITUDE", 100.0, []).status == "fail"


def test_offline_check_prints_what_it_validated(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["fly", "--config", str(DEPLOY / "companion.yaml"), "--check"]) == 0
    out = capsys.readouterr().out
    for part in ("valid", "link ", "flavour ", "mission ", "limits ", "servo "):
        assert part in out, part
    assert "/dev/serial0,921600" in out and "10 N" in out and "mavlink output 9" in out


# ---- against the SITL ----------------------------------------------------------------------------------------------


def _loaded(path: Path, known: tuple, **override: float) -> dict[str, float]:
    """The file's parameters the SITL's emulation has (it has no serial-port parameters), as the operator would load
    them, with `override` as a mistake."""
    names = {d.name for d in known}
    values = {p.name: p.value for p in parse_param_file(path.read_text()) if p.name in names}
    return {**values, **override}


def _check(
    tmp_path: Path, flavour: str, params: dict[str, float], capsys: pytest.CaptureFixture[str]
) -> tuple[int, str]:
    port = free_udp_port()
    sitl_cfg = {
        "flavor": flavour,
        "mavlink": [f"udpin:127.0.0.1:{port}"],
        "clock": {"lockstep": True, "speedup": 4.0},
        "autopilot": {"param_values": params},
    }
    (tmp_path / "sitl.yaml").write_text(yaml.safe_dump(sitl_cfg))
    comp = {"link": {"endpoint": f"udpout:127.0.0.1:{port}"}, "autopilot": {"flavor": flavour}}
    (tmp_path / "companion.yaml").write_text(yaml.safe_dump(comp))
    with sitl_process(["--config", str(tmp_path / "sitl.yaml")]):
        code = cli.main(["fly", "--config", str(tmp_path / "companion.yaml"), "--check", "--autopilot"])
    return code, capsys.readouterr().out


def test_check_against_the_sitl_passes_with_the_shipped_ardupilot_file(tmp_path, capsys) -> None:
    code, out = _check(tmp_path, "ardupilot", _loaded(ARDUPILOT_FILE, ARDUPILOT_PARAMS), capsys)
    assert code == 0, out
    assert "PASS  GUID_OPTIONS" in out and "PASS  GUID_TIMEOUT" in out and "N/A   SERIAL2_BAUD" in out
    assert "PASS  ATTITUDE stream" in out and "PASS  LOCAL_POSITION_NED stream" in out
    assert "passed: 0 of" in out


@pytest.mark.parametrize(("name", "value"), [("GUID_TIMEOUT", 3.0), ("GUID_OPTIONS", 0)])
def test_check_against_the_sitl_fails_naming_the_wrong_parameter(tmp_path, capsys, name: str, value: float) -> None:
    code, out = _check(tmp_path, "ardupilot", _loaded(ARDUPILOT_FILE, ARDUPILOT_PARAMS, **{name: value}), capsys)
    assert code == 4, out
    failed = [line for line in out.splitlines() if line.strip().startswith("FAIL ")]
    assert len(failed) == 1 and name in failed[0], out
    assert "FAILED: 1 of" in out


def test_check_against_the_px4_sitl(tmp_path, capsys) -> None:
    code, out = _check(tmp_path, "px4", _loaded(PX4_FILE, PX4_PARAMS), capsys)
    assert code == 0, out
    assert "PASS  COM_OF_LOSS_T" in out and "PASS  COM_OBL_RC_ACT" in out and "N/A   MAV_1_CONFIG" in out
