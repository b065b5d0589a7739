"""Exception hierarchy: one base, split by where the fault lies.

Messages follow one form: ``<thing>: expected <what>, but got <what came>``.
"""


class BevhilError(Exception):
    """Base of every error bevhil raises on purpose."""


class ConfigError(BevhilError):
    """A configuration file or value is invalid (unknown key, wrong type, out of range)."""


class DbcError(BevhilError):
    """The DBC file cannot be parsed, or does not match the plant's signal map."""


class BusError(BevhilError):
    """The CAN bus cannot be opened, or failed while running."""


class DeadlineError(BevhilError):
    """The real-time loop cannot keep its deadlines under the requested policy."""


class ScenarioError(BevhilError):
    """An unknown scenario name, or a scenario that does not fit the configuration."""


class FmuError(BevhilError):
    """An FMU cannot be loaded, is not what bevhil can run, or one of its calls failed."""
