"""vmnav's errors. Every error the project raises on purpose descends from `VmnavError`, so the CLI
can print it as one line and exit non-zero instead of showing a traceback."""


class VmnavError(Exception):
    """Base of all deliberate vmnav errors. The message says what is wrong and what to do."""


class ConfigError(VmnavError):
    """A configuration value or file is invalid."""


class RecordingError(VmnavError):
    """An MCAP file is missing, truncated or not a vmnav recording."""


class RunError(VmnavError):
    """A run could not start or did not finish: a service died, stalled or failed."""


class StartupError(RunError):
    """The services of a run did not all come up: one died, or the start-up timeout passed."""


class UnknownTopicError(VmnavError):
    """A topic name is not in `vmnav.shared.topics`."""
