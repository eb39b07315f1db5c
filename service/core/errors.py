"""The one error the maths raises for a parameter it cannot work with."""

from __future__ import annotations


class ParameterError(ValueError):
    """A model, gain or reference parameter is invalid.

    Parameters
    ----------
    path : str
        Dotted name of the offending parameter (``"added_mass"``, ``"waypoints"``).
    message : str
        What is wrong, in a few words.

    The configuration layer (`service.config.fields.ConfigError`, a subclass) adds the file
    and the field's place in it; the maths knows neither.
    """

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        self.message = message
        super().__init__(self.__str__())

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message
