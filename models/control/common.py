"""What the steering requests check alike: one system or one per step, the densities' dimension,
and a weight matrix's size and sign."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from models.arrays import FieldError, as_array, check_symmetric, symmetric_array


def per_step_systems(request: Any, dims: Callable[[Any], tuple]) -> list:
    """The systems of a request with ``system`` (one for every step) or ``systems`` (one per
    step): exactly one of them, one system per step, every one of the dimensions ``dims`` reads
    off systems[0]; ``steps`` within ``max_steering_steps``."""
    from models import limits

    limits.check("max_steering_steps", request.steps, "number of steps")
    if (request.system is None) == (request.systems is None):
        raise ValueError("give either system (one for all steps) or systems (one per step)")
    if request.systems is not None and len(request.systems) != request.steps:
        raise FieldError(("systems",), f"{len(request.systems)} systems for {request.steps} steps")
    systems = request.systems if request.systems is not None else [request.system]
    for i, s in enumerate(systems):
        if dims(s) != dims(systems[0]):
            raise FieldError(("systems", i), f"systems[{i}] has other dimensions than systems[0]")
    return systems


def check_state_dims(request: Any, names: tuple[str, ...], d: int) -> None:
    """Each of the densities ``names`` is ``d``-dimensional."""
    for name in names:
        if getattr(request, name).dim != d:
            raise FieldError(
                (name,), f"{name} is {getattr(request, name).dim}-dimensional but the state is {d}-dimensional"
            )


def check_weight(W: Any, size: int, name: str, definite: bool = False) -> None:
    """A weight matrix, if given, is ``size``×``size`` and symmetric (and positive definite)."""
    if W is None:
        return
    if len(W) != size or len(W[0]) != size:
        raise FieldError((name,), f"{name} must be {size}×{size}")
    check_symmetric(as_array(W), name)
    if definite and np.linalg.eigvalsh(symmetric_array(W)).min() <= 0:
        raise FieldError((name,), f"{name} must be positive definite")
