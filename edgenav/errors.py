"""The one error type ``edgenav`` raises for bad input (one line: what and where), and its one
warning, for damage it repairs by itself (a cached export it rebuilds; raised through
``orin_emu.errors.warn(message, EdgeNavWarning)``)."""


class EdgeNavError(ValueError):
    """Bad input to edgenav: a config, a checkpoint, an episode file, a CLI option."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class EdgeNavWarning(UserWarning):
    """Something was damaged and has been rebuilt (nothing is computed from it)."""
