"""Errors memgps raises on purpose."""


class ConfigError(ValueError):
    """A setting, argument or option is wrong; the message names it and says why."""
