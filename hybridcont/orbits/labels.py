"""Typed labels of the special points of orbit branches.

Two kinds of label cross the layers:

* :class:`Change` - the label of a validity test function of one signature (a mode-sequence
  change): ``MS:T@i`` (segment i shrinks to zero duration), ``GR:<exit>@i`` (the guard of
  transition ``exit`` grazes inside segment i), ``MS:via<j>@i`` (the j-th zero-duration visit
  after segment i starts to last).  It *is* the string the continuation core sees (a ``str``
  subclass, so the core stays ignorant of hybrid systems) and carries its fields typed:
  ``kind``, ``segment``, ``exit``, ``via``.  Nothing parses these strings with ``split``.
* :class:`Kind` - the label of an orbit point as stored and shown (``SN``, ``PD``, ``GR``, ...);
  user events keep their own names (e.g. ``V0``).
"""
from __future__ import annotations

import enum
import re

__all__ = ["Change", "Kind"]


class Kind(str, enum.Enum):
    """Special-point labels of orbit branches (compare equal to their strings)."""

    SN = "SN"  # fold (saddle-node) of the branch in the main parameter
    PD = "PD"  # period doubling (a Floquet multiplier through -1)
    NS = "NS"  # Neimark-Sacker (a complex pair through the unit circle)
    BP = "BP"  # branch point (a switched branch's start, or a merge with the lower-period orbit)
    GR = "GR"  # grazing: a guard touches zero inside a segment / a crossing turns tangential
    MS = "MS"  # another mode-sequence change (a duration reaches zero, a visit starts to last)
    EP = "EP"  # end point (a range end)
    CP = "CP"  # cusp on a fold curve

    def __str__(self):
        return self.value

    __format__ = str.__format__


_PATTERN = re.compile(r"^(GR):(?P<exit>.+)@(?P<seg>\d+)$|^MS:(?P<what>T|via(?P<j>\d+))@(?P<seg2>\d+)$")


class Change(str):
    """Label of a validity test (a mode-sequence change), a ``str`` with typed fields.

    ``kind``: ``"duration"`` (segment ``segment`` shrinks to zero), ``"guard"`` (the guard of
    transition ``exit`` grazes inside segment ``segment``) or ``"visit"`` (zero-duration visit
    number ``via`` after segment ``segment`` starts to last)."""

    __slots__ = ("kind", "segment", "exit", "via")

    def __new__(cls, kind: str, segment: int, *, exit: str | None = None, via: int | None = None):
        segment = int(segment)
        if kind == "duration":
            text = f"MS:T@{segment}"
        elif kind == "guard":
            if not exit:
                raise ValueError("a grazing change needs the exit's name")
            text = f"GR:{exit}@{segment}"
        elif kind == "visit":
            text = f"MS:via{int(via)}@{segment}"
        else:
            raise ValueError(f"unknown change kind {kind!r}")
        obj = super().__new__(cls, text)
        obj.kind, obj.segment, obj.exit, obj.via = kind, segment, exit, (None if via is None else int(via))
        return obj

    def __reduce__(self):
        return (_make_change, (self.kind, self.segment, self.exit, self.via))

    # ---- constructors --------------------------------------------------------
    @classmethod
    def duration(cls, segment: int) -> "Change":
        return cls("duration", segment)

    @classmethod
    def guard(cls, exit: str, segment: int) -> "Change":
        return cls("guard", segment, exit=exit)

    @classmethod
    def visit(cls, via: int, segment: int) -> "Change":
        return cls("visit", segment, via=via)

    @classmethod
    def parse(cls, text) -> "Change | None":
        """The Change of a label read back from a file (None if ``text`` is not one)."""
        if isinstance(text, Change):
            return text
        m = _PATTERN.match(str(text))
        if m is None:
            return None
        if m.group("exit") is not None:
            return cls.guard(m.group("exit"), int(m.group("seg")))
        if m.group("what") == "T":
            return cls.duration(int(m.group("seg2")))
        return cls.visit(int(m.group("j")), int(m.group("seg2")))

    # ---- reading ---------------------------------------------------------------
    @property
    def special(self) -> Kind:
        """The special-point label it is reported under (GR or MS)."""
        return Kind.GR if self.kind == "guard" else Kind.MS

    def describe(self, signature) -> str:
        """One-line description against the signature the test belongs to."""
        mode = signature[self.segment].mode
        if self.kind == "guard":
            return f"grazing: {self.exit} in segment {self.segment} ({mode})"
        if self.kind == "duration":
            return f"segment {self.segment} ({mode}) shrinks to zero duration"
        return f"zero-duration visit after segment {self.segment} ({mode}) starts to last"

    def invalid(self, value: float) -> bool:
        """True if the test's value is on its invalid side (guards: positive; durations and
        visits: not positive)."""
        return value > 0 if self.kind == "guard" else value <= 0


def _make_change(kind, segment, exit, via):
    return Change(kind, segment, exit=exit, via=via)
