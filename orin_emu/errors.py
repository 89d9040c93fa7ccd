"""The one error type the emulator raises for bad input.

Every message is a single line that names what is wrong and where (file, key, node), so the CLI
can print it as-is and exit with status 2.
"""


class EmuError(ValueError):
    """Bad input to the emulator: a profile, a graph, a trace or a workload option."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
