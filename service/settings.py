"""Service settings, read from ``DENSITRACK_*`` environment variables."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from models.limits import Limits


def available_cpus() -> int:
    """CPUs this process may use: the affinity mask, capped by a cgroup v2 CPU quota."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()
        if quota != "max":
            cpus = min(cpus, max(1, int(int(quota) // int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cpus)


class Settings(BaseSettings):
    """Every field can be set as ``DENSITRACK_<FIELD>`` (e.g. ``DENSITRACK_PORT=9000``)."""

    model_config = SettingsConfigDict(env_prefix="DENSITRACK_", extra="ignore")

    host: str = Field("127.0.0.1", description="Interface `densitrack serve` binds to.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port `densitrack serve` listens on.")
    workers: int = Field(
        default_factory=available_cpus,
        ge=1,
        description="Batch-lane worker processes, for solves that may take long (default: the CPUs this process may use, cgroup quota included).",
    )
    interactive_workers: int = Field(
        2,
        ge=1,
        description="Interactive-lane worker processes: closed forms, and the validation of every request (they never wait behind a batch solve).",
    )
    quick_workers: int = Field(
        1,
        ge=1,
        description="Quick-lane worker processes: solves estimated to take at most `quick_cost` seconds, which never wait behind a long one.",
    )
    quick_nice: int = Field(
        5,
        ge=0,
        le=19,
        description="CPU niceness of quick workers (between the interactive lane's 0 and the batch lane's).",
    )
    inline_cost: float = Field(
        0.02,
        ge=0,
        description="Requests estimated to cost at most this many seconds are solved in the interactive worker that validates them.",
    )
    quick_cost: float = Field(
        3.0,
        ge=0,
        description="Requests estimated to cost at most this many seconds (all parts together) go to the quick lane; longer ones to the batch lane, whose workers run a split request's parts in parallel.",
    )
    max_sync_wait: float = Field(
        60.0,
        gt=0,
        description="A synchronous request whose lane has more estimated work queued than this many seconds is refused (503 with Retry-After; submit it as a job instead).",
    )
    batch_nice: int = Field(
        19,
        ge=0,
        le=19,
        description="CPU niceness of batch workers: long solves yield the CPU to the HTTP loop and the interactive lane (they run at full speed when the CPU is otherwise idle). Niceness, the quick lane's too, ranks against every process on the host: beside two busy loops on 2 cores a 0.7 s solve took 133 s. On a shared host set both to 0.",
    )
    blas_threads: int = Field(
        0,
        ge=0,
        description="Most threads one solve uses (numba's kernels, BLAS, OpenMP); 0: the CPUs available. The running solves of the quick and batch lanes share them equally, re-shared as solves start and end (a lone solve uses every core, two on two cores one each); closed forms use one.",
    )
    worker_start: Literal["fork", "spawn"] = Field(
        "fork" if sys.platform.startswith("linux") else "spawn",
        description="How solver workers start: `fork`ed from a zygote process that imported the solvers once (up in tens of milliseconds, with the environment of the zygote's start; the default on Linux), or `spawn`ed as fresh interpreters that each import them (about 3 s of CPU per worker).",
    )
    worker_max_tasks: int = Field(
        1000,
        ge=0,
        description="A batch worker is replaced after this many tasks (0: never); its successor starts while it serves on. Interactive workers (closed forms) are not recycled.",
    )
    max_pending_solves: int = Field(
        256, ge=1, description="Most solves waiting for a worker, per lane; beyond it 503 with Retry-After."
    )
    cancel_grace: float = Field(
        0.5,
        gt=0,
        description="Seconds a cancelled solve has to stop at its next progress report before its worker is killed.",
    )
    executor: Literal["local", "ray"] = Field(
        "local",
        description="Where batch solves and jobs run: `local` worker processes, or `ray` tasks (extra densitrack[ray]).",
    )
    ray_address: str | None = Field(
        None,
        description="Ray cluster to join with executor=ray (e.g. `ray://head:10001` or `auto`); unset: a local Ray instance.",
    )
    ray_task_cpus: float = Field(1.0, gt=0, description="num_cpus Ray reserves for each solve task.")
    jobs_db: Path = Field(
        default_factory=lambda: (
            Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "densitrack" / "jobs.sqlite3"
        ),
        description="SQLite file of the job store (requests, states, results), when DENSITRACK_JOBS_URL is unset; created if missing. Processes of one machine may share it.",
    )
    jobs_url: str | None = Field(
        None,
        pattern=r"^(postgres(ql)?://|sqlite:///)",
        description="The job store as a URL: `postgresql://user:password@host:5432/db` for a store several service processes share (extra densitrack[postgres]), `sqlite:////absolute/path`; unset: the SQLite file DENSITRACK_JOBS_DB.",
    )
    jobs_password_file: Path | None = Field(
        None,
        description="File holding the password of the PostgreSQL job store (a container secret); unset: the password in DENSITRACK_JOBS_URL, or libpq's own sources (PGPASSFILE).",
    )
    jobs_pool_size: int = Field(10, ge=1, description="Most connections to a PostgreSQL job store, per process.")
    job_lease: float = Field(
        10.0,
        ge=1.0,
        description="Seconds a process holds a job it runs without renewing its claim; when it dies, another process ends the job (or runs it again, see requeue_interrupted) after this long.",
    )
    max_queued_jobs: int = Field(
        100, ge=1, description="Most jobs queued or running; beyond it POST /v1/jobs gets 503 with Retry-After."
    )
    job_time_limit: float = Field(
        3600.0,
        gt=0,
        description="Wall-time limit of a running job, seconds (a job may ask for less); then `timed_out`.",
    )
    job_retention: float = Field(7 * 24 * 3600.0, gt=0, description="Seconds a finished job and its result are kept.")
    requeue_interrupted: bool = Field(
        False,
        description="Run again the jobs whose process stopped under them (default: mark them failed, `interrupted`).",
    )
    max_wait: float = Field(60.0, ge=0, description="Longest `wait` a job request may ask for, seconds.")
    max_figure_side: int = Field(
        2400, ge=100, description="Largest width or height of a job's figure (GET /v1/jobs/{id}/figure), pixels."
    )
    figure_time_limit: float = Field(
        30.0, gt=0, description="Longest a figure may take to draw, seconds; then 503 (its worker is stopped)."
    )
    figure_cache_bytes: int = Field(
        64 * 1024 * 1024,
        ge=0,
        description="Memory for figures already drawn, per service process (least recently used go first); 0: none kept.",
    )
    cors_origins: list[str] = Field(
        default_factory=list,
        description='Origins allowed to call the API from a browser (CORS), as a JSON list, e.g. `["https://app.example.org"]`; `["*"]` for any. Empty: no CORS headers (browsers refuse cross-origin calls).',
    )
    api_keys_file: Path | None = Field(
        None, description="File of bearer API keys, one per line (# comments); when set every /v1 route requires one."
    )
    max_body_bytes: int = Field(
        32 * 1024 * 1024,
        ge=1024,
        description="Largest request body accepted; larger ones get 413 (32 MiB: an identified model sent back to /v1/models/simulate is ~10 MB at 64², 9 horizons).",
    )
    max_dimension: int = Field(64, ge=1, description="Largest dimension d of a state, output or point.")
    max_samples: int = Field(5000, ge=1, description="Most sample points in one density.")
    max_entropic_samples: int = Field(
        20_000,
        ge=1,
        description="Most sample points in one density, and evaluation points, of an entropic map (method entropic: memory grows as the points, time as their product; 10 000² in d = 30 takes about 10 s and 0.3 GB).",
    )
    max_grid_cells: int = Field(
        1_048_576,
        ge=1,
        description="Most cells in one grid (1024²: a static solve of a 1024² pair peaks at about 0.45 GB in its worker; monge_ampere, IPOPT and the LP have their own bounds).",
    )
    max_monge_ampere_cells: int = Field(262_144, ge=1, description="Most cells in one grid solved by monge_ampere.")
    max_horizons: int = Field(1000, ge=1, description="Most targets/systems in one density-feedback request.")
    max_path_steps: int = Field(1000, ge=1, description="Most synthetic times s in one path.")
    max_steering_steps: int = Field(512, ge=1, description="Longest covariance-steering horizon N.")
    max_space_time_cells: int = Field(
        4_194_304,
        ge=1,
        description="Most grid cells × time steps of one geodesic (proximal solver; 48³ × 32 = 3.5 M takes about 0.9 GB in its worker).",
    )
    max_ipopt_space_time_cells: int = Field(
        16_384, ge=1, description="Most grid cells × time steps of one geodesic solved by IPOPT."
    )
    max_response_values: int = Field(
        8_388_608,
        ge=1,
        description="Most numbers in the arrays of one response (geodesic frames × cells × (1 + d); propagated samples × times × (2n + p), and the like).",
    )
    max_simulation_steps: int = Field(
        1_000_000,
        ge=1,
        description="Most points × integration intervals (frame and output times) of one simulate request.",
    )
    solver_time_limit: float = Field(
        60.0,
        gt=0,
        description="Wall-time limit of one solve (IPOPT, or one geodesic / identify horizon), seconds; then the best iterate, with its status.",
    )
    log_level: str = Field("info", description="Log level of the service (debug, info, warning, error).")
    opentelemetry: bool = Field(
        False,
        description="FastAPI's native OpenTelemetry spans, metrics and logs (global OTel providers); off: the service's metrics are Prometheus (/metrics), and the check costs every request.",
    )
    log_format: Literal["json", "text"] = Field(
        "json",
        description="`json`: one JSON object per line with request and job ids; `text`: for reading in a terminal.",
    )

    @property
    def solve_threads(self) -> int:
        """``blas_threads`` resolved: the most threads one solve uses."""
        return self.blas_threads or available_cpus()

    @property
    def limits(self) -> Limits:
        return Limits(
            max_dimension=self.max_dimension,
            max_samples=self.max_samples,
            max_entropic_samples=self.max_entropic_samples,
            max_grid_cells=self.max_grid_cells,
            max_monge_ampere_cells=self.max_monge_ampere_cells,
            max_horizons=self.max_horizons,
            max_path_steps=self.max_path_steps,
            max_steering_steps=self.max_steering_steps,
            max_space_time_cells=self.max_space_time_cells,
            max_ipopt_space_time_cells=self.max_ipopt_space_time_cells,
            max_response_values=self.max_response_values,
            max_simulation_steps=self.max_simulation_steps,
        )


def markdown_table() -> str:
    """The README's configuration table: every setting, its default and meaning."""
    rows = ["| variable | default | meaning |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        if field.default_factory is not None:
            default = {
                "workers": "CPUs available",
                "cors_origins": "`[]`",
                "jobs_db": "`$XDG_STATE_HOME/densitrack/jobs.sqlite3` (`~/.local/state/…` if unset)",
            }[name]
        else:
            default = "unset" if field.default is None else str(field.default)
        rows.append(f"| `DENSITRACK_{name.upper()}` | {default} | {field.description} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(markdown_table())
