"""The one error type ``edgenav`` raises for bad input (one line: what and where)."""


class EdgeNavError(ValueError):
    """Bad input to edgenav: a config, a checkpoint, an episode file, a CLI option."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
