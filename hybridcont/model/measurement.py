"""The measurement model of a problem: what a rig records and how records are read.

A problem that is compared with measurements declares a :class:`Measurement`
(``Problem(measurement=...)``).  ``synth``, ``compare``, ``compare-sweep``, ``fit`` and
``diagnose`` read only this declaration; nothing about a particular rig lives in
:mod:`hybridcont.measure`.

* :class:`Channel`: a recorded column: its name in the files, the model quantity it
  measures (a coordinate or an output of the problem), its SI unit, and what the sensor
  adds: white noise (``noise``, synthetic data), an unknown constant ``offset`` (removed
  by ``compare`` as the best constant) and an unknown linear ``drift`` (removed as the
  best linear trend).  A channel of a drift coordinate (one that grows with the motion,
  such as a position of a progressing body) can report its average ``rate``.
* :class:`Drive`: the optional drive (or phase) channel that aligns a record with the
  model's forcing: the drive signal as a function of the phase (seconds after the
  Poincare section) and the rig's state at rest at a given drive phase (the start of a
  record).  Discrete drive signals (levels such as 0/1) are aligned by their edges,
  continuous ones by least squares.
* ``conditions``: the parameters a record's sidecar sets (aliases such as ``f`` for a
  period are accepted); ``set_key``: the sidecar key naming the parameter set.
* the fitting setup: ``fit_parameters`` (the uncertain base parameters, searched within
  ``fit_bounds`` relative to the parameter set) and the effects library ``effects``
  (name -> :class:`~hybridcont.model.effects.Effect`).
* the reading of residuals: operating ``classes`` of the model (from mode tags),
  ``bins`` of a coordinate, hint ``groups`` and the effect ``families`` the hint names,
  and :class:`Impacts` (events whose timing ``compare`` separates from local errors).
* :class:`SweepQuantity`: the quantity of measured sweeps and the branch monitor it is
  compared with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from ..errors import ProblemDefinitionError

__all__ = ["Channel", "Drive", "Impacts", "SweepQuantity", "Measurement"]


@dataclass(frozen=True)
class Channel:
    """One recorded channel (see the module docstring).

    ``source``: the coordinate or output of the problem the channel measures (default:
    ``name``).  ``unit``: SI unit of the values (files may override it per record).
    ``noise``: standard deviation of the sensor noise (SI; synthetic data).  ``offset``:
    scale of an unknown constant offset (synthetic data draw it uniformly in
    [-offset, offset]); ``compare`` removes the best constant when ``offset > 0`` or
    ``remove_offset``.  ``drift``: scale of an unknown linear drift (SI per second);
    ``compare`` removes the best linear trend when ``drift > 0``.  ``rate``: name of the
    channel's average rate of change over the steady window, reported by ``compare`` (a
    channel of a drift coordinate), in ``rate_unit`` for display.  ``levels``: the only
    values the channel may take (a discrete drive signal).  ``in_error``: part of the
    error E (the drive channel is not)."""

    name: str
    source: str | None = None
    unit: str = ""
    display_unit: str | None = None
    description: str = ""
    noise: float = 0.0
    offset: float = 0.0
    remove_offset: bool = False
    drift: float = 0.0
    rate: str | None = None
    rate_unit: str | None = None
    levels: tuple | None = None
    in_error: bool = True

    @property
    def model_source(self) -> str:
        return self.source or self.name

    @property
    def shown_unit(self) -> str:
        return self.unit if self.display_unit is None else self.display_unit

    @property
    def removes_offset(self) -> bool:
        return self.offset > 0 or self.remove_offset or self.drift > 0

    @property
    def removes_trend(self) -> bool:
        return self.drift > 0


@dataclass(frozen=True)
class Drive:
    """The drive (phase) channel.

    ``channel``: name of the recorded channel (declared among the channels, usually with
    ``in_error=False``).  ``signal(u, p)``: the drive value at ``u`` seconds after the
    Poincare section (numpy array) for SI parameter values ``p`` (dict).  ``rest(u, p)``:
    the initial coordinates (dict for :meth:`Problem.initial_state`) of the rig at rest at
    drive phase ``u``; records are assumed to start with the rig at rest at the phase the
    drive channel shows at t = 0 (``compare`` also tries other starts, see the README).
    ``switch_window``: seconds after each edge of a discrete drive marked as the class
    ``after_switch``."""

    channel: str
    signal: Callable
    rest: Callable | None = None
    switch_window: float = 0.0


@dataclass(frozen=True)
class Impacts:
    """Impact events whose timing ``compare`` separates from local errors.

    ``events``: transition names of the impacts; ``channel``: the channel whose extreme
    marks an impact, ``sign``: event -> +1 (maximum) or -1 (minimum) of that channel;
    ``classes``: operating classes of the contact phases (the windows cover them);
    ``window``: seconds before the contact and after its end; ``max_shift``: the largest
    time shift tried (s); ``step``: shift step (s)."""

    events: Sequence[str]
    channel: str
    sign: Mapping[str, float] = field(default_factory=dict)
    classes: Sequence[str] = ()
    window: tuple = (0.002, 0.006)
    max_shift: float = 0.005
    step: float = 2.5e-4


@dataclass(frozen=True)
class SweepQuantity:
    """The quantity of measured sweeps: the file ``column`` (SI ``unit``) and the branch
    ``monitor`` it is compared with (stored in branch files in ``monitor_unit``)."""

    column: str
    unit: str
    monitor: str
    monitor_unit: str = ""


@dataclass(frozen=True)
class Measurement:
    """The measurement model of a problem (see the module docstring)."""

    channels: Sequence[Channel]
    conditions: Sequence[str] = ()
    set_key: str | None = None
    set_required: bool = False
    drive: Drive | None = None
    sampling_hz: float = 1000.0
    duration: float = 3.0
    default_runs: Sequence[Mapping] = ()
    fit_parameters: Sequence[str] = ()
    fit_bounds: float | Mapping[str, tuple] = 0.25
    effects: Mapping = field(default_factory=dict)
    classes: Mapping[str, Mapping[str, str]] | None = None
    bins: Mapping[str, Sequence[float]] = field(default_factory=dict)
    groups: Mapping[str, tuple] = field(default_factory=dict)
    amplifying_group: str | None = None
    families: Mapping[str, str] = field(default_factory=dict)
    impacts: Impacts | None = None
    sweep: SweepQuantity | None = None

    # ---- lookups ---------------------------------------------------------------
    def channel(self, name: str) -> Channel:
        for c in self.channels:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def channel_names(self) -> list:
        return [c.name for c in self.channels]

    @property
    def error_channels(self) -> list:
        return [c for c in self.channels if c.in_error]

    def set_key_for(self, problem) -> str:
        return self.set_key or problem.set_label

    def relative_bounds(self, name: str) -> tuple:
        """(low, high) factors of a base fit parameter relative to its nominal value."""
        fb = self.fit_bounds
        if isinstance(fb, Mapping):
            if name in fb:
                return tuple(fb[name])
            return (0.75, 1.25)
        return (1.0 - float(fb), 1.0 + float(fb))

    # ---- validation ------------------------------------------------------------
    def validate(self, problem):
        """Check the declaration against ``problem`` (ProblemDefinitionError naming the item)."""
        sys_ = problem.system
        where = f"problem {problem.name}: measurement"
        names = [c.name for c in self.channels]
        if not names:
            raise ProblemDefinitionError(f"{where}: declares no channels; give at least one Channel")
        if len(set(names)) != len(names) or "t" in names:
            raise ProblemDefinitionError(f"{where}: channel names must be distinct and not 't' (got {', '.join(names)})")
        for c in self.channels:
            src = c.model_source
            if src not in problem.coordinates and src not in sys_.output_names:
                known = ", ".join(list(problem.coordinates) + list(sys_.output_names))
                raise ProblemDefinitionError(f"{where}: channel {c.name} measures '{src}', which is neither a "
                                             f"coordinate nor an output of the problem (known: {known})")
            for attr in ("noise", "offset", "drift"):
                v = getattr(c, attr)
                if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                    raise ProblemDefinitionError(f"{where}: channel {c.name}: {attr} must be a non-negative number")
        if not self.error_channels:
            raise ProblemDefinitionError(f"{where}: every channel has in_error=False; at least one must enter the error")
        params = set(sys_.parameter_names)
        for k in self.conditions:
            if k not in params:
                raise ProblemDefinitionError(f"{where}: condition '{k}' is not a parameter of the problem")
        for k in self.fit_parameters:
            if k not in params:
                raise ProblemDefinitionError(f"{where}: fit parameter '{k}' is not a parameter of the problem")
        if self.drive is not None:
            if self.drive.channel not in names:
                raise ProblemDefinitionError(f"{where}: the drive channel '{self.drive.channel}' is not a declared channel")
            if not callable(self.drive.signal):
                raise ProblemDefinitionError(f"{where}: Drive.signal must be a function (u [s], parameters) -> values")
        if sys_.poincare is None or sys_.period_function() is None:
            raise ProblemDefinitionError(f"{where}: measured records are compared over forcing periods; the system "
                                         f"needs a Poincare section and a forcing period")
        for cname, coord_edges in self.bins.items():
            if cname not in problem.coordinates:
                raise ProblemDefinitionError(f"{where}: bins of '{cname}', which is not a coordinate")
            e = np.asarray(coord_edges, float)
            if e.ndim != 1 or len(e) < 2 or np.any(np.diff(e) <= 0):
                raise ProblemDefinitionError(f"{where}: bins of {cname} must be increasing edges")
        classes = self.class_definitions(problem)
        for g, spec in self.groups.items():
            members = spec[0]
            for m in members:
                if m not in classes and m != "after_switch":
                    raise ProblemDefinitionError(f"{where}: hint group {g} names unknown class '{m}'")
        if self.impacts is not None:
            im = self.impacts
            trans = {e.name for m in sys_.modes.values() for e in m.exits}
            for ev in im.events:
                if ev not in trans:
                    raise ProblemDefinitionError(f"{where}: impact event '{ev}' is not a transition")
            if im.channel not in names:
                raise ProblemDefinitionError(f"{where}: impact channel '{im.channel}' is not a declared channel")
            for m in im.classes:
                if m not in classes:
                    raise ProblemDefinitionError(f"{where}: impact class '{m}' is not a class")
        for nm, eff in self.effects.items():
            for q in getattr(eff, "parameter_names", []):
                eff.range_of(q)

    def class_definitions(self, problem) -> dict:
        """Operating classes: name -> {tag: level} (declared, or one per tag level of the modes)."""
        if self.classes is not None:
            return {k: dict(v) for k, v in self.classes.items()}
        out = {}
        for m in problem.system.mode_names:
            for tag, level in problem.tags(m).items():
                out.setdefault(f"{tag}={level}", {tag: level})
        return out
