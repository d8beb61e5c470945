"""Formulations and solvers: optimal transport and optimal control on numpy arrays.

No HTTP and no pydantic here. Each module states the mathematics it implements;
inputs are plain arrays or the frozen dataclasses defined beside the solvers, and
outcomes are typed results. Input that is well formed but has no answer (no Brenier
map between two Gaussians, say) raises :class:`ocp.errors.DomainError`.
"""


def warm_up(threaded: bool = False) -> None:
    """Compile (or load from numba's on-disk cache) the compiled kernels — the static engine's
    and the proximal splitting's — so that a worker's first real request does not pay for it.
    Importing a kernel module compiles or loads its kernels (:mod:`ocp.core.compiled`);
    ``threaded`` also the proximal splitting's threaded builds, which are otherwise compiled at
    a solve's first call on several threads (19 s once per machine on 2 cores; the image's build
    compiles them)."""
    import ocp.geodesic.kernels  # noqa: F401
    from ocp.static import warm_up as static_warm_up

    static_warm_up()
    if threaded:
        from ocp.core.compiled import compile_threaded

        compile_threaded()
