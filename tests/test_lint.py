"""The code stays ruff-clean (the project's style gate runs with the tests, so CI enforces it)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    if not Path(ruff).exists():
        pytest.fail("ruff is not installed: install the dev extra (pip install -e '.[dev]')")
    out = subprocess.run([ruff, "check", "companion", "sitl", "tests"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_no_code_or_test_reads_the_reference_folder_beside_the_clone():
    """A user's clone has no `../shared`: the project carries what its tests need (tests/data/)."""
    offenders = []
    for path in sorted([*ROOT.glob("companion/**/*.py"), *ROOT.glob("sitl/**/*.py"), *ROOT.glob("tests/**/*.py")]):
        if path == Path(__file__).resolve():
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if '"shared"' in line or "'shared'" in line or "../shared" in line:
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert offenders == []
    assert (ROOT / "tests" / "data" / "reference" / "ardupilot-guided-nogps.tlog").stat().st_size > 100_000
