"""Benchmark: diagnose on 6 runs of 3 s at 1 kHz against the whole effects library.

Target (#11 item 5): under 60 s on a 2-core machine with the same verdict (speed_friction; with
``--no-lag``, #14's kind of dataset without a hidden effect: None).
Prints, per step and candidate, the wall time, the processor time (a candidate's on its worker
process: the work, whatever else loads the machine), the evaluations of the training runs, and
whether it was screened out, cut short or found absent.  "idle 2-core estimate" is the wall time
the work needs on two otherwise idle cores: the serial steps' processor time plus the candidates'
on two workers (the longer of the longest candidate and their sum over the workers).  On a shared machine
the wall times grow with the load; the processor times do not.
    .venv/bin/python benchmarks/bench_diagnose.py [--candidates a,b,...] [--workers N] [--no-lag]
"""
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hybridcont.measure.data import read_dataset  # noqa: E402
from hybridcont.measure.diagnose import diagnose  # noqa: E402
from hybridcont.measure.synth import synthesize_dataset  # noqa: E402
from hybridcont.model.problem import load_problem  # noqa: E402

CAPSULE = str(ROOT / "problems" / "capsule")
CONDS = [{"Pd": 0.1833, "T": T, "D": D} for T, D in ((0.06, 0.5), (0.09, 0.5), (0.12, 0.5), (0.08, 0.4),
                                                       (0.10, 0.3), (0.07, 0.6))]
# --no-lag: a dataset like #14's (no hidden effect, no actuator lag; base parameters a few % off as
# that issue gives them, one run at its Pd 0.2 N, T 118.4 ms, D 0.56); the verdict must be None
NO_LAG_CONDS = [{"Pd": 0.2, "T": T, "D": D} for T, D in ((0.1184, 0.56), (0.09, 0.5), (0.07, 0.45), (0.10, 0.6),
                                                         (0.13, 0.5), (0.08, 0.55))]
NO_LAG_TRUTH = {"mu": 0.3212, "k1": 40.22, "k2": 17846.0, "k3": 15337.0, "c": 0.539}


def main():
    cands = None
    if "--candidates" in sys.argv:
        cands = sys.argv[sys.argv.index("--candidates") + 1].split(",")
    workers = int(sys.argv[sys.argv.index("--workers") + 1]) if "--workers" in sys.argv else None
    with tempfile.TemporaryDirectory() as d:
        if "--no-lag" in sys.argv:
            synthesize_dataset(CAPSULE, d, NO_LAG_CONDS, parameters=NO_LAG_TRUTH, duration=3.0, seed=14)
        else:
            synthesize_dataset(CAPSULE, d, CONDS, effects=["speed_friction"], parameters={"alpha_v": 9.0},
                               duration=3.0, seed=1)
        runs = read_dataset(d, load_problem(CAPSULE))
        t0, load0 = time.time(), os.getloadavg()[0]
        res = diagnose(CAPSULE, runs, candidates=cands, progress=lambda m: print(m, file=sys.stderr),
                       workers=workers)
        total = time.time() - t0
    rows = {r["name"]: r for r in res["ranked"]}
    cpu = res["cpu_s"]
    print(f"{'step':20s} {'wall':>9s} {'cpu':>9s} {'evals':>6s} {'E held-out':>10s}  notes")
    for name, t in res["timings_s"].items():
        r = rows.get(name)
        c = f"{cpu[name]:7.1f} s" if name in cpu else " " * 9
        if r is None:
            print(f"{name:20s} {t:7.1f} s {c}")
            continue
        notes = ", ".join(k for k in ("cut_short", "absent") if r.get(k))
        print(f"{name:20s} {t:7.1f} s {c} {r['evaluations']:6d} {r['error_validated']:10.3g}  {notes}")
    cands = [cpu[r["name"]] for r in res["ranked"]]
    serial = sum(v for k, v in cpu.items() if k not in rows)
    nw = workers or 2
    print(f"baseline E {res['baseline_error_fitted']:.3g} (fitted), after {res['error_after']:.3g}; "
          f"effect absent: {', '.join(res['absent']) or '-'}")
    print(f"candidates: cpu {sum(cands):.1f} s in all, {sum(cands) / max(len(cands), 1):.1f} s per candidate; "
          f"serial steps cpu {serial:.1f} s")
    print(f"total {total:.1f} s wall (load {load0:.1f} -> {os.getloadavg()[0]:.1f}); idle 2-core estimate "
          f"{serial + max(max(cands, default=0.0), sum(cands) / nw):.1f} s (target < 60 s); verdict {res['verdict']}")


if __name__ == "__main__":
    main()
