"""Model quantities at simulated states: the readout of a problem's channels.

:class:`Readout` evaluates named coordinates and outputs of a problem at many states at
once.  Where a quantity is affine in the state (in a given mode, for outputs), its
coefficients are computed once per parameter vector by one CasADi call and applied as
a matrix product; other quantities go through mapped CasADi functions.
"""
from __future__ import annotations

import functools

import casadi as ca
import numpy as np

__all__ = ["Readout", "readout", "DenseOrbit", "ChannelTable"]


class Readout:
    """Values of ``sources`` (coordinate or output names of ``problem``) at states."""

    def __init__(self, problem, sources):
        self.problem = problem
        sys_ = problem.system
        self.sources = list(dict.fromkeys(sources))
        self.coords = [s for s in self.sources if s in problem.coordinates]
        self.outputs = [s for s in self.sources if s not in problem.coordinates]
        z, p = sys_.z, sys_.p
        outs = []
        layout = []  # (kind, name, mode or None, affine)
        for nm in self.coords:
            e = problem.coordinates[nm].expr
            e = ca.SX(e) if isinstance(e, (int, float)) else e
            J = ca.jacobian(e, z)
            aff = not ca.depends_on(J, z)
            layout.append(("coord", nm, None, aff))
            if aff:
                outs += [ca.densify(J), ca.densify(ca.substitute(e, z, ca.DM.zeros(sys_.n)))]
        for md, m in sys_.modes.items():
            for nm in self.outputs:
                e = m.outputs[nm]
                J = ca.jacobian(e, z)
                aff = not ca.depends_on(J, z)
                layout.append(("out", nm, md, aff))
                if aff:
                    outs += [ca.densify(J), ca.densify(ca.substitute(e, z, ca.DM.zeros(sys_.n)))]
        self.layout = layout
        self._fun = ca.Function("readout", [p], outs) if outs else None
        self._cache = {}
        self._nonaffine_coords = [nm for k, nm, _, a in layout if k == "coord" and not a]
        self._oidx = {nm: i for i, nm in enumerate(sys_.output_names)}

    def coefficients(self, pv):
        """Affine coefficients at ``pv``: {("coord", name) or ("out", name, mode): (J, b)}."""
        key = np.asarray(pv, float).tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        vals = [np.array(v) for v in self._fun(pv)] if self._fun is not None else []
        res = {}
        i = 0
        for kind, nm, md, aff in self.layout:
            k = (kind, nm) if kind == "coord" else (kind, nm, md)
            if aff:
                res[k] = (vals[i].ravel(), float(vals[i + 1].ravel()[0]))
                i += 2
            else:
                res[k] = None
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = res
        return res

    def at(self, pv, Z, modes, names=None) -> dict:
        """{name: values} of ``names`` (default: all sources) at states ``Z`` (rows) in ``modes``."""
        pv = np.asarray(pv, float)
        Z = np.atleast_2d(Z)
        names = self.sources if names is None else list(names)
        co = self.coefficients(pv)
        out = {}
        todo_c = []
        for nm in names:
            if nm in self.problem.coordinates:
                c = co[("coord", nm)]
                if c is not None:
                    out[nm] = Z @ c[0] + c[1]
                else:
                    todo_c.append(nm)
        if todo_c:
            out.update(self.problem.coordinate_values(Z, pv, todo_c))
        onames = [nm for nm in names if nm not in self.problem.coordinates]
        if onames:
            sys_ = self.problem.system
            modes = np.asarray(modes, dtype=object)
            for nm in onames:
                out[nm] = np.empty(len(Z))
            for md in set(modes.tolist()):
                sel = np.nonzero(modes == md)[0]
                missing = []
                for nm in onames:
                    c = co[("out", nm, md)]
                    if c is not None:
                        out[nm][sel] = Z[sel] @ c[0] + c[1]
                    else:
                        missing.append(nm)
                if missing:
                    F = sys_.output_function(md).map(len(sel))
                    v = np.array(F(Z[sel].T, np.tile(pv[:, None], (1, len(sel))))).reshape(len(sys_.output_names), -1)
                    for nm in missing:
                        out[nm][sel] = v[self._oidx[nm]]
        return out


    def at_index(self, pv, Z, j, seg_modes, names=None) -> dict:
        """Like :meth:`at` for states in segments ``j`` whose modes are ``seg_modes[j]``
        (vectorised over the samples: one gather of per-segment coefficients)."""
        pv = np.asarray(pv, float)
        names = self.sources if names is None else list(names)
        co = self.coefficients(pv)
        out = {}
        rest = []
        for nm in names:
            if nm in self.problem.coordinates:
                c = co[("coord", nm)]
                if c is not None:
                    out[nm] = Z @ c[0] + c[1]
                else:
                    rest.append(nm)
                continue
            cs = [co[("out", nm, md)] for md in seg_modes]
            if all(c is not None for c in cs):
                C = np.array([c[0] for c in cs])
                d = np.array([c[1] for c in cs])
                out[nm] = np.einsum("ij,ij->i", Z, C[j]) + d[j]
            else:
                rest.append(nm)
        if rest:
            out.update(self.at(pv, Z, np.asarray(seg_modes, dtype=object)[j], rest))
        return out


def readout(problem, sources) -> Readout:
    """The (cached) Readout of ``sources`` for ``problem``."""
    cache = problem.__dict__.setdefault("_hc_readouts", {})
    key = tuple(dict.fromkeys(sources))
    r = cache.get(key)
    if r is None:
        r = cache[key] = Readout(problem, key)
    return r


@functools.lru_cache(maxsize=4096)
def _spectral_spacing(key: bytes, n: int, h: float):
    """(node spacing, (fine spacing, duration) or None) of an affine mode with matrix ``A`` (its
    bytes ``key``, n x n): nodes resolve the slow eigenvalues; fast decaying ones (Re < -3/h) get
    fine nodes at a segment's start.  Cached on the matrix: the runs of a fit share it (their
    conditions enter the forcing, not A), so each evaluation computes it once per mode."""
    ev = np.linalg.eigvals(np.frombuffer(key, dtype=float).reshape(n, n))
    hs, fast = h, None
    dec = ev.real < -3.0 / h
    slow = ev[~dec]
    if slow.size and np.max(np.abs(slow)) > 0:
        hs = min(h, 0.3 / float(np.max(np.abs(slow))))
    if np.any(dec):
        f = ev[dec]
        fast = (0.3 / float(np.max(np.abs(f))), 30.0 / float(np.min(-f.real)))
    return hs, fast


class DenseOrbit:
    """States of a simulated orbit at many times by cubic Hermite interpolation.

    Each segment of the orbit is sampled once on a grid of nodes together with the vector
    field there; between nodes the state is the cubic Hermite interpolant of values and
    derivatives (error ~ (h rho)^4 / 384 relative, rho the mode's spectral radius).  Node
    spacing: at most ``h``, and 0.3 / rho for the mode's eigenvalues that do not decay within a
    node spacing; the fast *decaying* ones (a stiff but stable mode, such as a tiny lag) only
    need fine nodes where they are excited, at the segment's start, until they have decayed
    (e^-30).  Segments are never crossed (resets and mode switches stay exact).
    ``states(t)`` -> (Z, modes) like ``SimulationResult.sample`` at a fraction of its cost
    when the same orbit is read at many phase shifts."""

    MAX_NODES = 40000

    def __init__(self, problem, pv, sub, segments, h):
        sys_ = problem.system
        pv = np.asarray(pv, float)
        segs = [sg for sg in segments if sg.t1 > sg.t0]
        if not segs:
            segs = list(segments[:1])
        self.t0 = np.array([sg.t0 for sg in segs])
        self.modes = np.array([sg.mode for sg in segs], dtype=object)
        info = {md: self._mode_info(sys_, md, pv, h) for md in set(self.modes.tolist())}
        dur = np.array([sg.t1 - sg.t0 for sg in segs])
        hs = np.array([info[md][0] for md in self.modes])
        n = np.maximum(2, np.ceil(dur / hs).astype(np.int64) + 1)
        if n.sum() > self.MAX_NODES:  # a cap: coarser nodes rather than unbounded work
            n = np.maximum(2, (n * (self.MAX_NODES / n.sum())).astype(np.int64))
        off = np.concatenate([[0], np.cumsum(n)[:-1]])
        k = np.arange(int(n.sum())) - np.repeat(off, n)
        T = np.repeat(self.t0, n) + k * np.repeat(dur / (n - 1), n)
        extra = [(j, info[md][1]) for j, md in enumerate(self.modes) if info[md][1] is not None and
                 info[md][1][0] < dur[j]]
        if extra:  # fine nodes where fast decaying modes are excited (a segment's start)
            parts = []
            for j in range(len(segs)):
                loc = T[off[j]:off[j] + n[j]] - self.t0[j]
                fx = next((f for jj, f in extra if jj == j), None)
                if fx is not None:
                    add = np.arange(0.0, min(dur[j], fx[1]), fx[0])[: self.MAX_NODES // 4]
                    loc = np.unique(np.concatenate([loc, add]))
                parts.append(self.t0[j] + loc)
            n = np.array([len(x) for x in parts])
            off = np.concatenate([[0], np.cumsum(n)[:-1]])
            T = np.concatenate(parts)
        self.n, self.off, self.T = n, off, T
        Z = np.empty((len(T), sys_.n))
        D = np.empty_like(Z)
        last = off + n - 1
        inner = np.ones(len(T), bool)
        inner[last] = False
        Z[inner] = sub.sample(T[inner])[0]
        Z[last] = np.array([sg.z1 for sg in segs])
        owner = np.repeat(np.arange(len(segs)), n)
        for md in info:
            sel = np.nonzero(self.modes[owner] == md)[0]
            if sys_.is_affine(md):
                A, bb, _, _ = sys_.affine_numeric(md, pv)
                D[sel] = Z[sel] @ A.T + bb[None, :]
            else:
                F = sys_.rhs_function(md).map(len(sel))
                D[sel] = np.array(F(Z[sel].T, np.tile(pv[:, None], (1, len(sel))))).reshape(sys_.n, -1).T
        self.Z, self.D = Z, D
        self.hn = np.append(np.diff(T), 1.0)

    @staticmethod
    def _mode_info(sys_, mode, pv, h):
        """(node spacing, (fine spacing, duration) of the fast decaying part or None) of a mode."""
        if sys_.is_affine(mode):
            A = np.ascontiguousarray(sys_.affine_numeric(mode, pv)[0], dtype=float)
            if A.size:
                return _spectral_spacing(A.tobytes(), A.shape[0], float(h))
        return h, None

    def states(self, t):
        """(Z, modes) at model times ``t``."""
        Z, j = self.states_index(t)
        return Z, self.modes[j]

    def index(self, t):
        """(segment j, node g, local coordinate s in [0, 1], node spacing h) of model times ``t``."""
        t = np.atleast_1d(np.asarray(t, float))
        j = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        g = np.searchsorted(self.T, t, side="right") - 1
        g = np.clip(g, self.off[j], self.off[j] + self.n[j] - 2)
        h = self.hn[g]
        s = np.clip((t - self.T[g]) / h, 0.0, 1.0)
        return j, g, s, h

    def states_index(self, t):
        """(Z, segment index) at model times ``t`` (the segment's mode is ``self.modes[j]``)."""
        j, g, s, h = self.index(t)
        s = s[:, None]
        s2, s3 = s * s, s * s * s
        hh = h[:, None]
        Z = ((2 * s3 - 3 * s2 + 1) * self.Z[g] + (s3 - 2 * s2 + s) * hh * self.D[g]
             + (3 * s2 - 2 * s3) * self.Z[g + 1] + (s3 - s2) * hh * self.D[g + 1])
        return Z, j

    def node_segments(self):
        """Segment index of every node."""
        return np.repeat(np.arange(len(self.n)), self.n)

    def hermite(self, V, dV):
        """Cubic coefficients (nodes, 4, m) of quantities with node values ``V`` (nodes, m) and time
        derivatives ``dV``: on node interval g, q(s) = sum_k C[g, k] s^k, s in [0, 1]."""
        hh = self.hn[:, None]
        a0 = V
        a1 = hh * dV
        V1 = np.vstack([V[1:], V[-1:]])
        d1 = hh * np.vstack([dV[1:], dV[-1:]])
        a2 = -3 * a0 - 2 * a1 + 3 * V1 - d1
        a3 = 2 * a0 + a1 - 2 * V1 + d1
        return np.stack([a0, a1, a2, a3], axis=1)


class ChannelTable:
    """Channels of a dense orbit as cubic polynomials per node interval (channels affine in the
    state in every mode of the orbit): one gather per evaluation instead of states + readout.
    A drift of the non-periodic states by ``cyc * dz`` shifts channel values by ``cyc * K``."""

    def __init__(self, dense: DenseOrbit, ro: Readout, pv, names, dz=None):
        co = ro.coefficients(pv)
        nseg = dense.node_segments()
        cols, dcols, kcols = [], [], []
        self.ok = True
        for nm in names:
            if nm in ro.problem.coordinates:
                c = co[("coord", nm)]
                cs = [c] * len(dense.modes)
            else:
                cs = [co[("out", nm, md)] for md in dense.modes]
            if any(c is None for c in cs):
                self.ok = False
                return
            C = np.array([c[0] for c in cs])[nseg]
            d = np.array([c[1] for c in cs])[nseg]
            cols.append(np.einsum("ij,ij->i", dense.Z, C) + d)
            dcols.append(np.einsum("ij,ij->i", dense.D, C))
            kcols.append(C @ dz if dz is not None else np.zeros(len(nseg)))
        self.names = list(names)
        self.coef = dense.hermite(np.array(cols).T, np.array(dcols).T)
        self.K = np.array(kcols).T
        self.dense = dense

    def values(self, t, cyc=None):
        """{name: values} at model times ``t`` (drift cycles ``cyc``), and the segment indices."""
        j, g, s, _ = self.dense.index(t)
        C = self.coef[g]
        v = ((C[:, 3] * s[:, None] + C[:, 2]) * s[:, None] + C[:, 1]) * s[:, None] + C[:, 0]
        if cyc is not None:
            v = v + cyc[:, None] * self.K[g]
        return {nm: v[:, i] for i, nm in enumerate(self.names)}, j
