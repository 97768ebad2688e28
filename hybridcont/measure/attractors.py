"""The model's steady orbits for a record: start states, coexisting attractors, matching.

A record is compared with a periodic steady state of the model.  Where attractors
coexist, the one the rig is on is not necessarily the one the model reaches from its
default initial state, so the model is simulated from several **starts**:

* ``record start``: the rig at rest at the drive phase the drive channel shows at the
  record's first sample (``Drive.rest`` of the measurement model);
* ``default start``: the problem's default initial state (rest at the Poincare section,
  for a driven rig the drive switching on);
* ``rest at phase j/n``: the rig at rest at other drive phases (looking for coexisting
  attractors, as the basins machinery does on a grid of initial states);
* a **seed**: the Poincare state of an attractor matched before (a fit follows the
  attractor it matched at its start point; the seed of a model with other states is
  carried over by state name).

Distinct attractors are told apart by their period and their Poincare points (up to a
cyclic shift).  :func:`find_attractors` returns them with the starts that reach them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = ["Orbit", "steady_orbit", "rest_state", "find_attractors", "carry_seed", "DEFAULT_TOLERANCES"]

# (rtol, atol, steady_tol) of the steady-state simulations (exact flows hardly use rtol/atol)
DEFAULT_TOLERANCES = (1e-8, 1e-10, 1e-7)
SAME_ATTRACTOR_TOL = 1e-4  # relative max-norm between Poincare points of one attractor


@dataclass
class Orbit:
    """A steady orbit of the model: ``sub`` (the simulation restricted to one orbit period),
    ``k`` forcing periods, start ``t_start`` (model time), the Poincare states ``z_start``,
    ``z_end``, ``sec`` seconds per model time unit, ``reached`` (a periodic state was found;
    otherwise the last simulated period stands in), ``seed`` ((state, mode) at the section),
    ``label`` of the start that reached it, ``points`` (the k Poincare points)."""

    res: object
    sub: object
    steady: object
    k: int
    t_start: float
    z_start: np.ndarray
    z_end: np.ndarray
    sec: float
    reached: bool
    seed: tuple
    label: str = ""
    points: np.ndarray = None
    periods: int = 0
    reached_from: list = field(default_factory=list)
    kind: str = "steady"  # or "transient": the motion from the record's start, not folded
    t_rec0: float = 0.0  # transient: the record time of model time 0

    @property
    def segments(self):
        return self.steady.segments if self.kind == "steady" else self.sub.segments

    @property
    def period_model(self) -> float:
        return float(self.steady.t_end - self.steady.t_start)

    @property
    def period_s(self) -> float:
        return self.period_model * self.sec


def steady_orbit(problem, pv, z0, mode0=None, *, max_periods=400, min_periods=8, tolerances=None, label="",
                 max_events=None) -> Orbit:
    """Simulate from ``z0`` to a periodic steady state (period <= 4 forcing periods).  Parameter
    sets that chatter end at ``max_events`` (default 200 per period) with the last period as the
    reference cycle (a large, finite error rather than a stalled fit)."""
    import copy

    from ..simulation.simulator import SimulationOptions, SteadyState, simulate

    rtol, atol, stol = tolerances or DEFAULT_TOLERANCES
    opts = SimulationOptions(stop_at_steady=True, steady_tol=stol, max_period=4, min_periods=min_periods, rtol=rtol,
                             atol=atol, max_events=max_events or 200 * max_periods)
    res = simulate(problem.system, pv, z0, periods=max_periods, mode0=mode0, options=opts)
    steady = res.steady
    reached = steady is not None
    if steady is None:
        pt = res.poincare_t
        if len(pt) < 2:
            raise InputError("the model did not complete two forcing periods; check the parameters")
        i0, i1 = res.poincare_seg[-2], res.poincare_seg[-1]
        steady = SteadyState(1, math.inf, pt[-2], pt[-1], res.segments[i0:i1], res.poincare_z[-2],
                             res.poincare_z[-1])
    sub = copy.copy(res)
    sub.segments = steady.segments
    k = steady.k
    pts = res.poincare_z[-(k + 1):-1].copy() if len(res.poincare_z) > k else res.poincare_z[-1:].copy()
    mode_seed = steady.segments[0].mode if steady.segments else res.mode_final
    return Orbit(res, sub, steady, k, steady.t_start, np.asarray(steady.z_start, float),
                 np.asarray(steady.z_end, float), problem.seconds(pv), reached,
                 (np.asarray(steady.z_start, float).copy(), mode_seed), label, pts, len(res.poincare_t), [label])


def record_transient(problem, pv, prep, *, tolerances=None, max_events=None):
    """The motion of the model from the record's start (the rig at rest at the drive phase of the
    record's first sample) over the record, as an Orbit of kind ``transient`` restricted to the
    steady window (None without a declared rest state)."""
    import copy

    from ..simulation.simulator import SimulationOptions, SteadyState, simulate

    rs = rest_state(problem, pv, prep.u0) if prep.u0 is not None else None
    if rs is None:
        return None
    sec = problem.seconds(pv)
    t0 = float(prep.run.t[0])
    t_end = (prep.t[-1] - t0 + 2 * prep.half + 0.01 * prep.period) / sec
    rtol, atol, _ = tolerances or DEFAULT_TOLERANCES
    n_per = (prep.t[-1] - t0) / prep.period + 2
    opts = SimulationOptions(rtol=rtol, atol=atol, max_events=max_events or int(200 * n_per) + 1000)
    res = simulate(problem.system, pv, rs[0], mode0=rs[1], t_end=t_end, options=opts)
    lo = (prep.t[0] - t0 - 2 * prep.half) / sec
    segs = [sg for sg in res.segments if sg.t1 >= lo]
    if not segs:
        raise InputError("the model's motion from the record's start does not reach the steady window")
    sub = copy.copy(res)
    sub.segments = segs
    st = SteadyState(1, math.inf, segs[0].t0, segs[-1].t1, segs, segs[0].z0, segs[-1].z1)
    return Orbit(res, sub, st, 1, segs[0].t0, np.asarray(segs[0].z0, float), np.asarray(segs[-1].z1, float), sec,
                 False, ("transient", None), "record start (motion)", None, len(res.poincare_t),
                 ["record start (motion)"], kind="transient", t_rec0=t0)


def rest_state(problem, pv, phase_s):
    """(state, mode or None) of the rig at rest at drive phase ``phase_s`` (seconds after the
    Poincare section), from the measurement model's ``Drive.rest`` (which returns initial
    coordinates, or (initial coordinates, mode name)); None when the problem declares none."""
    m = problem.measurement
    if m is None or m.drive is None or m.drive.rest is None:
        return None
    vals = problem.system.param_dict(pv)
    spec = m.drive.rest(float(phase_s), vals)
    mode = None
    if isinstance(spec, tuple):
        spec, mode = spec
    return problem.initial_state(spec, pv), mode


def carry_seed(problem, seed, source_problem):
    """A seed (state, mode) of ``source_problem`` as a state of ``problem``: states with the same
    name are copied, the others take their default initial values (an effect's extra state at
    its rest value: the same attractor when the effect is switched off)."""
    if seed is None:
        return None
    z, mode = seed
    if source_problem is problem or list(source_problem.system.state_names) == list(problem.system.state_names):
        return (np.asarray(z, float).copy(), mode if mode in problem.system.modes else None)
    names = problem.system.state_names
    src = {nm: float(z[i]) for i, nm in enumerate(source_problem.system.state_names)}
    out = np.zeros(len(names))
    for i, nm in enumerate(names):
        out[i] = src.get(nm, 0.0)
    return (out, mode if mode in problem.system.modes else None)


def _same(a: Orbit, b: Orbit, mask) -> bool:
    if a.k != b.k or a.points is None or b.points is None or len(a.points) != len(b.points):
        return False
    pa, pb = a.points[:, mask], b.points[:, mask]
    scale = 1.0 + np.max(np.abs(pa))
    for r in range(a.k):
        if np.max(np.abs(np.roll(pa, r, axis=0) - pb)) <= SAME_ATTRACTOR_TOL * scale:
            return True
    return False


def find_attractors(problem, pv, starts, *, tolerances=None, max_periods=400) -> list:
    """Distinct steady orbits reached from ``starts`` (list of (label, state, mode or None)), in
    the order they are first reached; each lists the labels of the starts reaching it."""
    mask = np.asarray(problem.system.periodic_mask, bool)
    out = []
    for label, z0, mode0 in starts:
        if z0 is None:
            continue
        try:
            o = steady_orbit(problem, pv, z0, mode0, tolerances=tolerances, max_periods=max_periods, label=label,
                             min_periods=4 if label.startswith("seed") else 8)
        except InputError:
            continue
        for a in out:
            if _same(a, o, mask):
                a.reached_from.append(label)
                break
        else:
            out.append(o)
    return out


def record_starts(problem, pv, prep, *, phases=0, seed=None) -> list:
    """Start states for a prepared record: the seed (if any), the record start (rest at the drive
    phase at the first sample), the default start and ``phases`` more rest states spread over the
    drive period.  Returns [(label, state, mode)]."""
    starts = []
    if seed is not None:
        starts.append(("seed", seed[0], seed[1]))
    rec = rest_state(problem, pv, prep.u0) if prep.u0 is not None else None
    if rec is not None:
        starts.append(("record start", rec[0], rec[1]))
    starts.append(("default start", problem.initial_state({}, pv), None))
    for j in range(1, phases + 1):
        u = prep.period * j / (phases + 1)
        rs = rest_state(problem, pv, u)
        if rs is None:
            break
        starts.append((f"rest at phase {j}/{phases + 1}", rs[0], rs[1]))
    return starts
