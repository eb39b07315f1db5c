"""The relay's settings, and the one table its command line is generated from.

Every settings field that is also a flag carries a `Flag` in its dataclass metadata: how the
command line parses it (``parse``, in the flag's units), its ``metavar`` and ``help``, and the
values the field accepts (``accepts``, described by ``domain``, in the field's units), so that
`RelayConfig.validate`, the relay's argparse options (`plant_sim.relay.cli`) and
`RelayConfig.cli_args` all read one row per flag. The fields of `Impairments` are per direction:
their flags take ``V`` or ``TO_VEHICLE,TO_SERVICE``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import Field, dataclass, field, fields
from typing import Any

from protocol.constants import MS_PER_S
from service.config.arguments import checked, integer, number, probability

__all__ = [
    "DIRECTIONS",
    "FLAG",
    "MS_PER_S",
    "OUTAGE_FROM",
    "TO_SERVICE",
    "TO_VEHICLE",
    "Flag",
    "Impairments",
    "Outage",
    "RelayConfig",
    "flags",
]

DIRECTIONS = ("to_vehicle", "to_service")
TO_VEHICLE, TO_SERVICE = 0, 1  # indices into DIRECTIONS
OUTAGE_FROM = ("first-packet", "start")
FLAG = "flag"  # the dataclass metadata key of a field's `Flag`


def _anything(value: object) -> bool:
    return True


@dataclass(frozen=True, slots=True)
class Flag:
    """How one settings field appears on the command line, and what values it accepts.

    Attributes
    ----------
    parse : callable
        An argparse ``type=``: one value's text to the value in the flag's units.
    metavar, help : str or None
        As for ``argparse.add_argument`` (``metavar`` None: argparse's own, e.g. the choices).
    accepts : callable
        True if a value (in the field's units) is valid.
    domain : str
        The accepted values, for `RelayConfig.validate`'s error ("a probability in [0, 1]").
    scale : float
        Flag units per field unit (`MS_PER_S` for delays given in ms; per-direction fields).
    option : str or None
        The flag, if not ``--`` and the field name with ``-`` for ``_``.
    choices : tuple of str or None
        The only values the flag takes.
    many : bool
        The flag takes one or more values and may be repeated (a tuple field).
    show : callable
        One value (in the flag's units) as the flag's text, for `RelayConfig.cli_args`.
    always : bool
        `RelayConfig.cli_args` writes the flag even at its default (the seed and the clock
        origin, so a logged command line says them).
    """

    parse: Callable[[str], Any]
    metavar: str | None
    help: str
    accepts: Callable[[Any], bool] = _anything
    domain: str = ""
    scale: float = 1.0
    option: str | None = None
    choices: tuple[str, ...] | None = None
    many: bool = False
    show: Callable[[Any], str] = str
    always: bool = False

    def name(self, f: Field[Any]) -> str:
        """The option string of field ``f``: ``--impair-after`` for ``impair_after``."""
        return self.option or "--" + f.name.replace("_", "-")

    def dest(self, f: Field[Any]) -> str:
        """The attribute of the parsed options that holds field ``f`` (argparse's ``dest``)."""
        return self.name(f)[2:].replace("-", "_")


def setting(default: Any, flag: Flag) -> Any:
    """A dataclass field with ``default`` that is also the command-line flag ``flag``."""
    return field(default=default, metadata={FLAG: flag})


def flags(cls: type) -> Iterator[tuple[Field[Any], Flag]]:
    """The fields of dataclass ``cls`` that are flags, in declaration order, with their `Flag`."""
    for f in fields(cls):
        if FLAG in f.metadata:
            yield f, f.metadata[FLAG]


def _probability(value: float) -> bool:
    return math.isfinite(value) and 0.0 <= value <= 1.0


def _time(value: float) -> bool:
    return math.isfinite(value) and value >= 0.0


def _p(help_: str) -> Flag:
    """The row of a per-direction probability."""
    return Flag(
        parse=probability,
        metavar="P",
        help=help_,
        accepts=_probability,
        domain="a probability in [0, 1]",
    )


def _ms(help_: str) -> Flag:
    """The row of a per-direction time: seconds in the settings, milliseconds on the flag."""
    return Flag(
        parse=number(what="milliseconds >= 0"),
        metavar="MS",
        help=help_,
        accepts=_time,
        domain="a finite time >= 0 s",
        scale=MS_PER_S,
    )


@dataclass(frozen=True, slots=True)
class Impairments:
    """What happens to the datagrams of one direction.

    Attributes
    ----------
    loss, duplicate, reorder, corrupt : float
        Probabilities per datagram [-], in [0, 1].
    delay : float
        Added one-way delay [s], >= 0.
    jitter : float
        Half-width of the uniform spread added to ``delay`` [s], >= 0.
    """

    loss: float = setting(0.0, _p("probability a datagram is dropped"))  # [-]
    delay: float = setting(0.0, _ms("added one-way delay [ms]"))  # [s]
    jitter: float = setting(0.0, _ms("uniform spread +-MS around the delay [ms]"))  # [s]
    duplicate: float = setting(0.0, _p("probability a datagram is sent twice"))  # [-]
    reorder: float = setting(0.0, _p("probability a datagram is sent after the next one"))  # [-]
    corrupt: float = setting(0.0, _p("probability one bit of a datagram is flipped"))  # [-]

    def validate(self, where: str = "") -> None:
        """Raise ValueError naming the first invalid field (prefixed by ``where``)."""
        for f, flag in flags(Impairments):
            value = getattr(self, f.name)
            if not flag.accepts(value):
                raise ValueError(f"{where}{f.name}: expected {flag.domain}, got {value}")

    def describe(self) -> str:
        """A short text of the non-zero impairments ("none" if there are none)."""
        parts = []
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            value = getattr(self, name)
            if value:
                parts.append(f"{name} {value:g}")
        if self.delay or self.jitter:
            parts.append(f"delay {self.delay * MS_PER_S:g}+-{self.jitter * MS_PER_S:g} ms")
        return ", ".join(parts) or "none"


@dataclass(frozen=True, slots=True)
class Outage:
    """A window in which every datagram is dropped: ``[start, start + duration)`` [s]."""

    start: float  # [s] after the relay's clock origin
    duration: float  # [s]

    def validate(self) -> None:
        """Raise ValueError if the window is not finite, starts before 0 or is empty."""
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"outage start: expected a finite time >= 0 s, got {self.start}")
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f"outage duration: expected a finite time > 0 s, got {self.duration}")

    def covers(self, t: float) -> bool:
        """True if relay time ``t`` [s] falls in the window."""
        return self.start <= t < self.start + self.duration

    def text(self) -> str:
        """``START:DURATION`` [s], as `parse` reads it back exactly."""
        return f"{self.start!r}:{self.duration!r}"

    @classmethod
    def parse(cls, text: str) -> Outage:
        """Read ``START:DURATION`` [s]; raise ValueError with a one-line reason."""
        start, sep, duration = text.partition(":")
        if not sep:
            raise ValueError(f"expected START:DURATION in seconds, got {text!r}")
        try:
            outage = cls(float(start), float(duration))
        except ValueError:
            raise ValueError(f"expected START:DURATION in seconds, got {text!r}") from None
        outage.validate()
        return outage


def _outages(value: tuple[Outage, ...]) -> bool:
    for outage in value:
        outage.validate()  # raises with its own message (start or duration)
    return True


def _origin(value: object) -> bool:
    return value in OUTAGE_FROM


def _seed(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _duration(value: float | None) -> bool:
    return value is None or value > 0.0  # NaN is not; infinity is, as until stopped


@dataclass(frozen=True, slots=True)
class RelayConfig:
    """Impairments, outages and clock of a relay (addresses are given to `Relay`).

    Attributes
    ----------
    to_vehicle, to_service : Impairments
        Per direction.
    outages : tuple of Outage
        Windows in which both directions drop everything.
    outage_from : str
        Origin of the relay clock (outages and ``impair_after``): ``"first-packet"`` (the
        first datagram received, either direction) or ``"start"`` (when `Relay.run` starts).
    impair_after : float
        Relay-clock time before which datagrams pass unimpaired (outages still apply) [s]: a
        clean start, then a lossy link.
    seed : int
        Seed of the random streams (>= 0).
    duration : float or None
        Wall time after which `Relay.run` returns [s]; None: until stopped.
    """

    to_vehicle: Impairments = field(default_factory=Impairments)
    to_service: Impairments = field(default_factory=Impairments)
    outages: tuple[Outage, ...] = setting(
        (),
        Flag(
            parse=checked(Outage.parse),
            metavar="START:DURATION",
            help="drop everything, both ways, in these windows [s]",
            accepts=_outages,
            option="--outage",
            many=True,
            show=Outage.text,
        ),
    )
    outage_from: str = setting(
        "first-packet",
        Flag(
            parse=str,
            metavar=None,
            help="relay clock origin, for outages and --impair-after (default %(default)s)",
            accepts=_origin,
            domain=f"one of {OUTAGE_FROM}",
            choices=OUTAGE_FROM,
            always=True,
        ),
    )
    impair_after: float = setting(  # [s]
        0.0,
        Flag(
            parse=number(what="seconds >= 0"),
            metavar="S",
            help="no impairment before S on the relay clock (default 0)",
            accepts=_time,
            domain="a finite time >= 0 s",
        ),
    )
    seed: int = setting(
        0,
        Flag(
            parse=integer(0),
            metavar="N",
            help="random seed (default 0)",
            accepts=_seed,
            domain="an integer >= 0",
            always=True,
        ),
    )
    duration: float | None = setting(  # [s]
        None,
        Flag(
            # Infinity is taken, as it always was: until stopped, like no --duration.
            parse=number(strict=True, finite=False, what="seconds > 0"),
            metavar="S",
            help="stop after S seconds (wall)",
            accepts=_duration,
            domain="a time > 0 s",
        ),
    )

    @classmethod
    def symmetric(cls, impairments: Impairments | None = None, **kwargs: Any) -> RelayConfig:
        """The same impairments both ways; other fields as keywords."""
        imp = impairments if impairments is not None else Impairments()
        return cls(to_vehicle=imp, to_service=imp, **kwargs)

    def impairments(self, direction: int) -> Impairments:
        """The impairments of ``DIRECTIONS[direction]``."""
        return self.to_vehicle if direction == TO_VEHICLE else self.to_service

    def validate(self) -> None:
        """Raise ValueError naming the first invalid field."""
        self.to_vehicle.validate("to_vehicle.")
        self.to_service.validate("to_service.")
        for f, flag in flags(RelayConfig):
            value = getattr(self, f.name)
            if not flag.accepts(value):
                raise ValueError(f"{f.name}: expected {flag.domain}, got {value!r}")

    def cli_args(self) -> list[str]:
        """The ``python -m plant_sim relay`` options that give this configuration (without
        ``--listen``, ``--forward`` and ``--stats``)."""
        out: list[str] = []
        for f, flag in flags(Impairments):
            a = getattr(self.to_vehicle, f.name) * flag.scale
            b = getattr(self.to_service, f.name) * flag.scale
            if a or b:
                out += [flag.name(f), f"{a!r}" if a == b else f"{a!r},{b!r}"]
        for f, flag in flags(RelayConfig):
            value = getattr(self, f.name)
            if not flag.always and value == f.default:
                continue
            values = value if flag.many else (value,)
            out += [flag.name(f), *(flag.show(v) for v in values)]
        return out
