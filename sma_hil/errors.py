"""The one exception family the command line turns into one line and exit code 2."""


class InputError(Exception):
    """Bad input from the user (a file, an option, a specification); the message is one line."""
