"""IPOPT's iteration callback for solvers that are built once and cached.

A CasADi ``nlpsol`` fixes its options when it is built, so an IPOPT ``max_wall_time``
would make the time limit part of the cache key: every distinct limit (a job's own
``time_limit``, say) would build — and for the larger NLPs compile — the solver again.
:class:`IterationWatch` keeps the limit a per-call value instead: :meth:`IterationWatch.solve`
runs the solver with a deadline, and IPOPT stops after the first iteration that ends past
it (reported as :data:`TIME_LIMIT_STATUS`). A ``target`` receives (objective, max |g|) per
iteration; an exception it raises (a cancellation) stops the solve and is re-raised once
the solver has returned.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import casadi as ca
import numpy as np

SILENT = {"print_time": 0, "ipopt.print_level": 0, "ipopt.sb": "yes"}
"""The options that keep CasADi and IPOPT from printing anything."""

TIME_LIMIT_STATUS = "Maximum_WallTime_Exceeded"
"""The status reported when the deadline stopped IPOPT (IPOPT's own name for it)."""


class IterationWatch(ca.Callback):
    """``iteration_callback`` of an ``nlpsol`` with ``nx`` variables, ``ng`` constraints and
    ``np_`` parameters; see the module docstring."""

    def __init__(self, name: str, nx: int, ng: int, np_: int):
        ca.Callback.__init__(self)
        self._n = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "lam_p": np_}
        self.target: Callable[[float, float], None] | None = None
        self.deadline = math.inf
        self.raised: BaseException | None = None
        self.timed_out = False
        self.construct(name, {"enable_fd": False})

    def solve(
        self, solver: ca.Function, time_limit: float, target: Callable[[float, float], None] | None = None, **args
    ) -> tuple[dict, dict]:
        """``solver(**args)`` stopped after ``time_limit`` seconds: (solution, stats), the
        stats' ``return_status`` :data:`TIME_LIMIT_STATUS` (and ``success`` False) when the
        deadline stopped it."""
        self.deadline = time.perf_counter() + float(time_limit)
        self.target, self.raised, self.timed_out = target, None, False
        try:
            sol = solver(**args)
        finally:
            raised, timed_out = self.raised, self.timed_out
            self.target, self.raised, self.deadline, self.timed_out = None, None, math.inf, False
        if raised is not None:
            raise raised
        stats = dict(solver.stats())
        if timed_out:
            stats.update(return_status=TIME_LIMIT_STATUS, success=False)
        return sol, stats

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._n.get(ca.nlpsol_out(i), 1))

    def eval(self, arg):
        """Returns 1 (IPOPT stops: "user requested stop") once the target has raised or the
        deadline has passed."""
        if self.target is not None and self.raised is None:
            names = ca.nlpsol_out()
            g = np.asarray(arg[names.index("g")]).ravel()
            try:
                self.target(float(arg[names.index("f")]), float(np.abs(g).max()) if g.size else 0.0)
            except BaseException as exc:
                self.raised = exc
        if self.raised is None and time.perf_counter() > self.deadline:
            self.timed_out = True
        return [0 if self.raised is None and not self.timed_out else 1]
