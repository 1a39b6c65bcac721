"""The package's exception hierarchy: one root, specific leaves."""

from __future__ import annotations


class MavguideError(Exception):
    """Root of every error mavguide raises on purpose."""


class ConfigError(MavguideError, ValueError):
    """A configuration file is invalid; the message names the file, the key and the allowed range."""


class LinkError(MavguideError, ConnectionError):
    """The MAVLink link cannot be set up or used."""
