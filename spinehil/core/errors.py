"""Errors that name what is wrong. The CLI prints them and exits non-zero."""


class SpinehilError(Exception):
    """Base class: a user-facing error whose message names the field and value."""


class ParameterError(SpinehilError):
    """A parameter file or override is malformed (unknown key, unit, value)."""


class InputError(SpinehilError):
    """A load, pose or command-line input is malformed or out of range."""


class SolverError(SpinehilError):
    """The equilibrium solver did not converge or left the model's valid range."""
