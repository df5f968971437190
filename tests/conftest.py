"""Suite-wide set-up: byte-compiled modules for the many `uam` processes the tests start.

Most end-to-end tests start `uam sitl`, `uam fly` and `uam rehearse` as real processes, a few hundred in all. Where
the environment forbids writing bytecode (PYTHONDONTWRITEBYTECODE, as on some CI hosts and sandboxes), every one of
them compiles the project's sources again (about 0.4 s of CPU each). The suite imports every module of the project
once, in a process allowed to write bytecode into a pycache prefix of its own in a temporary folder (nothing is
written into the tree or the venv), and hands that prefix to the processes it starts through PYTHONPYCACHEPREFIX.
A module that warm-up did not import is compiled by whoever imports it, as before.

It also holds the one flight several modules read: the default rehearsal over UDP (`default_udp_flight`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

WARM_UP = """
import importlib, pkgutil
import companion, sitl
for pkg in (companion, sitl):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        importlib.import_module(m.name)
"""


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """`-n logical` (addopts): one worker per logical core, plus one. Several tests fly paced at real time (a paced
    flight lasts its flight time whatever the host, on about a third of a core), so with a worker per core a core
    idles while one of them flies; one more worker keeps the cores busy. Measured on a 2-core host, the same day:
    611 s with 2 workers, 533 s with 3 (and other work running beside it)."""
    return (os.cpu_count() or 1) + 1


def pytest_configure(config: pytest.Config) -> None:
    if not (sys.flags.dont_write_bytecode or os.environ.get("PYTHONDONTWRITEBYTECODE")):
        return  # bytecode is written and reused as usual
    if os.environ.get("PYTHONPYCACHEPREFIX"):
        return  # the caller chose a prefix: leave it
    prefix = Path(tempfile.mkdtemp(prefix="uam-pycache-"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(prefix)
    proc = subprocess.run([sys.executable, "-c", WARM_UP], env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        shutil.rmtree(prefix, ignore_errors=True)
        raise pytest.UsageError(f"importing every project module failed:\n{proc.stderr[-3000:]}")
    os.environ["PYTHONPYCACHEPREFIX"] = str(prefix)
    config.add_cleanup(lambda: shutil.rmtree(prefix, ignore_errors=True))


@pytest.fixture(scope="session")
def default_udp_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], int, Path]:
    """`uam rehearse --no-gcs --json` on its defaults (lockstep, seed 1) as a process, flown once per test session
    (per worker: its tests carry `pytest.mark.xdist_group("default-udp-flight")`): (summary, exit status, run
    folder). The flight's log is `<run folder>/flight.mcap`; tests read it and must not change it."""
    out = tmp_path_factory.mktemp("default-udp") / "run"
    cmd = [sys.executable, "-m", "companion.cli", "rehearse", "--out", str(out), "--no-gcs", "--json"]
    proc = subprocess.run(cmd, capture_output=True, timeout=400, check=False)
    assert proc.stdout, f"no summary printed; stderr:\n{proc.stderr.decode(errors='replace')[-3000:]}"
    return json.loads(proc.stdout), proc.returncode, out


@pytest.fixture(scope="session")
def rehearse_helpers() -> Any:
    """tests/test_rehearse.py's runner and limits, for other modules' flights (the suite imports test modules by
    path, `--import-mode=importlib`, not as a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_rehearse_helpers", Path(__file__).with_name("test_rehearse.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
