"""Errors meant for the user: the CLI prints them as one line and exits with status 2."""


class UserError(ValueError):
    """A bad user input (file, key, value, directory); the message is one line naming it."""
