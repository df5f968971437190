"""deploy/: the installer parses and dry-runs without side effects; the systemd unit has what the Pi needs."""

import configparser
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
INSTALL = DEPLOY / "install.sh"
UNIT = DEPLOY / "uam-companion.service"


def run_install(*args: str, user: list[str] | None = None) -> subprocess.CompletedProcess:
    cmd = [*(user or []), "bash", str(INSTALL), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)


def tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def tree_with_modes(path: Path) -> dict[str, tuple[int, bytes | None]]:
    return {
        str(p.relative_to(path)): (p.stat().st_mode, p.read_bytes() if p.is_file() else None)
        for p in sorted(path.rglob("*"))
    }


def pi_dependencies() -> list[str]:
    """The requirements of the Pi's venv besides the package: its base dependencies (install.sh installs the package
    without extras, as `package_install` checks)."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]["dependencies"]


def package_install(install_output: str) -> list[str]:
    """The pip command install.sh runs to put this repository into the Pi's venv (the dry run prints it quoted)."""
    for line in install_output.splitlines():
        words = shlex.split(line.strip().removeprefix("+ "))
        env = words[: words.index("env") + 2] if words[:1] == ["env"] else []  # env NAME=VALUE pip ...
        cmd = words[len(env) :]
        if len(cmd) > 3 and cmd[0].endswith("venv/bin/pip") and cmd[1] == "install" and cmd[-1] == str(ROOT):
            return words
    raise AssertionError(f"no install of {ROOT} in:\n{install_output}")


def requirement_names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0].lower() for r in requirements}


def test_install_sh_syntax():
    out = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    text = INSTALL.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in text
    assert os.access(INSTALL, os.X_OK)


def test_dry_run_prints_every_step_and_changes_nothing():
    out = run_install("--dry-run")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    for step in range(1, 8):
        assert f"==> {step}/7" in text
    assert "dry run" in text
    assert "python3 -m venv /opt/uam/venv" in text or "venv exists" in text
    # the Pi carries what `uam fly` needs: the package with its dependencies (the same install updates them) and no
    # extras, so no MAVSDK (the rehearsal), no matplotlib (the plots): the desktop extra
    pip = ["/opt/uam/venv/bin/pip", "install", "--upgrade", "--upgrade-strategy", "eager"]
    # and without the simulator's optional compiled kernel: nothing compiles on the Pi (setup.py reads the variable)
    assert package_install(text) == ["env", "UAM_BUILD_KERNEL=0", *pip, str(ROOT)]
    assert "--no-deps" not in text and "[desktop]" not in text
    deps = requirement_names(pi_dependencies())
    assert {"numpy", "pyyaml", "pymavlink", "mcap", "pyserial"} <= deps
    assert not deps & {"mavsdk", "matplotlib", "distributed"}
    with open(ROOT / "pyproject.toml", "rb") as f:
        extras = tomllib.load(f)["project"]["optional-dependencies"]
    assert requirement_names(extras["desktop"]) == {"mavsdk", "matplotlib"}
    assert requirement_names(extras["campaign"]) == {"distributed"}
    assert "uam-contact[desktop,campaign]" in extras["dev"]  # the tests need the desktop jobs and Dask too
    assert "useradd --system" in text or "user uam exists" in text
    assert "install -C -m 0644 " + str(UNIT) + " /etc/systemd/system/uam-companion.service" in text
    assert "systemctl enable uam-companion.service" in text
    assert "companion.yaml" in text


def test_dry_run_under_prefix_reports_uart_steps_and_leaves_files_alone(tmp_path):
    boot = tmp_path / "boot" / "firmware"
    boot.mkdir(parents=True)
    (boot / "config.txt").write_text("[pi4]\narm_boost=1\n[all]\nenable_uart=1\n")
    (boot / "cmdline.txt").write_text("console=serial0,115200 console=tty1 root=PARTUUID=x rootwait\n")
    before = tree(tmp_path)
    out = run_install("--dry-run", "--with-pca9685", f"--prefix={tmp_path}")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert tree(tmp_path) == before  # a dry run writes nothing
    assert "has enable_uart=1" in text
    assert f"append dtoverlay=disable-bt to {boot / 'config.txt'}" in text
    assert "append enable_uart=1" not in text  # idempotent: already there
    assert "login console on the UART" in text and "raspi-config" in text
    assert "reboot" in text
    assert f"{tmp_path}/opt/uam/venv/bin/pip install --upgrade smbus2" in text
    assert "skipped under --prefix" in text
    assert "  + systemctl" not in text  # no systemd action on this machine while staging


def test_refuses_non_root_without_dry_run(tmp_path):
    if os.geteuid() != 0:
        out = run_install(f"--prefix={tmp_path}")
    else:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("running as root and no setpriv to drop privileges")
        # the unprivileged user must be able to read the script wherever the repository was cloned (a clone in
        # a 0700 directory is not readable by nobody): run a copy from a world-readable directory
        with tempfile.TemporaryDirectory() as d:
            os.chmod(d, 0o755)
            script = Path(d) / "install.sh"
            shutil.copy(INSTALL, script)
            os.chmod(script, 0o755)
            prefix = Path(d) / "prefix"
            prefix.mkdir(mode=0o777)
            os.chmod(prefix, 0o777)
            drop = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]
            out = subprocess.run(
                [*drop, "bash", str(script), f"--prefix={prefix}"],
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
                cwd=d,
            )
            assert list(prefix.iterdir()) == []
        assert out.returncode == 1, out.stderr
        assert "must run as root" in out.stderr and "--dry-run" in out.stderr
        return
    assert out.returncode == 1
    assert "must run as root" in out.stderr and "--dry-run" in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_unknown_option_is_rejected():
    out = run_install("--dry-run", "--frobnicate")
    assert out.returncode == 2 and "unknown option" in out.stderr


def read_unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(UNIT.read_text())
    return parser


def test_unit_parses_with_expected_keys():
    unit = read_unit()
    assert set(unit.sections()) == {"Unit", "Service", "Install"}
    svc, head = unit["Service"], unit["Unit"]
    exec_start = svc["ExecStart"].split()
    assert exec_start[:4] == ["/opt/uam/venv/bin/uam", "fly", "--config", "/etc/uam/companion.yaml"]
    assert svc["Restart"] == "on-failure"
    assert svc["RestartPreventExitStatus"] == "2"  # a bad config fails the same way every time
    # sd_notify: READY after the link and the preflight (no start timeout: that wait is the flight controller's),
    # the watchdog pinged by the control loop (companion/sdnotify.py)
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert svc["TimeoutStartSec"] == "infinity"
    assert 2 <= float(svc["WatchdogSec"]) <= 30
    # the boot does not wait for READY (multi-user.target not ordered after this unit), shutdown still stops it
    assert head["DefaultDependencies"] == "no"
    assert "sysinit.target" in head["Requires"] and "basic.target" in head["After"]
    assert "shutdown.target" in head["Conflicts"] and "shutdown.target" in head["Before"]
    assert 1 <= float(svc["RestartSec"]) <= 30
    assert int(head["StartLimitBurst"]) >= 3 and float(head["StartLimitIntervalSec"]) >= 60
    assert "network-online.target" in head["After"] and "network-online.target" in head["Wants"]
    assert "dev-ttyAMA0.device" in head["After"] and "dev-ttyAMA0.device" in head["Wants"]
    assert svc["User"] == "uam"
    assert set(svc["SupplementaryGroups"].split()) == {"dialout", "i2c", "gpio"}
    assert svc["KillSignal"] == "SIGINT"
    assert 5 < float(svc["TimeoutStopSec"]) <= 30  # the app ends within 5 s of SIGINT (app.SIGNAL_EXIT_S)
    assert svc["CPUSchedulingPolicy"] in {"fifo", "rr"} and 1 <= int(svc["CPUSchedulingPriority"]) < 50
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_unit_verifies_with_systemd_analyze_if_present():
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed")
    out = subprocess.run([analyze, "verify", str(UNIT)], capture_output=True, text=True, timeout=60, check=False)
    problems = [
        line
        for line in (out.stdout + out.stderr).splitlines()
        if "uam-companion.service" in line and "/opt/uam/venv/bin/uam" not in line  # not installed here
    ]
    assert problems == []


def test_readme_covers_install_logs_update_wiring_and_fc_params():
    text = (DEPLOY / "README.md").read_text()
    for needle in (
        "install.sh",
        "journalctl -u uam-companion.service",
        "## Update",
        "921600",
        "SERIAL2_PROTOCOL",
        "SERIAL2_BAUD` | 921",
        "GUID_OPTIONS` | 8",
        "GUID_TIMEOUT",
        "SERVO9_FUNCTION",
        "COM_OF_LOSS_T",
        "companion.yaml",
        "enable_uart=1",
        "dtoverlay=disable-bt",
    ):
        assert needle in text, needle


# ---- a real run under --root (files only: --skip-venv) -------------------------------------------------------------

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="install.sh needs root outside --dry-run")
EXAMPLE = DEPLOY / "companion.yaml"


def _root_with_boot(tmp_path: Path, backend: str | None = None) -> Path:
    root = tmp_path / "root"
    (root / "boot" / "firmware").mkdir(parents=True)
    (root / "boot" / "firmware" / "config.txt").write_text("[pi4]\narm_boost=1\n")
    if backend is not None:
        (root / "etc" / "uam").mkdir(parents=True)
        text = re.sub(r"(?m)^(  backend:) mavlink", rf"\1 {backend}", EXAMPLE.read_text())
        assert f"backend: {backend}" in text
        (root / "etc" / "uam" / "companion.yaml").write_text(text)
    return root


@needs_root
def test_root_install_lays_down_every_file_and_a_second_run_changes_nothing(tmp_path: Path) -> None:
    root = _root_with_boot(tmp_path)
    first = run_install(f"--root={root}", "--skip-venv")
    assert first.returncode == 0, first.stdout + first.stderr
    files = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}
    assert files == {
        "opt/uam/README.md",
        "opt/uam/ardupilot.param",
        "opt/uam/px4.params",
        "etc/uam/companion.yaml",
        "etc/systemd/system/uam-companion.service",
        "boot/firmware/config.txt",
    }
    assert (root / "etc/uam/companion.yaml").read_bytes() == EXAMPLE.read_bytes()
    assert (root / "etc/uam/companion.yaml").stat().st_mode & 0o777 == 0o640
    boot = (root / "boot/firmware/config.txt").read_text()
    assert boot == "[pi4]\narm_boost=1\n[all]\nenable_uart=1\ndtoverlay=disable-bt\n"  # mavlink: no bus
    assert "(skipped: --skip-venv)" in first.stdout
    before = tree_with_modes(root)
    second = run_install(f"--root={root}", "--skip-venv")
    assert second.returncode == 0, second.stdout + second.stderr
    assert tree_with_modes(root) == before
    assert "append" not in second.stdout and "reboot" not in second.stdout


@needs_root
@pytest.mark.parametrize(
    ("backend", "line"), [("pca9685", "dtparam=i2c_arm=on"), ("gpio", "dtoverlay=pwm,pin=18,func=2")]
)
def test_the_servo_backend_gets_its_bus_in_the_boot_config_once(tmp_path: Path, backend: str, line: str) -> None:
    root = _root_with_boot(tmp_path, backend)
    for _ in range(2):
        out = run_install(f"--root={root}", "--skip-venv")
        assert out.returncode == 0, out.stdout + out.stderr
        lines = (root / "boot/firmware/config.txt").read_text().splitlines()
        assert lines.count(line) == 1 and lines.count("[all]") == 1
    assert f"servo.backend: {backend}" in out.stdout
    modules = root / "etc" / "modules"
    if backend == "pca9685":
        assert modules.read_text().splitlines() == ["i2c-dev"]
        assert "venv/bin/pip install --upgrade smbus2" in out.stdout  # automatic for the backend
    else:
        assert not modules.exists() and "smbus2" not in out.stdout


@needs_root
def test_uninstall_keeps_the_logs_and_the_config(tmp_path: Path) -> None:
    root = _root_with_boot(tmp_path)
    assert run_install(f"--root={root}", "--skip-venv").returncode == 0
    log = root / "var/lib/uam/runs/20260417T093012.123456Z/flight.mcap"
    log.parent.mkdir(parents=True)
    log.write_bytes(b"flight")
    out = run_install(f"--root={root}", "--uninstall")
    assert out.returncode == 0, out.stdout + out.stderr
    assert not (root / "opt/uam").exists() and not (root / "etc/systemd/system/uam-companion.service").exists()
    assert log.read_bytes() == b"flight" and (root / "etc/uam/companion.yaml").is_file()
    assert "kept" in out.stdout
    again = run_install(f"--root={root}", "--uninstall")
    assert again.returncode == 0 and "no " in again.stdout  # nothing left to remove: no error


# ---- every runtime dependency of the Pi install has a linux aarch64 wheel for Python 3.11 and 3.13 -------------------
# (Raspberry Pi OS Bookworm and Trixie; those dependencies' own dependencies too): nothing needs a compiler on the Pi.
# Asks the registry through pip; skipped when it cannot be reached.

UNREACHABLE = (
    "Failed to establish a new connection",
    "Could not fetch URL",
    "Temporary failure in name resolution",
    "Network is unreachable",
    "ProxyError",
    "ConnectTimeoutError",
    "ReadTimeoutError",
)


@pytest.mark.parametrize("python", ["3.11", "3.13"])
def test_the_pi_install_has_aarch64_wheels(tmp_path: Path, python: str) -> None:
    out = run_install("--dry-run")
    assert out.returncode == 0, out.stderr
    assert "[" not in package_install(out.stdout)[-1]  # no extras: the package's base dependencies are the Pi's
    deps = [*pi_dependencies(), "smbus2"]  # smbus2: the pca9685 backend
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check", "--only-binary=:all:"]
    cmd += ["--platform", "manylinux2014_aarch64", "--python-version", python, "-d", str(tmp_path), *deps]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    if proc.returncode != 0 and any(s in proc.stderr for s in UNREACHABLE):
        pytest.skip(f"the package registry is not reachable: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    wheels = [p.name for p in tmp_path.iterdir()]
    assert wheels and all(w.endswith(".whl") for w in wheels), wheels
    for name in ("numpy", "pymavlink", "PyYAML"):
        assert any(w.lower().startswith(name.lower()) for w in wheels), (name, wheels)
