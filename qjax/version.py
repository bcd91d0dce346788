"""The version, stated once (the package metadata and qjax --version read it)."""

__version__ = "0.1.0"
