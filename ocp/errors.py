"""Errors of the mathematics, as opposed to malformed input or solver trouble."""

from __future__ import annotations


class DomainError(ValueError):
    """Well-formed input for which the requested object does not exist.

    ``loc`` names the part of the request the problem is about (a tuple of keys, as
    in pydantic's error locations) so the service can point at it; ``title`` is a
    short, stable summary and ``args[0]`` the full explanation.
    """

    title = "No solution for this input"

    def __init__(self, detail: str, loc: tuple[str | int, ...] = ()) -> None:
        super().__init__(detail)
        self.detail = detail
        self.loc = tuple(loc)

    def __reduce__(self):  # keep ``loc`` when the error crosses a process boundary
        return (type(self), (self.detail, self.loc))


class NoBrenierMap(DomainError):
    """No map pushes one Gaussian onto the other: the source covariance is singular in a direction
    the target's spreads into."""

    title = "No Brenier map between these Gaussians"


class UnsupportedCombination(DomainError):
    """The densities given together are of kinds no method here takes as a pair."""

    title = "Unsupported combination of densities"


class SolverFailure(DomainError):
    """A solver stopped without an answer (an iteration or time limit, a numerical breakdown); the
    detail says which."""

    title = "The solver did not reach a solution"
