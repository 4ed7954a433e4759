"""The results file of a ``wmvae bench`` run: one JSON line per finished episode, read back to
resume an interrupted run, and the strict JSON that every file of the run is written in."""

from __future__ import annotations

import json
import logging
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np

# The command's logger: its lines read the same whichever module of it writes them.
log = logging.getLogger("sim_runner.bench")

RESULTS_FILE = "results.jsonl"


def load_results(path: Path) -> dict[str, dict]:
    """The finished episodes in a results JSONL, by key (a torn last line is ignored)."""
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s: ignoring an unreadable line (an interrupted write?)", path)
            continue
        if isinstance(record, dict) and "key" in record and "final_cd" in record:
            out[record["key"]] = record
    return out


class ResultsWriter:
    """Appends one JSON line per finished episode; thread-safe; each line flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        path.parent.mkdir(parents=True, exist_ok=True)
        # A torn last line (killed mid-write) must not swallow the next record.
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            with path.open("ab") as f:
                f.write(b"\n")

    def append(self, record: dict) -> None:
        import os

        line = json.dumps(strict_json(record), separators=(",", ":"), allow_nan=False) + "\n"
        with self._lock, self.path.open("a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


def strict_json(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as plain lists and numbers, and NaN / inf as
    null: the files stay valid JSON for any reader, not only Python's."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return strict_json(value.tolist())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value
