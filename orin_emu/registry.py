"""One registry per extension axis (runtimes, weight formats, workloads, ...): named entries that
carry their own behaviour, in the manner of Vidur's ``base_registry`` and habitat-lab's
``registry.register_measure``. CLI choices, plugin options, docs tables and validation all read
a registry, so adding an entry is one ``register`` call.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Generic, Protocol, TypeVar

from orin_emu.errors import EmuError


class Named(Protocol):
    @property
    def name(self) -> str: ...


T = TypeVar("T", bound=Named)


class Registry(Generic[T]):
    """Entries by name, in registration order; ``aliases`` are old names kept for old files."""

    def __init__(self, what: str):
        self.what = what
        self._entries: dict[str, T] = {}
        self._aliases: dict[str, str] = {}

    def register(self, entry: T, *, aliases: tuple[str, ...] = ()) -> T:
        for name in (entry.name, *aliases):
            if name in self._entries or name in self._aliases:
                raise EmuError(f"{self.what} {name!r} is registered twice")
        self._entries[entry.name] = entry
        self._aliases.update(dict.fromkeys(aliases, entry.name))
        return entry

    def unregister(self, name: str) -> None:
        """Remove an entry and its aliases (for tests that register a throwaway one)."""
        del self._entries[name]
        self._aliases = {a: n for a, n in self._aliases.items() if n != name}

    def get(self, name: str) -> T:
        """The entry called ``name`` (or an alias of it); else a one-line EmuError."""
        key = self._aliases.get(name, name)
        if key not in self._entries:
            raise EmuError(f"unknown {self.what} {name!r}; allowed: {', '.join(self._entries)}")
        return self._entries[key]

    def aliases(self, name: str) -> tuple[str, ...]:
        """The old names kept for the entry ``name``."""
        return tuple(a for a, n in self._aliases.items() if n == name)

    def names(self) -> tuple[str, ...]:
        """Canonical names, in registration order (aliases are not listed)."""
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries or name in self._aliases

    def __iter__(self) -> Iterator[T]:
        return iter(tuple(self._entries.values()))

    def __len__(self) -> int:
        return len(self._entries)
