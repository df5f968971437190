"""The desktop extra (MAVSDK, matplotlib) missing, as on the Pi: the job that needs it refuses in one line naming
the extra, exit 2, before it starts anything; what does not need it still runs. The real `uam` in a subprocess
whose import system finds neither package (a sitecustomize.py on PYTHONPATH)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion import extras

ROOT = Path(__file__).resolve().parents[1]
NOT_A_FLIGHT_LOG = ROOT / "tests" / "data" / "reference" / "ardupilot-guided-nogps.tlog"  # any file: refused unread
BOTH = "mavsdk,matplotlib"
INSTALL = "from the desktop extra: pip install 'uam-contact[desktop]'"

# Imported at the start of every Python process started with its folder on PYTHONPATH (the children that
# `uam rehearse` starts too). The path finder, which finds installed packages, answers None for the top-level
# names in UAM_TEST_HIDE as it does for a package that is not installed: importlib.util.find_spec returns None
# and `import` raises ModuleNotFoundError.
SITECUSTOMIZE = """
import os
from importlib.machinery import PathFinder

_HIDDEN = set(filter(None, os.environ.get("UAM_TEST_HIDE", "").split(",")))
_find_spec = PathFinder.find_spec


def _find_unless_hidden(name, path=None, target=None):
    return None if name.partition(".")[0] in _HIDDEN else _find_spec(name, path, target)


PathFinder.find_spec = _find_unless_hidden
"""


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("site")
    (folder / "sitecustomize.py").write_text(SITECUSTOMIZE)
    return folder


def python_without(site: Path, hidden: str, *args: str) -> subprocess.CompletedProcess:
    """`python ARGS` in the repository with the `hidden` packages (comma-separated) not installed."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "UAM_TEST_HIDE")}
    env.update(PYTHONPATH=str(site), UAM_TEST_HIDE=hidden)
    cmd = [sys.executable, *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False)


def uam_without(site: Path, hidden: str, *argv: str) -> subprocess.CompletedProcess:
    return python_without(site, hidden, "-m", "companion.cli", *argv)


def one_line_exit_2(proc: subprocess.CompletedProcess) -> str:
    """The single stderr line of a command that exited 2 and printed nothing else."""
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("name", ["mavsdk", "matplotlib"])
def test_the_hidden_package_is_not_found_nor_imported(site: Path, name: str) -> None:
    code = f"import importlib.util; print(importlib.util.find_spec('{name}')); import {name}"
    proc = python_without(site, BOTH, "-c", code)
    assert proc.returncode == 1 and proc.stdout == "None\n", proc.stdout + proc.stderr
    assert f"ModuleNotFoundError: No module named '{name}'" in proc.stderr
    assert python_without(site, "", "-c", code).returncode == 0  # installed here: hidden by the test only


def test_rehearse_without_mavsdk_refuses_before_writing_anything(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    # --timeout-s: should the check ever come too late, the flight it starts gives up soon
    line = one_line_exit_2(uam_without(site, "mavsdk", "rehearse", "--out", str(out), "--timeout-s", "20"))
    assert line == f"uam rehearse: the watching ground station needs MAVSDK, {INSTALL} (or pass --no-gcs)"
    assert not out.exists()  # no folder, no config, no SITL log: nothing was started


def test_rehearse_with_no_gcs_goes_on_without_mavsdk(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    # past the check: the next refusal is the flag's (the whole flight without MAVSDK: tests/test_rehearse.py)
    proc = uam_without(site, "mavsdk", "rehearse", "--no-gcs", "--out", str(out), "--rate-hz", "1000")
    assert one_line_exit_2(proc).startswith("uam rehearse: --rate-hz ")
    assert "MAVSDK" not in proc.stderr and not out.exists()


def test_review_out_without_matplotlib_refuses_before_reading_the_log(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "review"
    line = one_line_exit_2(uam_without(site, "matplotlib", "review", str(NOT_A_FLIGHT_LOG), "--out", str(out)))
    assert line == (
        "uam review: --out (PNG plots, report.html) needs matplotlib, "
        f"{INSTALL} (the table, --json and --check need nothing more)"
    )
    assert not out.exists()


def test_review_without_out_reads_the_log_without_matplotlib(site: Path) -> None:
    for argv in ([], ["--json"]):
        line = one_line_exit_2(uam_without(site, "matplotlib", "review", str(NOT_A_FLIGHT_LOG), *argv))
        assert line.endswith("is not an MCAP file (it does not start with the MCAP magic)")  # read: no matplotlib


def test_paper_out_without_matplotlib_refuses_before_simulating(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "paper"
    proc = uam_without(site, "matplotlib", "paper", "--scenario", "paper", "--dt", "1e-3", "--out", str(out))
    line = one_line_exit_2(proc)
    assert line == (
        f"uam paper: --out (PNG figures) needs matplotlib, {INSTALL} (the printed study and --json need nothing more)"
    )
    assert not out.exists()


def test_importable(monkeypatch: pytest.MonkeyPatch) -> None:
    assert extras.importable("json") and extras.importable("companion")
    assert not extras.importable("uam_no_such_module")
    assert not extras.importable("uam_no_such_module.sub")  # the parent's absence is no exception
    monkeypatch.setitem(sys.modules, "json", None)  # how Python marks a module that must not be imported
    assert not extras.importable("json")
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert extras.missing("matplotlib", "--out", "or not") == f"--out needs matplotlib, {INSTALL} (or not)"
    monkeypatch.delitem(sys.modules, "matplotlib")
    assert extras.missing("matplotlib", "--out", "or not") is None  # installed here (the dev extra)
