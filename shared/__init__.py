"""What every vmnav service imports: messages and schemas, topic names, the bus, config."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vmnav")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
