"""The package's exception hierarchy: one root, specific leaves."""

from __future__ import annotations


class MavguideError(Exception):
    """Root of every error mavguide raises on purpose."""


class ConfigError(MavguideError, ValueError):
    """A configuration file is invalid; the message names the file, the key and the allowed range."""


class LinkError(MavguideError, ConnectionError):
    """The MAVLink link cannot be set up or used."""


class PathError(MavguideError, ValueError):
    """A reference path violates Assumption 3.1; ``key`` names the ``reference.*`` key to change
    (without the ``reference.`` prefix).  :func:`mavguide.control.reference.validate_config`
    turns it into a :class:`ConfigError` naming the file."""

    def __init__(self, key: str, msg: str) -> None:
        super().__init__(msg)
        self.key = key
