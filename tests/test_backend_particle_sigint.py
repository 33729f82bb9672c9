"""Ctrl-C during a compiled particle-filter run (issue 13 item 1, chunked compiled runs).

A real ``roboloc run`` subprocess with 10^6 particles on the compiled backend (minutes of
kernel work) gets SIGINT once it has spent well more CPU time than start-up, planning and the
prior draw take, i.e. inside the kernel; it must exit 130 with "interrupted". The numba cache
is warmed by a tiny run first, so no compilation is pending. Synchronisation is on the
child's CPU time; the only time limit is a generous "it ended" timeout (a whole-stream kernel
call would run for many minutes past it).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path("/proc/self/stat").exists() or sys.platform == "win32",
        reason="needs /proc and POSIX signals",
    ),
]

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CMD = [sys.executable, "-c", "import sys; from roboloc.cli.main import main; sys.exit(main())"]
CPU_IN_KERNEL = 12.0  # s of child CPU: start-up, planning and the prior draw take a few
GIVE_UP = 600.0  # s of wall time for anything (the machine is shared)
ENDED = 180.0  # s after the signal: "it ended" (the whole kernel would take far longer)
BIG = 'filter = "pf"\nbackend = "compiled"\n[particles]\nn_particles = 1000000\n'
TINY = 'filter = "pf"\nbackend = "compiled"\n[particles]\nn_particles = 300\n'


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from roboloc.sim import simulate_to_dir

    out = tmp_path_factory.mktemp("pf_sigint") / "lab"
    return simulate_to_dir(EXAMPLES / "paper_lab.toml", out, 0)


def test_sigint_inside_the_compiled_pf_exits_130(lab_log: Path, tmp_path: Path) -> None:
    tiny = tmp_path / "tiny.toml"
    tiny.write_text(TINY, encoding="utf-8")
    warm = subprocess.run(
        [*CMD, "-q", "run", str(lab_log), "--config", str(tiny), "--out", "warm"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=GIVE_UP,
    )
    assert warm.returncode == 0, warm.stderr
    big = tmp_path / "big.toml"
    big.write_text(BIG, encoding="utf-8")
    proc = subprocess.Popen(
        [*CMD, "-q", "run", str(lab_log), "--config", str(big), "--out", "est"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        start = time.monotonic()
        while proc.poll() is None and _cpu_seconds(proc.pid) < CPU_IN_KERNEL:
            if time.monotonic() - start > GIVE_UP:
                pytest.fail("the child did not get CPU time")
            time.sleep(0.1)
        if proc.poll() is not None:
            pytest.fail("the run ended before the signal: " + proc.communicate()[1])
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=ENDED)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted" in err.lower()
    assert "Traceback" not in err
    assert not (tmp_path / "est").exists()
