"""Fault injection: a continuation is killed (SIGKILL: no handler runs, nothing is cleaned up)
at 30 random moments, from its start-up to its end.  After every kill the output file, if there
is one, must be a readable continuation file holding every point the run printed (the line per
point is printed only after the point is flushed to the file).

Every run writes the same output, as a user re-running after a kill does; so each run also
shows that what a killed run left (the file, its stale temporaries) never blocks the next one.
Slow tier: about 30 continuations of a few seconds each."""
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from short_runs import capsule_run

POINT = re.compile(r"^\s*(\d+)\s+([-+0-9.eE]+) ms\s+T=")


def _printed_points(text):
    return [(int(m.group(1)), float(m.group(2))) for m in map(POINT.match, text.splitlines()) if m]


def kill_runs(tmp_path, kills, seed=12, duration=None, signals=(signal.SIGKILL,)):
    """Run the continuation ``kills`` times, send each one of ``signals`` (in turn) at a random
    moment; returns a list of (seconds, points printed, points in the file or None, readable,
    lost, exit status) per run, the duration of a whole run and the files left beside."""
    from hybridcont.errors import InputError
    from hybridcont.io.hdf5 import list_branches, read_branch

    out = tmp_path / "out.h5"
    rf = tmp_path / "run.toml"
    rf.write_text(capsule_run(out, name="killed", end="74 ms",
                              settings="ds = 0.05\nds_max = 0.05\nmax_steps = 80\nprofile_every = 3"))
    cmd = [sys.executable, "-c", "from hybridcont.cli import main; main()", "continue", str(rf), "--no-plot"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if duration is None:  # one complete run tells how long a run takes here
        t0 = time.time()
        full = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1200)
        assert full.returncode == 0, full.stderr[-2000:]
        duration = time.time() - t0
        kill_runs.complete = len(_printed_points(full.stderr))
        assert kill_runs.complete >= 30
    rng = random.Random(seed)
    rows = []
    for k in range(kills):
        at = rng.uniform(0.0, duration)
        with open(tmp_path / "err.txt", "w") as err:
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
            try:
                p.wait(timeout=at)
            except subprocess.TimeoutExpired:
                p.send_signal(signals[k % len(signals)])
                p.wait(timeout=60)
        printed = _printed_points((tmp_path / "err.txt").read_text())
        stored, readable, lost = None, True, 0
        if out.exists():
            try:
                assert list_branches(out) == ["killed"]
                br = read_branch(out, "killed")
                idx = list(br["points"].get("index", []))  # none when killed before the first point
                par = br["points"].get("param", [])
                stored = len(idx)
                for i, v in printed:
                    if i not in idx or abs(par[idx.index(i)] - v) > 1e-6 * max(1.0, abs(v)):
                        lost += 1
            except (InputError, AssertionError, OSError):
                readable = False
        elif printed:
            lost = len(printed)
        rows.append((at, len(printed), stored, readable, lost, p.returncode))
    leftovers = [f for f in os.listdir(tmp_path) if f not in ("out.h5", "run.toml", "err.txt")]
    return rows, duration, leftovers


@pytest.mark.slow
def test_sigkill_at_30_random_moments_loses_no_printed_point(tmp_path):
    rows, duration, leftovers = kill_runs(tmp_path, 30)
    print(f"\nfault injection: 30 kills over a {duration:.1f} s run; "
          f"{sum(r[1] for r in rows)} points printed, files readable {sum(r[3] for r in rows)}/30, "
          f"points lost {sum(r[4] for r in rows)}, kills with a file {sum(r[2] is not None for r in rows)}, "
          f"kills after the first point {sum(r[1] > 0 for r in rows)}")
    assert all(r[3] for r in rows), [r for r in rows if not r[3]]
    assert sum(r[4] for r in rows) == 0, [r for r in rows if r[4]]
    assert sum(r[1] > 0 for r in rows) >= 10  # most kills hit a run that had written points
    # at most the temporary of the last kill is left, hidden beside the output
    assert all(f.startswith(".out.h5.") and ".tmp" in f for f in leftovers) and len(leftovers) <= 1
    assert np.isfinite(duration)


@pytest.mark.slow
def test_sigint_and_sigterm_close_the_file_with_every_point(tmp_path):
    """Ctrl-C and SIGTERM at random moments: exit 130 / 143 (or 0 when the run had ended), the
    file readable with every printed point, and an interrupted branch says so."""
    from hybridcont.io.hdf5 import read_branch

    rows, duration, leftovers = kill_runs(tmp_path, 6, seed=5, signals=(signal.SIGINT, signal.SIGTERM))
    print(f"\nsignals: 6 runs; exit statuses {[r[5] for r in rows]}; points printed {[r[1] for r in rows]}, "
          f"lost {sum(r[4] for r in rows)}")
    assert all(r[3] for r in rows) and sum(r[4] for r in rows) == 0
    # a signal that arrives after the command has done all its work (every point of a complete
    # run printed and stored), while the interpreter exits with the default handlers back, ends
    # the process by the signal itself: nothing is left to close
    done = [r[1] == r[2] == kill_runs.complete for r in rows]
    assert all(r[5] in (0, 130, 143) or (d and r[5] in (-signal.SIGINT, -signal.SIGTERM)) for r, d in zip(rows, done)), rows
    assert not leftovers, leftovers  # a clean end removes its temporaries
    last = rows[-1]
    if last[5] in (130, 143) and last[2]:
        br = read_branch(tmp_path / "out.h5", "killed")
        assert "interrupt" in br["attrs"]["message"].lower()
