"""A world run's results file (`result_path`): JSON Lines, each episode appended as it ends.

Line 1 is `{"config": ..., "run": id}`; each further line is one finished episode's summary
(`WorldCore`'s, with the trace when `trace` is on). A line goes out in one write the moment its
episode ends, so whatever ends the run (Ctrl-C, SIGTERM, `dhc-launch --timeout`, a world killed
with SIGKILL, no agent left) the file holds every episode that finished, and a reader never
sees a half-written one: a last line without its newline (cut by a full disk) is not an
episode. Appending keeps a long run's cost at one line per episode, where rewriting one JSON
document each time would rewrite every earlier trace too.

`ResultsWriter` is the one writer (the world node), `read_results` the one reader (dhc-eval
--runtime ros, the tests, the benchmarks).
"""

from __future__ import annotations

import dataclasses
import json
import os

from sim_world.node.world_core import WorldConfig, totals


def check_writable(path: str) -> None:
    """ValueError naming `path` unless a results file can be written there (nothing is created)."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"result_path {path}: no folder {folder}")
    if os.path.isdir(path):
        raise ValueError(f"result_path {path}: is a folder")
    target = path if os.path.exists(path) else folder
    if not os.access(target, os.W_OK):
        raise ValueError(f"result_path {path}: not writable")


class ResultsWriter:
    """Truncates `path` and writes the header line at once; `check_writable` first, before a node
    knows it may run (a world that refuses to start must not empty a running world's file)."""

    def __init__(self, path: str, config: WorldConfig, run_id: int):
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._write({"config": dataclasses.asdict(config), "run": run_id})

    def append(self, summary: dict) -> None:
        self._write(summary)

    def _write(self, record: dict) -> None:
        data = (json.dumps(record) + "\n").encode()
        while data:  # a regular file takes it in one write; the loop only guards a short one
            data = data[os.write(self._fd, data) :]

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def read_results(path: str) -> dict:
    """`{"config", "run", "episodes", "totals"}` of a results file; ValueError naming the file and
    line for anything but a results file (an unfinished last line is left out, see above)."""
    with open(path) as f:
        text = f.read()
    lines = text.split("\n")
    complete = lines[:-1]  # the part after the last newline is unfinished (or empty)
    if not complete:
        raise ValueError(f"{path}: not a results file (no header line)")
    records = []
    for number, line in enumerate(complete, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: line {number} is not JSON ({err.msg})") from None
    head, episodes = records[0], records[1:]
    if not isinstance(head, dict) or "config" not in head:
        raise ValueError(f"{path}: line 1 is not a results header (no 'config')")
    for number, ep in enumerate(episodes, 2):
        if not isinstance(ep, dict) or "episode" not in ep:
            raise ValueError(f"{path}: line {number} is not an episode summary (no 'episode')")
    return {"config": head["config"], "run": head.get("run"), "episodes": episodes, "totals": totals(episodes)}
