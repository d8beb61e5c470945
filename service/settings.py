"""Service settings, read from ``DENSITRACK_*`` environment variables."""

from __future__ import annotations

import os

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
        description="Solver worker processes (default: the CPUs this process may use, cgroup quota included).",
    )
    blas_threads: int = Field(
        1, ge=1, description="BLAS/OpenMP threads per worker process (OMP_NUM_THREADS and friends)."
    )
    max_body_bytes: int = Field(
        32 * 1024 * 1024, ge=1024, description="Largest request body accepted; larger ones get 413 (32 MiB: an identified model sent back to /v1/models/simulate is ~10 MB at 64², 9 horizons)."
    )
    max_dimension: int = Field(64, ge=1, description="Largest dimension d of a state, output or point.")
    max_samples: int = Field(5000, ge=1, description="Most sample points in one density.")
    max_grid_cells: int = Field(262_144, ge=1, description="Most cells in one grid.")
    max_horizons: int = Field(1000, ge=1, description="Most targets/systems in one density-feedback request.")
    max_path_steps: int = Field(1000, ge=1, description="Most synthetic times s in one path.")
    max_steering_steps: int = Field(512, ge=1, description="Longest covariance-steering horizon N.")
    max_space_time_cells: int = Field(
        2_097_152, ge=1, description="Most grid cells × time steps of one geodesic (proximal solver)."
    )
    max_ipopt_space_time_cells: int = Field(
        16_384, ge=1, description="Most grid cells × time steps of one geodesic solved by IPOPT."
    )
    max_response_values: int = Field(
        4_194_304, ge=1, description="Most numbers in the arrays of one response (geodesic frames × cells × (1 + d); propagated samples × times × (2n + p), and the like)."
    )
    max_simulation_steps: int = Field(
        1_000_000, ge=1, description="Most points × integration intervals (frame and output times) of one simulate request."
    )
    solver_time_limit: float = Field(
        60.0, gt=0, description="Wall-time limit of one solve (IPOPT, or one geodesic / identify horizon), seconds; then the best iterate, with its status."
    )
    log_level: str = Field("info", description="Log level of the service (debug, info, warning, error).")

    @property
    def limits(self) -> Limits:
        return Limits(
            max_dimension=self.max_dimension,
            max_samples=self.max_samples,
            max_grid_cells=self.max_grid_cells,
            max_horizons=self.max_horizons,
            max_path_steps=self.max_path_steps,
            max_steering_steps=self.max_steering_steps,
            max_space_time_cells=self.max_space_time_cells,
            max_ipopt_space_time_cells=self.max_ipopt_space_time_cells,
            max_response_values=self.max_response_values,
            max_simulation_steps=self.max_simulation_steps,
        )
