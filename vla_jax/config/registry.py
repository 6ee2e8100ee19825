"""A registry of named entries (experiments, arms, size presets) with closest-match errors."""

from __future__ import annotations

from typing import Generic, Iterator, TypeVar

from vla_jax.config.overrides import ConfigError, did_you_mean

T = TypeVar("T")


class Registry(Generic[T]):
    """Unique names mapped to values; an unknown name is answered with the closest known one."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str, value: T) -> T:
        if name in self._entries:
            raise ConfigError(f"{self.kind} '{name}' is registered twice; names must be unique")
        self._entries[name] = value
        return value

    def get(self, name: str) -> T:
        if name not in self._entries:
            raise ConfigError(
                f"unknown {self.kind} '{name}'{did_you_mean(name, self._entries)} (known: {', '.join(sorted(self._entries))})"
            )
        return self._entries[name]

    def names(self) -> list[str]:
        return list(self._entries)

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)
