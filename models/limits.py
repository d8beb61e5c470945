"""Size limits checked while a request is validated.

The limits in force are a context variable that the service sets for each request from
its settings, so validators can refuse an absurd size *before* doing work on it (an
eigendecomposition of a 1000×1000 "covariance", say). :class:`LimitExceeded` is not a
``ValueError`` on purpose: pydantic lets it through, and the service answers 413.

A body can be over a limit and invalid elsewhere too. Which answer it gets must not depend on
which field pydantic reaches first, so the service validates such a body again with
:func:`collecting` in force: each check then raises :class:`LimitViolation`, a ``ValueError``
that pydantic collects beside the body's other errors (and that still stops its own validator
before the work it guards). Errors besides the limits make it a 422 naming them all.
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    max_dimension: int = 64
    max_samples: int = 5000
    max_entropic_samples: int = 20_000
    max_grid_cells: int = 1_048_576
    max_monge_ampere_cells: int = 262_144
    max_horizons: int = 1000
    max_path_steps: int = 1000
    max_steering_steps: int = 512
    max_space_time_cells: int = 2_097_152
    max_ipopt_space_time_cells: int = 16_384
    max_response_values: int = 8_388_608
    max_simulation_steps: int = 1_000_000


class LimitExceeded(Exception):
    def __init__(self, limit: str, value: int, maximum: int, what: str) -> None:
        self.limit, self.value, self.maximum, self.what = limit, value, maximum, what
        super().__init__(
            f"{what} is {value}, over the server's limit {limit} = {maximum} (setting DENSITRACK_{limit.upper()})"
        )

    def __reduce__(self):  # requests are validated in worker processes: keep the fields
        return (type(self), (self.limit, self.value, self.maximum, self.what))


class LimitViolation(ValueError):
    """A limit exceeded while :func:`collecting`: one validation error among the body's others."""

    def __init__(self, exceeded: LimitExceeded) -> None:
        super().__init__(str(exceeded))
        self.exceeded = exceeded


current_limits: ContextVar[Limits] = ContextVar("densitrack_limits", default=Limits())  # noqa: B039 (frozen)
#: the limit on the points of one samples density: ``max_samples``, or within
#: :func:`samples_limited_by` the limit of the method that takes them (the entropic map's)
_sample_limit: ContextVar[str] = ContextVar("densitrack_sample_limit", default="max_samples")
_collecting: ContextVar[bool] = ContextVar("densitrack_limits_collecting", default=False)


@contextmanager
def collecting():
    """Checks raise :class:`LimitViolation` (collected by pydantic) instead of :class:`LimitExceeded`."""
    token = _collecting.set(True)
    try:
        yield
    finally:
        _collecting.reset(token)


@contextmanager
def samples_limited_by(limit: str):
    """Within the block, samples densities (and evaluation points) are bounded by ``limit``
    instead of ``max_samples``: a request whose method scales to more points validates its
    densities so."""
    token = _sample_limit.set(limit)
    try:
        yield
    finally:
        _sample_limit.reset(token)


def check_samples(value: int, what: str) -> None:
    """:func:`check` of a number of sample points against the sample limit in force."""
    check(_sample_limit.get(), value, what)


def check(limit: str, value: int, what: str) -> None:
    maximum = getattr(current_limits.get(), limit)
    if value > maximum:
        exceeded = LimitExceeded(limit, value, maximum, what)
        if _collecting.get():
            raise LimitViolation(exceeded)
        raise exceeded
