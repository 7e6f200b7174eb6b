"""The one exception a user sees as a message rather than a traceback."""


class ConfigError(ValueError):
    """A bad input (a config value, a name, a path); the message is one line meant for the user."""
