"""Mode sequences of hybrid periodic orbits (*signatures*): segments, their exits and the
zero-duration visits passed through after them, and the maps at their ends that the BVP
(:mod:`hybridcont.orbits.bvp`), its compiled evaluation and the validity tests share."""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from ..errors import InputError, ProblemDefinitionError
from ..model.system import HybridSystem

__all__ = ["SegmentSpec", "Signature", "exit_index", "exit_chain", "chain_target", "signature_from_steady",
           "projection_function", "entry_state"]


@dataclass(frozen=True)
class SegmentSpec:
    """One segment: ``mode`` until its exit ``exit`` fires; ``via`` lists the
    ``(mode, exit)`` pairs of zero-duration visits passed through afterwards."""

    mode: str
    exit: str
    via: tuple = ()

    def label(self):
        v = "".join(f" -> [{m}] {e}" for m, e in self.via)
        return f"{self.mode} --{self.exit}{v}"


class Signature(tuple):
    """A cyclic sequence of :class:`SegmentSpec`."""

    def __new__(cls, items):
        return super().__new__(cls, tuple(items))

    @property
    def modes(self):
        return [s.mode for s in self]

    def describe(self):
        return " | ".join(s.label() for s in self)

    def validate(self, system: HybridSystem):
        if not self:
            raise ProblemDefinitionError("a periodic orbit needs at least one segment")
        for i, sg in enumerate(self):
            tgt = chain_target(system, sg)
            nxt = self[(i + 1) % len(self)].mode
            if tgt != nxt:
                raise ProblemDefinitionError(f"signature of {system.name}: segment {i} ({sg.label()}) leads to mode "
                                             f"{tgt}, but the next segment is in mode {nxt}")
        return self


def exit_index(system, mode, exit_name):
    """Index of the exit ``exit_name`` among the exits of ``mode``."""
    names = [e.name for e in system.mode(mode).exits]
    if exit_name not in names:
        raise ProblemDefinitionError(f"mode {mode} of {system.name} has no exit '{exit_name}'; its exits: {', '.join(names)}")
    return names.index(exit_name)


def exit_chain(system, sg: SegmentSpec):
    """The transitions ending a segment: [(mode, exit index)] of its exit, then of each
    zero-duration visit; their resets compose to the segment's reset."""
    return [(sg.mode, exit_index(system, sg.mode, sg.exit))] + [(m, exit_index(system, m, e)) for m, e in sg.via]


def chain_target(system, sg: SegmentSpec):
    """The mode a segment's exit chain leads to (checking that each visit follows the last)."""
    tgt = None
    for m, k in exit_chain(system, sg):
        if tgt is not None and m != tgt:
            raise ProblemDefinitionError(f"segment {sg.label()}: zero-duration visit of {m} does not follow {tgt}")
        tgt = system.mode(m).exits[k].target
    return tgt


def signature_from_steady(system: HybridSystem, steady) -> tuple[Signature, list]:
    """Signature and per-segment (t0, t1) of a simulated periodic steady state.

    Zero-duration segments become ``via`` entries of the preceding segment; a
    zero-duration segment at the very start is attached to the last one."""
    segs = [s for s in steady.segments]
    if not segs:
        raise InputError("the steady state has no recorded segments; simulate with record=True")
    specs, times = [], []
    pending_via = []
    for s in segs:
        if s.exit is None:
            raise InputError("the steady state ends inside a segment; simulate whole periods")
        if s.duration <= 0.0:
            if specs:
                m, e, via = specs[-1]
                specs[-1] = (m, e, via + ((s.mode, s.exit),))
            else:
                pending_via.append((s.mode, s.exit))
            continue
        specs.append((s.mode, s.exit, ()))
        times.append((s.t0, s.t1))
    if pending_via:
        m, e, via = specs[-1]
        specs[-1] = (m, e, via + tuple(pending_via))
    sig = Signature(SegmentSpec(m, e, via) for m, e, via in specs)
    return sig.validate(system), times


def projection_function(system: HybridSystem, mode: str):
    """Function (z, p) -> z projected onto the mode's equality constraints h(z, p) = 0
    (one Gauss-Newton step ``z - H^T (H H^T)^-1 h``: exact for linear constraints such
    as the capsule's vc = 0), or None if the mode has none.  Applied at the entry of a
    sticking segment, it removes the neutral direction off the constraint (the flow's
    state dimension drops while stuck)."""
    m = system.mode(mode)
    if not m.domain_eq:
        return None
    key = ("proj", mode)
    f = system._fun_cache.get(key)
    if f is None:
        h = ca.vertcat(*m.domain_eq)
        H = ca.jacobian(h, system.z)
        zp = system.z - ca.mtimes(H.T, ca.solve(ca.mtimes(H, H.T), h))
        f = ca.Function("proj_" + "".join(ch if ch.isalnum() else "_" for ch in mode).replace("__", "_"), [system.z, system.p], [zp])
        system._fun_cache[key] = f
    return f


def entry_state(system: HybridSystem, sg: SegmentSpec, next_mode: str, x, p):
    """The state at the start of the segment in ``next_mode`` that follows ``sg``, from ``x`` at
    ``sg``'s end: the resets of its exit chain, then the projection onto ``next_mode``'s equality
    constraints (the BVP's continuity condition; the drift coordinates at the Poincare section
    are the caller's)."""
    for m, kk in exit_chain(system, sg):
        x = system.reset_function(m, kk)(x, p)
    proj = projection_function(system, next_mode)
    return x if proj is None else proj(x, p)
