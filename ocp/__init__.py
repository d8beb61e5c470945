"""Formulations and solvers: optimal transport and optimal control on numpy arrays.

No HTTP and no pydantic here. Each module states the mathematics it implements;
inputs are plain arrays or the frozen dataclasses defined beside the solvers, and
outcomes are typed results. Input that is well formed but has no answer (no Brenier
map between two Gaussians, say) raises :class:`ocp.errors.DomainError`.
"""
