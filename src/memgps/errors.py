"""Errors memgps raises on purpose."""


class ConfigError(ValueError):
    """A setting, argument or option is wrong; the message names it and says why."""


class RunFolderError(ValueError):
    """A run folder cannot be used as asked: it is locked by another process,
    holds another run, is not writable, or one of its files is unreadable.
    The message names the folder or file."""
