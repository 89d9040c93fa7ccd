"""Chrome / Perfetto trace export of detailed-mode steps (open in ui.perfetto.dev or chrome://tracing).

One process (the emulated Jetson) with two threads: the host inference thread (host work,
enqueues, device-to-host syncs) and the GPU stream (every kernel with its segment and layer).
Times are microseconds, as the Trace Event Format wants.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from orin_emu.atomic import atomic_write
from orin_emu.errors import EmuError

THREADS = {"cpu": (1, "CPU inference thread"), "gpu": (2, "GPU stream")}


def trace_events(records: Iterable[tuple], meta: dict | None = None) -> dict:
    """Trace Event Format object from (thread, name, start_s, dur_s, args) records."""
    events = [
        {
            "ph": "M",
            "pid": 1,
            "tid": 0,
            "name": "process_name",
            "args": {"name": (meta or {}).get("device", "jetson (emulated)")},
        }
    ]
    events += [
        {"ph": "M", "pid": 1, "tid": tid, "name": "thread_name", "args": {"name": label}}
        for tid, label in THREADS.values()
    ]
    for thread, name, start, dur, args in records:
        events.append(
            {
                "ph": "X",
                "pid": 1,
                "tid": THREADS[thread][0],
                "name": name,
                "cat": thread,
                "ts": start * 1e6,
                "dur": dur * 1e6,
                "args": {k: v for k, v in args.items() if v is not None},
            }
        )
    return {"traceEvents": events, "displayTimeUnit": "ms", "otherData": dict(meta or {})}


def write_trace(path: str | Path, records: Iterable[tuple], meta: dict | None = None) -> Path:
    """Write the trace atomically (temp file + rename): a failed run leaves no half file."""
    path = Path(path)
    if path.is_dir():
        raise EmuError(f"--trace-out {path}: is a directory, expected a file path")
    text = json.dumps(trace_events(records, meta))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write(path, text)
    except OSError as err:
        raise EmuError(f"--trace-out {path}: cannot write: {err.strerror}") from None
