"""Errors of the command-line side: bad files and configs, reported in one line."""


class InputError(Exception):
    """A user file, directory or option is unusable; the message names it and the problem."""
