"""The exception tree at the autopilot package's border."""


class AeroswarmError(Exception):
    """Base of every error aeroswarm raises on purpose."""


class ParamError(AeroswarmError):
    """A parameter name or value was refused; the message names both."""


class ConfigError(AeroswarmError):
    """A scenario or configuration file is unusable; the message names the key and the problem."""


class SigningError(ConfigError):
    """A MAVLink signing key or key file is unusable; the message names the file and why."""
