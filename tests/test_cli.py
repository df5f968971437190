"""The `uam` command line as a user meets it: progress on a terminal only, `-v`/`--quiet` before or after the
subcommand."""

import io
import json
import logging
import os
import pty
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from companion import progress
from companion.cli import build_parser
from companion.progress import Progress

# the command line with progress shown from the start (SHOW_AFTER_S = 0), so a short command draws it too
UAM_AT_ONCE = (
    "import sys; import companion.progress as p; p.SHOW_AFTER_S = 0.0; "
    "from companion.cli import main; sys.exit(main(sys.argv[1:]))"
)
FAST = ["bench", "control", "--steps", "10000", "--no-flight"]


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _drain(fd: int, into: bytearray) -> None:
    while True:
        try:
            data = os.read(fd, 65536)
        except OSError:  # EIO: the child closed its end
            return
        if not data:
            return
        into += data


def uam_on(*argv: str, stdout_tty: bool, stderr_tty: bool) -> tuple[int, str, str]:
    """Run `uam ARGV` with stdout and stderr each on its own pseudo-terminal or a pipe."""
    fds, outs, readers = [], [bytearray(), bytearray()], []
    for tty in (stdout_tty, stderr_tty):
        fds.append(pty.openpty() if tty else os.pipe())
    proc = subprocess.Popen(
        [sys.executable, "-c", UAM_AT_ONCE, *argv], stdin=subprocess.DEVNULL, stdout=fds[0][1], stderr=fds[1][1]
    )
    for (r, w), buf in zip(fds, outs, strict=True):
        os.close(w)
        readers.append(threading.Thread(target=_drain, args=(r, buf), daemon=True))
        readers[-1].start()
    code = proc.wait(timeout=120)
    for t, (r, _) in zip(readers, fds, strict=True):
        t.join(timeout=10)
        os.close(r)
    return code, outs[0].decode().replace("\r\n", "\n"), outs[1].decode()


def test_a_terminal_sees_progress_on_stderr_and_the_figures_on_stdout():
    code, out, err = uam_on(*FAST, stdout_tty=True, stderr_tty=True)
    assert code == 0, err
    assert "median" in out and "uam bench control" not in out
    assert err.startswith("\ruam bench control") and err.endswith("\n") and err.count("\n") == 1
    assert "100 %" in err and "timed 10000 rbfnn steps" in err  # the last draw: done


def test_json_and_a_pipe_get_no_progress():
    code, out, err = uam_on(*FAST, "--json", stdout_tty=True, stderr_tty=True)
    assert code == 0 and err == ""
    assert json.loads(out)["steps"] == 10000
    code, out, err = uam_on(*FAST, stdout_tty=False, stderr_tty=True)  # `uam bench control | less`
    assert code == 0 and err == "" and "median" in out


def test_progress_draws_with_carriage_returns_and_lines_above_it(monkeypatch):
    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)
    monkeypatch.setattr(progress, "REDRAW_S", 0.0)
    tty = Tty()
    with Progress("job", True, stream=tty) as bar:
        bar.update(0.5, "a long note")
        bar.line("  phase hold: holding 10 N")
        bar.update(0.75, "short")
    text = tty.getvalue()
    assert text.startswith("\rjob  [##########----------]  50 %  0 s  a long note")
    # the line above clears the status line, which comes back with the next update
    cleared = "\r" + " " * len("job  [##########----------]  50 %  0 s  a long note") + "\r"
    assert cleared + "  phase hold: holding 10 N\n\rjob  [###############-----]  75 %  0 s  short" in text
    last = text.rsplit("\r", 1)[1]
    assert last.startswith("job  [####################] 100 %  0 s  short") and last.endswith("\n")
    assert text.count("\n") == 2  # the line above and the final newline


def test_disabled_or_quick_progress_writes_nothing(monkeypatch):
    tty = Tty()
    with Progress("job", False, stream=tty) as bar:
        bar.update(0.5, "x")
        bar.line("a line")
    with Progress("job", True, stream=tty) as bar:  # done before SHOW_AFTER_S: silent
        bar.update(1.0)
    assert tty.getvalue() == ""


def test_progress_only_for_a_person_at_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stdout", Tty())
    monkeypatch.setattr(sys, "stderr", Tty())
    root = logging.getLogger()
    monkeypatch.setattr(root, "level", logging.INFO)
    assert progress.on_terminal(json_output=False)
    assert not progress.on_terminal(json_output=True)
    monkeypatch.setattr(root, "level", logging.WARNING)  # --quiet
    assert not progress.on_terminal(json_output=False)
    monkeypatch.setattr(root, "level", logging.INFO)
    monkeypatch.setattr(sys, "stdout", io.StringIO())  # a pipe or a file
    assert not progress.on_terminal(json_output=False)


@pytest.mark.parametrize(
    "argv",
    [
        ["fly", "--config", "c.yaml", "{flag}"],
        ["{flag}", "fly", "--config", "c.yaml"],
        ["rehearse", "{flag}"],
        ["paper", "{flag}"],
        ["review", "f.mcap", "{flag}"],
        ["sitl", "{flag}"],
        ["keygen", "k", "{flag}"],
        ["bench", "sitl", "{flag}"],
        ["bench", "{flag}", "control"],
    ],
)
def test_verbose_and_quiet_are_taken_before_and_after_the_subcommand(argv):
    parser = build_parser()
    for flag, verbose, quiet in (("-v", True, False), ("--verbose", True, False), ("--quiet", False, True)):
        args = parser.parse_args([flag if a == "{flag}" else a for a in argv])
        assert (args.verbose, args.quiet) == (verbose, quiet), (flag, argv)
    args = parser.parse_args([a for a in argv if a != "{flag}"])
    assert (args.verbose, args.quiet) == (False, False)


def test_the_flags_set_the_log_level_and_exclude_each_other(tmp_path: Path):
    script = (
        "import logging, sys\n"
        "from companion import cli\n"
        "for i, flags in enumerate(([], ['-v'], ['--quiet'])):\n"
        "    logging.root.handlers.clear()\n"
        "    cli.main(['keygen', sys.argv[1] + str(i), *flags])\n"
        "    print(logging.getLevelName(logging.root.level))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "key")], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    levels = [w for w in out.stdout.split() if w in ("DEBUG", "INFO", "WARNING")]  # keygen prints its file too
    assert levels == ["INFO", "DEBUG", "WARNING"]
    both = subprocess.run(
        [sys.executable, "-m", "companion.cli", "-v", "keygen", str(tmp_path / "k"), "--quiet"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert both.returncode == 2 and "exclude each other" in both.stderr
    assert not (tmp_path / "k").exists()


def test_a_subcommand_imports_only_its_own_module():
    # `uam fly` on the Pi loads neither the simulator nor the paper study nor the review (nor, through them,
    # matplotlib): each subcommand's module is imported when that subcommand runs
    script = "import sys\nfrom companion import cli\ncli.main(['fly', '--help'])\n"
    probe = (
        "import sys\n"
        "try:\n"
        f"    exec({script!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted({m.split('.')[0] if m.startswith('sitl') else '.'.join(m.split('.')[:2]) for m in sys.modules\n"
        "              if m.startswith(('sitl', 'companion.paper', 'companion.review', 'companion.rehearse',\n"
        "                               'matplotlib', 'mavsdk'))}))\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage: uam fly" in proc.stdout
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout[-500:]
    # the whole parser still knows every subcommand
    assert {"paper", "sitl", "fly", "rehearse", "keygen", "review", "bench"} <= set(
        build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    )
