"""The one error type that the command line turns into a single line and exit status 2."""


class InputError(Exception):
    """Bad input or usage: the message names the file, key or value, in one line."""
