"""Measurement-like synthetic runs from any model variant (``hybridcont synth``).

What is recorded comes from the problem's measurement model: one column per declared
channel, each with its sensor's white noise (``Channel.noise``), a constant offset drawn
in +-``Channel.offset`` and a linear drift drawn in +-``Channel.drift`` per second; the
drive channel is exact.  The rig starts at rest at a random drive phase
(``Drive.rest``; without one, at the problem's default initial state) and by default
(``settle=0``) the record starts with it, so it holds the start-up transient; with
``settle=SECONDS`` the record starts that much later, and with ``settle="steady"`` once the
simulated response has reached its periodic steady state (the protocol of an experimenter
who waits for the rig to settle; near a period doubling the transient can last far longer
than a record, and a record of it is no steady state that ``compare`` can explain); a settled
record starts at a random moment within the next forcing period.
Everything is seeded.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .data import Run

__all__ = ["synthesize_run", "synthesize_dataset", "settle_time"]

# steady-state detection of settle="steady" (that of compare's model side) and its cap
SETTLE_STEADY_TOL = 1e-7
SETTLE_MAX_PERIODS = 2000


def _start(problem, pv, phase_s):
    from .attractors import rest_state

    rs = rest_state(problem, pv, phase_s)
    return (rs, phase_s) if rs is not None else ((problem.initial_state({}, pv), None), 0.0)


def settle_time(problem, pv, start) -> tuple:
    """(model time in s at which the response from ``z0`` is periodic, periods simulated, reached):
    the start of the first confirmed steady orbit, or the cap when none is found (chaos)."""
    from ..simulation.simulator import SimulationOptions, simulate

    opts = SimulationOptions(stop_at_steady=True, steady_tol=SETTLE_STEADY_TOL, max_period=4, min_periods=8,
                             rtol=1e-10, atol=1e-12, record=False)
    res = simulate(problem.system, pv, start[0], mode0=start[1], periods=SETTLE_MAX_PERIODS, options=opts)
    sec = problem.seconds(pv)
    n = len(res.poincare_t)
    if res.steady is not None:
        return float(res.steady.t_start * sec), n, True
    return float(res.t_final * sec), n, False


def _settle_seconds(problem, pv, z0, settle):
    if settle in (None, 0, 0.0, "0"):
        return 0.0, None
    if isinstance(settle, str) and settle.strip().lower() == "steady":
        t, n, ok = settle_time(problem, pv, z0)
        return t, {"settle_periods": n, "steady_reached": ok}
    try:
        t = float(settle)
    except (TypeError, ValueError):
        raise InputError(f"settle must be a time in s or 'steady' (got {settle!r})") from None
    if t < 0:
        raise InputError(f"settle must not be negative (got {t})")
    return t, None


def synthesize_run(problem, values: dict, *, name: str, set_name: str | None = None, duration: float | None = None,
                   sampling_hz: float | None = None, noise: dict | None = None, rng=None,
                   start_phase: float | None = None, settle=0.0) -> Run:
    """One synthetic run of ``problem`` at SI parameter ``values``.

    ``noise``: channel -> sensor noise (SI) overriding the declared ones; ``start_phase``: the
    drive phase (fraction of the forcing period) at which the rig starts at rest (random by
    default); ``settle``: seconds of simulated time before the record, or ``"steady"``."""
    from ..simulation.simulator import SimulationOptions, simulate
    from .compare import forcing_period_s
    from .readout import readout

    m = problem.measurement
    if m is None:
        raise InputError(f"problem {problem.name} declares no measurement model; synth needs its channels")
    duration = m.duration if duration is None else float(duration)
    fs = m.sampling_hz if sampling_hz is None else float(sampling_hz)
    if not (duration > 0 and fs > 0):
        raise InputError("the duration and the sampling rate must be positive")
    noise = dict(noise or {})
    for k in noise:
        if k not in m.channel_names:
            raise InputError(f"noise given for unknown channel '{k}'; channels: {', '.join(m.channel_names)}")
    rng = np.random.default_rng(rng)
    pv = problem.pvec(values)
    sec = problem.seconds(pv)
    P = forcing_period_s(problem, pv)
    phase = rng.uniform(0, 1) if start_phase is None else float(start_phase)
    z0, u0 = _start(problem, pv, phase * P)
    t_settle, info = _settle_seconds(problem, pv, z0, settle)
    if t_settle > 0:  # the experimenter starts recording at some moment, not at a drive edge
        t_settle += rng.uniform(0, P)
    n = int(round(duration * fs))
    t_model = t_settle + np.arange(n) / fs
    opts = SimulationOptions(rtol=1e-10, atol=1e-12)
    res = simulate(problem.system, pv, z0[0], mode0=z0[1], t_end=(t_model[-1] + 2 * P) / sec, options=opts)
    Z, modes = res.sample(t_model / sec)
    ro = readout(problem, [c.model_source for c in m.channels])
    vals = ro.at(pv, Z, modes)
    chans = {}
    for c in m.channels:
        x = np.asarray(vals[c.model_source], float).copy()
        if c.levels is not None:
            lv = np.asarray(c.levels, float)
            x = lv[np.argmin(np.abs(x[:, None] - lv[None, :]), axis=1)]
        else:
            sig = noise.get(c.name, c.noise)
            x = x + c.offset * rng.uniform(-1, 1) + c.drift * rng.uniform(-1, 1) * (t_model - t_settle)
            x = x + sig * rng.standard_normal(n)
        chans[c.name] = x
    cond = {k: float(values[k]) for k in m.conditions}
    return Run(name, np.arange(n) / fs, chans, cond, set_name, fs, set_key=m.set_key_for(problem),
               meta={"synthetic": True, "settle_s": t_settle, "start_phase_s": u0, **(info or {})})


def synthesize_dataset(problem_path, folder, conditions, *, effects=(), parameters=None, set_name=None,
                       duration=None, sampling_hz=None, noise=None, seed=0, progress=None, settle=0.0):
    """Write one run per entry of ``conditions`` (dicts of the measurement's conditions, SI) into
    ``folder``.  ``parameters``: SI overrides of base and effect parameters (the hidden truth,
    written to ``folder/truth.json``, which no reader opens).  Returns the list of written runs."""
    from ..model.problem import load_problem
    from .data import write_run

    prob = load_problem(problem_path, effects=tuple(effects)) if effects else load_problem(problem_path)
    m = prob.measurement
    if m is None:
        raise InputError(f"problem {prob.name} declares no measurement model; synth needs its channels")
    conditions = list(conditions) if conditions is not None else [dict(c) for c in m.default_runs]
    if not conditions:
        raise InputError("synth: give the run conditions (the problem declares no default runs)")
    set_name = set_name if set_name is not None else prob.default_set
    rng = np.random.default_rng(seed)
    runs = []
    for i, cond in enumerate(conditions):
        given = set()
        for k in cond:
            given.add(prob.parse_parameter(k, cond[k])[0])
        missing = [k for k in m.conditions if k not in given]
        if missing:
            raise InputError(f"synth: condition {i + 1} lacks {', '.join(missing)}; give {', '.join(m.conditions)}")
        over = dict(parameters or {})
        over.update(cond)
        vals = prob.parameter_values(set_name, over)
        r = synthesize_run(prob, vals, name=f"run{i + 1:02d}", set_name=set_name, duration=duration,
                           sampling_hz=sampling_hz, noise=noise, rng=rng, settle=settle)
        write_run(folder, r)
        runs.append(r)
        if progress:
            st = f", recorded after {r.meta['settle_s']:.3g} s" if r.meta.get("settle_s") else ""
            if r.meta.get("steady_reached") is False:
                st += " (no steady state reached)"
            cs = ", ".join(f"{k}={_show(prob, k, v)}" for k, v in r.conditions.items())
            progress(f"synth: wrote {r.name} ({cs}{st})")
    from ..io.outputs import write_text_atomic

    write_text_atomic(Path(folder) / "truth.json", json.dumps(
        {"effects": [e if isinstance(e, str) else e.name for e in effects],
         "parameters": {k: float(v) for k, v in (parameters or {}).items()},
         "set": set_name, "seed": seed, "settle": settle,
         "settle_s": {r.name: r.meta.get("settle_s", 0.0) for r in runs},
         "start_phase_s": {r.name: r.meta.get("start_phase_s", 0.0) for r in runs}}, indent=2))
    return runs


def _show(problem, name, v):
    from ..model.units import from_si

    u = problem.system.parameter(name).shown_unit
    return f"{from_si(v, u):.4g}{(' ' + u) if u else ''}"
