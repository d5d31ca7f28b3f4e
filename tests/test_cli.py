"""The command line: exit codes and the one-line errors for bad input."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from reeffield import __version__
from reeffield.cli import app

runner = CliRunner()


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output


def test_importing_reeffield_never_imports_torch():
    code = ("import sys, reeffield, reeffield.cli, reeffield.synth, reeffield.camera, reeffield.classes;"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_signal_asks_first_and_stops_at_the_next_safe_point():
    """While progress is shown, the first SIGTERM (or Ctrl-C) only asks (Python may run the handler
    inside a callback from compiled code, which cannot pass an exception on); the next progress
    update raises; a second signal raises at once. Without progress updates it raises at once.
    Outside a command the process's own handler is back."""
    import signal

    from reeffield import cli

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(cli.Terminated):
        with cli._unwind_on_termination(), cli.progress_bars():
            os.kill(os.getpid(), signal.SIGTERM)
            cli.stop_if_terminated()
    assert signal.getsignal(signal.SIGTERM) == before
    with cli._unwind_on_termination(), cli.progress_bars():
        cli.stop_if_terminated()  # nothing asked: nothing raised
        os.kill(os.getpid(), signal.SIGTERM)
        with pytest.raises(cli.Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) == before
    # Ctrl-C as in an interactive shell, whatever this test run was started with (a background job
    # of a non-interactive shell starts with SIGINT ignored)
    started_with = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):  # Ctrl-C the same way, as the KeyboardInterrupt it was
            with cli._unwind_on_termination(), cli.progress_bars():
                os.kill(os.getpid(), signal.SIGINT)
                cli.stop_if_terminated()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        with pytest.raises(KeyboardInterrupt):  # a command without progress updates: at once
            with cli._unwind_on_termination():
                os.kill(os.getpid(), signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, started_with)


def test_signals_the_process_was_started_ignoring_stay_ignored():
    """`nohup reeffield map …` ignores SIGHUP: closing the terminal must not stop the map."""
    import signal

    from reeffield import cli

    started_with = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with cli._unwind_on_termination(), cli.progress_bars():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)
            cli.stop_if_terminated()  # nothing was asked
            assert signal.getsignal(signal.SIGTERM) is cli._ask_to_stop  # the others are still handled
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, started_with)


def _one_error_line(result, *needles):
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, result.output
    assert lines == errors, result.output  # nothing else: no empty progress bar above it
    assert "Traceback" not in result.output
    for n in needles:
        assert n in errors[0], errors[0]


@pytest.mark.parametrize("args, needle", [
    (["--length", "-3"], "length must be positive"),
    (["--size", "big"], "unknown size format 'big'"),
    (["--size", "640x-1"], "must be positive"),
    (["--duration", "0"], "duration must be positive"),
    (["--lens", "fisheye"], "unknown lens"),
])
def test_synth_bad_options(tmp_path, args, needle):
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "d"), "--size", "64x48", "--duration", "0.2", *args])
    _one_error_line(r, needle)
    assert not (tmp_path / "d").exists()
    assert not list(tmp_path.glob(".*partial"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_synth_unwritable_dir(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        r = runner.invoke(app, ["synth", "--out", str(locked / "sub" / "d"), "--size", "64x48", "--duration", "0.2"])
        _one_error_line(r, "cannot create")
    finally:
        locked.chmod(0o700)


def test_synth_out_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = runner.invoke(app, ["synth", "--out", str(f), "--size", "64x48", "--duration", "0.2"])
    _one_error_line(r, "is not a folder")
    assert f.read_text() == "x"


def test_synth_refuses_to_replace_without_force(tmp_path):
    out = tmp_path / "d"
    args = ["synth", "--out", str(out), "--size", "64x48", "--duration", "0.2", "--codec", "mp4v"]
    assert runner.invoke(app, args).exit_code == 0
    first = (out / "gt/trajectory.txt").read_text()
    _one_error_line(runner.invoke(app, args + ["--seed", "9"]), "already exists", "--force")
    assert (out / "gt/trajectory.txt").read_text() == first
    assert runner.invoke(app, args + ["--seed", "9", "--force"]).exit_code == 0
    assert (out / "gt/trajectory.txt").read_text() != first


def test_synth_out_under_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = runner.invoke(app, ["synth", "--out", str(f / "d"), "--size", "64x48", "--duration", "0.2"])
    _one_error_line(r, "cannot create")
