"""The results of a study's points, stored one line each as they complete.

``DIR/results.jsonl`` holds one JSON object per completed point, ``{"key": ..., "row":
{...}}``, appended and flushed to disk (``fsync``) before the next result is taken, so a
client killed at any instant loses at most the point it was writing. Opening the store cuts
a last line left incomplete by such a kill. A key is stored once: :meth:`ResultStore.add` of
a key already present is refused, and :attr:`ResultStore.duplicates` counts keys found more
than once in the file (zero unless two clients wrote into one directory at once).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

FILENAME = "results.jsonl"


class ResultStore:
    """Rows by point key, read from and appended to ``directory/results.jsonl``."""

    def __init__(self, directory):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / FILENAME
        self.rows: dict[str, dict] = {}
        self.duplicates = 0
        self.truncated_bytes = 0
        self._load()
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            # a line cut short by a killed writer: drop it, so the next append starts clean
            self.truncated_bytes = len(data) - end
            with open(self.path, "r+b") as fh:
                fh.truncate(end)
        for n, line in enumerate(data[:end].splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key, row = rec["key"], rec["row"]
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{self.path}:{n}: not a result line ({exc})") from exc
            if key in self.rows:
                self.duplicates += 1
            self.rows[key] = row

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, key: str, row: dict) -> None:
        """Append ``row`` under ``key`` and flush it to disk; ``KeyError`` if already stored."""
        if key in self.rows:
            raise KeyError(f"point {key} is already stored in {self.path}")
        self._fh.write(json.dumps({"key": key, "row": row}, sort_keys=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.rows[key] = row

    def close(self) -> None:
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
