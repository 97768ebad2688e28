"""Bifurcation test functions of Floquet multipliers / map eigenvalues.

These functions only see an array of multipliers ``mu`` (eigenvalues of the
linearised Poincare map of a periodic orbit, of the monodromy matrix, or of
``df/dx`` at a fixed point of a map); how the multipliers are computed is the
caller's business.  Each test function changes sign when a multiplier (or a
pair) crosses the unit circle in the corresponding way:

* ``fold_test(mu)  = Re prod_i (mu_i - 1)``          saddle-node / fold ('SN'),
* ``pd_test(mu)    = Re prod_i (mu_i + 1)``          period doubling / flip ('PD'),
* ``ns_test(mu)    = Re prod_{i<j} (mu_i mu_j - 1)`` Neimark-Sacker / torus ('NS').

``ns_test`` also vanishes at *neutral saddles* (a pair of real multipliers with
``mu_i mu_j = 1``); :func:`neimark_sacker_test_function` rejects those by
checking at the located point that the critical pair is complex with modulus 1.

Trivial multipliers (e.g. the multiplier 1 of an autonomous periodic orbit)
are removed with ``trivial=k``: the ``k`` multipliers closest to 1 are dropped
before evaluating a test.

The ``*_test_function`` factories wrap a callable ``multipliers(point) -> mu``
(``point`` is a :class:`hybridcont.core.continuation.ContinuationPoint`) into
:class:`hybridcont.core.continuation.TestFunction` objects for the continuation core::

    tests = bifurcation_test_functions(lambda pt: np.linalg.eigvals(dfdx(pt.u)))
    branch = continuation(problem, PseudoArclength(), settings, u0, test_functions=tests)
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError
from .continuation import ContinuationPoint, TestFunction

__all__ = [
    "nontrivial",
    "fold_test",
    "pd_test",
    "ns_test",
    "ns_critical_pair",
    "is_stable",
    "n_unstable",
    "fold_test_function",
    "period_doubling_test_function",
    "neimark_sacker_test_function",
    "bifurcation_test_functions",
]

Multipliers = Callable[[ContinuationPoint], Sequence[complex]]


def nontrivial(mu, trivial: int = 0) -> np.ndarray:
    """Return ``mu`` (1-D complex array) without the ``trivial`` multipliers closest to 1."""
    mu = np.asarray(mu, dtype=complex).ravel()
    if isinstance(trivial, bool) or not isinstance(trivial, (int, np.integer)) or trivial < 0:
        raise InputError(f"trivial={trivial!r} must be a non-negative int (number of multipliers at 1 to drop)")
    if trivial > mu.size:
        raise InputError(f"trivial={trivial} exceeds the number of multipliers ({mu.size}); lower trivial")
    if trivial == 0:
        return mu
    drop = np.argsort(np.abs(mu - 1.0), kind="stable")[:trivial]
    keep = np.ones(mu.size, dtype=bool)
    keep[drop] = False
    return mu[keep]


def fold_test(mu, trivial: int = 0) -> float:
    """``Re prod (mu_i - 1)`` over the non-trivial multipliers (zero at a fold)."""
    return float(np.real(np.prod(nontrivial(mu, trivial) - 1.0)))


def pd_test(mu, trivial: int = 0) -> float:
    """``Re prod (mu_i + 1)`` over the non-trivial multipliers (zero at period doubling)."""
    return float(np.real(np.prod(nontrivial(mu, trivial) + 1.0)))


def ns_test(mu, trivial: int = 0) -> float:
    """``Re prod_{i<j} (mu_i mu_j - 1)`` (zero at Neimark-Sacker and at neutral saddles).

    With fewer than two multipliers the empty product is 1.
    """
    m = nontrivial(mu, trivial)
    i, j = np.triu_indices(m.size, k=1)
    return float(np.real(np.prod(m[i] * m[j] - 1.0)))


def ns_critical_pair(mu, trivial: int = 0):
    """The pair ``(mu_i, mu_j)``, ``i < j``, whose product is closest to 1 (None if < 2 multipliers)."""
    m = nontrivial(mu, trivial)
    if m.size < 2:
        return None
    i, j = np.triu_indices(m.size, k=1)
    k = int(np.argmin(np.abs(m[i] * m[j] - 1.0)))
    return complex(m[i[k]]), complex(m[j[k]])


def n_unstable(mu, tol: float = 0.0, trivial: int = 0) -> int:
    """Number of non-trivial multipliers with ``|mu| >= 1 + tol``."""
    return int(np.count_nonzero(np.abs(nontrivial(mu, trivial)) >= 1.0 + tol))


def is_stable(mu, tol: float = 0.0, trivial: int = 0) -> bool:
    """True if all non-trivial multipliers satisfy ``|mu| < 1 + tol``.

    ``tol > 0`` treats multipliers within ``tol`` outside the unit circle as
    numerical noise; ``tol < 0`` demands a margin of stability.
    """
    return n_unstable(mu, tol, trivial) == 0


class _Cache:
    """Remember the multipliers of the last few points (keyed by the bytes of u)."""

    def __init__(self, fun: Multipliers, size: int = 8):
        if not callable(fun):
            raise InputError("multipliers must be a callable point -> array of multipliers")
        self.fun = fun
        self.size = size
        self.store: OrderedDict = OrderedDict()

    def __call__(self, point):
        key = np.asarray(point.u, dtype=float).tobytes()
        if key in self.store:
            self.store.move_to_end(key)
            return self.store[key]
        mu = np.asarray(self.fun(point), dtype=complex).ravel()
        self.store[key] = mu
        if len(self.store) > self.size:
            self.store.popitem(last=False)
        return mu


def _wrap(multipliers):
    return multipliers if isinstance(multipliers, _Cache) else _Cache(multipliers)


def fold_test_function(multipliers: Multipliers, *, label: str = "SN", trivial: int = 0,
                       terminal: bool = False) -> TestFunction:
    """Test function ``fold_test(multipliers(point))`` labelled ``label``."""
    mult = _wrap(multipliers)
    return TestFunction(label, lambda pt: fold_test(mult(pt), trivial), terminal=terminal)


def period_doubling_test_function(multipliers: Multipliers, *, label: str = "PD", trivial: int = 0,
                                  terminal: bool = False) -> TestFunction:
    """Test function ``pd_test(multipliers(point))`` labelled ``label``."""
    mult = _wrap(multipliers)
    return TestFunction(label, lambda pt: pd_test(mult(pt), trivial), terminal=terminal)


def neimark_sacker_test_function(multipliers: Multipliers, *, label: str = "NS", trivial: int = 0,
                                 modulus_tol: float = 1e-6, imag_tol: float = 1e-8,
                                 terminal: bool = False) -> TestFunction:
    """Test function ``ns_test(multipliers(point))`` labelled ``label``.

    A located zero is accepted only if the critical pair (product closest to
    1) is complex (``|Im mu| > imag_tol``) with ``||mu| - 1| <= modulus_tol``;
    neutral saddles (real ``mu_i mu_j = 1``) are discarded.
    """
    mult = _wrap(multipliers)

    def validate(pt):
        pair = ns_critical_pair(mult(pt), trivial)
        if pair is None:
            return False
        return all(abs(z.imag) > imag_tol and abs(abs(z) - 1.0) <= modulus_tol for z in pair)

    return TestFunction(label, lambda pt: ns_test(mult(pt), trivial), validate=validate, terminal=terminal)


def bifurcation_test_functions(multipliers: Multipliers, *, trivial: int = 0,
                               kinds: Sequence[str] = ("SN", "PD", "NS"), **ns_options) -> list[TestFunction]:
    """The SN/PD/NS test functions sharing one multiplier cache (each point's
    multipliers are computed once).  ``ns_options`` go to
    :func:`neimark_sacker_test_function`."""
    mult = _wrap(multipliers)
    makers = {
        "SN": lambda: fold_test_function(mult, trivial=trivial),
        "PD": lambda: period_doubling_test_function(mult, trivial=trivial),
        "NS": lambda: neimark_sacker_test_function(mult, trivial=trivial, **ns_options),
    }
    out = []
    for kind in kinds:
        if kind not in makers:
            raise InputError(f"unknown bifurcation kind {kind!r}; choose from {list(makers)}")
        out.append(makers[kind]())
    return out
