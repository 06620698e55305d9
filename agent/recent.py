"""A set of ids that keeps only the newest ``limit`` (the goals an agent has seen end): bounded
whatever a peer sends, while a replay of a recent id is still recognised."""
from __future__ import annotations

from collections import OrderedDict
from typing import Iterable


class RecentIds:
    def __init__(self, limit: int, ids: Iterable[str] = ()) -> None:
        if limit < 1:
            raise ValueError(f"RecentIds: limit must be >= 1, got {limit}")
        self.limit = limit
        self._ids: OrderedDict[str, None] = OrderedDict()
        for i in ids:
            self.add(i)

    def add(self, i: str) -> None:
        self._ids[i] = None
        self._ids.move_to_end(i)
        while len(self._ids) > self.limit:
            self._ids.popitem(last=False)

    def __contains__(self, i: object) -> bool:
        return i in self._ids

    def __len__(self) -> int:
        return len(self._ids)
