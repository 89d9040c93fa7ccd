"""The one error type the emulator raises for bad input, and its one warning.

Every message is a single line that names what is wrong and where (file, key, node), so the CLI
can print it as-is and exit with status 2. ``warn`` is for damage the emulator repairs by itself
(a cache entry it rebuilds): the run goes on, the message says what was rebuilt.
"""

import warnings


class EmuError(ValueError):
    """Bad input to the emulator: a profile, a graph, a trace or a workload option."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class EmuWarning(UserWarning):
    """Something was damaged and has been repaired (the numbers do not come from it)."""


def warn(message: str, category: type[UserWarning] = EmuWarning) -> None:
    """A one-line warning of ``category`` (shown once per message, as Python warnings are)."""
    warnings.warn(category(" ".join(str(message).split())), stacklevel=3)
