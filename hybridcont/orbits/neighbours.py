"""Neighbouring mode sequences of a signature at a codimension-one change.

When continuation locates a mode-sequence change (a segment shrinking to zero
duration, a zero-duration visit that starts to last, a guard grazing at a
segment end), the new sequence is normally read from a short simulation just
beyond the point.  Near a *corner* - two events that coincide, e.g. the capsule
stopping exactly when a contact ends - the simulated order of the two events is
decided by the transient of the simulation, not by the orbit, and the reading
can be wrong on both sides.  This module lists the sequences that differ from
the old one by one local operation at the change, with an initial guess built
from the old profile, so that the caller can converge each and keep the one
that is a valid hybrid orbit:

* ``swap``: two consecutive events exchanged: ``A --eA | B --eB`` becomes
  ``A --eB' | A' --eA'`` (eB' the exit of A on eB's guard and direction, A' its
  target, eA' the exit of A' on eA's guard and direction, landing where eB did),
  with A' a short segment or a zero-duration visit;
* ``demote``: a segment of (nearly) zero duration becomes a zero-duration visit;
* ``promote``: a zero-duration visit becomes a short segment;
* ``insert``: where the guard of an exit grazes inside a segment (or at its start), an
  excursion into that exit's target and back is inserted there - the inverse of ``excise``;
* ``excise``: a vanishing excursion is removed: ``A --e1 | B --e2 | A --e3`` (B shrinking to
  zero, its entry and exit events coinciding, e.g. a slip phase that disappears) becomes
  ``A --e3``, the two visits of A joined into one segment - the inverse of a grazing that
  inserts an excursion.

Nothing here knows a particular model: modes, exits, guards and resets come
from the :class:`~hybridcont.model.system.HybridSystem`.
"""
from __future__ import annotations

import math

import numpy as np

from .bvp import HybridOrbitBVP, SegmentSpec, Signature, exit_chain

__all__ = ["neighbour_candidates", "inserted_excursions"]


def _exit_like(system, mode, template):
    """The exit of ``mode`` on the same guard and crossing direction as exit ``template``."""
    for ex in system.mode(mode).exits:
        if ex.guard == template.guard and ex.direction == template.direction:
            return ex
    return None


def _exit_number(system, mode, name):
    return [e.name for e in system.mode(mode).exits].index(name)


def _exit(system, mode, name):
    return system.mode(mode).exits[_exit_number(system, mode, name)]


def _reset(system, mode, name, x, p):
    k = _exit_number(system, mode, name)
    return np.array(system.reset_function(mode, k)(x, p)).ravel()


def _constant(c, x):
    return np.tile(np.asarray(x, float)[None, :], (c.npts, 1))


def _swap(system, sig, i):
    """Sequences with the events at the two ends of segment i-1's exit and segment i's exit
    exchanged (segment i-1 must end without zero-duration visits)."""
    n = len(sig)
    h = (i - 1) % n
    a, b = sig[h], sig[i]
    if a.via or n < 2:
        return []
    ea, eb = _exit(system, a.mode, a.exit), _exit(system, b.mode, b.exit)
    eb2 = _exit_like(system, a.mode, eb)
    if eb2 is None:
        return []
    a2 = eb2.target
    ea2 = _exit_like(system, a2, ea)
    if ea2 is None or ea2.target != eb.target:
        return []
    out = []
    short = list(sig)
    short[h] = SegmentSpec(a.mode, eb2.name)
    short[i] = SegmentSpec(a2, ea2.name, b.via)
    out.append(("swap", Signature(short), {"kind": "swap", "h": h, "i": i, "as_segment": True}))
    visit = list(sig)
    visit[h] = SegmentSpec(a.mode, eb2.name, ((a2, ea2.name),) + tuple(b.via))
    del visit[i]
    out.append(("swap-visit", Signature(visit), {"kind": "swap", "h": h, "i": i, "as_segment": False}))
    return out


def _demote(sig, i):
    n = len(sig)
    if n < 2:
        return []
    h = (i - 1) % n
    a, b = sig[h], sig[i]
    new = list(sig)
    new[h] = SegmentSpec(a.mode, a.exit, tuple(a.via) + ((b.mode, b.exit),) + tuple(b.via))
    del new[i]
    return [("demote", Signature(new), {"kind": "demote", "h": h, "i": i})]


def _promote(sig, i):
    out = []
    a = sig[i]
    for j, (m, e) in enumerate(a.via):
        new = list(sig)
        new[i] = SegmentSpec(a.mode, a.exit, tuple(a.via[:j]))
        new.insert(i + 1, SegmentSpec(m, e, tuple(a.via[j + 1:])))
        out.append((f"promote{j}", Signature(new), {"kind": "promote", "i": i, "j": j}))
    return out


def _excise(system, sig, i):
    """Segment i removed together with the event that entered it, when the segment before and
    the one after are in the same mode: ``A --e1 | B --e2 | A --e3`` becomes ``A --e3``.  Where
    the three wrap around the orbit's start (segment i first or last: the excursion straddles
    where the orbit is cut open, e.g. a contact phase that ends just after the Poincare section),
    the orbit is cut open elsewhere: the new sequence starts with the joined segment and goes on
    with the old segments after it, in the old cyclic order (``rotated``)."""
    n = len(sig)
    if n < 3:
        return []
    h, j = (i - 1) % n, (i + 1) % n
    a, b, c = sig[h], sig[i], sig[j]
    if a.via or b.via or a.mode != c.mode:
        return []
    if not 1 <= i <= n - 2:  # the joined segment would wrap around the orbit's start
        rest = [sig[(j + 1 + k) % n] for k in range(n - 3)]
        new_sig = [SegmentSpec(a.mode, c.exit, c.via)] + rest
        return [("excise", Signature(new_sig), {"kind": "excise", "h": h, "i": i, "j": j, "rotated": True})]
    new = list(sig)
    new[h] = SegmentSpec(a.mode, c.exit, c.via)
    keep = [k for k in range(n) if k not in (i, j)]
    new_sig = [new[k] for k in keep]
    return [("excise", Signature(new_sig), {"kind": "excise", "h": h, "i": i, "j": j})]


def _grazing_time(system, bvp_old, U_old, p, i, exit_name, n=201):
    """Where in segment i (rescaled time) the guard of its exit ``exit_name`` comes closest to
    firing: the argmax of the guard (times the exit's direction) on a fine grid; None where that
    guard is the segment's own exit and rises up to the segment's end."""
    mode = bvp_old.signature[i].mode
    k = _exit_number(system, mode, exit_name)
    tau = np.linspace(0.0, 1.0, n)
    X = bvp_old.states_at(U_old, i, tau)
    gf = system.guard_function(mode)
    g = np.array([float(np.asarray(gf(x, p)[0]).ravel()[k]) for x in X]) * _exit(system, mode, exit_name).direction
    # (the segment's own exit is zero at its end by construction: look inside and at the start)
    own = bvp_old.signature[i].exit == exit_name
    j = int(np.argmax(g[:-1] if own else g))
    if own and j == n - 2:
        # the segment's own exit guard rises up to the segment's end: no grazing inside it (the
        # change is the next segment vanishing there, e.g. a soft contact that shrinks to
        # nothing, where the guard's test inside the segment before is zero too)
        return None
    t, T = float(tau[j]), abs(float(bvp_old.durations(U_old)[i]))
    if 0 < j < n - 1 and T > 0:  # an interior maximum: Newton on the guard's rate, g' = 0
        for _ in range(6):
            x = bvp_old.states_at(U_old, i, [t])[0]
            _, dg, ddg = (float(np.asarray(v).ravel()[k]) for v in gf(x, p))
            if ddg == 0:
                break
            t_new = min(max(t - dg / ddg / T, tau[j - 1]), tau[j + 1])
            if abs(t_new - t) < 1e-15:
                break
            t = t_new
    return t


def _excursion_halfwidth(system, bvp_old, U_old, p, i, exit_name, tau):
    """Half the duration of an excursion through the guard of ``exit_name`` inserted at its
    maximum ``tau`` in segment i: sqrt(2 g / -g'') for a guard ``g`` above zero there (its
    quadratic model's crossings), or None."""
    mode = bvp_old.signature[i].mode
    k = _exit_number(system, mode, exit_name)
    d = _exit(system, mode, exit_name).direction
    x = bvp_old.states_at(U_old, i, [tau])[0]
    g, _, ddg = (d * float(np.asarray(v).ravel()[k]) for v in system.guard_function(mode)(x, p))
    if g > 0 and ddg < 0:
        return math.sqrt(2.0 * g / -ddg)
    return None


def _insert(system, sig, i, exit_name, at_start):
    """Sequences with an excursion inserted in segment i where the guard of its exit
    ``exit_name`` grazes (the inverse of :func:`_excise`): ``A --eA`` becomes
    ``A --e' | B --eb | A --eA`` (e' the exit of A on that guard, B its target, eb an exit of B
    back into A; B = A where e' leads back into A, e.g. an impact: ``A --e' | A --eA``).  Where
    the grazing is at the segment's start (``at_start``: a stick entered exactly at its release
    force), the first part is a zero-duration visit attached to the segment before."""
    n = len(sig)
    a = sig[i]
    mode = a.mode
    try:
        e1 = _exit(system, mode, exit_name)
    except Exception:
        return []
    b_mode = e1.target
    backs = [None] if b_mode == mode else [ex for ex in system.mode(b_mode).exits if ex.target == mode]
    h = (i - 1) % n
    out = []
    for eb in backs:
        new = list(sig)
        mid = [] if eb is None else [SegmentSpec(b_mode, eb.name)]
        if at_start:  # the visit follows the exit chain of the segment before (itself if alone)
            if n < 2 and not mid:
                continue
            before = SegmentSpec(sig[h].mode, sig[h].exit, tuple(sig[h].via) + ((mode, e1.name),))
            if n < 2:
                new = mid + [before]
            else:
                new[h] = before
                new[i:i + 1] = mid + [a]
        else:
            new[i:i + 1] = [SegmentSpec(mode, e1.name)] + mid + [a]
        tag = f"insert-{e1.name}" + ("" if eb is None else f"-{eb.name}")
        out.append((tag, Signature(new), {"kind": "insert", "i": i, "at_start": at_start, "mid": bool(mid),
                                          "exit": e1.name}))
    return out


def _joined(bvp_old, U_old, h, i, j, coll):
    """States of segments h, i, j of the old profile joined in time, on the basis times of
    ``coll``, and the total duration."""
    durs = np.abs(bvp_old.durations(U_old))
    T = float(durs[h] + durs[i] + durs[j])
    t = coll.basis_times() * T
    edges = np.cumsum([0.0, durs[h], durs[i], durs[j]])
    X = np.empty((len(t), bvp_old.n))
    for seg, (a, b) in zip((h, i, j), zip(edges[:-1], edges[1:])):
        sel = (t >= a) & (t <= b) if seg == j else (t >= a) & (t < b)
        if np.any(sel):
            X[sel] = bvp_old.states_at(U_old, seg, (t[sel] - a) / max(b - a, 1e-300))
    return X, T


def _guess(system, bvp_old, U_old, p, bvp_new, how, tiny):
    """Initial guess for ``bvp_new`` from the old profile: old segments are copied, a new
    short segment is a constant state of duration ``tiny``."""
    parts = bvp_old.unpack(U_old)
    sig_old = bvp_old.signature
    kind = how["kind"]
    new_parts = []
    if kind == "swap":
        h, i = how["h"], how["i"]
        for k, _ in enumerate(sig_old):
            if k == i:
                if how["as_segment"]:
                    X_h, _ = parts[h]
                    sg = bvp_new.signature[h]
                    x = _reset(system, sg.mode, sg.exit, X_h[-1], p)
                    new_parts.append((_constant(bvp_new.colls[len(new_parts)], x), tiny))
                continue
            X, T = parts[k]
            new_parts.append((X, T))
    elif kind == "demote":
        i = how["i"]
        for k, _ in enumerate(sig_old):
            if k == i:
                continue
            X, T = parts[k]
            if k == how["h"]:
                T = T + max(parts[i][1], 0.0)
            new_parts.append((X, T))
    elif kind == "promote":
        i, j = how["i"], how["j"]
        for k, sg in enumerate(sig_old):
            X, T = parts[k]
            new_parts.append((X, T))
            if k == i:
                x = X[-1]
                for mm, kk in exit_chain(system, sg)[:j + 1]:
                    x = np.array(system.reset_function(mm, kk)(x, p)).ravel()
                new_parts.append((None, x))
        # fill the constant segment now that its position (and collocation) is known
        filled = []
        for idx, (X, T) in enumerate(new_parts):
            if X is None:
                filled.append((_constant(bvp_new.colls[idx], T), tiny))
            else:
                filled.append((X, T))
        new_parts = filled
    elif kind == "insert":
        i = how["i"]
        X_i, T_i = parts[i]
        tau0 = how.get("tau", 0.0)
        for k, _ in enumerate(sig_old):
            if k != i:
                new_parts.append(parts[k])
                continue
            at = len(new_parts)
            mode = sig_old[i].mode
            t0 = t1 = tau0
            if not how["at_start"]:  # the part of segment i up to the excursion, then the rest
                half = _excursion_halfwidth(system, bvp_old, U_old, p, i, how["exit"], tau0) if how["mid"] else None
                if half is not None and T_i > 0:  # the excursion spans the guard's crossings
                    w = min(half / T_i, 0.5 * tau0, 0.5 * (1.0 - tau0))
                    t0, t1 = tau0 - w, tau0 + w
                c = bvp_new.colls[at]
                X1 = bvp_old.states_at(U_old, i, t0 * c.basis_times())
                new_parts.append((X1, t0 * T_i))
                x = _reset(system, mode, how["exit"], X1[-1], p)
            else:
                x = _reset(system, mode, how["exit"], X_i[0], p)
            if how["mid"]:
                c = bvp_new.colls[len(new_parts)]
                if t1 > t0:  # the old orbit across the excursion, through the entry's reset
                    Xm = bvp_old.states_at(U_old, i, t0 + (t1 - t0) * c.basis_times())
                    Xm = np.array([_reset(system, mode, how["exit"], xm, p) for xm in Xm])
                    new_parts.append((Xm, (t1 - t0) * T_i))
                else:
                    new_parts.append((_constant(c, x), tiny))
            c = bvp_new.colls[len(new_parts)]
            X2 = bvp_old.states_at(U_old, i, t1 + (1.0 - t1) * c.basis_times())
            new_parts.append((X2, (1.0 - t1) * T_i))
    elif kind == "excise" and how.get("rotated"):
        h, i, j = how["h"], how["i"], how["j"]
        n = len(sig_old)
        new_parts.append(_joined(bvp_old, U_old, h, i, j, bvp_new.colls[0]))
        new_parts += [parts[(j + 1 + k) % n] for k in range(n - 3)]
        drift = ~system.periodic_mask
        if np.any(drift):  # the drift coordinates anchored at the new start
            off = np.where(drift, new_parts[0][0][0], 0.0)[None, :]
            new_parts = [(X - off, T) for X, T in new_parts]
    elif kind == "excise":
        h, i, j = how["h"], how["i"], how["j"]
        for k, _ in enumerate(sig_old):
            if k in (i, j):
                continue
            if k == h:
                new_parts.append(_joined(bvp_old, U_old, h, i, j, bvp_new.colls[len(new_parts)]))
            else:
                new_parts.append(parts[k])
    else:  # pragma: no cover - internal
        raise ValueError(kind)
    return bvp_new.pack(new_parts)


def neighbour_candidates(problem, bvp_old: HybridOrbitBVP, U_old, p, index: int, *, ntst, ncol, monitors=None,
                         graze: str | None = None):
    """Candidate ``(name, bvp, U0)`` near a change located at segment ``index`` of the old
    signature: swaps of the events at both ends of segments ``index`` and ``index + 1``,
    demotion of segment ``index`` to a zero-duration visit, promotion of its visits, excision of
    segment ``index`` (or of the one after it) as a vanishing excursion, and - given ``graze``,
    the exit whose guard grazes in segment ``index`` - an excursion inserted where it grazes.
    The short segments get a duration of the order of the shortest old one."""
    system = problem.system
    sig = bvp_old.signature
    n = len(sig)
    tiny = _tiny(bvp_old, U_old, index % n)
    cands = []
    for i in (index % n, (index + 1) % n):
        cands += _swap(system, sig, i)
    cands += _demote(sig, index % n)
    cands += _promote(sig, index % n)
    for i in (index % n, (index + 1) % n):
        cands += _excise(system, sig, i)
    if graze is not None:
        try:
            tau = _grazing_time(system, bvp_old, U_old, p, index % n, graze)
        except Exception:
            tau = None
        if tau is not None:
            at_start = tau <= 1e-9
            for name, new_sig, how in _insert(system, sig, index % n, graze, at_start):
                how["tau"] = tau
                cands.append((name, new_sig, how))
    out, seen = [], set()
    for name, new_sig, how in cands:
        key = tuple(new_sig)
        if key in seen or key == tuple(sig):
            continue
        seen.add(key)
        posed = _posed(system, bvp_old, U_old, p, new_sig, how, tiny, ntst, ncol, monitors)
        if posed is not None:
            out.append((name,) + posed)
    return out


def _posed(system, bvp_old, U_old, p, new_sig, how, tiny, ntst, ncol, monitors):
    """``(bvp, U0)`` of the sequence ``new_sig`` with its guess from the old profile (see
    :func:`_guess`), or None where the sequence is not valid for the system or has no guess."""
    try:
        new_sig.validate(system)
    except Exception:
        return None
    bvp = HybridOrbitBVP(system, new_sig, ntst=ntst, ncol=ncol, monitors=monitors)
    try:
        return bvp, _guess(system, bvp_old, U_old, p, bvp, how, tiny)
    except Exception:
        return None


def _tiny(bvp_old, U_old, i):
    """The duration given to a new short segment near segment i: of the order of the shortest."""
    durs = np.abs(bvp_old.durations(U_old))
    return float(max(min(durs[i], 1e-6 * float(np.sum(durs))), 1e-10))


def inserted_excursions(problem, bvp_old: HybridOrbitBVP, U_old, p, index: int, exit_name: str, *, ntst, ncol,
                        monitors=None):
    """The sequences with an excursion through the guard of ``exit_name`` inserted where that
    guard grazes in segment ``index`` of the old orbit ``U_old`` (at the grazing itself: the new
    excursion has zero depth there), as ``(name, bvp, U0, depth)``.  ``depth`` names the unknown
    that measures how deep the new excursion is, to be held small and positive while the
    parameter is freed (:func:`hybridcont.orbits.restarts.held_insert_candidates`):
    ``("duration", k)`` - the duration of the inserted segment k (an excursion into another mode
    and back); ``("rate", k, mode, exit)`` - the rate at which the guard crosses at the end of
    segment k, into ``exit`` of ``mode`` (an impact: the excursion is the event itself)."""
    system = problem.system
    sig = bvp_old.signature
    n = len(sig)
    i = index % n
    try:
        tau = _grazing_time(system, bvp_old, U_old, p, i, exit_name)
    except Exception:
        return []
    if tau is None:
        return []
    tiny = _tiny(bvp_old, U_old, i)
    at_start = tau <= 1e-9
    out = []
    for name, new_sig, how in _insert(system, sig, i, exit_name, at_start):
        how["tau"] = tau
        posed = _posed(system, bvp_old, U_old, p, new_sig, how, tiny, ntst, ncol, monitors)
        if posed is None:
            continue
        bvp, U0 = posed
        if how["mid"]:
            depth = ("duration", i if at_start else i + 1)
        elif not at_start:
            depth = ("rate", i, sig[i].mode, exit_name)
        else:
            continue  # a zero-duration visit into the same mode: nothing measures its depth
        out.append((name, bvp, U0, depth))
    return out
