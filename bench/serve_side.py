"""One side of a same-run comparison: a long-lived ``SCRIPT --serve TREE`` process with
``PYTHONPATH`` at its tree, asked one JSON line at a time (bench/replan_bench.py,
bench/time_limit_bench.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


class ServeProcess:
    """``script --serve tree``; its first line must be ``{"ready": true, ...}`` (returned by
    ``__init__`` as ``self.ready``)."""

    def __init__(self, name: str, script: Path, tree: Path) -> None:
        self.name = name
        env = {**os.environ, "PYTHONPATH": str(tree)}
        self.proc = subprocess.Popen([sys.executable, str(script), "--serve", str(tree)], cwd=tree, env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.ready = self._read()
        if not self.ready.get("ready"):
            raise RuntimeError(f"{name}: {self.ready}")

    def _read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{self.name}: the serve process ended")
        return json.loads(line)

    def ask(self, **cmd: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
        except Exception:
            self.proc.kill()
            self.proc.wait()
