"""Measurement-like synthetic runs from any model variant (``hybridcont synth``).

The model (base capsule plus chosen effects with chosen parameters) is
simulated from rest (capsule still, shaft at Xr = 0, drive switched on at
t = 0).  By default (``settle=0``) the record starts at a random phase
within the first drive period, so it contains the start-up transient; with
``settle=SECONDS`` it starts that much later, and with ``settle="steady"``
once the simulated response has reached its periodic steady state (the
protocol of an experimenter who waits for the rig to settle; near a
period-doubling the transient can last far longer than a record, and a
record of it is no steady state that ``compare`` can explain).  The record
is sampled at ``sampling_hz`` (1 kHz).  The LVDT (xc) and the accelerometer (am) get white
Gaussian noise and constant offsets; ``fe`` is the drive signal (exact).
Everything is seeded.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .data import Run

__all__ = ["SynthNoise", "synthesize_run", "synthesize_dataset"]


@dataclass(frozen=True)
class SynthNoise:
    sigma_xc: float = 1e-5  # LVDT noise (m)
    sigma_am: float = 0.3  # accelerometer noise (m/s^2)
    offset_xc: float = 2e-3  # LVDT offset scale (m): offset drawn in [-1, 1] x this
    offset_am: float = 0.2  # accelerometer offset scale (m/s^2)


# steady-state detection of settle="steady" (that of compare's model side) and its cap
SETTLE_STEADY_TOL = 1e-7
SETTLE_MAX_PERIODS = 2000


def settle_time(problem, pv, T) -> tuple:
    """(model time in s at which the response from rest is periodic, periods simulated, reached):
    the start of the first confirmed steady orbit, or the cap when none is found (chaos)."""
    from ..simulation.simulator import SimulationOptions, simulate

    opts = SimulationOptions(stop_at_steady=True, steady_tol=SETTLE_STEADY_TOL, max_period=4, min_periods=8,
                             rtol=1e-10, atol=1e-12, record=False)
    res = simulate(problem.system, pv, problem.initial_state({}, pv), periods=SETTLE_MAX_PERIODS, options=opts)
    sec = problem.seconds(pv)
    n = len(res.poincare_t)
    if res.steady is not None:
        return float(res.steady.t_start * sec), n, True
    return float(n * T), n, False


def _settle_seconds(problem, pv, T, settle):
    if settle in (None, 0, 0.0, "0"):
        return 0.0, None
    if isinstance(settle, str) and settle.strip().lower() == "steady":
        t, n, ok = settle_time(problem, pv, T)
        return t, {"settle_periods": n, "steady_reached": ok}
    try:
        t = float(settle)
    except (TypeError, ValueError):
        raise InputError(f"settle must be a time in s or 'steady' (got {settle!r})") from None
    if t < 0:
        raise InputError(f"settle must not be negative (got {t})")
    return t, None


def synthesize_run(problem, values: dict, *, name: str, surface: str, duration: float = 3.0,
                   sampling_hz: float = 1000.0, noise: SynthNoise = SynthNoise(), rng=None,
                   start_phase: float | None = None, settle=0.0) -> Run:
    """One synthetic run of ``problem`` at SI parameter ``values`` (Pd, T, D included);
    ``settle``: seconds of simulated time before the record, or ``"steady"`` (see module doc)."""
    from ..simulation.simulator import SimulationOptions, simulate

    rng = np.random.default_rng(rng)
    pv = problem.pvec(values)
    sec = problem.seconds(pv)
    T = values["T"]
    phase = rng.uniform(0, 1) if start_phase is None else float(start_phase)
    t_settle, info = _settle_seconds(problem, pv, T, settle)
    t_rec0 = t_settle + phase * T
    n = int(round(duration * sampling_hz))
    t_model = t_rec0 + np.arange(n) / sampling_hz
    z0 = problem.initial_state({}, pv)
    opts = SimulationOptions(rtol=1e-10, atol=1e-12)
    res = simulate(problem.system, pv, z0, t_end=(t_model[-1] + 2 * T) / sec, options=opts)
    Z, modes = res.sample(t_model / sec)
    xc = problem.coordinate_values(Z, pv, ["Xc"])["Xc"]
    out = res.outputs(t_model / sec)
    am, fe = out["am"], np.round(out["fe"])
    xc_meas = xc + noise.offset_xc * rng.uniform(-1, 1) + noise.sigma_xc * rng.standard_normal(n)
    am_meas = am + noise.offset_am * rng.uniform(-1, 1) + noise.sigma_am * rng.standard_normal(n)
    t_meas = np.arange(n) / sampling_hz
    return Run(name, t_meas, xc_meas, am_meas, fe, surface, values["Pd"], T, values["D"], sampling_hz,
               meta={"synthetic": True, "settle_s": t_settle, **(info or {})})


def synthesize_dataset(problem_path, folder, conditions, *, effects=(), parameters=None, surface="aluminium",
                       duration=3.0, sampling_hz=1000.0, noise: SynthNoise = SynthNoise(), seed=0, progress=None,
                       settle=0.0):
    """Write one run per entry of ``conditions`` (dicts of Pd, T, D in SI) into ``folder``.

    ``parameters``: SI overrides of base and effect parameters (the hidden truth).
    Returns the list of written runs."""
    from ..model.problem import load_problem
    from .data import write_run

    prob = load_problem(problem_path, effects=tuple(effects)) if effects else load_problem(problem_path)
    rng = np.random.default_rng(seed)
    runs = []
    for i, cond in enumerate(conditions):
        missing = [k for k in ("Pd", "T", "D") if k not in cond]
        if missing:
            raise InputError(f"synth: condition {i + 1} lacks {', '.join(missing)}; give Pd, T (or f) and D")
        over = dict(parameters or {})
        over.update(cond)
        vals = prob.parameter_values(surface, over)
        r = synthesize_run(prob, vals, name=f"run{i + 1:02d}", surface=surface, duration=duration,
                           sampling_hz=sampling_hz, noise=noise, rng=rng, settle=settle)
        write_run(folder, r)
        runs.append(r)
        if progress:
            st = f", recorded after {r.meta['settle_s']:.3g} s" if r.meta.get("settle_s") else ""
            if r.meta.get("steady_reached") is False:
                st += " (no steady state reached)"
            progress(f"synth: wrote {r.name} (Pd={vals['Pd'] * 1e3:.1f} mN, T={vals['T'] * 1e3:.1f} ms, "
                     f"D={vals['D']:.2f}{st})")
    import json
    from pathlib import Path

    # the hidden truth goes to a separate file that no reader looks at
    with open(Path(folder) / "truth.json", "w") as fh:
        json.dump({"effects": list(effects), "parameters": {k: float(v) for k, v in (parameters or {}).items()},
                   "surface": surface, "seed": seed, "settle": settle,
                   "settle_s": {r.name: r.meta.get("settle_s", 0.0) for r in runs}}, fh, indent=2)
    return runs
