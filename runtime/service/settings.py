"""The planner service's settings: the only source of ``atugv serve``'s defaults."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from planner.batch.address import TlsFiles, check_scheduler_address
from planner.errors import BadInput

DEFAULT_ARCHIVE = Path("runs/planner_archive.sqlite")
DEFAULT_MAX_REQUEST_BYTES = 1 << 20  # 1 MiB: a 124-cell inline vehicle request is ~60 kB
DEFAULT_MAX_SOLVE_S = 60.0  # below the clients' 120 s query timeout, so they get a reply

PLANNER_SHARE = 0.8  # of max_solve_s given to the planner's own time limit


@dataclass(frozen=True)
class ServiceSettings:
    """``archive``: SQLite file (":memory:" for none on disk); ``workers``: solver processes;
    ``max_request_bytes``: longest accepted query payload (bytes); ``max_solve_s``: wall-clock
    limit of one solve (s); ``max_queue``: plan queries queued or solving at once (more are
    answered ``busy``); ``max_per_client``: of those, per ``client`` id; ``max_reply_bytes``:
    largest plan served; ``worker_memory_mb``: address-space limit of each worker (0: none);
    ``worker_nice``: niceness added to each worker (0-19; solves yield the CPU to the real-time
    processes of the same machine: agents, simulator, gateway, streamer);
    ``archive_max_rows`` / ``archive_max_bytes``: archive quota (the oldest plans go first);
    ``maps``: the folder of the maps a request may name by a path inside it (None: the shipped
    ``configs/maps``); no other path on this machine is ever read; ``scheduler``: a Dask
    scheduler's address that gets the solves instead of the local workers (None: the local
    pool; ``workers``, ``worker_memory_mb`` and ``worker_nice`` are then unused: the cluster's
    workers are its own), reached over TLS with ``scheduler_tls``, or over tcp:// beyond loopback
    only with ``scheduler_insecure`` (``planner.batch.address``)."""

    archive: Path | str = DEFAULT_ARCHIVE
    workers: int = 2
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES
    max_solve_s: float = DEFAULT_MAX_SOLVE_S
    max_queue: int = 8
    max_per_client: int = 4
    max_reply_bytes: int = 256 << 20
    worker_memory_mb: int = 6144
    worker_nice: int = 10
    archive_max_rows: int = 10_000
    archive_max_bytes: int = 4 << 30
    maps: Path | None = None  # the folder whose maps requests may name (map = "depot.yaml"); None: the shipped maps
    scheduler: str | None = None  # tcp://127.0.0.1:8786, tls://HOST:PORT; None: the local pool
    scheduler_tls: TlsFiles | None = None
    scheduler_insecure: bool = False

    def maps_dir(self) -> Path:
        """The folder of the maps a request may name."""
        if self.maps is not None:
            return Path(self.maps)
        from planner.configs import config_dir

        return config_dir() / "maps"

    def __post_init__(self) -> None:
        for name in ("workers", "max_request_bytes", "max_queue", "max_per_client", "max_reply_bytes",
                     "archive_max_rows", "archive_max_bytes"):
            m = getattr(self, name)
            if isinstance(m, bool) or not isinstance(m, int) or m < 1:
                raise BadInput(f"--{name.replace('_', '-')}: must be an integer >= 1, got {m!r}")
        m = self.worker_memory_mb
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise BadInput(f"--worker-memory-mb: must be an integer >= 0 (0: no limit), got {m!r}")
        n = self.worker_nice
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 19:
            raise BadInput(f"--worker-nice: must be an integer in 0..19, got {n!r}")
        t = self.max_solve_s
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (0 < t < float("inf")):
            raise BadInput(f"--max-solve-s: must be a finite number > 0 (s), got {t!r}")
        if self.maps is not None and not Path(self.maps).is_dir():
            raise BadInput(f"--maps: '{self.maps}' is not a folder")
        if self.scheduler is None and self.scheduler_tls is not None:
            raise BadInput("--tls-ca/--tls-cert/--tls-key: only with --scheduler")
        if self.scheduler is not None and not self.scheduler_insecure:
            # refused here, before any session opens; an --insecure address is warned about as it is reached
            check_scheduler_address(self.scheduler, self.scheduler_tls, False)


__all__ = ["DEFAULT_ARCHIVE", "DEFAULT_MAX_REQUEST_BYTES", "DEFAULT_MAX_SOLVE_S", "PLANNER_SHARE", "ServiceSettings"]
