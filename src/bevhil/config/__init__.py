"""Configuration: TOML files -> frozen, validated, SI-unit objects."""

from bevhil.config.load import as_config, config_from_dict, load_config, to_dict, with_overrides
from bevhil.config.schema import Config

__all__ = ["Config", "as_config", "config_from_dict", "load_config", "to_dict", "with_overrides"]
