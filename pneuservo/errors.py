"""One error hierarchy, split by phase, so the CLI can turn any of them into one line."""


class PneuservoError(Exception):
    """Base of every error a user can cause; the CLI prints it as one line."""


class ConfigError(PneuservoError):
    """A configuration file or override is malformed, mistyped or physically impossible."""


class RigError(PneuservoError):
    """The rig, its bus or its link failed to open, answer or behave."""


class CommandError(PneuservoError):
    """A command (CLI argument, socket request, trajectory spec) is malformed or refused."""
