"""Model extensions ("effects") that compose with a base problem.

An :class:`Effect` is a named physical extension of a model with its own
parameters (:class:`~hybridcont.model.system.Parameter`, SI defaults that give back
the base model exactly), a physical range used for fitting and for random
draws in tests, and an ``apply(terms)`` function that modifies the *terms*
object of the base problem before its system is built.  What the terms object
offers is defined by the problem (its force terms, extra states, resets; see the
problems' ``*Terms`` classes); an effect only wraps the functions it changes, so
effects compose.

A problem that supports effects takes ``build_problem(effects=(...))`` with
names from its library or :class:`Effect` objects, and publishes its library
in its measurement model (``Measurement.effects``, name -> Effect) and the
applied effects as ``problem.options["effects"]``; ``diagnose`` and ``fit`` use
these.  See the README ("Adding a physical effect") for a worked example.
"""
from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

from ..errors import InputError, ProblemDefinitionError
from .system import Parameter

__all__ = ["Effect", "resolve_effects", "load_module"]


@dataclass(frozen=True)
class Effect:
    """A model extension.

    ``parameters``: new parameters (their defaults give the base model).
    ``uses``: names of *existing* base parameters the effect frees for fitting
    (e.g. ``spring_preload`` frees ``G1``).  ``ranges``: name -> (low, high) SI,
    the physical range searched by ``fit``/``diagnose`` and drawn from by the
    tests.  ``scale``: name -> typical magnitude (SI) used to scale the fit.
    ``apply(terms)``: modifies the problem's terms object in place.  ``order``:
    effects are applied in increasing order (so composition does not depend
    on the order the user lists them).  ``affine``: the effect keeps every
    mode's vector field affine (fast exact flows).  ``equivalent``: names of
    effects that give the same model on any data (reported as equivalent).
    ``family``: the part of the model the effect changes, for ``compare``'s hint (the
    problem's measurement model, ``Measurement.families``, says what each family points
    to), or None (e.g. a spring acting in every phase).  ``null``: name -> the value at which the effect vanishes (default: the
    parameter's default; for ``uses`` the low end of its range).

    **Physical ranges.**  ``ranges`` are where the effect is physical *and* resolvable: a fit
    never leaves them.  Where the null value lies outside a range (a time constant below what
    the records resolve is no lag at all, and a tiny one only costs simulation time), the fit
    searches the range and reports the effect as absent when it ends at the end nearest the
    null value.
    """

    name: str
    apply: Callable
    parameters: Sequence[Parameter] = ()
    uses: Sequence[str] = ()
    ranges: Mapping[str, tuple] = field(default_factory=dict)
    scale: Mapping[str, float] = field(default_factory=dict)
    description: str = ""
    order: int = 50
    affine: bool = True
    equivalent: Sequence[str] = ()
    family: str | None = None
    null: Mapping[str, float] = field(default_factory=dict)

    @property
    def parameter_names(self) -> list:
        return [q.name for q in self.parameters] + list(self.uses)

    def range_of(self, name: str) -> tuple:
        if name in self.ranges:
            return tuple(self.ranges[name])
        raise ProblemDefinitionError(f"effect {self.name}: no range given for parameter {name}; add it to ranges")

    def null_value(self, name: str) -> float:
        if name in self.null:
            return float(self.null[name])
        for q in self.parameters:
            if q.name == name:
                return float(q.default)
        return float(self.range_of(name)[0])

    def null_ends(self) -> dict:
        """name -> the point of its range nearest the null value (the range's end when the null
        value lies outside, the null value itself when inside)."""
        out = {}
        for q in self.parameter_names:
            a, b = self.range_of(q)
            out[q] = min(max(self.null_value(q), a), b)
        return out

    def is_absent(self, values: Mapping[str, float]) -> bool:
        """True when every parameter sits at the end of its range where the effect vanishes
        (within 1 % of the range; a parameter missing from ``values`` counts as there): a fit
        that ends here found no effect ("effect absent")."""
        ends = self.null_ends()
        if not ends:
            return False
        for q, end in ends.items():
            a, b = self.range_of(q)
            if abs(values.get(q, end) - end) > 0.01 * (b - a):
                return False
        return True

    def scale_of(self, name: str) -> float:
        if name in self.scale:
            return float(self.scale[name])
        lo, hi = self.range_of(name)
        return max(abs(lo), abs(hi)) or 1.0


def resolve_effects(specs, library: Mapping[str, Effect]) -> list:
    """Effects from names (looked up in ``library``) or Effect objects; sorted by ``order``;
    unknown names and duplicates raise InputError."""
    if isinstance(specs, (str, Effect)):
        specs = [specs]
    out = []
    for sp in specs or ():
        if isinstance(sp, Effect):
            eff = sp
        elif isinstance(sp, str):
            if sp not in library:
                raise InputError(f"unknown effect '{sp}'; known effects: {', '.join(library)}")
            eff = library[sp]
        else:
            raise InputError(f"an effect must be a name or an Effect, got {sp!r}")
        if any(e.name == eff.name for e in out):
            raise InputError(f"effect '{eff.name}' given twice; give each effect once")
        out.append(eff)
    return sorted(out, key=lambda e: e.order)


def load_module(path, name: str | None = None):
    """Import a Python file by path (once; cached under a stable module name)."""
    path = Path(path).resolve()
    modname = name or f"hybridcont_file_{abs(hash(str(path)))}"
    mod = sys.modules.get(modname)
    if mod is not None:
        return mod
    spec = importlib.util.spec_from_file_location(modname, path)
    if spec is None:
        raise InputError(f"cannot import {path}; check the path")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[modname] = mod
    try:
        spec.loader.exec_module(mod)
    except Exception:
        del sys.modules[modname]
        raise
    return mod
