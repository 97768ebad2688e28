"""A posteriori accuracy of collocated orbits: how far the stored polynomials are from the true
orbit between the mesh points, estimated from the solution alone.

Gauss collocation with ``m`` points per interval is superconvergent at the mesh points (error
``O(h^2m)``), so special points located on a branch (folds, period doublings, grazings) are often
far more accurate than the orbit between the mesh points, whose error is ``O(h^(m+1))``.  That
interior error is what a user sees in a stored profile, a phase portrait or a monitor such as a
maximum, and it is what decides whether the mesh resolves the orbit at all.  Its leading term on
interval ``j`` is the interpolation error of a degree-``m`` polynomial through the collocation
points,

    e_j ~ h_j^(m+1) |x^(m+1)|_j / (m+1)! * max_s |prod_k (s - z_k)|,

with ``x^(m+1)`` estimated from the jumps of the (piecewise constant) ``m``-th derivative of the
collocation polynomial between neighbouring intervals, as AUTO-07p and COCO estimate it for their
mesh adaptation.  The estimate is relative to each state's range over the orbit.  Checked against
the true interior error (a DOP853 integration at tolerance 1e-13 from the orbit's start,
``tests/test_accuracy.py``): within a factor of a few, either side, and falling like ``h^(m+1)``.

:func:`orbit_error` estimates one stored orbit, :func:`branch_accuracy` the stored orbits of a
branch (the ones an HDF5 file keeps: every special point and every so many points), with
:data:`MESH_TOL` the tolerance above which ``continue`` and ``info`` warn and say which ``ntst``
would meet it.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .collocation import collocation_scheme, higher_derivative

MESH_TOL = 1e-4  # relative interior error of a stored orbit above which continue/info warn


@lru_cache(maxsize=None)
def _node_polynomial_max(ncol: int) -> float:
    """max over [0, 1] of |prod_k (s - z_k)| for the ``ncol`` Gauss points z_k."""
    s = np.linspace(0.0, 1.0, 100001)
    return float(np.max(np.abs(np.prod(s[:, None] - collocation_scheme(ncol).z[None, :], axis=1))))


def interval_errors(X, mesh) -> np.ndarray:
    """``(ntst, n)`` estimated interior error per mesh interval and state of one segment whose
    collocation polynomial has the values ``X`` (``ntst * ncol + 1`` rows) at the basis points
    of ``mesh`` (``ntst + 1`` points of ``[0, 1]``); ``ncol`` follows from the shapes."""
    X = np.asarray(X, dtype=float)
    mesh = np.asarray(mesh, dtype=float)
    N = mesh.size - 1
    if X.ndim != 2 or N < 1 or (X.shape[0] - 1) % N:
        raise ValueError(f"{X.shape[0]} basis values do not fit a mesh of {N} intervals")
    m = (X.shape[0] - 1) // N
    if m < 1:
        raise ValueError("a segment needs at least one collocation point per interval")
    h = np.diff(mesh)
    return h[:, None] ** (m + 1) * higher_derivative(X, mesh, m) * (_node_polynomial_max(m) / math.factorial(m + 1))


def orbit_error(segments, meshes) -> float:
    """Estimated relative interior error of an orbit: the largest over its segments, intervals
    and states of :func:`interval_errors`, each state measured against its range over the orbit
    (at least 1e-9 of the largest range, so a state that stays constant does not divide by 0)."""
    segments = [np.asarray(X, dtype=float) for X in segments]
    if not segments:
        return 0.0
    allx = np.vstack(segments)
    scale = np.max(allx, axis=0) - np.min(allx, axis=0)
    scale = np.maximum(scale, 1e-9 * max(float(np.max(scale)), 1e-300))
    worst = 0.0
    for X, mesh in zip(segments, meshes):
        if X.shape[0] < 2:
            continue
        e = interval_errors(X, mesh)
        worst = max(worst, float(np.max(e / scale[None, :])))
    return worst


def suggested_ntst(error: float, ntst: int, ncol: int, tol: float = MESH_TOL) -> int:
    """The mesh size that brings ``error`` (found with ``ntst`` intervals) below ``tol``, from
    the ``h^(ncol+1)`` rate, with a margin of 20 %."""
    if not error > tol:
        return int(ntst)
    return int(math.ceil(1.2 * ntst * (error / tol) ** (1.0 / (ncol + 1))))


def branch_accuracy(path, name: str, *, tol: float = MESH_TOL) -> dict | None:
    """Accuracy summary of the stored orbits of branch ``name`` in the HDF5 file ``path``:
    ``{"max": e, "index", "param", "label"}`` of the worst stored orbit, ``"profiles"`` (how many
    were checked), ``"tol"``, ``"ok"`` (``e <= tol``), ``"ntst"``/``"ncol"`` of the worst one and
    ``"suggested_ntst"``.  None when the branch stores no orbit."""
    from ..io.hdf5 import iter_profiles

    worst = None
    n = 0
    for i, prof in iter_profiles(path, name, skip_malformed=True):
        if prof["mesh"] is None:  # written before meshes were stored
            continue
        segs, meshes = prof["segments"], prof["mesh"]
        q, label = float(prof.get("param", np.nan)), str(prof.get("label", ""))
        e = orbit_error(segs, meshes)
        n += 1
        if worst is None or e > worst[0]:
            ntst = max(len(m) - 1 for m in meshes)
            ncol = max((X.shape[0] - 1) // (len(m) - 1) for X, m in zip(segs, meshes))
            worst = (e, i, q, label, ntst, ncol)
    if worst is None:
        return None
    e, i, q, label, ntst, ncol = worst
    return {"max": e, "index": i, "param": q, "label": label, "profiles": n, "tol": tol, "ok": bool(e <= tol),
            "ntst": ntst, "ncol": ncol, "suggested_ntst": suggested_ntst(e, ntst, ncol, tol)}


def accuracy_line(acc: dict | None, parameter: str, unit: str) -> str | None:
    """The one line ``continue`` and ``info`` print for :func:`branch_accuracy`'s summary."""
    if acc is None:
        return None
    at = f"{parameter} = {acc['param']:.9g} {unit}".rstrip()
    head = (f"  mesh error: {acc['max']:.1e} (estimated between the mesh points, largest of {acc['profiles']} "
            f"stored orbits, at {at})")
    if acc["ok"]:
        return head + f"; below {acc['tol']:.0e}"
    return (head + f"; ABOVE {acc['tol']:.0e}: refine the mesh, e.g. --set settings.ntst={acc['suggested_ntst']} "
            f"(special points converge faster than the orbits: compare them there)")
