"""The one exception type the project raises for bad input."""


class RoboFlow4DError(Exception):
    """Bad input from a user or a file. The message says what is wrong and how to fix it."""
