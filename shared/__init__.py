"""What every vmnav service imports: messages and schemas, topic names, the bus, config."""

from functools import cache


def __getattr__(name: str) -> str:
    # `__version__` looked up when asked (recordings, run metadata), not by every process that
    # imports vmnav: importlib.metadata and the scan of installed packages cost tens of ms
    if name == "__version__":
        return _version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@cache
def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vmnav")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "0+unknown"
