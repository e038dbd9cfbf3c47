"""Units of predicate expressions: SI dimensions with exponents, plus `bool`.

A numeric expression carries a `Dimension` such as metres (`m`), metres per
second (`m/s`) or none at all (`1`, normalised values). Adding or comparing
two quantities needs equal dimensions; multiplying or dividing combines them.
The literal `0` is the one number that fits any dimension (`plug.offset_x > 0`).
"""

from __future__ import annotations

from dataclasses import dataclass

from parts_cli.catalogue import UNITS


@dataclass(frozen=True)
class Dimension:
    """A product of base units with integer exponents; `()` is dimensionless."""

    exponents: tuple[tuple[str, int], ...] = ()

    @staticmethod
    def of(si_unit: str) -> Dimension:
        """The dimension of an SI unit name from `catalogue.UNITS` (`m`, `s`, `1` ...)."""
        if si_unit in ("1", ""):
            return Dimension()
        return Dimension(((si_unit, 1),))

    def times(self, other: Dimension, sign: int = 1) -> Dimension:
        powers = dict(self.exponents)
        for base, power in other.exponents:
            powers[base] = powers.get(base, 0) + sign * power
        return Dimension(tuple(sorted((b, p) for b, p in powers.items() if p != 0)))

    def render(self) -> str:
        def part(base: str, power: int) -> str:
            return base if power == 1 else f"{base}^{power}"

        upper = [part(b, p) for b, p in self.exponents if p > 0]
        lower = [part(b, -p) for b, p in self.exponents if p < 0]
        text = "*".join(upper) or "1"
        if lower:
            text += "/" + ("*".join(lower) if len(lower) == 1 else "(" + "*".join(lower) + ")")
        return text


@dataclass(frozen=True)
class Kind:
    """What an expression yields: a truth value, or a number of some dimension."""

    boolean: bool = False
    dimension: Dimension = Dimension()
    any_dimension: bool = False  # the literal 0: compatible with every dimension

    def render(self) -> str:
        if self.boolean:
            return "bool"
        return "any" if self.any_dimension else self.dimension.render()

    def same_quantity(self, other: Kind) -> bool:
        """Whether the two may be added or compared."""
        if self.boolean or other.boolean:
            return False
        return self.any_dimension or other.any_dimension or self.dimension == other.dimension


BOOL = Kind(boolean=True)
DIMENSIONLESS = Kind()
ANY = Kind(any_dimension=True)


def kind_of_unit(unit: str) -> Kind:
    """The kind of a catalogue unit (`bool`, `m`, `1`, or a non-SI one such as `cm`)."""
    if unit == "bool":
        return BOOL
    si_unit = UNITS[unit][0] if unit in UNITS else unit
    return Kind(dimension=Dimension.of(si_unit))


def literal_units() -> list[str]:
    """Units that may follow a number in an expression (`5 cm`, `10 deg`)."""
    return [unit for unit in UNITS if unit not in ("1", "bool")]
