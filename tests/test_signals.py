"""Exit codes under real signals (issue 13, item 1): SIGINT to a real ``roboloc`` subprocess
exits 130 with "interrupted" on stderr, no traceback, and leaves no partial output.

The signal is sent once the child has spent a few seconds of CPU time (read from
``/proc/<pid>/stat``), i.e. after start-up, inside the command's work; the commands are sized
to run far longer than that. This is a synchronisation condition, not a timed assertion.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(
    not Path("/proc/self/stat").exists() or sys.platform == "win32",
    reason="needs /proc and POSIX signals",
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# s of child CPU time before the signal: start-up (the interpreter and a command's imports:
# roboloc.pipeline, roboloc.calibrate, numba, scipy, pandas) takes 2.5-3.0 s of CPU (measured
# 17 Dec; it was about 0.2 s when this was first written), and a signal sent at 2.0 s once
# landed inside an import
CPU_BEFORE_SIGNAL = 4.0
GIVE_UP = 300.0  # s of wall time waiting for that (the machine is shared)
# Minutes of interruptible work: the reference particle filter's Python loop. A compiled
# backend runs the whole stream in one kernel call and sees a signal only when it returns
# (after numba's first-run compilation too), so a signal sent then may wait for minutes.
SLOW_RUN = 'filter = "pf"\nbackend = "reference"\n[particles]\nn_particles = 200000\n'


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def _interrupt(args: list[str], cwd: Path) -> tuple[int, str]:
    """Run ``roboloc ARGS``, SIGINT it after CPU_BEFORE_SIGNAL s of CPU; (returncode, stderr)."""
    cmd = [sys.executable, "-c", "import sys; from roboloc.cli.main import main; sys.exit(main())"]
    proc = subprocess.Popen(
        [*cmd, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        start = time.monotonic()
        while proc.poll() is None and _cpu_seconds(proc.pid) < CPU_BEFORE_SIGNAL:
            if time.monotonic() - start > GIVE_UP:
                pytest.fail("the child did not get CPU time")
            time.sleep(0.05)
        assert proc.poll() is None, "the command ended before the signal: " + proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=GIVE_UP)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def _no_partial_output(folder: Path, name: str) -> None:
    assert not (folder / name).exists()
    left = [p.name for p in folder.iterdir() if p.name.startswith(f".{name}.")]
    assert left == [], f"temporary output left behind: {left}"


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from roboloc.sim import simulate_to_dir

    out = tmp_path_factory.mktemp("signals") / "lab"
    return simulate_to_dir(EXAMPLES / "paper_lab.toml", out, 0)


def test_sigint_during_run_exits_130(lab_log: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "slow.toml"
    cfg.write_text(SLOW_RUN, encoding="utf-8")
    rc, err = _interrupt(
        ["-q", "run", str(lab_log), "--config", str(cfg), "--out", "est"], tmp_path
    )
    assert rc == 130, err
    assert "roboloc: interrupted" in err
    assert "Traceback" not in err
    _no_partial_output(tmp_path, "est")


def test_sigint_during_demo_exits_130(tmp_path: Path) -> None:
    rc, err = _interrupt(["-q", "demo", "--quick", "--out", "demo"], tmp_path)
    assert rc == 130, err
    assert "roboloc: interrupted" in err
    assert "Traceback" not in err
    _no_partial_output(tmp_path, "demo")


def test_sigint_keeps_an_existing_output(lab_log: Path, tmp_path: Path) -> None:
    """--overwrite interrupted: the old folder stays complete and unchanged."""
    old = tmp_path / "est"
    old.mkdir()
    (old / "marker.txt").write_text("old\n", encoding="utf-8")
    cfg = tmp_path / "slow.toml"
    cfg.write_text(SLOW_RUN, encoding="utf-8")
    rc, err = _interrupt(
        ["-q", "run", str(lab_log), "--config", str(cfg), "--out", "est", "--overwrite"],
        tmp_path,
    )
    assert rc == 130, err
    assert sorted(p.name for p in old.iterdir()) == ["marker.txt"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".est.")] == []


def test_an_interrupt_wrapped_by_another_exception_exits_130(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Ctrl-C landing in a command's lazy import reached the user as a traceback (CI saw it:
    the KeyboardInterrupt inside a dataclass's ``__set_name__``, re-raised by Python as a
    RuntimeError); an exception caused by an interrupt is an interrupt."""
    import roboloc.pipeline
    from roboloc.cli.main import main

    def interrupted_import(*args: object, **kwargs: object) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("Error calling __set_name__ on '_Field' instance") from exc

    monkeypatch.setattr(roboloc.pipeline, "run_from_cli", interrupted_import)
    rc = main(["run", str(tmp_path), "--out", str(tmp_path / "est")])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert "roboloc: interrupted" in err
    assert not (tmp_path / "est").exists()


def test_a_ctrl_c_swallowed_by_a_weakref_callback_is_raised_again() -> None:
    """The flake of test_sigint_during_demo_exits_130 (19 Dec: rc 0, "Exception ignored in:
    <function WeakKeyDictionary ... remove>, KeyboardInterrupt"): a KeyboardInterrupt inside
    a weakref callback is dropped by Python. ``keep_swallowed_interrupts`` raises it again in
    the main thread; without it this loop runs to its end."""
    import gc
    import weakref

    from roboloc.cli.main import keep_swallowed_interrupts

    class Obj:
        pass

    def callback(_ref: object) -> None:
        raise KeyboardInterrupt

    undo = keep_swallowed_interrupts()
    try:
        with pytest.raises(KeyboardInterrupt):
            obj = Obj()
            ref = weakref.ref(obj, callback)
            del obj  # the callback raises; Python ignores it (sys.unraisablehook)
            gc.collect()
            for _ in range(400):  # up to 2 s of bytecode for the re-raise to land in
                time.sleep(0.005)
        assert ref() is None
    finally:
        undo()
    # undone: an unraisable KeyboardInterrupt is only reported again
    seen: list[object] = []
    prev, sys.unraisablehook = sys.unraisablehook, seen.append
    try:
        undo2 = keep_swallowed_interrupts()
        undo2()
        obj = Obj()
        ref = weakref.ref(obj, callback)
        del obj
        gc.collect()
        time.sleep(0.05)
        assert len(seen) == 1
    finally:
        sys.unraisablehook = prev
