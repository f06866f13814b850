"""The one error every layer raises for a wrong config, option or name (`mjxlab.config.ConfigError`).

It lives apart so that the config loader and the registry it consults both import it, one way.
"""


class ConfigError(ValueError):
    """A config file, override, option or name is wrong; the message says which and how to fix it."""
