"""Model quantities at simulated states: the readout of a problem's channels.

:class:`Readout` evaluates named coordinates and outputs of a problem at many states at
once.  Where a quantity is affine in the state (in a given mode, for outputs), its
coefficients are computed once per parameter vector by one CasADi call and applied as
a matrix product; other quantities go through mapped CasADi functions.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

__all__ = ["Readout", "readout", "DenseOrbit"]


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


class DenseOrbit:
    """States of a simulated orbit at many times by cubic Hermite interpolation.

    Each segment of the orbit is sampled once on a uniform grid (spacing at most ``h``, finer
    where the mode's own time scale asks for it) together with the vector field at the nodes;
    between nodes the state is the cubic Hermite interpolant of values and derivatives (error
    ~ (h rho)^4 / 384 relative, rho the mode's spectral radius).  Segments are never crossed
    (resets and mode switches stay exact).  ``states(t)`` -> (Z, modes) like
    ``SimulationResult.sample`` at a fraction of its cost when the same orbit is read at many
    phase shifts."""

    MAX_NODES = 40000

    def __init__(self, problem, pv, sub, segments, h):
        sys_ = problem.system
        pv = np.asarray(pv, float)
        segs = [sg for sg in segments if sg.t1 > sg.t0]
        if not segs:
            segs = list(segments[:1])
        self.t0 = np.array([sg.t0 for sg in segs])
        self.modes = np.array([sg.mode for sg in segs], dtype=object)
        hs, ns, nodes, owner = [], [], [], []
        budget = self.MAX_NODES
        for j, sg in enumerate(segs):
            dur = sg.t1 - sg.t0
            hj = h
            if sys_.is_affine(sg.mode):
                A = sys_.affine_numeric(sg.mode, pv)[0]
                rho = float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
                if rho > 0:
                    hj = min(hj, 0.3 / rho)
            n = max(2, int(math.ceil(dur / hj)) + 1)
            n = min(n, max(2, budget // max(1, len(segs) - j)))
            budget -= n
            hs.append(dur / (n - 1))
            ns.append(n)
            nodes.append(sg.t0 + np.arange(n) * (dur / (n - 1)))
            owner.append(np.full(n, j))
        self.h = np.array(hs)
        self.n = np.array(ns)
        self.off = np.concatenate([[0], np.cumsum(ns)[:-1]])
        T = np.concatenate(nodes)
        own = np.concatenate(owner)
        Z = np.empty((len(T), sys_.n))
        D = np.empty_like(Z)
        for j, sg in enumerate(segs):
            a, b = self.off[j], self.off[j] + ns[j]
            Zj, _ = sub.sample(T[a:b - 1]) if ns[j] > 1 else (np.empty((0, sys_.n)), None)
            Z[a:b - 1] = Zj
            Z[b - 1] = sg.z1
            if sys_.is_affine(sg.mode):
                A, bb, _, _ = sys_.affine_numeric(sg.mode, pv)
                D[a:b] = Z[a:b] @ A.T + bb[None, :]
            else:
                F = sys_.rhs_function(sg.mode).map(b - a)
                D[a:b] = np.array(F(Z[a:b].T, np.tile(pv[:, None], (1, b - a)))).reshape(sys_.n, -1).T
        del own
        self.Z, self.D = Z, D

    def states(self, t):
        """(Z, modes) at model times ``t``."""
        Z, j = self.states_index(t)
        return Z, self.modes[j]

    def states_index(self, t):
        """(Z, segment index) at model times ``t`` (the segment's mode is ``self.modes[j]``)."""
        t = np.atleast_1d(np.asarray(t, float))
        j = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        h = self.h[j]
        u = (t - self.t0[j]) / h
        i = np.clip(np.floor(u).astype(np.int64), 0, self.n[j] - 2)
        s = np.clip(u - i, 0.0, 1.0)[:, None]
        g = self.off[j] + i
        s2, s3 = s * s, s * s * s
        hh = h[:, None]
        Z = ((2 * s3 - 3 * s2 + 1) * self.Z[g] + (s3 - 2 * s2 + s) * hh * self.D[g]
             + (3 * s2 - 2 * s3) * self.Z[g + 1] + (s3 - s2) * hh * self.D[g + 1])
        return Z, j
