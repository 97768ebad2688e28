"""Physical quantities typed by users: parsing with units, conversion to SI.

All numbers inside hybridcont are SI (or nondimensional); units appear only at
the edges: command-line options, problem and run files, plots and summaries.
Parsing is delegated to `pint <https://pint.readthedocs.io>`_, which knows
every SI prefix and compound unit ("172.4mN", "0.04 kN/m", "18.5Hz", "mm/s").

A bare number (no unit) is read in the quantity's *display unit* (the unit the
problem shows it in, e.g. ``--T 72.2`` means 72.2 ms when T is displayed in ms);
zero needs no unit.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from ..errors import InputError

__all__ = ["ureg", "parse_quantity", "to_si", "from_si", "format_quantity", "dimension_name", "unit_factor"]


@functools.lru_cache(maxsize=1)
def _registry():
    import pint

    try:  # pint's cache of the parsed definitions (user cache folder): 0.4 -> 0.1 s per process
        return pint.UnitRegistry(autoconvert_offset_to_baseunit=True, cache_folder=":auto:")
    except Exception:  # noqa: BLE001  (an unwritable cache folder, or a pint without the option)
        return pint.UnitRegistry(autoconvert_offset_to_baseunit=True)


def ureg():
    """The shared pint unit registry."""
    return _registry()


# (representative unit, name of the dimension, example) - matched by dimensionality
_DIMENSIONS = [
    ("", "a dimensionless number", "0.5"),
    ("s", "a time", "72.2ms"),
    ("Hz", "a frequency", "18.5Hz"),
    ("m", "a length", "1mm"),
    ("m/s", "a velocity", "10mm/s"),
    ("m/s^2", "an acceleration", "9.81m/s^2"),
    ("kg", "a mass", "15.2g"),
    ("N", "a force", "172.4mN"),
    ("N/m", "a stiffness", "0.04kN/m"),
    ("N*s/m", "a damping coefficient", "0.53N*s/m"),
]


@functools.lru_cache(maxsize=256)
def _dim_entry(unit: str):
    reg = ureg()
    dim = reg.Unit(unit).dimensionality if unit else reg.dimensionless.dimensionality
    for u, name, ex in _DIMENSIONS:
        d = reg.Unit(u).dimensionality if u else reg.dimensionless.dimensionality
        if d == dim:
            return name, ex
    return f"a quantity in {unit}", f"1{unit}"


def dimension_name(unit: str) -> str:
    """Human name of the dimension of ``unit`` ("a time", "a force", ...)."""
    return _dim_entry(unit)[0]


def _si_unit(unit: str):
    reg = ureg()
    return (1.0 * reg.Unit(unit)).to_base_units().units if unit else reg.dimensionless


@functools.lru_cache(maxsize=256)
def si_factor(unit: str) -> float:
    """SI value of one ``unit`` (units here are multiplicative: no temperature offsets)."""
    if not unit:
        return 1.0
    reg = ureg()
    return float((1.0 * reg.Unit(unit)).to_base_units().magnitude)


def to_si(value, unit: str):
    """Convert ``value`` (number or array) given in ``unit`` to SI base units."""
    v = value * si_factor(unit)
    return float(v) if np.ndim(v) == 0 else v


def from_si(value, unit: str):
    """Convert an SI value (number or array) to ``unit``."""
    v = value / si_factor(unit)
    return float(v) if np.ndim(v) == 0 else v


_NOT_IN_QUANTITIES = ":,;=[]{}<>|&!?@#$\\'\"`"


def parse_quantity(text, unit: str, *, name: str = "value", display_unit: str | None = None) -> float:
    """Parse ``text`` (e.g. ``"172.4mN"``) as a quantity of the dimension of ``unit``.

    Returns the value in SI base units.  ``unit`` is the parameter's unit
    (its dimension is what is expected); a bare number is read in
    ``display_unit`` (default ``unit``).  Raises :class:`InputError` with a
    one-line message on a malformed number, an unknown unit or a wrong
    dimension.
    """
    display_unit = unit if display_unit is None else display_unit
    if isinstance(text, (int, float)):
        return to_si(float(text), display_unit)
    s = str(text).strip()
    if not s:
        raise InputError(f"{name}: empty value; give a number with a unit, e.g. {name}={_dim_entry(unit)[1]}")
    try:
        return to_si(float(s), display_unit)
    except ValueError:
        pass
    reg = ureg()
    import pint

    expected = dimension_name(unit)
    example = _dim_entry(unit)[1]
    bad = sorted(set(s) & set(_NOT_IN_QUANTITIES))
    if bad:  # pint would read "0.5:1.5:5" as a product (3.75) and "1,5" as a tuple
        raise InputError(f"{name}: cannot read '{s}' as {expected} (the character(s) {' '.join(bad)} have no place in "
                         f"a quantity); write e.g. {name}={example}")
    try:
        q = reg.Quantity(s)
    except (pint.errors.UndefinedUnitError, pint.errors.DefinitionSyntaxError, AttributeError,
            TypeError, ValueError, SyntaxError, KeyError, AssertionError, ZeroDivisionError) as exc:
        detail = str(exc).split("\n")[0]
        raise InputError(f"{name}: cannot read '{s}' as {expected} ({detail}); write e.g. {name}={example}") from None
    if not isinstance(q, reg.Quantity):  # a plain number after evaluation, e.g. "2*3"
        return to_si(float(q), display_unit)
    target = _si_unit(unit)
    try:
        val = float(q.to(target).magnitude)
    except pint.errors.DimensionalityError:
        got = dimension_name(str(q.units)) if str(q.units) != "dimensionless" else "a dimensionless number"
        raise InputError(f"{name}: '{s}' is {got} but {expected} is expected; write e.g. {name}={example}") from None
    if not math.isfinite(val):
        raise InputError(f"{name}: '{s}' is not a finite number; give a finite value, e.g. {name}={example}")
    return val


def format_quantity(value_si: float, unit: str, digits: int = 6) -> str:
    """Format an SI value in ``unit`` (e.g. ``format_quantity(0.0722, 'ms') -> '72.2 ms'``)."""
    v = from_si(value_si, unit)
    return f"{v:.{digits}g} {unit}".strip()


def unit_factor(unit, expected: str, *, name: str = "unit") -> float:
    """SI value of one ``unit``, which must have the dimension of ``expected`` (an SI unit such
    as ``"m"``, ``"m/s^2"``; ``""`` for dimensionless): ``unit_factor("mm", "m") == 1e-3``;
    ``unit_factor("ms", "m/s^2")`` raises InputError (a time is not an acceleration)."""
    import pint

    if not isinstance(unit, str) or not unit.strip():
        raise InputError(f"{name}: {unit!r} is not a unit; give e.g. \"{expected or '1'}\"")
    reg = ureg()
    try:
        u = reg.Unit(unit.strip())
    except Exception as exc:  # noqa: BLE001 - pint raises many types on malformed text
        detail = str(exc).split("\n")[0]
        raise InputError(f"{name}: cannot read unit '{unit}' ({detail}); give e.g. \"{expected or '1'}\"") from None
    want = reg.Unit(expected).dimensionality if expected else reg.dimensionless.dimensionality
    if u.dimensionality != want:
        got = dimension_name(str(u)) if str(u) != "dimensionless" else "a dimensionless number"
        raise InputError(f"{name}: '{unit}' is {got} but {dimension_name(expected)} is expected; give a unit of "
                         f"{dimension_name(expected)}, e.g. \"{expected or '1'}\"")
    try:
        return float((1.0 * u).to_base_units().magnitude)
    except pint.errors.PintError as exc:  # pragma: no cover - offset units
        raise InputError(f"{name}: unit '{unit}' cannot be converted ({exc})") from None
