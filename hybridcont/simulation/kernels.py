"""Compiled kernels of the simulator (numba): exact flows, Taylor series, the event loop.

Modes are of three compiled kinds (``SR[0][q]``): ``KIND_EXACT`` (the flow of an affine
field, possibly extended by linear oscillators, with guards linear in the extended
state), ``KIND_CURVED`` (the same flow, guards evaluated on it by their Taylor program)
and ``KIND_SERIES`` (general fields: Taylor series of the field's program, see
:mod:`.series`).  Mode data are stacked arrays indexed by mode number ``q``, passed as
two tuples ``EX = (H, PT, PHI, G, NE, DIRS, TGT, R, POIN, HS, PTS, PHIS, GS)`` and ``SR`` (see
:meth:`hybridcont.simulation.simulator.ModeTables.kernel_tables`):

- ``H[q]``: grid step of the mode (model time units);
- ``PT[q, j]``: Taylor matrices ``(M h)^j / j!`` of the augmented matrix
  ``M = [[A, b], [0, 0]]`` (``j = 0..m``), so that ``w(t_k + tau h) = sum_j
  tau^j PT[q, j] w(t_k)`` to rounding for ``0 <= tau <= 1``;
- ``PHI[q] = exp(M h)`` (one grid step);
- ``G[q, i, j] = c_i^T PT[q, j]``: Taylor coefficients of exit guard ``i``;
- ``NE[q]``, ``DIRS[q, i]``, ``TGT[q, i]``: number of exits, crossing directions
  and target modes; ``R[q, i]``: augmented affine reset; ``POIN[q, i]``: 1 if the
  exit is the Poincare transition;
- ``HS[q], PTS[q], PHIS[q], GS[q]``: the slow twin of a mode with widely separated time
  scales (``HS[q] = 0``: none): step, Taylor matrices, step map and guard coefficients of the
  flow on its slow invariant subspace (``PTS[q, 0]`` is the spectral projector ``P_s``);
  :func:`advance` takes them once the fast part of the state has decayed to rounding.

``SR[22]`` is None when no mode of the system is curved or general (every mode an exact flow
with linear guards, resets affine or by program): numba then compiles the event loop without
the Taylor-series and curved-guard code (a variant per type of ``SR[22]``, each compiled on
first use and cached), which a first run on a machine would otherwise wait for.

Compile time (the first run of a version on a machine compiles every kernel it calls; see
:mod:`hybridcont.jit`): kernels called only from kernels are compiled without Python or C
entry points (:data:`.series.inner`); ``inline="always"`` only for small helpers in hot
loops (numba types and lowers an inlined body again at every call site); no slice
assignments (they compile numba's shape-mismatch error formatting) and no literal
arguments that would compile a kernel twice.

See :mod:`hybridcont.simulation.simulator` for the algorithm.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from . import series
from .series import inner as _inner

NSUB = 16
KIND_EXACT, KIND_CURVED, KIND_SERIES = 0, 1, 2
SERIES_STEP_COST = 20  # a Taylor step counts as this many exact-flow grid steps in a call's budget
FAST_NEGLIGIBLE = 64 * 2.220446049250313e-16  # a fast part below this (relative, x ||I - P_s||) is dropped
END_SLACK = 1e-14  # relative: events this close beyond the final time still count (at the final time)

# status codes of run_kernel.  ST_FULL and ST_BUDGET: call again (a buffer is full, or the
# call's step budget is spent: the kernel returns to Python in bounded chunks so that
# signals - Ctrl-C, SIGTERM - are handled); ST_STEPS / ST_PEREVENTS: more grid steps /
# events within one forcing period than the bound allows; ST_FAIL: the state stopped being
# finite (the caller raises).
ST_TIME, ST_PERIODS, ST_STEADY, ST_FULL, ST_CHAIN, ST_WINDOW, ST_EVENTS = 0, 1, 2, 3, 4, 5, 6
ST_BUDGET, ST_STEPS, ST_PEREVENTS, ST_FAIL = 7, 8, 9, 10

# layout of the int64 work array of run_kernel (kept across calls)
WK_STEPS, WK_EVENTS, WK_RESUME, WK_CALL = 0, 1, 2, 3


@njit(cache=True, inline="always")
def _copy(dst, src):
    """dst[:] = src[:len(dst)] by a loop (a slice assignment compiles numba's shape-mismatch
    error formatting into every kernel that has one)."""
    for r in range(dst.shape[0]):
        dst[r] = src[r]


@_inner
def horner2(c, nc, x):
    f = 0.0
    d = 0.0
    for j in range(nc - 1, -1, -1):
        d = d * x + f
        f = f * x + c[j]
    return f, d


@_inner
def first_root_on(c, nc, a, b):
    """Root of the polynomial c[:nc] in [a, b] with c(a) < 0 <= c(b): safeguarded Newton."""
    fa, _ = horner2(c, nc, a)
    fb, _ = horner2(c, nc, b)
    scale = 0.0
    for j in range(nc):
        scale = max(scale, abs(c[j]))
    x = a + (b - a) * (-fa) / (fb - fa) if fb > fa else 0.5 * (a + b)
    for _ in range(100):
        fx, dx = horner2(c, nc, x)
        if fx >= 0.0:
            b = x
        else:
            a = x
        if abs(fx) <= 1e-17 * scale or b - a <= 1e-16:
            break
        xn = x - fx / dx if dx != 0.0 else 0.5 * (a + b)
        if not (a < xn < b):
            xn = 0.5 * (a + b)
        if abs(xn - x) <= 1e-17:
            x = xn
            break
        x = xn
    fx, _ = horner2(c, nc, x)
    # converged to rounding: x is the root; otherwise b (phi(b) >= 0) is within the bracket width
    return x if fx >= -1e-15 * scale else b


@njit(cache=True)
def scan_poly(c, nc, tmax, gtol):
    """Smallest tau in (0, tmax] where phi (ascending coefficients c[:nc], phi(0) < 0 or
    deflated) reaches zero; -1 if none.  Sub-intervals of width 1/NSUB are excluded by
    max(phi_a, phi_b) + max|phi''| w^2 / 8 < 0; a maximum touching zero is a root."""
    cmax = 0.0
    for j in range(nc):
        cmax = max(cmax, abs(c[j]))
    while nc > 1 and abs(c[nc - 1]) <= 1e-19 * cmax:
        nc -= 1
    m2 = 0.0
    for j in range(2, nc):
        m2 += j * (j - 1) * abs(c[j])
    w = 1.0 / NSUB
    slack = m2 * w * w / 8.0
    fa, _ = horner2(c, nc, 0.0)
    for l in range(NSUB):
        a = l * w
        if a >= tmax:
            return -1.0
        b = min((l + 1) * w, tmax)
        fb, _ = horner2(c, nc, b)
        if max(fa, fb) + slack < -gtol:
            fa = fb
            continue
        if fa >= -gtol and a > 0.0:
            return a
        if a == 0.0 and fa >= 0.0:
            # starting exactly at zero (a deflated guard): if phi turns negative first,
            # the root is the next one, possibly very close to 0: scan geometrically
            _, da0 = horner2(c, nc, 0.0)
            if da0 < 0.0 or fa == 0.0:
                t_neg = -1.0
                for kk in range(60, -1, -1):
                    tk = b * 2.0 ** (-kk)
                    fk_, _ = horner2(c, nc, tk)
                    if fk_ < 0.0:
                        t_neg = tk
                    elif t_neg > 0.0:
                        return first_root_on(c, nc, t_neg, tk)
                    elif kk == 60 and fk_ > gtol:
                        return 0.0
                if t_neg > 0.0:
                    fa = fb
                    continue
            if fb >= 0.0:
                return 0.0
        if fb >= 0.0:
            if fa < 0.0:
                return first_root_on(c, nc, a, b)
            return a
        _, da = horner2(c, nc, a)
        _, db = horner2(c, nc, b)
        if da > 0.0 and db < 0.0:
            lo = a
            hi = b
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                _, dm = horner2(c, nc, mid)
                if dm > 0.0:
                    lo = mid
                else:
                    hi = mid
                if hi - lo < 1e-15:
                    break
            tm = 0.5 * (lo + hi)
            fm, _ = horner2(c, nc, tm)
            if fm >= -gtol:
                if fm >= 0.0:
                    return first_root_on(c, nc, a, tm)
                return tm
        fa = fb
    return -1.0


@_inner
def taylor_eval(PTq, w, tau, out):
    m1 = PTq.shape[0]
    n1 = w.shape[0]
    for r in range(n1):
        out[r] = 0.0
    tj = 1.0
    for j in range(m1):
        for r in range(n1):
            s = 0.0
            for k in range(n1):
                s += PTq[j, r, k] * w[k]
            out[r] += tj * s
        tj *= tau


@njit(cache=True, inline="always")
def _guard_tau(c, m1, d, deflated, lim, gtol):
    """First tau in (0, lim] where the guard with local Taylor coefficients c[:m1] (crossing
    direction d) fires, or -1.  c is signed in place.  ``deflated``: the guard is zero at
    tau = 0 (just crossed) and its root there is divided out."""
    if deflated:
        sg = float(d)
        if d == 0:
            sg = 1.0
            for j in range(1, m1):
                if c[j] != 0.0:
                    sg = -1.0 if c[j] > 0 else 1.0
                    break
        for j in range(m1 - 1):
            c[j] = sg * c[j + 1]
        c[m1 - 1] = 0.0
        # the immediate-firing check said this guard does not fire now: a slope towards
        # the firing side below its tolerance must not make a root at tau = 0 (it would
        # chatter with the reverse transition)
        if c[0] > 0.0:
            c[0] = 0.0
    else:
        sg = float(d)
        if d == 0:
            sg = -1.0 if c[0] > 0 else 1.0
        for j in range(m1):
            c[j] *= sg
    bound = c[0]
    for j in range(1, m1):
        bound += abs(c[j])
    if bound < -gtol:
        return -1.0
    return scan_poly(c, m1, lim, gtol)


@_inner
def _prg(SR):
    return (SR[9], SR[10], SR[11], SR[12], SR[13], SR[14], SR[15], SR[16], SR[17], SR[18], SR[19], SR[20])


@njit(cache=True)
def scratch(EX, SR, n1):
    """Work arrays of the kernels (allocated once per kernel call, not per step or event):
    (w, wn, c, Z, W, OUT, zn, GC, Z1, W1, OUT1)."""
    m1 = EX[1].shape[1]
    ne_max = EX[3].shape[1]
    n = SR[5]
    L = SR[21]
    return (np.empty(n1), np.empty(n1), np.empty(m1), np.zeros((n, m1)), np.zeros((L, m1)),
            np.zeros((n + ne_max, m1)), np.empty(n), np.empty((ne_max, 3)), np.empty((n, 1)), np.empty((L, 1)),
            np.empty((max(n, n1), 1)))


@_inner
def _guard_series_exact(w, PTq, pid, n, P, PRG, Zs, W, OUT):
    """Taylor coefficients (local time tau of the grid step) of the guards of an exact-flow
    mode with curved guards: the exact state polynomial pushed through the guard program."""
    m1 = PTq.shape[0]
    n1 = w.shape[0]
    for j in range(m1):
        for r in range(n):
            s = 0.0
            for k in range(n1):
                s += PTq[j, r, k] * w[k]
            Zs[r, j] = s
    series.prog_eval(pid, m1 - 1, False, 0, Zs, P, W, OUT, *PRG)


@njit(cache=True)
def advance(q, w0, t_rem, deflate, gtol, H, PT, PHI, G, NE, DIRS, HS, PTS, PHIS, GS, w_out, max_steps):
    """Advance exact-flow mode q (guards linear in the extended state) from augmented state
    w0 by at most t_rem, taking at most max_steps grid steps.

    Returns (dt, exit index, grid steps taken); the end state is written to w_out.  The exit
    index is -1 when t_rem is reached without an event, -2 when max_steps grid steps were
    taken first (continue from w_out with deflate all False)."""
    n1 = w0.shape[0]
    m1 = PT.shape[1]
    e = np.empty((1, 1))
    return _advance_exact(q, w0, t_rem, deflate, gtol, H, PT, PHI, G, NE, DIRS, HS, PTS, PHIS, GS, w_out,
                          max_steps, -1, 0, H,
                          (H, H, H, H, H, H, H, H, H, H, H, H), np.empty(n1), np.empty(n1), np.empty(m1), e, e, e, None)


@njit(cache=True, inline="always")
def _fast_part_negligible(PSq, w, pfn):
    """Whether the fast part ``(I - P_s) w`` of w is rounding (P_s = PSq, ||I - P_s|| = pfn)."""
    n1 = w.shape[0]
    wmax = 0.0
    for r in range(n1):
        wmax = max(wmax, abs(w[r]))
    fmax = 0.0
    for r in range(n1):
        s = w[r]
        for k in range(n1):
            s -= PSq[r, k] * w[k]
        fmax = max(fmax, abs(s))
    return fmax <= FAST_NEGLIGIBLE * pfn * wmax


@njit(cache=True, inline="always")
def _projector_norm(PSq):
    n1 = PSq.shape[0]
    pfn = 0.0
    for r in range(n1):
        s = 0.0
        for k in range(n1):
            s += abs((1.0 if r == k else 0.0) - PSq[r, k])
        pfn = max(pfn, s)
    return max(pfn, 1.0)


@_inner
def _advance_exact(q, w0, t_rem, deflate, gtol, H, PT, PHI, G, NE, DIRS, HS, PTS, PHIS, GS, w_out, max_steps,
                   pid, n, P, PRG, w, wn, c, Zs, W, OUT, general):
    ne = NE[q]
    m1 = PT.shape[1]
    n1 = w0.shape[0]
    _copy(w, w0)
    curved = pid >= 0
    t_done = 0.0
    first = True
    steps = 0
    # a mode with a slow twin (widely separated time scales, fast part stable) takes the
    # full grid steps only while the fast part of the state is above rounding, then the slow
    # twin's steps: the guards' excursion on a step is the slow flow's alone
    fast = HS[q] > 0.0
    pfn = _projector_norm(PTS[q, 0]) if fast else 1.0
    h = H[q]
    PTq, PHIq, Gq = PT[q], PHI[q], G[q]
    while True:
        if fast and _fast_part_negligible(PTS[q, 0], w, pfn):
            fast = False
            h = HS[q]
            PTq, PHIq, Gq = PTS[q], PHIS[q], GS[q]
        tmax = 1.0
        if t_rem - t_done < h:
            tmax = (t_rem - t_done) / h
        best_tau = -1.0
        best_i = -1
        if general is not None:  # (pruned at compile time for systems without curved modes)
            if curved and ne > 0:
                _guard_series_exact(w, PTq, pid, n, P, PRG, Zs, W, OUT)
        for i in range(ne):
            if curved:
                for j in range(m1):
                    c[j] = OUT[i, j]
            else:
                for j in range(m1):
                    s = 0.0
                    for k in range(n1):
                        s += Gq[i, j, k] * w[k]
                    c[j] = s
            lim = tmax if best_tau < 0 else min(tmax, best_tau)
            tau = _guard_tau(c, m1, DIRS[q, i], first and deflate[i], lim, gtol)
            if tau >= 0.0 and (best_tau < 0.0 or tau < best_tau):
                best_tau = tau
                best_i = i
        if best_i >= 0:
            taylor_eval(PTq, w, best_tau, w_out)
            return t_done + best_tau * h, best_i, steps
        if tmax < 1.0 or t_done + h >= t_rem:
            taylor_eval(PTq, w, min(tmax, 1.0), w_out)
            return t_rem, -1, steps
        for r in range(n1):
            s = 0.0
            for k in range(n1):
                s += PHIq[r, k] * w[k]
            wn[r] = s
        _copy(w, wn)
        t_done += h
        first = False
        steps += 1
        if steps >= max_steps:
            _copy(w_out, w)
            return t_done, -2, steps


@_inner
def _series_step(Z, OUT, n, ne, m, z, hmax):
    """Jorba-Zou step size: the last two terms of the state and guard series below TAYLOR_TOL (relative)."""
    zs = 1.0
    for i in range(n):
        zs = max(zs, abs(z[i]))
    h = np.inf
    for k in range(m - 1, m + 1):
        nk = 0.0
        for i in range(n):
            nk = max(nk, abs(Z[i, k]))
        if nk > 0.0:
            h = min(h, (series.TAYLOR_TOL * zs / nk) ** (1.0 / k))
        for i in range(ne):
            gk = abs(OUT[n + i, k])
            if gk > 0.0:
                h = min(h, (series.TAYLOR_TOL * max(zs, abs(OUT[n + i, 0])) / gk) ** (1.0 / k))
    return min(h, hmax)


@_inner
def _series_eval(Z, n, m, s, out):
    for i in range(n):
        acc = 0.0
        for k in range(m, -1, -1):
            acc = acc * s + Z[i, k]
        out[i] = acc


@_inner
def taylor_advance(q, w0, t_rem, deflate, gtol, EX, SR, w_out, max_steps, SC):
    """Advance general mode q (Taylor series of its program) from w0 by at most t_rem; same
    returns as :func:`advance`, plus exit index -3 when the state stops being finite."""
    NE, DIRS = EX[4], EX[5]
    ne = NE[q]
    n = SR[5]
    pid = SR[1][q]
    m = series.TAYLOR_DEGREE
    m1 = m + 1
    Z, W, OUT, c, zn = SC[3], SC[4], SC[5], SC[2], SC[6]
    z = SC[0][:n]
    _copy(z, w0)
    prg = _prg(SR)
    _copy(w_out, w0)
    t_done = 0.0
    first = True
    steps = 0
    while True:
        for i in range(n):
            Z[i, 0] = z[i]
        series.prog_eval(pid, m, True, n, Z, SR[7], W, OUT, *prg)
        h = _series_step(Z, OUT, n, ne, m, z, SR[8])
        if not (h > 0.0 and h < np.inf):
            for i in range(n):
                w_out[i] = z[i]
            return t_done, -3, steps
        last = False
        if t_rem - t_done <= h:
            h = t_rem - t_done
            last = True
        best_tau = -1.0
        best_i = -1
        for i in range(ne):
            hk = 1.0
            for k in range(m1):
                c[k] = OUT[n + i, k] * hk
                hk *= h
            lim = 1.0 if best_tau < 0 else best_tau
            tau = _guard_tau(c, m1, DIRS[q, i], first and deflate[i], lim, gtol)
            if tau >= 0.0 and (best_tau < 0.0 or tau < best_tau):
                best_tau = tau
                best_i = i
        if best_i >= 0:
            _series_eval(Z, n, m, best_tau * h, zn)
            for i in range(n):
                w_out[i] = zn[i]
            return t_done + best_tau * h, best_i, steps
        _series_eval(Z, n, m, h, zn)
        for i in range(n):
            if not np.isfinite(zn[i]):
                for r in range(n):
                    w_out[r] = z[r]
                return t_done, -3, steps
            z[i] = zn[i]
        steps += 1
        first = False
        if last:
            for i in range(n):
                w_out[i] = z[i]
            return t_rem, -1, steps
        t_done += h
        if steps >= max_steps:
            for i in range(n):
                w_out[i] = z[i]
            return t_done, -2, steps


@njit(cache=True)
def advance_any(q, w0, t_rem, deflate, gtol, EX, SR, w_out, max_steps, SC):
    """Advance mode q of any compiled kind (see :func:`advance`); SC: :func:`scratch`."""
    return _advance_any(q, w0, t_rem, deflate, gtol, EX, SR, w_out, max_steps, SC, SR[22])


@_inner
def _advance_any(q, w0, t_rem, deflate, gtol, EX, SR, w_out, max_steps, SC, general):
    """:func:`advance_any`; ``general`` (``SR[22]``) is None when no mode of the system is curved
    or general: the Taylor-series and curved-guard code is then pruned at compile time (numba
    compiles a variant per type of ``general``)."""
    pid = -1  # exact flow, linear guards
    if general is not None:
        kind = SR[0][q]
        if kind == KIND_SERIES:
            return taylor_advance(q, w0, t_rem, deflate, gtol, EX, SR, w_out, max_steps, SC)
        if kind == KIND_CURVED:
            pid = SR[2][q]  # guards evaluated by their program on the flow
    return _advance_exact(q, w0, t_rem, deflate, gtol, EX[0], EX[1], EX[2], EX[3], EX[4], EX[5], EX[9], EX[10],
                          EX[11], EX[12], w_out, max_steps, pid, SR[5], SR[7], _prg(SR), SC[0], SC[1], SC[2], SC[3],
                          SC[4], SC[5], general)


@_inner
def _firing_from(GC, ne, h, DIRSq, tol, deflate_out):
    """Exit that fires at once from guard coefficients GC[i, 0..2] in local time tau = t / h."""
    best = -1
    best_v = 0.0
    for i in range(ne):
        v, zero = _fires(GC[i, 0], GC[i, 1] / h, 2.0 * GC[i, 2] / (h * h), DIRSq[i], tol)
        deflate_out[i] = zero
        if v >= 0.0 and (best < 0 or v > best_v):
            best = i
            best_v = v
    return best


@_inner
def _fires(g, dg, ddg, d, tol):
    """(score, zero) of a guard with value g and time derivatives dg, ddg, crossing direction d:
    score >= 0 if it fires at once (its violation, 0 at a touching zero), -1 if not; zero: the
    guard is zero to rounding."""
    # a guard zero to rounding (e.g. the one just crossed) is deflated by advance(); its
    # firing must then be decided as if it were exactly zero - by its derivatives - or a
    # residue of 1e-9 on either side makes two reverse transitions chatter at one instant
    zero = abs(g) <= 1e3 * tol
    best = -1.0
    for sidx in range(2):
        if d != 0 and sidx == 1:
            break
        s = float(d) if d != 0 else (1.0 if sidx == 0 else -1.0)
        v = s * g
        score = -1.0
        if v > tol and not (zero and s * dg < -tol):
            score = v
        elif v >= -tol or zero:
            d1 = s * dg
            d2 = s * ddg
            if d1 > tol or (abs(d1) <= tol and d2 > tol):
                score = 0.0
        if score > best:
            best = score
    return best, zero


@_inner
def firing(q, w, gtol_rel, H, G, NE, DIRS, deflate_out):
    """Exit of exact-flow mode q (linear guards) that fires at once at augmented state w (-1 if
    none); also marks in deflate_out the guards that are zero to rounding (to be deflated)."""
    ne = NE[q]
    n1 = w.shape[0]
    h = H[q]
    scale = 1.0
    for k in range(n1 - 1):
        scale = max(scale, 1.0 + abs(w[k]))
    tol = gtol_rel * scale
    best = -1
    best_v = 0.0
    for i in range(ne):
        g = 0.0
        g1 = 0.0
        g2 = 0.0
        for k in range(n1):
            g += G[q, i, 0, k] * w[k]
            g1 += G[q, i, 1, k] * w[k]
            g2 += G[q, i, 2, k] * w[k]
        v, zero = _fires(g, g1 / h, 2.0 * g2 / (h * h), DIRS[q, i], tol)
        deflate_out[i] = zero
        if v >= 0.0 and (best < 0 or v > best_v):
            best = i
            best_v = v
    return best


@njit(cache=True)
def firing_any(q, w, gtol_rel, EX, SR, deflate_out, SC):
    """:func:`firing` for a mode of any kind (the guard series of curved or general modes)."""
    return _firing_any(q, w, gtol_rel, EX, SR, deflate_out, SC, SR[22])


@_inner
def _firing_any(q, w, gtol_rel, EX, SR, deflate_out, SC, general):
    """:func:`firing_any`; ``general`` as in :func:`_advance_any`."""
    H, PT, G, NE, DIRS = EX[0], EX[1], EX[3], EX[4], EX[5]
    if general is None:
        return firing(q, w, gtol_rel, H, G, NE, DIRS, deflate_out)
    kind = SR[0][q]
    if kind == KIND_EXACT:
        return firing(q, w, gtol_rel, H, G, NE, DIRS, deflate_out)
    ne = NE[q]
    if ne == 0:
        return -1
    n1 = w.shape[0]
    n = SR[5]
    scale = 1.0
    for k in range(n1 - 1):
        scale = max(scale, 1.0 + abs(w[k]))
    W, GC, Zs, OUT = SC[4], SC[7], SC[3], SC[5]
    if kind == KIND_CURVED:
        _guard_series_exact(w, PT[q], SR[2][q], n, SR[7], _prg(SR), Zs, W, OUT)
        for i in range(ne):
            for j in range(3):
                GC[i, j] = OUT[i, j]
        return _firing_from(GC, ne, H[q], DIRS[q], gtol_rel * scale, deflate_out)
    Z = SC[3]
    for i in range(n):
        Z[i, 0] = w[i]
    prg = _prg(SR)
    series.prog_eval(SR[1][q], 2, True, n, Z, SR[7], W, OUT, *prg)
    for i in range(ne):
        for j in range(3):
            GC[i, j] = OUT[n + i, j]
    return _firing_from(GC, ne, 1.0, DIRS[q], gtol_rel * scale, deflate_out)


@_inner
def reset_any(q, i, w, wr, EX, SR, SC):
    """State after exit i of mode q: the affine reset R[q, i] or the reset program; then the
    oscillator states of the extended state are set from the new state (cos, sin of their phases)."""
    R = EX[7]
    n1 = w.shape[0]
    n = SR[5]
    pid = SR[3][q, i]
    if pid < 0:
        affine_reset(R, q, i, w, wr)
    else:
        Z, W, OUT = SC[8], SC[9], SC[10]
        for r in range(n):
            Z[r, 0] = w[r]
        prg = _prg(SR)
        series.prog_eval0(pid, Z, SR[7], W, OUT, *prg)
        for r in range(n):
            wr[r] = OUT[r, 0]
        wr[n1 - 1] = 1.0
    augment(wr, SR, SC)


@njit(cache=True, inline="always")
def affine_reset(R, q, i, w, wr):
    """wr = R[q, i] w: the augmented affine reset of exit i of mode q (last entry 1)."""
    n1 = w.shape[0]
    for r in range(n1):
        acc = 0.0
        for k in range(n1):
            acc += R[q, i, r, k] * w[k]
        wr[r] = acc
    wr[n1 - 1] = 1.0


@njit(cache=True, inline="always")
def augment(w, SR, SC):
    """Set the oscillator entries w[n:n+2K] = (cos a_j, sin a_j) of the extended state from w[:n]."""
    pid = SR[4][0]
    if pid < 0:
        return
    n = SR[5]
    Z, W, OUT = SC[8], SC[9], SC[10]
    for r in range(n):
        Z[r, 0] = w[r]
    no = SR[20][pid]
    prg = _prg(SR)
    series.prog_eval0(pid, Z, SR[7], W, OUT, *prg)
    for r in range(no):
        w[n + r] = OUT[r, 0]


@_inner
def _mismatch(PZ, a, lag, mask):
    scale = 1.0
    e = 0.0
    for r in range(mask.shape[0]):
        if mask[r]:
            scale = max(scale, 1.0 + abs(PZ[a, r]))
            e = max(e, abs(PZ[a, r] - PZ[a - lag, r]))
    return e / scale


@njit(cache=True)
def _steady_check(PZ, npz, mask, kmax, tol):
    """:func:`hybridcont.simulation.simulator.detect_period` on the samples PZ[:npz] (two repeats)."""
    for k in range(1, kmax + 1):
        if npz < 2 * k + 1:
            return -1, 0.0
        err = max(_mismatch(PZ, npz - 1, k, mask), _mismatch(PZ, npz - 1 - k, k, mask))
        if err <= tol:
            for d in range(1, k):
                if k % d == 0 and npz >= 3 * d + 1:
                    m0 = _mismatch(PZ, npz - 1, d, mask)
                    m1 = _mismatch(PZ, npz - 1 - d, d, mask)
                    m2 = _mismatch(PZ, npz - 1 - 2 * d, d, mask)
                    if m1 - m0 > 1e-3 * m1 and m2 - m1 > 1e-3 * m2:
                        return -1, 0.0
            return k, err
    return -1, 0.0


@njit(cache=True, inline="always")
def _immediate(q, w, t, nseg, npz, nev, gtol_rel, max_chain, EX, SR, deflate, wr, record,
               SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X, PZ, PT_T, PT_SEG, SC, general):
    """Transitions that fire at once at time t (recorded as zero-duration segments); w is
    updated in place.  Returns (ok, q, nseg, npz, nev); ok is False after more than
    max_chain of them (Zeno)."""
    TGT, R, POIN = EX[6], EX[7], EX[8]
    PIDR, K = SR[3], SR[6]
    n1 = w.shape[0]
    chain = 0
    while True:
        i = _firing_any(q, w, gtol_rel, EX, SR, deflate, SC, general)
        if i < 0:
            return True, q, nseg, npz, nev
        chain += 1
        if chain > max_chain:
            return False, q, nseg, npz, nev
        if record:
            SEG_Q[nseg] = q
            SEG_T[nseg, 0] = t
            SEG_T[nseg, 1] = t
            _copy(SEG_Z0[nseg], w)
            _copy(SEG_Z1[nseg], w)
            SEG_X[nseg] = i
            nseg += 1
        if PIDR[q, i] < 0 and K == 0:
            affine_reset(R, q, i, w, wr)
        else:
            reset_any(q, i, w, wr, EX, SR, SC)
        _copy(w, wr)
        nev += 1
        if POIN[q, i]:
            _copy(PZ[npz], w)
            PT_T[npz] = t
            PT_SEG[npz] = nseg
            npz += 1
        q = TGT[q, i]


@njit(cache=True)
def run_kernel(q, w, t, t_stop, max_periods, n_poin0, max_events, n_events0, EX, SR,
               gtol_rel, max_chain, zeno_n, zeno_window,
               stop_steady, steady_tol, kmax, min_periods, mask,
               record, SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X, PZ, PT_T, PT_SEG,
               max_steps_call, max_steps_period, max_events_period, WORK, PEND):
    """Event loop over modes of every compiled kind (exact flows, exact flows with curved
    guards, Taylor series), resets affine or compiled.

    ``EX = (H, PT, PHI, G, NE, DIRS, TGT, R, POIN, HS, PTS, PHIS, GS)`` are the mode tables and ``SR`` the
    series tables (:meth:`hybridcont.simulation.simulator.ModeTables.kernel_tables`).
    Returns (status, q, t, n_segments, n_poincare, n_events); the final augmented state
    is left in ``w``.  Stops at t_stop, after max_periods Poincare samples (counting from
    n_poin0), at a confirmed steady state, when a buffer is full (ST_FULL: call again),
    after max_steps_call steps (ST_BUDGET: call again; the segment in progress is
    continued), on more than max_steps_period steps or max_events_period events since
    the last Poincare sample (ST_STEPS, ST_PEREVENTS), when the state stops being finite
    (ST_FAIL), or on Zeno behaviour.

    ``WORK`` (int64, kept across calls): [WK_STEPS] steps and [WK_EVENTS] events since the
    last Poincare sample, [WK_RESUME] 1 if a segment is in progress (started at time
    PEND[0] from state PEND[1:]), [WK_CALL] steps of this call (output)."""
    H, PT, PHI, G, NE, DIRS, TGT, R, POIN = EX[0], EX[1], EX[2], EX[3], EX[4], EX[5], EX[6], EX[7], EX[8]
    KIND, PIDR, K = SR[0], SR[3], SR[6]
    n1 = w.shape[0]
    ne_max = G.shape[1]
    cap_seg = SEG_Q.shape[0]
    cap_p = PZ.shape[0]
    nseg = np.int64(0)  # not the literal 0: _immediate is then compiled once, not for Literal[int](0) too
    npz = n_poin0
    nev = n_events0
    ring = np.empty(zeno_n)
    nring = 0
    deflate = np.zeros(ne_max, dtype=np.bool_)
    w_end = np.empty(n1)
    wr = np.empty(n1)
    seg_z0 = np.empty(n1 - 1)
    SC = scratch(EX, SR, n1)
    general = SR[22]  # None: no curved or general mode (their code is not compiled)
    margin = max_chain + 2
    steps_call = 0
    WORK[WK_CALL] = 0
    if (record and nseg + margin > cap_seg) or npz + margin > cap_p:
        return ST_FULL, q, t, nseg, npz, nev
    resume = WORK[WK_RESUME] == 1
    if resume:
        seg_t0 = PEND[0]
        _copy(seg_z0, PEND[1:])
    else:
        # immediate transitions at the initial state
        ok, q, nseg, npz, nev = _immediate(q, w, t, nseg, npz, nev, gtol_rel, max_chain, EX, SR, deflate, wr,
                                           record, SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X, PZ, PT_T, PT_SEG, SC,
                                           general)
        if not ok:
            return ST_CHAIN, q, t, nseg, npz, nev
        seg_t0 = t
    while True:
        if not resume:
            if max_periods >= 0 and npz - n_poin0 >= max_periods:
                return ST_PERIODS, q, t, nseg, npz, nev
            if t >= t_stop:
                return ST_TIME, q, t, nseg, npz, nev
            if nev >= max_events:
                return ST_EVENTS, q, t, nseg, npz, nev
            if (record and nseg + margin > cap_seg) or npz + margin > cap_p:
                return ST_FULL, q, t, nseg, npz, nev
            seg_t0 = t
            _copy(seg_z0, w)
        resume = False
        scale = 1.0
        for k in range(n1 - 1):
            scale = max(scale, 1.0 + abs(w[k]))
        cost = SERIES_STEP_COST if SR[0][q] == KIND_SERIES else 1
        budget = min((max_steps_call - steps_call) // cost, max_steps_period + 1 - WORK[WK_STEPS])
        # an event at the final time to rounding belongs to the run: look a few ulps beyond it
        t_rem = t_stop - t + END_SLACK * max(1.0, abs(t_stop))
        dt, i, ns = _advance_any(q, w, t_rem, deflate, gtol_rel * scale, EX, SR, w_end, max(budget, 1), SC, general)
        steps_call += ns * cost
        WORK[WK_CALL] = steps_call
        WORK[WK_STEPS] += ns
        if i <= -2:
            # step budget spent inside the segment (or the state blew up): keep its start
            t = t + dt
            _copy(w, w_end)
            PEND[0] = seg_t0
            _copy(PEND[1:], seg_z0)
            WORK[WK_RESUME] = 1
            for k in range(ne_max):
                deflate[k] = False
            if i == -3:
                return ST_FAIL, q, t, nseg, npz, nev
            if WORK[WK_STEPS] > max_steps_period:
                return ST_STEPS, q, t, nseg, npz, nev
            return ST_BUDGET, q, t, nseg, npz, nev
        WORK[WK_RESUME] = 0
        t1 = min(t + dt, t_stop) if i >= 0 else t_stop
        if record:
            SEG_Q[nseg] = q
            SEG_T[nseg, 0] = seg_t0
            SEG_T[nseg, 1] = t1
            _copy(SEG_Z0[nseg], seg_z0)
            _copy(SEG_Z1[nseg], w_end)
            SEG_X[nseg] = i
            nseg += 1
        t = t1
        if i < 0:
            _copy(w, w_end)
            return ST_TIME, q, t, nseg, npz, nev
        if PIDR[q, i] < 0 and K == 0:
            affine_reset(R, q, i, w_end, wr)
        else:
            reset_any(q, i, w_end, wr, EX, SR, SC)
        _copy(w, wr)
        nev += 1
        ring[nring % zeno_n] = t
        nring += 1
        if nring >= zeno_n:
            oldest = ring[nring % zeno_n]
            if t - oldest < zeno_window:
                return ST_WINDOW, TGT[q, i], t, nseg, npz, nev
        poin = POIN[q, i]
        q = TGT[q, i]
        npz_before = npz
        if poin:
            _copy(PZ[npz], w)
            PT_T[npz] = t
            PT_SEG[npz] = nseg
            npz += 1
            WORK[WK_STEPS] = 0
            WORK[WK_EVENTS] = 0
            if stop_steady and npz - n_poin0 >= min_periods:
                k, err = _steady_check(PZ, npz, mask, kmax, steady_tol)
                if k > 0:
                    return ST_STEADY, q, t, nseg, npz, nev
        # immediate transitions
        nev_before = nev
        ok, q, nseg, npz, nev = _immediate(q, w, t, nseg, npz, nev, gtol_rel, max_chain, EX, SR, deflate, wr,
                                           record, SEG_Q, SEG_T, SEG_Z0, SEG_Z1, SEG_X, PZ, PT_T, PT_SEG, SC,
                                           general)
        if npz > npz_before + (1 if poin else 0):
            WORK[WK_STEPS] = 0
            WORK[WK_EVENTS] = 0
        WORK[WK_EVENTS] += 1 + nev - nev_before
        if not ok:
            return ST_CHAIN, q, t, nseg, npz, nev
        if WORK[WK_EVENTS] > max_events_period:
            return ST_PEREVENTS, q, t, nseg, npz, nev
        if steps_call >= max_steps_call:
            return ST_BUDGET, q, t, nseg, npz, nev


@njit(cache=True)
def sample_segment(q, w0, dts, H, PT, PHI, HS, PTS, PHIS, out):
    """States at local times dts (sorted, >= 0) of exact-flow mode q from augmented w0 -> out
    rows: the grid of :func:`advance` (full steps while the fast part lasts, then the slow twin's)."""
    n1 = w0.shape[0]
    w = w0.copy()
    wn = np.empty(n1)
    tmp = np.empty(n1)
    fast = HS[q] > 0.0
    pfn = _projector_norm(PTS[q, 0]) if fast else 1.0
    h = H[q]
    PTq, PHIq = PT[q], PHI[q]
    t_k = 0.0
    for idx in range(dts.shape[0]):
        dt = dts[idx]
        while True:
            if fast and _fast_part_negligible(PTS[q, 0], w, pfn):
                fast = False
                h = HS[q]
                PTq, PHIq = PTS[q], PHIS[q]
            if dt - t_k <= h:
                break
            for r in range(n1):
                s = 0.0
                for c in range(n1):
                    s += PHIq[r, c] * w[c]
                wn[r] = s
            _copy(w, wn)
            t_k += h
        tau = (dt - t_k) / h
        if tau < 0.0:
            tau = 0.0
        taylor_eval(PTq, w, tau, tmp)
        _copy(out[idx], tmp)


@njit(cache=True)
def sample_series(q, z0, dts, EX, SR, out):
    """States at local times dts (sorted, >= 0) of general mode q from state z0: the same
    Taylor steps as :func:`taylor_advance` (so the same trajectory), evaluated in between."""
    n = SR[5]
    pid = SR[1][q]
    ne = EX[4][q]
    m = series.TAYLOR_DEGREE
    m1 = m + 1
    Z = np.zeros((n, m1))
    W = np.zeros((SR[21], m1))
    OUT = np.zeros((n + EX[3].shape[1], m1))
    z = z0[:n].copy()
    zn = np.empty(n)
    prg = _prg(SR)
    t_k = 0.0
    h = -1.0
    idx = 0
    nd = dts.shape[0]
    while idx < nd:
        for i in range(n):
            Z[i, 0] = z[i]
        series.prog_eval(pid, m, True, n, Z, SR[7], W, OUT, *prg)
        h = _series_step(Z, OUT, n, ne, m, z, SR[8])
        if not (h > 0.0 and h < np.inf):
            for r in range(idx, nd):
                for i in range(n):
                    out[r, i] = np.nan
            return
        while idx < nd and dts[idx] - t_k <= h:
            _series_eval(Z, n, m, max(dts[idx] - t_k, 0.0), zn)
            for i in range(n):
                out[idx, i] = zn[i]
            idx += 1
        _series_eval(Z, n, m, h, zn)
        _copy(z, zn)
        t_k += h
