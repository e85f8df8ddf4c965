"""An append-only run log: a learning run that loses nothing when the process or the link dies.

Every completed rollout is appended as it ends, and the learner's whole state after each
update, as one JSON document per line, flushed and synced to disk. ``ilqg_rs.learn(env,
learner, log=path)`` writes it and, when ``path`` already holds a run, resumes from it: the
learner takes its last logged state, the completed iterations become the history's rows, and
the rollouts of the iteration in progress are reused, not repeated (the noise of a batch comes
from the learner's seeded stream, so the remaining rollouts get the same noise as before).

Records (``kind``):

* ``start``: the format version, the run's settings, the learner's initial state, the start
  distance;
* ``rollout``: ``phase`` (``"batch"`` or ``"candidate"``), ``iteration``, ``index``, and the
  rollout's ``states (T+1, n)``, ``actions (T, m)``, ``distances (T+1,)``, ``tool_points``
  ``(T+1, P, 3)`` or null;
* ``told``: the learner's state after ``tell`` (line search candidates pending);
* ``update``: the learner's state after the iteration and the history row.

A torn last line (the process died while writing it) is ignored.
"""

from __future__ import annotations

import json
import os
from typing import Any, Iterator

from ilqg_rs._json import from_json, json_default, to_json

FORMAT_VERSION = 1


class RunLog:
    """The records of ``path`` (read on opening) and an appender for new ones.

    Raises:
        ValueError: ``path`` holds something that is not a run log.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        self.records: list[dict[str, Any]] = list(self._read())
        if self.records and (
            self.records[0].get("kind") != "start" or self.records[0].get("version") != FORMAT_VERSION
        ):
            raise ValueError(f"log: {self.path!r} is not an ilqg_rs run log (format {FORMAT_VERSION})")

    def _read(self) -> Iterator[dict[str, Any]]:
        if not os.path.exists(self.path):
            return
        with open(self.path, encoding="utf-8") as handle:
            lines = handle.read().split("\n")
        for number, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                if number >= len(lines) - 2:
                    return  # the last line was being written when the run stopped
                raise ValueError(f"log: {self.path!r} line {number + 1} is not JSON") from None
            yield from_json(record)

    def append(self, record: dict[str, Any]) -> None:
        """Writes one record and makes it durable before returning."""
        line = json.dumps(to_json(record), default=json_default)
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(line + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        self.records.append(record)

    def last(self, kind: str) -> tuple[int, dict[str, Any]] | None:
        """The position and record of the last record of ``kind``, or None."""
        for position in range(len(self.records) - 1, -1, -1):
            if self.records[position]["kind"] == kind:
                return position, self.records[position]
        return None
