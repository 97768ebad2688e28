"""Campaigns: one run file continued at many parameter values, each run an independent task.

``hybridcont campaign RUN.toml --vary Pd=150mN,190mN,230mN`` runs the run file once per value
(as ``continue RUN.toml --set Pd=...`` would), on the executors that basins and sweeps use
(:mod:`hybridcont.explore.parallel`: a local process pool by default, ``--executor dask`` on a
cluster), and writes every branch of every run into one HDF5 file: branch group
``/branches/<branch>[<NAME>=<value>]`` (attributes ``campaign_label``, ``campaign_values``), and
``/campaign`` with one row per run (label, status, error, seconds, branches).  Runs are streamed
into the file as they finish, so an interrupted campaign keeps the finished runs.

Each task runs :func:`hybridcont.runs.runfile.run_continuation` into a temporary file on the
worker and returns the file's bytes, so the workers need no shared file system for the output
(they do need the run file and the problem folder at the same paths).
"""
from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .runfile import load_run

__all__ = ["CampaignRun", "parse_vary", "run_campaign", "campaign_group_name"]


@dataclass
class CampaignRun:
    """The outcome of one run of a campaign."""

    label: str
    values: dict
    ok: bool
    error: str = ""
    seconds: float = 0.0
    branches: list = field(default_factory=list)  # summaries: name, group, status, points, special, coverage

    @property
    def failed(self) -> bool:
        return not self.ok or any(b["coverage"].get("failed") for b in self.branches)

    def as_dict(self):
        return {"label": self.label, "values": self.values, "ok": self.ok, "failed": self.failed,
                "error": self.error, "seconds": self.seconds, "branches": self.branches}


def parse_vary(items, problem=None) -> list:
    """``["Pd=150mN,170mN", ...]`` -> ``[(name, [value strings])]``.  A value list may be
    ``LO:HI:N`` (N values evenly spaced, in the parameter's display unit when bare).  With the
    problem, every value is parsed (unit, bounds) before any work."""
    out = []
    for item in items or ():
        if "=" not in item:
            raise InputError(f"--vary {item}: write NAME=V1,V2,... or NAME=LO:HI:N, e.g. --vary Pd=150mN,170mN")
        name, text = (s.strip() for s in item.split("=", 1))
        if not name or not text:
            raise InputError(f"--vary {item}: give a parameter name and at least one value")
        parts = text.split(":")
        if len(parts) == 3 and "," not in text:
            values = _spaced(name, *parts, problem=problem)
        else:
            values = [v.strip() for v in text.split(",") if v.strip()]
        if not values:
            raise InputError(f"--vary {item}: no values")
        if problem is not None:
            for v in values:
                problem.parse_parameter(name, v)  # unit and bounds, one-line errors
        if any(name == n for n, _ in out):
            raise InputError(f"--vary {name} given twice; give all its values in one --vary")
        out.append((name, values))
    if not out:
        raise InputError("a campaign needs --vary NAME=V1,V2,... (e.g. --vary Pd=150mN,190mN,230mN)")
    return out


def _spaced(name, lo, hi, n, problem=None):
    try:
        n = int(n)
    except ValueError:
        raise InputError(f"--vary {name}={lo}:{hi}:{n}: N must be an integer") from None
    if n < 1 or n > 10000:
        raise InputError(f"--vary {name}={lo}:{hi}:{n}: N must be in 1..10000")
    if problem is None:
        a, b = float(lo), float(hi)
        unit = ""
    else:
        from ..model.units import from_si

        q = problem.system.parameter(problem.parse_parameter(name, lo)[0])
        a = from_si(problem.parse_parameter(name, lo)[1], q.shown_unit)
        b = from_si(problem.parse_parameter(name, hi)[1], q.shown_unit)
        unit = q.shown_unit
    vals = np.linspace(a, b, n) if n > 1 else np.array([a])
    return [f"{v:.10g}{unit}" for v in vals]


def _json(obj) -> str:
    return json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o))


def campaign_group_name(branch: str, label: str) -> str:
    return f"{branch}[{label}]".replace("/", "_")


def _assignments(vary):
    names = [n for n, _ in vary]
    for combo in itertools.product(*[vals for _, vals in vary]):
        yield dict(zip(names, combo))


def _label(values: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in values.items())


def campaign_task(arg: dict) -> dict:
    """One run of a campaign (runs in a worker): the run file with the campaign's overrides,
    written to a temporary file whose bytes are returned with the branch summaries."""
    import tempfile

    from .runfile import run_continuation

    t0 = time.time()
    out = {"label": arg["label"], "values": arg["values"], "ok": True, "error": "", "h5": b"", "branches": []}
    with tempfile.TemporaryDirectory(prefix="hybridcont-campaign-") as tmp:
        path = Path(tmp) / "run.h5"
        try:
            done = run_continuation(arg["run"], overrides=arg["overrides"], out=str(path), log=None,
                                    command=arg.get("command"))
            out["branches"] = [_summary(rr, br) for rr, br in done]
        except Exception as exc:  # a failed run is a result: the campaign goes on
            out["ok"] = False
            out["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if path.exists():
            out["h5"] = path.read_bytes()
    out["seconds"] = time.time() - t0
    return out


def _summary(rr, br):
    labels = {}
    for s in br.special:
        labels[str(s.label)] = labels.get(str(s.label), 0) + 1
    return {"name": rr.name, "status": int(br.status), "message": br.message, "points": len(br.points),
            "special": labels, "coverage": br.coverage, "notes": list(br.notes)}


def run_campaign(run, vary, *, overrides=(), out, executor=None, log=None, progress=True, command=None) -> list:
    """Run ``run`` (a run-file path) once per combination of the ``vary`` values (see
    :func:`parse_vary`), each on ``executor`` (default: a local process pool), and write every
    branch into ``out``.  Returns the :class:`CampaignRun` s in the order of the values."""
    import h5py

    from ..explore.parallel import make_executor, run_streaming
    from ..io.hdf5 import append_rows, open_output
    from .runfile import apply_overrides, run_problem

    path = Path(run).resolve()
    data = load_run(path)
    prob = run_problem(data)
    if isinstance(vary, (list, tuple)) and vary and isinstance(vary[0], str):
        vary = parse_vary(vary, prob)
    else:
        vary = parse_vary([f"{n}={','.join(v)}" for n, v in vary], prob)
    apply_overrides(data, overrides, prob)  # bad overrides fail before the work
    combos = list(_assignments(vary))
    tasks = [{"run": str(path), "label": _label(c), "values": c, "command": command,
              "overrides": list(overrides) + [f"{k}={v}" for k, v in c.items()]} for c in combos]
    results = {}
    own = executor is None
    ex = executor if executor is not None else make_executor("process")
    f = open_output(out, problem=prob.name, command=command)
    try:
        g = f.require_group("campaign")
        g.attrs["run_file"] = str(path)
        g.attrs["vary"] = _json({n: v for n, v in vary})
        g.attrs["overrides"] = _json(list(overrides))
        g.attrs["runs"] = len(tasks)
        g.attrs["complete"] = 0
        f.flush()

        def on_result(res):
            rec = CampaignRun(res["label"], res["values"], res["ok"], res["error"], res["seconds"], [])
            if res["h5"]:
                import io

                with h5py.File(io.BytesIO(res["h5"]), "r") as src:
                    for nm in (list(src["branches"]) if "branches" in src else []):
                        dst = campaign_group_name(nm, rec.label)
                        br = f.require_group("branches")
                        if dst in br:
                            del br[dst]
                        src.copy(src["branches"][nm], br, name=dst)
                        br[dst].attrs["campaign_label"] = rec.label
                        br[dst].attrs["campaign_values"] = _json(rec.values)
            for b in res["branches"]:
                b["group"] = campaign_group_name(b["name"], rec.label)
            rec.branches = res["branches"]
            append_rows(g, "label", [rec.label], dtype=str, flush=False)
            append_rows(g, "ok", [int(rec.ok)], dtype=np.int8, flush=False)
            append_rows(g, "failed", [int(rec.failed)], dtype=np.int8, flush=False)
            append_rows(g, "error", [rec.error], dtype=str, flush=False)
            append_rows(g, "seconds", [rec.seconds], dtype=float, flush=False)
            append_rows(g, "branches", [_json(rec.branches)], dtype=str, flush=False)
            f.flush()
            results[rec.label] = rec
            if log:
                what = rec.error if not rec.ok else "; ".join(
                    f"{b['name']}: {b['points']} points, {sum(b['special'].values())} special, "
                    f"{'FAILED' if b['coverage'].get('failed') else 'complete' if b['coverage'].get('complete') else 'limit'}"
                    for b in rec.branches)
                log(f"{rec.label}: {what} ({rec.seconds:.0f} s)")
            return 1

        run_streaming(ex, campaign_task, tasks, on_result, total=len(tasks), progress=progress, desc="campaign",
                      unit="run")
        g.attrs["complete"] = 1
    finally:
        f.close()
        if own:
            ex.close()
    return [results[_label(c)] for c in combos if _label(c) in results]
