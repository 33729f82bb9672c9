"""What a first run compiles: each stage's time on an empty numba cache, and the kernels that
were compiled more than once.

Run it against an empty cache (the time of a stage is then its compile, plus well under a
second of filtering on the one-ray paper_lab log)::

    NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/cold_compile.py
    NUMBA_CACHE_DIR=$(mktemp -d) python benchmarks/cold_compile.py --stages pf grid

Stages (in the order given): ``ekf`` / ``ukf`` (``localize`` on the UWB ranges and QR fixes),
``online-ekf`` / ``online-ukf`` (a ``StreamSession`` on the same rows, the compiled single
step), ``pf``, ``grid``. At the end it lists every roboloc kernel that holds more than one
compiled signature in this process, with the argument types that differ: a kernel compiled
once per literal constant or per array flag that one type would have served
(``roboloc.filters.backends._runtime``). Each stage's compile is paid once per machine (and
per clean checkout on CI, where it is the suite's first minutes).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("ekf", "ukf", "online-ekf", "online-ukf", "pf", "grid")


def one_ray_log(workdir: Path) -> Path:
    """The paper_lab scenario cut to one ray of its polar pattern, simulated with seed 0."""
    from roboloc.sim import simulate_to_dir
    from roboloc.sim.scenario import parse_scenario

    data = tomllib.loads((ROOT / "examples" / "paper_lab.toml").read_text(encoding="utf-8"))
    data["trajectory"]["n_rays"] = 1
    sc = parse_scenario(data, file="examples/paper_lab.toml", base_dir=ROOT / "examples")
    return simulate_to_dir(sc, workdir / "log", 0)


def stage_runner(name: str, logdir: Path) -> Callable[[], Any]:
    """The call a stage times."""
    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig, localize

    filt = name.removeprefix("online-")
    cfg = RunConfig.load(overrides={"sensors": ["uwb_range", "qr"], "filter": filt})
    if not name.startswith("online-"):
        return lambda: localize(logdir, cfg)
    from roboloc.online import StreamSession

    log = read_log(logdir)
    rows = []
    for table in ("uwb_range", "qr"):
        for r in log.tables[table].to_dict("records"):
            row = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()}
            row = {k: v for k, v in row.items() if not (isinstance(v, float) and np.isnan(v))}
            rows.append({**row, "table": table})
    rows.sort(key=lambda r: r["t"])
    return lambda: StreamSession(log, cfg, window_s=0.0, warmup_s=1.0).run(rows[:200])


def repeated_compiles() -> list[tuple[str, list[str]]]:
    """Every loaded roboloc numba dispatcher with more than one signature in this process, and
    for each extra signature the argument positions whose types differ from the first."""
    from numba.core.registry import CPUDispatcher

    out = []
    for mod_name, mod in sorted(sys.modules.items()):
        if not mod_name.startswith("roboloc") or mod is None:
            continue
        for attr, obj in sorted(vars(mod).items()):
            if not isinstance(obj, CPUDispatcher) or obj.__module__ != mod_name:
                continue
            sigs = list(obj.signatures)
            if len(sigs) > 1:
                diffs = [
                    "; ".join(
                        f"arg {i}: {a} / {b}"
                        for i, (a, b) in enumerate(zip(sigs[0], s, strict=True))
                        if a != b
                    )
                    for s in sigs[1:]
                ]
                out.append((f"{mod_name}.{attr}", diffs))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--stages", nargs="+", default=list(STAGES[:4]), choices=STAGES)
    a = ap.parse_args(argv)
    logdir = one_ray_log(Path(tempfile.mkdtemp(prefix="cold_compile_")))
    total = 0.0
    for name in a.stages:
        run = stage_runner(name, logdir)
        t0 = time.perf_counter()
        run()
        dt = time.perf_counter() - t0
        total += dt
        print(f"{name:>11}: {dt:6.1f} s", flush=True)
    print(f"{'total':>11}: {total:6.1f} s")
    dups = repeated_compiles()
    print(f"kernels compiled more than once: {len(dups)}")
    for name, diffs in dups:
        for d in diffs:
            print(f"  {name}: {d}")


if __name__ == "__main__":
    main()
