"""Exceptions of the fusion library: one base class, so callers can catch all of them."""


class FusionError(Exception):
    """Base class of every error raised by ``fusion``."""


class InvalidProblemError(FusionError, ValueError):
    """The graph, values or GPS positions given to FusionProblem cannot define a fusion problem."""


class SingularSystemError(FusionError, ArithmeticError):
    """A damped normal-equation system is not positive definite (degenerate geometry)."""


class InputError(FusionError, ValueError):
    """A user's file, directory or option is unusable; the message names it and the problem, in one line."""


class MethodError(FusionError, RuntimeError):
    """A method (an ``Estimator``) failed: non-finite positions, a smoother that cannot be rebuilt."""
